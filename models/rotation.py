"""Rotation and scale hypotheses: turn (and resize) an image onto a canvas that holds all of
it (``models.register`` matches under each and keeps the best-verified one).

LLFE descriptors are neither rotation nor scale invariant by construction (no orientation or
scale is estimated): the trained model tolerates roughly ±30–40° of in-plane rotation
(``irfix-lab evaluate``'s rotation sweep measures it) and about 1.5× of stretch (its stretch split).
When the relative heading or scale is unknown, matching is tried under a set of hypotheses
spaced closer than twice those tolerances (rotations 45° apart, scales √2 apart) and the one
with the most RANSAC inliers wins — the selection uses no ground truth.

Coordinates: origin at the top-left pixel corner, x = column, y = row (y down); a positive
angle turns the image content clockwise on screen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from models.homography import (
    corner_to_index,
)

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


def scale_hypotheses(max_factor: float, step: float = math.sqrt(2.0)) -> tuple[float, ...]:
    """Scale factors ``step``^k within [1/max_factor, max_factor], 1 first, then by distance
    from 1 (shrink before grow at equal distance): e.g. (1, 1/√2, √2, 1/2, 2) for 2."""
    if step <= 1.0 or max_factor < 1.0:
        raise ValueError(f"scale step {step} must be > 1 and max factor {max_factor} ≥ 1")
    k_max = math.floor(math.log(max_factor) / math.log(step) + 1e-9)
    ks = sorted(range(-k_max, k_max + 1), key=lambda k: (abs(k), k))
    return tuple(round(float(step ** k), 9) for k in ks)


SCALES_SQRT2: tuple[float, ...] = scale_hypotheses(math.sqrt(2.0))
"""(1, 1/√2, √2): enough to bring a 2× stretch within the model's tolerance."""


@dataclass(frozen=True)
class RotatedImage:
    """An image resized by ``scale`` and turned clockwise by ``rotation_deg`` onto a canvas
    that holds all of it.

    Attributes:
        image: (H', W'[, C]) warped pixels, 0 outside the original.
        valid: (H', W') bool, True where the canvas holds original pixels; None when the
            rotation is 0 (nothing outside the image).
        from_original: 3×3 affine, original px → warped px.
    """

    image: NDArray[np.generic]
    valid: NDArray[np.bool_] | None
    from_original: Matrix
    rotation_deg: float
    scale: float = 1.0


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


def resize_image(image: NDArray[np.generic], scale: float,
                 min_side_px: int = 8) -> tuple[NDArray[np.generic], Matrix]:
    """``image`` resized by ``scale`` (area-averaged when shrinking, bilinear when enlarging;
    sides at least ``min_side_px``), and original px → resized px (exact per axis: the
    sizes are rounded to whole pixels)."""
    height, width = image.shape[:2]
    new_w = max(round(width * scale), min_side_px)
    new_h = max(round(height * scale), min_side_px)
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    out = cv2.resize(np.asarray(image), (new_w, new_h), interpolation=interp)
    return out, np.diag([new_w / width, new_h / height, 1.0])


