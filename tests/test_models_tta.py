"""Heatmap test-time augmentation over the dihedral group (models.tta, LLFEModel(heatmap_tta))."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from models.registry import DEFAULT_MODEL
from models.runtime import LLFEModel, load_model
from models.tta import (
    TTA_CHOICES,
    TTA_KEY,
    average_heatmap,
    check_tta,
    comparable_preprocessing,
    transforms,
)
from tests.conftest import load_shipped


@pytest.fixture(scope="module")
def model() -> LLFEModel:
    return load_shipped()


@pytest.fixture(scope="module")
def model8() -> LLFEModel:
    return load_shipped(heatmap_tta=8)


@pytest.mark.parametrize("bad", [0, 3, 16, -1, True, 2.0, "8"])
def test_bad_choices_are_named(bad: object) -> None:
    with pytest.raises(ValueError, match=r"one of \[1, 2, 4, 8\]"):
        check_tta(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="heatmap TTA"):
        load_model(DEFAULT_MODEL, heatmap_tta=bad)  # type: ignore[arg-type]


def test_transforms_are_the_dihedral_group_with_inverses() -> None:
    a = np.arange(12, dtype=np.float32).reshape(3, 4)  # no symmetry: 8 distinct images
    pairs = transforms(8)
    images = [fwd(a) for fwd, _ in pairs]
    assert len({(im.shape, im.tobytes()) for im in map(np.ascontiguousarray, images)}) == 8
    for (_, inv), im in zip(pairs, images, strict=True):
        np.testing.assert_array_equal(inv(im), a)
    np.testing.assert_array_equal(images[0], a)
    assert [len(transforms(n)) for n in TTA_CHOICES] == list(TTA_CHOICES)


def test_average_of_an_equivariant_detector_is_itself() -> None:
    """A detector that commutes with flips and transposes (a blur) is left unchanged; a
    position-dependent bias that does not (a ramp added to the image) is symmetrised."""
    rng = np.random.default_rng(0)
    img = rng.random((10, 14)).astype(np.float32)

    def blur(x: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(x, (5, 5), 1.0, borderType=cv2.BORDER_REFLECT)

    for n in TTA_CHOICES:
        np.testing.assert_allclose(average_heatmap(blur, img, blur(img), n), blur(img),
                                   atol=1e-6)
    ramp = np.linspace(0, 1, 14, dtype=np.float32)[None].repeat(10, 0) ** 2

    def biased(x: np.ndarray) -> np.ndarray:
        return x + ramp

    bias = average_heatmap(biased, img, biased(img), 4) - img
    np.testing.assert_allclose(bias, bias[:, ::-1], atol=1e-6)
    np.testing.assert_allclose(bias, bias[::-1, :], atol=1e-6)
    assert np.ptp(bias) < 0.5 * np.ptp(ramp)
    assert average_heatmap(biased, img, img, 1) is img


def test_model_heatmap_tta_makes_keypoints_flip_covariant(model8: LLFEModel) -> None:
    """With all eight copies the averaged heatmap is invariant under the group, so the
    keypoints of a flipped or transposed image are exactly the flipped keypoints (one pass is
    not: ~1/5 of its peaks move)."""
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.random((96, 128)).astype(np.float32), (0, 0), 2.0)
    base = model8.extract(img, max_keypoints=200)
    assert len(base) > 50
    for name, flipped, expect in (
            ("lr", img[:, ::-1], lambda xy: np.c_[128 - xy[:, 0], xy[:, 1]]),
            ("transpose", img.T, lambda xy: xy[:, ::-1])):
        got = model8.extract(np.ascontiguousarray(flipped), max_keypoints=200)
        want = expect(base.xy)
        d = np.linalg.norm(got.xy[:, None] - want[None], axis=2).min(axis=1)
        assert np.mean(d < 1e-3) > 0.95, (name, np.mean(d < 1e-3))


def test_heatmap_tta_keeps_descriptors_and_shape_contract(model: LLFEModel,
                                                          model8: LLFEModel) -> None:
    """Odd sides, a nodata mask and the keypoint budget hold; descriptors still come from the
    unaugmented pass (its dense map sampled at the new keypoints)."""
    from models.keypoints import sample_descriptors

    rng = np.random.default_rng(5)
    img = (cv2.GaussianBlur(rng.random((101, 87)), (0, 0), 1.5) * 60000).astype(np.uint16)
    valid = np.ones(img.shape, bool)
    valid[:, :30] = False
    f8 = model8.extract(img, valid=valid, max_keypoints=80)
    f1 = model.extract(img, valid=valid, max_keypoints=80, keep_dense=True)
    assert 0 < len(f8) <= 80 and f8.image_size == (87, 101)
    assert (f8.xy[:, 0] >= 30).all()
    assert f1.dense is not None
    np.testing.assert_allclose(f8.descriptors,
                               sample_descriptors(f1.dense.values, f8.xy, f1.dense.scale),
                               atol=1e-5)
    gap = np.linalg.norm(f8.xy[:, None] - f1.xy[None], axis=2).min(axis=1)
    assert np.mean(gap < 1e-3) < 0.5  # the keypoints did move


def test_preprocessing_names_tta_but_caches_stay_compatible(model: LLFEModel,
                                                            model8: LLFEModel,
                                                            tmp_path: Path) -> None:
    """The augmentation is recorded in the cache key, but a cache indexed with it serves a
    model without it (it only moves keypoints); other settings still refuse."""
    from service.commands.index import format_info
    from tests.conftest_tiles import utm_geotiff
    from tiles.errors import StaleCacheError
    from tiles.index import IndexSettings, build_index
    from tiles.store import describe_cache, open_store

    assert TTA_KEY not in model.preprocessing and model8.preprocessing[TTA_KEY] == 8
    assert comparable_preprocessing(model8.preprocessing) == dict(model.preprocessing)
    tif = utm_geotiff(tmp_path / "ref.tif", height=200, width=240, nodata_corner=False)
    build_index(tif, tmp_path / "cache", model8, IndexSettings(tile_px=256, overlap_px=32))
    assert "heatmap TTA 8" in format_info(describe_cache(tmp_path / "cache"))
    for frames in (model, model8):
        with open_store(tmp_path / "cache", model_sha256=frames.sha256,
                        preprocessing=frames.preprocessing):
            pass
    multi = load_model(DEFAULT_MODEL, scales=(1.41, 1.0))
    with pytest.raises(StaleCacheError, match="preprocessing"), \
            open_store(tmp_path / "cache", model_sha256=multi.sha256,
                       preprocessing=multi.preprocessing):
        pass


@pytest.mark.parametrize("name, gain", [("llfe-fast", 0.04), (DEFAULT_MODEL, 0.0)])
def test_heatmap_tta_places_keypoints_better_on_real_held_out_pairs(
        name: str, gain: float, shared_data: Path) -> None:
    """Held-out NAIP pairs under known homographies: the averaged heatmap's keypoints match
    within 1 px more often. With llfe-fast's half-resolution heatmap by 0.10 on 20 pairs
    (0.52 → 0.62, docs/BENCHMARKS.md session 9); llfe-fast-fr's full-resolution head has
    learnt most of it (0.762 → 0.774, session 10), so for it the test only asks for no loss."""
    from lab.training.evaluate import eval_pairs, score_pair
    from models.homography import HomographyConfig

    mma1: dict[int, list[float]] = {1: [], 8: []}
    pairs = [p for p in eval_pairs(shared_data, 8) if p.suite == "naip-rgb"]
    assert len(pairs) == 8
    plain, averaged = load_model(name), load_model(name, heatmap_tta=8)
    for p in pairs:
        for n, m in ((1, plain), (8, averaged)):
            f1, f2 = m.extract(p.img1, max_keypoints=1024), m.extract(p.img2, max_keypoints=1024)
            mma1[n].append(score_pair(f1, f2, p.H, 256, HomographyConfig()).mma[0])
    assert np.mean(mma1[8]) > np.mean(mma1[1]) + gain, mma1


def test_sift_takes_no_heatmap_tta() -> None:
    from tiles.extract import load_extractor

    with pytest.raises(ValueError, match="LLFE models only"):
        load_extractor("sift", heatmap_tta=4)


def test_benchmark_methods_carry_their_tta(model8: LLFEModel) -> None:
    from lab.bench.catalogue import build_methods

    methods, _ = build_methods([DEFAULT_MODEL, "sift"], heatmap_tta=8)
    names = {m.name: m for m in methods}
    assert set(names) == {f"{DEFAULT_MODEL}+tta8", "sift"}
    assert names[f"{DEFAULT_MODEL}+tta8"].model.heatmap_tta == 8  # type: ignore[attr-defined]
    both, _ = build_methods([DEFAULT_MODEL], scales=(1.41, 1.0), heatmap_tta=4)
    assert [m.name for m in both] == [f"{DEFAULT_MODEL}@multi+tta4"]
