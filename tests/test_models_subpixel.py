"""Descriptor-correlation subpixel refinement: exact interpolated similarities, recovery of
known subpixel shifts, the dense map the runtime keeps, and its effect inside refinement."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from models.keypoints import sample_descriptors
from models.refine import RefineConfig, refine_homography
from models.runtime import WINDOW_PX, load_model
from models.subpixel import SubpixelConfig, correlation, refine_points, window_offsets
from models.types import DenseDescriptors, Features
from tests.test_models_refine import MILD, SIZE, corner_error, make_scene


def smooth_map(dim: int, height: int, width: int, sigma: float, seed: int) -> np.ndarray:
    """A (D, h, w) unit-norm descriptor field, smooth at ``sigma`` map px."""
    rng = np.random.default_rng(seed)
    raw = rng.normal(size=(dim, height, width)).astype(np.float32)
    field = np.stack([cv2.GaussianBlur(band, (0, 0), sigma) for band in raw])
    return field / np.linalg.norm(field, axis=0, keepdims=True)


@pytest.mark.parametrize("stride", [1, 2])
def test_correlation_equals_direct_bilinear_sampling(stride: int) -> None:
    values = smooth_map(32, 40, 50, 1.0, seed=stride)
    dense = DenseDescriptors(values, (50 * stride, 40 * stride))
    rng = np.random.default_rng(5)
    points = rng.uniform([0, 0], [50 * stride, 40 * stride], (64, 2))
    targets = values[:, 7, 9][None].repeat(64, axis=0)
    offsets = window_offsets(2.0, 0.5)
    sims = correlation(dense, points, targets, offsets)
    for k, off in enumerate(offsets):
        direct = sample_descriptors(values, (points + off).astype(np.float32),
                                    dense.scale) @ targets[0]
        np.testing.assert_allclose(sims[:, k], direct, atol=1e-5)


def test_window_offsets_grid() -> None:
    offsets = window_offsets(2.0, 0.25)
    assert offsets.shape == (17 * 17, 2)
    assert offsets.min() == -2.0 and offsets.max() == 2.0
    assert np.any(np.all(offsets == 0.0, axis=1))


@pytest.mark.parametrize("stride", [1, 2])
def test_refine_points_recovers_a_known_subpixel_shift(stride: int) -> None:
    values = smooth_map(64, 60, 60, 1.5 / stride, seed=3)
    dense = DenseDescriptors(values, (60 * stride, 60 * stride))
    rng = np.random.default_rng(9)
    truth = rng.uniform(10, 60 * stride - 10, (200, 2))
    targets = sample_descriptors(values, truth.astype(np.float32), dense.scale)
    start = truth + rng.uniform(-1.2, 1.2, truth.shape)
    out = refine_points(dense, start, targets, SubpixelConfig(chunk=64))
    before = np.linalg.norm(start - truth, axis=1)
    after = np.linalg.norm(out - truth, axis=1)
    assert np.median(before) > 0.6
    assert np.median(after) < 0.1 and np.percentile(after, 90) < 0.25, np.median(after)


def test_refine_points_of_nothing_is_nothing() -> None:
    dense = DenseDescriptors(smooth_map(8, 10, 10, 1.0, seed=0), (20, 20))
    out = refine_points(dense, np.zeros((0, 2)), np.zeros((0, 8), np.float32))
    assert out.shape == (0, 2)


@pytest.fixture(scope="module")
def model():  # type: ignore[no-untyped-def]
    return load_model("llfe-fast")


def test_runtime_keeps_the_dense_map_only_when_asked(model) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(1)
    image = cv2.GaussianBlur(rng.uniform(0, 255, (201, 257)).astype(np.float32), (0, 0), 2)
    assert model.extract(image).dense is None
    feats = model.extract_dense(image, max_keypoints=256)
    assert feats.dense is not None
    assert feats.dense.values.dtype == np.float32
    assert feats.dense.values.shape[0] == model.descriptor_dim
    # the sparse descriptors are samples of the kept map (a smaller max_keypoints is a prefix)
    again = sample_descriptors(feats.dense.values.astype(np.float32), feats.xy,
                               feats.dense.scale)
    assert np.median(np.sum(again * feats.descriptors, axis=1)) > 0.999
    assert feats.subset(np.arange(5)).dense is feats.dense


def test_windowed_extraction_stitches_the_dense_map(model) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(2)
    side = WINDOW_PX + 200
    image = cv2.GaussianBlur(rng.uniform(0, 255, (side, side + 31)).astype(np.float32),
                             (0, 0), 2)
    windowed = model.extract_dense(image, max_keypoints=512)
    assert windowed.dense is not None
    ys, xs = np.meshgrid(np.linspace(20, side - 20, 9), np.linspace(20, side + 10, 9))
    pts = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)
    whole = model.dense(np.pad(_normalized(image), ((0, 0), (0, 1)), mode="edge"))[0]
    a = sample_descriptors(windowed.dense.values.astype(np.float32), pts, windowed.dense.scale)
    b = sample_descriptors(whole, pts, (whole.shape[2] / (side + 32), whole.shape[1] / side))
    assert np.min(np.sum(a * b, axis=1)) > 0.99


def _normalized(image: np.ndarray) -> np.ndarray:
    from models.preprocess import normalize

    return normalize(image)


def test_subpixel_step_sharpens_the_refinement_of_a_tilted_view() -> None:
    scene = make_scene(MILD)
    model = load_model("llfe-fast")

    def dense_extract(image: np.ndarray, valid: np.ndarray | None) -> Features:
        return model.extract_dense(image, valid=valid, max_keypoints=1024)

    first = scene["first"]
    truth = np.asarray(scene["truth"])
    errors = {}
    for name, extract in (("plain", scene["extract"]), ("subpixel", dense_extract)):
        out = refine_homography(extract, scene["frame"], scene["reference"],  # type: ignore[arg-type]
                                first, config=RefineConfig(passes=1))  # type: ignore[arg-type]
        assert out.accepted and out.homography.matrix is not None, out.reason
        assert out.subpixel == (name == "subpixel")
        inl = out.homography.inliers
        proj = cv2.perspectiveTransform(out.points0[inl][None], truth)[0]
        errors[name] = float(np.median(np.linalg.norm(proj - out.points1[inl], axis=1)))
        errors[name + " corner"] = corner_error(out.homography.matrix, truth, SIZE)
    assert errors["subpixel"] < 0.8 * errors["plain"], errors
    assert errors["subpixel corner"] < 1.0, errors
    # subpixel=None turns the step off even when the extractor keeps its dense map
    off = refine_homography(dense_extract, scene["frame"], scene["reference"],  # type: ignore[arg-type]
                            first, config=RefineConfig(passes=1, subpixel=None))  # type: ignore[arg-type]
    plain = refine_homography(scene["extract"], scene["frame"], scene["reference"],  # type: ignore[arg-type]
                              first, config=RefineConfig(passes=1))  # type: ignore[arg-type]
    np.testing.assert_array_equal(off.points0, plain.points0)
    assert not off.subpixel
