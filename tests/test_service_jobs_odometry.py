"""A batch job as a sequence: consecutive frames registered to each other, the step stored with
the fix, the track bridging frames without a fix, and the track narrowing the next search.

Frames are real pixels (crops of a synthetic texture along a turning path, PNG-encoded and
decoded by the service's decoder); the absolute fixes come from a stand-in engine that knows the
truth (the engine itself is tested elsewhere), so what is tested is the sequence logic.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyproj
import pytest

from lab.bench.synthetic import texture
from models.odometry import frame_features, stretch_of
from service.engine import Prior
from service.imageio import decode_image
from service.jobs import JobRunner
from service.odometry import FEATURES_KEY
from service.store import NewFrame, Store
from service.trajectory import flight_track
from tiles.geodesy import haversine_m, lonlat_to_map, map_to_lonlat, utm_epsg

LAT0, LON0 = 51.366, 15.0  # on a UTM central meridian: grid north is true north
CRS = pyproj.CRS.from_epsg(utm_epsg(LON0, LAT0))
X0, Y0 = lonlat_to_map(CRS, LON0, LAT0)
GSD_M = 0.5  # ground metres per pixel of the texture and of the frames (nadir, no rescale)
WIDTH, HEIGHT = 320, 256
HFOV_DEG = math.degrees(2 * math.atan(WIDTH * GSD_M / 2 / 100.0))  # at 100 m altitude
T0 = 1_700_000_000.0


def _latlon(e: float, n: float) -> tuple[float, float]:
    lon, lat = map_to_lonlat(CRS, X0 + e, Y0 + n)
    return float(lat), float(lon)


def _path(n: int) -> list[tuple[float, float, float]]:
    """(east m, north m, heading deg): 8 m steps north, then a 90° turn to the east."""
    out, e, nn, heading = [], 0.0, 0.0, 0.0
    for i in range(n):
        out.append((e, nn, heading))
        if 5 <= i < 11:
            heading = min(heading + 15.0, 90.0)
        e += 8.0 * math.sin(math.radians(heading))
        nn += 8.0 * math.cos(math.radians(heading))
    return out


def _frame(ground: np.ndarray, e: float, n: float, heading_deg: float) -> bytes:
    """The camera's view: ground pixels around (e, n), the frame's top edge facing heading."""
    h, w = ground.shape
    cx, cy = w / 2 + e / GSD_M, h / 2 - n / GSD_M
    m = cv2.getRotationMatrix2D((cx, cy), heading_deg, 1.0)  # ground turned under the camera
    m[:, 2] += (WIDTH / 2 - cx, HEIGHT / 2 - cy)
    crop = cv2.warpAffine(ground, m, (WIDTH, HEIGHT), flags=cv2.INTER_LINEAR)
    ok, png = cv2.imencode(".png", crop)
    assert ok
    return bytes(png.tobytes())


def _engine(truth: dict[str, tuple[float, float, float]], gap: set[str],
            seen: list[Prior], ground_shape: tuple[int, int] | None = None) -> Any:
    """Stand-in for the engine: the truth ±0.5 m as an ok fix, no_match inside the gap. With
    ``ground_shape`` it also hands back what the real one does for a job frame: the frame's
    keypoints (SIFT here) and its homography onto the ground's pixels."""
    rng = np.random.default_rng(0)

    def localize(data: bytes, name: str, prior: Prior, extra: dict[str, Any]) -> dict[str, Any]:
        seen.append(prior)
        if name in gap:
            return {**extra, "status": "no_match", "reason": "stand-in gap"}
        e, n, heading = truth[name]
        lat, lon = _latlon(e + rng.normal(0, 0.5), n + rng.normal(0, 0.5))
        fix = {**extra, "status": "ok", "lat": lat, "lon": lon, "heading_deg": heading,
               "frame_gsd_m": GSD_M, "covariance_m": [[0.25, 0.0], [0.0, 0.25]]}
        if ground_shape is None:
            return fix
        image = _decode(data, name)
        return {**fix, "reference": "ground", "diagnostics": {"model": "stand-in"},
                "homography_px": _to_ground(ground_shape, e, n, heading).tolist(),
                FEATURES_KEY: frame_features(image, stretch_of(image)).features}
    return localize


def _decode(data: bytes, name: str) -> np.ndarray:
    return decode_image(data, name)[0]


