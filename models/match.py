"""Descriptor matching: mutual nearest neighbours on cosine similarity, optional ratio test."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.types import Features


@dataclass(frozen=True)
class MatchConfig:
    """Matching settings. ``ratio`` ≥ 1 disables the ratio test."""

    mutual: bool = True
    ratio: float = 0.95
    min_similarity: float = 0.0
    chunk: int = 4096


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


def _best_two(a: NDArray[np.float32], b: NDArray[np.float32], chunk: int,
              ) -> tuple[NDArray[np.intp], NDArray[np.float32], NDArray[np.float32]]:
    """For each row of a: index and similarity of the best and second-best row of b."""
    n = a.shape[0]
    best = np.zeros(n, np.intp)
    s1 = np.full(n, -np.inf, np.float32)
    s2 = np.full(n, -np.inf, np.float32)
    for start in range(0, n, chunk):
        sims = a[start:start + chunk] @ b.T
        if sims.shape[1] >= 2:
            top2 = np.argpartition(-sims, 1, axis=1)[:, :2]
            v = np.take_along_axis(sims, top2, axis=1)
            order = np.argsort(-v, axis=1)
            top2 = np.take_along_axis(top2, order, axis=1)
            v = np.take_along_axis(v, order, axis=1)
            best[start:start + chunk], s1[start:start + chunk] = top2[:, 0], v[:, 0]
            s2[start:start + chunk] = v[:, 1]
        else:
            best[start:start + chunk] = 0
            s1[start:start + chunk] = sims[:, 0]
    return best, s1, s2


def match_features(query: Features, reference: Features,
                   config: MatchConfig | None = None) -> Matches:
    """Match query descriptors to reference descriptors."""
    config = config or MatchConfig()
    if len(query) == 0 or len(reference) == 0:
        empty = np.zeros(0, np.intp)
        return Matches(empty, empty, np.zeros(0, np.float32))
    a = query.descriptors.astype(np.float32, copy=False)
    b = reference.descriptors.astype(np.float32, copy=False)
    nn01, s1, s2 = _best_two(a, b, config.chunk)
    keep = s1 >= config.min_similarity
    if config.ratio < 1.0:
        # ratio test on cosine distances: d1 < ratio · d2 with d = sqrt(2 − 2s)
        d1 = np.sqrt(np.maximum(2 - 2 * s1, 0))
        d2 = np.sqrt(np.maximum(2 - 2 * s2, 0))
        keep &= (d1 < config.ratio * d2) | ~np.isfinite(s2)
    if config.mutual:
        nn10, _, _ = _best_two(b, a, config.chunk)
        keep &= nn10[nn01] == np.arange(len(a))
    idx0 = np.nonzero(keep)[0]
    return Matches(idx0, nn01[idx0], s1[idx0].astype(np.float32))
