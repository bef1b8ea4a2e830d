"""Scale-set descriptors in the tile cache and the service (``irfix index --descriptor-scales``,
``IRFIX_DESCRIPTOR_SCALES``): stored, gathered, checked against the model, used to localize."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from models.multiscale import DESCRIPTOR_SCALE_PRESETS
from models.runtime import LLFEModel
from service.engine import EngineConfig, Prior, Reference, gather_reference, localize
from tests.conftest import load_shipped
from tests.conftest_tiles import utm_geotiff
from tiles.errors import StaleCacheError
from tiles.geodesy import haversine_m, map_to_lonlat, parse_crs
from tiles.index import IndexSettings, build_index
from tiles.raster import open_reference
from tiles.store import open_store

SET3 = DESCRIPTOR_SCALE_PRESETS["set3"]


@pytest.fixture(scope="module")
def model() -> LLFEModel:
    return load_shipped(descriptor_scales=SET3)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory, model: LLFEModel) -> Iterator[Path]:
    tmp = tmp_path_factory.mktemp("scale-set-cache")
    tif = utm_geotiff(tmp / "ref.tif", height=420, width=500, nodata_corner=True, seed=2)
    build_index(tif, tmp / "cache", model, IndexSettings(tile_px=256, overlap_px=32))
    yield tmp


def test_tiles_store_every_scale_and_gather_them(synthetic: Path, model: LLFEModel) -> None:
    with open_store(synthetic / "cache", model_sha256=model.sha256,
                    preprocessing=model.preprocessing) as store:
        keys = store.tile_keys()
        tile = store.get(keys[0])
        assert tile is not None and tile.scale_set is not None
        assert tile.scale_set.scales == SET3
        values = tile.scale_set.values
        assert values.shape == (3, len(tile), model.descriptor_dim)
        assert values.dtype == np.float16
        np.testing.assert_array_equal(values[1], tile.descriptors)  # block at 1 = the plain one
        assert not np.array_equal(values[0], values[2])
        union = gather_reference(Reference("r", store), keys).features
        assert union.scale_set is not None and union.scale_set.values.shape == (
            3, len(union), model.descriptor_dim)
        np.testing.assert_allclose(np.linalg.norm(union.scale_set.values, axis=2), 1, atol=1e-5)
        np.testing.assert_allclose(union.scale_set.values[1], union.descriptors, atol=1e-6)
        # what the cache holds equals a fresh extraction of the tile (float16 rounding)
        from tiles.extract import ExtractionSettings, extract_patch

        with open_reference(synthetic / "ref.tif") as reader:
            patch = reader.read_tile(store.grid, keys[0])
        fresh = extract_patch(model, patch, ExtractionSettings())
        assert fresh.scale_set is not None and len(fresh) == len(tile)
        np.testing.assert_allclose(tile.scale_set.values.astype(np.float32),
                                   fresh.scale_set.values, atol=2e-3)
        # with every keypoint's position relocalised on each copy, exactly
        assert tile.scale_set.xy is not None and fresh.scale_set.xy is not None
        np.testing.assert_array_equal(tile.scale_set.xy, fresh.scale_set.xy)
        np.testing.assert_array_equal(tile.scale_set.xy[1], tile.xy)
        # gathered into working-frame pixels like the keypoints themselves
        assert union.scale_set.xy is not None
        np.testing.assert_allclose(union.scale_set.xy[1], union.xy, atol=1e-3)
        step = np.abs(union.scale_set.xy - union.xy[None]).max(axis=2)
        assert step.max() < 6 and step[2].mean() > 0.05


def test_a_cache_blob_without_positions_still_reads(synthetic: Path, model: LLFEModel) -> None:
    """Scale-set caches written before session 14 hold no relocalised positions: they read,
    and the matcher falls back to the keypoints."""
    from dataclasses import replace

    from models.types import ScaleDescriptors
    from tiles.errors import CacheError
    from tiles.store import _tile_from_row

    with open_store(synthetic / "cache", model_sha256=model.sha256,
                    preprocessing=model.preprocessing) as store:
        tile = store.get(store.tile_keys()[0])
    assert tile is not None and tile.scale_set is not None
    old = replace(tile, scale_set=ScaleDescriptors(SET3, tile.scale_set.values))
    row = (tile.key.col, tile.key.row, *tile.bounds, len(tile), tile.valid_fraction,
           tile.xy.tobytes(), tile.map_xy.tobytes(), tile.scores.tobytes())
    dim = model.descriptor_dim
    back = _tile_from_row((*row, old.descriptor_blob()), dim, SET3)
    assert back.scale_set is not None and back.scale_set.xy is None
    np.testing.assert_array_equal(back.scale_set.values, tile.scale_set.values)
    full = _tile_from_row((*row, tile.descriptor_blob()), dim, SET3)
    assert full.scale_set is not None and full.scale_set.xy is not None
    with pytest.raises(CacheError, match="descriptor bytes"):
        _tile_from_row((*row, tile.descriptor_blob()[:-3]), dim, SET3)


def test_a_plain_model_refuses_a_scale_set_cache_and_info_names_it(synthetic: Path) -> None:
    from service.commands.index import format_info
    from tiles.store import describe_cache

    plain = load_shipped()
    with pytest.raises(StaleCacheError, match="preprocessing"), \
            open_store(synthetic / "cache", model_sha256=plain.sha256,
                       preprocessing=plain.preprocessing):
        pass
    assert "descriptor scales set3" in format_info(describe_cache(synthetic / "cache"))


def test_settings_validate_the_descriptor_scales() -> None:
    from pydantic import ValidationError

    from service.settings import Settings

    assert Settings(descriptor_scales="set3").descriptor_scale_factors == SET3
    assert Settings().descriptor_scale_factors == (1.0,)
    with pytest.raises(ValidationError, match="include 1"):
        Settings(descriptor_scales="0.71,1.41")
    both = Settings(descriptor_scales="set3")
    assert both.frame_descriptor_scale_factors == SET3  # frames: the caches' scales
    once = Settings(descriptor_scales="set3", frame_descriptor_scales="single")
    assert once.frame_descriptor_scale_factors == (1.0,)
    assert Settings(descriptor_scales="set3",
                    frame_descriptor_scales="1,1.41").frame_descriptor_scale_factors == (1.0, 1.41)
    with pytest.raises(ValidationError, match=r"does not have"):
        Settings(descriptor_scales="set2", frame_descriptor_scales="set3")
    with pytest.raises(ValidationError, match=r"does not have"):
        Settings(frame_descriptor_scales="set2")
    with pytest.raises(ValidationError, match="include 1"):
        Settings(descriptor_scales="set3", frame_descriptor_scales="0.71")
    from tiles.extract import load_extractor

    with pytest.raises(ValueError, match="not to 'sift'"):
        load_extractor("sift", descriptor_scales=SET3)


def test_a_zoomed_real_frame_localizes_without_scale_hypotheses(
        tmp_path: Path, model: LLFEModel, shared_data: Path) -> None:
    """A real aerial reference and a frame cut from it at 1.8× its GSD, heading known, no
    altitude, and no scale hypotheses: the scale sets bridge the zoom by themselves, plain
    descriptors do not."""
    src = shared_data / "geotiff" / "rasterio" / "cogeo.tif"
    status = {}
    for name, extractor in (("set3", model), ("plain", load_shipped())):
        cache = tmp_path / name
        build_index(src, cache, extractor, IndexSettings(tile_px=384, overlap_px=64))
        with open_store(cache, model_sha256=extractor.sha256,
                        preprocessing=extractor.preprocessing) as store:
            with open_reference(src) as reader:
                pixels = reader.read_bounds(reader.frame.bounds).pixels
            f = store.grid.frame
            col, row = f.width // 2, f.height // 2
            half = 230
            crop = pixels[row - half:row + half, col - half:col + half]
            frame = cv2.resize(crop, (256, 256), interpolation=cv2.INTER_AREA)  # ×1.8 the GSD
            lon, lat = map_to_lonlat(parse_crs(f.crs), f.west + col * f.gsd_m,
                                     f.north - row * f.gsd_m)
            prior = Prior(float(lat), float(lon), 60.0, heading_deg=0.0)
            config = EngineConfig(scales_without_altitude=(1.0,))
            fix: Any = localize(frame, prior, [Reference("r", store)], extractor, config)
            status[name] = fix.status
            if name == "set3":
                assert fix.status == "ok", (fix.reason, fix.diagnostics)
                assert haversine_m(float(lat), float(lon), fix.lat, fix.lon) < 3 * f.gsd_m
                # the refinement pass (frame warped to the reference's scale) runs plain
                assert fix.diagnostics["refinement"]["accepted"], fix.diagnostics
                # a frame described once still matches the cache's three scales
                once = localize(frame, prior, [Reference("r", store)],
                                model.with_descriptor_scales((1.0,)), config)
                assert once.status == "ok", (once.reason, once.diagnostics)
                assert haversine_m(float(lat), float(lon), once.lat, once.lon) < 3 * f.gsd_m
    assert status["plain"] != "ok", status


def test_the_refinement_twin_describes_at_one_scale_on_the_same_session(model: LLFEModel) -> None:
    from tiles.extract import ScaleSetExtractor, SiftExtractor

    assert isinstance(model, ScaleSetExtractor)
    assert not isinstance(SiftExtractor(), ScaleSetExtractor)
    twin = model.without_scale_sets()
    assert twin is not model and twin.descriptor_scales == (1.0,)
    assert model.descriptor_scales == SET3  # the original is untouched
    assert twin._session is model._session and twin.sha256 == model.sha256
    img = (np.random.default_rng(1).random((96, 96)) * 255).astype(np.uint8)
    a, b = model.extract(img), twin.extract(img)
    assert a.scale_set is not None and b.scale_set is None
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    plain = load_shipped()
    assert plain.without_scale_sets() is plain
    other = model.with_descriptor_scales((1.0, 1.41))
    assert other.descriptor_scales == (1.0, 1.41) and other._session is model._session
    assert model.with_descriptor_scales(SET3) is model
    with pytest.raises(ValueError, match="include 1"):
        model.with_descriptor_scales((0.71,))
    from tiles.extract import frame_extractor

    assert frame_extractor(model, (1.0,)).descriptor_scales == (1.0,)
    assert frame_extractor(SiftExtractor(), (1.0,)).name == "sift"
    with pytest.raises(ValueError, match="not to 'sift'"):
        frame_extractor(SiftExtractor(), SET3)


def test_the_service_setting_picks_the_model_and_must_match_the_cache(
        synthetic: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``IRFIX_DESCRIPTOR_SCALES`` builds the frames' model: with the cache's scales the app
    starts and localizes; with other ones it refuses to start, naming the cache."""
    from fastapi.testclient import TestClient

    from service.api import create_app
    from service.errors import ConfigurationError
    from service.settings import Settings

    monkeypatch.setenv("IRFIX_DESCRIPTOR_SCALES", "set3")
    settings = Settings(caches=(synthetic / "cache",), db=tmp_path / "db.sqlite")
    assert settings.descriptor_scale_factors == SET3
    with open_reference(synthetic / "ref.tif") as reader:
        pixels = reader.read_bounds(reader.frame.bounds).pixels
        f = reader.frame
    col, row = 300, 250
    crop = np.ascontiguousarray(pixels[row - 96:row + 96, col - 96:col + 96])
    ok, png = cv2.imencode(".png", cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY))
    assert ok
    lon, lat = map_to_lonlat(parse_crs(f.crs), f.west + col * f.gsd_m, f.north - row * f.gsd_m)
    with TestClient(create_app(settings)) as client:
        r = client.post("/localize", files={"frame": ("f.png", png.tobytes(), "image/png")},
                        data={"lat": str(lat), "lon": str(lon), "prior_sigma_m": "30",
                              "heading_deg": "0"})
        assert r.status_code == 200, r.text
        fix = r.json()
        assert fix["status"] == "ok", fix
        assert haversine_m(float(lat), float(lon), fix["lat"], fix["lon"]) < 2.0
    # frames described once against the set3 cache: it starts (the cache is checked against
    # the caches' scales) and localizes
    monkeypatch.setenv("IRFIX_FRAME_DESCRIPTOR_SCALES", "single")
    once = Settings(caches=(synthetic / "cache",), db=tmp_path / "db1.sqlite")
    app = create_app(once)
    with TestClient(app) as client:
        assert app.state.ctx.extractor.descriptor_scales == (1.0,)
        r = client.post("/localize", files={"frame": ("f.png", png.tobytes(), "image/png")},
                        data={"lat": str(lat), "lon": str(lon), "prior_sigma_m": "30",
                              "heading_deg": "0"})
        assert r.status_code == 200 and r.json()["status"] == "ok", r.text
        assert haversine_m(float(lat), float(lon), r.json()["lat"], r.json()["lon"]) < 2.0
    monkeypatch.delenv("IRFIX_FRAME_DESCRIPTOR_SCALES")
    monkeypatch.setenv("IRFIX_DESCRIPTOR_SCALES", "single")
    plain = Settings(caches=(synthetic / "cache",), db=tmp_path / "db2.sqlite")
    with pytest.raises(ConfigurationError, match="reference cache"), \
            TestClient(create_app(plain)):
        pass
    monkeypatch.setenv("IRFIX_EXTRACT_SCALES", "multi")
    monkeypatch.setenv("IRFIX_DESCRIPTOR_SCALES", "set3")
    both = Settings(caches=(synthetic / "cache",), db=tmp_path / "db3.sqlite")
    with pytest.raises(ConfigurationError, match="do not combine"), \
            TestClient(create_app(both)):
        pass
