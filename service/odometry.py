"""Flight odometry: consecutive frames of a flight registered to each other
(``models.odometry``), the step turned into metres east/north with the earlier frame's heading and
ground sample distance, as the record stored with the later frame's fix (its ``odometry`` field,
read by ``service.trajectory``).

The earlier frame's geometry comes from its own fix when it has one (heading and GSD from the
homography: tight) and from its telemetry otherwise (heading, altitude and field of view).

Two ways to register a pair:
- ``odometry_step`` (before the new frame is localized): SIFT on both frames under one
  radiometric stretch; its step also predicts where the new frame lies (``predicted_homography``);
- ``engine_step`` (after it): the keypoints the localization engine found on both frames
  (``Fix.frame_features``) matched with each other, so a tracked frame costs no extraction
  beyond its localization. The new frame's placement is then predicted from the previous
  step at constant velocity (``extrapolated_motion``).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.errors import ImageInputError
from models.odometry import (
    FrameFeatures,
    FrameMotion,
    OdometryConfig,
    frame_features,
    ground_displacement,
    gsd_from_range,
    motion_between,
    stretch_of,
)

log = logging.getLogger(__name__)

FIX_HEADING_SIGMA_DEG = 1.0
TELEMETRY_HEADING_SIGMA_DEG = 2.0
FIX_GSD_REL_SIGMA = 0.02
TELEMETRY_GSD_REL_SIGMA = 0.03
GSD_STEP_REL_SIGMA = 0.01  # what one measured scale change adds to a carried GSD's σ
DEFAULT_ODOMETRY = OdometryConfig()
FEATURES_KEY = "_frame_features"
"""Where the fix dictionary of a flight's frame (batch or live) carries the engine's
``Features`` until ``service.sequence`` takes them out (never stored or served)."""
MAX_EXTRAPOLATION = 2.0  # a step is extrapolated over at most this many times its own interval


@dataclass(frozen=True)
class Geometry:
    """A frame's heading (deg clockwise from north) and ground sample distance (m/px), 1-σ."""

    heading_deg: float
    heading_sigma_deg: float
    gsd_m: float
    gsd_rel_sigma: float
    heading_source: str = "telemetry"  # or "fix": the verified homography's


@dataclass(frozen=True)
class SequenceFrame:
    """What the odometry keeps of a flight's latest frame: its pixels (grey), geometry, and
    its verified fix's homography (frame px → ``reference`` working px), when it has one."""

    frame_id: str
    image: NDArray[Any]
    geometry: Geometry | None
    homography_px: NDArray[np.float64] | None = None
    reference: str | None = None
    features: FrameFeatures | None = None  # from the last pair, reused while its stretch fits
    t: float | None = None  # its time stamp, s
    step: dict[str, Any] | None = None  # the verified odometry record that reached it
    step_dt_s: float | None = None  # the time that step spans, s
    hfov_deg: float | None = None  # the camera's horizontal field of view (its telemetry)
    telemetry_gsd_m: float | None = None  # the GSD its own range telemetry gives
    inliers: int | None = None  # its verified fix's keypoint inliers

    @classmethod
    def of(cls, frame_id: str, image: NDArray[Any], fix: dict[str, Any],
           telemetry: dict[str, Any], features: FrameFeatures | None = None, *,
           t: float | None = None, previous: SequenceFrame | None = None,
           range_measured: bool = True) -> SequenceFrame:
        """The frame with what its fix and telemetry say about it (``fix["odometry"]`` the
        step from ``previous``, when there is one). ``range_measured`` False: the telemetry's
        ``altitude_m`` was carried from ``previous``, not measured on this frame."""
        h_px = fix.get("homography_px") if fix.get("status") == "ok" else None
        record = fix.get("odometry")
        verified = record is not None and "matrix" in record
        dt = (t - previous.t if verified and previous is not None and previous.t is not None
              and t is not None else None)
        carried = carried_gsd(previous, record) if dt is not None and previous else None
        if carried is not None and not range_measured:
            telemetry = {k: v for k, v in telemetry.items() if k != "altitude_m"}
        geometry = frame_geometry(fix, telemetry, int(image.shape[1]), carried)
        return cls(frame_id, grey(image), geometry,
                   None if h_px is None else np.array(h_px, np.float64), fix.get("reference"),
                   features, t, record if dt is not None else None, dt,
                   _positive(telemetry.get("hfov_deg")),
                   telemetry_gsd(telemetry, int(image.shape[1])) if range_measured else None,
                   frame_inliers(fix) if h_px is not None else None)


