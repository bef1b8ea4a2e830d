"""Multi-scale extraction (models.multiscale, LLFEModel.extract(scales=...))."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from models.homography import HomographyConfig, estimate_homography
from models.keypoints import keep_valid
from models.match import match_features
from models.multiscale import (
    SCALE_PRESETS,
    merge,
    parse_scales,
    resize_input,
    scales_label,
    to_original,
)
from models.registry import DEFAULT_MODEL
from models.runtime import LLFEModel, load_model
from models.types import Features
from tests.conftest import load_shipped


@pytest.fixture(scope="module")
def model() -> LLFEModel:
    return load_shipped()


def _features(xy: list[tuple[float, float]], scores: list[float],
              size: tuple[int, int]) -> Features:
    n = len(xy)
    desc = np.eye(n, 4, dtype=np.float32) if n else np.zeros((0, 4), np.float32)
    return Features(np.array(xy, np.float32).reshape(n, 2), np.array(scores, np.float32),
                    desc, size)


def test_presets_and_lists_parse() -> None:
    assert parse_scales("multi") == SCALE_PRESETS["multi"] == (1.41, 1.0)
    assert parse_scales(" Fine ") == (2.0, 1.41, 1.0)
    assert parse_scales("1.41,1") == (1.41, 1.0)
    assert scales_label((1.41, 1.0)) == "multi"
    assert scales_label((1.41, 1.0, 0.71)) == "1.41,1,0.71"


@pytest.mark.parametrize("text, message", [
    ("", "at least one"), ("0", "lie in"), ("-1", "lie in"), ("nan", "lie in"),
    ("5", "lie in"), ("1,1", "distinct"), ("big", "comma-separated")])
def test_bad_scales_are_named(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_scales(text)


def test_to_original_maps_corner_coordinates() -> None:
    f = _features([(25.0, 20.0), (0.0, 0.0), (50.0, 40.0)], [0.9, 0.5, 0.1], (50, 40))
    out = to_original(f, (100, 80))
    np.testing.assert_allclose(out.xy, [[50, 40], [0, 0], [100, 80]])
    assert out.image_size == (100, 80) and out.dense is None


def test_merge_keeps_the_best_scores_across_scales() -> None:
    a = _features([(1, 1), (2, 2)], [0.9, 0.2], (10, 10))
    b = _features([(3, 3), (4, 4)], [0.5, 0.95], (10, 10))
    m = merge([a, b], (10, 10), max_keypoints=3, descriptor_dim=4)
    np.testing.assert_allclose(m.scores, [0.95, 0.9, 0.5])
    np.testing.assert_allclose(m.xy, [[4, 4], [1, 1], [3, 3]])
    empty = merge([], (10, 10), 5, 4)
    assert len(empty) == 0 and empty.descriptors.shape == (0, 4)


def test_resized_mask_never_grows_into_nodata() -> None:
    img = np.random.default_rng(0).random((40, 60)).astype(np.float32)
    valid = np.ones((40, 60), bool)
    valid[:, 31:] = False
    for scale in (0.5, 0.71, 1.41, 2.0):
        small, mask = resize_input(img, valid, scale)
        assert mask is not None and small.shape == mask.shape
        # every valid pixel of the copy maps back inside the valid half
        xs = np.nonzero(mask)[1]
        assert ((xs + 1) / scale <= 31 + 1e-6).all(), scale
    f = _features([(10.5, 5.5), (40.5, 5.5)], [0.9, 0.8], (60, 40))
    assert keep_valid(f, valid).xy.tolist() == [[10.5, 5.5]]


def test_load_model_rejects_bad_scales() -> None:
    with pytest.raises(ValueError, match="distinct"):
        load_model(DEFAULT_MODEL, scales=(1.0, 1.0))


def test_one_scale_equals_extraction_of_the_resized_image(model: LLFEModel) -> None:
    """scales=(0.5,) finds the keypoints of the image resized by ½, at twice their position."""
    from lab.bench.synthetic import texture

    img = texture(192, 256, bands=1, seed=3)[0].astype(np.float32) / 255.0
    half = cv2.resize(img, (128, 96), interpolation=cv2.INTER_AREA)
    a = model.extract(img, max_keypoints=300, scales=(0.5,))
    b = model.extract(half, max_keypoints=300)
    assert a.image_size == (256, 192)
    d = np.linalg.norm(a.xy[:, None] - 2 * b.xy[None], axis=2).min(axis=1)
    assert (d < 0.1).mean() > 0.8, np.percentile(d, [50, 90])


def test_multiscale_extraction_keeps_mask_budget_and_cache_key(model: LLFEModel) -> None:
    from lab.bench.synthetic import texture

    img = texture(128, 160, bands=1, seed=5)[0]
    valid = np.zeros(img.shape, bool)
    valid[:, :80] = True
    f = model.extract(img, valid=valid, max_keypoints=200, scales=(1.41, 1.0, 0.71),
                      keep_dense=True)
    assert 0 < len(f) <= 200 and f.xy[:, 0].max() < 80
    assert (np.diff(f.scores) <= 0).all()
    assert f.dense is None  # one scale's map would not fit the merged descriptors
    assert model.extract(img, keep_dense=True).dense is not None
    multi = load_model(DEFAULT_MODEL, scales=SCALE_PRESETS["multi"])
    assert "scales" not in model.preprocessing
    assert multi.preprocessing["scales"] == [1.41, 1.0]
    assert len(multi.extract(img, max_keypoints=5000)) > len(model.extract(img,
                                                                           max_keypoints=5000))


def test_multiscale_matches_a_strongly_zoomed_real_image(model: LLFEModel,
                                                         shared_data: Path) -> None:
    """A real aerial crop against itself zoomed 1.9× and turned 20°: beyond what one scale
    verifies, but the multi preset's homography lands within 3 px."""
    import rasterio

    with rasterio.open(shared_data / "geotiff" / "rasterio" / "cogeo.tif") as src:
        rgb = np.transpose(src.read([1, 2, 3], window=((300, 556), (300, 556))), (1, 2, 0))
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    a = np.radians(20)
    zoom = 1.9
    c = 128.0
    H = np.array([[zoom * np.cos(a), -zoom * np.sin(a), 0], [zoom * np.sin(a),
                  zoom * np.cos(a), 0], [0, 0, 1]])
    H[:2, 2] = np.array([c, c]) - H[:2, :2] @ np.array([c, c])  # about the centre
    frame = cv2.warpPerspective(grey, H, (256, 256))  # ref px → frame px = H
    t = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    H = t @ H @ np.linalg.inv(t)  # in the keypoints' pixel-corner convention
    inliers = {}
    for scales in ((1.0,), SCALE_PRESETS["multi"]):
        f_ref = model.extract(grey, max_keypoints=1024, scales=scales)
        f_frame = model.extract(frame, max_keypoints=1024, scales=scales)
        m = match_features(f_ref, f_frame)
        res = estimate_homography(f_ref.xy[m.index0], f_frame.xy[m.index1], HomographyConfig())
        inliers[scales] = res.n_inliers
    assert inliers[SCALE_PRESETS["multi"]] > inliers[(1.0,)] + 15, inliers  # single: ~0
    assert res.matrix is not None, res.reason
    inner = np.array([[96, 96], [160, 96], [160, 160], [96, 160]], np.float64)[None]
    err = np.linalg.norm(cv2.perspectiveTransform(inner, res.matrix)[0]
                         - cv2.perspectiveTransform(inner, H)[0], axis=1)
    assert err.max() < 3.0, err


