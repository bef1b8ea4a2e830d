"""A camera's heading offset (boresight), calibrated from the stretch of a flight with GNSS.

The odometry turns each frame's image motion into metres east/north with the frame's
heading. Where that heading is the telemetry's (a gimbal or body yaw) and the image's top
edge faces a little elsewhere — a camera mounted with a yaw misalignment, a gimbal yaw that
is not the image's — every step is turned by the same angle, and the track drifts sideways
by sin(angle) of the distance flown. Over frames whose telemetry also has GNSS-grade
positions, the odometry's steps and the GNSS steps between the same frames show that angle.
``GET /trajectory`` reports it (``heading_offset``); a flight uploaded with
``heading_offset_deg`` adds it to every telemetry heading.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pyproj

from service.trajectory import GNSS_GRADE_SIGMA_M

MIN_CALIBRATION_STEPS = 3
MIN_CALIBRATION_BASELINE_M = 30.0
_GEOD = pyproj.Geod(ellps="WGS84")


def heading_offset(fixes: Sequence[dict[str, Any]],
                   gnss_sigma_m: float = GNSS_GRADE_SIGMA_M) -> dict[str, Any] | None:
    """The camera's heading offset a flight shows: the angle (deg, clockwise) that turns its
    odometry steps onto the steps of its GNSS-grade telemetry (σ ≤ ``gnss_sigma_m``) between
    the same frames, over steps measured with a telemetry heading (not a fix's).

    The offset, added to the telemetry's heading (``heading_offset_deg``), is the heading of the
    frame's top edge: a camera's yaw misalignment, or a gimbal yaw that is not the image's.
    ``fixes`` are a flight's stored fix dictionaries in time order. None with fewer than
    ``MIN_CALIBRATION_STEPS`` such steps or under ``MIN_CALIBRATION_BASELINE_M`` of them."""
    by_id = {str(f.get("frame_id")): f for f in fixes}
    cross = dot = baseline = 0.0
    angles, weights = [], []
    for f in fixes:
        step = f.get("odometry") or {}
        before = by_id.get(str(step.get("from_frame")))
        if ("d_east_m" not in step or step.get("heading_source") != "telemetry"
                or before is None):
            continue
        a, b = _gnss(before, gnss_sigma_m), _gnss(f, gnss_sigma_m)
        if a is None or b is None:
            continue
        azimuth, _, dist = _GEOD.inv(a[1], a[0], b[1], b[0])
        g = np.array([math.sin(math.radians(azimuth)), math.cos(math.radians(azimuth))]) * dist
        o = np.array([float(step["d_east_m"]), float(step["d_north_m"])])
        c, d = float(o[0] * g[1] - o[1] * g[0]), float(o @ g)
        cross, dot, baseline = cross + c, dot + d, baseline + dist
        angles.append(math.atan2(c, d))
        weights.append(float(np.linalg.norm(o)) * dist)
    if len(angles) < MIN_CALIBRATION_STEPS or baseline < MIN_CALIBRATION_BASELINE_M:
        return None
    theta = math.atan2(cross, dot)  # counter-clockwise, odometry → GNSS
    w = np.array(weights) / sum(weights)
    spread = float(np.sqrt(w @ (np.array(angles) - theta) ** 2))
    n_eff = 1.0 / float(w @ w)
    return {"deg": round(-math.degrees(theta), 3),
            "sigma_deg": round(math.degrees(spread / math.sqrt(max(n_eff - 1.0, 1.0))), 3),
            "steps": len(angles), "baseline_m": round(baseline, 1)}


def _gnss(fix: dict[str, Any], sigma_m: float) -> tuple[float, float] | None:
    """(lat, lon) of the frame's own telemetry position when it is GNSS-grade."""
    tel = fix.get("telemetry") or {}
    sigma = tel.get("sigma_m")
    if tel.get("lat") is None or tel.get("lon") is None or sigma is None or sigma > sigma_m:
        return None
    return float(tel["lat"]), float(tel["lon"])
