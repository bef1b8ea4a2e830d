"""Rotation and scale hypotheses: the canvas geometry."""

from __future__ import annotations

import numpy as np
import pytest

from models.rotation import (
    ROTATIONS_45,
    SCALES_SQRT2,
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
