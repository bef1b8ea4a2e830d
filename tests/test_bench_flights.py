"""``irfix-lab bench flights``: the path and camera model, the gap, the metrics, a tiny flight
through the service's job path on a synthetic GeoTIFF, and the command line."""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import rasterio

from lab.bench import flights as fb
from lab.bench.flightsim import (
    FlightPlan,
    Leg,
    RefImage,
    apply,
    fits,
    fly,
    frame_to_ground,
    frame_to_reference,
    hole_px,
    in_hole,
    inside,
    render,
    sample_path,
    write_with_hole,
)
from tests.conftest_flights import CAMERA, synthetic_reference
from tests.conftest_tiles import real_file
from tiles.extract import load_extractor
from tiles.geodesy import haversine_m, lonlat_to_map, map_to_lonlat, parse_crs


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> RefImage:
    return synthetic_reference(tmp_path_factory.mktemp("ref"))


def plan(name: str = "t", legs: tuple[Leg, ...] = (Leg(4.0),), speed: float = 10.0,
         interval: float = 1.0, course: float = 90.0, start: tuple[float, float] = (-20, 0),
         **kw: object) -> FlightPlan:
    return FlightPlan(name, "synthetic", speed, interval, start, course, legs, CAMERA,
                      **kw)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# paths and the camera


def test_uturn_headings_cover_180_degrees_at_the_turn_rate() -> None:
    p = plan(legs=(Leg(3.0), Leg(10.0, 18.0), Leg(3.0)), speed=25.0, interval=0.5)
    path = sample_path(p)
    assert len(path) == 33
    assert path[0].course_deg == pytest.approx(90.0)
    assert path[-1].course_deg == pytest.approx(270.0)
    steps = [(b.course_deg - a.course_deg) % 360 for a, b in itertools.pairwise(path)]
    assert sum(steps) == pytest.approx(180.0)
    assert max(steps) <= 18.0 * 0.5 + 1e-9  # never faster than the turn rate: no corner
    # the U-turn's diameter is 2 v / ω, and the way back runs beside the way out
    diameter = 2 * 25.0 / math.radians(18.0)
    assert path[0].north_m - path[-1].north_m == pytest.approx(diameter, rel=1e-6)
    assert path[-1].east_m == pytest.approx(path[0].east_m, abs=1e-6)


def test_path_moves_at_the_plan_speed() -> None:
    path = sample_path(plan(legs=(Leg(5.0), Leg(9.0, -10.0), Leg(5.0)), speed=5.0,
                            interval=1.0))
    for a, b in itertools.pairwise(path):
        chord = math.hypot(b.east_m - a.east_m, b.north_m - a.north_m)
        assert 4.99 <= chord <= 5.0 + 1e-9  # a chord of an arc is barely shorter


def _snap_to_pixel_centre(ref: RefImage, e: float, n: float) -> tuple[float, float, int, int]:
    """The local (east, north) of the centre of the reference pixel holding (e, n), and that
    pixel's (column, row)."""
    lon, lat = map_to_lonlat(parse_crs(ref.local_crs), e, n)
    x, y = lonlat_to_map(parse_crs(ref.crs), lon, lat)
    col, row = (~ref.transform) @ (x, y)
    c, r = math.floor(col), math.floor(row)
    x, y = ref.transform @ (c + 0.5, r + 0.5)
    lon, lat = map_to_lonlat(parse_crs(ref.crs), x, y)
    e, n = lonlat_to_map(parse_crs(ref.local_crs), lon, lat)
    return float(e), float(n), c, r


def _spot(img: np.ndarray, x0: int, y0: int, half: int) -> tuple[float, float]:
    """Weighted centroid (pixel-corner coordinates) of the bright spot near (x0, y0)."""
    win = img[y0 - half:y0 + half, x0 - half:x0 + half]
    wgt = np.clip(win - np.percentile(win, 90), 0, None)
    yy, xx = np.mgrid[0:2 * half, 0:2 * half]
    return (float((wgt * xx).sum() / wgt.sum()) + x0 - half + 0.5,
            float((wgt * yy).sum() / wgt.sum()) + y0 - half + 0.5)


