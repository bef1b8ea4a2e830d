"""Real GeoTIFFs from ``../shared/data/geotiff`` and the real ``models.runtime`` extractor."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.conftest_tiles import real_file, utm_geotiff
from tiles.errors import EmptyRasterError
from tiles.extract import FeatureExtractor, SiftExtractor
from tiles.geodesy import haversine_m, map_to_lonlat, parse_crs
from tiles.grid import TileKey
from tiles.index import IndexSettings, build_index
from tiles.raster import open_reference
from tiles.store import open_store, read_manifest

pytestmark = pytest.mark.realdata


def test_cogeo_web_mercator_cog(tmp_path: Path) -> None:
    path = real_file("geotiff/rasterio/cogeo.tif")
    with open_reference(path) as ref:
        assert ref.info.crs == "EPSG:3857" and ref.info.overviews == (2, 4, 8, 16, 32, 64)
        assert ref.frame.crs == "EPSG:32652"  # 128.65° E → UTM 52 N
        # 0.597 Web-Mercator metres are 0.472 ground metres at 37.67° N
        assert ref.frame.gsd_m == pytest.approx(0.5972 * np.cos(np.radians(37.668)), rel=2e-3)
        lon, lat = ref.info.centre_lonlat
        assert lon == pytest.approx(128.658, abs=1e-3) and lat == pytest.approx(37.669, abs=1e-3)
    report = build_index(path, tmp_path / "c", SiftExtractor(), IndexSettings(gsd_m=1.0))
    m = report.manifest
    assert report.status == "built" and m.stats is not None and m.stats.keypoints > 1000
    # the frame covers the same ground as the raster: ~ 483 m × 483 m
    f = m.grid.frame
    assert f.width * f.gsd_m == pytest.approx(486.0, abs=5.0)
    b = m.lonlat_bounds
    assert haversine_m(b.south, b.west, b.south, b.east) == pytest.approx(483.0, abs=5.0)
    with open_store(tmp_path / "c") as store:
        crs = parse_crs(f.crs)
        tile = store.get(TileKey(0, 0))
        assert tile is not None
        lons, lats = map_to_lonlat(crs, tile.map_xy[:, 0], tile.map_xy[:, 1])
        assert (b.west <= lons).all() and (lons <= b.east).all()
        assert (b.south <= lats).all() and (lats <= b.north).all()


def test_neon_utm_native(tmp_path: Path) -> None:
    path = real_file("geotiff/neon_osbs/OSBS_029.tif")
    with open_reference(path) as ref:
        assert ref.frame.crs == "EPSG:32617" == ref.info.crs
        assert ref.frame.gsd_m == pytest.approx(0.1)
        assert (ref.frame.width, ref.frame.height) == (400, 400)
    report = build_index(path, tmp_path / "c", SiftExtractor(),
                         IndexSettings(tile_px=256, overlap_px=32))
    assert report.manifest.stats is not None and report.manifest.stats.tiles_done == 4


def test_bgr_uint16_with_alpha(tmp_path: Path) -> None:
    path = real_file("geotiff/rasterio/RGBA.uint16.tif")
    with open_reference(path) as ref:
        assert ref.info.bands == (3, 2, 1) and ref.info.alpha_band == 4
        patch = ref.read_bounds(ref.frame.bounds)
        # alpha is 0 or 255 in this uint16 file: any non-zero alpha counts as opaque
        assert patch.pixels.dtype == np.uint16 and 0.45 < patch.valid.mean() < 0.52


def test_all_nodata_is_refused(tmp_path: Path) -> None:
    path = real_file("geotiff/rasterio/all-nodata.tif")
    with pytest.raises(EmptyRasterError, match="no valid pixel"):
        build_index(path, tmp_path / "c", SiftExtractor(), IndexSettings())
    assert not (tmp_path / "c").exists()


# --- the real LLFE runtime --------------------------------------------------------------------


def random_llfe_onnx(path: Path, dim: int = 128, seed: int = 0) -> Path:
    """A tiny random network with LLFE's ONNX interface: image (1,1,H,W) → descriptors
    (1,dim,H,W) L2-normalised, heatmap (1,1,H,W) in [0, 1]."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    w1 = numpy_helper.from_array(rng.standard_normal((dim, 1, 5, 5)).astype(np.float32), "w1")
    b1 = numpy_helper.from_array(np.zeros(dim, np.float32), "b1")
    w2 = numpy_helper.from_array(rng.standard_normal((1, dim, 1, 1)).astype(np.float32) * 0.1,
                                 "w2")
    b2 = numpy_helper.from_array(np.zeros(1, np.float32), "b2")
    nodes = [
        helper.make_node("Conv", ["image", "w1", "b1"], ["f"], pads=[2, 2, 2, 2]),
        helper.make_node("LpNormalization", ["f"], ["descriptors"], axis=1, p=2),
        helper.make_node("Mul", ["f", "f"], ["f2"]),
        helper.make_node("Conv", ["f2", "w2", "b2"], ["h"]),
        helper.make_node("Sigmoid", ["h"], ["heatmap"]),
    ]
    graph = helper.make_graph(
        nodes, "llfe-test",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 1, "H", "W"])],
        [helper.make_tensor_value_info("descriptors", TensorProto.FLOAT, [1, dim, "H", "W"]),
         helper.make_tensor_value_info("heatmap", TensorProto.FLOAT, [1, 1, "H", "W"])],
        initializer=[w1, b1, w2, b2])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def _index_with(extractor: FeatureExtractor, tmp_path: Path) -> None:
    ref = utm_geotiff(tmp_path / "r.tif", height=300, width=300)
    report = build_index(ref, tmp_path / "c", extractor,
                         IndexSettings(tile_px=160, overlap_px=16))
    m = read_manifest(tmp_path / "c")
    assert m is not None and m.model.sha256 == extractor.sha256
    assert m.preprocessing["extractor"] == dict(extractor.preprocessing)
    assert report.manifest.stats is not None and report.manifest.stats.keypoints > 0
    with open_store(tmp_path / "c", model_sha256=extractor.sha256,
                    preprocessing=extractor.preprocessing) as store:
        tile = store.get(store.tile_keys()[0])
        assert tile is not None and tile.descriptors.shape[1] == extractor.descriptor_dim


