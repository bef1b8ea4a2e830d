"""Robust homography from matches (OpenCV USAC MAGSAC++), with a no-match decision."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray


def corner_to_index(matrix: NDArray[np.float64]) -> NDArray[np.float64]:
    """A map in pixel-corner coordinates (origin at the top-left pixel's corner) → the same map
    in OpenCV's pixel-centre indices, as ``cv2.warpAffine`` / ``warpPerspective`` take it."""
    t = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]], np.float64)
    out: NDArray[np.float64] = np.linalg.inv(t) @ matrix @ t
    return out


def jacobian(matrix: NDArray[np.float64], x: float, y: float) -> NDArray[np.float64]:
    """2×2 Jacobian of the homography ``matrix`` at point (x, y)."""
    p = matrix @ np.array([x, y, 1.0])
    jac: NDArray[np.float64] = (matrix[:2, :2] * p[2] - np.outer(p[:2], matrix[2, :2])) / p[2] ** 2
    return jac


@dataclass(frozen=True)
class HomographyConfig:
    """RANSAC settings and the acceptance rule."""

    method: int = cv2.USAC_MAGSAC
    threshold_px: float = 3.0
    confidence: float = 0.9999
    max_iters: int = 10_000
    min_inliers: int = 15
    min_inlier_ratio: float = 0.0


@dataclass(frozen=True)
class HomographyResult:
    """Outcome of robust estimation.

    Attributes:
        matrix: 3×3 homography mapping points0 → points1, or None when rejected.
        inliers: (M,) bool inlier mask over the input matches (all False when rejected).
        reason: why it was rejected ("" when accepted).
    """

    matrix: NDArray[np.float64] | None
    inliers: NDArray[np.bool_]
    reason: str = ""

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def ok(self) -> bool:
        return self.matrix is not None


def _degenerate(matrix: NDArray[np.float64]) -> bool:
    if not np.all(np.isfinite(matrix)):
        return True
    det = float(np.linalg.det(matrix[:2, :2]))
    return det <= 1e-4 or det >= 1e4


def estimate_homography(points0: NDArray[np.floating], points1: NDArray[np.floating],
                        config: HomographyConfig | None = None) -> HomographyResult:
    """Homography points0 → points1 from (M, 2) correspondences, or a reasoned rejection."""
    config = config or HomographyConfig()
    n = len(points0)
    none = np.zeros(n, bool)
    if n < max(4, config.min_inliers):
        return HomographyResult(None, none, f"only {n} matches (< {max(4, config.min_inliers)})")
    matrix, mask = cv2.findHomography(
        np.asarray(points0, np.float64), np.asarray(points1, np.float64), config.method,
        config.threshold_px, maxIters=config.max_iters, confidence=config.confidence)
    if matrix is None or mask is None:
        return HomographyResult(None, none, "RANSAC found no model")
    inliers = mask.ravel().astype(bool)
    if _degenerate(np.asarray(matrix, np.float64)):
        return HomographyResult(None, none, "degenerate homography")
    k = int(inliers.sum())
    if k < config.min_inliers:
        return HomographyResult(None, none, f"{k} inliers (< {config.min_inliers})")
    if k / n < config.min_inlier_ratio:
        return HomographyResult(None, none, f"inlier ratio {k / n:.2f} too low")
    return HomographyResult(matrix / matrix[2, 2], inliers)
