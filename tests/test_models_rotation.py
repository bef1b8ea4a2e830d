"""Rotation and scale hypotheses: the canvas geometry; rectification of oblique frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models.rotation import (
    ROTATIONS_45,
    SCALES_SQRT2,
    camera_tilt,
    off_nadir_deg,
    rectify_image,
    rotate_image,
    rotation_hypotheses,
    scale_hypotheses,
)


def test_hypotheses_put_the_90_degree_multiples_first() -> None:
    assert ROTATIONS_45 == (0.0, 90.0, 180.0, 270.0, 45.0, 135.0, 225.0, 315.0)
    assert rotation_hypotheses(90) == (0.0, 90.0, 180.0, 270.0)
    assert len(rotation_hypotheses(30)) == 12
    with pytest.raises(ValueError, match="does not divide"):
        rotation_hypotheses(50)


@pytest.mark.parametrize("angle", [30.0, 90.0, 135.0, 200.0])
def test_rotate_image_moves_a_pixel_where_the_matrix_says(angle: float) -> None:
    img = np.zeros((60, 90), np.float32)
    img[20, 70] = 1.0  # pixel centre (70.5, 20.5)
    turned = rotate_image(img, angle)
    assert turned.valid is not None and turned.rotation_deg == angle
    x, y, w = turned.from_original @ np.array([70.5, 20.5, 1.0])
    row, col = np.unravel_index(np.argmax(turned.image), turned.image.shape)
    assert abs(col + 0.5 - x / w) <= 1.0 and abs(row + 0.5 - y / w) <= 1.0
    # the canvas holds every original pixel: the valid area is the original area
    assert turned.valid.sum() == pytest.approx(60 * 90, rel=0.03)
    # clockwise on screen (y down): the right-pointing x axis turns towards +y
    dx, dy = (turned.from_original[:2, :2] @ np.array([1.0, 0.0]))
    assert np.degrees(np.arctan2(dy, dx)) % 360 == pytest.approx(angle, abs=1e-6)


def test_rotate_image_by_zero_resamples_nothing() -> None:
    img = np.arange(64 * 64, dtype=np.float32).reshape(64, 64)
    turned = rotate_image(img, 360.0)
    assert turned.image is img and turned.valid is None
    assert np.array_equal(turned.from_original, np.eye(3))


def test_scale_hypotheses_start_at_one_and_alternate_outwards() -> None:
    r2 = 2 ** 0.5
    assert scale_hypotheses(2.0) == pytest.approx((1.0, 1 / r2, r2, 0.5, 2.0))
    assert scale_hypotheses(2 ** 0.5) == SCALES_SQRT2 == pytest.approx((1.0, 1 / r2, r2))
    assert scale_hypotheses(1.0) == (1.0,)
    with pytest.raises(ValueError):
        scale_hypotheses(2.0, step=1.0)


@pytest.mark.parametrize(("angle", "scale"), [(0.0, 0.5), (0.0, 1.7), (135.0, 0.7)])
def test_rotate_image_with_scale_maps_a_pixel_where_the_matrix_says(angle: float,
                                                                   scale: float) -> None:
    img = np.zeros((80, 100), np.float32)
    img[20:24, 70:74] = 1.0  # a 4-px block, centre (72, 22)
    turned = rotate_image(img, angle, scale)
    assert turned.scale == scale
    x, y, w = turned.from_original @ np.array([72.0, 22.0, 1.0])
    rows, cols = np.nonzero(turned.image > 0.5 * turned.image.max())
    assert abs(cols.mean() + 0.5 - x / w) <= 1.0 and abs(rows.mean() + 0.5 - y / w) <= 1.0
    assert abs(np.linalg.det(turned.from_original[:2, :2]) - scale ** 2) < 0.02 * scale ** 2
    if angle == 0.0:
        assert turned.valid is None
        assert turned.image.shape == (round(80 * scale), round(100 * scale))


def test_rotate_image_rejects_a_non_positive_scale() -> None:
    with pytest.raises(ValueError, match="scale"):
        rotate_image(np.zeros((8, 8), np.float32), 0.0, 0.0)


def _ground_view(pitch_deg: float, roll_deg: float, size: tuple[int, int], hfov_deg: float,
                 points: np.ndarray, height_m: float) -> np.ndarray:
    """Pixels of ground points (X right, Y toward the nadir camera's bottom edge, metres) in a
    camera ``height_m`` above them, tilted as ``camera_tilt`` says (pinhole, own projection)."""
    w, h = size
    f = 0.5 * w / math.tan(math.radians(hfov_deg) / 2)
    rays = np.c_[points, np.full(len(points), height_m)] @ camera_tilt(pitch_deg, roll_deg).T
    return np.c_[w / 2 + f * rays[:, 0] / rays[:, 2], h / 2 + f * rays[:, 1] / rays[:, 2]]


def test_camera_tilt_convention() -> None:
    """A camera pitched toward its top edge sees the ground below it under the frame's centre;
    one rolled toward its right edge sees it left of the centre."""
    below = camera_tilt(20.0, 0.0) @ np.array([0.0, 0.0, 1.0])
    assert below[1] == pytest.approx(math.sin(math.radians(20.0))) and abs(below[0]) < 1e-12
    left = camera_tilt(0.0, 20.0) @ np.array([0.0, 0.0, 1.0])
    assert left[0] == pytest.approx(-math.sin(math.radians(20.0))) and abs(left[1]) < 1e-12
    assert off_nadir_deg(20.0, 0.0) == pytest.approx(20.0)


@pytest.mark.parametrize(("pitch", "roll"), [(20.0, 0.0), (-12.0, 15.0), (0.0, -25.0)])
def test_rectify_image_gives_the_nadir_view(pitch: float, roll: float) -> None:
    """Ground points seen by an oblique camera, through ``rectify_image``'s homography, lie
    as a nadir camera sees them: one scale (f / height) everywhere, no rotation."""
    size, hfov, height = (320, 256), 50.0, 100.0
    rng = np.random.default_rng(3)
    ground = rng.uniform(-30, 30, (40, 2))
    raw = _ground_view(pitch, roll, size, hfov, ground, height)
    out = rectify_image(np.zeros(size[::-1], np.uint8), hfov, pitch, roll)
    got = np.c_[raw, np.ones(len(raw))] @ out.from_original.T
    got = got[:, :2] / got[:, 2:]
    f = 0.5 * size[0] / math.tan(math.radians(hfov) / 2)
    moved = got - got[0]
    assert moved == pytest.approx((ground - ground[0]) * f / height, abs=1e-6)
    assert out.valid is not None and out.valid.shape == out.image.shape[:2]
    seen = (raw[:, 0] > 2) & (raw[:, 0] < size[0] - 2) & (raw[:, 1] > 2) & \
        (raw[:, 1] < size[1] - 2)
    assert seen.sum() >= 10
    inside = got[seen].astype(int)
    assert out.valid[inside[:, 1], inside[:, 0]].all()


def test_rectify_image_refuses_views_near_the_horizon() -> None:
    with pytest.raises(ValueError, match="off nadir"):
        rectify_image(np.zeros((64, 64), np.uint8), 50.0, 40.0, 30.0)
