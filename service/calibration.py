"""A camera's heading offset (boresight), calibrated from the stretch of a flight with GNSS.

The odometry turns each frame's image motion into metres east/north with the frame's
heading. Where that heading is the telemetry's (a gimbal or body yaw) and the image's top
edge faces a little elsewhere — a camera mounted with a yaw misalignment, a gimbal yaw that
is not the image's — every step is turned by the same angle, and the track drifts sideways
by sin(angle) of the distance flown. Over frames whose telemetry also has GNSS-grade
positions, the odometry's steps and the GNSS steps between the same frames show that angle.
``GET /trajectory`` reports it (``heading_offset``); a flight uploaded with
``heading_offset_deg`` adds it to every telemetry heading. Without one, a flight uses its own
once it is known to ``AUTO_OFFSET_MAX_SIGMA_DEG`` (``flight_offset``): later frames' headings
get it (``service.sequence``), and the track turns the steps measured before by it
(``turned_step``), so a flight that loses GNSS does not drift by the offset. An upload's
``heading_offset_deg`` (0 included) is used as it is, throughout.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pyproj
from numpy.typing import NDArray

from service.headings import turn

GNSS_GRADE_SIGMA_M = 10.0  # a telemetry position this good is GNSS (and always enters the track)
AUTO_OFFSET_MAX_SIGMA_DEG = 1.0  # a flight's own offset is used once this certain
MIN_CALIBRATION_STEPS = 3
MIN_CALIBRATION_BASELINE_M = 30.0
OUTLIER_DEG = 10.0  # a step this far from the others' median angle is left out
_GEOD = pyproj.Geod(ellps="WGS84")


def heading_offset(fixes: Sequence[dict[str, Any]],
                   gnss_sigma_m: float = GNSS_GRADE_SIGMA_M) -> dict[str, Any] | None:
    """The camera's heading offset a flight shows: the angle (deg, clockwise) that turns its
    odometry steps onto the steps of its GNSS-grade telemetry (σ ≤ ``gnss_sigma_m``) between
    the same frames, over steps measured with a telemetry heading (not a fix's). A step whose
    heading already had an offset added (its ``heading_offset_deg``) counts with it, so the
    result is always the offset from the raw telemetry heading.

    The offset, added to the telemetry's heading (``heading_offset_deg``), is the heading of the
    frame's top edge: a camera's yaw misalignment, or a gimbal yaw that is not the image's.
    ``fixes`` are a flight's stored fix dictionaries in time order. Steps far from the others
    are left out (``_consistent``). None with fewer than ``MIN_CALIBRATION_STEPS`` such steps
    or under ``MIN_CALIBRATION_BASELINE_M`` of them."""
    by_id = {str(f.get("frame_id")): f for f in fixes}
    ends, steps = [], []
    for f in fixes:
        step = f.get("odometry") or {}
        before = by_id.get(str(step.get("from_frame")))
        if ("d_east_m" not in step or step.get("heading_source") != "telemetry"
                or before is None):
            continue
        a, b = _gnss(before, gnss_sigma_m), _gnss(f, gnss_sigma_m)
        if a is not None and b is not None:
            ends.append((*a, *b))
            steps.append(step)
    if len(steps) < MIN_CALIBRATION_STEPS:
        return None
    lat0, lon0, lat1, lon1 = np.array(ends, np.float64).T
    azimuth, _, dist = _GEOD.inv(lon0, lat0, lon1, lat1)
    az = np.radians(np.asarray(azimuth, np.float64))
    g = np.stack([np.sin(az), np.cos(az)], axis=1) * np.asarray(dist, np.float64)[:, None]
    o = np.array([[float(s["d_east_m"]), float(s["d_north_m"])] for s in steps], np.float64)
    turn = np.arctan2(o[:, 0] * g[:, 1] - o[:, 1] * g[:, 0], (o * g).sum(axis=1))  # ccw, o → g
    # a step whose heading already had an offset added: the telemetry's is that much further
    applied = np.radians([float(s.get("heading_offset_deg") or 0.0) for s in steps])
    angles = np.angle(np.exp(1j * (applied - turn)))
    keep = _consistent(angles)
    angles, dist = angles[keep], np.asarray(dist, np.float64)[keep]
    weights = np.linalg.norm(o[keep], axis=1) * dist
    baseline = float(np.sum(dist))
    if len(angles) < MIN_CALIBRATION_STEPS:
        return None
    if baseline < MIN_CALIBRATION_BASELINE_M or weights.sum() <= 0:
        return None
    w = weights / weights.sum()
    mean = math.atan2(float(w @ np.sin(angles)), float(w @ np.cos(angles)))
    spread = float(np.sqrt(w @ np.angle(np.exp(1j * (angles - mean))) ** 2))
    n_eff = 1.0 / float(w @ w)
    return {"deg": round(math.degrees(mean), 3),
            "sigma_deg": round(math.degrees(spread / math.sqrt(max(n_eff - 1.0, 1.0))), 3),
            "steps": len(angles), "baseline_m": round(baseline, 1)}


def _consistent(angles: NDArray[np.float64]) -> NDArray[np.bool_]:
    """The steps whose angle is within ``OUTLIER_DEG`` or 4 robust σ (MAD) of the median: a
    GNSS jump or a mismatched pair turns one step by tens of degrees."""
    med = float(np.median(angles))
    dev = np.abs(np.angle(np.exp(1j * (angles - med))))
    limit = max(math.radians(OUTLIER_DEG), 4 * 1.4826 * float(np.median(dev)))
    out: NDArray[np.bool_] = dev <= limit
    return out


def _gnss(fix: dict[str, Any], sigma_m: float) -> tuple[float, float] | None:
    """(lat, lon) of the frame's own telemetry position when it is GNSS-grade."""
    tel = fix.get("telemetry") or {}
    sigma = tel.get("sigma_m")
    if tel.get("lat") is None or tel.get("lon") is None or sigma is None or sigma > sigma_m:
        return None
    return float(tel["lat"]), float(tel["lon"])


def flight_offset(fixes: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """``heading_offset`` of the flight when its σ is at most ``AUTO_OFFSET_MAX_SIGMA_DEG``."""
    found = heading_offset(fixes)
    if found is None or found["sigma_deg"] > AUTO_OFFSET_MAX_SIGMA_DEG:
        return None
    return found


def turned_step(step: dict[str, Any], offset_deg: float) -> dict[str, Any]:
    """An odometry record as if its telemetry heading had got ``offset_deg`` (it got its own
    ``heading_offset_deg``, else none): the step and its covariance turned clockwise by the
    difference. A step measured with a fix's heading is returned as it is."""
    if step.get("heading_source") != "telemetry" or step.get("d_east_m") is None:
        return step
    angle = offset_deg - float(step.get("heading_offset_deg") or 0.0)
    if abs(angle) < 1e-9:
        return step
    return {**turn(step, angle), "heading_offset_deg": offset_deg}
