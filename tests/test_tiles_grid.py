"""Tile grid arithmetic and R-tree spatial lookup (circle, polygon, neighbours)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tiles.geodesy import haversine_m, lonlat_to_map, map_to_lonlat, parse_crs
from tiles.grid import Bounds, PixelWindow, TileGrid, TileKey, WorkingFrame
from tiles.lookup import (
    SpatialIndex,
    densify_ring,
    point_in_polygon,
    polygon_intersects_rect,
    rect_distance,
)

FRAME = WorkingFrame("EPSG:32633", 600_000.0, 5_340_000.0, 0.5, 2000, 1500)


def grid(tile: int = 512, overlap: int = 64) -> TileGrid:
    return TileGrid(FRAME, tile, overlap)


def test_grid_counts_cover_the_frame() -> None:
    g = grid()
    assert g.step_px == 448
    assert (g.cols, g.rows) == (5, 4)  # 4·448 + 512 ≥ 2000, 3·448 + 512 ≥ 1500
    last = g.window(TileKey(g.cols - 1, g.rows - 1))
    assert last.col_off + last.width >= FRAME.width
    assert last.row_off + last.height >= FRAME.height
    assert (g.cols - 2) * g.step_px + g.tile_px < FRAME.width  # no superfluous column
    assert (g.rows - 2) * g.step_px + g.tile_px < FRAME.height
    assert len(g) == 20 == len(list(g.tile_keys()))
    small = TileGrid(WorkingFrame("EPSG:32633", 0.0, 0.0, 1.0, 100, 40), 512, 64)
    assert (small.cols, small.rows) == (1, 1)


def test_tile_window_bounds_transform_agree() -> None:
    g = grid()
    key = TileKey(2, 1)
    assert g.window(key) == PixelWindow(896, 448, 512, 512)
    b = g.bounds(key)
    assert b == Bounds(600_448.0, 5_339_520.0, 600_704.0, 5_339_776.0)
    t = g.transform(key)
    assert t @ (0, 0) == (b.west, b.north)
    assert t @ (512, 512) == (b.east, b.south)
    assert FRAME.window_of(b) == g.window(key)


def test_grid_rejects_bad_settings() -> None:
    with pytest.raises(ValueError):
        TileGrid(FRAME, 8, 0)
    with pytest.raises(ValueError):
        TileGrid(FRAME, 512, 300)
    with pytest.raises(ValueError):
        WorkingFrame("EPSG:32633", 0.0, 0.0, 0.0, 10, 10)


def test_neighbours() -> None:
    g = grid()
    assert g.neighbours(TileKey(0, 0)) == [TileKey(1, 0), TileKey(0, 1), TileKey(1, 1)]
    assert len(g.neighbours(TileKey(2, 1))) == 8
    assert len(g.neighbours(TileKey(2, 1), ring=2)) == 19  # 5×4 grid minus the centre
    assert TileKey(2, 1) not in g.neighbours(TileKey(2, 1))


@settings(max_examples=50, deadline=None)
@given(x=st.floats(599_500.0, 601_500.0), y=st.floats(5_338_800.0, 5_340_500.0),
       w=st.floats(0.1, 800.0), h=st.floats(0.1, 800.0))
def test_keys_in_bounds_matches_brute_force_and_rtree(x: float, y: float, w: float,
                                                      h: float) -> None:
    g = grid()
    box = Bounds(x, y, x + w, y + h)
    brute = sorted(k for k in g.tile_keys() if g.bounds(k).intersects(box))
    assert g.keys_in_bounds(box) == brute
    assert SpatialIndex.from_grid(g).in_bounds(box) == brute


def test_circle_lookup_exact_and_sorted() -> None:
    g = grid()
    index = SpatialIndex.from_grid(g)
    crs = parse_crs(FRAME.crs)
    cx, cy = 600_500.0, 5_339_600.0
    lon, lat = map_to_lonlat(crs, cx, cy)
    keys = index.in_circle(lat, lon, 150.0)
    assert keys, "circle inside the frame must hit tiles"
    centre_tile = [k for k in g.tile_keys() if rect_distance(g.bounds(k), cx, cy) == 0]
    assert keys[0] in centre_tile
    r = 150.0 / 0.9996  # ≈ map units in this part of the zone
    for k in g.tile_keys():
        d = rect_distance(g.bounds(k), cx, cy)
        if d < r - 1.0:
            assert k in keys
        if d > r + 1.0:
            assert k not in keys
    # far away or zero radius off-grid: nothing
    far_lon, far_lat = map_to_lonlat(crs, 700_000.0, 5_200_000.0)
    assert index.in_circle(far_lat, far_lon, 500.0) == []
    assert len(index.in_circle(lat, lon, 0.0)) >= 1
    with pytest.raises(ValueError):
        index.in_circle(lat, lon, -1.0)


def test_circle_radius_is_in_ground_metres() -> None:
    """Check a tile just inside / just outside the radius with geodesic ground distances."""
    g = grid(tile=64, overlap=0)
    index = SpatialIndex.from_grid(g)
    crs = parse_crs(FRAME.crs)
    lon, lat = map_to_lonlat(crs, 600_010.0, 5_339_990.0)
    keys = set(index.in_circle(lat, lon, 200.0))
    for k in g.tile_keys():
        b = g.bounds(k)
        px = min(max(600_010.0, b.west), b.east)
        py = min(max(5_339_990.0, b.south), b.north)
        plon, plat = map_to_lonlat(crs, px, py)
        ground = haversine_m(lat, lon, plat, plon)
        if ground < 198.0:
            assert k in keys
        if ground > 202.0:
            assert k not in keys


def test_polygon_lookup() -> None:
    g = grid(tile=128, overlap=0)
    index = SpatialIndex.from_grid(g)
    crs = parse_crs(FRAME.crs)
    # a triangle in map coordinates, given to the lookup in lon/lat
    tri = np.array([[600_100.0, 5_339_900.0], [600_600.0, 5_339_900.0],
                    [600_100.0, 5_339_400.0]])
    lon, lat = map_to_lonlat(crs, tri[:, 0], tri[:, 1])
    keys = index.in_polygon(list(zip(lon.tolist(), lat.tolist(), strict=True)))
    expected = sorted(k for k in g.tile_keys() if polygon_intersects_rect(tri, g.bounds(k)))
    assert keys == expected
    bbox_keys = g.keys_in_bounds(Bounds(600_100.0, 5_339_400.0, 600_600.0, 5_339_900.0))
    assert 0 < len(keys) < len(bbox_keys)  # the far corner of the bbox is excluded
    with pytest.raises(ValueError):
        index.in_polygon([(0.0, 0.0), (1.0, 1.0)])


def test_polygon_geometry_helpers() -> None:
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    assert point_in_polygon(5.0, 5.0, square)
    assert not point_in_polygon(15.0, 5.0, square)
    assert polygon_intersects_rect(square, Bounds(9.0, 9.0, 20.0, 20.0))  # vertex inside
    assert polygon_intersects_rect(square, Bounds(2.0, 2.0, 3.0, 3.0))  # rect inside polygon
    assert polygon_intersects_rect(square, Bounds(-5.0, 4.0, 15.0, 6.0))  # edges cross only
    assert not polygon_intersects_rect(square, Bounds(11.0, 0.0, 12.0, 10.0))
    ring = densify_ring([(0.0, 0.0), (4.0, 0.0), (0.0, 4.0), (0.0, 0.0)], 4)
    assert ring.shape == (12, 2)
    assert rect_distance(Bounds(0.0, 0.0, 1.0, 1.0), 4.0, 5.0) == 5.0


def test_lookup_on_large_grid_is_fast() -> None:
    """10,000 km² of 256 m tiles (≈ 200k tiles): build once, query in well under 5 ms."""
    import time

    frame = WorkingFrame("EPSG:32633", 500_000.0, 5_400_000.0, 0.5, 200_000, 200_000)
    g = TileGrid(frame, 512, 64)
    assert len(g) > 190_000
    index = SpatialIndex.from_grid(g)
    crs = parse_crs(frame.crs)
    lon, lat = map_to_lonlat(crs, 550_000.0, 5_350_000.0)
    start = time.perf_counter()
    for _ in range(50):
        keys = index.in_circle(lat, lon, 500.0)
    per_query = (time.perf_counter() - start) / 50
    assert 16 <= len(keys) <= 40
    assert per_query < 0.005
    x, y = lonlat_to_map(crs, lon, lat)
    assert all(rect_distance(g.bounds(k), x, y) <= 500.1 for k in keys)
    assert math.isfinite(per_query)
