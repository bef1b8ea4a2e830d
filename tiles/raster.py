"""Reference raster reading: validation, working-frame planning and windowed warped reads.

``open_reference`` is a context manager over the pure planning functions below. Every read
goes through a small ``WarpedVRT`` covering just the requested window, so the reference is
never loaded whole, whatever its CRS; coarser GSDs read from the closest finer overview.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import pyproj
import rasterio
from affine import Affine
from numpy.typing import NDArray
from rasterio.enums import Resampling
from rasterio.errors import NotGeoreferencedWarning, RasterioError
from rasterio.vrt import WarpedVRT

from tiles.errors import (
    NotGeoreferencedError,
    RasterReadError,
    UnsupportedRasterError,
)
from tiles.geodesy import (
    choose_working_crs,
    crs_string,
    is_metric,
    map_to_lonlat,
    parse_crs,
    transformer,
)
from tiles.grid import Bounds, TileGrid, TileKey, WorkingFrame, pixel_to_map

log = logging.getLogger(__name__)

SUPPORTED_DTYPES = ("uint8", "uint16")
MAX_BANDS = 4
PIXEL_SLACK = 0.01  # a frame edge less than this fraction of a pixel past the last one is cut
DOWNSAMPLE_AVERAGE_RATIO = 1.5  # average-resample when shrinking by more than this, else bilinear


@dataclass(frozen=True)
class ReferenceIdentity:
    """What identifies a reference file: path, size and mtime, and optionally its sha256."""

    path: str
    size_bytes: int | None
    mtime_ns: int | None
    sha256: str | None = None

    def key_fields(self) -> dict[str, object]:
        """Fields that make the cache key: content hash when known, else path + stat."""
        if self.sha256:
            return {"sha256": self.sha256, "size_bytes": self.size_bytes}
        return {"path": self.path, "size_bytes": self.size_bytes, "mtime_ns": self.mtime_ns}


@dataclass(frozen=True)
class ReferenceInfo:
    """A validated reference raster: native grid, bands, masks and where it is on Earth."""

    identity: ReferenceIdentity
    driver: str
    crs: str
    width: int
    height: int
    count: int
    dtype: str
    transform: tuple[float, float, float, float, float, float]
    nodata: float | None
    colorinterp: tuple[str, ...]
    bands: tuple[int, ...]
    alpha_band: int | None
    overviews: tuple[int, ...]
    centre_lonlat: tuple[float, float]
    lonlat_bounds: Bounds

    @property
    def affine(self) -> Affine:
        return Affine(*self.transform)


@dataclass(frozen=True)
class RasterPatch:
    """Pixels of a map window with their validity mask and georeferencing.

    ``pixels`` is (H, W) for grey or (H, W, 3) RGB, in the reference's dtype; ``valid`` is
    (H, W) bool (False on nodata, transparent or off-reference pixels); ``transform`` maps
    patch pixels (corner origin) to map coordinates in ``crs``.
    """

    pixels: NDArray[Any]
    valid: NDArray[np.bool_]
    transform: Affine
    crs: str

    @property
    def width(self) -> int:
        return int(self.valid.shape[1])

    @property
    def height(self) -> int:
        return int(self.valid.shape[0])

    @property
    def bounds(self) -> Bounds:
        west, north = self.transform.c, self.transform.f
        return Bounds(west, north + self.transform.e * self.height,
                      west + self.transform.a * self.width, north)


# ---------------------------------------------------------------------------------------------
# pure functions


def reference_identity(path: str | Path, *, checksum: bool = False) -> ReferenceIdentity:
    """Identity of a reference: resolved path + size + mtime (and sha256 when ``checksum``)."""
    p = Path(path)
    if not p.is_file():  # a GDAL URL or virtual path: only its name identifies it
        return ReferenceIdentity(str(path), None, None, None)
    st = p.stat()
    digest = file_sha256(p) if checksum else None
    return ReferenceIdentity(str(p.resolve()), st.st_size, st.st_mtime_ns, digest)


def file_sha256(path: Path, chunk_bytes: int = 1 << 20) -> str:
    """Streaming sha256 of a file."""
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(chunk_bytes), b""):
            h.update(chunk)
    return h.hexdigest()


def select_bands(colorinterp: tuple[str, ...]) -> tuple[tuple[int, ...], int | None]:
    """(1-based bands for the extractor in R, G, B order or one grey band, alpha band or None).

    Uses the colour interpretation: red/green/blue in any order (e.g. BGRA) become RGB; extra
    bands (NIR) are ignored; without colour bands three or more bands are taken as RGB.
    """
    names = [c.lower() for c in colorinterp]
    alpha = names.index("alpha") + 1 if "alpha" in names else None
    if all(c in names for c in ("red", "green", "blue")):
        return tuple(names.index(c) + 1 for c in ("red", "green", "blue")), alpha
    data = [i + 1 for i, c in enumerate(names) if c != "alpha"]
    if not data:
        raise UnsupportedRasterError("the raster has only an alpha band")
    return (tuple(data[:3]) if len(data) >= 3 else (data[0],)), alpha


def footprint_bounds(src_crs: pyproj.CRS, src_transform: Affine, width: int, height: int,
                     dst_crs: pyproj.CRS, densify: int = 21) -> Bounds:
    """Bounds in ``dst_crs`` of a raster's densified outline (handles rotation and warping)."""
    t = np.linspace(0.0, 1.0, densify)
    cols = np.concatenate([t * width, np.full_like(t, width), (1 - t) * width, np.zeros_like(t)])
    rows = np.concatenate([np.zeros_like(t), t * height, np.full_like(t, height), (1 - t) * height])
    x, y = pixel_to_map(src_transform, cols, rows)
    if not src_crs.equals(dst_crs):
        x, y = transformer(src_crs, dst_crs).transform(x, y, errcheck=True)
    return Bounds(float(np.min(x)), float(np.min(y)), float(np.max(x)), float(np.max(y)))