@pytest.fixture(scope="module")
def ground() -> np.ndarray:
    return np.asarray(texture(900, 900, bands=1, seed=4)[0])


def _run(tmp_path: Path, ground: np.ndarray, n: int, gap: set[str], *,
         telemetry: bool) -> tuple[list[dict[str, Any]], list[Prior],
                                   list[tuple[float, float, float]]]:
    path = _path(n)
    truth = {f"f{i:02d}": p for i, p in enumerate(path)}
    rng = np.random.default_rng(1)
    frames = []
    for i, (e, nn, heading) in enumerate(path):
        prior: dict[str, Any] = {"altitude_m": 100.0, "hfov_deg": HFOV_DEG,
                                 "heading_deg": heading + rng.normal(0, 1.0)}
        if telemetry or i == 0:
            lat, lon = _latlon(e + 35.0, nn - 20.0)
            prior |= {"lat": lat, "lon": lon, "prior_sigma_m": 50.0}
        frames.append(NewFrame(f"f{i:02d}", T0 + i, prior, _frame(ground, e, nn, heading)))
    seen: list[Prior] = []
    with Store(tmp_path / "s.sqlite") as store:
        store.create_job("j", "fl", frames, {})
        JobRunner(store, _engine(truth, gap, seen), decode=_decode).run_job("j")
        return store.fixes("fl"), seen, path


def test_each_frame_carries_its_step_from_the_one_before(tmp_path: Path,
                                                         ground: np.ndarray) -> None:
    fixes, _, path = _run(tmp_path, ground, 8, set(), telemetry=True)
    assert "odometry" not in fixes[0]
    for k in range(1, 8):
        odo = fixes[k]["odometry"]
        assert odo["from_frame"] == f"f{k - 1:02d}"
        true_step = np.subtract(path[k][:2], path[k - 1][:2])
        assert math.hypot(odo["d_east_m"] - true_step[0],
                          odo["d_north_m"] - true_step[1]) < 0.6, odo
        assert odo["rotation_deg"] == pytest.approx(path[k][2] - path[k - 1][2], abs=1.0)


def test_a_gap_without_fixes_is_bridged_by_odometry(tmp_path: Path, ground: np.ndarray) -> None:
    gap = {f"f{i:02d}" for i in range(4, 14)}  # ten frames, through the turn
    fixes, _, path = _run(tmp_path, ground, 18, gap, telemetry=True)
    track = flight_track(fixes)
    assert len(track.points) == 18
    assert {p.source for p in track.points if p.frame_id in gap} == {"odometry"}
    for p, (e, n, _) in zip(track.points, path, strict=True):
        lat, lon = _latlon(e, n)
        err = haversine_m(lat, lon, p.lat, p.lon)
        assert err < 3.0, (p.frame_id, err)
        assert err < 3.0 * p.sigma_m + 0.5


def test_the_track_narrows_the_search_and_fills_missing_telemetry(tmp_path: Path,
                                                                  ground: np.ndarray) -> None:
    """Priors 40 m off with σ 50 m: from the second frame on, the track (fix + step) is the
    tighter prior; frames with no telemetry position at all are placed by it too."""
    fixes, seen, path = _run(tmp_path, ground, 8, set(), telemetry=False)
    assert fixes[0]["prior_source"] == "telemetry"
    assert {f["prior_source"] for f in fixes[1:]} == {"motion_model"}
    for prior, (e, n, _) in zip(seen[1:], path[1:], strict=True):
        lat, lon = _latlon(e, n)
        assert haversine_m(lat, lon, prior.lat, prior.lon) < 5.0
        assert prior.sigma_m is not None and prior.sigma_m < 20.0
    fixes, seen, _ = _run(tmp_path / "b", ground, 8, set(), telemetry=True)
    assert {f["prior_source"] for f in fixes[1:]} == {"track"}
    assert all(p.sigma_m is not None and p.sigma_m < 20.0 for p in seen[1:])


def _to_ground(shape: tuple[int, int], e: float, n: float, heading_deg: float) -> np.ndarray:
    """Frame px → ground px of ``_frame``'s view."""
    h, w = shape
    cx, cy = w / 2 + e / GSD_M, h / 2 - n / GSD_M
    m = cv2.getRotationMatrix2D((cx, cy), heading_deg, 1.0)
    m[:, 2] += (WIDTH / 2 - cx, HEIGHT / 2 - cy)
    return np.linalg.inv(np.vstack([m, [0.0, 0.0, 1.0]]))


