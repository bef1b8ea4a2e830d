"""Spatial lookup of tiles: an R-tree over tile bounds plus exact geometric tests.

Queries take geographic input (lat/lon circle, lon/lat polygon), project it to the working
CRS, ask the R-tree for candidate tiles by bounding box and keep those that really intersect.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pyproj
from numpy.typing import NDArray
from rtree import index as rtree_index

from tiles.geodesy import lonlat_to_map, metres_to_map_units, parse_crs
from tiles.grid import Bounds, TileGrid, TileKey

POLYGON_DENSIFY = 16  # points per polygon edge, so geodesic-ish edges project faithfully


def rect_distance(bounds: Bounds, x: float, y: float) -> float:
    """Euclidean distance from (x, y) to a rectangle (0 inside)."""
    dx = max(bounds.west - x, 0.0, x - bounds.east)
    dy = max(bounds.south - y, 0.0, y - bounds.north)
    return math.hypot(dx, dy)


def point_in_polygon(x: float, y: float, poly: NDArray[np.float64]) -> bool:
    """Even-odd rule for a closed or open (N, 2) ring."""
    px, py = poly[:, 0], poly[:, 1]
    qx, qy = np.roll(px, -1), np.roll(py, -1)
    crosses = (py > y) != (qy > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = px + (y - py) * (qx - px) / (qy - py)
    return bool(np.count_nonzero(crosses & (x < x_at)) % 2)


def _orient(u: NDArray[np.float64], v: NDArray[np.float64],
            w: NDArray[np.float64]) -> NDArray[np.float64]:
    """Sign of the turn u → v → w (z of the cross product), broadcasting over points."""
    return np.asarray((v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1])
                      - (v[..., 1] - u[..., 1]) * (w[..., 0] - u[..., 0]))


def _on_segment(u: NDArray[np.float64], v: NDArray[np.float64],
                w: NDArray[np.float64]) -> NDArray[np.bool_]:
    """w within the bounding box of u–v (for collinear u, v, w)."""
    return np.asarray((np.minimum(u[..., 0], v[..., 0]) <= w[..., 0])
                      & (w[..., 0] <= np.maximum(u[..., 0], v[..., 0]))
                      & (np.minimum(u[..., 1], v[..., 1]) <= w[..., 1])
                      & (w[..., 1] <= np.maximum(u[..., 1], v[..., 1])))


def _segments_intersect(p: NDArray[np.float64], q: NDArray[np.float64],
                        a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Vectorised intersection (crossing or touching) of segments p→q (many) with a→b."""
    d1, d2 = _orient(a, b, p), _orient(a, b, q)
    d3, d4 = _orient(p, q, a), _orient(p, q, b)
    proper = (d1 * d2 < 0) & (d3 * d4 < 0)
    touch = ((d1 == 0) & _on_segment(a, b, p)) | ((d2 == 0) & _on_segment(a, b, q)) \
        | ((d3 == 0) & _on_segment(p, q, a)) | ((d4 == 0) & _on_segment(p, q, b))
    return np.asarray(proper | touch)


def polygon_intersects_rect(poly: NDArray[np.float64], bounds: Bounds) -> bool:
    """Exact test of an (N, 2) polygon ring against an axis-aligned rectangle."""
    x, y = poly[:, 0], poly[:, 1]
    inside = (x >= bounds.west) & (x <= bounds.east) & (y >= bounds.south) & (y <= bounds.north)
    if inside.any():
        return True
    if point_in_polygon((bounds.west + bounds.east) / 2, (bounds.south + bounds.north) / 2, poly):
        return True
    p, q = poly, np.roll(poly, -1, axis=0)
    w, s, e, n = bounds
    corners = np.array([[w, s], [e, s], [e, n], [w, n]], np.float64)
    return any(bool(_segments_intersect(p, q, corners[i], corners[(i + 1) % 4]).any())
               for i in range(4))


