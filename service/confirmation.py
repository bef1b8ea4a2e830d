"""A flight confirms a dense placement: the frame and the ones before it, each placed by its
own search (a window around its own telemetry, never the track's prediction), moved as the
frame-to-frame odometry says.

No single-frame statistic separates a right dense placement on night thermal from a wrong one
(docs/BENCHMARKS.md, "Night thermal"). A flight gives another test. Consecutive frames overlap,
so a wrong peak of one frame tends to move with the frame; one agreeing step proves little.
``confirm`` therefore asks for ``frames`` placements in a row, every step between them and the
chain end to end within the χ² gate of the odometry, and a chain that moved at least twice the
radius within which its ends must agree (placements stuck on one structure of the window, or
scattered over a window that the frames barely cross, fail it).

Repeated ground (a grid of fields) can hold a look-alike of the frame that moves with it, and
then every step agrees. No motion test can tell it from the frame's own ground, so a dense
placement counts only when its window is narrow: 3σ of its prior at most the frame's half
diagonal beyond the frame (``ConfirmConfig.max_margin``). On the STGL benchmark, wider windows
(100 m priors for 256–384 m frames) confirmed a pattern 220 m away on 3 of 128 negatives.

Each placement must also agree with the prior its window was searched around (χ² gate,
prior σ and the placement's covariance): the window reaches farther than 3σ from the prior
(its radius adds the frame's half diagonal), and a look-alike out there is one the prior rules
out.

Placements are compared with their error *relative to each other*
(``ConfirmConfig.relative_sigma_px``): the thermal↔visible offset that consecutive frames share
cancels in a step, so the relative error is much smaller than a placement's absolute σ.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

EARTH_RADIUS_M = 6_371_008.8
CHI2_2DOF_99 = 9.21
MAX_WINDOW_MARGIN = 1.0
"""A dense placement can be confirmed when 3σ of its prior is at most this many frame
half-diagonals (``confirmable``)."""


def confirmable(prior_sigma_m: float, frame_half_diagonal_m: float,
                max_margin: float = MAX_WINDOW_MARGIN) -> bool:
    """Whether a dense placement searched ±3σ around a prior could be confirmed: its window
    reaches at most ``max_margin`` frame half-diagonals beyond the frame."""
    return 3.0 * prior_sigma_m <= max_margin * frame_half_diagonal_m


@dataclass(frozen=True)
class ConfirmConfig:
    """``frames`` placements in a row; ``relative_sigma_px``: a dense placement's 1-σ error
    relative to its neighbour's, in reference pixels; ``gate``: the χ² (2 dof) bound;
    ``max_margin``: a dense placement counts only when its window reaches at most this many
    frame half-diagonals beyond the frame (3σ of its prior ≤ ``max_margin`` × the frame's half
    diagonal); ``min_motion``: the chain's odometry must be at least this many times the radius
    within which its ends have to agree (d² against standing still > ``min_motion``² ×
    ``gate``)."""

    frames: int = 4
    relative_sigma_px: float = 4.0
    gate: float = CHI2_2DOF_99
    max_margin: float = MAX_WINDOW_MARGIN
    min_motion: float = 2.0


DEFAULT_CONFIRMATION = ConfirmConfig()


@dataclass(frozen=True)
class Placement:
    """One frame of a flight where the engine placed it.

    Attributes:
        frame_id: the frame.
        lat, lon: the placement (degrees).
        relative_cov_m2: (2, 2) east/north covariance of its error relative to a neighbour's
            (a dense placement: ``relative_sigma_px`` × the reference GSD, isotropic; a
            keypoint fix: its own covariance).
        dense: a dense placement (one that needs confirming) or a keypoint fix.
        prior_d2: a dense placement's squared Mahalanobis distance from the prior its window
            was searched around (prior σ and the placement's covariance); 0 for a keypoint
            fix.
        step_m: (east, north) odometry from the flight's previous frame to this one, m.
        step_cov_m2: (2, 2) covariance of ``step_m``.
    """

    frame_id: str
    lat: float
    lon: float
    relative_cov_m2: NDArray[np.float64]
    dense: bool
    step_m: tuple[float, float] | None = None
    step_cov_m2: NDArray[np.float64] | None = None
    prior_d2: float = 0.0


def placement_of(fix: dict[str, Any], config: ConfirmConfig) -> Placement | None:
    """The placement of a fix dictionary (``ok`` keypoint fixes and dense placements), with its
    odometry step when the fix has one; None for a frame the engine did not place."""
    if fix.get("lat") is None or fix.get("lon") is None:
        return None
    dense = "dense" in (fix.get("diagnostics") or {})
    status = fix.get("status")
    if dense and status not in ("ok", "low_confidence"):
        return None
    if not dense and (status != "ok" or fix.get("covariance_m") is None):
        return None
    prior_d2 = 0.0
    if dense:
        info = fix["diagnostics"]["dense"]
        sigma = float(info.get("prior_sigma_m") or math.inf)
        if not confirmable(sigma, float(info.get("frame_half_diagonal_m") or 0.0),
                           config.max_margin):
            return None  # a window wide enough to hold look-alikes that move with the frame
        gsd = float(info.get("reference_gsd_m") or 1.0)
        rel = np.eye(2) * (config.relative_sigma_px * gsd) ** 2
        prior_d2 = _prior_d2(fix, info, sigma)
    else:
        rel = np.asarray(fix["covariance_m"], np.float64)
    step, step_cov = None, None
    odo = fix.get("odometry") or {}
    if odo.get("d_east_m") is not None and odo.get("cov_m2") is not None:
        step = (float(odo["d_east_m"]), float(odo["d_north_m"]))
        step_cov = np.asarray(odo["cov_m2"], np.float64)
    return Placement(str(fix.get("frame_id")), float(fix["lat"]), float(fix["lon"]), rel, dense,
                     step, step_cov, prior_d2)


def _prior_d2(fix: dict[str, Any], info: dict[str, Any], sigma_m: float) -> float:
    """d² of a dense placement from the centre of its window (∞ when the fix lacks it)."""
    if info.get("prior_lat") is None or info.get("prior_lon") is None:
        return math.inf
    d = east_north_m(float(info["prior_lat"]), float(info["prior_lon"]), float(fix["lat"]),
                     float(fix["lon"]))
    cov = np.eye(2) * sigma_m ** 2
    if fix.get("covariance_m") is not None:
        cov = cov + np.asarray(fix["covariance_m"], np.float64)
    return _d2(d, cov)


def east_north_m(lat0: float, lon0: float, lat1: float, lon1: float) -> NDArray[np.float64]:
    """(east, north) metres from (lat0, lon0) to (lat1, lon1) on the local tangent plane
    (points up to a few kilometres apart)."""
    k = math.pi / 180.0 * EARTH_RADIUS_M
    lat = math.radians(0.5 * (lat0 + lat1))
    return np.array([(lon1 - lon0) * k * math.cos(lat), (lat1 - lat0) * k])


def local_offset_m(a: Placement, b: Placement) -> NDArray[np.float64]:
    """(east, north) metres from placement ``a`` to ``b``."""
    return east_north_m(a.lat, a.lon, b.lat, b.lon)


def _d2(r: NDArray[np.float64], cov: NDArray[np.float64]) -> float:
    return float(r @ np.linalg.solve(cov, r))


def confirm(chain: Sequence[Placement], config: ConfirmConfig) -> dict[str, Any] | None:
    """The confirmation of ``chain[-1]`` (a dense placement) by the ``config.frames`` placements
    that end the chain (consecutive frames, each step's odometry on the later one), as
    diagnostics; None when it is not confirmed."""
    n = config.frames
    if len(chain) < n or not chain[-1].dense:
        return None
    run = chain[-n:]
    if any(p.step_m is None or p.step_cov_m2 is None for p in run[1:]):
        return None
    if max(p.prior_d2 for p in run) > config.gate:  # a placement its own prior rules out
        return None
    d2_steps = []
    total_step = np.zeros(2)
    total_step_cov = np.zeros((2, 2))
    for a, b in itertools.pairwise(run):
        assert b.step_m is not None and b.step_cov_m2 is not None
        step = np.asarray(b.step_m, np.float64)
        cov = a.relative_cov_m2 + b.relative_cov_m2 + b.step_cov_m2
        d2_steps.append(_d2(local_offset_m(a, b) - step, cov))
        total_step += step
        total_step_cov += b.step_cov_m2
    end_cov = run[0].relative_cov_m2 + run[-1].relative_cov_m2 + total_step_cov
    d2_end = _d2(local_offset_m(run[0], run[-1]) - total_step, end_cov)
    d2_still = _d2(total_step, end_cov)  # the chain's motion against standing still
    if (max(d2_steps) > config.gate or d2_end > config.gate
            or d2_still <= config.min_motion ** 2 * config.gate):
        return None
    return {"frames": [p.frame_id for p in run], "step_d2": [round(v, 2) for v in d2_steps],
            "end_d2": round(d2_end, 2), "motion_d2": round(d2_still, 1),
            "prior_d2": [round(p.prior_d2, 2) for p in run], "gate": config.gate}
