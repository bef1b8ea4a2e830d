"""Trajectory assembly: time order, the robust smoother (turns, outliers, odometry, priors),
the block-tridiagonal solve, renderers."""

from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence

import numpy as np
import pytest

from service.trajectory import (
    DENSE_MAX_STATES,
    Observation,
    Step,
    TrackPoint,
    assemble,
    predict_prior,
    solve_tridiagonal,
    to_csv,
    to_geojson,
    to_gpx,
)
from tiles.geodesy import haversine_m, map_to_lonlat, utm_epsg

LAT0, LON0 = 37.0, -119.0
CRS = f"EPSG:{utm_epsg(LON0, LAT0)}"


def _lonlat(e: float, n: float) -> tuple[float, float]:
    import pyproj

    crs = pyproj.CRS(CRS)
    from tiles.geodesy import lonlat_to_map

    x0, y0 = lonlat_to_map(crs, LON0, LAT0)
    lon, lat = map_to_lonlat(crs, x0 + e, y0 + n)
    return float(lon), float(lat)


def flight(n: int = 40, sigma: float = 3.0, seed: int = 0,
           ) -> tuple[list[Observation], list[tuple[float, float]]]:
    """A 10 m/s north-east flight, one fix a second with `sigma` m noise."""
    rng = np.random.default_rng(seed)
    obs, truth = [], []
    for i in range(n):
        e, nn = 6.0 * i, 8.0 * i
        lon, lat = _lonlat(e, nn)
        truth.append((lat, lon))
        mlon, mlat = _lonlat(e + rng.normal(0, sigma), nn + rng.normal(0, sigma))
        cov = ((sigma ** 2, 0.0), (0.0, sigma ** 2))
        obs.append(Observation(f"f{i:03d}", 1000.0 + i, "ok", mlat, mlon, cov))
    return obs, truth


def test_smoothing_beats_raw_fixes_and_estimates_velocity() -> None:
    obs, truth = flight()
    track = assemble(obs, accel_sigma=0.5)
    assert len(track.points) == len(obs)
    raw = [haversine_m(t[0], t[1], o.lat, o.lon) for t, o in zip(truth, obs, strict=True)]
    smooth = [haversine_m(t[0], t[1], p.lat, p.lon) for t, p in zip(truth, track.points,
                                                                      strict=True)]
    assert np.sqrt(np.mean(np.square(smooth))) < 0.6 * np.sqrt(np.mean(np.square(raw)))
    mid = track.points[20]
    assert mid.velocity_mps == pytest.approx((6.0, 8.0), abs=1.0)
    assert mid.speed_mps == pytest.approx(10.0, abs=1.0)
    assert mid.course_deg == pytest.approx(math.degrees(math.atan2(6, 8)), abs=5)
    assert 0.3 < mid.sigma_m < 3.0
    # calibrated: smoothed errors are consistent with the smoothed covariance
    nees = []
    for t, p in zip(truth, track.points, strict=True):
        d = haversine_m(t[0], t[1], p.lat, p.lon)
        nees.append(d ** 2 / (np.trace(np.array(p.position_cov_m2)) / 2))
    assert 0.5 < float(np.mean(nees)) < 5.0


def test_order_is_by_timestamp_not_arrival() -> None:
    obs, _ = flight(12)
    shuffled = [obs[i] for i in np.random.default_rng(2).permutation(len(obs))]
    a, b = assemble(obs), assemble(shuffled)
    assert [p.frame_id for p in b.points] == [o.frame_id for o in obs]
    assert [p.lat for p in a.points] == pytest.approx([p.lat for p in b.points])


def test_outlier_is_gated_and_does_not_drag_the_track() -> None:
    obs, truth = flight(30, sigma=2.0)
    bad_lon, bad_lat = _lonlat(6.0 * 15 + 300, 8.0 * 15)
    obs[15] = Observation("f015", obs[15].t, "ok", bad_lat, bad_lon,
                          ((4.0, 0.0), (0.0, 4.0)))
    track = assemble(obs, accel_sigma=0.5)
    p = track.points[15]
    assert p.gated and not p.measured
    assert haversine_m(truth[15][0], truth[15][1], p.lat, p.lon) < 6.0