def _run_keypoints(tmp_path: Path, ground: np.ndarray, n: int, gap: set[str],
                   ) -> tuple[list[dict[str, Any]], list[Prior], list[tuple[float, float, float]]]:
    path = _path(n)
    truth = {f"f{i:02d}": p for i, p in enumerate(path)}
    frames = []
    for i, (e, nn, heading) in enumerate(path):
        lat, lon = _latlon(e + 35.0, nn - 20.0)
        prior = {"altitude_m": 100.0, "hfov_deg": HFOV_DEG, "heading_deg": heading,
                 "lat": lat, "lon": lon, "prior_sigma_m": 50.0}
        frames.append(NewFrame(f"f{i:02d}", T0 + i, prior, _frame(ground, e, nn, heading)))
    seen: list[Prior] = []
    with Store(tmp_path / "s.sqlite") as store:
        store.create_job("j", "fl", frames, {})
        engine = _engine(truth, gap, seen, ground.shape[:2])
        JobRunner(store, engine, decode=_decode).run_job("j")
        return store.fixes("fl"), seen, path


def test_the_engines_keypoints_register_the_pair_and_the_next_frame_is_extrapolated(
        tmp_path: Path, ground: np.ndarray) -> None:
    """With the engine's keypoints of both frames, the pair is registered from them (no SIFT
    extraction) and the next frame's placement is predicted at constant velocity and turn rate:
    within 1.5 px on the straight legs, within 6 px where the turn starts or ends."""
    fixes, seen, path = _run_keypoints(tmp_path, ground, 16, set())
    assert all(FEATURES_KEY not in f for f in fixes)  # never stored
    assert "features" not in fixes[1]["odometry"]  # no step before frame 1: SIFT predicts it
    for k in range(2, 16):
        odo = fixes[k]["odometry"]
        assert odo["features"] == "engine:stand-in", (k, odo)
        true_step = np.subtract(path[k][:2], path[k - 1][:2])
        assert math.hypot(odo["d_east_m"] - true_step[0],
                          odo["d_north_m"] - true_step[1]) < 0.6, (k, odo)
    for k in range(1, 16):
        prior = seen[k]
        assert prior.predicted_reference == "ground" and prior.predicted_px is not None
        e, n, heading = path[k]
        truth = _to_ground(ground.shape[:2], e, n, heading) @ [WIDTH / 2, HEIGHT / 2, 1.0]
        guess = np.array(prior.predicted_px) @ [WIDTH / 2, HEIGHT / 2, 1.0]
        miss = float(np.hypot(*(guess[:2] / guess[2] - truth[:2] / truth[2])))
        turning = path[k][2] != path[k - 1][2] or path[k - 1][2] != path[k - 2][2]
        assert miss < (6.0 if turning else 1.5), (k, miss)


def test_a_frame_without_keypoints_is_registered_by_sift(tmp_path: Path,
                                                         ground: np.ndarray) -> None:
    """Frames where the engine finds nothing (a gap) get their step by SIFT, and the chain
    goes back to the engine's keypoints after them; the track has no hole."""
    gap = {"f05", "f06", "f07"}
    fixes, _, path = _run_keypoints(tmp_path, ground, 12, gap)
    kinds = [fixes[k]["odometry"].get("features", "sift") for k in range(1, 12)]
    assert kinds[4:8] == ["sift"] * 4  # frames 5-7 and the pair after them
    assert kinds[9:] == ["engine:stand-in"] * 2
    track = flight_track(fixes)
    for p, (e, n, _) in zip(track.points, path, strict=True):
        lat, lon = _latlon(e, n)
        assert haversine_m(lat, lon, p.lat, p.lon) < 3.0, p.frame_id


