"""Web Mercator XYZ map tiles (256 px PNG, RGBA) rendered from the indexed reference GeoTIFFs.

Each reference cache's manifest records the GeoTIFF it was built from
(``manifest.reference.path``); rio-tiler reads the tile from it (overviews, nodata, alpha and
internal masks honoured). The bands are stretched linearly, all by the same range so that
colours keep their balance, from the 2nd to the 98th percentile measured once per reference on
a ≤ 1024 px preview, except 8-bit imagery that already spans half of 0–255 or more, which is
drawn as stored. One band is drawn grey. Pixels outside every
reference are transparent; where references overlap, the first loaded one wins.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import morecantile
import numpy as np
from numpy.typing import NDArray
from rio_tiler.errors import NoOverviewWarning, TileOutsideBounds
from rio_tiler.io import Reader

from service.engine import Reference
from service.errors import InvalidParameterError, NoMapTileError
from tiles.raster import select_bands

log = logging.getLogger(__name__)

TILE_PX = 256
MAX_ZOOM = 24
STRETCH_PERCENTILES = (2.0, 98.0)
PREVIEW_PX = 1024
ZOOM_OUT_LEVELS = 2
"""A reference is drawn down to this many zoom levels below the one where it fits one tile
(there it is ~64 px wide); further out it is left out: GDAL's warp of a raster into a tile
far larger than itself takes time that doubles with each level (seconds by 4 levels)."""
WEB_MERCATOR = morecantile.tms.get("WebMercatorQuad")
# rio-tiler warns on every open of a GeoTIFF without overviews; the tiles come all the same
# (`gdaladdo` speeds up low zooms). Filtered once here: catch_warnings is not thread-safe.
warnings.filterwarnings("ignore", category=NoOverviewWarning)


@dataclass(frozen=True)
class TileSource:
    """What drawing one reference needs: its GeoTIFF, bands and their display range."""

    name: str
    path: str
    lonlat_bounds: tuple[float, float, float, float]
    bands: tuple[int, ...]
    in_range: tuple[tuple[float, float], ...]
    minzoom: int  # the zoom at which the whole reference fits one tile
    version: str  # changes when the GeoTIFF or its stretch does (ETag)

    def intersects(self, west: float, south: float, east: float, north: float) -> bool:
        w, s, e, n = self.lonlat_bounds
        return west < e and east > w and south < n and north > s


def check_tile(z: int, x: int, y: int) -> None:
    """422 unless ``z`` is in 0..MAX_ZOOM and ``x``, ``y`` in 0..2^z − 1."""
    if not 0 <= z <= MAX_ZOOM:
        raise InvalidParameterError(f"zoom {z} is not in 0..{MAX_ZOOM}")
    n = 1 << z
    if not (0 <= x < n and 0 <= y < n):
        raise InvalidParameterError(f"tile x={x}, y={y} is not in 0..{n - 1} at zoom {z}")


def stretch_range(dtype: str, preview: NDArray[np.floating], valid: NDArray[np.bool_]
                  ) -> tuple[tuple[float, float], ...]:
    """The display range of the bands (one range for all of them, so that colours keep
    their balance) from the valid preview pixels (bands × H × W): from the lowest band's 2nd
    to the highest band's 98th percentile, except that 8-bit data spanning at least half of
    0–255 is drawn as stored. A constant image is drawn mid-grey."""
    values = preview[:, valid]
    if values.size == 0:
        lo, hi = 0.0, 255.0
    else:
        low, high = np.percentile(values, STRETCH_PERCENTILES, axis=1)
        lo, hi = float(low.min()), float(high.max())
    if dtype == "uint8" and hi - lo >= 128:
        lo, hi = 0.0, 255.0
    elif hi <= lo:
        lo, hi = lo - 1.0, lo + 1.0
    return tuple((lo, hi) for _ in range(preview.shape[0]))


def tile_source(ref: Reference) -> TileSource | None:
    """A reference's ``TileSource``; None (logged) when its GeoTIFF cannot be read."""
    ident = ref.store.manifest.reference
    try:
        with Reader(ident.path) as src:
            bands, _ = select_bands(tuple(c.name for c in src.dataset.colorinterp))
            preview = src.preview(indexes=bands, max_size=PREVIEW_PX)
            dtype = str(src.dataset.dtypes[bands[0] - 1])
            bounds = src.get_geographic_bounds(WEB_MERCATOR.geographic_crs)
            minzoom = int(src.minzoom)
    except Exception as exc:  # any GDAL/rio-tiler failure: this reference has no tiles
        log.warning("reference %s: no map tiles: %s: %s", ident.path, type(exc).__name__, exc)
        return None
    in_range = stretch_range(dtype, preview.array.data.astype(np.float64), preview.mask > 0)
    version = hashlib.sha256(repr((ident.path, ident.size_bytes, ident.mtime_ns, ident.sha256,
                                   bands, in_range)).encode()).hexdigest()[:16]
    w, s, e, n = (float(v) for v in bounds)
    return TileSource(ref.name, ident.path, (w, s, e, n), bands, in_range, minzoom, version)