def pixel_size_m(src_crs: pyproj.CRS, src_transform: Affine, col: float, row: float,
                 dst_crs: pyproj.CRS) -> float:
    """Size (geometric mean of width and height) in ``dst_crs`` units of the source pixel at
    (col, row)."""
    cols = np.array([col, col + 1.0, col], np.float64)
    rows = np.array([row, row, row + 1.0], np.float64)
    x, y = pixel_to_map(src_transform, cols, rows)
    if not src_crs.equals(dst_crs):
        x, y = transformer(src_crs, dst_crs).transform(x, y, errcheck=True)
    dx = math.hypot(x[1] - x[0], y[1] - y[0])
    dy = math.hypot(x[2] - x[0], y[2] - y[0])
    return math.sqrt(dx * dy)


def plan_frame(info: ReferenceInfo, *, gsd_m: float | None = None,
               crs: str | None = None) -> WorkingFrame:
    """The working frame of a reference: metric CRS (given or chosen), GSD (native by default)
    and a north-up grid covering the whole reference footprint."""
    src_crs = parse_crs(info.crs)
    lon, lat = info.centre_lonlat
    work_crs = parse_crs(crs) if crs else choose_working_crs(src_crs, lon, lat)
    if not is_metric(work_crs):
        raise ValueError(f"working CRS {work_crs.name!r} is not projected in metres")
    native = pixel_size_m(src_crs, info.affine, info.width / 2, info.height / 2, work_crs)
    gsd = float(gsd_m) if gsd_m else native
    if not gsd > 0:
        raise ValueError(f"GSD must be positive, got {gsd_m}")
    b = footprint_bounds(src_crs, info.affine, info.width, info.height, work_crs)
    width = max(math.ceil(b.width / gsd - PIXEL_SLACK), 1)
    height = max(math.ceil(b.height / gsd - PIXEL_SLACK), 1)
    return WorkingFrame(crs_string(work_crs), b.west, b.north, gsd, width, height)


def choose_overview(native_gsd_m: float, overviews: tuple[int, ...],
                    gsd_m: float) -> tuple[int | None, int]:
    """(overview level to read or None for full resolution, its decimation factor): the
    coarsest overview that is still at least as fine as ``gsd_m``."""
    ratio = gsd_m / native_gsd_m
    best: tuple[int | None, int] = (None, 1)
    for level, factor in enumerate(overviews):
        if factor <= ratio * (1 + 1e-6) and factor > best[1]:
            best = (level, factor)
    return best


def resampling_for(ratio: float) -> Resampling:
    """Average when shrinking the source noticeably, bilinear otherwise."""
    return Resampling.average if ratio >= DOWNSAMPLE_AVERAGE_RATIO else Resampling.bilinear


def describe(dataset: Any, identity: ReferenceIdentity) -> ReferenceInfo:
    """Validate an open rasterio dataset and describe it; raises a ``TilesError`` subclass."""
    name = identity.path
    if dataset.crs is None:
        raise NotGeoreferencedError(f"{name}: the raster has no CRS (not georeferenced)")
    if dataset.transform.is_identity or dataset.transform.determinant == 0:
        raise NotGeoreferencedError(f"{name}: the raster has no geotransform "
                                    "(GCP/RPC-only rasters must be warped first, e.g. gdalwarp)")
    crs = parse_crs(dataset.crs)
    if dataset.width < 1 or dataset.height < 1 or dataset.count < 1:
        raise UnsupportedRasterError(f"{name}: empty raster ({dataset.width}×{dataset.height}, "
                                     f"{dataset.count} bands)")
    if dataset.count > MAX_BANDS:
        raise UnsupportedRasterError(f"{name}: {dataset.count} bands; 1–{MAX_BANDS} supported")
    dtype = str(dataset.dtypes[0])
    if dtype not in SUPPORTED_DTYPES or len(set(dataset.dtypes)) != 1:
        raise UnsupportedRasterError(f"{name}: data type {dataset.dtypes}; "
                                     f"{' or '.join(SUPPORTED_DTYPES)} supported")
    colorinterp = tuple(c.name for c in dataset.colorinterp)
    bands, alpha = select_bands(colorinterp)
    transform = dataset.transform
    centre_x, centre_y = pixel_to_map(transform, np.array(dataset.width / 2),
                                      np.array(dataset.height / 2))
    lon, lat = map_to_lonlat(crs, float(centre_x), float(centre_y))
    wgs84 = pyproj.CRS.from_epsg(4326)
    return ReferenceInfo(
        identity=identity, driver=str(dataset.driver), crs=crs_string(crs),
        width=int(dataset.width), height=int(dataset.height), count=int(dataset.count),
        dtype=dtype, transform=tuple(transform)[:6],
        nodata=None if dataset.nodata is None else float(dataset.nodata),
        colorinterp=colorinterp, bands=bands, alpha_band=alpha,
        overviews=tuple(int(f) for f in dataset.overviews(1)),
        centre_lonlat=(float(lon), float(lat)),
        lonlat_bounds=footprint_bounds(crs, transform, dataset.width, dataset.height, wgs84))


