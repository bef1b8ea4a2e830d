"""Working frame and tile grid: pure value objects and pixel ↔ map arithmetic.

The *working frame* is the north-up metric raster the reference is resampled into (its CRS,
top-left corner, GSD and size). The *tile grid* cuts it into square tiles of ``tile_px`` pixels
that overlap by ``overlap_px``; tile (col, row) starts at pixel (col·step, row·step) with
step = tile_px − overlap_px. Pixel coordinates have their origin at the top-left pixel *corner*.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pyproj
from affine import Affine
from numpy.typing import ArrayLike, NDArray

from tiles.geodesy import map_to_lonlat, parse_crs


class Bounds(NamedTuple):
    """Axis-aligned rectangle (map units of some CRS, or degrees for lon/lat)."""

    west: float
    south: float
    east: float
    north: float

    @property
    def width(self) -> float:
        return self.east - self.west

    @property
    def height(self) -> float:
        return self.north - self.south

    def intersects(self, other: Bounds) -> bool:
        return (self.west < other.east and other.west < self.east
                and self.south < other.north and other.south < self.north)


class PixelWindow(NamedTuple):
    """Integer pixel window of a raster (may reach outside it)."""

    col_off: int
    row_off: int
    width: int
    height: int


@dataclass(frozen=True, order=True)
class TileKey:
    """Column and row of a tile in its grid."""

    col: int
    row: int

    def __str__(self) -> str:
        return f"{self.col}_{self.row}"


@dataclass(frozen=True)
class WorkingFrame:
    """North-up metric raster: CRS (canonical text), top-left corner, square GSD and size."""

    crs: str
    west: float
    north: float
    gsd_m: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (self.gsd_m > 0 and self.width > 0 and self.height > 0):
            raise ValueError(f"degenerate working frame: {self}")

    @property
    def pyproj_crs(self) -> pyproj.CRS:
        return parse_crs(self.crs)

    @property
    def transform(self) -> Affine:
        """Pixel (col, row) → map (x, y)."""
        return Affine(self.gsd_m, 0.0, self.west, 0.0, -self.gsd_m, self.north)

    @property
    def bounds(self) -> Bounds:
        return Bounds(self.west, self.north - self.height * self.gsd_m,
                      self.west + self.width * self.gsd_m, self.north)

    def pixel_to_map(self, col: ArrayLike, row: ArrayLike
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return pixel_to_map(self.transform, col, row)

    def map_to_pixel(self, x: ArrayLike, y: ArrayLike
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return map_to_pixel(self.transform, x, y)

    def window_of(self, bounds: Bounds) -> PixelWindow:
        """Smallest pixel window (snapped to the frame's pixels) covering map ``bounds``."""
        col0 = math.floor((bounds.west - self.west) / self.gsd_m + 1e-9)
        row0 = math.floor((self.north - bounds.north) / self.gsd_m + 1e-9)
        col1 = math.ceil((bounds.east - self.west) / self.gsd_m - 1e-9)
        row1 = math.ceil((self.north - bounds.south) / self.gsd_m - 1e-9)
        return PixelWindow(col0, row0, max(col1 - col0, 1), max(row1 - row0, 1))

    def lonlat_bounds(self, densify: int = 21) -> Bounds:
        """Extent in degrees (west, south, east, north), from the densified frame outline."""
        b = self.bounds
        t = np.linspace(0.0, 1.0, densify)
        xs = np.concatenate([b.west + t * b.width, np.full_like(t, b.east),
                             b.east - t * b.width, np.full_like(t, b.west)])
        ys = np.concatenate([np.full_like(t, b.north), b.north - t * b.height,
                             np.full_like(t, b.south), b.south + t * b.height])
        lon, lat = map_to_lonlat(self.pyproj_crs, xs, ys)
        return Bounds(float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max()))