def test_models_runtime_extractor(tmp_path: Path) -> None:
    """``models.runtime.LLFEModel`` satisfies the protocol and indexes (random weights)."""
    runtime = pytest.importorskip("models.runtime")
    model = runtime.load_model(str(random_llfe_onnx(tmp_path / "llfe-test.onnx")))
    assert isinstance(model, FeatureExtractor)
    _index_with(model, tmp_path)


@pytest.mark.slow
def test_shipped_llfe_fast(tmp_path: Path) -> None:
    """The shipped ``llfe-fast`` weights, when they exist."""
    runtime = pytest.importorskip("models.runtime")
    from models.errors import ModelError

    try:
        model = runtime.load_model("llfe-fast")
    except ModelError as exc:
        pytest.skip(f"shipped llfe-fast weights not usable here: {exc}")
    _index_with(model, tmp_path)


def test_cli_index_with_an_onnx_model(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("models.runtime")
    from service.cli import main as cli_main

    onnx_path = random_llfe_onnx(tmp_path / "llfe-test.onnx")
    ref = utm_geotiff(tmp_path / "r.tif", height=200, width=200)
    args = ["index", str(ref), "--cache", str(tmp_path / "c"), "--model", str(onnx_path),
            "--tile", "128", "--overlap", "16", "--max-keypoints", "256"]
    assert cli_main(args) == 0
    assert "built; 4 tiles" in capsys.readouterr().out
    m = read_manifest(tmp_path / "c")
    assert m is not None and m.model.name == "llfe-test"
    assert m.preprocessing["extraction"]["max_keypoints"] == 256  # type: ignore[index]