# ---------------------------------------------------------------------------------------------
# reader (I/O edge)


@dataclass
class ReferenceReader:
    """Open reference raster that reads map windows of its working frame.

    Use through ``open_reference``; not thread-safe (open one per thread).
    """

    path: str
    info: ReferenceInfo
    frame: WorkingFrame
    _sources: dict[int | None, Any] = field(default_factory=dict, repr=False)

    def __enter__(self) -> ReferenceReader:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        for ds in self._sources.values():
            ds.close()
        self._sources.clear()

    @cached_property
    def native_gsd_m(self) -> float:
        """Size of a full-resolution source pixel at the centre, in working-frame metres."""
        return pixel_size_m(parse_crs(self.info.crs), self.info.affine, self.info.width / 2,
                            self.info.height / 2, self.frame.pyproj_crs)

    def read_tile(self, grid: TileGrid, key: TileKey) -> RasterPatch:
        """The pixels of one tile (``grid.tile_px`` square, at the frame's GSD)."""
        return self.read_bounds(grid.bounds(key), gsd_m=grid.frame.gsd_m)

    def read_bounds(self, bounds: Bounds, gsd_m: float | None = None) -> RasterPatch:
        """Reference pixels of map ``bounds`` (working CRS) at ``gsd_m`` (frame GSD by default);
        parts outside the reference are returned as invalid."""
        gsd = float(gsd_m or self.frame.gsd_m)
        width = max(round(bounds.width / gsd), 1)
        height = max(round(bounds.height / gsd), 1)
        transform = Affine(gsd, 0.0, bounds.west, 0.0, -gsd, bounds.north)
        level, factor = choose_overview(self.native_gsd_m, self.info.overviews, gsd)
        resampling = resampling_for(gsd / (self.native_gsd_m * factor))
        try:
            src = self._source(level)
            add_alpha = self.info.alpha_band is None
            with WarpedVRT(src, crs=self.frame.crs, transform=transform, width=width,
                           height=height, resampling=resampling, add_alpha=add_alpha) as vrt:
                alpha = self.info.alpha_band or vrt.count
                data = vrt.read(indexes=[*self.info.bands, alpha])
        except RasterioError as exc:
            raise RasterReadError(f"{self.path}: cannot read window {bounds}: {exc}") from exc
        pixels = data[0] if len(self.info.bands) == 1 else np.moveaxis(data[:-1], 0, -1)
        return RasterPatch(np.ascontiguousarray(pixels), data[-1] > 0, transform, self.frame.crs)

    def _source(self, level: int | None) -> Any:
        if level not in self._sources:
            kwargs = {} if level is None else {"overview_level": level}
            self._sources[level] = rasterio.open(self.path, **kwargs)
        return self._sources[level]


@contextmanager
def open_reference(path: str | Path, *, frame: WorkingFrame | None = None,
                   gsd_m: float | None = None, crs: str | None = None,
                   checksum: bool = False) -> Iterator[ReferenceReader]:
    """Open and validate a reference raster; its working frame is ``frame`` when given (e.g.
    from a cache manifest), else planned from ``gsd_m``/``crs``.

    Raises ``RasterReadError``, ``NotGeoreferencedError``, ``UnknownCRSError`` or
    ``UnsupportedRasterError`` with a message naming the file.
    """
    name = str(path)
    if not name.startswith("/vsi") and "://" not in name and not os.path.exists(name):
        raise RasterReadError(f"{name}: no such file")
    try:
        with warnings.catch_warnings():  # reported below as NotGeoreferencedError instead
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            dataset = rasterio.open(name)
    except RasterioError as exc:
        raise RasterReadError(f"{name}: cannot open as a raster: {exc}") from exc
    reader = None
    try:
        info = describe(dataset, reference_identity(name, checksum=checksum))
        planned = frame or plan_frame(info, gsd_m=gsd_m, crs=crs)
        reader = ReferenceReader(name, info, planned, {None: dataset})
        yield reader
    finally:
        if reader is not None:
            reader.close()
        else:
            dataset.close()