def rotate_image(image: NDArray[np.generic], rotation_deg: float,
                 scale: float = 1.0) -> RotatedImage:
    """Resize ``image`` by ``scale`` and turn it clockwise by ``rotation_deg`` (bilinear),
    growing the canvas."""
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale {scale} must be a positive number")
    angle = rotation_deg % 360.0
    sized, m_scale = (image, np.eye(3)) if abs(scale - 1.0) < 1e-9 else resize_image(image, scale)
    if angle < 1e-6 or 360.0 - angle < 1e-6:
        return RotatedImage(sized, None, m_scale, 0.0, scale)
    height, width = sized.shape[:2]
    m, new_w, new_h = rotation_matrix(width, height, angle)
    mi = corner_to_index(m)[:2]
    out = cv2.warpAffine(np.asarray(sized), mi, (new_w, new_h), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    ones = np.ones((height, width), np.uint8)
    valid = cv2.warpAffine(ones, mi, (new_w, new_h), flags=cv2.INTER_NEAREST,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    return RotatedImage(out, valid, m @ m_scale, angle, scale)


@dataclass(frozen=True)
class Hypothesis:
    """What one hypothesis gave."""

    rotation_deg: float
    matches: int
    inliers: int
    scale: float = 1.0


def camera_tilt(pitch_deg: float, roll_deg: float) -> Matrix:
    """(3, 3) rotation of a camera's rays, nadir camera → a camera whose optical axis is tilted
    ``pitch_deg`` toward the frame's top edge and ``roll_deg`` toward its right edge (pitch
    first; x right, y down, z along the optical axis)."""
    p, r = math.radians(pitch_deg), math.radians(roll_deg)
    rx = np.array([[1, 0, 0], [0, math.cos(p), math.sin(p)], [0, -math.sin(p), math.cos(p)]])
    ry = np.array([[math.cos(r), 0, -math.sin(r)], [0, 1, 0], [math.sin(r), 0, math.cos(r)]])
    out: Matrix = rx @ ry
    return out


MAX_TILT_DEG = 45.0


def off_nadir_deg(pitch_deg: float, roll_deg: float) -> float:
    """Angle between the optical axis of ``camera_tilt`` and the nadir (deg)."""
    return math.degrees(math.acos(min(1.0, float(camera_tilt(pitch_deg, roll_deg)[2, 2]))))


def tilt_problem(pitch_deg: float | None, roll_deg: float | None) -> str | None:
    """Why a camera attitude cannot be rectified (not finite, or beyond ``MAX_TILT_DEG`` off
    nadir); None when it can. A missing angle is 0."""
    p, r = pitch_deg or 0.0, roll_deg or 0.0
    if not (math.isfinite(p) and math.isfinite(r)):
        return "pitch_deg and roll_deg must be finite"
    off = off_nadir_deg(p, r)
    if off > MAX_TILT_DEG:
        return (f"pitch_deg {p:g}/roll_deg {r:g} put the camera {off:.0f}° off nadir; at most "
                f"{MAX_TILT_DEG:g}° is supported")
    return None


def rectify_image(image: NDArray[np.generic], hfov_deg: float, pitch_deg: float,
                  roll_deg: float) -> RotatedImage:
    """An oblique frame as a nadir camera at the same place would see it (bilinear, onto a
    canvas that holds all of it): the homography K·Rᵀ·K⁻¹ of ``camera_tilt``, with the
    principal point at the frame's centre and the focal length from ``hfov_deg``. The nadir
    view has one ground sample distance everywhere, the one the frame has at its centre when
    pointed straight down.

    Raises ``ValueError`` beyond ``MAX_TILT_DEG`` off nadir (the far edge nears the horizon)."""
    height, width = image.shape[:2]
    problem = tilt_problem(pitch_deg, roll_deg)
    if problem:
        raise ValueError(problem)
    focal = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
    k = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]], np.float64)
    h = k @ camera_tilt(pitch_deg, roll_deg).T @ np.linalg.inv(k)
    corners = np.array([[0, 0, 1], [width, 0, 1], [width, height, 1], [0, height, 1]],
                       np.float64) @ h.T
    xy = corners[:, :2] / corners[:, 2:]
    lo = np.floor(xy.min(axis=0))
    new_w, new_h = (int(v) for v in np.ceil(xy.max(axis=0) - lo))
    m = np.array([[1, 0, -lo[0]], [0, 1, -lo[1]], [0, 0, 1]], np.float64) @ h
    m = m / m[2, 2]
    mi = corner_to_index(m)
    out = cv2.warpPerspective(np.asarray(image), mi, (new_w, new_h), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    valid = cv2.warpPerspective(np.ones((height, width), np.uint8), mi, (new_w, new_h),
                                flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=0).astype(bool)
    return RotatedImage(out, valid, m, 0.0, 1.0)
