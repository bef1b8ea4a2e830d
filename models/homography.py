"""Robust homography from matches (OpenCV USAC MAGSAC++), with a no-match decision.

After MAGSAC++ the model is refitted once by least squares on the matches within
``HomographyConfig.refit_px`` of it. MAGSAC++ weights every match by its
marginal likelihood over noise scales up to ``threshold_px``, so near misses — a wrong
neighbouring keypoint 2–4 px off, frequent among a dense detector's matches — keep some
weight and bias the fit; the corners of a 256² crop then moved 2–4 px although the true
inliers alone fit to 0.4 px. The tight refit drops them. It is kept only when it is not
degenerate and lowers the truncated squared error Σ min(r², threshold_px²) over all matches
(MSAC's cost); the inlier mask returned is then the refit's at ``threshold_px``.
"""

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


def similarity_normaliser(pts: NDArray[np.float64]) -> NDArray[np.float64]:
    """(3, 3) similarity taking (N, 2) ``pts`` to zero mean and RMS distance √2 (Hartley's
    conditioning for homography estimation and its covariance)."""
    centre = pts.mean(axis=0)
    spread = float(np.sqrt(((pts - centre) ** 2).sum(axis=1).mean())) or 1.0
    s = float(np.sqrt(2.0)) / spread
    return np.array([[s, 0, -s * centre[0]], [0, s, -s * centre[1]], [0, 0, 1]], np.float64)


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
    refit_px: float = 1.5  # 0 turns the least-squares refit off (see the module docstring)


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


def residuals_px(matrix: NDArray[np.float64], points0: NDArray[np.float64],
                 points1: NDArray[np.float64]) -> NDArray[np.float64]:
    """(M,) distances between ``matrix`` applied to points0 and points1."""
    proj = cv2.perspectiveTransform(points0[None], matrix)[0]
    out: NDArray[np.float64] = np.linalg.norm(proj - points1, axis=1)
    return out


def _refit(matrix: NDArray[np.float64], points0: NDArray[np.float64],
           points1: NDArray[np.float64], config: HomographyConfig,
           ) -> tuple[NDArray[np.float64], NDArray[np.bool_]] | None:
    """The least-squares refit of ``matrix`` on its matches within ``config.refit_px``, with
    its inliers at ``threshold_px``; None when it is not kept (see the module docstring)."""
    residual = residuals_px(matrix, points0, points1)
    tight = residual <= config.refit_px
    if tight.sum() < 8:
        return None
    found, _ = cv2.findHomography(points0[tight], points1[tight], 0)
    if found is None or _degenerate(np.asarray(found, np.float64)):
        return None
    refit: NDArray[np.float64] = np.asarray(found, np.float64)
    after = residuals_px(refit, points0, points1)
    t2 = config.threshold_px ** 2
    if np.minimum(after ** 2, t2).sum() >= np.minimum(residual ** 2, t2).sum():
        return None
    return refit, after <= config.threshold_px


def estimate_homography(points0: NDArray[np.floating], points1: NDArray[np.floating],
                        config: HomographyConfig | None = None) -> HomographyResult:
    """Homography points0 → points1 from (M, 2) correspondences, or a reasoned rejection."""
    config = config or HomographyConfig()
    n = len(points0)
    none = np.zeros(n, bool)
    if n < max(4, config.min_inliers):
        return HomographyResult(None, none, f"only {n} matches (< {max(4, config.min_inliers)})")
    p0, p1 = np.asarray(points0, np.float64), np.asarray(points1, np.float64)
    found, mask = cv2.findHomography(p0, p1, config.method, config.threshold_px,
                                     maxIters=config.max_iters, confidence=config.confidence)
    if found is None or mask is None:
        return HomographyResult(None, none, "RANSAC found no model")
    inliers = mask.ravel().astype(bool)
    matrix: NDArray[np.float64] = np.asarray(found, np.float64)
    if _degenerate(matrix):
        return HomographyResult(None, none, "degenerate homography")
    refit = _refit(matrix, p0, p1, config) if config.refit_px > 0 else None
    if refit is not None:
        matrix, inliers = refit
    k = int(inliers.sum())
    if k < config.min_inliers:
        return HomographyResult(None, none, f"{k} inliers (< {config.min_inliers})")
    if k / n < config.min_inlier_ratio:
        return HomographyResult(None, none, f"inlier ratio {k / n:.2f} too low")
    return HomographyResult(matrix / matrix[2, 2], inliers)
