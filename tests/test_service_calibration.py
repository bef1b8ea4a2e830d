"""The camera's heading offset (boresight): estimated from a flight's GNSS stretch against its
odometry (``service.calibration.heading_offset``), then given to a GNSS-denied flight as
``heading_offset_deg``, where it removes the sideways drift the offset causes.

The job-level tests fly real pixels (crops of a synthetic texture, PNG-encoded and decoded by
the service's decoder) whose top edge faces 4° clockwise of the telemetry heading; no
reference covers them, so every position comes from the odometry and the telemetry."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyproj
import pytest

from lab.bench.synthetic import texture
from service.calibration import heading_offset, turned_step
from service.engine import Prior
from service.imageio import decode_image
from service.jobs import JobRunner
from service.sequence import resolve_prior
from service.store import NewFrame, Store
from service.trajectory import flight_track
from tiles.geodesy import haversine_m, lonlat_to_map, map_to_lonlat, utm_epsg

LAT0, LON0 = 51.366, 15.0  # on a UTM central meridian: grid north is true north
CRS = pyproj.CRS.from_epsg(utm_epsg(LON0, LAT0))
X0, Y0 = lonlat_to_map(CRS, LON0, LAT0)
GSD_M, WIDTH, HEIGHT = 0.5, 320, 256
HFOV_DEG = math.degrees(2 * math.atan(WIDTH * GSD_M / 2 / 100.0))  # at 100 m altitude
T0 = 1_700_000_000.0
HEADING_DEG, BORESIGHT_DEG, STEP_M, FRAMES = 30.0, 4.0, 8.0, 16
GNSS_FRAMES = 8  # "stretch": GNSS on the first 8 frames, then lost


def _latlon(e: float, n: float) -> tuple[float, float]:
    lon, lat = map_to_lonlat(CRS, X0 + e, Y0 + n)
    return float(lat), float(lon)


def _truth(k: int) -> tuple[float, float]:
    a = math.radians(HEADING_DEG)
    return k * STEP_M * math.sin(a), k * STEP_M * math.cos(a)


def _frame(ground: np.ndarray, e: float, n: float, top_edge_deg: float) -> bytes:
    h, w = ground.shape
    cx, cy = w / 2 + e / GSD_M, h / 2 - n / GSD_M
    m = cv2.getRotationMatrix2D((cx, cy), top_edge_deg, 1.0)
    m[:, 2] += (WIDTH / 2 - cx, HEIGHT / 2 - cy)
    ok, png = cv2.imencode(".png", cv2.warpAffine(ground, m, (WIDTH, HEIGHT)))
    assert ok
    return bytes(png.tobytes())


@pytest.fixture(scope="module")
def ground() -> np.ndarray:
    return np.asarray(texture(900, 900, bands=1, seed=5)[0])


def _no_reference(data: bytes, name: str, prior: Prior, extra: dict[str, Any]) -> dict[str, Any]:
    return {**extra, "status": "out_of_coverage", "reason": "no reference here"}


def _fly(tmp_path: Path, ground: np.ndarray, *, gnss: str,
         defaults: dict[str, Any]) -> list[dict[str, Any]]:
    """The flight as one batch job: every frame's telemetry heading is HEADING_DEG while its
    top edge faces HEADING_DEG + BORESIGHT_DEG; GNSS positions (σ 3 m, 0.3 m noise) on
    ``gnss`` = "all" frames, the "first" only, or a "stretch" of the first GNSS_FRAMES."""
    rng = np.random.default_rng(2)
    frames = []
    for k in range(FRAMES):
        e, n = _truth(k)
        prior: dict[str, Any] = {"altitude_m": 100.0, "hfov_deg": HFOV_DEG,
                                 "heading_deg": HEADING_DEG}
        if gnss == "all" or k == 0 or (gnss == "stretch" and k < GNSS_FRAMES):
            lat, lon = _latlon(e + rng.normal(0, 0.3), n + rng.normal(0, 0.3))
            prior |= {"lat": lat, "lon": lon, "prior_sigma_m": 3.0}
        frames.append(NewFrame(f"f{k:02d}", T0 + k, prior,
                               _frame(ground, e, n, HEADING_DEG + BORESIGHT_DEG)))
    db = tmp_path / f"flight-{len(list(tmp_path.glob('*.sqlite')))}.sqlite"
    with Store(db) as store:
        store.create_job("j", "fl", frames, defaults)
        JobRunner(store, _no_reference,
                  decode=lambda b, name: decode_image(b, name)[0]).run_job("j")
        return store.fixes("fl")


def _final_error_m(fixes: list[dict[str, Any]]) -> float:
    last = flight_track(fixes).points[-1]
    return haversine_m(*_latlon(*_truth(FRAMES - 1)), last.lat, last.lon)


def test_a_gnss_stretch_shows_the_cameras_heading_offset(tmp_path: Path,
                                                         ground: np.ndarray) -> None:
    found = heading_offset(_fly(tmp_path, ground, gnss="all", defaults={}))
    assert found is not None
    assert found["steps"] == FRAMES - 1
    assert found["baseline_m"] == pytest.approx((FRAMES - 1) * STEP_M, abs=3.0)
    # each step's GNSS ends are 0.3 m off: about 3° a step, 0.8° over the 15 steps
    assert 0.3 < found["sigma_deg"] < 1.5
    assert abs(found["deg"] - BORESIGHT_DEG) < min(3 * found["sigma_deg"], 1.0)


def test_the_offset_removes_the_drift_of_a_denied_flight(tmp_path: Path,
                                                         ground: np.ndarray) -> None:
    calibrated = heading_offset(_fly(tmp_path, ground, gnss="all", defaults={}))
    assert calibrated is not None
    plain = _fly(tmp_path, ground, gnss="first", defaults={})
    fixed = _fly(tmp_path, ground, gnss="first",
                 defaults={"heading_offset_deg": calibrated["deg"]})
    flown = (FRAMES - 1) * STEP_M
    # uncorrected, 4° turns every step: sin 4° = 7 % of the distance flown sideways
    assert _final_error_m(plain) > 0.05 * flown
    assert _final_error_m(fixed) < 0.015 * flown
    steps = [f["odometry"] for f in fixed[1:]]
    assert {s["heading_deg"] for s in steps} == {HEADING_DEG + calibrated["deg"]}
    # without GNSS after the first frame there is nothing to calibrate against
    assert heading_offset(fixed) is None


def test_a_flight_that_loses_gnss_keeps_the_offset_its_gnss_stretch_showed(
        tmp_path: Path, ground: np.ndarray) -> None:
    fixes = _fly(tmp_path, ground, gnss="stretch", defaults={})
    used = [f.get("heading_offset") for f in fixes]
    assert used[:4] == [None] * 4  # fewer than 3 steps over 30 m: nothing to go by yet
    late = used[GNSS_FRAMES:]
    assert all(u is not None and u["source"] == "flight" for u in late), late
    assert all(u["deg"] == pytest.approx(BORESIGHT_DEG, abs=1.0) for u in late)  # type: ignore[index]
    # the offset measured from the raw telemetry heading, whatever the steps already had
    assert heading_offset(fixes)["deg"] == pytest.approx(BORESIGHT_DEG, abs=1.0)  # type: ignore[index]
    flown_denied = (FRAMES - GNSS_FRAMES) * STEP_M
    off = _fly(tmp_path, ground, gnss="stretch", defaults={"heading_offset_deg": 0.0})
    assert {f["heading_offset"]["source"] for f in off} == {"upload"}  # an upload's value wins
    known = _fly(tmp_path, ground, gnss="stretch",
                 defaults={"heading_offset_deg": BORESIGHT_DEG})
    # the track turns the steps measured before the offset was known by the offset the flight
    # shows: as good as knowing it from the start; an upload's 0 is kept, and drifts
    assert _final_error_m(fixes) < _final_error_m(known) + 0.3
    assert _final_error_m(off) > 0.05 * flown_denied  # sin 4° of the 64 m flown without GNSS
    assert _final_error_m(fixes) < _final_error_m(off) / 3


def _fix(frame_id: str, lat: float, lon: float, sigma_m: float | None,
         step: dict[str, Any] | None) -> dict[str, Any]:
    out: dict[str, Any] = {"frame_id": frame_id, "status": "out_of_coverage",
                           "telemetry": {"lat": lat, "lon": lon, "sigma_m": sigma_m}}
    if step is not None:
        out["odometry"] = step
    return out


def _steps(offset_deg: float, source: str = "telemetry", sigma_m: float | None = 3.0,
           n: int = 6) -> list[dict[str, Any]]:
    """Fixes 10 m apart going north-east whose odometry is turned by −offset_deg."""
    out = []
    a = math.radians(45.0 - offset_deg)
    for k in range(n):
        lat, lon = _latlon(*(np.array([math.sin(math.radians(45)),
                                       math.cos(math.radians(45))]) * 10.0 * k))
        step = None if k == 0 else {"from_frame": f"f{k - 1}", "d_east_m": 10 * math.sin(a),
                                    "d_north_m": 10 * math.cos(a), "heading_source": source}
        out.append(_fix(f"f{k}", lat, lon, sigma_m, step))
    return out


@pytest.mark.parametrize("offset_deg", [-7.0, 0.0, 3.3, 12.0])
def test_heading_offset_is_the_clockwise_turn_from_odometry_to_gnss(offset_deg: float) -> None:
    found = heading_offset(_steps(offset_deg))
    assert found is not None
    assert found["deg"] == pytest.approx(offset_deg, abs=0.01)
    assert found["steps"] == 5 and found["baseline_m"] == pytest.approx(50.0, abs=0.1)


def test_steps_that_cannot_show_the_offset_are_left_out() -> None:
    assert heading_offset(_steps(3.0, source="fix")) is None  # a fix's heading is the image's
    assert heading_offset(_steps(3.0, sigma_m=60.0)) is None  # an INS-grade position
    assert heading_offset(_steps(3.0, sigma_m=None)) is None  # a position of unknown quality
    assert heading_offset(_steps(3.0, n=3)) is None  # 2 steps, 20 m
    broken = _steps(3.0)
    broken[3]["odometry"] = {"from_frame": "f2", "reason": "too few matches"}
    assert heading_offset(broken)["steps"] == 4  # type: ignore[index]


def test_the_upload_offset_turns_telemetry_headings_not_carried_ones() -> None:
    defaults = {"heading_offset_deg": 3.5, "altitude_m": 90.0}
    prior, _ = resolve_prior({"lat": LAT0, "lon": LON0, "heading_deg": 358.0}, defaults, [],
                             T0, 1.5)
    assert prior is not None and prior.heading_deg == pytest.approx(1.5)
    carried, _ = resolve_prior({"lat": LAT0, "lon": LON0}, defaults, [], T0, 1.5,
                               carried={"heading_deg": 20.0})
    assert carried is not None and carried.heading_deg == pytest.approx(20.0)
    plain, _ = resolve_prior({"lat": LAT0, "lon": LON0, "heading_deg": 10.0}, {}, [], T0, 1.5)
    assert plain is not None and plain.heading_deg == pytest.approx(10.0)


def test_turned_step_turns_a_telemetry_step_and_its_covariance_clockwise() -> None:
    step = {"from_frame": "a", "d_east_m": 0.0, "d_north_m": 10.0, "heading_deg": 350.0,
            "cov_m2": [[4.0, 0.0], [0.0, 1.0]], "heading_source": "telemetry",
            "heading_offset_deg": 1.0}
    out = turned_step(step, 91.0)  # 90° more than it had
    assert out["d_east_m"] == pytest.approx(10.0) and out["d_north_m"] == pytest.approx(0.0)
    assert np.array(out["cov_m2"]) == pytest.approx(np.array([[1.0, 0.0], [0.0, 4.0]]))
    assert out["heading_deg"] == pytest.approx(80.0) and out["heading_offset_deg"] == 91.0
    assert turned_step({**step, "heading_source": "fix"}, 91.0)["d_north_m"] == 10.0
    assert turned_step(step, 1.0) is step


def test_a_gnss_jump_is_left_out_of_the_offset() -> None:
    fixes = _steps(3.0, n=10)
    jumped = fixes[5]["telemetry"]
    fixes[5]["telemetry"] = {**jumped, "lat": jumped["lat"] + 4e-5}  # 4.5 m north
    found = heading_offset(fixes)
    assert found is not None and found["steps"] == 7  # the two steps at the jump are out
    assert found["deg"] == pytest.approx(3.0, abs=0.01)
