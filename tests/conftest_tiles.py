"""Helpers shared by the ``tests/test_tiles_*.py`` modules: synthetic GeoTIFFs, real data.

Imported explicitly (``from conftest_tiles import ...``); not a pytest plugin.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio
from affine import Affine
from numpy.typing import NDArray
from rasterio.enums import ColorInterp
from rasterio.errors import NotGeoreferencedWarning

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
GEOTIFF_DIR = SHARED_DATA / "geotiff"


def real_file(relative: str) -> Path:
    """A file of ``../shared/data``; skips the test when it is absent."""
    path = SHARED_DATA / relative
    if not path.exists():
        pytest.skip(f"real data not present: {path}")
    return path


def textured(height: int, width: int, bands: int = 3, dtype: str = "uint8",
             seed: int = 0) -> NDArray[np.generic]:
    """(bands, H, W) image with multi-scale texture and blobs, so detectors find corners."""
    rng = np.random.default_rng(seed)
    img = np.zeros((height, width), np.float32)
    for sigma, weight in ((1.5, 0.3), (4.0, 0.5), (12.0, 1.0)):
        noise = rng.standard_normal((height, width)).astype(np.float32)
        img += weight * cv2.GaussianBlur(noise, (0, 0), sigma) * sigma
    for _ in range(max(height * width // 4000, 4)):
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        cv2.circle(img, (x, y), int(rng.integers(3, 12)), float(rng.uniform(-3, 3)), -1)
    img = (img - img.min()) / max(float(np.ptp(img)), 1e-6)
    top = 255 if dtype == "uint8" else 4000
    out = np.stack([img * (0.8 + 0.1 * b) for b in range(bands)], axis=0)
    return np.clip(out * top, 0, top).astype(dtype)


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