@pytest.mark.parametrize("keypoints", [False, True], ids=["sift-measured", "extrapolated"])
def test_a_frame_without_telemetry_takes_heading_and_camera_from_the_one_before(
        tmp_path: Path, ground: np.ndarray, keypoints: bool) -> None:
    """Every third frame has no telemetry at all: its prior's heading is the frame before it
    turned by the rotation (measured by SIFT, or extrapolated at constant turn rate when the
    engine's keypoints register the pair afterwards: off by the change of turn rate where a
    turn starts or ends), its altitude that frame's scaled by the scale change, its field of
    view the camera's, so it is searched like a frame with telemetry."""
    path = _path(12)
    truth = {f"f{i:02d}": p for i, p in enumerate(path)}
    frames = []
    for i, (e, nn, heading) in enumerate(path):
        lat, lon = _latlon(e + 20.0, nn - 10.0)
        prior = None if i % 3 == 2 else {"altitude_m": 100.0, "hfov_deg": HFOV_DEG,
                                         "heading_deg": heading, "lat": lat, "lon": lon,
                                         "prior_sigma_m": 50.0}
        frames.append(NewFrame(f"f{i:02d}", T0 + i, prior, _frame(ground, e, nn, heading)))
    seen: list[Prior] = []
    with Store(tmp_path / "s.sqlite") as store:
        store.create_job("j", "fl", frames, {})
        engine = _engine(truth, set(), seen, ground.shape[:2] if keypoints else None)
        JobRunner(store, engine, decode=_decode).run_job("j")
    for i in range(2, 12, 3):
        prior = seen[i]
        turn_rate_changed = path[i][2] - path[i - 1][2] != path[i - 1][2] - path[i - 2][2]
        tolerance = 16.0 if keypoints and turn_rate_changed else 1.5
        assert prior.heading_deg is not None
        off = (prior.heading_deg - path[i][2] + 180.0) % 360.0 - 180.0
        assert abs(off) <= tolerance, (i, prior.heading_deg, path[i][2])
        assert prior.altitude_m == pytest.approx(100.0, rel=0.03), i
        assert prior.hfov_deg == pytest.approx(HFOV_DEG)
        assert prior.heading_hint_deg is None


def test_nothing_is_carried_without_the_frame_before(tmp_path: Path, ground: np.ndarray) -> None:
    """The first frame of a flight has only what it brings (no heading, no camera)."""
    e, n, heading = _path(1)[0]
    lat, lon = _latlon(e, n)
    frames = [NewFrame("f00", T0, {"lat": lat, "lon": lon, "prior_sigma_m": 30.0},
                       _frame(ground, e, n, heading))]
    seen: list[Prior] = []
    with Store(tmp_path / "s.sqlite") as store:
        store.create_job("j", "fl", frames, {})
        JobRunner(store, _engine({"f00": (e, n, heading)}, set(), seen),
                  decode=_decode).run_job("j")
    assert (seen[0].heading_deg, seen[0].altitude_m, seen[0].hfov_deg) == (None, None, None)


def test_fused_gsd_leaves_out_a_range_off_the_surface_the_image_shows() -> None:
    from service.odometry import fused_gsd

    carried = (0.50, 0.02)
    g, s = fused_gsd((0.51, 0.03), carried)  # agrees: averaged by inverse variance
    assert 0.50 < g < 0.51 and s < 0.02
    assert fused_gsd((0.68, 0.03), carried) == carried  # a 35 % jump the image did not see
    # ... unless the previous frame's range (carried the same way) agrees with it: the
    # carried value is the wrong one
    assert fused_gsd((0.68, 0.03), carried, previous_telemetry_m=0.69) == (0.68, 0.03)
    assert fused_gsd(None, carried) == carried and fused_gsd((0.5, 0.03), None) == (0.5, 0.03)


def test_a_laser_range_through_a_canopy_gap_does_not_lengthen_the_step(
        tmp_path: Path, ground: np.ndarray) -> None:
    """Frame 3's range is 35 % long (the laser hit the floor through a gap): the image's
    scale did not change, so the step from frame 3 keeps the carried GSD."""
    path = _path(8)
    truth = {f"f{i:02d}": p for i, p in enumerate(path)}
    frames = []
    for i, (e, nn, heading) in enumerate(path):
        frames.append(NewFrame(f"f{i:02d}", T0 + i, {
            "altitude_m": 135.0 if i == 3 else 100.0, "hfov_deg": HFOV_DEG,
            "heading_deg": heading, **({} if i else dict(zip(("lat", "lon"), _latlon(e, nn),
                                                           strict=True)))},
            _frame(ground, e, nn, heading)))
    seen: list[Prior] = []
    with Store(tmp_path / "s.sqlite") as store:
        store.create_job("j", "fl", frames, {})
        JobRunner(store, _engine(truth, set(f"f{i:02d}" for i in range(1, 8)), seen),
                  decode=_decode).run_job("j")
        fixes = store.fixes("fl")
    for k in range(1, 8):
        odo = fixes[k]["odometry"]
        true_step = np.subtract(path[k][:2], path[k - 1][:2])
        assert math.hypot(odo["d_east_m"] - true_step[0],
                          odo["d_north_m"] - true_step[1]) < 0.6, (k, odo)


