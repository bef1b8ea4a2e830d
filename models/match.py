"""Descriptor matching: mutual nearest neighbours on cosine similarity, optional ratio test.

The ratio test compares the best similarity with the second best, and the mutual check asks
that the best reference keypoint's best query be the query itself. A keypoint detected twice
at one place (by two scales of ``models.multiscale``, or SIFT at two orientations) fails
both: its twin is its rival, and the reverse nearest neighbour may be the query's twin. With
``duplicate_radius_px`` > 0, keypoints closer than that count as one place: the second best
is taken only among reference keypoints farther than that from the best, and the mutual
check accepts a reverse nearest neighbour within that distance of the query.

Scale-set descriptors (``Features.scale_set``, ``models.multiscale``): when a side carries
them, two keypoints are compared by the highest similarity over the pairs of their
descriptions whose scales differ by at most ``max_relative_scale`` (√2 by default: the
neighbouring copies of a 0.71/1/1.41 set, so a relative zoom of up to 2 is covered), and the
mutual and ratio tests run on that similarity. A side without them counts as described at
scale 1 only. ``matched_points`` then places each match by the copies at its relative scale
(the keypoints relocalised on those copies' heatmaps, ``ScaleDescriptors.xy``): use it, not
``Features.xy[index]``, wherever matches become point pairs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.types import Features

RELATIVE_SCALE_TOLERANCE = math.log(1.05)
"""Relative scales this close (log) count as one in ``matched_points``."""


@dataclass(frozen=True)
class MatchConfig:
    """Matching settings. ``ratio`` ≥ 1 disables the ratio test; ``duplicate_radius_px`` > 0
    treats keypoints that close (image px) as one place; ``max_relative_scale`` bounds the
    scale-set pairs compared (see the module docstring)."""

    mutual: bool = True
    ratio: float = 0.95
    min_similarity: float = 0.0
    chunk: int = 4096
    duplicate_radius_px: float = 0.0
    max_relative_scale: float = math.sqrt(2.0)


@dataclass(frozen=True)
class Matches:
    """Index pairs into two feature sets, with their cosine similarity.

    Attributes:
        index0: (M,) indices into the first (query) features.
        index1: (M,) indices into the second (reference) features.
        similarity: (M,) float32 cosine similarity.
    """

    index0: NDArray[np.intp]
    index1: NDArray[np.intp]
    similarity: NDArray[np.float32]

    def __len__(self) -> int:
        return int(self.index0.shape[0])


Stack = Sequence[NDArray[np.float32]]


def _stack(features: Features) -> tuple[tuple[float, ...], list[NDArray[np.float32]]]:
    """A side's scales and per-scale (N, D) descriptors (scale 1 only without a scale set)."""
    if features.scale_set is None:
        return (1.0,), [features.descriptors.astype(np.float32, copy=False)]
    values = features.scale_set.values.astype(np.float32, copy=False)
    return features.scale_set.scales, [values[i] for i in range(values.shape[0])]


def scale_pairs(scales0: Sequence[float], scales1: Sequence[float],
                max_relative_scale: float) -> list[tuple[int, int]]:
    """Index pairs (i, j) whose scales differ by at most ``max_relative_scale`` (either way);
    ``ValueError`` when there is none."""
    tol = math.log(max_relative_scale) + 1e-6
    pairs = [(i, j) for i, a in enumerate(scales0) for j, b in enumerate(scales1)
             if abs(math.log(a / b)) <= tol]
    if not pairs:
        raise ValueError(f"no descriptor scales of {list(scales0)} and {list(scales1)} are "
                         f"within a factor {max_relative_scale:g} of each other")
    return pairs


def _similarities(a: Stack, b: Stack, pairs: Sequence[tuple[int, int]], start: int,
                  stop: int) -> NDArray[np.float32]:
    """Rows ``start:stop`` of the similarity matrix: the best over the scale ``pairs``."""
    i, j = pairs[0]
    sims = a[i][start:stop] @ b[j].T
    for i, j in pairs[1:]:
        np.maximum(sims, a[i][start:stop] @ b[j].T, out=sims)
    return np.asarray(sims, np.float32)


def similarity_matrix(query: Features, reference: Features,
                      max_relative_scale: float = math.sqrt(2.0)) -> NDArray[np.float32]:
    """(N, M) similarities that ``match_features`` compares: cosine, the best over the
    scale-set pairs when a side has a scale set."""
    scales0, a = _stack(query)
    scales1, b = _stack(reference)
    return _similarities(a, b, scale_pairs(scales0, scales1, max_relative_scale), 0, len(query))


