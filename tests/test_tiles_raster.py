"""Reference reading: validation, working frames in several CRSs, masks, windowed reads."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rasterio
from affine import Affine
from rasterio.enums import ColorInterp

from tests.conftest_tiles import textured, utm_geotiff, write_geotiff
from tiles.errors import (
    NotGeoreferencedError,
    RasterReadError,
    UnknownCRSError,
    UnsupportedRasterError,
)
from tiles.geodesy import lonlat_to_map, parse_crs
from tiles.grid import Bounds, TileGrid, TileKey
from tiles.raster import choose_overview, open_reference, reference_identity, select_bands


def test_native_utm_frame_is_the_native_grid(tmp_path: Path) -> None:
    path = utm_geotiff(tmp_path / "utm.tif", height=300, width=400)
    with open_reference(path) as ref:
        f = ref.frame
        assert f.crs == "EPSG:32633"
        assert (f.west, f.north, f.gsd_m, f.width, f.height) == (600_000.0, 5_340_000.0, 0.5,
                                                                 400, 300)
        grid = TileGrid(f, 256, 32)
        patch = ref.read_tile(grid, TileKey(1, 0))
    with rasterio.open(path) as ds:
        native = ds.read(window=((0, 256), (224, 400)))
    # identical pixels where the tile overlaps the raster, invalid past its right edge
    assert np.array_equal(np.moveaxis(patch.pixels[:, :176], -1, 0), native)
    assert patch.valid[:, :176].all() and not patch.valid[:, 176:].any()
    assert patch.transform == grid.transform(TileKey(1, 0))
    assert patch.bounds == grid.bounds(TileKey(1, 0))


def test_nodata_becomes_invalid(tmp_path: Path) -> None:
    path = utm_geotiff(tmp_path / "utm.tif", height=400, width=400, nodata_corner=True)
    with open_reference(path) as ref:
        patch = ref.read_bounds(ref.frame.bounds)
    assert patch.pixels.shape == (400, 400, 3) and patch.pixels.dtype == np.uint8
    assert not patch.valid[:100, :100].any()
    assert patch.valid[100:, :].all() and patch.valid[:, 100:].all()


def test_alpha_band_web_mercator_reprojected_to_utm(tmp_path: Path) -> None:
    data = textured(400, 400, 4, "uint8", seed=1)
    data[3] = 255
    data[3, :, :200] = 0  # left half transparent
    x0, y0 = 1_822_000.0, 6_141_000.0  # EPSG:3857 near 16.37°E 48.2°N
    path = write_geotiff(tmp_path / "merc.tif", data, crs="EPSG:3857",
                         transform=Affine(0.75, 0, x0, 0, -0.75, y0),
                         colorinterp=(ColorInterp.red, ColorInterp.green, ColorInterp.blue,
                                      ColorInterp.alpha))
    with open_reference(path) as ref:
        assert ref.info.alpha_band == 4 and ref.info.bands == (1, 2, 3)
        f = ref.frame
        assert f.crs == "EPSG:32633"  # Web Mercator at 48° N is 50 % off scale → UTM
        assert f.gsd_m == pytest.approx(0.75 * np.cos(np.radians(48.2)), rel=2e-3)
        patch = ref.read_bounds(f.bounds)
    h, w = patch.valid.shape
    assert 0.42 < patch.valid.mean() < 0.52  # right half valid (minus warp margins)
    assert not patch.valid[h // 2, : w // 3].any()
    assert patch.valid[h // 2, 2 * w // 3: w - 10].all()  # frame ⊃ rotated footprint


def test_geographic_uint16_grey_gets_local_utm(tmp_path: Path) -> None:
    data = textured(300, 300, 1, "uint16", seed=2)
    path = write_geotiff(tmp_path / "geo.tif", data, crs="EPSG:4326",
                         transform=Affine(1e-5, 0, -58.40, 0, -1e-5, -34.60), nodata=0)
    with open_reference(path) as ref:
        f = ref.frame
        assert f.crs == "EPSG:32721"  # Buenos Aires: UTM 21 S
        assert f.gsd_m == pytest.approx(np.sqrt(1.1119 * 0.9154), rel=5e-3)
        patch = ref.read_bounds(f.bounds)
        assert patch.pixels.ndim == 2 and patch.pixels.dtype == np.uint16
        assert patch.valid.mean() > 0.9
        # the reference's centre lands at the frame's centre
        cx, cy = lonlat_to_map(parse_crs(f.crs), -58.4 + 0.0015, -34.6 - 0.0015)
        b = f.bounds
        assert cx == pytest.approx((b.west + b.east) / 2, abs=2 * f.gsd_m)
        assert cy == pytest.approx((b.south + b.north) / 2, abs=2 * f.gsd_m)


def test_coarser_gsd_uses_overviews(tmp_path: Path) -> None:
    data = textured(1024, 1024, 3, "uint8", seed=3)
    path = write_geotiff(tmp_path / "ovr.tif", data, crs="EPSG:32633",
                         transform=Affine(0.5, 0, 600_000.0, 0, -0.5, 5_340_000.0),
                         overviews=(2, 4))
    with open_reference(path, gsd_m=2.0) as ref:
        assert ref.info.overviews == (2, 4)
        assert (ref.frame.width, ref.frame.height) == (256, 256)
        patch = ref.read_bounds(ref.frame.bounds)
        assert patch.pixels.shape == (256, 256, 3) and patch.valid.all()
        assert 1 in ref._sources  # read from the factor-4 overview
    assert choose_overview(0.5, (2, 4, 8), 0.9) == (None, 1)
    assert choose_overview(0.5, (2, 4, 8), 1.9) == (0, 2)
    assert choose_overview(0.5, (2, 4, 8), 2.0) == (1, 4)
    assert choose_overview(0.5, (2, 4, 8), 100.0) == (2, 8)


def test_bgr_band_order_is_reordered(tmp_path: Path) -> None:
    assert select_bands(("blue", "green", "red", "alpha")) == ((3, 2, 1), 4)
    assert select_bands(("red", "green", "blue", "undefined")) == ((1, 2, 3), None)
    assert select_bands(("gray",)) == ((1,), None)
    assert select_bands(("gray", "alpha")) == ((1,), 2)
    assert select_bands(("undefined", "undefined", "undefined", "undefined")) == ((1, 2, 3), None)
    with pytest.raises(UnsupportedRasterError):
        select_bands(("alpha",))


def test_read_arbitrary_map_window(tmp_path: Path) -> None:
    path = utm_geotiff(tmp_path / "utm.tif", height=300, width=400, nodata_corner=False)
    with open_reference(path) as ref:
        box = Bounds(600_010.0, 5_339_900.0, 600_060.0, 5_339_950.0)
        patch = ref.read_bounds(box)
        assert patch.pixels.shape == (100, 100, 3) and patch.bounds == box
        coarse = ref.read_bounds(box, gsd_m=1.0)
        assert coarse.pixels.shape == (50, 50, 3)
        outside = ref.read_bounds(Bounds(590_000.0, 5_339_000.0, 590_050.0, 5_339_050.0))
        assert not outside.valid.any()
    with rasterio.open(path) as ds:
        native = ds.read(window=((100, 200), (20, 120)))
    assert np.array_equal(np.moveaxis(patch.pixels, -1, 0), native)


@pytest.mark.parametrize("kind", ["no_crs", "no_transform"])
def test_not_georeferenced(tmp_path: Path, kind: str) -> None:
    data = textured(64, 64, 1)
    if kind == "no_crs":
        path = write_geotiff(tmp_path / "a.tif", data, crs=None,
                             transform=Affine(1, 0, 0, 0, -1, 0))
    else:
        path = write_geotiff(tmp_path / "a.tif", data, crs=None, transform=None)
    with pytest.raises(NotGeoreferencedError, match=r"no CRS|no geotransform"), \
            open_reference(path):
        pass


def test_unknown_crs(tmp_path: Path) -> None:
    path = write_geotiff(tmp_path / "local.tif", textured(64, 64, 1),
                         crs='LOCAL_CS["site grid",UNIT["metre",1]]',
                         transform=Affine(1, 0, 0, 0, -1, 64))
    with pytest.raises(UnknownCRSError, match="not tied to the Earth"), open_reference(path):
        pass


def test_corrupt_missing_and_unsupported(tmp_path: Path) -> None:
    bad = tmp_path / "bad.tif"
    bad.write_bytes(b"II*\x00" + b"\x07" * 200)
    with pytest.raises(RasterReadError, match="cannot open"), open_reference(bad):
        pass
    with pytest.raises(RasterReadError, match="no such file"), \
            open_reference(tmp_path / "missing.tif"):
        pass
    empty = tmp_path / "empty.tif"
    empty.write_bytes(b"")
    with pytest.raises(RasterReadError), open_reference(empty):
        pass
    floats = write_geotiff(tmp_path / "f.tif", textured(32, 32, 1).astype(np.float32),
                           crs="EPSG:32633", transform=Affine(1, 0, 6e5, 0, -1, 5e6))
    with pytest.raises(UnsupportedRasterError, match="data type"), open_reference(floats):
        pass
    five = write_geotiff(tmp_path / "5.tif", textured(32, 32, 5), crs="EPSG:32633",
                         transform=Affine(1, 0, 6e5, 0, -1, 5e6))
    with pytest.raises(UnsupportedRasterError, match="5 bands"), open_reference(five):
        pass


def test_reference_identity(tmp_path: Path) -> None:
    path = utm_geotiff(tmp_path / "utm.tif", height=64, width=64)
    ident = reference_identity(path)
    assert ident.path == str(path.resolve()) and ident.size_bytes == path.stat().st_size
    assert ident.sha256 is None and "mtime_ns" in ident.key_fields()
    hashed = reference_identity(path, checksum=True)
    assert hashed.sha256 is not None and len(hashed.sha256) == 64
    assert "path" not in hashed.key_fields()  # content-addressed: moving the file is fine


def test_rotated_source_grid_is_warped_north_up(tmp_path: Path) -> None:
    data = textured(200, 200, 3, "uint8", seed=4)
    data[data == 0] = 1
    rot = Affine.translation(600_000.0, 5_340_000.0) @ Affine.rotation(30.0) @ Affine.scale(1, -1)
    path = write_geotiff(tmp_path / "rot.tif", data, crs="EPSG:32633", transform=rot, nodata=0)
    with open_reference(path) as ref:
        f = ref.frame
        assert f.gsd_m == pytest.approx(1.0)
        # the north-up frame holds the rotated square: (cos 30° + sin 30°) · 200 m per side
        assert f.width == f.height == pytest.approx(273, abs=1)
        patch = ref.read_bounds(f.bounds)
    assert patch.valid.mean() == pytest.approx(200 * 200 / 273.2 ** 2, abs=0.02)


def test_working_crs_override(tmp_path: Path) -> None:
    path = utm_geotiff(tmp_path / "utm.tif", height=100, width=100, nodata_corner=False)
    with open_reference(path, crs="EPSG:3035") as ref:  # ETRS89-LAEA Europe
        assert ref.frame.crs == "EPSG:3035"
        assert ref.frame.gsd_m == pytest.approx(0.5, rel=2e-3)
        assert ref.read_bounds(ref.frame.bounds).valid.mean() > 0.8  # rotated by ≈ 4°
    with pytest.raises(ValueError, match="not projected in metres"), \
            open_reference(path, crs="EPSG:4326"):
        pass
    with pytest.raises(UnknownCRSError), open_reference(path, crs="EPSG:0"):
        pass