def frame_inliers(fix: dict[str, Any]) -> int | None:
    """The keypoint inliers of ``fix`` over its whole frame: a fix from the middle of a
    tracked frame (``diagnostics.tracked.window``) counts at its share of the frame; None for
    a dense placement (its ``inliers`` count agreeing subwindows)."""
    diagnostics = fix.get("diagnostics") or {}
    if not fix.get("inliers") or "dense" in diagnostics:
        return None
    window = (diagnostics.get("tracked") or {}).get("window") or {}
    share = float(window["share"]) if window.get("used") and window.get("share") else 1.0
    return round(int(fix["inliers"]) / share)


def _positive(v: Any) -> float | None:
    return float(v) if v is not None and math.isfinite(float(v)) and float(v) > 0 else None


def grey(image: NDArray[Any]) -> NDArray[Any]:
    """(H, W[, C]) → (H, W): the mean of the colour bands (dtype kept for integer frames)."""
    if image.ndim == 2:
        return image
    return image[..., :3].mean(axis=2).astype(image.dtype if image.dtype.kind in "ui"
                                               else np.float32)


def carried_gsd(previous: SequenceFrame, record: dict[str, Any] | None,
                ) -> tuple[tuple[float, float], float | None] | None:
    """((GSD m, relative σ), the previous telemetry GSD m) of a frame from the previous
    frame's and the verified step's scale change (one new pixel covers ``scale`` previous
    pixels), with ``GSD_STEP_REL_SIGMA`` added per step; None without both."""
    geo = previous.geometry
    if geo is None or record is None or not record.get("scale"):
        return None
    scale = float(record["scale"])
    own = None if previous.telemetry_gsd_m is None else previous.telemetry_gsd_m * scale
    return (geo.gsd_m * scale, math.hypot(geo.gsd_rel_sigma, GSD_STEP_REL_SIGMA)), own


def fused_gsd(telemetry: tuple[float, float] | None, carried: tuple[float, float] | None,
              previous_telemetry_m: float | None = None) -> tuple[float, float] | None:
    """The GSD (m, relative σ) from the telemetry's range and the one carried through the
    image's scale change, averaged in log space by inverse variance.

    A telemetry GSD more than 3σ from the carried one is left out: a laser range that hit
    another surface than the one the image shows (a gap in a canopy), not a change of height,
    which the image's scale would show. Unless it agrees with the previous frame's telemetry
    GSD carried the same way (``previous_telemetry_m``, already scaled): two ranges in a row
    that agree with each other say the carried value is the wrong one, and replace it."""
    if telemetry is None or carried is None:
        return telemetry or carried
    (g_t, s_t), (g_c, s_c) = telemetry, carried
    if abs(math.log(g_t / g_c)) > 3.0 * math.hypot(s_t, s_c):
        gate = 3.0 * math.hypot(s_t, s_t, GSD_STEP_REL_SIGMA)
        if previous_telemetry_m is not None and abs(math.log(g_t / previous_telemetry_m)) <= gate:
            return telemetry
        return carried
    w_t, w_c = 1.0 / s_t ** 2, 1.0 / s_c ** 2
    log_g = (w_t * math.log(g_t) + w_c * math.log(g_c)) / (w_t + w_c)
    return math.exp(log_g), 1.0 / math.sqrt(w_t + w_c)


def telemetry_gsd(prior: dict[str, Any] | None, width_px: int) -> float | None:
    """The GSD (m) the telemetry's range and field of view give; None without both."""
    p = prior or {}
    if not (p.get("altitude_m") and p.get("hfov_deg")):
        return None
    return gsd_from_range(width_px, float(p["altitude_m"]), float(p["hfov_deg"]))


