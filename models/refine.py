"""Warp-and-rematch refinement of a verified homography (a second matching pass).

LLFE keypoints are neither scale nor affine covariant: under the stretch of a tilted or
zoomed view the detector's peaks move by a pixel or two, consistently over a neighbourhood,
so even a least-squares fit on the true inliers is off by 1–3 px at the corners
(``irfix-lab evaluate`` measures it). The fix is to take the geometry out of the features' way:

1. warp the image onto the reference's pixel grid with the first homography ``H0`` (only the
   bounding box of its footprint, as a canvas with a validity mask);
2. extract and match again: the two sides now differ by a small residual warp, which the
   model handles best;
3. map the canvas keypoints back through ``H0⁻¹`` into the original image and fit the final
   homography from these correspondences directly (original px → reference px).

A pass replaces the estimate before it when it keeps at least half as many RANSAC inliers
(``RefineConfig``: a second pass then starts from the first) — the decision uses no ground
truth, and a refinement can never turn a rejection into a match.

Coordinates: origin at the top-left pixel corner, x = column, y = row.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from models.homography import (
    HomographyConfig,
    HomographyResult,
    corner_to_index,
    estimate_homography,
    jacobian,
)
from models.match import MatchConfig, match_features
from models.types import Features

Matrix = NDArray[np.float64]
MaskedExtract = Callable[[NDArray[np.generic], NDArray[np.bool_] | None], Features]


@dataclass(frozen=True)
class RefineConfig:
    """Refinement settings.

    Attributes:
        margin_px: reference pixels added around the warped footprint's bounding box.
        max_canvas_px: largest side of the warp canvas (a footprint beyond it is not refined).
        min_gain: accept a pass when its inliers ≥ ``min_gain`` × the previous estimate's.
        passes: at most this many passes, each warping with the previous accepted one.

    The defaults were chosen on validation pairs from the *training* NAIP cities (not the
    held-out ones ``irfix-lab evaluate`` reports): min_gain 1.0 / 1 pass gave homography accuracy
    @3 px 0.87 RGB↔RGB and 0.79 RGB↔NIR, 0.5 / 2 passes 1.00 and 0.90. The second pass has
    fewer inliers than a first pass over the whole image although it is more accurate (a
    tighter footprint, and no near-misses counted inside the 3 px threshold), hence 0.5; a
    wrong first homography still finds almost nothing to match.
    """

    margin_px: int = 8
    max_canvas_px: int = 4096
    min_gain: float = 0.5
    passes: int = 2
    min_distortion: float = 0.05
    """A first homography closer than this to a translation (``distortion``) is kept as it
    is: both sides already share one geometry, which is all a pass would give them, and the
    pass would cost one more extraction and match. 0: always refine."""


@dataclass(frozen=True)
class WarpedImage:
    """``image`` warped by ``to_canvas`` (original px → canvas px) onto a canvas whose origin
    is reference pixel ``origin``; ``valid`` marks canvas pixels that hold image content."""

    image: NDArray[np.generic]
    valid: NDArray[np.bool_]
    to_canvas: Matrix
    origin: tuple[int, int]


@dataclass(frozen=True)
class Refinement:
    """Outcome of ``refine_homography``.

    Attributes:
        homography: the refined estimate (original px → reference px), accepted or not.
        points0: (M, 2) second-pass matches in original image px.
        points1: (M, 2) the matched reference points, reference px.
        accepted: True when the refined estimate should replace the first.
        reason: why not (empty when accepted; a later pass' refusal is not reported).
        passes: how many passes were accepted.
        features: every keypoint of the pass' warped image, mapped back to original image px
            (None when the pass did not extract).
    """

    homography: HomographyResult
    points0: NDArray[np.float64]
    points1: NDArray[np.float64]
    accepted: bool
    reason: str = ""
    passes: int = 0
    features: Features | None = None


def distortion(matrix: Matrix, size: tuple[int, int]) -> float:
    """How far ``matrix`` (image px → reference px) is from a translation over an image of
    ``size`` (w, h): the largest |σ − 1| of its local Jacobian's singular values and the
    largest local rotation (radians), at the four corners and the centre. ∞ when the outline
    crosses the horizon."""
    w, h = size
    worst = 0.0
    for x, y in ((0, 0), (w, 0), (w, h), (0, h), (w / 2, h / 2)):
        p = matrix @ np.array([x, y, 1.0])
        if p[2] <= 1e-9:
            return math.inf
        u, sv, vt = np.linalg.svd(jacobian(matrix, x, y))
        rot = u @ vt
        angle = abs(math.atan2(rot[1, 0], rot[0, 0]))
        worst = max(worst, float(np.abs(sv - 1.0).max()), angle)
    return worst


def footprint_box(matrix: Matrix, size: tuple[int, int],
                  margin_px: int) -> tuple[int, int, int, int] | None:
    """Integer (x0, y0, x1, y1) reference-px box holding the image outline under ``matrix``
    plus ``margin_px``; None when the outline crosses the horizon (w ≤ 0 at a corner)."""
    w, h = size
    corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], np.float64) @ matrix.T
    if np.any(corners[:, 2] <= 1e-9):
        return None
    xy = corners[:, :2] / corners[:, 2:3]
    x0, y0 = np.floor(xy.min(axis=0)).astype(int) - margin_px
    x1, y1 = np.ceil(xy.max(axis=0)).astype(int) + margin_px
    return int(x0), int(y0), int(x1), int(y1)


def warp_to_reference(image: NDArray[np.generic], matrix: Matrix,
                      box: tuple[int, int, int, int],
                      valid: NDArray[np.bool_] | None = None) -> WarpedImage:
    """``image`` warped by ``matrix`` (image px → reference px) onto the reference box;
    ``valid`` (the image's own mask, e.g. a rotated canvas') is warped along."""
    x0, y0, x1, y1 = box
    shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
    to_canvas = shift @ matrix
    mi = corner_to_index(to_canvas)
    size = (x1 - x0, y1 - y0)
    h, w = image.shape[:2]
    src = np.asarray(image)
    shrink = math.sqrt(abs(float(np.linalg.det(jacobian(matrix, w / 2, h / 2)))))
    if shrink < 0.9:  # anti-alias a downsampling warp: σ ≈ ½·√(1/s² − 1) image px
        src = cv2.GaussianBlur(src, (0, 0), 0.5 * math.sqrt(1.0 / shrink ** 2 - 1.0))
    out = cv2.warpPerspective(src, mi, size, flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    ones = np.ones(image.shape[:2], np.uint8) if valid is None else valid.astype(np.uint8)
    mask = cv2.warpPerspective(ones, mi, size, flags=cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    return WarpedImage(out, mask, to_canvas, (x0, y0))


def _within(features: Features, box: tuple[int, int, int, int]) -> Features:
    x0, y0, x1, y1 = box
    xy = features.xy
    keep = (xy[:, 0] >= x0) & (xy[:, 0] < x1) & (xy[:, 1] >= y0) & (xy[:, 1] < y1)
    return features.subset(keep)


def refine_homography(extract: MaskedExtract, image: NDArray[np.generic], reference: Features,
                      first: HomographyResult,
                      match_config: MatchConfig | None = None,
                      homography_config: HomographyConfig | None = None,
                      config: RefineConfig | None = None,
                      valid: NDArray[np.bool_] | None = None) -> Refinement:
    """Up to ``config.passes`` matching passes of ``image`` (``valid``: its mask, or None)
    against ``reference``, each under the previous accepted homography (image px → reference
    px), starting from ``first``; see the module docstring. The result is the last accepted
    pass (``passes`` says how many were), or the first pass' refusal."""
    config = config or RefineConfig()
    if first.matrix is not None and config.min_distortion > 0:
        d = distortion(np.asarray(first.matrix, np.float64), (image.shape[1], image.shape[0]))
        if d < config.min_distortion:
            empty = np.zeros((0, 2))
            return Refinement(first, empty, empty, False,
                              f"not needed: within {d:.3f} of a translation (< "
                              f"{config.min_distortion:g})")
    out = _refine_once(extract, image, reference, first, match_config, homography_config,
                       config, valid)
    done = 1 if out.accepted else 0
    while out.accepted and done < config.passes:
        more = _refine_once(extract, image, reference, out.homography, match_config,
                            homography_config, config, valid)
        if not more.accepted:
            break
        out, done = more, done + 1
    return dataclasses.replace(out, passes=done)


def _refine_once(extract: MaskedExtract, image: NDArray[np.generic], reference: Features,
                 first: HomographyResult, match_config: MatchConfig | None,
                 homography_config: HomographyConfig | None, config: RefineConfig,
                 valid: NDArray[np.bool_] | None) -> Refinement:
    """One warp-and-rematch pass under ``first``."""
    empty = np.zeros((0, 2))

    def refused(reason: str) -> Refinement:
        return Refinement(HomographyResult(None, np.zeros(0, bool), reason), empty, empty,
                          False, reason)

    if first.matrix is None:
        return refused("no first homography to refine")
    h, w = image.shape[:2]
    box = footprint_box(first.matrix, (w, h), config.margin_px)
    if box is None:
        return refused("the footprint crosses the horizon")
    if max(box[2] - box[0], box[3] - box[1]) > config.max_canvas_px:
        return refused(f"footprint larger than {config.max_canvas_px} px")
    warped = warp_to_reference(image, first.matrix, box, valid)
    feats = extract(warped.image, warped.valid)
    ref = _within(reference, box)
    if len(feats) == 0 or len(ref) == 0:
        return refused("no keypoints to refine with")
    back = np.asarray(np.linalg.inv(warped.to_canvas), np.float64)
    back_xy = feats.transformed(back)
    original = Features(back_xy.astype(np.float32), feats.scores, feats.descriptors, (w, h))
    m = match_features(feats, ref, match_config)
    p1 = ref.xy[m.index1].astype(np.float64)
    p0 = back_xy[m.index0] if len(m) else empty
    res = estimate_homography(p0, p1, homography_config)
    if not res.ok:
        return Refinement(res, p0, p1, False, res.reason, features=original)
    need = math.ceil(config.min_gain * first.n_inliers)
    if res.n_inliers < need:
        return Refinement(res, p0, p1, False,
                          f"{res.n_inliers} inliers after refinement (< {need})",
                          features=original)
    return Refinement(res, p0, p1, True, features=original)
