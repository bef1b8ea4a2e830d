"""Scale-set descriptors (``LLFEModel(descriptor_scales=...)``, ``Features.scale_set``) and
the matcher's best-pair similarity over them (``models.match``)."""

import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from models.homography import HomographyConfig, estimate_homography
from models.keypoints import DetectorConfig, relocalise, sample_descriptors
from models.match import (
    MatchConfig,
    Matches,
    match_features,
    matched_points,
    scale_pairs,
    similarity_matrix,
)
from models.multiscale import (
    DESCRIPTOR_SCALE_PRESETS,
    parse_descriptor_scales,
    scales_label,
)
from models.registry import DEFAULT_MODEL
from models.runtime import LLFEModel, load_model
from models.types import Features, ScaleDescriptors
from tests.conftest import load_shipped

SET3 = DESCRIPTOR_SCALE_PRESETS["set3"]


@pytest.fixture(scope="module")
def model() -> LLFEModel:
    return load_shipped(descriptor_scales=SET3)


def _unit(rng: np.random.Generator, n: int, dim: int = 16) -> np.ndarray:
    d = rng.normal(size=(n, dim)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _features(desc: np.ndarray, scale_set: ScaleDescriptors | None = None) -> Features:
    n = len(desc)
    xy = np.stack([np.arange(n) * 10.0, np.zeros(n)], axis=1).astype(np.float32)
    return Features(xy, np.linspace(1, 0.5, n).astype(np.float32), desc, (10 * n, 10),
                    scale_set=scale_set)


def _texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """Smoothed noise at three octaves, uint8 (deterministic)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((height, width), np.float32)
    for sigma in (1.5, 4.0, 10.0):
        img += cv2.GaussianBlur(rng.normal(size=(height, width)).astype(np.float32), (0, 0),
                                sigma) * sigma
    img -= img.min()
    return (255 * img / img.max()).astype(np.uint8)


def test_presets_parse_and_sort() -> None:
    assert parse_descriptor_scales("set3") == SET3 == (0.71, 1.0, 1.41)
    assert parse_descriptor_scales(" Single ") == (1.0,)
    assert parse_descriptor_scales("1.41,1") == (1.0, 1.41)  # sorted increasing
    assert scales_label(SET3, DESCRIPTOR_SCALE_PRESETS) == "set3"
    assert scales_label((1.0, 2.0), DESCRIPTOR_SCALE_PRESETS) == "1,2"


@pytest.mark.parametrize("text, message", [
    ("0.71,1.41", "include 1"), ("1,1", "distinct"), ("9", "lie in"), ("wide", "comma")])
def test_bad_descriptor_scales_are_named(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_descriptor_scales(text)


def test_scale_pairs_keep_neighbouring_scales() -> None:
    pairs = scale_pairs(SET3, SET3, math.sqrt(2.0))
    assert sorted(pairs) == [(0, 0), (0, 1), (1, 0), (1, 1), (1, 2), (2, 1), (2, 2)]
    assert scale_pairs(SET3, (1.0,), math.sqrt(2.0)) == [(0, 0), (1, 0), (2, 0)]
    assert scale_pairs(SET3, SET3, 1.0) == [(0, 0), (1, 1), (2, 2)]
    with pytest.raises(ValueError, match="within a factor"):
        scale_pairs((0.5,), (2.0,), math.sqrt(2.0))


def test_matcher_finds_partners_described_only_at_another_scale() -> None:
    """The reference descriptors equal the query's descriptions at ×1.41, shuffled: plain
    matching of the ×1 blocks finds none of them, the scale set finds every one."""
    rng = np.random.default_rng(3)
    n = 40
    blocks = np.stack([_unit(rng, n) for _ in SET3])
    perm = rng.permutation(n)
    query = _features(blocks[1], ScaleDescriptors(SET3, blocks))
    reference = _features(blocks[2][perm])
    plain = match_features(_features(blocks[1]), reference)
    assert (perm[plain.index1] == plain.index0).sum() <= 2
    m = match_features(query, reference)
    assert len(m) == n and (perm[m.index1] == m.index0).all()
    np.testing.assert_allclose(m.similarity, 1.0, atol=1e-5)
    # only the same scales compared: back to the plain result
    same = match_features(query, reference, MatchConfig(max_relative_scale=1.0))
    np.testing.assert_array_equal(same.index0, plain.index0)
    np.testing.assert_array_equal(same.index1, plain.index1)
    sims = similarity_matrix(query, reference)
    assert sims.shape == (n, n) and np.allclose(sims[perm, np.arange(n)], 1.0, atol=1e-5)


def test_subset_carries_the_scale_set() -> None:
    rng = np.random.default_rng(0)
    blocks = np.stack([_unit(rng, 5) for _ in SET3])
    places = rng.uniform(0, 50, size=(3, 5, 2)).astype(np.float32)
    f = _features(blocks[1], ScaleDescriptors(SET3, blocks, places)).subset(np.array([4, 1]))
    assert f.scale_set is not None and f.scale_set.scales == SET3
    np.testing.assert_array_equal(f.scale_set.values, blocks[:, [4, 1]])
    assert f.scale_set.xy is not None
    np.testing.assert_array_equal(f.scale_set.xy, places[:, [4, 1]])


def _peak(height: int, width: int, x: float, y: float, sigma: float = 1.2) -> np.ndarray:
    """A heatmap with one Gaussian peak at pixel-corner point (x, y)."""
    cols, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.exp(-((cols - x) ** 2 + (rows - y) ** 2) / (2 * sigma ** 2)).astype(np.float32)


def test_relocalise_moves_points_to_the_nearby_peak() -> None:
    heat = _peak(40, 50, 20.3, 17.6)
    config = DetectorConfig(temperature=0.05)
    moved = relocalise(heat, np.array([[21.4, 18.2], [20.1, 16.9], [35.0, 30.0]]), 1, config)
    for got in moved[:2]:  # within 1 px of the peak's pixel: onto the peak, subpixel
        assert np.hypot(got[0] - 20.3, got[1] - 17.6) < 0.25, got
    assert np.hypot(moved[2, 0] - 20.3, moved[2, 1] - 17.6) > 10  # far away: stays local
    assert relocalise(heat, np.zeros((0, 2)), 1, config).shape == (0, 2)
    assert relocalise(heat[:5, :5], np.array([[2.0, 2.0]]), 1, config).tolist() == [[2.0, 2.0]]


def test_rotation_maps_the_relocalised_positions_back_too() -> None:
    from models.rotation import _to_original

    rng = np.random.default_rng(1)
    blocks = np.stack([_unit(rng, 3) for _ in SET3])
    places = rng.uniform(0, 30, size=(3, 3, 2)).astype(np.float32)
    f = replace(_features(blocks[1], ScaleDescriptors(SET3, blocks, places)), xy=places[1])
    shift = np.array([[0, -1, 40], [1, 0, 5], [0, 0, 1]], np.float64)  # a turn and a shift
    back = _to_original(f, shift, (50, 50))
    assert back.scale_set is not None and back.scale_set.xy is not None
    np.testing.assert_allclose(back.scale_set.xy[1], back.xy, atol=1e-4)
    inv = np.linalg.inv(shift)
    expect = places[2] @ inv[:2, :2].T + inv[:2, 2]
    np.testing.assert_allclose(back.scale_set.xy[2], expect, atol=1e-4)


def test_matched_points_take_the_finest_copies_at_the_matched_relative_scale() -> None:
    """The best pair is (query 1, reference 0.71): the positions come from the pair at the
    same relative scale on the larger copies, (query 1.41, reference 1)."""
    rng = np.random.default_rng(3)
    d = _unit(rng, 4)
    query = np.stack([_unit(rng, 4), d, _unit(rng, 4)])
    reference = np.stack([d, _unit(rng, 4), _unit(rng, 4)])
    q_xy = np.stack([np.full((4, 2), 10.0 * (k + 1), np.float32) for k in range(3)])
    r_xy = np.stack([np.full((4, 2), 100.0 * (k + 1), np.float32) for k in range(3)])
    fq = _features(query[1], ScaleDescriptors(SET3, query, q_xy))
    fr = _features(reference[1], ScaleDescriptors(SET3, reference, r_xy))
    m = match_features(fq, fr)
    np.testing.assert_array_equal(m.index0, m.index1)
    p0, p1 = matched_points(fq, fr, m)
    np.testing.assert_array_equal(p0, np.full((4, 2), 30.0))  # query at 1.41
    np.testing.assert_array_equal(p1, np.full((4, 2), 200.0))  # reference at 1
    # no positions in the sets (an older cache), or no sets: the keypoints themselves
    old = _features(reference[1], ScaleDescriptors(SET3, reference))
    np.testing.assert_array_equal(matched_points(fq, old, m)[1], old.xy[m.index1])
    plain = Matches(np.array([2, 0]), np.array([1, 3]), np.ones(2, np.float32))
    a, b = _features(query[1]), _features(reference[1])
    np.testing.assert_array_equal(matched_points(a, b, plain)[0], a.xy[[2, 0]])
    # at relative scale 1 the keypoints keep their own positions (scale-1 blocks)
    same = matched_points(fq, fr, plain, MatchConfig(max_relative_scale=1.0))
    np.testing.assert_array_equal(same[0], np.full((2, 2), 20.0))
    np.testing.assert_array_equal(same[1], np.full((2, 2), 200.0))
    # and the other way round: the best pair (query 0.71, reference 1) → (1, 1.41)
    flipped = matched_points(fr, fq, Matches(m.index1, m.index0, m.similarity))
    np.testing.assert_array_equal(flipped[0], np.full((4, 2), 200.0))
    np.testing.assert_array_equal(flipped[1], np.full((4, 2), 30.0))


def test_extraction_describes_each_keypoint_at_every_scale(model: LLFEModel) -> None:
    img = _texture(200, 260)
    f = model.extract(img, max_keypoints=300)
    assert f.scale_set is not None and f.scale_set.scales == SET3
    values = f.scale_set.values
    assert values.shape == (3, len(f), model.descriptor_dim) and len(f) > 50
    np.testing.assert_array_equal(values[1], f.descriptors)  # the block at 1 is the plain one
    places = f.scale_set.xy
    assert places is not None and places.shape == (3, len(f), 2)
    np.testing.assert_array_equal(places[1], f.xy)
    for k, s in enumerate(SET3):  # each copy moves a keypoint by at most its window, in copy px
        step = np.abs(places[k] - f.xy).max(axis=1) * s
        assert step.max() <= 1 + 2 + 1.01, (s, step.max())
    assert np.abs(places[2] - f.xy).max(axis=1).mean() > 0.05  # they do move
    np.testing.assert_allclose(np.linalg.norm(values, axis=2), 1.0, atol=1e-4)
    assert not np.allclose(values[0], values[2], atol=0.05)  # the copies describe differently
    plain = model.extract(img, max_keypoints=300, descriptor_scales=(1.0,))
    assert plain.scale_set is None
    np.testing.assert_array_equal(plain.xy, f.xy)  # same keypoints, only extra descriptions
    assert model.preprocessing["descriptor_scales"] == [0.71, 1.0, 1.41]
    assert "descriptor_scales" not in load_shipped().preprocessing  # old cache keys stay


def test_windowed_description_equals_one_pass(model: LLFEModel) -> None:
    """A copy larger than one window is described window by window; the cores see their full
    context, so the descriptors equal those of one pass over the whole copy."""
    img = _texture(240, 700, seed=5)  # ×1.41 → 987 px wide: windowed
    f = model.extract(img, max_keypoints=400)
    assert f.scale_set is not None
    from models.multiscale import resize_input
    from models.preprocess import normalize

    copy = resize_input(normalize(img), None, 1.41)[0]
    copy = np.pad(copy, ((0, copy.shape[0] % 2), (0, copy.shape[1] % 2)), mode="edge")
    desc = model.dense(copy)[0]
    factor = np.array([round(700 * 1.41) / 700, round(240 * 1.41) / 240], np.float32)
    whole = sample_descriptors(desc, f.xy * factor,
                               (desc.shape[2] / copy.shape[1], desc.shape[1] / copy.shape[0]))
    assert np.abs(whole - f.scale_set.values[2]).max() < 1e-3


def test_empty_image_gives_an_empty_scale_set(model: LLFEModel) -> None:
    f = model.extract(np.zeros((64, 64), np.uint8), valid=np.zeros((64, 64), bool))
    assert len(f) == 0
    assert f.scale_set is not None and f.scale_set.values.shape == (3, 0, model.descriptor_dim)


def test_scale_sets_do_not_combine_with_multiscale_extraction() -> None:
    with pytest.raises(ValueError, match="include 1"):
        load_model(DEFAULT_MODEL, descriptor_scales=(0.71, 1.41))
    with pytest.raises(ValueError, match="do not combine"):
        load_model(DEFAULT_MODEL, scales=(1.41, 1.0), descriptor_scales=SET3)
    plain = load_shipped()
    with pytest.raises(ValueError, match="do not combine"):
        plain.extract(_texture(64, 64), scales=(1.41, 1.0), descriptor_scales=SET3)


def _zoomed_real_pair(shared_data: Path, angle_deg: float, zoom: float,
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A real 256² aerial crop (grey), the same zoomed and turned about its centre, and the
    homography crop → frame (pixel-corner convention)."""
    import rasterio

    with rasterio.open(shared_data / "geotiff" / "rasterio" / "cogeo.tif") as src:
        rgb = np.transpose(src.read([1, 2, 3], window=((300, 556), (300, 556))), (1, 2, 0))
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    a, c = np.radians(angle_deg), 128.0
    H = np.array([[zoom * np.cos(a), -zoom * np.sin(a), 0],
                  [zoom * np.sin(a), zoom * np.cos(a), 0], [0, 0, 1]])
    H[:2, 2] = np.array([c, c]) - H[:2, :2] @ np.array([c, c])
    frame = cv2.warpPerspective(grey, H, (256, 256))
    t = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    return grey, frame, t @ H @ np.linalg.inv(t)


def test_scale_sets_match_a_strongly_zoomed_real_image(model: LLFEModel,
                                                       shared_data: Path) -> None:
    """A real aerial crop against itself zoomed 1.9× and turned 20°: one scale finds about
    no inliers; scale sets on both sides verify the homography within 3 px."""
    grey, frame, H = _zoomed_real_pair(shared_data, 20, 1.9)
    inliers = {}
    for scales in ((1.0,), SET3):
        f_ref = model.extract(grey, max_keypoints=1024, descriptor_scales=scales)
        f_frame = model.extract(frame, max_keypoints=1024, descriptor_scales=scales)
        m = match_features(f_ref, f_frame)
        res = estimate_homography(f_ref.xy[m.index0], f_frame.xy[m.index1], HomographyConfig())
        inliers[scales] = res.n_inliers
    assert inliers[SET3] > inliers[(1.0,)] + 15, inliers
    assert res.matrix is not None, res.reason
    inner = np.array([[96, 96], [160, 96], [160, 160], [96, 160]], np.float64)[None]
    err = np.linalg.norm(cv2.perspectiveTransform(inner, res.matrix)[0]
                         - cv2.perspectiveTransform(inner, H)[0], axis=1)
    assert err.max() < 3.0, err


@pytest.mark.parametrize("angle_deg, zoom", [(20, 1.9), (35, 1.6), (0, 1.7)])
def test_relocalised_positions_place_zoomed_matches_better(model: LLFEModel, shared_data: Path,
                                                           angle_deg: float, zoom: float) -> None:
    """A real aerial crop against itself zoomed and turned: the same matches placed by the
    copies at their relative scale (``matched_points``) sit about twice as close to the truth
    as the single-pass keypoints (measured: inlier rms 1.59 → 0.98 px at 1.9×)."""
    grey, frame, H = _zoomed_real_pair(shared_data, angle_deg, zoom)
    f_ref = model.extract(grey, max_keypoints=1024)
    f_frame = model.extract(frame, max_keypoints=1024)
    m = match_features(f_ref, f_frame)
    stats = {}
    for name, (p0, p1) in (("keypoints", (f_ref.xy[m.index0].astype(np.float64),
                                          f_frame.xy[m.index1].astype(np.float64))),
                           ("relocalised", matched_points(f_ref, f_frame, m))):
        res = estimate_homography(p0, p1, HomographyConfig())
        assert res.ok, (name, res.reason)
        err = np.linalg.norm(cv2.perspectiveTransform(p0[None], H)[0] - p1, axis=1)
        stats[name] = (float(np.sqrt((err[res.inliers] ** 2).mean())), float((err <= 1).mean()))
    assert stats["relocalised"][0] < 0.75 * stats["keypoints"][0], stats
    assert stats["relocalised"][1] > stats["keypoints"][1] + 0.15, stats


def test_benchmark_methods_carry_their_descriptor_scales(model: LLFEModel) -> None:
    from lab.bench.catalogue import build_methods
    from lab.bench.methods import OpenCVMethod

    methods, _ = build_methods([DEFAULT_MODEL, "sift"], descriptor_scales=SET3)
    names = {m.name: m for m in methods}
    assert set(names) == {f"{DEFAULT_MODEL}+desc-set3", "sift"}
    assert names[f"{DEFAULT_MODEL}+desc-set3"].model.descriptor_scales == SET3  # type: ignore[attr-defined]
    # frames described once, references at the whole set
    methods, _ = build_methods([DEFAULT_MODEL], descriptor_scales=SET3,
                               frame_descriptor_scales=(1.0,))
    (once,) = methods
    assert once.name == f"{DEFAULT_MODEL}+desc-set3+frame-single"
    from lab.bench.methods import extract_frame

    img = _texture(96, 96)
    assert once.extract(img, None, 64).scale_set is not None
    assert extract_frame(once, img, None, 64).scale_set is None
    assert extract_frame(OpenCVMethod("sift"), img, None, 64).scale_set is None
    assert once.extract_dense(img, None, 64).dense is not None  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="not a subset"):
        build_methods([DEFAULT_MODEL], descriptor_scales=(0.71, 1.0),
                      frame_descriptor_scales=(1.0, 1.41))