def pixel_to_map(transform: Affine, col: ArrayLike, row: ArrayLike
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pixel coordinates (corner origin) → map coordinates through an affine transform."""
    a, b, c, d, e, f = transform[:6]
    c_ = np.asarray(col, np.float64)
    r_ = np.asarray(row, np.float64)
    return a * c_ + b * r_ + c, d * c_ + e * r_ + f


def map_to_pixel(transform: Affine, x: ArrayLike, y: ArrayLike
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Map coordinates → pixel coordinates (corner origin), inverse of ``pixel_to_map``."""
    return pixel_to_map(~transform, x, y)


@dataclass(frozen=True)
class TileGrid:
    """Square overlapping tiles over a working frame."""

    frame: WorkingFrame
    tile_px: int
    overlap_px: int

    def __post_init__(self) -> None:
        if self.tile_px < 16:
            raise ValueError(f"tile size must be ≥ 16 px, got {self.tile_px}")
        if not 0 <= self.overlap_px <= self.tile_px // 2:
            raise ValueError(f"overlap must be in [0, tile/2], got {self.overlap_px}")

    @property
    def step_px(self) -> int:
        return self.tile_px - self.overlap_px

    @property
    def cols(self) -> int:
        return _count(self.frame.width, self.tile_px, self.step_px)

    @property
    def rows(self) -> int:
        return _count(self.frame.height, self.tile_px, self.step_px)

    def __len__(self) -> int:
        return self.cols * self.rows

    def __contains__(self, key: object) -> bool:
        return (isinstance(key, TileKey) and 0 <= key.col < self.cols
                and 0 <= key.row < self.rows)

    def tile_keys(self) -> Iterator[TileKey]:
        """All tiles, row by row."""
        for row in range(self.rows):
            for col in range(self.cols):
                yield TileKey(col, row)

    def window(self, key: TileKey) -> PixelWindow:
        """The tile's pixel window in the working frame (may reach past its right/bottom)."""
        return PixelWindow(key.col * self.step_px, key.row * self.step_px,
                           self.tile_px, self.tile_px)

    def transform(self, key: TileKey) -> Affine:
        """Tile pixel (corner origin) → map coordinates."""
        win = self.window(key)
        return self.frame.transform @ Affine.translation(win.col_off, win.row_off)

    def bounds(self, key: TileKey) -> Bounds:
        """Map bounds of the tile (the full tile square, even past the frame's edge)."""
        win = self.window(key)
        f = self.frame
        west = f.west + win.col_off * f.gsd_m
        north = f.north - win.row_off * f.gsd_m
        size = self.tile_px * f.gsd_m
        return Bounds(west, north - size, west + size, north)

    def neighbours(self, key: TileKey, ring: int = 1) -> list[TileKey]:
        """Tiles within ``ring`` steps of ``key`` (Chebyshev distance), ``key`` excluded."""
        out = []
        for row in range(max(key.row - ring, 0), min(key.row + ring, self.rows - 1) + 1):
            for col in range(max(key.col - ring, 0), min(key.col + ring, self.cols - 1) + 1):
                if (col, row) != (key.col, key.row):
                    out.append(TileKey(col, row))
        return out

    def keys_in_bounds(self, bounds: Bounds) -> list[TileKey]:
        """Tiles whose square intersects map ``bounds`` (sorted), by grid arithmetic."""
        f, step = self.frame, self.step_px * self.frame.gsd_m
        size = self.tile_px * f.gsd_m
        col0 = max(math.floor((bounds.west - f.west - size) / step) + 1, 0)
        col1 = min(math.ceil((bounds.east - f.west) / step) - 1, self.cols - 1)
        row0 = max(math.floor((f.north - bounds.north - size) / step) + 1, 0)
        row1 = min(math.ceil((f.north - bounds.south) / step) - 1, self.rows - 1)
        return [TileKey(c, r) for c in range(col0, col1 + 1) for r in range(row0, row1 + 1)
                if self.bounds(TileKey(c, r)).intersects(bounds)]


def _count(size: int, tile: int, step: int) -> int:
    """Number of tiles of ``tile`` px every ``step`` px needed to cover ``size`` px."""
    return max(math.ceil((size - tile) / step), 0) + 1
