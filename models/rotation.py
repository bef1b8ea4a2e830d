"""In-plane rotation hypotheses: rotate an image onto a larger canvas, and match under several
rotations keeping the best-verified one.

LLFE descriptors are not rotation invariant by construction (no orientation is estimated):
the trained model tolerates roughly ±30–40° of in-plane rotation (``irfix evaluate``'s rotation
sweep measures it). When the relative heading is unknown, matching is tried under a set of
hypotheses spaced closer than twice that tolerance and the one with the most RANSAC inliers
wins — the selection uses no ground truth.

Coordinates: origin at the top-left pixel corner, x = column, y = row (y down); a positive
angle turns the image content clockwise on screen.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from models.homography import HomographyConfig, HomographyResult, estimate_homography
from models.match import MatchConfig, Matches, match_features
from models.types import Features

Matrix = NDArray[np.float64]


def rotation_hypotheses(step_deg: float) -> tuple[float, ...]:
    """Multiples of ``step_deg`` (which must divide 360) in [0, 360), the multiples of 90°
    first, so that with early acceptance a north-up or axis-aligned frame costs one try."""
    n = 360.0 / step_deg
    if step_deg <= 0 or abs(n - round(n)) > 1e-9:
        raise ValueError(f"rotation step {step_deg}° does not divide 360°")
    angles = [float(round(k * step_deg, 9)) for k in range(round(n))]
    return tuple(sorted(angles, key=lambda a: (a % 90.0 != 0.0, a)))


ROTATIONS_45: tuple[float, ...] = rotation_hypotheses(45.0)


@dataclass(frozen=True)
class RotatedImage:
    """An image turned clockwise by ``rotation_deg`` onto a canvas that holds all of it.

    Attributes:
        image: (H', W'[, C]) rotated pixels, 0 outside the original.
        valid: (H', W') bool, True where the canvas holds original pixels; None when the
            rotation is 0 (nothing was resampled).
        from_original: 3×3 affine, original px → rotated px.
    """

    image: NDArray[np.generic]
    valid: NDArray[np.bool_] | None
    from_original: Matrix
    rotation_deg: float


def _corner_to_index(m: Matrix) -> Matrix:
    """An affine in corner-origin coordinates → the same map in OpenCV's pixel-centre indices."""
    t = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]], np.float64)
    return np.linalg.inv(t) @ m @ t


def rotation_matrix(width: int, height: int, rotation_deg: float) -> tuple[Matrix, int, int]:
    """Affine (original px → canvas px) of a clockwise turn about the image centre, and the
    (width, height) of the smallest canvas that holds the turned image."""
    theta = math.radians(rotation_deg % 360.0)
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float64)
    centred = np.array([[1, 0, -width / 2], [0, 1, -height / 2], [0, 0, 1]], np.float64)
    corners = np.array([[0, 0, 1], [width, 0, 1], [width, height, 1], [0, height, 1]],
                       np.float64)
    moved = (rot @ centred @ corners.T)[:2]
    new_w = math.ceil(float(np.ptp(moved[0])) - 1e-6)
    new_h = math.ceil(float(np.ptp(moved[1])) - 1e-6)
    shift = np.array([[1, 0, new_w / 2], [0, 1, new_h / 2], [0, 0, 1]], np.float64)
    return shift @ rot @ centred, new_w, new_h


def rotate_image(image: NDArray[np.generic], rotation_deg: float) -> RotatedImage:
    """Turn ``image`` clockwise by ``rotation_deg`` (bilinear), growing the canvas."""
    angle = rotation_deg % 360.0
    if angle < 1e-6 or 360.0 - angle < 1e-6:
        return RotatedImage(image, None, np.eye(3), 0.0)
    height, width = image.shape[:2]
    m, new_w, new_h = rotation_matrix(width, height, angle)
    mi = _corner_to_index(m)[:2]
    out = cv2.warpAffine(np.asarray(image), mi, (new_w, new_h), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    ones = np.ones((height, width), np.uint8)
    valid = cv2.warpAffine(ones, mi, (new_w, new_h), flags=cv2.INTER_NEAREST,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    return RotatedImage(out, valid, m, angle)


@dataclass(frozen=True)
class Hypothesis:
    """What one rotation hypothesis gave."""

    rotation_deg: float
    matches: int
    inliers: int


@dataclass(frozen=True)
class RotationMatch:
    """The best hypothesis of a rotation search.

    Attributes:
        rotation_deg: the winning hypothesis (None when none verified).
        features: the query's features under that hypothesis, keypoints mapped back to the
            *original* query image.
        matches: matches between ``features`` and the reference.
        homography: the estimate from those matches (query px → reference px).
        tried: every hypothesis, in the order tried.
    """

    rotation_deg: float | None
    features: Features
    matches: Matches
    homography: HomographyResult
    tried: tuple[Hypothesis, ...]


def _to_original(features: Features, from_original: Matrix, size: tuple[int, int]) -> Features:
    back = np.asarray(np.linalg.inv(from_original), np.float64)
    xy = features.transformed(back).astype(np.float32)
    return Features(xy, features.scores, features.descriptors, size)


def rotation_search(extract: Callable[[NDArray[np.generic], NDArray[np.bool_] | None], Features],
                    image: NDArray[np.generic], reference: Features,
                    rotations_deg: Sequence[float] = ROTATIONS_45,
                    match_config: MatchConfig | None = None,
                    homography_config: HomographyConfig | None = None,
                    early_accept_inliers: int | None = None) -> RotationMatch:
    """Match ``image`` against ``reference`` under each rotation; keep the most inliers.

    ``extract(image, valid)`` computes features (``valid`` None or the canvas mask). The search
    stops early once a hypothesis has ``early_accept_inliers`` inliers.
    """
    if not rotations_deg:
        raise ValueError("rotation_search needs at least one rotation")
    height, width = image.shape[:2]
    tried: list[Hypothesis] = []
    best: RotationMatch | None = None
    for rotation in rotations_deg:
        turned = rotate_image(image, rotation)
        feats = _to_original(extract(turned.image, turned.valid), turned.from_original,
                             (width, height))
        m = match_features(feats, reference, match_config)
        res = estimate_homography(feats.xy[m.index0], reference.xy[m.index1], homography_config)
        tried.append(Hypothesis(turned.rotation_deg, len(m), res.n_inliers))
        if best is None or res.n_inliers > best.homography.n_inliers:
            best = RotationMatch(turned.rotation_deg if res.ok else None, feats, m, res, ())
        if early_accept_inliers is not None and res.n_inliers >= early_accept_inliers:
            break
    assert best is not None  # at least one hypothesis ran
    return replace(best, tried=tuple(tried))
