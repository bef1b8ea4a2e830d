"""Geodesy: working-CRS choice, transforms, distances; hypothesis round trips."""

from __future__ import annotations

import math

import numpy as np
import pyproj
import pytest
from affine import Affine
from hypothesis import given, settings
from hypothesis import strategies as st

from tiles.errors import UnknownCRSError
from tiles.geodesy import (
    choose_working_crs,
    crs_string,
    haversine_m,
    is_metric,
    lonlat_to_map,
    map_to_lonlat,
    metres_to_map_units,
    parse_crs,
    scale_error,
    utm_epsg,
)
from tiles.grid import WorkingFrame, map_to_pixel, pixel_to_map

# (CRS, x of the top-left corner, y of the top-left corner, pixel size in CRS units)
FRAMES = [
    ("EPSG:32633", 600_000.0, 5_340_000.0, 0.5),  # UTM north
    ("EPSG:32756", 330_000.0, 6_250_000.0, 2.0),  # UTM south (Sydney)
    ("EPSG:3857", 14_321_853.1, 4_533_021.5, 0.597),  # Web Mercator (cogeo.tif)
    ("EPSG:2056", 2_600_000.0, 1_200_000.0, 0.1),  # Swiss LV95
    ("EPSG:4326", 11.5, 48.2, 5e-6),  # geographic, degrees
]


def test_utm_epsg() -> None:
    assert utm_epsg(16.37, 48.21) == 32633
    assert utm_epsg(151.2, -33.9) == 32756
    assert utm_epsg(-180.0, 10.0) == 32601
    assert utm_epsg(180.0, 10.0) == 32660
    assert utm_epsg(5.32, 60.39) == 32632  # Bergen: zone 32V is widened west to 3° E
    assert utm_epsg(2.9, 60.0) == 32631 and utm_epsg(5.32, 55.9) == 32631
    assert utm_epsg(15.6, 78.2) == 32633  # Longyearbyen, Svalbard: 33X
    assert utm_epsg(8.9, 79.0) == 32631 and utm_epsg(25.0, 80.0) == 32635
    assert utm_epsg(40.0, 80.0) == 32637 and utm_epsg(15.6, 71.9) == 32633
    with pytest.raises(ValueError):
        utm_epsg(200.0, 0.0)


def test_working_crs_native_when_metric_and_true_to_scale() -> None:
    utm = parse_crs("EPSG:32617")
    assert choose_working_crs(utm, -81.99, 29.69) == utm
    swiss = parse_crs("EPSG:2056")
    assert choose_working_crs(swiss, 8.2, 46.8) == swiss


@pytest.mark.parametrize(("crs", "lon", "lat", "expected"), [
    ("EPSG:4326", 128.65, 37.67, 32652),  # geographic → local UTM
    ("EPSG:3857", 128.65, 37.67, 32652),  # Web Mercator: 26 % scale error at 37.7° N
    ("EPSG:2263", -73.98, 40.75, 32618),  # New York State Plane, US feet
    ("EPSG:32633", 30.0, 48.0, 32636),  # UTM far outside its zone
])
def test_working_crs_falls_back_to_utm(crs: str, lon: float, lat: float, expected: int) -> None:
    assert choose_working_crs(parse_crs(crs), lon, lat).to_epsg() == expected


def test_web_mercator_at_equator_is_kept() -> None:
    merc = parse_crs("EPSG:3857")
    assert scale_error(merc, 10.0, 0.0) < 1e-6
    assert choose_working_crs(merc, 10.0, 0.0) == merc


def test_parse_crs_rejects_unknown_and_local() -> None:
    with pytest.raises(UnknownCRSError):
        parse_crs("EPSG:999999")
    with pytest.raises(UnknownCRSError):
        parse_crs("not a crs")
    with pytest.raises(UnknownCRSError, match="not tied to the Earth"):
        parse_crs('LOCAL_CS["site grid",UNIT["metre",1]]')


def test_crs_string_and_metric() -> None:
    assert crs_string(parse_crs("EPSG:32633")) == "EPSG:32633"
    assert is_metric(parse_crs("EPSG:32633"))
    assert not is_metric(parse_crs("EPSG:4326"))
    assert not is_metric(parse_crs("EPSG:2263"))


def test_haversine_known_distances() -> None:
    # one degree of latitude ≈ 111.2 km on the mean sphere
    assert haversine_m(0.0, 0.0, 1.0, 0.0) == pytest.approx(111_195, rel=1e-4)
    assert haversine_m(48.2, 16.37, 48.2, 16.37) == 0.0
    # Vienna → Sydney ≈ 15,980 km (geodesic 15,961 km; sphere error < 0.5 %)
    assert haversine_m(48.2082, 16.3738, -33.8688, 151.2093) == pytest.approx(15.97e6, rel=5e-3)
    d = haversine_m(np.array([0.0, 10.0]), np.array([0.0, 0.0]), np.array([0.0, 10.0]),
                    np.array([1.0, 1.0]))
    assert d[0] == pytest.approx(111_195, rel=1e-4)
    assert d[1] == pytest.approx(111_195 * math.cos(math.radians(10)), rel=1e-3)


