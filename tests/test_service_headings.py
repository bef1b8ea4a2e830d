"""Telemetry headings smoothed along a flight through the odometry's rotations
(``service.headings``), and their use by the flight's track (``trajectory.observations``)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from service.headings import (
    MIN_HEADING_SIGMA_DEG,
    HeadingFix,
    reheaded_step,
    smoothed_headings,
)
from service.odometry import TELEMETRY_HEADING_SIGMA_DEG
from service.trajectory import observations

STEP_M = 20.0


def _fixes(true_heading: list[float], telemetry: list[float], *,
           source: str = "telemetry", broken: set[int] | None = None,
           dense: dict[int, float] | None = None) -> list[dict[str, Any]]:
    """Frames 0..n-1 whose step k (held by frame k) starts from frame k-1 with
    ``telemetry[k-1]`` as its heading; the odometry measures each true rotation. The step in
    metres is what that heading gives a 20 m move straight along the true heading.
    ``dense``: the heading frame k's dense placement measured."""
    out: list[dict[str, Any]] = [{"frame_id": "f00", "t": 0.0, "status": "no_match"}]
    for k in range(1, len(true_heading)):
        used = telemetry[k - 1]
        err = math.radians(used - true_heading[k - 1])
        h = math.radians(true_heading[k - 1]) + err
        step = {"from_frame": "x" if k in (broken or set()) else f"f{k - 1:02d}",
                "matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                "rotation_deg": true_heading[k] - true_heading[k - 1], "scale": 1.0,
                "d_east_m": STEP_M * math.sin(h), "d_north_m": STEP_M * math.cos(h),
                "cov_m2": [[0.04, 0.0], [0.0, 0.04]], "heading_deg": used % 360.0,
                "heading_source": source, "gsd_m": 0.5}
        out.append({"frame_id": f"f{k:02d}", "t": float(k), "status": "no_match",
                    "odometry": step})
    for k, heading in (dense or {}).items():
        out[k].update(status="low_confidence", heading_deg=heading, frame_gsd_m=0.5,
                      diagnostics={"dense": {}},
                      prior={"heading_deg": telemetry[k], "altitude_m": 100.0,
                             "hfov_deg": 50.0})
    return out


def _turn_path(n: int) -> list[float]:
    """Headings of a flight east, a 90° turn at 15° a frame, then north."""
    out, h = [], 90.0
    for k in range(n):
        out.append(h)
        if 5 <= k < 11:
            h -= 15.0
    return out


def test_noisy_headings_are_pulled_onto_the_chains_common_angle() -> None:
    rng = np.random.default_rng(3)
    truth = _turn_path(16)
    noisy = [h + float(rng.uniform(-10, 10)) for h in truth]
    fixes = _fixes(truth, noisy)
    found = smoothed_headings(fixes)
    raw, smoothed, sigmas = [], [], []
    for k in range(1, 16):
        fix = found[f"f{k:02d}"]
        raw.append(abs(noisy[k - 1] - truth[k - 1]))
        smoothed.append(abs(noisy[k - 1] + fix.turn_deg - truth[k - 1]))
        sigmas.append(fix.sigma_deg)
    assert np.sqrt(np.mean(np.square(raw))) > 4.5
    assert np.sqrt(np.mean(np.square(smoothed))) < 2.5, smoothed
    # σ/√n of the scatter the window shows: ±10° uniform is 5.8°, n up to 11
    assert all(1.0 < s < 3.0 for s in sigmas), sigmas


def test_exact_headings_keep_the_telemetry_sigma() -> None:
    truth = _turn_path(12)
    found = smoothed_headings(_fixes(truth, truth))
    assert all(abs(f.turn_deg) < 1e-6 for f in found.values())
    assert {f.sigma_deg for f in found.values()} == {MIN_HEADING_SIGMA_DEG}


