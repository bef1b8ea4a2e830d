"""Homographies, synthetic viewpoint tilts, footprints and polygon IoU.

Convention (as ``models.types.Features``): x = column, y = row, origin at the top-left pixel
*corner*, so pixel (i, j) has its centre at (i + 0.5, j + 0.5). OpenCV's warp functions index
pixels by their centres (centre of pixel i at x = i); ``to_index``/``to_corner`` convert a
homography between the two conventions. Every homography here maps the first-named image to the
second (``H_frame_to_ref``), in the corner convention, normalised so that H[2, 2] = 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

Matrix = NDArray[np.float64]
Polygon = NDArray[np.float64]  # (K, 2) vertices, convex, in order

_SHIFT = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
_UNSHIFT = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])
MIN_W = 1e-6


def normalized(matrix: NDArray[np.floating]) -> Matrix:
    """3×3 float64 copy scaled so that H[2, 2] = 1."""
    m = np.asarray(matrix, dtype=np.float64).reshape(3, 3)
    if abs(m[2, 2]) < 1e-12:
        return m.copy()
    return m / m[2, 2]


def affine_to_h(affine: NDArray[np.floating]) -> Matrix:
    """A 2×3 affine as a 3×3 homography."""
    a = np.asarray(affine, dtype=np.float64).reshape(2, 3)
    return np.vstack([a, [0.0, 0.0, 1.0]])


def translation(tx: float, ty: float) -> Matrix:
    return np.array([[1.0, 0.0, tx], [0.0, 1.0, ty], [0.0, 0.0, 1.0]])


def similarity(scale: float, angle_rad: float, tx: float, ty: float) -> Matrix:
    """x' = s·R(angle)·x + t."""
    c, s = scale * math.cos(angle_rad), scale * math.sin(angle_rad)
    return np.array([[c, -s, tx], [s, c, ty], [0.0, 0.0, 1.0]])


def inv(matrix: NDArray[np.floating]) -> Matrix:
    """Inverse homography, float64, H[2, 2] = 1."""
    return normalized(np.asarray(np.linalg.inv(np.asarray(matrix, np.float64)), np.float64))


def to_index(h_corner: Matrix) -> Matrix:
    """Corner-convention homography → OpenCV pixel-index convention (for cv2.warp*)."""
    return normalized(_UNSHIFT @ h_corner @ _SHIFT)


def to_corner(h_index: Matrix) -> Matrix:
    """OpenCV pixel-index homography (e.g. a ground truth given for cv2.warp*) → corner."""
    return normalized(_SHIFT @ h_index @ _UNSHIFT)


