"""Helpers shared by the tests that fly simulated flights (``lab.bench.flightsim``): the
camera and a textured reference. Imported explicitly; not a pytest plugin."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from affine import Affine

from lab.bench.flightsim import Camera, RefImage, load_reference
from lab.bench.synthetic import texture
from tests.conftest_tiles import write_geotiff

CAMERA = Camera(size_px=(320, 256), hfov_deg=50.0, altitude_m=100.0)


def synthetic_reference(directory: Path) -> RefImage:
    """A textured RGB GeoTIFF, UTM 33N at 0.5 m/px, 450 × 350 m (values ≥ 1, ≤ 230)."""
    tif = directory / "synthetic.tif"
    data = (texture(700, 900, 3, "uint8", seed=3, floor=1).astype(np.float32) * 0.9)
    write_geotiff(tif, data.astype(np.uint8), crs="EPSG:32633",
                  transform=Affine(0.5, 0, 600_000.0, 0, -0.5, 5_340_000.0))
    return load_reference("synthetic", tif)