def densify_ring(vertices: Sequence[tuple[float, float]], per_edge: int) -> NDArray[np.float64]:
    """Insert ``per_edge − 1`` evenly spaced points into every edge of a ring."""
    ring = np.asarray(vertices, np.float64)
    if len(ring) > 1 and np.allclose(ring[0], ring[-1]):
        ring = ring[:-1]
    nxt = np.roll(ring, -1, axis=0)
    t = np.arange(per_edge, dtype=np.float64)[None, :, None] / per_edge
    return (ring[:, None, :] + t * (nxt - ring)[:, None, :]).reshape(-1, 2)


@dataclass(frozen=True)
class SpatialIndex:
    """R-tree over tile bounds in a working CRS."""

    crs: str
    tree: rtree_index.Index
    keys: tuple[TileKey, ...]
    bounds: tuple[Bounds, ...]

    @staticmethod
    def build(crs: str, entries: Iterable[tuple[TileKey, Bounds]]) -> SpatialIndex:
        """Bulk-load (stream) an R-tree from (key, bounds) pairs."""
        items = list(entries)
        keys = tuple(k for k, _ in items)
        bounds = tuple(b for _, b in items)
        props = rtree_index.Property()
        props.leaf_capacity = 64
        props.fill_factor = 0.9
        if items:
            stream = ((i, (b.west, b.south, b.east, b.north), None) for i, b in enumerate(bounds))
            tree = rtree_index.Index(stream, properties=props)
        else:
            tree = rtree_index.Index(properties=props)
        return SpatialIndex(crs, tree, keys, bounds)

    @staticmethod
    def from_grid(grid: TileGrid) -> SpatialIndex:
        """Index every tile of a grid (e.g. for rendering or benchmarks)."""
        return SpatialIndex.build(grid.frame.crs, ((k, grid.bounds(k)) for k in grid.tile_keys()))

    def __len__(self) -> int:
        return len(self.keys)

    @cached_property
    def pyproj_crs(self) -> pyproj.CRS:
        return parse_crs(self.crs)

    def in_bounds(self, bounds: Bounds) -> list[TileKey]:
        """Tiles whose bounds intersect map ``bounds`` (working CRS)."""
        hits = self.tree.intersection((bounds.west, bounds.south, bounds.east, bounds.north))
        return sorted(self.keys[i] for i in hits if self.bounds[i].intersects(bounds))

    def in_circle(self, lat: float, lon: float, radius_m: float) -> list[TileKey]:
        """Tiles intersecting the circle of ``radius_m`` ground metres around (lat, lon),
        nearest (by distance to the tile's centre) first."""
        if radius_m < 0:
            raise ValueError(f"radius must be ≥ 0, got {radius_m}")
        crs = self.pyproj_crs
        x, y = lonlat_to_map(crs, lon, lat)
        r = metres_to_map_units(crs, lon, lat, radius_m)
        hits = self.tree.intersection((x - r, y - r, x + r, y + r))
        found = [i for i in hits if rect_distance(self.bounds[i], x, y) <= r]
        centre = [(math.hypot((self.bounds[i].west + self.bounds[i].east) / 2 - x,
                              (self.bounds[i].south + self.bounds[i].north) / 2 - y),
                   self.keys[i]) for i in found]
        return [k for _, k in sorted(centre)]

    def in_polygon(self, vertices_lonlat: Sequence[tuple[float, float]]) -> list[TileKey]:
        """Tiles intersecting a polygon given as (lon, lat) vertices (ring, ≥ 3 points)."""
        if len(vertices_lonlat) < 3:
            raise ValueError("a polygon needs at least 3 vertices")
        ring = densify_ring(vertices_lonlat, POLYGON_DENSIFY)
        x, y = lonlat_to_map(self.pyproj_crs, ring[:, 0], ring[:, 1])
        poly = np.stack([x, y], axis=1)
        box = (float(x.min()), float(y.min()), float(x.max()), float(y.max()))
        found = [i for i in self.tree.intersection(box)
                 if polygon_intersects_rect(poly, self.bounds[i])]
        return sorted(self.keys[i] for i in found)
