"""Translation search by dense descriptor correlation (an experiment, not used by the service).

Sparse matching of real night thermal against satellite imagery fails for every method tried
(STGL pair, docs/BENCHMARKS.md): too few mutual nearest neighbours are right. The dense LLFE
descriptors of the two views can still agree *on average*: summed over the whole frame, the
cosine similarity of co-located descriptors may peak at the true offset even where no single
descriptor pair is distinctive. ``correlate`` measures that: the zero-mean dense map of a
frame slid over a larger reference search map, for every integer offset of the map grid.

The frame and the search window must share one pixel grid up to a translation (heading and
scale known, e.g. from the prior), and the search map should come from a window with extra
context around it (a CNN's outputs near an image border differ).

``psr`` (peak-to-sidelobe ratio: the peak's height over the rest of the surface, in standard
deviations) says how distinct the peak is; whether it separates true from false alignments
has to be measured (``lab.bench.dense_probe``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.types import DenseDescriptors


@dataclass(frozen=True)
class DenseAlignment:
    """Best offset of a frame inside a search window.

    Attributes:
        dx_px, dy_px: position of the frame's top-left corner in search-window image px.
        peak: mean cosine similarity of the zero-mean descriptors at that offset.
        psr: (peak − mean) / std of the surface outside ``exclude_px`` of the peak.
        surface: (h, w) correlation over all offsets, on the map grid.
    """

    dx_px: float
    dy_px: float
    peak: float
    psr: float
    surface: NDArray[np.float32]


def correlate(frame: DenseDescriptors, search: DenseDescriptors,
              exclude_px: float = 10.0) -> DenseAlignment:
    """Slide ``frame``'s dense map over ``search``'s (same map scale; the search map at least
    as large) and return the best offset (see the module docstring)."""
    a = np.asarray(frame.values, np.float32)
    b = np.asarray(search.values, np.float32)
    if a.shape[0] != b.shape[0] or a.shape[1] > b.shape[1] or a.shape[2] > b.shape[2]:
        raise ValueError(f"frame map {a.shape} does not fit in search map {b.shape}")
    if not np.allclose(frame.scale, search.scale, rtol=1e-3):
        raise ValueError(f"map scales differ: {frame.scale} vs {search.scale}")
    a = a - a.mean(axis=(1, 2), keepdims=True)
    b = b - b.mean(axis=(1, 2), keepdims=True)
    _, h, w = a.shape
    _, big_h, big_w = b.shape
    spec = (np.conj(np.fft.rfft2(a, s=(big_h, big_w))) * np.fft.rfft2(b)).sum(axis=0)
    surface = np.fft.irfft2(spec, s=(big_h, big_w))[: big_h - h + 1, : big_w - w + 1]
    surface = (surface / (h * w)).astype(np.float32)
    iy, ix = np.unravel_index(int(np.argmax(surface)), surface.shape)
    sx, sy = frame.scale
    psr = peak_to_sidelobe(surface, int(iy), int(ix), max(1, round(exclude_px * sx)))
    return DenseAlignment(ix / sx, iy / sy, float(surface[iy, ix]), psr, surface)


def peak_to_sidelobe(surface: NDArray[np.floating], iy: int, ix: int, radius: int) -> float:
    """(surface[iy, ix] − mean) / std of ``surface`` outside ``radius`` cells of (iy, ix);
    0 when nothing is left outside."""
    rest = np.ones(surface.shape, bool)
    rest[max(0, iy - radius):iy + radius + 1, max(0, ix - radius):ix + radius + 1] = False
    others = surface[rest]
    if others.size < 2:
        return 0.0
    return float((surface[iy, ix] - others.mean()) / max(float(others.std()), 1e-12))
