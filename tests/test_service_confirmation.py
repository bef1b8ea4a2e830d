"""Flight confirmation of dense placements (``service.confirmation``) and its use by a flight's
sequence (``service.sequence.FlightSequence``): a dense placement is ``ok`` only when the
placements before it, each from its own search, moved as the odometry says."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from service.confirmation import (
    EARTH_RADIUS_M,
    ConfirmConfig,
    Placement,
    confirm,
    local_offset_m,
    placement_of,
)
from service.sequence import FlightSequence
from service.store import PendingFrame

LAT0, LON0 = 24.4, 55.0
CONFIG = ConfirmConfig()
STEP = (20.0, 15.0)  # m east, north a frame: 25 m


def at(e_m: float, n_m: float) -> tuple[float, float]:
    k = math.pi / 180 * EARTH_RADIUS_M
    return LAT0 + n_m / k, LON0 + e_m / (k * math.cos(math.radians(LAT0)))


def dense_fix(i: int, e_m: float, n_m: float, *, step: tuple[float, float] | None = STEP,
              source: str = "telemetry", status: str = "low_confidence") -> dict[str, Any]:
    lat, lon = at(e_m, n_m)
    prior_lat, prior_lon = at(e_m + 30.0, n_m - 20.0)  # the window's centre, 36 m away
    fix: dict[str, Any] = {
        "frame_id": f"f{i}", "status": status, "lat": lat, "lon": lon, "prior_source": source,
        "covariance_m": [[64.0, 0.0], [0.0, 64.0]],
        "diagnostics": {"dense": {"peak": 0.1, "reference_gsd_m": 1.0, "prior_sigma_m": 40.0,
                                  "prior_lat": prior_lat, "prior_lon": prior_lon,
                                  "frame_half_diagonal_m": 160.0}}}
    if step is not None and i > 0:
        fix["odometry"] = {"from_frame": f"f{i - 1}", "d_east_m": step[0], "d_north_m": step[1],
                           "cov_m2": [[1.0, 0.0], [0.0, 1.0]]}
    return fix


def chain(offsets: list[tuple[float, float]], step: tuple[float, float] = STEP,
          ) -> list[Placement]:
    """Placements at frame k = k·``STEP`` + ``offsets[k]``, the odometry saying ``step``."""
    out = []
    for k, (de, dn) in enumerate(offsets):
        p = placement_of(dense_fix(k, k * STEP[0] + de, k * STEP[1] + dn, step=step), CONFIG)
        assert p is not None
        out.append(p)
    return out


def test_local_offset_is_metres_east_and_north() -> None:
    a, b = chain([(0, 0), (0, 0)])
    assert local_offset_m(a, b) == pytest.approx(STEP, abs=1e-3)


def test_placements_that_move_with_the_odometry_confirm_the_last() -> None:
    # a shared offset of 9 m (the thermal↔visible offset) and 2-3 m of relative noise
    found = confirm(chain([(9, -4), (11, -3), (8, -6), (10, -2)]), CONFIG)
    assert found is not None
    assert found["frames"] == ["f0", "f1", "f2", "f3"]
    assert max(found["step_d2"]) <= CONFIG.gate and found["end_d2"] <= CONFIG.gate
    assert found["motion_d2"] > CONFIG.gate


def test_too_short_a_chain_confirms_nothing() -> None:
    assert confirm(chain([(0, 0), (1, 1), (0, 1)]), CONFIG) is None


def test_one_step_off_breaks_the_chain() -> None:
    assert confirm(chain([(0, 0), (1, 1), (30, -20), (31, -19)]), CONFIG) is None


def test_placements_stuck_in_one_place_are_not_motion() -> None:
    """A wrong peak on one structure of the window: every placement at the same spot, while
    the frames move 3 m a frame. Each step agrees with the odometry within the gate, but the
    chain cannot be told from standing still: no confirmation."""
    slow = (3.0, 0.0)
    stuck = [(-k * STEP[0], -k * STEP[1]) for k in range(4)]
    assert confirm(chain(stuck, step=slow), CONFIG) is None


def test_a_chain_must_move_twice_its_agreement_radius() -> None:
    """Frames that move 8 m a frame (24 m over the chain) in a window where placements must
    agree within ≈ 18 m: right placements, but the chain cannot tell them from a scatter."""
    short = (8.0, 0.0)
    offsets = [(-k * (STEP[0] - short[0]), -k * STEP[1]) for k in range(4)]
    assert confirm(chain(offsets, step=short), CONFIG) is None
    assert confirm(chain([(0, 0)] * 4), CONFIG) is not None  # 25 m a frame: 75 m


def test_a_keypoint_fix_is_not_confirmed_but_can_anchor_a_chain() -> None:
    anchor = placement_of({**dense_fix(0, 0, 0, status="ok"), "diagnostics": {}}, CONFIG)
    assert anchor is not None and not anchor.dense
    rest = chain([(0, 0), (1, 0), (0, 1), (1, 1)])[1:]
    assert confirm([anchor, *rest], CONFIG) is not None
    assert confirm([*rest, anchor], CONFIG) is None  # the last must be dense


def test_a_window_wider_than_the_frame_confirms_nothing() -> None:
    """3σ of the prior beyond one frame half-diagonal: the window can hold a look-alike that
    moves with the frame (repeated fields), so the placement does not count."""
    wide = dense_fix(0, 0, 0)
    wide["diagnostics"]["dense"]["prior_sigma_m"] = 60.0  # 180 m > 160 m
    assert placement_of(wide, CONFIG) is None
    edge = dense_fix(0, 0, 0)
    edge["diagnostics"]["dense"]["prior_sigma_m"] = 160.0 / 3
    assert placement_of(edge, CONFIG) is not None
    fixes = truth_fixes(6)
    for f in fixes[2:4]:
        f["diagnostics"]["dense"]["prior_sigma_m"] = 100.0
    assert [f["status"] for f in run_sequence(fixes)] == ["low_confidence"] * 6


def test_a_placement_its_prior_rules_out_confirms_nothing() -> None:
    """A look-alike 150 m from the window's centre (σ 40 m: d² ≈ 13 > 9.21) that moves with
    the frames: every step agrees, but the prior rules the placement out."""
    fixes = truth_fixes(6)
    p = placement_of(fixes[0], CONFIG)
    assert p is not None and p.prior_d2 == pytest.approx(36.06 ** 2 / (40 ** 2 + 64), rel=0.01)
    for k, f in enumerate(fixes):
        if k >= 2:  # each window centred 150 m from where the frame was placed
            f["diagnostics"]["dense"]["prior_lat"], f["diagnostics"]["dense"]["prior_lon"] = \
                at(k * STEP[0] - 120.0, k * STEP[1] - 90.0)
    far = placement_of(fixes[3], CONFIG)
    assert far is not None and far.prior_d2 == pytest.approx(13.5, abs=1.0)
    assert all(f["status"] == "low_confidence" for f in run_sequence(fixes))


def test_frames_without_a_placement_or_a_step_do_not_place() -> None:
    assert placement_of({"frame_id": "x", "status": "no_match"}, CONFIG) is None
    assert placement_of({**dense_fix(0, 0, 0), "status": "out_of_coverage"}, CONFIG) is None
    runs = chain([(0, 0), (0, 0), (0, 0), (0, 0)])
    runs[2] = Placement(runs[2].frame_id, runs[2].lat, runs[2].lon, runs[2].relative_cov_m2,
                        True)  # no odometry into it
    assert confirm(runs, CONFIG) is None


def run_sequence(fixes: list[dict[str, Any]],
                 upgraded: list[list[str]] | None = None) -> list[dict[str, Any]]:
    """The fixes through one flight's sequence (no decoder: no odometry of its own, so each
    fix's ``odometry`` record is the one given), as the flight leaves them; ``upgraded``
    collects, after each frame, the earlier frames a confirmation made ok."""
    seq = FlightSequence(None, None, accel_sigma=3.0)
    out = []
    for k, fx in enumerate(fixes):
        frame = PendingFrame(k, fx["frame_id"], float(k), {"lat": 0.0, "lon": 0.0}, b"")

        def localize(_data: bytes, _name: str, _prior: Any, extra: dict[str, Any],
                     fx: dict[str, Any] = fx) -> dict[str, Any]:
            return {**fx, **{k: v for k, v in extra.items() if k == "t"},
                    "diagnostics": dict(fx["diagnostics"])}

        out.append(seq.localize(localize, frame, {}, []))
        if upgraded is not None:
            upgraded.append([f["frame_id"] for f in seq.take_upgraded()])
    return out


def truth_fixes(n: int, source: str = "telemetry") -> list[dict[str, Any]]:
    rng = np.random.default_rng(3)
    return [dense_fix(k, k * STEP[0] + 6 + rng.normal(0, 1.5), k * STEP[1] - 5
                      + rng.normal(0, 1.5), source=source) for k in range(n)]


def test_a_flight_makes_its_agreeing_run_of_placements_ok() -> None:
    """The fourth agreeing placement is ok when it arrives, and the three before it with it
    (handed back once, to be stored again)."""
    upgraded: list[list[str]] = []
    out = run_sequence(truth_fixes(6), upgraded)
    assert [f["status"] for f in out] == ["ok"] * 6
    assert upgraded == [[], [], [], ["f0", "f1", "f2"], [], []]
    for f in out:
        assert f["reason"] == "" and "dense" in f["diagnostics"]
        assert f["covariance_m"] == [[64.0, 0.0], [0.0, 64.0]]  # its σ stays the dense one
    assert out[3]["diagnostics"]["confirmation"]["frames"] == ["f0", "f1", "f2", "f3"]
    assert [out[k]["diagnostics"]["confirmation"]["by_frame"] for k in range(6)] == \
        ["f3"] * 4 + ["f4", "f5"]


def test_placements_searched_around_the_track_confirm_nothing() -> None:
    """A window the track centred on the previous placements makes them agree by
    construction: such placements (no ``own_position`` window) never confirm."""
    out = run_sequence(truth_fixes(6, source="track"))
    assert all(f["status"] == "low_confidence" for f in out)
    tracked = truth_fixes(6, source="track")
    for f in tracked:
        f["diagnostics"]["dense_window"] = "own_position"
    assert [f["status"] for f in run_sequence(tracked)] == ["ok"] * 6


def test_a_gap_restarts_the_chain() -> None:
    fixes = truth_fixes(8)
    fixes[3] = {"frame_id": "f3", "status": "no_match", "reason": "x", "diagnostics": {},
                "odometry": fixes[3]["odometry"]}
    statuses = [f["status"] for f in run_sequence(fixes)]
    assert statuses[:4] == ["low_confidence"] * 3 + ["no_match"]
    assert statuses[4:] == ["ok"] * 4  # the run after the gap, once its fourth agrees
