"""Frame-to-frame visual odometry: the motion of one frame relative to the previous one.

``frame_motion(a, b)`` registers two overlapping frames of the same camera and modality: a
joint radiometric stretch (the same temperature maps to the same grey in both), SIFT on a
downscaled copy (``OdometryConfig.scale``), mutual nearest neighbours with a ratio test, USAC
MAGSAC++ with a least-squares refit (``models.homography``). ``ground_displacement`` turns the
pixel motion into metres east/north with the frame's heading and ground sample distance.

Conventions: pixel coordinates x = column (right), y = row (down), origin at the top-left
pixel *corner*; a frame's centre is (W/2, H/2). A heading is the direction the frame's top
edge faces, degrees clockwise from north.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from models.errors import ImageInputError
from models.homography import (
    HomographyConfig,
    estimate_homography,
    jacobian,
    residuals_px,
    similarity_normaliser,
)
from models.keypoints import DetectorConfig, detect
from models.match import MatchConfig, match_features
from models.types import Features

log = logging.getLogger(__name__)
MIN_SIDE_PX = 32
_SAMPLE = 200_000  # pixels used for the percentiles of the joint stretch


class DenseModel(Protocol):
    """What ``frame_motion`` needs from an LLFE model (``models.runtime.LLFEModel``)."""

    def dense(self, image01: NDArray[np.float32]) -> tuple[NDArray[np.float32],
                                                           NDArray[np.float32]]: ...


@dataclass(frozen=True)
class OdometryConfig:
    """Frame-to-frame registration settings.

    Attributes:
        scale: features are found on the frames resized by this factor (0.5: 640×512 → 320×256),
            but never narrower than ``min_width_px``.
        sift_contrast: SIFT's contrast threshold (OpenCV's default is 0.04; thermal frames are
            low in contrast).
        max_keypoints: feature budget per frame.
        ratio: ratio test of the matcher (≥ 1 disables it).
        percentiles: (low, high) percentiles of the joint stretch of non-8-bit frames.
        homography: RANSAC settings (thresholds in full-resolution pixels).
        max_scale_change: pairs whose pixel size ratio is outside [1/x, x] are refused.
        jackknife_cells: the inliers are grouped in a cells × cells grid over frame b for the
            delete-one-cell jackknife of the shift covariance.
    """

    scale: float = 0.5
    min_width_px: int = 320
    sift_contrast: float = 0.02
    max_keypoints: int = 1000
    ratio: float = 0.9
    percentiles: tuple[float, float] = (1.0, 99.0)
    homography: HomographyConfig = field(default_factory=HomographyConfig)
    max_scale_change: float = 1.5
    jackknife_cells: int = 4


@dataclass(frozen=True)
class FrameMotion:
    """Frame b relative to frame a, in a's pixels.

    Attributes:
        matrix: (3, 3) homography mapping b's pixels to a's pixels.
        shift_px: (2,) where b's centre lands in a minus a's centre (x right, y down).
        rotation_deg: b's rotation relative to a, clockwise positive (b's top edge faces this
            many degrees clockwise from a's top edge; b's heading = a's heading + this).
        scale: size of one of b's pixels in a's pixels (at b's centre).
        shift_cov_px2: (2, 2) covariance of ``shift_px`` (px²): the larger of a
            delete-one-cell jackknife over the inliers and the least-squares covariance
            σ²(JᵀJ)⁻¹ from the inlier residuals.
        inliers: number of RANSAC inliers.
        rmse_px: RMS inlier residual in a's pixels.
    """

    matrix: NDArray[np.float64]
    shift_px: NDArray[np.float64]
    rotation_deg: float
    scale: float
    shift_cov_px2: NDArray[np.float64]
    inliers: int
    rmse_px: float


@dataclass(frozen=True)
class GroundStep:
    """Ground displacement of frame b's centre relative to frame a's centre.

    Attributes:
        d_east_m: metres east.
        d_north_m: metres north.
        cov_m2: (2, 2) covariance of (east, north), m².
    """

    d_east_m: float
    d_north_m: float
    cov_m2: NDArray[np.float64]


def gsd_from_range(width_px: int, range_m: float, hfov_deg: float) -> float:
    """Ground sample distance (m/px) of a nadir frame: footprint width / pixels."""
    return 2.0 * range_m * math.tan(math.radians(hfov_deg) / 2.0) / width_px


@dataclass(frozen=True)
class Stretch:
    """A linear radiometric stretch: ``low`` → 0, ``high`` → 1 (clipped)."""

    low: float
    high: float

    def apply(self, x: NDArray[np.generic]) -> NDArray[np.float32]:
        """(H, W) any dtype → float32 in [0, 1]; non-finite pixels become 0."""
        f = np.asarray(x, np.float32)
        span = self.high - self.low if self.high > self.low else 1.0
        f = np.nan_to_num(f, nan=self.low, posinf=self.low, neginf=self.low)
        return np.clip((f - self.low) / span, 0, 1).astype(np.float32)

    def covers(self, other: Stretch, tolerance: float = 0.25) -> bool:
        """``other``'s range lies within this one widened by ``tolerance`` of its span: frames
        stretched either way see (nearly) the same greys."""
        margin = tolerance * max(self.high - self.low, 1e-6)
        return self.low - margin <= other.low and other.high <= self.high + margin


def stretch_of(*frames: NDArray[np.generic], percentiles: tuple[float, float] = (1.0, 99.0),
               ) -> Stretch:
    """The stretch between the ``percentiles`` of the finite pixels of all ``frames``
    together, so that one temperature maps to one grey in each of them."""
    parts = [np.asarray(f, np.float32).ravel() for f in frames]
    values = np.concatenate([v[np.isfinite(v)] for v in parts])
    if values.size > _SAMPLE:
        values = values[:: values.size // _SAMPLE]
    if values.size == 0:
        return Stretch(0.0, 1.0)
    low, high = np.percentile(values, percentiles)
    return Stretch(float(low), float(high))


def joint_stretch(a: NDArray[np.generic], b: NDArray[np.generic],
                  percentiles: tuple[float, float] = (1.0, 99.0),
                  ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Two (H, W) frames → float32 in [0, 1] with one stretch for both.

    Any dtype (a low-contrast 8-bit thermal frame as much as a raw 16-bit one) is stretched
    between the ``percentiles`` of the finite pixels of both frames together, so one
    temperature maps to one grey.
    Non-finite pixels become 0; a constant pair maps to zeros.
    """
    fa, fb = np.asarray(a, np.float32), np.asarray(b, np.float32)
    if not (np.isfinite(fa).any() or np.isfinite(fb).any()):
        return np.zeros_like(fa), np.zeros_like(fb)
    stretch = stretch_of(fa, fb, percentiles=percentiles)
    return stretch.apply(fa), stretch.apply(fb)


@dataclass(frozen=True)
class FrameFeatures:
    """A frame's odometry features under ``stretch`` (kept for the next pair of a sequence).
    ``source`` names what found them: ``"sift"`` (``frame_features``) or the name of the
    extractor whose keypoints they are (e.g. the localization engine's model); only features
    of one source are matched with each other."""

    features: Features
    stretch: Stretch
    shape: tuple[int, int]
    source: str = "sift"


def frame_features(frame: NDArray[np.generic], stretch: Stretch,
                   config: OdometryConfig = OdometryConfig(), *,
                   model: DenseModel | None = None) -> FrameFeatures:
    """Features of one (H, W) frame under ``stretch`` (``ImageInputError`` when unusable)."""
    arr = np.asarray(frame)
    _check_frame(arr, "frame")
    return FrameFeatures(_features(stretch.apply(arr), config, model), stretch,
                         (int(arr.shape[0]), int(arr.shape[1])),
                         "sift" if model is None else "llfe")


def motion_between(fa: FrameFeatures, fb: FrameFeatures,
                   config: OdometryConfig = OdometryConfig()) -> FrameMotion | str:
    """Motion of frame b relative to frame a from their features (taken under one stretch),
    or the reason the pair does not verify."""
    a, b = fa.features, fb.features
    if min(len(a), len(b)) < config.homography.min_inliers:
        return f"featureless: {len(a)} and {len(b)} keypoints"
    matches = match_features(b, a, MatchConfig(ratio=config.ratio))
    pb = b.xy[matches.index0].astype(np.float64)
    pa = a.xy[matches.index1].astype(np.float64)
    found = estimate_homography(pb, pa, config.homography)
    if found.matrix is None:
        return found.reason
    return _motion(found.matrix, pb[found.inliers], pa[found.inliers], fb.shape, fa.shape,
                   config)


def _resized(image01: NDArray[np.float32], scale: float) -> NDArray[np.float32]:
    if scale == 1.0:
        return image01
    h, w = image01.shape
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return np.asarray(cv2.resize(image01, size, interpolation=cv2.INTER_AREA), np.float32)


def _features(image01: NDArray[np.float32], config: OdometryConfig,
              model: DenseModel | None) -> Features:
    """Keypoints (full-resolution pixel-corner coordinates) and unit descriptors."""
    h, w = image01.shape
    small = _resized(image01, min(1.0, max(config.scale, config.min_width_px / w)))
    fx, fy = small.shape[1] / w, small.shape[0] / h
    if model is not None:
        desc, heat = model.dense(small)
        f = detect(desc, heat, DetectorConfig(max_keypoints=config.max_keypoints))
        xy = (f.xy / np.array([fx, fy], np.float32)).astype(np.float32)
        return Features(xy, f.scores, f.descriptors, (w, h))
    sift = cv2.SIFT_create(nfeatures=config.max_keypoints,  # type: ignore[attr-defined]
                           contrastThreshold=config.sift_contrast)
    kps, desc = sift.detectAndCompute((small * 255).astype(np.uint8), None)
    if not kps or desc is None:
        return Features.empty(128, (w, h))
    xy = (np.array([k.pt for k in kps], np.float32) + 0.5) / np.array([fx, fy], np.float32)
    d = desc.astype(np.float32)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return Features(xy, np.ones(len(kps), np.float32), d, (w, h))


def _check_frame(x: NDArray[np.generic], name: str) -> None:
    if x.ndim != 2 or min(x.shape) < MIN_SIDE_PX:
        raise ImageInputError(f"frame {name} must be a 2-D array with sides >= {MIN_SIDE_PX} "
                              f"px, got shape {x.shape}")


def _point_jacobian(matrix: NDArray[np.float64], x: NDArray[np.float64],
                    y: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 2, 8) derivative of the mapped points w.r.t. the 8 parameters (h₃₃ = 1)."""
    w = matrix[2, 0] * x + matrix[2, 1] * y + matrix[2, 2]
    u = (matrix[0, 0] * x + matrix[0, 1] * y + matrix[0, 2]) / w
    v = (matrix[1, 0] * x + matrix[1, 1] * y + matrix[1, 2]) / w
    z, one = np.zeros_like(x), np.ones_like(x)
    du = np.stack([x, y, one, z, z, z, -u * x, -u * y], axis=1) / w[:, None]
    dv = np.stack([z, z, z, x, y, one, -v * x, -v * y], axis=1) / w[:, None]
    return np.stack([du, dv], axis=1)


def _lsq_cov(matrix: NDArray[np.float64], pb: NDArray[np.float64], res2: float,
             centre: NDArray[np.float64]) -> NDArray[np.float64]:
    """σ²·Jc(JᵀJ)⁻¹Jcᵀ: least-squares covariance of the mapped centre, σ² from residuals."""
    m = matrix / matrix[2, 2]
    jac = _point_jacobian(m, pb[:, 0], pb[:, 1]).reshape(-1, 8)
    dof = max(jac.shape[0] - 8, 1)
    sigma2 = res2 / dof
    info_inv = np.linalg.pinv(jac.T @ jac)
    jc = _point_jacobian(m, centre[:1], centre[1:])[0]
    out: NDArray[np.float64] = sigma2 * jc @ info_inv @ jc.T
    return out


def _map_centre(matrix: NDArray[np.float64], centre: NDArray[np.float64]) -> NDArray[np.float64]:
    p = matrix @ np.array([centre[0], centre[1], 1.0])
    out: NDArray[np.float64] = p[:2] / p[2]
    return out


def _apply(t: NDArray[np.float64], pts: NDArray[np.float64]) -> NDArray[np.float64]:
    out: NDArray[np.float64] = pts @ t[:2, :2].T + t[:2, 2]
    return out


def _jackknife_cov(matrix: NDArray[np.float64], pb: NDArray[np.float64],
                   pa: NDArray[np.float64], centre: NDArray[np.float64],
                   size: tuple[int, int], cells: int) -> NDArray[np.float64] | None:
    """Delete-one-cell jackknife covariance of the mapped centre (spatially correlated
    residuals, e.g. parallax of a 3-D scene); None with fewer than 4 usable cells.

    Each delete-one-cell homography is the Gauss-Newton step from ``matrix`` without that
    cell's points (the least-squares refit to first order), in normalised coordinates."""
    w, h = size
    cx = np.clip((pb[:, 0] / w * cells).astype(int), 0, cells - 1)
    cy = np.clip((pb[:, 1] / h * cells).astype(int), 0, cells - 1)
    occupied, cell = np.unique(cy * cells + cx, return_inverse=True)
    counts = np.bincount(cell, minlength=len(occupied))
    usable = np.flatnonzero(len(pb) - counts >= 8)
    if occupied.size < 4 or usable.size < 4:
        return None
    tb, ta = similarity_normaliser(pb), similarity_normaliser(pa)
    m = ta @ (matrix / matrix[2, 2]) @ np.linalg.inv(tb)
    m = m / m[2, 2]
    xb, xa = _apply(tb, pb), _apply(ta, pa)
    jac = _point_jacobian(m, xb[:, 0], xb[:, 1])  # (N, 2, 8)
    p = xb @ m[:2, :2].T + m[:2, 2]
    res = xa - p / (xb @ m[2, :2] + m[2, 2])[:, None]
    onehot = (cell[None, :] == np.arange(len(occupied))[:, None]).astype(np.float64)
    info = (onehot @ np.einsum("nki,nkj->nij", jac, jac).reshape(len(pb), 64)).reshape(-1, 8, 8)
    grad = onehot @ np.einsum("nki,nk->ni", jac, res)
    c = _apply(tb, centre[None])[0]
    jc = _point_jacobian(m, c[:1], c[1:])[0]  # (2, 8)
    try:
        steps = np.linalg.solve(info.sum(0)[None] - info[usable],
                                (grad.sum(0)[None] - grad[usable])[..., None])[..., 0]
    except np.linalg.LinAlgError:  # a cell holds the only points fixing some parameter
        return None
    g = len(steps)
    shifts = steps @ jc.T / ta[0, 0]  # back to frame a's pixels
    d = shifts - shifts.mean(axis=0)
    out: NDArray[np.float64] = (g - 1) / g * d.T @ d
    return out


def _shift_cov(matrix: NDArray[np.float64], pb: NDArray[np.float64], pa: NDArray[np.float64],
               size_b: tuple[int, int], cells: int) -> tuple[NDArray[np.float64], float]:
    """Covariance of b's mapped centre (px²) and the inlier RMSE (px)."""
    centre = np.array([size_b[0] / 2, size_b[1] / 2], np.float64)
    res = residuals_px(matrix, pb, pa)
    lsq = _lsq_cov(matrix, pb, float(np.sum(res ** 2)), centre)
    jack = _jackknife_cov(matrix, pb, pa, centre, size_b, cells)
    cov = lsq if jack is None or np.trace(jack) < np.trace(lsq) else jack
    return 0.5 * (cov + cov.T), float(np.sqrt(np.mean(res ** 2)))


def frame_motion(a: NDArray[np.generic], b: NDArray[np.generic],
                 config: OdometryConfig = OdometryConfig(), *,
                 model: DenseModel | None = None) -> FrameMotion | str:
    """Motion of frame b relative to frame a, or the reason the pair does not verify.

    Args:
        a, b: (H, W) frames of one camera, any numeric dtype (uint8, raw uint16, float).
        config: registration settings.
        model: an LLFE model for the features instead of SIFT (``models.runtime.load_model``).

    Raises:
        ImageInputError: a frame is not 2-D or has a side under ``MIN_SIDE_PX``.
    """
    arr_a, arr_b = np.asarray(a), np.asarray(b)
    _check_frame(arr_a, "a")
    _check_frame(arr_b, "b")
    stretch = stretch_of(arr_a, arr_b, percentiles=config.percentiles)
    fa = frame_features(arr_a, stretch, config, model=model)
    fb = frame_features(arr_b, stretch, config, model=model)
    return motion_between(fa, fb, config)


def _motion(matrix: NDArray[np.float64], pb: NDArray[np.float64], pa: NDArray[np.float64],
            shape_b: tuple[int, ...], shape_a: tuple[int, ...],
            config: OdometryConfig) -> FrameMotion | str:
    """FrameMotion of a verified homography b → a, or why it is implausible."""
    size_b = (int(shape_b[1]), int(shape_b[0]))
    centre_b = np.array([size_b[0] / 2, size_b[1] / 2])
    jac = jacobian(matrix, float(centre_b[0]), float(centre_b[1]))
    det = float(np.linalg.det(jac))
    if det <= 0:
        return "degenerate: the homography mirrors the frame"
    scale = math.sqrt(det)
    if not 1 / config.max_scale_change <= scale <= config.max_scale_change:
        return f"implausible scale change {scale:.2f} between consecutive frames"
    cov, rmse = _shift_cov(matrix, pb, pa, size_b, config.jackknife_cells)
    shift = _map_centre(matrix, centre_b) - np.array([shape_a[1] / 2, shape_a[0] / 2])
    rotation = math.degrees(math.atan2(jac[1, 0], jac[0, 0]))
    log.debug("frame motion: shift %s px, rotation %.2f°, scale %.3f, %d inliers",
              np.round(shift, 1), rotation, scale, len(pb))
    return FrameMotion(matrix, shift, rotation, scale, cov, len(pb), rmse)


def ground_displacement(motion: FrameMotion, heading_deg: float, gsd_m: float, *,
                        heading_sigma_deg: float, gsd_rel_sigma: float) -> GroundStep:
    """Ground displacement (m east, north) of b's centre relative to a's centre.

    Args:
        motion: ``frame_motion(a, b)``.
        heading_deg: a's heading (its top edge faces this many degrees clockwise from north).
        gsd_m: a's ground sample distance, metres per pixel.
        heading_sigma_deg: 1σ of ``heading_deg``: a spread perpendicular to the step, ∝ its
            length.
        gsd_rel_sigma: relative 1σ of ``gsd_m``: a spread along the step, ∝ its length.
    """
    h = math.radians(heading_deg)
    c, s = math.cos(h), math.sin(h)
    # image right → (cos h, −sin h) east/north, image down → (−sin h, −cos h)
    lin = gsd_m * np.array([[c, -s], [-s, -c]])
    d = lin @ np.asarray(motion.shift_px, np.float64)
    perp = np.array([d[1], -d[0]])  # ∂d/∂heading (rad)
    cov = (lin @ motion.shift_cov_px2 @ lin.T
           + math.radians(heading_sigma_deg) ** 2 * np.outer(perp, perp)
           + gsd_rel_sigma ** 2 * np.outer(d, d))
    return GroundStep(float(d[0]), float(d[1]), cov)