def _scan(a: Stack, b: Stack, pairs: Sequence[tuple[int, int]], chunk: int,
          b_xy: NDArray[np.floating] | None = None, radius_px: float = 0.0,
          ) -> tuple[NDArray[np.intp], NDArray[np.float32], NDArray[np.float32], NDArray[np.intp]]:
    """One chunked pass over the similarity matrix (``_similarities``; a @ b.T for one scale).

    Returns, per row of ``a``, the best column, its similarity and the second-best similarity
    (−inf when b has no other candidate), and per column of ``b`` its best row (for the
    mutual check). With ``b_xy`` (M, 2) the second best excludes the columns within
    ``radius_px`` of the best column's position.
    """
    n, m = len(a[0]), len(b[0])
    if b_xy is not None:  # a (chunk, M) distance mask per chunk: keep it to ~16 M entries
        chunk = max(1, min(chunk, (1 << 24) // max(m, 1)))
    best = np.zeros(n, np.intp)
    s1 = np.empty(n, np.float32)
    s2 = np.full(n, -np.inf, np.float32)
    col_best = np.full(m, -np.inf, np.float32)
    col_arg = np.zeros(m, np.intp)
    for start in range(0, n, chunk):
        sims = _similarities(a, b, pairs, start, start + chunk)
        rows = np.arange(sims.shape[0])
        j = np.argmax(sims, axis=1)
        top = sims[rows, j]
        best[start:start + len(rows)], s1[start:start + len(rows)] = j, top
        if b_xy is not None:
            d2 = ((b_xy[j][:, None, :] - b_xy[None, :, :]) ** 2).sum(axis=2)
            s2[start:start + len(rows)] = np.where(d2 > radius_px ** 2, sims, -np.inf).max(axis=1)
        elif m > 1:
            sims[rows, j] = -np.inf
            s2[start:start + len(rows)] = sims.max(axis=1)
            sims[rows, j] = top
        i = np.argmax(sims, axis=0)
        v = sims[i, np.arange(m)]
        better = v > col_best
        col_best[better], col_arg[better] = v[better], i[better] + start
    return best, s1, s2, col_arg


def match_features(query: Features, reference: Features,
                   config: MatchConfig | None = None) -> Matches:
    """Match query descriptors to reference descriptors (one pass over the similarities)."""
    config = config or MatchConfig()
    if len(query) == 0 or len(reference) == 0:
        empty = np.zeros(0, np.intp)
        return Matches(empty, empty, np.zeros(0, np.float32))
    scales0, a = _stack(query)
    scales1, b = _stack(reference)
    pairs = scale_pairs(scales0, scales1, config.max_relative_scale)
    radius = config.duplicate_radius_px
    spatial = radius > 0 and config.ratio < 1.0  # only the ratio test needs the positions
    nn01, s1, s2, nn10 = _scan(a, b, pairs, config.chunk, reference.xy if spatial else None,
                               radius)
    keep = s1 >= config.min_similarity
    if config.ratio < 1.0:
        # ratio test on cosine distances: d1 < ratio · d2 with d = sqrt(2 − 2s)
        d1 = np.sqrt(np.maximum(2 - 2 * s1, 0))
        d2 = np.sqrt(np.maximum(2 - 2 * s2, 0))
        keep &= (d1 < config.ratio * d2) | ~np.isfinite(s2)
    if config.mutual:
        back = nn10[nn01]
        mutual = back == np.arange(len(query))
        if radius > 0:  # the reverse nearest neighbour may be the query's twin
            gap = np.linalg.norm(query.xy[back] - query.xy, axis=1)
            mutual |= gap <= radius
        keep &= mutual
    idx0 = np.nonzero(keep)[0]
    return Matches(idx0, nn01[idx0], s1[idx0].astype(np.float32))


def _positions(features: Features) -> NDArray[np.float32]:
    """A side's (S, N, 2) per-scale keypoint positions (``Features.xy`` at every scale
    when its scale set has none, or without a scale set: (1, N, 2))."""
    sset = features.scale_set
    if sset is None:
        return features.xy[None]
    if sset.xy is None:
        return np.broadcast_to(features.xy, (len(sset.scales), *features.xy.shape))
    return sset.xy


def matched_points(query: Features, reference: Features, matches: Matches,
                   config: MatchConfig | None = None,
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(M, 2) and (M, 2) image positions of the matched keypoints, query and reference.

    Without scale sets these are ``Features.xy``. With them, each match takes the relative
    scale of its most similar pair of descriptions (the scale-set pairs of the module
    docstring). At relative scale 1 it keeps the keypoints' own positions; otherwise it
    takes, among the pairs at that relative scale, the positions relocalised on the largest
    copies (``ScaleDescriptors.xy``). The two keypoints are then placed by heatmaps that saw
    the ground at about one size, on the finest grid available, as SIFT places a keypoint at
    its own scale (docs/BENCHMARKS.md, session 14; keeping scale 1 at relative scale 1 was
    chosen on the validation split over the (1.41, 1.41) copies).
    """
    config = config or MatchConfig()
    a, b = matches.index0, matches.index1
    if query.scale_set is None and reference.scale_set is None:
        return query.xy[a].astype(np.float64), reference.xy[b].astype(np.float64)
    scales0, d0 = _stack(query)
    scales1, d1 = _stack(reference)
    pairs = scale_pairs(scales0, scales1, config.max_relative_scale)
    sims = np.stack([(d0[i][a] * d1[j][b]).sum(axis=1) for i, j in pairs], axis=1)
    rel = np.array([math.log(scales1[j] / scales0[i]) for i, j in pairs])
    size = np.array([math.inf if scales0[i] == scales1[j] == 1.0 else scales0[i] + scales1[j]
                     for i, j in pairs])
    # per pair: the pair of the largest copies at about its relative scale (0.71 ≈ 1/1.41),
    # the images themselves at relative scale 1
    alike = np.abs(rel[:, None] - rel[None, :]) <= RELATIVE_SCALE_TOLERANCE
    finest = np.argmax(np.where(alike, size[None, :], -np.inf), axis=1)
    chosen = finest[np.argmax(sims, axis=1)] if len(a) else np.zeros(0, np.intp)
    pick = np.array(pairs, np.intp).reshape(-1, 2)[chosen]
    p0, p1 = _positions(query), _positions(reference)
    return (p0[pick[:, 0], a].astype(np.float64), p1[pick[:, 1], b].astype(np.float64))