def frame_geometry(fix: dict[str, Any], prior: dict[str, Any] | None, width_px: int,
                   carried: tuple[tuple[float, float], float | None] | None = None,
                   ) -> Geometry | None:
    """The frame's geometry from its verified fix (``ok``: the homography's heading and scale),
    else from its telemetry (``prior`` fields), its GSD fused with ``carried`` (the previous
    frame's through the measured scale change, ``fused_gsd``); None when neither gives both
    a heading and a scale. A ``low_confidence`` fix's heading and scale are those of a coarse
    search (±10°, ±10 %) and are not used."""
    heading = gsd = None
    h_sigma = g_sigma = 0.0
    source = "telemetry"
    if fix.get("status") == "ok":
        if fix.get("heading_deg") is not None:
            heading, h_sigma = float(fix["heading_deg"]), FIX_HEADING_SIGMA_DEG
            source = "fix"
        if fix.get("frame_gsd_m"):
            gsd, g_sigma = float(fix["frame_gsd_m"]), FIX_GSD_REL_SIGMA
    p = prior or {}
    if heading is None and p.get("heading_deg") is not None:
        heading, h_sigma = float(p["heading_deg"]), TELEMETRY_HEADING_SIGMA_DEG
    if gsd is None:
        g_t = telemetry_gsd(p, width_px)
        own = None if g_t is None else (g_t, TELEMETRY_GSD_REL_SIGMA)
        fused = (fused_gsd(own, carried[0], carried[1]) if carried is not None
                 else own)
        if fused is not None:
            gsd, g_sigma = fused
    if heading is None or gsd is None or not (math.isfinite(heading) and math.isfinite(gsd)):
        return None
    return Geometry(heading % 360.0, h_sigma, gsd, g_sigma, source)


def odometry_step(previous: SequenceFrame, image: NDArray[Any],
                  config: OdometryConfig = DEFAULT_ODOMETRY,
                  ) -> tuple[dict[str, Any], FrameFeatures | None]:
    """The odometry record of ``image`` relative to ``previous`` (the step in metres with its
    covariance, or a ``reason`` when the pair does not verify or has no metric geometry), and
    the new frame's features for the next pair.

    Both frames are stretched alike (one temperature, one grey). The previous frame's features
    are reused while its stretch covers the new frame's range; otherwise the pair gets a joint
    stretch and both are extracted again."""
    t0 = time.perf_counter()
    record: dict[str, Any] = {"from_frame": previous.frame_id}
    new: FrameFeatures | None = None
    try:
        b = grey(image)
        own = stretch_of(b, percentiles=config.percentiles)
        fa = previous.features
        if fa is None or fa.source != "sift" or not fa.stretch.covers(own):
            joint = stretch_of(previous.image, b, percentiles=config.percentiles)
            fa = frame_features(previous.image, joint, config)
        new = frame_features(b, fa.stretch, config)
        motion: FrameMotion | str = motion_between(fa, new, config)
    except ImageInputError as exc:
        motion = str(exc)
    record["ms"] = round((time.perf_counter() - t0) * 1000, 1)
    return _record(previous, motion, record), new


def engine_step(previous: SequenceFrame, features: FrameFeatures,
                config: OdometryConfig = DEFAULT_ODOMETRY) -> dict[str, Any] | None:
    """The odometry record of a frame relative to ``previous`` from both frames' engine
    keypoints (``features.source`` names the extractor); None when ``previous`` has none of
    that source (``odometry_step`` registers the pair instead)."""
    fa = previous.features
    if fa is None or fa.source != features.source:
        return None
    t0 = time.perf_counter()
    motion = motion_between(fa, features, config)
    record: dict[str, Any] = {"from_frame": previous.frame_id, "features": features.source,
                              "ms": round((time.perf_counter() - t0) * 1000, 1)}
    return _record(previous, motion, record)