def test_a_heading_glitch_is_left_out_and_corrected() -> None:
    truth = [0.0] * 12
    telemetry = [0.0] * 12
    telemetry[5] = 90.0  # a magnetometer glitch
    found = smoothed_headings(_fixes(truth, telemetry))
    assert found["f06"].turn_deg == pytest.approx(-90.0, abs=1e-6)  # the step from frame 5
    assert all(abs(f.turn_deg) < 1e-6 for k, f in found.items() if k != "f06")
    assert found["f07"].measurements == 9  # 10 in its window, the glitch left out


def test_chains_break_where_the_odometry_does_and_short_ones_are_left_alone() -> None:
    truth = [0.0] * 10
    telemetry = [8.0, -8.0] * 5
    found = smoothed_headings(_fixes(truth, telemetry, broken={3}))
    assert "f01" not in found and "f02" not in found  # a chain of two steps
    assert set(found) == {f"f{k:02d}" for k in range(4, 10)}  # the step into 3 starts anew


def test_steps_with_a_fixs_heading_are_not_smoothed() -> None:
    truth = [0.0] * 10
    assert smoothed_headings(_fixes(truth, [5.0] * 10, source="fix")) == {}


def test_reheaded_step_turns_the_step_and_widens_the_heading_share_of_its_covariance() -> None:
    d = np.array([0.0, STEP_M])
    heading_var = math.radians(TELEMETRY_HEADING_SIGMA_DEG) ** 2 * STEP_M ** 2
    step = {"d_east_m": 0.0, "d_north_m": STEP_M, "heading_deg": 10.0,
            "heading_source": "telemetry", "cov_m2": [[0.04 + heading_var, 0.0], [0.0, 0.04]]}
    out = reheaded_step(step, HeadingFix(-10.0, 3.0, 9))
    turned = np.array([out["d_east_m"], out["d_north_m"]])
    assert np.linalg.norm(turned) == pytest.approx(STEP_M)
    assert math.degrees(math.atan2(turned[0], turned[1])) == pytest.approx(-10.0)
    cov = np.array(out["cov_m2"])
    across = np.array([math.cos(math.radians(10.0)), math.sin(math.radians(10.0))])
    assert across @ cov @ across == pytest.approx(0.04 + math.radians(3.0) ** 2 * STEP_M ** 2)
    # never more certain than the telemetry step it was
    cov = np.array(reheaded_step(step, HeadingFix(-10.0, 1.0, 9))["cov_m2"])
    assert across @ cov @ across == pytest.approx(0.04 + heading_var)
    assert out["heading_deg"] == pytest.approx(0.0)
    assert np.allclose(d, [step["d_east_m"], step["d_north_m"]])  # the input is not changed


def test_the_track_uses_the_smoothed_steps() -> None:
    rng = np.random.default_rng(5)
    truth = [30.0] * 14
    noisy = [h + float(rng.uniform(-10, 10)) for h in truth]
    obs = observations(_fixes(truth, noisy))
    for o in obs[1:]:
        assert o.odometry is not None
        direction = math.degrees(math.atan2(o.odometry.d_east_m, o.odometry.d_north_m))
        assert abs(direction - 30.0) < 4.0, direction


def test_dense_placements_add_their_headings() -> None:
    """Telemetry ±10° off, dense placements that measured the heading to 2° (one of them a
    wrong placement, 25° off): each step's heading lands within 2.5° of the truth, the wrong
    placement's left out."""
    rng = np.random.default_rng(7)
    truth = [0.0] * 14
    noisy = [float(rng.uniform(-10, 10)) for _ in truth]
    dense = {k: float(rng.normal(0, 2)) for k in range(14)}
    dense[6] = 25.0
    found = smoothed_headings(_fixes(truth, noisy, dense=dense))
    for k in range(1, 14):
        assert abs(noisy[k - 1] + found[f"f{k:02d}"].turn_deg) < 2.5, (k, found[f"f{k:02d}"])
    assert found["f07"].measurements == 21  # 11 telemetry, 11 placements, 1 left out