def test_no_match_frames_are_bridged_by_the_motion_model() -> None:
    obs, truth = flight(20, sigma=1.0)
    for i in (8, 9, 10):
        obs[i] = Observation(obs[i].frame_id, obs[i].t, "no_match")
    track = assemble(obs, accel_sigma=0.5)
    p = track.points[9]
    assert not p.measured
    assert haversine_m(truth[9][0], truth[9][1], p.lat, p.lon) < 4.0
    assert p.sigma_m > track.points[3].sigma_m


def test_predict_prior_carries_the_last_fix_forward() -> None:
    obs, _ = flight(10, sigma=1.0)
    lat, lon, sigma = predict_prior(obs, 1000.0 + 15) or (0.0, 0.0, 0.0)
    elon, elat = _lonlat(6.0 * 15, 8.0 * 15)
    assert 1.0 < sigma < 30.0
    assert haversine_m(lat, lon, elat, elon) < 3.0 * sigma
    assert predict_prior([Observation("x", 1.0, "no_match")], 2.0) is None


def test_a_wrong_first_fix_is_rejected_by_the_flight() -> None:
    """A first fix 2 km off (a wrong match) is outvoted by the fixes after it."""
    obs, truth = flight(12, sigma=1.0)
    lon, lat = _lonlat(-2000, 0)
    obs[0] = Observation("f000", obs[0].t, "ok", lat, lon, ((1.0, 0.0), (0.0, 1.0)))
    track = assemble(obs, accel_sigma=0.5)
    assert track.points[0].gated and track.points[0].source == "predicted"
    assert all(p.measured for p in track.points[1:])
    assert haversine_m(truth[0][0], truth[0][1], track.points[0].lat, track.points[0].lon) < 6.0


def turning_flight(n: int, speed_mps: float, interval_s: float, turns: list[tuple[int, float]],
                   rate_dps: float = 15.0) -> list[tuple[float, float]]:
    """East/north truth of a flight starting north that turns by ``angle`` at frame k at
    ``rate_dps`` (a banked turn, not a corner)."""
    pos, course, out, sub = np.zeros(2), 0.0, [], 20
    for i in range(n):
        out.append((float(pos[0]), float(pos[1])))
        for s in range(sub):
            t = (i + s / sub) * interval_s
            for k, angle in turns:
                if k * interval_s <= t < k * interval_s + abs(angle) / rate_dps:
                    course += math.copysign(rate_dps, angle) * interval_s / sub
            rad = math.radians(course)
            pos = pos + speed_mps * interval_s / sub * np.array([math.sin(rad), math.cos(rad)])
    return out


def _observe(truth: list[tuple[float, float]], interval_s: float, sigma: float, seed: int,
             ) -> list[Observation]:
    rng = np.random.default_rng(seed)
    out = []
    for i, (e, n) in enumerate(truth):
        lon, lat = _lonlat(e + rng.normal(0, sigma), n + rng.normal(0, sigma))
        out.append(Observation(f"f{i:03d}", 1000.0 + i * interval_s, "ok", lat, lon,
                               ((sigma ** 2, 0.0), (0.0, sigma ** 2))))
    return out


def _errors(track_points: Sequence[TrackPoint], truth: list[tuple[float, float]],
            ) -> tuple[list[float], list[float]]:
    """(error m, e^T P^-1 e) per point, in the test's UTM frame."""
    import pyproj

    from tiles.geodesy import lonlat_to_map

    crs = pyproj.CRS(CRS)
    x0, y0 = lonlat_to_map(crs, LON0, LAT0)
    errs, nees = [], []
    for p, (e, n) in zip(track_points, truth, strict=True):
        x, y = lonlat_to_map(crs, p.lon, p.lat)
        d = np.array([x - x0 - e, y - y0 - n])
        errs.append(float(np.hypot(*d)))
        nees.append(float(d @ np.linalg.solve(np.array(p.position_cov_m2), d)))
    return errs, nees


@pytest.mark.parametrize(("speed", "interval", "turns", "rate"), [
    (15.0, 1.0, [(5, 90.0)], 15.0),  # the 12-frame flight of the issue, one 90° turn
    (15.0, 1.0, [(5, 90.0)], 90.0),  # a hard 90° turn within a second
    (25.0, 0.5, [(10, 180.0)], 20.0),  # a U-turn at 25 m/s
    (5.0, 2.0, [(5, -180.0)], 10.0),
])
def test_turns_keep_every_good_fix_and_an_honest_covariance(
        speed: float, interval: float, turns: list[tuple[int, float]], rate: float) -> None:
    nees_all: list[float] = []
    for seed in range(3):
        truth = turning_flight(24, speed, interval, turns, rate)
        track = assemble(_observe(truth, interval, 0.7, seed))
        errs, nees = _errors(track.points, truth)
        assert not any(p.gated for p in track.points)
        assert max(errs) < 3.0
        nees_all += nees
    assert 0.5 < float(np.mean(nees_all)) < 3.0  # χ²(2): mean 2
    assert sum(x > 11.83 for x in nees_all) <= 1  # 3σ (χ² 2-dof 0.9973)


