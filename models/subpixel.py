"""Subpixel refinement of matched keypoints by dense descriptor correlation.

A detector peak is only as well placed as the heatmap is covariant; LLFE's moves by a pixel
under tilt and zoom (``models.refine``). The descriptors carry the same location more
precisely: once two views are brought onto one grid (the warp-and-rematch pass), the
descriptor ``t`` of a reference keypoint has a sharp cosine-similarity peak in the other
view's dense descriptor map at the true correspondence. So each matched point ``p`` is moved
to the softargmax of ``cos(t, D(p + o))`` over offsets ``o`` on a ``step_px`` grid within
``radius_px``, where ``D`` is the dense map bilinearly interpolated and renormalised (the same
sampling as ``models.keypoints.sample_descriptors``), with temperature ``temperature``.

The interpolated similarity is computed exactly without sampling every offset: with the map's
grid nodes ``d_i`` around a point, an interpolated descriptor is ``Σ w_i d_i`` and its cosine
with ``t`` is ``(w·c) / sqrt(wᵀ G w)``, with ``c_i = t·d_i`` and the Gram matrix
``G_ij = d_i·d_j`` of the few nodes (4×4 for the stride-2 configuration at radius 2).

Coordinates: x = column, y = row, origin at the top-left pixel corner (image px).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.types import DenseDescriptors


@dataclass(frozen=True)
class SubpixelConfig:
    """Correlation-window settings (image px).

    The defaults were chosen on 30 + 30 validation pairs from the *training* NAIP cities
    (``irfix evaluate --split validation --refine --subpixel-sweep``; docs/BENCHMARKS.md,
    session 6), not on the held-out pairs: the best mean MMA@1 of RGB↔RGB and RGB↔NIR inside
    the warp-and-rematch pass, ties to the smaller window. Every setting of the grid (radius
    1.5–3 px, temperature 0.01–0.05) was within 0.02 of it.
    """

    radius_px: float = 2.0
    step_px: float = 0.25
    temperature: float = 0.01
    chunk: int = 512


def window_offsets(radius_px: float, step_px: float) -> NDArray[np.float64]:
    """(K, 2) (dx, dy) offsets of a square grid with spacing ``step_px`` within ``radius_px``."""
    n = math.floor(radius_px / step_px + 1e-9)
    o = np.arange(-n, n + 1, dtype=np.float64) * step_px
    oy, ox = np.meshgrid(o, o, indexing="ij")
    return np.stack([ox.ravel(), oy.ravel()], axis=1)


def correlation(dense: DenseDescriptors, points: NDArray[np.floating],
                targets: NDArray[np.floating], offsets: NDArray[np.float64],
                ) -> NDArray[np.float32]:
    """(N, K) cosine similarity of ``targets`` (N, D) with the interpolated, renormalised
    dense descriptors at ``points`` (N, 2) + ``offsets`` (K, 2), image px."""
    values = dense.values
    _, height, width = values.shape
    sx, sy = dense.scale
    pts = np.asarray(points, np.float64)
    # sample positions in map coordinates, clipped like models.keypoints.sample_descriptors
    qx = np.clip((pts[:, None, 0] + offsets[None, :, 0]) * sx - 0.5, 0, width - 1.001)
    qy = np.clip((pts[:, None, 1] + offsets[None, :, 1]) * sy - 0.5, 0, height - 1.001)
    gx0 = np.floor(qx.min(axis=1)).astype(np.intp)  # (N,) first grid node of each window
    gy0 = np.floor(qy.min(axis=1)).astype(np.intp)
    nx = int((np.floor(qx.max(axis=1)).astype(np.intp) - gx0).max()) + 2
    ny = int((np.floor(qy.max(axis=1)).astype(np.intp) - gy0).max()) + 2
    ix = np.minimum(gx0[:, None] + np.arange(nx)[None], width - 1)  # (N, nx)
    iy = np.minimum(gy0[:, None] + np.arange(ny)[None], height - 1)  # (N, ny)
    nodes = values[:, iy[:, :, None], ix[:, None, :]]  # (D, N, ny, nx)
    nodes = np.moveaxis(nodes, 0, -1).reshape(len(pts), ny * nx, -1).astype(np.float32)
    corr = np.einsum("ngd,nd->ng", nodes, np.asarray(targets, np.float32))  # (N, G)
    gram = np.einsum("ngd,nhd->ngh", nodes, nodes)  # (N, G, G)
    # bilinear weights of every sample over the window's nodes
    fx, fy = qx - gx0[:, None], qy - gy0[:, None]
    x0, y0 = np.floor(fx).astype(np.intp), np.floor(fy).astype(np.intp)
    ax, ay = (fx - x0).astype(np.float32), (fy - y0).astype(np.float32)
    weights = np.zeros((len(pts), offsets.shape[0], ny * nx), np.float32)
    n_idx = np.arange(len(pts))[:, None]
    k_idx = np.arange(offsets.shape[0])[None]
    for dy, dx, w in ((0, 0, (1 - ax) * (1 - ay)), (0, 1, ax * (1 - ay)),
                      (1, 0, (1 - ax) * ay), (1, 1, ax * ay)):
        weights[n_idx, k_idx, (y0 + dy) * nx + (x0 + dx)] += w
    num = np.einsum("nkg,ng->nk", weights, corr)
    den = ((weights @ gram) * weights).sum(axis=2)
    return (num / np.sqrt(np.maximum(den, 1e-12))).astype(np.float32)


def refine_points(dense: DenseDescriptors, points: NDArray[np.floating],
                  targets: NDArray[np.floating],
                  config: SubpixelConfig | None = None) -> NDArray[np.float64]:
    """``points`` (N, 2) of the image ``dense`` describes, each moved to the softargmax of its
    correlation with ``targets`` (N, D) over the window (see the module docstring)."""
    config = config or SubpixelConfig()
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return pts.copy()
    offsets = window_offsets(config.radius_px, config.step_px)
    out = np.empty_like(pts)
    for start in range(0, len(pts), config.chunk):
        part = slice(start, start + config.chunk)
        sims = correlation(dense, pts[part], targets[part], offsets).astype(np.float64)
        logits = (sims - sims.max(axis=1, keepdims=True)) / config.temperature
        w = np.exp(logits)
        w /= w.sum(axis=1, keepdims=True)
        out[part] = pts[part] + w @ offsets
    return out
