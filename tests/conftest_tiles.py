"""Helpers shared by the ``tests/test_tiles_*.py`` modules: synthetic GeoTIFFs, real data.

Imported explicitly (``from conftest_tiles import ...``); not a pytest plugin.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import rasterio
from affine import Affine
from numpy.typing import NDArray
from rasterio.enums import ColorInterp
from rasterio.errors import NotGeoreferencedWarning

from lab.bench.synthetic import texture as textured

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
GEOTIFF_DIR = SHARED_DATA / "geotiff"


def real_file(relative: str) -> Path:
    """A file of ``../shared/data``; skips the test when it is absent."""
    path = SHARED_DATA / relative
    if not path.exists():
        pytest.skip(f"real data not present: {path}")
    return path


def write_geotiff(path: Path, data: NDArray[np.generic], *, crs: str | None,
                  transform: Affine | None, nodata: float | None = None,
                  colorinterp: tuple[ColorInterp, ...] | None = None,
                  overviews: tuple[int, ...] = ()) -> Path:
    """Write (bands, H, W) ``data`` as a tiled GeoTIFF."""
    count, height, width = data.shape
    profile = {"driver": "GTiff", "width": width, "height": height, "count": count,
               "dtype": str(data.dtype), "tiled": True, "blockxsize": 256, "blockysize": 256}
    if crs is not None:
        profile["crs"] = crs
    if transform is not None:
        profile["transform"] = transform
    if nodata is not None:
        profile["nodata"] = nodata
    with warnings.catch_warnings():  # no-CRS / no-transform files are written on purpose
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        ds = rasterio.open(path, "w", **profile)
    with ds:
        ds.write(data)
        if colorinterp is not None:
            ds.colorinterp = colorinterp
        if overviews:
            ds.build_overviews(list(overviews))
    return path


def utm_geotiff(path: Path, *, height: int = 700, width: int = 900, gsd_m: float = 0.5,
                nodata_corner: bool = True, seed: int = 0) -> Path:
    """RGB uint8 in EPSG:32633 (Vienna-ish), nodata = 0 with a nodata top-left corner."""
    data = textured(height, width, 3, "uint8", seed)
    data[data == 0] = 1
    if nodata_corner:
        data[:, : height // 4, : width // 4] = 0
    transform = Affine(gsd_m, 0, 600_000.0, 0, -gsd_m, 5_340_000.0)
    return write_geotiff(path, data, crs="EPSG:32633", transform=transform, nodata=0)
