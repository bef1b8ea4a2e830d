"""A flight's telemetry headings smoothed through the rotations the odometry measures.

The odometry turns each step into metres with the earlier frame's heading. Where that heading
is the telemetry's (a compass or gimbal yaw), its error turns the step: 8° puts a 50 m step
7 m sideways. But consecutive frames' headings differ by the rotation the odometry measures
between them (to about 0.1°), so along a chain of registered frames every heading, less the
rotation accumulated since the chain began, measures one and the same angle. Each frame
brings its telemetry's heading, and a dense placement searched near it brings its own. Their
robust mean over ``WINDOW`` steps either side gives each step's heading to σ/√n, σ the
scatter the window shows; an error that changes slowly along the flight is followed, a wrong
placement's is left out.

What averaging cannot remove is an error all of them share (a boresight offset, which
``service.calibration`` measures against GNSS; what a short flight's few draws leave in their
mean), so a smoothed step is never more certain than a telemetry step: its heading keeps at
least the telemetry's σ (``MIN_HEADING_SIGMA_DEG``), more where the window's scatter says so.
The GSD is not smoothed this way: the odometry's scale changes drift over a few frames of real
thermal (up to 20 % over ten H20T frames), and the GSD already follows the frame before's
through them where the range agrees (``service.odometry.fused_gsd``). Steps measured with a
fix's heading are left as they are.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.odometry import TELEMETRY_HEADING_SIGMA_DEG

WINDOW = 5  # steps either side of the one being smoothed
MIN_STEPS = 3  # a window with fewer telemetry measurements leaves the step as it is
MIN_HEADING_SIGMA_DEG = TELEMETRY_HEADING_SIGMA_DEG
OUTLIER_DEG = 15.0  # a heading this far from the window's median (or 4 robust σ) is left out


@dataclass(frozen=True)
class HeadingFix:
    """The correction of one step's telemetry heading: ``turn_deg`` clockwise, the smoothed
    heading's 1-σ ``sigma_deg``, from ``measurements`` headings."""

    turn_deg: float
    sigma_deg: float
    measurements: int


def _wrap(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


def smoothed_headings(fixes: Sequence[dict[str, Any]]) -> dict[str, HeadingFix]:
    """The heading correction of each telemetry-heading step of a flight (by the frame id of
    the fix that holds the step), from its stored fix dictionaries."""
    out: dict[str, HeadingFix] = {}
    for chain in _chains(fixes):
        for i, (holder, heading) in enumerate(chain.steps):
            window = chain.headings[max(i - WINDOW, 0):i + WINDOW + 1]
            found = _robust_mean([_wrap(v - heading) for vs in window for v in vs])
            if found is not None:
                out[holder] = HeadingFix(round(found[0], 4), round(found[1], 4), found[2])
    return out


@dataclass
class _Chain:
    """Registered frames in a row: its telemetry-heading steps (the frame holding each, the
    heading it used less the rotation since the chain began) and, per step, the headings
    measured at its start (the same less the rotation)."""

    steps: list[tuple[str, float]] = field(default_factory=list)
    headings: list[list[float]] = field(default_factory=list)


def _chains(fixes: Sequence[dict[str, Any]]) -> list[_Chain]:
    """The flight's chains of registered frames (time order) with at least ``MIN_STEPS``
    telemetry-heading steps."""
    by_id = {str(f.get("frame_id")): f for f in fixes}
    chain_of: dict[str, int] = {}
    rotated: dict[str, float] = {}  # the rotation (deg) since the chain began
    chains: list[_Chain] = []
    for f in sorted(fixes, key=lambda f: float(f.get("t") or 0.0)):
        frame_id = str(f.get("frame_id"))
        step = f.get("odometry") or {}
        before = str(step.get("from_frame"))
        if before not in chain_of or step.get("rotation_deg") is None or "matrix" not in step:
            chain_of[frame_id], rotated[frame_id] = len(chains), 0.0
            chains.append(_Chain())
            continue
        chain_of[frame_id] = chain_of[before]
        rotated[frame_id] = rotated[before] + float(step["rotation_deg"])
        if (step.get("heading_source") != "telemetry" or "d_east_m" not in step
                or step.get("heading_deg") is None):
            continue
        h, rot = float(step["heading_deg"]), rotated[before]
        chain = chains[chain_of[before]]
        chain.steps.append((frame_id, _wrap(h - rot)))
        dense = _dense_heading(by_id.get(before) or {})
        chain.headings.append([_wrap(v - rot) for v in (h, dense) if v is not None])
    return [c for c in chains if len(c.steps) >= MIN_STEPS]


def _dense_heading(fix: dict[str, Any]) -> float | None:
    """The heading a dense placement measured, searched near its prior's heading; None for
    other fixes."""
    prior = fix.get("prior") or {}
    if ("dense" not in (fix.get("diagnostics") or {}) or prior.get("heading_deg") is None
            or fix.get("heading_deg") is None):
        return None
    return float(fix["heading_deg"])


def _robust_mean(values: list[float]) -> tuple[float, float, int] | None:
    """(mean, its σ, count) of angles (deg, near 0) without the ones far from their median
    (``OUTLIER_DEG`` or 4 robust σ); None with fewer than ``MIN_STEPS`` left."""
    x = np.asarray(values, np.float64)
    if len(x) < MIN_STEPS:
        return None
    med = float(np.median(x))
    spread = np.abs(x - med)
    kept = x[spread <= max(OUTLIER_DEG, 4 * 1.4826 * float(np.median(spread)))]
    n = len(kept)
    if n < MIN_STEPS:
        return None
    sigma = max(float(np.std(kept, ddof=1)) / math.sqrt(n), MIN_HEADING_SIGMA_DEG)
    return float(kept.mean()), sigma, n


def reheaded_step(step: dict[str, Any], fix: HeadingFix) -> dict[str, Any]:
    """A telemetry-heading odometry record with its heading corrected by ``fix``: the step and
    its covariance turned by ``fix.turn_deg``, the heading's share of the covariance (measured
    at ``TELEMETRY_HEADING_SIGMA_DEG``) raised to ``fix.sigma_deg``."""
    out = turn(step, fix.turn_deg)
    if out.get("cov_m2") is not None:
        d = np.array([float(out["d_east_m"]), float(out["d_north_m"])])
        perp = np.array([d[1], -d[0]])  # ∂d/∂heading (rad)
        change = max(math.radians(fix.sigma_deg) ** 2
                     - math.radians(TELEMETRY_HEADING_SIGMA_DEG) ** 2, 0.0)
        out["cov_m2"] = (np.array(out["cov_m2"], np.float64) + change * np.outer(perp, perp)
                         ).tolist()
    return out


def turn(step: dict[str, Any], turn_deg: float) -> dict[str, Any]:
    """An odometry record's step, covariance and heading turned clockwise by ``turn_deg``."""
    if abs(turn_deg) < 1e-9 or step.get("d_east_m") is None:
        return step
    c, s = math.cos(math.radians(turn_deg)), math.sin(math.radians(turn_deg))
    rot = np.array([[c, s], [-s, c]])  # clockwise in (east, north)
    d = rot @ np.array([float(step["d_east_m"]), float(step["d_north_m"])])
    out = {**step, "d_east_m": float(d[0]), "d_north_m": float(d[1])}
    if step.get("cov_m2") is not None:
        out["cov_m2"] = (rot @ np.array(step["cov_m2"], np.float64) @ rot.T).tolist()
    if step.get("heading_deg") is not None:
        out["heading_deg"] = (float(step["heading_deg"]) + turn_deg) % 360.0
    return out