def _record(previous: SequenceFrame, motion: FrameMotion | str,
            record: dict[str, Any]) -> dict[str, Any]:
    """``record`` completed with the motion, its ground step and covariance (or a reason)."""
    if isinstance(motion, str):
        return {**record, "reason": motion}
    record.update(matrix=[[float(v) for v in row] for row in motion.matrix],
                  shift_px=[round(float(v), 3) for v in motion.shift_px],
                  rotation_deg=round(motion.rotation_deg, 3), scale=round(motion.scale, 5),
                  inliers=motion.inliers, rmse_px=round(motion.rmse_px, 3))
    geo = previous.geometry
    if geo is None:
        return {**record, "reason": "no heading and scale for the previous frame (no fix, "
                                    "no heading_deg/altitude_m/hfov_deg telemetry)"}
    step = ground_displacement(motion, geo.heading_deg, geo.gsd_m,
                               heading_sigma_deg=geo.heading_sigma_deg,
                               gsd_rel_sigma=geo.gsd_rel_sigma)
    cov = np.asarray(step.cov_m2, np.float64)
    return {**record, "d_east_m": round(step.d_east_m, 4), "d_north_m": round(step.d_north_m, 4),
            "cov_m2": [[float(cov[0, 0]), float(cov[0, 1])], [float(cov[1, 0]), float(cov[1, 1])]],
            "heading_deg": round(geo.heading_deg, 3), "heading_source": geo.heading_source,
            "gsd_m": round(geo.gsd_m, 5)}


def extrapolated_motion(previous: SequenceFrame, t: float) -> dict[str, Any] | None:
    """The motion of a frame taken at ``t`` relative to ``previous``, predicted at constant
    velocity and turn rate from the step that reached ``previous`` (shift, rotation and scale
    stretched to the new interval), as a record with ``matrix`` and ``rotation_deg`` for
    ``predicted_homography`` and ``predicted_heading``; None without such a step or when the
    new interval is over ``MAX_EXTRAPOLATION`` times the old one."""
    step, dt = previous.step, previous.step_dt_s
    if step is None or dt is None or dt <= 0 or previous.t is None or t <= previous.t:
        return None
    r = (t - previous.t) / dt
    if r > MAX_EXTRAPOLATION:
        return None
    theta = math.radians(float(step["rotation_deg"]) * r)
    s = float(step["scale"]) ** r
    h, w = previous.image.shape[:2]
    centre = np.array([w / 2, h / 2])
    lin = s * np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    shift = centre + r * np.asarray(step["shift_px"], np.float64) - lin @ centre
    matrix = np.eye(3)
    matrix[:2, :2], matrix[:2, 2] = lin, shift
    return {"matrix": matrix.tolist(), "rotation_deg": math.degrees(theta)}


def predicted_homography(previous: SequenceFrame, record: dict[str, Any],
                         ) -> tuple[str, tuple[tuple[float, ...], ...]] | None:
    """(reference, frame px → its working px) of the new frame: the previous frame's verified
    homography composed with the measured frame-to-frame motion; None without either."""
    if previous.homography_px is None or previous.reference is None or "matrix" not in record:
        return None
    h = previous.homography_px @ np.array(record["matrix"], np.float64)
    h = h / h[2, 2]
    return previous.reference, tuple(tuple(float(v) for v in row) for row in h)


def predicted_heading(previous: SequenceFrame, record: dict[str, Any]) -> float | None:
    """The new frame's heading as the previous frame's plus the measured rotation."""
    if previous.geometry is None or record.get("rotation_deg") is None:
        return None
    return (previous.geometry.heading_deg + float(record["rotation_deg"])) % 360.0


def carried_camera(previous: SequenceFrame, record: dict[str, Any], width_px: int,
                   ) -> dict[str, float]:
    """``altitude_m`` and ``hfov_deg`` of the new frame (``width_px`` wide) from the previous
    frame's GSD moved by the motion's scale and its camera's field of view, for a frame that
    has no such telemetry; empty without a previous geometry, field of view or motion."""
    geo, hfov = previous.geometry, previous.hfov_deg
    if geo is None or hfov is None or "matrix" not in record:
        return {}
    m = np.asarray(record["matrix"], np.float64)
    scale = float(record.get("scale") or math.sqrt(abs(np.linalg.det(m[:2, :2] / m[2, 2]))))
    if not (math.isfinite(scale) and scale > 0):
        return {}
    gsd = geo.gsd_m * scale  # one new pixel covers `scale` previous pixels
    return {"altitude_m": gsd * width_px / (2.0 * math.tan(math.radians(hfov) / 2.0)),
            "hfov_deg": hfov}
