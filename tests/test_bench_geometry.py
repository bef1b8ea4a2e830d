"""Geometry of the benchmark: conventions, tilts, footprints and IoU."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from lab.bench import geometry as geo


def square(x: float, y: float, s: float) -> geo.Polygon:
    return np.array([[x, y], [x + s, y], [x + s, y + s], [x, y + s]], float)


def test_iou_of_known_polygons() -> None:
    assert geo.iou(square(0, 0, 10), square(0, 0, 10)) == pytest.approx(1.0)
    assert geo.iou(square(0, 0, 10), square(5, 0, 10)) == pytest.approx(50 / 150)
    assert geo.iou(square(0, 0, 10), square(20, 20, 5)) == 0.0
    assert geo.iou(square(0, 0, 10), square(2, 2, 5)) == pytest.approx(25 / 100)
    # vertex order does not matter
    assert geo.iou(square(0, 0, 10)[::-1], square(5, 0, 10)) == pytest.approx(1 / 3)
    assert geo.iou(None, square(0, 0, 1)) == 0.0


def test_convention_conversion_matches_opencv_warp() -> None:
    """A corner-convention scale by 2 about the origin: pixel (i, j) of the source covers
    [i, i+1) and lands on [2i, 2i+2) — with cv2 via to_index this must hold exactly."""
    src = np.zeros((8, 8), np.float32)
    src[3, 5] = 1.0
    h = np.diag([2.0, 2.0, 1.0])
    dst = geo.warp(src, h, (16, 16), nearest=True)
    rows, cols = np.nonzero(dst)
    assert set(rows) == {6, 7} and set(cols) == {10, 11}
    np.testing.assert_allclose(geo.to_corner(geo.to_index(h)), h, atol=1e-12)
    # a pure translation is the same in both conventions
    t = geo.translation(3, -2)
    np.testing.assert_allclose(geo.to_index(t), t, atol=1e-12)


def test_zero_tilt_is_identity_and_tilts_preserve_area_and_stay_in_front() -> None:
    t, size = geo.tilt_homography(256, 200, geo.Tilt(0.0, 33.0))
    np.testing.assert_allclose(t, np.eye(3))
    assert size == (256, 200)
    for angle in (30.0, 45.0):
        for axis in (0.0, 45.0, 100.0, 270.0):
            t, (w, h) = geo.tilt_homography(256, 200, geo.Tilt(angle, axis))
            quad = geo.project_polygon(t, geo.rectangle(256, 200))
            assert quad is not None
            assert geo.polygon_area(quad) == pytest.approx(256 * 200, rel=1e-6)
            assert quad.min() >= -1e-6
            assert np.all(quad.max(axis=0) <= np.array([w, h]) + 1e-6)
            assert cv2.isContourConvex(quad.astype(np.float32).reshape(-1, 1, 2))


def test_tilt_angle_is_the_camera_rotation() -> None:
    """The tilt is K·R·K⁻¹: its rotation part recovered from the homography is the angle."""
    w, h = 300, 300
    tilt = geo.Tilt(30.0, 0.0, fov_deg=60.0)
    t, _ = geo.tilt_homography(w, h, tilt)
    f = 0.5 * math.hypot(w, h) / math.tan(math.radians(30.0))
    # the horizon: the line of frame points that map to infinity (w' = 0) lies f/tan(30°)
    # from the principal point along the tilt direction (perpendicular to the x-axis here)
    row3 = t[2]
    # for x at the centre column, solve row3 · (cx, y, 1) = 0
    y_inf = -(row3[0] * w / 2 + row3[2]) / row3[1]
    assert abs(abs(y_inf - h / 2) - f / math.tan(math.radians(30.0))) < 1e-6 * f


def test_projection_behind_the_camera_is_none() -> None:
    """A polygon that straddles the horizon (w changes sign) has no bounded image; one wholly
    on either side does (H and −H are the same homography)."""
    h = np.array([[1.0, 0, 0], [0, 1, 0], [0.02, 0, 1]])  # w = 1 + 0.02 x: w = 0 at x = −50
    assert geo.project_polygon(h, square(-60, 0, 20)) is None
    assert geo.project_polygon(h, square(0, 0, 20)) is not None
    assert geo.project_polygon(h, square(-100, 0, 20)) is not None


def test_overlap_polygon_is_the_part_of_the_frame_inside_the_reference() -> None:
    # frame 100×100 at (-50, 0) of a 200×200 reference: its right half overlaps
    poly = geo.overlap_polygon((100, 100), (200, 200), geo.translation(-50, 0))
    assert geo.polygon_area(poly) == pytest.approx(50 * 100)
    assert poly[:, 0].min() == pytest.approx(50)


def test_point_errors_and_grid() -> None:
    pts = geo.grid_inside(geo.rectangle(100, 80), 10)
    assert len(pts) == 100
    err = geo.point_errors(geo.translation(3, 4), np.eye(3), pts)
    np.testing.assert_allclose(err, 5.0)