def _dense_engine(truth: dict[str, tuple[float, float, float]], noise_m: float) -> Any:
    """Stand-in for the dense stage: every frame placed ``noise_m`` (1-σ) from the truth,
    ``low_confidence`` (σ 8 m), with the heading and GSD its search measured (±2°, ±2 %)."""
    rng = np.random.default_rng(11)

    def localize(data: bytes, name: str, prior: Prior, extra: dict[str, Any]) -> dict[str, Any]:
        e, n, heading = truth[name]
        lat, lon = _latlon(e + rng.normal(0, noise_m), n + rng.normal(0, noise_m))
        return {**extra, "status": "low_confidence", "lat": lat, "lon": lon,
                "heading_deg": heading + rng.normal(0, 2.0),
                "frame_gsd_m": GSD_M * (1 + rng.normal(0, 0.02)),
                "covariance_m": [[64.0, 0.0], [0.0, 64.0]], "diagnostics": {"dense": {}}}
    return localize


def _rough_flight(tmp_path: Path, ground: np.ndarray, seed: int) -> list[dict[str, Any]]:
    """16 frames through a 90° turn, telemetry heading ±10° and range ±10 % off on every
    frame, dense placements 4 m off: the stored fixes."""
    path = _path(16)
    truth = {f"f{i:02d}": p for i, p in enumerate(path)}
    rng = np.random.default_rng(seed)
    frames = []
    for i, (e, nn, heading) in enumerate(path):
        lat, lon = _latlon(e + 20.0, nn - 15.0)
        frames.append(NewFrame(f"f{i:02d}", T0 + i, {
            "lat": lat, "lon": lon, "prior_sigma_m": 25.0, "hfov_deg": HFOV_DEG,
            "altitude_m": 100.0 * float(rng.uniform(0.9, 1.1)),
            "heading_deg": heading + float(rng.uniform(-10, 10))},
            _frame(ground, e, nn, heading)))
    with Store(tmp_path / f"s{seed}.sqlite") as store:
        store.create_job("j", "fl", frames, {})
        JobRunner(store, _dense_engine(truth, 4.0), decode=_decode).run_job("j")
        return store.fixes("fl")


def test_the_track_smooths_rough_telemetry_headings(tmp_path: Path, ground: np.ndarray,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """Over four such flights, the track with the steps' heading smoothed along the flight
    (``service.headings``) is closer to the truth than with the steps as measured (RMS
    1.0–1.5 m against 1.2–2.8 m; one of the four gains nothing)."""
    import service.trajectory as trajectory

    truth = {f"f{i:02d}": p for i, p in enumerate(_path(16))}
    flights = [_rough_flight(tmp_path, ground, seed) for seed in (12, 13, 14, 15)]
    assert all(f["odometry"]["heading_source"] == "telemetry" for fl in flights for f in fl[1:])

    def track_rms() -> float:
        errors = [haversine_m(*_latlon(*truth[p.frame_id][:2]), p.lat, p.lon)
                  for fixes in flights for p in flight_track(fixes).points]
        return float(np.sqrt(np.mean(np.square(errors))))

    smoothed = track_rms()
    monkeypatch.setattr(trajectory, "smoothed_headings", lambda _: {})
    measured = track_rms()
    assert smoothed < 0.8 * measured, (smoothed, measured)


def test_a_windowed_fix_counts_its_inliers_over_the_whole_frame() -> None:
    from service.odometry import frame_inliers

    assert frame_inliers({"inliers": 120}) == 120
    assert frame_inliers({"inliers": 0}) is None and frame_inliers({}) is None
    window = {"tracked": {"window": {"share": 0.5, "inliers": 120, "used": True}}}
    assert frame_inliers({"inliers": 120, "diagnostics": window}) == 240
    window["tracked"]["window"]["used"] = False  # the whole frame was matched after it
    assert frame_inliers({"inliers": 300, "diagnostics": window}) == 300
    assert frame_inliers({"inliers": 7, "diagnostics": {"dense": {}}}) is None
