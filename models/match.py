"""Descriptor matching: mutual nearest neighbours on cosine similarity, optional ratio test.

The ratio test compares the best similarity with the second best, and the mutual check asks
that the best reference keypoint's best query be the query itself. Two similarities closer
than ``SIMILARITY_TIE`` are one value up to float32 rounding: the ratio test treats such a
best and second best as a tie and rejects the match (two equally good candidates).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.types import Features

SIMILARITY_TIE = 1e-5
"""Similarities this close count as equal in the ratio test. A float32 dot product of two
D-dimensional unit vectors is rounded by at most about D·u (u = 2⁻²⁴ ≈ 6e-8, half the float32
epsilon): 7.6e-6 for D = 128, and the pairwise / blocked sums of BLAS stay well below that
bound for every descriptor size in use. Identical descriptors can thus score 1.0 against one
copy and 0.99999994 against the other, depending on the summation order; genuinely distinct
descriptors differ by far more (a ratio of 0.95 already needs a similarity gap of 1e-4 near
1.0)."""


@dataclass(frozen=True)
class MatchConfig:
    """Matching settings. ``ratio`` ≥ 1 disables the ratio test."""

    mutual: bool = True
    ratio: float = 0.95
    min_similarity: float = 0.0
    chunk: int = 256  # similarity rows at a time (10 MB against 10⁴ reference keypoints)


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


def _scan(a: NDArray[np.float32], b: NDArray[np.float32], chunk: int,
          ) -> tuple[NDArray[np.intp], NDArray[np.float32], NDArray[np.float32],
                     NDArray[np.float32]]:
    """One chunked pass over the similarity matrix a @ b.T.

    Returns, per row of ``a``, the best column, its similarity and the second-best similarity
    (−inf when b has no other candidate), and per column of ``b`` its best similarity (for
    the mutual check). Only contiguous row reductions and an axis-0 maximum touch the matrix:
    an ``argmax`` down its columns is several times slower on a C-ordered array.
    """
    n, m = len(a), len(b)
    best = np.zeros(n, np.intp)
    s1 = np.empty(n, np.float32)
    s2 = np.full(n, -np.inf, np.float32)
    col_best = np.full(m, -np.inf, np.float32)
    for start in range(0, n, chunk):
        sims = np.asarray(a[start:start + chunk] @ b.T, np.float32)
        rows = np.arange(sims.shape[0])
        j = np.argmax(sims, axis=1)
        top = sims[rows, j]
        best[start:start + len(rows)], s1[start:start + len(rows)] = j, top
        np.maximum(col_best, sims.max(axis=0), out=col_best)
        if m > 1:
            sims[rows, j] = -np.inf
            s2[start:start + len(rows)] = sims.max(axis=1)
    return best, s1, s2, col_best


def _mutual(nn01: NDArray[np.intp], s1: NDArray[np.float32],
            col_best: NDArray[np.float32]) -> NDArray[np.bool_]:
    """Rows whose best column has them as its best row: the column's maximum is the row's
    similarity, and among rows tied at that maximum the first one (``argmax``'s choice)."""
    cand = np.nonzero(s1 >= col_best[nn01])[0]
    _, first = np.unique(nn01[cand], return_index=True)
    keep = np.zeros(len(nn01), bool)
    keep[cand[first]] = True
    return keep


class MatchScan:
    """``match_features`` over the query's rows a prefix at a time, for query features in
    order of strength (as the extractors return them): ``matches(k)`` gives the matches of
    the first ``k`` query keypoints (the ratio test and the mutual check among those rows),
    scanning only the rows not scanned yet, so ``matches(k)`` and then ``matches(len(query))``
    cost one pass, and the latter equals ``match_features``."""

    def __init__(self, query: Features, reference: Features,
                 config: MatchConfig | None = None) -> None:
        self.config = config or MatchConfig()
        self._a = query.descriptors.astype(np.float32, copy=False)
        self._b = reference.descriptors.astype(np.float32, copy=False)
        n, m = len(query), len(reference)
        self._best = np.zeros(n, np.intp)
        self._s1 = np.full(n, -np.inf, np.float32)
        self._s2 = np.full(n, -np.inf, np.float32)
        self._col_best = np.full(m, -np.inf, np.float32)
        self.scanned = 0

    def matches(self, rows: int) -> Matches:
        """Matches of the first ``rows`` query keypoints (never fewer than already scanned)."""
        rows = min(rows, len(self._a))
        if rows < self.scanned:
            raise ValueError(f"{self.scanned} rows are scanned already; cannot match {rows}")
        if len(self._a) == 0 or len(self._b) == 0:
            empty = np.zeros(0, np.intp)
            return Matches(empty, empty, np.zeros(0, np.float32))
        if rows > self.scanned:
            lo = self.scanned
            best, s1, s2, col_best = _scan(self._a[lo:rows], self._b, self.config.chunk)
            self._best[lo:rows], self._s1[lo:rows], self._s2[lo:rows] = best, s1, s2
            np.maximum(self._col_best, col_best, out=self._col_best)
            self.scanned = rows
        return _select(self._best[:rows], self._s1[:rows], self._s2[:rows], self._col_best,
                       self.config)


def _select(nn01: NDArray[np.intp], s1: NDArray[np.float32], s2: NDArray[np.float32],
            col_best: NDArray[np.float32], config: MatchConfig) -> Matches:
    """The matches that pass the similarity floor, the ratio test and the mutual check."""
    keep = s1 >= config.min_similarity
    if config.ratio < 1.0:
        # a second best within rounding of the best is a tie: equal distances, rejected
        s2 = np.where(s1 - s2 <= SIMILARITY_TIE, s1, s2)
        # ratio test on cosine distances: d1 < ratio · d2 with d = sqrt(2 − 2s)
        d1 = np.sqrt(np.maximum(2 - 2 * s1, 0))
        d2 = np.sqrt(np.maximum(2 - 2 * s2, 0))
        keep &= (d1 < config.ratio * d2) | ~np.isfinite(s2)
    if config.mutual:
        keep &= _mutual(nn01, s1, col_best)
    idx0 = np.nonzero(keep)[0]
    return Matches(idx0, nn01[idx0], s1[idx0].astype(np.float32))


def match_features(query: Features, reference: Features,
                   config: MatchConfig | None = None) -> Matches:
    """Match query descriptors to reference descriptors (one pass over the similarities)."""
    return MatchScan(query, reference, config).matches(len(query))