def test_odometry_bridges_a_gap_with_a_growing_covariance() -> None:
    truth = turning_flight(40, 15.0, 1.0, [(10, 90.0)])
    obs = _observe(truth, 1.0, 0.7, 1)
    rng = np.random.default_rng(5)
    for i in range(1, len(obs)):
        d = np.subtract(truth[i], truth[i - 1]) + rng.normal(0, 0.3, 2)
        step = Step(f"f{i - 1:03d}", float(d[0]), float(d[1]), ((0.09, 0.0), (0.0, 0.09)))
        gap = 15 <= i < 25
        obs[i] = Observation(obs[i].frame_id, obs[i].t, "no_match" if gap else "ok",
                             None if gap else obs[i].lat, None if gap else obs[i].lon,
                             None if gap else obs[i].covariance_m, odometry=step)
    track = assemble(obs)
    errs, nees = _errors(track.points, truth)
    assert [p.source for p in track.points[15:25]] == ["odometry"] * 10
    assert max(errs[15:25]) < 3.0 and max(nees) < 11.83
    assert track.points[20].sigma_m > track.points[16].sigma_m > track.points[12].sigma_m
    # without odometry the motion model alone drifts further and says so
    plain = assemble([dataclasses.replace(o, odometry=None) for o in obs])
    assert plain.points[20].sigma_m > 2 * track.points[20].sigma_m


def test_a_telemetry_prior_and_odometry_alone_give_every_frame_a_position() -> None:
    """The GNSS-denied case: the first frame's last GNSS fix as a prior, then steps only."""
    import pyproj

    from tiles.geodesy import ground_to_map

    truth = [(0.6 * i, 6.0 * i) for i in range(24)]  # UTM grid metres
    lon, lat = _lonlat(0.0, 0.0)
    to_true = np.linalg.inv(ground_to_map(pyproj.CRS(CRS), lon, lat))  # odometry is true E/N
    obs = [Observation("f000", 1000.0, "out_of_coverage", prior=(lat, lon, 2.0))]
    for i in range(1, 24):
        d = to_true @ np.subtract(truth[i], truth[i - 1])
        obs.append(Observation(f"f{i:03d}", 1000.0 + 1.6 * i, "out_of_coverage",
                               odometry=Step(f"f{i - 1:03d}", float(d[0]), float(d[1]),
                                             ((0.04, 0.0), (0.0, 0.04)))))
    track = assemble(obs)
    assert len(track.points) == 24
    assert {p.source for p in track.points} == {"odometry"}
    alone = assemble(obs[:1])
    assert alone.points[0].source == "prior" and alone.points[0].sigma_m == pytest.approx(2.0)
    errs, _ = _errors(track.points, truth)
    assert max(errs) < 0.5
    sigmas = [p.sigma_m for p in track.points]
    assert all(b > a for a, b in itertools.pairwise(sigmas))


def test_a_wrong_odometry_step_is_rejected() -> None:
    truth = [(0.0, 10.0 * i) for i in range(20)]
    obs = _observe(truth, 1.0, 1.0, 3)
    for i in range(1, 20):
        d = (0.0, 10.0) if i != 9 else (80.0, -40.0)
        obs[i] = dataclasses.replace(obs[i], odometry=Step(f"f{i - 1:03d}", d[0], d[1],
                                                           ((0.04, 0.0), (0.0, 0.04))))
    track = assemble(obs)
    errs, _ = _errors(track.points, truth)
    assert max(errs) < 3.0
    assert all(p.measured for p in track.points)