def test_haversine_matches_utm_distance_locally() -> None:
    crs = parse_crs("EPSG:32633")
    lon, lat = map_to_lonlat(crs, np.array([600_000.0, 600_300.0]),
                             np.array([5_340_000.0, 5_340_400.0]))
    d = haversine_m(lat[0], lon[0], lat[1], lon[1])
    assert d == pytest.approx(500.0, rel=3e-3)  # UTM scale + sphere vs ellipsoid


def test_metres_to_map_units() -> None:
    merc = parse_crs("EPSG:3857")
    assert metres_to_map_units(merc, 128.65, 37.67, 100.0) == pytest.approx(
        100.0 / math.cos(math.radians(37.67)), rel=1e-3)
    utm = parse_crs("EPSG:32633")
    assert metres_to_map_units(utm, 15.0, 48.0, 100.0) == pytest.approx(99.96, abs=0.02)


@settings(max_examples=60, deadline=None)
@given(frame_index=st.integers(0, len(FRAMES) - 1),
       col=st.floats(0.0, 5000.0), row=st.floats(0.0, 5000.0))
def test_pixel_map_lonlat_pixel_round_trip(frame_index: int, col: float, row: float) -> None:
    crs_text, x0, y0, size = FRAMES[frame_index]
    crs = pyproj.CRS.from_user_input(crs_text)
    transform = Affine(size, 0.0, x0, 0.0, -size, y0)
    x, y = pixel_to_map(transform, np.array([col]), np.array([row]))
    lon, lat = map_to_lonlat(crs, x, y)
    assert -180 <= lon[0] <= 180 and -90 <= lat[0] <= 90
    x2, y2 = lonlat_to_map(crs, lon, lat)
    col2, row2 = map_to_pixel(transform, x2, y2)
    # datum shifts (e.g. CH1903+ → WGS 84) invert only to ~1 mm; projections exactly
    datum = crs.datum.name if crs.datum is not None else ""
    tol_px = 1e-5 if datum.startswith("World Geodetic System 1984") else 2e-3 / size
    assert col2[0] == pytest.approx(col, abs=tol_px)
    assert row2[0] == pytest.approx(row, abs=tol_px)


@settings(max_examples=40, deadline=None)
@given(lon=st.floats(-179.0, 179.0), lat=st.floats(-79.0, 83.0),
       dx=st.floats(-3000.0, 3000.0), dy=st.floats(-3000.0, 3000.0))
def test_local_utm_frame_round_trip_anywhere(lon: float, lat: float, dx: float,
                                             dy: float) -> None:
    crs = choose_working_crs(parse_crs("EPSG:4326"), lon, lat)
    cx, cy = lonlat_to_map(crs, lon, lat)
    frame = WorkingFrame(crs_string(crs), cx - 5000.0, cy + 5000.0, 0.3, 33_334, 33_334)
    col, row = frame.map_to_pixel(np.array([cx + dx]), np.array([cy + dy]))
    lon2, lat2 = map_to_lonlat(crs, *frame.pixel_to_map(col, row))
    back = frame.map_to_pixel(*lonlat_to_map(crs, lon2, lat2))
    assert np.allclose(back[0], col, atol=1e-4) and np.allclose(back[1], row, atol=1e-4)
    # the local UTM frame is metric: ground distance ≈ map distance
    dist = haversine_m(lat, lon, float(lat2[0]), float(lon2[0]))
    assert dist == pytest.approx(math.hypot(dx, dy), rel=1e-2, abs=1e-3)


@settings(max_examples=40, deadline=None)
@given(lon=st.floats(-179.0, 179.0), lat=st.floats(-75.0, 75.0))
def test_ground_to_map_is_the_grid_convergence_and_scale(lon: float, lat: float) -> None:
    """1 m true north maps to the UTM grid turned by the meridian convergence and scaled by the
    point scale factor (pyproj's own factors)."""
    import math

    import pyproj

    from tiles.geodesy import ground_to_map, utm_epsg

    crs = pyproj.CRS.from_epsg(utm_epsg(lon, lat))
    jac = ground_to_map(crs, lon, lat)
    factors = pyproj.Proj(crs).get_factors(lon, lat)
    north = jac[:, 1]
    assert math.hypot(*north) == pytest.approx(factors.meridional_scale, abs=2e-5)
    turn = math.degrees(math.atan2(north[0], north[1]))  # grid azimuth of true north
    assert abs(turn) == pytest.approx(abs(factors.meridian_convergence), abs=0.01)
    assert np.cross(jac[:, 0], jac[:, 1]) > 0  # no mirror
