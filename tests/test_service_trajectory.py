"""Trajectory assembly: time order, Kalman + RTS smoothing, outlier gating, renderers."""

from __future__ import annotations

import csv
import io
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from service.trajectory import (
    Observation,
    assemble,
    forward_filter,
    local_crs,
    predict_prior,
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


def test_restart_after_consecutive_outliers() -> None:
    """The filter restarts when the motion model keeps disagreeing (e.g. a wrong first fix)."""
    obs, _ = flight(12, sigma=1.0)
    lon, lat = _lonlat(-2000, 0)
    obs[0] = Observation("f000", obs[0].t, "ok", lat, lon, ((1.0, 0.0), (0.0, 1.0)))
    crs = local_crs(obs)
    assert crs is not None
    steps = forward_filter(obs, crs, 0.5)
    assert steps[-1].segment == 1 and steps[-1].measured


def test_renderers() -> None:
    obs, _ = flight(6)
    track = assemble(obs)
    fixes = [{"frame_id": o.frame_id, "t": o.t, "time": "x", "status": o.status, "lat": o.lat,
              "lon": o.lon, "sigma_m": 3.0} for o in obs]
    gj = to_geojson(track, fixes)
    assert gj["type"] == "FeatureCollection"
    assert gj["features"][0]["geometry"]["type"] == "LineString"
    assert len(gj["features"]) == 1 + len(obs)
    root = ET.fromstring(to_gpx(track, "f&1"))
    ns = {"g": "http://www.topografix.com/GPX/1/1"}
    assert len(root.findall(".//g:trkpt", ns)) == len(obs)
    assert root.find(".//g:trk/g:name", ns).text == "f&1"  # type: ignore[union-attr]
    rows = list(csv.DictReader(io.StringIO(to_csv(track, fixes))))
    assert len(rows) == len(obs) and float(rows[0]["lat"]) == pytest.approx(track.points[0].lat)
    assert assemble([]).points == ()