def test_duplicate_timestamps_and_a_kilometre_jump_do_not_corrupt_the_track() -> None:
    obs, truth = flight(20, sigma=1.0)
    obs[7] = dataclasses.replace(obs[7], t=obs[6].t)  # two frames, one timestamp
    lon, lat = _lonlat(5000.0, 5000.0)
    obs[12] = Observation("f012", obs[12].t, "ok", lat, lon, ((1.0, 0.0), (0.0, 1.0)))
    track = assemble(obs, accel_sigma=0.5)
    assert len(track.points) == 20
    assert track.points[12].gated
    # f007 claims f006's time while its fix is 10 m further on: the track follows the clock
    # (f007 sits with f006, its fix rejected); every other frame stays on its fix
    assert track.points[7].gated
    assert haversine_m(track.points[7].lat, track.points[7].lon, truth[6][0], truth[6][1]) < 3
    assert all(haversine_m(t[0], t[1], p.lat, p.lon) < 3.0
               for i, (t, p) in enumerate(zip(truth, track.points, strict=True)) if i != 7)


@pytest.mark.parametrize("n", [1, 2, 6, DENSE_MAX_STATES, DENSE_MAX_STATES + 1, 70])
def test_block_tridiagonal_solve_matches_the_dense_inverse(n: int) -> None:
    """Either path (the dense inverse up to DENSE_MAX_STATES, the block recursion beyond)."""
    rng = np.random.default_rng(n)
    diag = np.zeros((n, 4, 4))
    upper = rng.normal(0, 0.3, (n - 1, 4, 4))
    dense = np.zeros((4 * n, 4 * n))
    for k in range(n):
        a = rng.normal(0, 1, (4, 4))
        diag[k] = a @ a.T + 6 * np.eye(4)
        dense[4 * k:4 * k + 4, 4 * k:4 * k + 4] = diag[k]
    for k in range(n - 1):
        dense[4 * k:4 * k + 4, 4 * k + 4:4 * k + 8] = upper[k]
        dense[4 * k + 4:4 * k + 8, 4 * k:4 * k + 4] = upper[k].T
    rhs = rng.normal(0, 1, (n, 4))
    sol = solve_tridiagonal(diag, upper, rhs)
    inv = np.linalg.inv(dense)
    assert sol.x.ravel() == pytest.approx(np.linalg.solve(dense, rhs.ravel()), abs=1e-9)
    for k in range(n):
        assert sol.cov[k] == pytest.approx(inv[4 * k:4 * k + 4, 4 * k:4 * k + 4], abs=1e-9)
    for k in range(n - 1):
        assert sol.cross[k] == pytest.approx(inv[4 * k:4 * k + 4, 4 * k + 4:4 * k + 8],
                                             abs=1e-9)


def test_renderers() -> None:
    obs, _ = flight(6)
    track = assemble(obs)
    fixes = [{"frame_id": o.frame_id, "t": o.t, "time": "x", "status": o.status, "lat": o.lat,
              "lon": o.lon, "sigma_m": 3.0} for o in obs]
    gj = to_geojson(track, fixes)
    assert gj["type"] == "FeatureCollection"
    assert [f["geometry"]["type"] for f in gj["features"]] == ["LineString"]
    assert len(gj["features"][0]["geometry"]["coordinates"]) == len(obs)
    for layer, n in (("points", len(track.points)), ("fixes", len(obs))):
        features = to_geojson(track, fixes, layer)["features"]
        assert len(features) == n
        assert {f["geometry"]["type"] for f in features} == {"Point"}  # one layer, one type
    points = to_geojson(track, fixes, "points")["features"]
    assert points[0]["properties"]["source"] == "fix" and "sigma_m" in points[0]["properties"]
    root = ET.fromstring(to_gpx(track, "f&1"))
    ns = {"g": "http://www.topografix.com/GPX/1/1", "irfix": "urn:irfix:gpx:1"}
    assert len(root.findall(".//g:trkpt", ns)) == len(obs)
    assert root.find(".//g:trk/g:name", ns).text == "f&1"  # type: ignore[union-attr]
    assert root.find(".//g:trkpt/g:hdop", ns) is None  # a σ in metres is not a DOP
    sigma = root.find(".//g:trkpt/g:extensions/irfix:sigma_m", ns)
    assert sigma is not None and float(sigma.text or "nan") == pytest.approx(
        track.points[0].sigma_m, abs=0.01)
    rows = list(csv.DictReader(io.StringIO(to_csv(track, fixes))))
    assert len(rows) == len(obs) and float(rows[0]["lat"]) == pytest.approx(track.points[0].lat)
    assert assemble([]).points == ()