def test_bench_custom_runs_scale_sets_and_rejects_bad_ones(tmp_path: Path, capsys,
                                                           model: LLFEModel) -> None:
    import json

    from lab.cli import main
    from tests.test_bench_helpers import write_pairs

    folder = write_pairs(tmp_path / "pairs", n_scenes=1)
    out = tmp_path / "out"
    assert main(["bench", "custom", "--pairs", str(folder), "--methods", DEFAULT_MODEL,
                 "--descriptor-scales", "set3", "--keypoints", "256", "--viewpoints", "0",
                 "--out", str(out), "--no-progress"]) == 0
    doc = json.loads((out / "matching.json").read_text())
    assert {r["method"] for r in doc["records"]} == {f"{DEFAULT_MODEL}+desc-set3"}
    capsys.readouterr()
    assert main(["bench", "custom", "--pairs", str(folder), "--methods", DEFAULT_MODEL,
                 "--descriptor-scales", "set3", "--frame-descriptor-scales", "1,1.41",
                 "--keypoints", "256", "--viewpoints", "0", "--out", str(out),
                 "--no-progress"]) == 0
    doc = json.loads((out / "matching.json").read_text())
    assert {r["method"] for r in doc["records"]} == {f"{DEFAULT_MODEL}+desc-set3+frame-1,1.41"}
    assert main(["bench", "custom", "--pairs", str(folder), "--methods", DEFAULT_MODEL,
                 "--descriptor-scales", "set2", "--frame-descriptor-scales", "set3",
                 "--out", str(out), "--no-progress"]) == 2
    assert "not a subset" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["bench", "custom", "--pairs", str(folder), "--descriptor-scales", "0.71,1.41"])
    assert exc.value.code == 2 and "include 1" in capsys.readouterr().err