class TileRenderer:
    """Map tiles of a service's references (their ``TileSource`` measured on first use)."""

    def __init__(self, references: Sequence[Reference]) -> None:
        self._references = references
        self._sources: list[TileSource] | None = None
        self._lock = threading.Lock()

    @property
    def sources(self) -> list[TileSource]:
        with self._lock:
            if self._sources is None:
                found = (tile_source(r) for r in self._references)
                self._sources = [s for s in found if s is not None]
            return self._sources

    def covering(self, z: int, x: int, y: int) -> list[TileSource]:
        """The sources whose bounds overlap tile z/x/y (422 for a tile that does not exist,
        ``NoMapTileError`` when none does)."""
        check_tile(z, x, y)
        b = WEB_MERCATOR.bounds(morecantile.Tile(x, y, z))
        hits = [s for s in self.sources if s.intersects(b.left, b.bottom, b.right, b.top)]
        if not hits:
            raise NoMapTileError(f"tile {z}/{x}/{y} is outside every loaded reference "
                                 "(see GET /references)")
        return hits

    def etag(self, z: int, x: int, y: int) -> str:
        key = "|".join(s.version for s in self.covering(z, x, y)) + f"|{z}/{x}/{y}"
        return '"' + hashlib.sha256(key.encode()).hexdigest()[:24] + '"'

    def render(self, z: int, x: int, y: int) -> bytes:
        """PNG (RGBA) of tile z/x/y; transparent where no reference has data."""
        rgb = np.zeros((TILE_PX, TILE_PX, 3), np.uint8)
        alpha = np.zeros((TILE_PX, TILE_PX), bool)
        for source in self.covering(z, x, y):
            got = read_tile(source, z, x, y) if z >= source.minzoom - ZOOM_OUT_LEVELS else None
            if got is None:
                continue
            pixels, valid = got
            take = valid & ~alpha
            rgb[take] = pixels[take]
            alpha |= valid
        bgra = np.dstack([rgb[..., ::-1], alpha.astype(np.uint8) * 255])
        ok, png = cv2.imencode(".png", bgra)
        if not ok:  # pragma: no cover (an RGBA uint8 array always encodes)
            raise RuntimeError("PNG encoding failed")
        return png.tobytes()


def read_tile(source: TileSource, z: int, x: int, y: int
              ) -> tuple[NDArray[np.uint8], NDArray[np.bool_]] | None:
    """(H × W × 3 display pixels, H × W validity) of one source, None when it has no pixel
    there or cannot be read (logged)."""
    try:
        with Reader(source.path) as src:
            img = src.tile(x, y, z, tilesize=TILE_PX, indexes=source.bands)
    except TileOutsideBounds:
        return None
    except Exception as exc:  # a GeoTIFF gone or broken since start-up
        log.warning("reference %s: tile %d/%d/%d: %s: %s", source.path, z, x, y,
                    type(exc).__name__, exc)
        return None
    valid = img.mask > 0
    img = img.rescale(in_range=source.in_range)
    bands = np.asarray(img.array.data, np.uint8)
    if bands.shape[0] == 1:
        bands = np.repeat(bands, 3, axis=0)
    return np.moveaxis(bands[:3], 0, -1), valid