def apply(matrix: Matrix, points: NDArray[np.floating]) -> tuple[NDArray[np.float64],
                                                                  NDArray[np.float64]]:
    """Points (N, 2) through H: (mapped points (N, 2), homogeneous w (N,))."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    out = np.c_[pts, np.ones(len(pts))] @ np.asarray(matrix, np.float64).T
    w = out[:, 2]
    safe = np.where(np.abs(w) < 1e-12, 1e-12, w)
    return out[:, :2] / safe[:, None], w


def rectangle(width: float, height: float) -> Polygon:
    """The image rectangle (corner convention), clockwise in image coordinates."""
    return np.array([[0.0, 0.0], [width, 0.0], [width, height], [0.0, height]])


def polygon_area(poly: Polygon) -> float:
    if poly is None or len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2.0)


def _hull(poly: Polygon) -> NDArray[np.float32]:
    hull = cv2.convexHull(np.asarray(poly, np.float32).reshape(-1, 1, 2))
    return np.asarray(hull, np.float32)


def intersect(a: Polygon, b: Polygon) -> Polygon:
    """Intersection of two convex polygons ((0, 2) when they do not overlap)."""
    if len(a) < 3 or len(b) < 3:
        return np.zeros((0, 2))
    area, inter = cv2.intersectConvexConvex(_hull(a), _hull(b))
    if inter is None or area <= 0:
        return np.zeros((0, 2))
    return np.asarray(inter, np.float64).reshape(-1, 2)


def iou(a: Polygon | None, b: Polygon | None) -> float:
    """Intersection over union of two convex polygons (0 when either is missing)."""
    if a is None or b is None or len(a) < 3 or len(b) < 3:
        return 0.0
    area_a, area_b = polygon_area(a), polygon_area(b)
    if area_a <= 0 or area_b <= 0:
        return 0.0
    inter, _ = cv2.intersectConvexConvex(_hull(a), _hull(b))
    inter = max(float(inter), 0.0)
    union = area_a + area_b - inter
    return inter / union if union > 0 else 0.0


def project_polygon(matrix: Matrix, poly: Polygon) -> Polygon | None:
    """A convex polygon through H, or None if a vertex goes through/behind the horizon.

    A homography keeps a convex polygon convex as long as every vertex keeps w > 0
    (the same sign as the identity); otherwise the image is not a bounded polygon.
    """
    pts, w = apply(matrix, poly)
    if not np.all(np.isfinite(pts)) or not (np.all(w > MIN_W) or np.all(w < -MIN_W)):
        return None
    return pts


def overlap_polygon(frame_size: tuple[int, int], ref_size: tuple[int, int],
                    h_frame_to_ref: Matrix) -> Polygon:
    """Part of the frame rectangle that the true homography maps inside the reference."""
    ref_in_frame = project_polygon(inv(h_frame_to_ref), rectangle(*ref_size))
    frame_rect = rectangle(*frame_size)
    if ref_in_frame is None:
        return frame_rect
    return intersect(frame_rect, ref_in_frame)


@dataclass(frozen=True)
class Tilt:
    """A synthetic viewpoint change: the camera rotated by ``angle_deg`` about an axis in the
    image plane at ``axis_deg`` from the x axis, through the principal point (frame centre).

    For a camera rotating about its own centre the ground plane seen before and after is
    related by H = K·R·K⁻¹ exactly, so a nadir frame becomes the oblique view of the same
    ground. ``fov_deg`` is the diagonal field of view that fixes the focal length.
    """

    angle_deg: float
    axis_deg: float
    fov_deg: float = 60.0


def tilt_homography(width: int, height: int, tilt: Tilt,
                    max_side_factor: float = 2.0) -> tuple[Matrix, tuple[int, int]]:
    """(T, (out_w, out_h)): T maps the frame to the tilted frame, canvas size of the result.

    After K·R·K⁻¹ a similarity rescales the result to the frame's area and moves its bounding
    box to the origin, so the mean resolution is unchanged; the canvas is that bounding box
    (each side capped at ``max_side_factor`` × the original side).
    """
    if tilt.angle_deg == 0:
        return np.eye(3), (int(width), int(height))
    diag = math.hypot(width, height)
    f = 0.5 * diag / math.tan(math.radians(tilt.fov_deg) / 2)
    k = np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    axis = math.radians(tilt.axis_deg)
    rvec = math.radians(tilt.angle_deg) * np.array([math.cos(axis), math.sin(axis), 0.0])
    rot, _ = cv2.Rodrigues(rvec)
    h = normalized(k @ rot @ inv(k))
    quad = project_polygon(h, rectangle(width, height))
    if quad is None:
        raise ValueError(f"tilt {tilt} puts the frame behind the camera: use a smaller fov")
    scale = math.sqrt(width * height / polygon_area(quad))
    quad = quad * scale
    lo, hi = quad.min(axis=0), quad.max(axis=0)
    cap = max_side_factor * np.array([width, height])
    size = hi - lo
    extra = min(1.0, float(np.min(cap / size)))
    fit = similarity(scale * extra, 0.0, -lo[0] * extra, -lo[1] * extra)
    out = np.ceil(size * extra).astype(int)
    return normalized(fit @ h), (int(out[0]), int(out[1]))


def warp(image: NDArray[np.generic], h_corner: Matrix, size: tuple[int, int],
         nearest: bool = False) -> NDArray[np.generic]:
    """cv2.warpPerspective with a corner-convention homography src → dst; outside = 0."""
    flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    arr = np.asarray(image)
    if arr.dtype == np.bool_:
        arr = arr.astype(np.uint8)
    return cv2.warpPerspective(arr, to_index(h_corner), size, flags=flags,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def rasterize(poly: Polygon, size: tuple[int, int], erode_px: int = 0) -> NDArray[np.bool_]:
    """Bool mask (H, W) of the pixels whose centres lie inside a convex polygon."""
    mask = np.zeros((size[1], size[0]), np.uint8)
    if len(poly) >= 3:
        pts = np.round((np.asarray(poly) - 0.5) * 16).astype(np.int32)
        cv2.fillConvexPoly(mask, pts, 1, lineType=cv2.LINE_8, shift=4)
    if erode_px > 0:
        kernel = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
        return np.asarray(cv2.erode(mask, kernel), np.uint8).astype(bool)
    return mask.astype(bool)


def grid_inside(poly: Polygon, n: int = 10) -> NDArray[np.float64]:
    """Up to n×n points of a regular grid over the polygon's bounding box that lie inside it."""
    if len(poly) < 3:
        return np.zeros((0, 2))
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    xs = np.linspace(lo[0], hi[0], n + 2)[1:-1]
    ys = np.linspace(lo[1], hi[1], n + 2)[1:-1]
    pts = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    contour = np.asarray(poly, np.float32).reshape(-1, 1, 2)
    inside = [cv2.pointPolygonTest(contour, (float(x), float(y)), False) >= 0 for x, y in pts]
    return pts[np.asarray(inside, bool)]


def point_errors(h_est: Matrix, h_true: Matrix, points: NDArray[np.floating],
                 ) -> NDArray[np.float64]:
    """Distances (N,) between points mapped by the estimated and the true homography."""
    a, _ = apply(h_est, points)
    b, _ = apply(h_true, points)
    return np.linalg.norm(a - b, axis=1)