def test_a_single_scale_cache_refuses_a_multiscale_model(model: LLFEModel,
                                                         tmp_path: Path) -> None:
    """The scales are part of the cache key: features of another scale set never mix."""
    from tests.conftest_tiles import utm_geotiff
    from tiles.errors import StaleCacheError
    from tiles.index import IndexSettings, build_index
    from tiles.store import open_store

    tif = utm_geotiff(tmp_path / "ref.tif", height=200, width=240, nodata_corner=False)
    build_index(tif, tmp_path / "cache", model, IndexSettings(tile_px=256, overlap_px=32))
    with open_store(tmp_path / "cache", model_sha256=model.sha256,
                    preprocessing=model.preprocessing):
        pass
    multi = load_model(DEFAULT_MODEL, scales=SCALE_PRESETS["multi"])
    with pytest.raises(StaleCacheError, match="preprocessing"), \
            open_store(tmp_path / "cache", model_sha256=multi.sha256,
                       preprocessing=multi.preprocessing):
        pass
    from service.commands.index import format_info
    from tiles.store import describe_cache

    assert "extract scales single" in format_info(describe_cache(tmp_path / "cache"))
    build_index(tif, tmp_path / "multi", multi, IndexSettings(tile_px=256, overlap_px=32))
    with open_store(tmp_path / "multi", model_sha256=multi.sha256,
                    preprocessing=multi.preprocessing):
        pass
    assert "extract scales multi" in format_info(describe_cache(tmp_path / "multi"))


def test_benchmark_methods_carry_their_scales(model: LLFEModel) -> None:
    from lab.bench.catalogue import build_methods

    methods, _ = build_methods([DEFAULT_MODEL, "sift"], scales=SCALE_PRESETS["multi"])
    names = {m.name: m for m in methods}
    assert set(names) == {f"{DEFAULT_MODEL}@multi", "sift"}
    llfe = names[f"{DEFAULT_MODEL}@multi"]
    assert llfe.model.scales == (1.41, 1.0)  # type: ignore[attr-defined]
    single, _ = build_methods([DEFAULT_MODEL])
    assert [m.name for m in single] == [DEFAULT_MODEL]