def test_rendered_frame_centre_and_top_edge_point_where_the_truth_says(
        reference: RefImage) -> None:
    """A white dot at the truth shows at the frame centre (within a reference pixel); one
    20 m ahead on the course shows straight above it: independent of the fitted homography."""
    ref_px = reference.pixels.copy()
    heading = 120.0  # a half-pixel slip of the frame grid shows most in a turned frame
    e0, n0, c0, r0 = _snap_to_pixel_centre(reference, reference.centre_en_m[0] + 10.0,
                                           reference.centre_en_m[1] - 15.0)
    _, _, c1, r1 = _snap_to_pixel_centre(reference, e0 + 20 * math.sin(math.radians(heading)),
                                         n0 + 20 * math.cos(math.radians(heading)))
    for c, r in ((c0, r0), (c1, r1)):
        ref_px[r - 1:r + 2, c - 1:c + 2] = 255
    marked = dataclasses.replace(reference, pixels=ref_px)
    to_ground = frame_to_ground((e0, n0), 100.0, heading, (0.0, 0.0), CAMERA.size_px,
                                CAMERA.hfov_deg)
    to_ref = frame_to_reference(marked, to_ground, CAMERA.size_px)
    img = render(marked, to_ref, CAMERA.size_px, np.random.default_rng(0)).mean(axis=2)
    w, h = CAMERA.size_px
    frame_px_per_ref_px = 0.5 / (2 * 100.0 * math.tan(math.radians(25.0)) / w)
    x, y = _spot(img, w // 2, h // 2, 8)
    assert math.hypot(x - w / 2, y - h / 2) <= 0.5 * frame_px_per_ref_px
    ahead_px = 20 / 0.5 * frame_px_per_ref_px
    x, y = _spot(img, w // 2, round(h / 2 - ahead_px), 8)
    assert x == pytest.approx(w / 2, abs=frame_px_per_ref_px)  # 20 m ahead is straight up
    assert y == pytest.approx(h / 2 - ahead_px, abs=frame_px_per_ref_px)


def test_tilted_camera_still_centres_the_truth() -> None:
    h = frame_to_ground((1000.0, 2000.0), 120.0, 200.0, (4.0, -3.0), (640, 512), 50.0)
    centre = apply(h, np.array([[320.0, 256.0]]))[0]
    assert centre == pytest.approx([1000.0, 2000.0], abs=1e-6)
    square = apply(frame_to_ground((0.0, 0.0), 120.0, 0.0, (0.0, 0.0), (640, 512), 50.0),
                   np.array([[0.0, 0.0], [640.0, 0.0]]))
    assert square[1, 0] - square[0, 0] == pytest.approx(2 * 120 * math.tan(math.radians(25)))
    assert square[0, 1] > 0  # the top edge is north of the centre at heading 0


def test_flight_truth_telemetry_and_silent_frames(reference: RefImage) -> None:
    p = plan(legs=(Leg(30.0),), speed=5.0, interval=1.0, start=(-75.0, 0.0), seed=7)
    frames = fly(reference, p)
    assert fits(reference, frames)
    silent = [f.index for f in frames if f.telemetry is None]
    assert len(silent) == round(0.2 * len(frames)) and min(silent) >= 2
    offsets = []
    for f in frames:
        if f.telemetry is None:
            continue
        assert f.telemetry["prior_sigma_m"] == 50.0
        assert abs((f.telemetry["heading_deg"] - f.heading_deg + 180) % 360 - 180) < 10
        offsets.append((f.index, haversine_m(f.lat, f.lon, f.telemetry["lat"],
                                             f.telemetry["lon"])))
    assert all(29.9 <= d <= 50.1 for _, d in offsets)
    # a drifting bias, not independent noise: neighbouring frames' offsets nearly agree
    by_index = dict(offsets)
    steps = [abs(by_index[i + 1] - by_index[i]) for i in by_index if i + 1 in by_index]
    assert max(steps) < 2.0


def test_hole_covers_exactly_the_gap_frames(reference: RefImage, tmp_path: Path) -> None:
    p = plan(legs=(Leg(13.0),), speed=15.0, start=(-100.0, 0.0), gap=(5, 5))
    frames = fly(reference, p)
    box = hole_px(frames[5:10])
    assert in_hole(frames, box) == list(range(5, 10))
    holed = write_with_hole(reference.path, tmp_path / "hole.tif", box)
    with rasterio.open(holed) as ds:
        mask = ds.read_masks(1)
        assert ds.nodata == 0
    x0, y0, x1, y1 = box
    assert not mask[y0:y1, x0:x1].any()
    assert mask[:y0].all() and mask[y1:].all() and mask[:, :x0].all() and mask[:, x1:].all()


# ---------------------------------------------------------------------------------------------
# metrics


def test_nees_of_known_errors() -> None:
    assert fb.nees((3.0, 4.0), ((9.0, 0.0), (0.0, 16.0))) == pytest.approx(2.0)
    assert fb.nees((1.0, 0.0), ((2.0, 1.0), (1.0, 2.0))) == pytest.approx(2.0 / 3.0)
    lo, hi = fb.nees_band(50)  # χ²(100) at 2.5 % and 97.5 %: 74.22, 129.56
    assert lo == pytest.approx(74.22 / 50, rel=5e-3)
    assert hi == pytest.approx(129.56 / 50, rel=5e-3)


def _row(i: int, **kw: object) -> fb.FrameRow:
    base: dict[str, object] = dict(
        method="sift", flight="f", mode="tracking", frame=i, in_gap=False, has_telemetry=True,
        status="ok", stage="keypoints", prior_source="telemetry", fix_error_m=1.0,
        track_error_m=1.0, nees=2.0, ms=100.0, engine_ms=80.0, budget_s=None, spent_s=None)
    return fb.FrameRow(**{**base, **kw})  # type: ignore[arg-type]


def test_summary_of_rows() -> None:
    rows = [_row(0), _row(1, nees=20.0, track_error_m=3.0, budget_s=1.0, spent_s=1.5,
                 fix_error_m=25.0),
            _row(2, status="no_match", fix_error_m=None, in_gap=True, track_error_m=7.0,
                 budget_s=1.0, spent_s=0.5),
            _row(3, status="no_match", fix_error_m=None, track_error_m=None, nees=None,
                 ms=300.0)]
    (s,) = fb.summarize(rows)
    assert (s.frames, s.placed_share, s.track_share, s.wrong_fixes) == (4, 0.5, 0.75, 1)
    assert s.track_error_m is not None and s.track_error_m.max == 7.0
    assert s.gap_track_error_m is not None and s.gap_track_error_m.max == 7.0
    assert s.nees_mean == pytest.approx(8.0)
    assert s.beyond_3sigma_share == pytest.approx(1 / 3)
    assert s.over_budget == 1 and s.ms_p50 == 100.0
    assert fb.summarize([_row(0)])[0].over_budget is None  # no fix reported a budget
    assert "| sift | f | tracking | 4 | 50 % / 75 % | 1 |" in fb.markdown([s])
    cold = dataclasses.replace(s, mode="cold", ms_p50=250.0,
                               ms_mean=2.5 * (s.ms_mean or 0.0))
    goals = fb.goals_markdown([s, cold]).splitlines()
    assert len(goals) == 3  # one line per (method, flight)
    assert goals[2].startswith("| sift | f | 7.0 m (≤ 10 in gap) ✓ | ✗ | 2.50× ✓ | — | ✗ |")
    live = dataclasses.replace(s, mode="live", ms_mean=1.25 * (s.ms_mean or 0.0))
    goals = fb.goals_markdown([s, cold, live]).splitlines()
    assert goals[2].startswith("| sift | f | 7.0 m (≤ 10 in gap) ✓ | ✗ | 2.50× ✓ | 2.00× |")
    night = [dataclasses.replace(r, flight="thermal-uturn-10mps-1s", gap_track_error_m=None)
             for r in (s, cold)]
    assert "(no goal: thermal fixes are metres off) | ✗ | 2.50× ✓" in fb.goals_markdown(night)


def test_budget_read_from_the_fix_diagnostics() -> None:
    assert fb.over_budget({"diagnostics": {}}) == (None, None)
    assert fb.over_budget({}) == (None, None)
    assert fb.over_budget({"diagnostics": {"budget": {"budget_s": 5, "spent_s": 1.2}}}) == \
        (5.0, 1.2)


# ---------------------------------------------------------------------------------------------
# a tiny flight through the job path


def test_tiny_flight_through_the_job_path(reference: RefImage, tmp_path: Path) -> None:
    """Six frames (one without telemetry), SIFT: tracking, cold and frame-by-frame (live) all
    place the frames within a metre, the silent frame gets its prior from the track."""
    p = plan("tiny", legs=(Leg(5.0),), speed=8.0, start=(-20.0, 10.0), course=60.0, seed=11)
    flight = fb.prepare(p, reference, tmp_path / "work", None)
    silent = [f.index for f in flight.frames if f.telemetry is None]
    assert len(flight.frames) == 6 and len(silent) == 1
    rows = fb.run_flight("sift", load_extractor("sift"), flight, tmp_path / "work", tmp_path)
    tracking = [r for r in rows if r.mode == "tracking"]
    cold = [r for r in rows if r.mode == "cold"]
    live = [r for r in rows if r.mode == "live"]
    assert len(tracking) == len(cold) == len(live) == 6
    assert tracking[silent[0]].prior_source == "motion_model"
    assert {r.prior_source for r in live[1:]} <= {"track", "telemetry"}
    for run in (tracking, cold, live):
        assert all(r.status in fb.PLACED for r in run), [r.status for r in run]
        assert max(r.fix_error_m or 99.0 for r in run) < 1.0
        assert max(r.track_error_m or 99.0 for r in run) < 1.0
        assert all(r.nees is not None and r.ms is not None for r in run)


# ---------------------------------------------------------------------------------------------
# the default flights and the command line


@pytest.mark.realdata
def test_default_flights_fit_their_references(tmp_path: Path) -> None:
    data = real_file("geotiff/rasterio/cogeo.tif").parents[2]
    real_file("cross_modal/stgl_boson/satellite_1536.png")
    refs = {name: fb.reference_for(name, data, tmp_path) for name in ("cogeo", "stgl")}
    world, on_map = fb.thermal_world(refs["stgl"], data)
    speeds, intervals = set(), set()
    for name in fb.DEFAULT_FLIGHTS:
        p = fb.FLIGHTS[name]
        speeds.add(p.speed_mps)
        intervals.add(p.interval_s)
        if p.imagery is not None:  # rendered from the thermal map: on the map, not beside it
            frames = fly(world, p)
            assert all(inside(f.footprint_px, on_map) for f in frames), name
            assert min(float(f.image.mean()) for f in frames) > 20  # thermal, not the zeros
            continue
        frames = fly(refs[p.reference], p)
        assert fits(refs[p.reference], frames), name
        if p.gap is not None:
            box = hole_px(frames[p.gap[0]:p.gap[0] + p.gap[1]])
            held = in_hole(frames, box)  # the hole is a box: across a turn it holds more
            assert set(range(p.gap[0], p.gap[0] + p.gap[1])) <= set(held)
    assert speeds == {5.0, 10.0, 15.0, 25.0} and intervals == {0.5, 1.0, 2.0}


@pytest.mark.realdata
def test_the_thermal_map_lies_where_the_data_readme_aligns_it(tmp_path: Path) -> None:
    """GT.json's thermal == satellite[512:1024, 512:1024], moved 6 px east and 1 px south."""
    import cv2

    thermal_png = real_file("cross_modal/stgl_boson/thermal_512.png")
    data = thermal_png.parents[2]
    world, box = fb.thermal_world(fb.reference_for("stgl", data, tmp_path), data)
    assert box == (518, 513, 1030, 1025)
    thermal = cv2.imread(str(thermal_png), cv2.IMREAD_GRAYSCALE)
    assert np.array_equal(world.pixels[513:1025, 518:1030, 0], thermal)
    assert not world.pixels[:513].any() and not world.pixels[:, 1030:].any()


def test_command_registered_and_refuses_missing_data(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    from lab.commands.bench import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["bench", "flights", "--data", str(tmp_path / "none"),
                              "--work", str(tmp_path / "work"), "--methods", "sift"])
    assert args.flights == list(fb.DEFAULT_FLIGHTS) and args.methods == ["sift"]
    assert args.handler(args) == 2
    assert "reference not found" in capsys.readouterr().err
    args = parser.parse_args(["bench", "flights", "--limit", "1"])
    assert args.handler(args) == 2
