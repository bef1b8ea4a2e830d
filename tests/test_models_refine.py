"""Warp-and-rematch refinement: canvas geometry, and a second pass that fixes what the
first pass of a non-covariant detector gets wrong under tilt."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lab.bench.synthetic import texture
from models.homography import HomographyResult, estimate_homography
from models.match import match_features
from models.refine import (
    RefineConfig,
    Refinement,
    footprint_box,
    refine_homography,
    warp_to_reference,
)
from models.runtime import load_model
from models.types import Features

SIZE = 320
# reference px → frame px: a tilt plus a zoom
MILD = np.array([[1.35, 0.25, -60.0], [-0.1, 1.05, -20.0], [9e-4, 4e-4, 1.0]])


def corner_error(matrix: np.ndarray, truth: np.ndarray, size: int) -> float:
    c = np.array([[[0, 0], [size, 0], [size, size], [0, size]]], np.float64)
    return float(np.linalg.norm(cv2.perspectiveTransform(c, matrix)
                                - cv2.perspectiveTransform(c, truth), axis=2).mean())


def corner_h(h_index: np.ndarray) -> np.ndarray:
    """A map in OpenCV pixel-centre indices → the same map in corner-origin coordinates."""
    t = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    return t @ h_index @ np.linalg.inv(t)


def make_scene(warp: np.ndarray) -> dict[str, object]:
    model = load_model("llfe-fast")
    ref = texture(SIZE, SIZE, bands=1, seed=11)[0].astype(np.float32) / 255.0
    frame = cv2.warpPerspective(ref, warp, (SIZE, SIZE), flags=cv2.INTER_LINEAR)
    truth = corner_h(np.linalg.inv(warp))  # frame px → reference px

    def extract(image: np.ndarray, valid: np.ndarray | None) -> Features:
        return model.extract(image, valid=valid, max_keypoints=1024)

    reference = extract(ref, None)
    f = extract(frame, None)
    m = match_features(f, reference)
    first = estimate_homography(f.xy[m.index0], reference.xy[m.index1])
    return {"extract": extract, "frame": frame, "reference": reference, "first": first,
            "truth": truth}


@pytest.fixture(scope="module")
def scene() -> dict[str, object]:
    return make_scene(MILD)


def test_warp_to_reference_puts_a_pixel_where_the_matrix_says() -> None:
    img = np.zeros((60, 80), np.float32)
    img[30:34, 50:54] = 1.0  # block centre (52, 32)
    matrix = np.array([[0.8, -0.3, 100.0], [0.25, 0.9, 40.0], [2e-4, 1e-4, 1.0]])
    box = footprint_box(matrix, (80, 60), margin_px=4)
    assert box is not None
    warped = warp_to_reference(img, matrix, box)
    assert warped.origin == box[:2]
    assert warped.image.shape == (box[3] - box[1], box[2] - box[0])
    x, y, w = warped.to_canvas @ np.array([52.0, 32.0, 1.0])
    rows, cols = np.nonzero(warped.image > 0.5 * warped.image.max())
    assert abs(cols.mean() + 0.5 - x / w) < 1.0 and abs(rows.mean() + 0.5 - y / w) < 1.0
    # the valid mask is the warped outline: the image area times the local scale, roughly
    assert 0.6 * 80 * 60 * 0.8 < warped.valid.sum() < 1.4 * 80 * 60 * 0.8
    # every image corner lands inside the box, at least the margin from its edge
    corners = np.array([[[0, 0], [80, 0], [80, 60], [0, 60]]], np.float64)
    on = cv2.perspectiveTransform(corners, warped.to_canvas)[0]
    assert on.min() >= 3.9 and (on[:, 0] <= warped.image.shape[1] - 3.9).all()


def test_footprint_beyond_the_horizon_has_no_box() -> None:
    assert footprint_box(np.array([[1.0, 0, 0], [0, 1, 0], [-0.02, 0, 1]]), (100, 100), 0) is None


def refine(scene: dict[str, object], first: HomographyResult,
           config: RefineConfig | None = None) -> Refinement:
    return refine_homography(scene["extract"], scene["frame"],  # type: ignore[arg-type]
                             scene["reference"], first, config=config)  # type: ignore[arg-type]


def test_refinement_keeps_a_good_first_pass_good(scene: dict[str, object]) -> None:
    first = scene["first"]
    assert isinstance(first, HomographyResult) and first.matrix is not None
    truth = np.asarray(scene["truth"])
    out = refine(scene, first)
    assert out.accepted, out.reason
    assert out.homography.matrix is not None
    assert corner_error(out.homography.matrix, truth, SIZE) < 1.5
    assert 1 <= out.passes <= RefineConfig().passes
    assert out.homography.n_inliers >= RefineConfig().min_gain * first.n_inliers
    # the second-pass points are correspondences in original frame px
    inl = out.homography.inliers
    proj = cv2.perspectiveTransform(out.points0[inl][None], truth)[0]
    assert np.median(np.linalg.norm(proj - out.points1[inl], axis=1)) < 1.0


def test_refinement_fixes_a_first_pass_the_stretch_spoilt(scene: dict[str, object]) -> None:
    """Under stretch the first pass can be a few px off; refinement starting from such an
    estimate (the truth with its corners moved by ~6 px) gets it right."""
    truth = np.asarray(scene["truth"])
    c = np.array([[0, 0], [SIZE, 0], [SIZE, SIZE], [0, SIZE]], np.float64)
    moved = cv2.perspectiveTransform(c[None], truth)[0] + np.array(
        [[5.0, -4.0], [-6.0, 3.0], [4.0, 6.0], [-3.0, -5.0]])
    spoilt = cv2.getPerspectiveTransform(c.astype(np.float32), moved.astype(np.float32))
    before = corner_error(spoilt, truth, SIZE)
    out = refine(scene, HomographyResult(spoilt, np.ones(60, bool)))
    assert out.accepted, out.reason
    assert out.homography.matrix is not None
    after = corner_error(out.homography.matrix, truth, SIZE)
    assert before > 4.0 and after < 0.3 * before and after < 1.5, (before, after)


def test_refinement_of_a_wrong_first_homography_is_refused(scene: dict[str, object]) -> None:
    first = scene["first"]
    assert isinstance(first, HomographyResult) and first.matrix is not None
    # a first homography turned a quarter turn about the reference centre: the warped frame
    # is the reference turned 90°, which the model cannot match
    c = SIZE / 2
    turn = np.array([[0, -1, 2 * c], [1, 0, 0], [0, 0, 1.0]])  # 90° about (c, c)
    wrong = HomographyResult(turn @ first.matrix, first.inliers)
    out = refine(scene, wrong)
    assert not out.accepted and out.reason
    # a shifted first homography is *repaired*: the warp only has to be right up to what the
    # model matches (here a translation), and the box still holds the true footprint
    shifted = HomographyResult(np.array([[1, 0, 12.0], [0, 1, -9.0], [0, 0, 1]]) @ first.matrix,
                               first.inliers)
    repaired = refine(scene, shifted)
    assert repaired.accepted and repaired.homography.matrix is not None
    assert corner_error(repaired.homography.matrix, np.asarray(scene["truth"]), SIZE) < 1.5
    none = refine(scene, HomographyResult(None, np.zeros(0, bool), "x"))
    assert not none.accepted and "no first homography" in none.reason
    small = refine(scene, first, RefineConfig(max_canvas_px=64))
    assert not small.accepted and "larger than 64" in small.reason


def test_distortion_measures_stretch_and_rotation_from_a_translation() -> None:
    from models.refine import distortion

    assert distortion(np.array([[1, 0, 40.0], [0, 1, -7.0], [0, 0, 1]]), (640, 512)) == 0.0
    assert distortion(np.diag([1.03, 0.98, 1.0]), (640, 512)) == pytest.approx(0.03)
    a = np.radians(4.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    assert distortion(rot, (640, 512)) == pytest.approx(a)
    assert distortion(np.linalg.inv(MILD), (SIZE, SIZE)) > 0.2  # the tilt of the scene
    horizon = np.array([[1, 0, 0], [0, 1, 0], [-0.01, 0, 1.0]])
    assert distortion(horizon, (640, 512)) == np.inf


def test_a_first_pass_near_a_translation_is_kept_without_a_pass() -> None:
    """Both sides already share one geometry: no extraction is spent, the estimate stays."""
    calls: list[int] = []

    def extract(image: np.ndarray, valid: np.ndarray | None) -> Features:
        calls.append(1)
        raise AssertionError("no pass expected")

    near = np.array([[1.01, 0.0, 12.0], [0.0, 0.995, -3.0], [0, 0, 1.0]])
    first = HomographyResult(near, np.ones(40, bool))
    out = refine_homography(extract, np.zeros((64, 64), np.float32),
                            Features.empty(8, (64, 64)), first)
    assert not out.accepted and out.passes == 0 and out.homography is first and not calls
    assert "not needed" in out.reason
    forced = refine_homography(lambda i, v: Features.empty(8, (64, 64)),
                               np.zeros((64, 64), np.float32), Features.empty(8, (64, 64)),
                               first, config=RefineConfig(min_distortion=0.0))
    assert "no keypoints" in forced.reason  # the pass ran
