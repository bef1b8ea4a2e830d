"""Sparse keypoints from the dense LLFE outputs (paper eq. 1–2), in numpy/OpenCV.

1. NMS: a pixel is a candidate if it is the maximum of its (2r+1)² window, above
   ``score_threshold``, away from the border and inside the valid mask.
2. Top-k candidates by score.
3. Softargmax refinement (eq. 2) over the same window: offset = Σ e^{S/τ}·(m, n) / Σ e^{S/τ}.
   The paper writes e^{f} with no temperature; with S ∈ [0, 1] that weights the window almost
   uniformly, so we divide by τ (default 0.15, best on Gaussian peaks of σ 0.8–2 px) to
   make the refinement follow the peak.
4. Descriptors are sampled bilinearly at the subpixel position and renormalised.

Coordinates: x = column, y = row; a pixel's centre is at (i + 0.5); outputs use that convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from models.types import Features


@dataclass(frozen=True)
class DetectorConfig:
    """Keypoint selection settings."""

    max_keypoints: int = 2048
    score_threshold: float = 0.0
    nms_radius: int = 2
    border_px: int = 4
    temperature: float = 0.15


def nms_candidates(
    heatmap: NDArray[np.float32],
    config: DetectorConfig,
    valid: NDArray[np.bool_] | None = None,
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Integer (rows, cols) of local maxima, best first, at most ``max_keypoints``."""
    r = config.nms_radius
    kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    local_max = cv2.dilate(heatmap, kernel)
    keep = (heatmap >= local_max) & (heatmap > config.score_threshold)
    b = max(config.border_px, r)
    keep[:b, :] = False
    keep[-b:, :] = False
    keep[:, :b] = False
    keep[:, -b:] = False
    if valid is not None:
        # no keypoint whose NMS window touches invalid pixels
        eroded = cv2.erode(valid.astype(np.uint8), kernel) > 0
        keep &= eroded
    rows, cols = np.nonzero(keep)
    if rows.size == 0:
        return rows, cols
    scores = heatmap[rows, cols]
    order = np.argsort(-scores, kind="stable")[: config.max_keypoints]
    return rows[order], cols[order]


def softargmax_offsets(
    heatmap: NDArray[np.float32], rows: NDArray[np.intp], cols: NDArray[np.intp],
    radius: int, temperature: float,
) -> NDArray[np.float32]:
    """(N, 2) subpixel (dx, dy) offsets of eq. 2 around integer peaks (needs a border ≥ r)."""
    offs = np.arange(-radius, radius + 1)
    dy, dx = np.meshgrid(offs, offs, indexing="ij")
    window = heatmap[rows[:, None, None] + dy[None], cols[:, None, None] + dx[None]]
    logits = (window - window.max(axis=(1, 2), keepdims=True)) / temperature
    weights = np.exp(logits)
    weights /= weights.sum(axis=(1, 2), keepdims=True)
    ox = (weights * dx[None]).sum(axis=(1, 2))
    oy = (weights * dy[None]).sum(axis=(1, 2))
    return np.stack([ox, oy], axis=1).astype(np.float32)


def sample_descriptors(dense: NDArray[np.float32], xy: NDArray[np.float32],
                       scale: tuple[float, float] = (1.0, 1.0)) -> NDArray[np.float32]:
    """Bilinear samples of a (D, h, w) map at (N, 2) image pixel-corner coordinates,
    renormalised. ``scale`` = (w / W, h / H) for a map coarser than the image (the same
    mapping as bilinear upsampling with align_corners=False). The four neighbours are
    gathered with one ``take`` along the flattened map's rows."""
    dim, height, width = dense.shape
    x = np.clip(xy[:, 0] * scale[0] - 0.5, 0, width - 1.001)
    y = np.clip(xy[:, 1] * scale[1] - 0.5, 0, height - 1.001)
    x0 = np.floor(x).astype(np.intp)
    y0 = np.floor(y).astype(np.intp)
    ax = (x - x0).astype(np.float32)
    ay = (y - y0).astype(np.float32)
    n = len(x0)
    top_left = y0 * width + x0
    corners = np.concatenate([top_left, top_left + 1, top_left + width, top_left + width + 1])
    g = dense.reshape(dim, -1).take(corners, axis=1)
    d = (g[:, :n] * ((1 - ax) * (1 - ay)) + g[:, n:2 * n] * (ax * (1 - ay))
         + g[:, 2 * n:3 * n] * ((1 - ax) * ay) + g[:, 3 * n:] * (ax * ay)).T
    norm = np.sqrt(np.einsum("nd,nd->n", d, d))[:, None]
    return (d / np.maximum(norm, 1e-8)).astype(np.float32)


def keep_valid(features: Features, valid: NDArray[np.bool_]) -> Features:
    """Drop keypoints that fall on invalid pixels of ``valid`` (H, W), or outside it."""
    if len(features) == 0:
        return features
    cols = np.floor(features.xy[:, 0]).astype(np.intp)
    rows = np.floor(features.xy[:, 1]).astype(np.intp)
    h, w = valid.shape
    inside = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    keep = inside.copy()
    keep[inside] = valid[rows[inside], cols[inside]]
    return features if keep.all() else features.subset(keep)


def detect(
    descriptors: NDArray[np.float32],
    heatmap: NDArray[np.float32],
    config: DetectorConfig,
    valid: NDArray[np.bool_] | None = None,
) -> Features:
    """Features from dense outputs: descriptors (D, h, w), heatmap (H, W), h ≤ H, w ≤ W."""
    dim = descriptors.shape[0]
    height, width = heatmap.shape
    scale = (descriptors.shape[2] / width, descriptors.shape[1] / height)
    rows, cols = nms_candidates(heatmap, config, valid)
    if rows.size == 0:
        return Features.empty(dim, (width, height))
    offsets = softargmax_offsets(heatmap, rows, cols, config.nms_radius, config.temperature)
    xy = np.stack([cols, rows], axis=1).astype(np.float32) + 0.5 + offsets
    return Features(
        xy=xy.astype(np.float32),
        scores=heatmap[rows, cols].astype(np.float32),
        descriptors=sample_descriptors(descriptors, xy, scale),
        image_size=(width, height),
    )
