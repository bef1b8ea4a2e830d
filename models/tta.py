"""Test-time augmentation of the detector heatmap over the dihedral group (flips, transposes).

The stride-2 ``llfe-fast`` detector is not exactly covariant: under a flip, about a fifth of
its peaks move by more than 1.5 px and the rest jitter by ≈0.33 px (docs/BENCHMARKS.md,
session 9), a random error, not a bias. Averaging the heatmaps of the image's flipped (and
transposed) copies, each mapped back onto the image, is an ensemble of ``n`` detectors that
share the weights: peaks that every copy agrees on survive and their positions average out.
The descriptors are *not* averaged — they are not flip-invariant — they come from the
unaugmented pass, so features made with and without augmentation live in the same descriptor
space and can be matched against each other (a cache indexed with ``n = 8`` serves frames
extracted with ``n = 1``; see ``comparable_preprocessing``).

``n`` is how many of the eight group elements are used, in this order: identity; + the
horizontal flip (2); + the vertical flip and the 180° turn (4); + the transpose composed with
each of those (8). Each costs one more network pass.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
from numpy.typing import NDArray

TTA_CHOICES = (1, 2, 4, 8)
NO_TTA = 1
TTA_KEY = "heatmap_tta"  # its name in ``LLFEModel.preprocessing``

Array = NDArray[np.float32]
_FLIPS: tuple[Callable[[Array], Array], ...] = (
    lambda a: a,
    lambda a: a[:, ::-1],
    lambda a: a[::-1, :],
    lambda a: a[::-1, ::-1],
)


def check_tta(n: int) -> int:
    """``n`` if it is one of ``TTA_CHOICES``, else ``ValueError`` naming them."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) not in TTA_CHOICES:
        raise ValueError(f"heatmap TTA must be one of {list(TTA_CHOICES)} (copies averaged), "
                         f"got {n!r}")
    return int(n)


def transforms(n: int) -> list[tuple[Callable[[Array], Array], Callable[[Array], Array]]]:
    """The first ``n`` (forward, inverse) pairs of the dihedral group on (H, W) arrays; the
    first is the identity. A forward transform may swap H and W; its inverse swaps back."""
    pairs: list[tuple[Callable[[Array], Array], Callable[[Array], Array]]] = []
    for k in range(check_tta(n)):
        flip = _FLIPS[k % 4]
        pairs.append((flip, flip) if k < 4 else _transposed(flip))  # flips are involutions
    return pairs


def _transposed(flip: Callable[[Array], Array],
                ) -> tuple[Callable[[Array], Array], Callable[[Array], Array]]:
    """(flip ∘ transpose, its inverse transpose ∘ flip)."""
    return (lambda a: flip(a.T)), (lambda b: flip(b).T)


def average_heatmap(heatmap_of: Callable[[Array], Array], image01: Array, first: Array,
                    n: int) -> Array:
    """Mean of ``first`` (the heatmap of ``image01``, already computed) and the heatmaps of
    the other ``n − 1`` transformed copies, each mapped back; (H, W) float32."""
    if check_tta(n) == NO_TTA:
        return first
    total = np.asarray(first, np.float64).copy()
    for forward, inverse in transforms(n)[1:]:
        total += inverse(heatmap_of(np.ascontiguousarray(forward(image01))))
    return (total / n).astype(np.float32)


def comparable_preprocessing(settings: Mapping[str, object]) -> dict[str, object]:
    """Extractor settings without the heatmap augmentation, which only moves keypoints: two
    feature sets whose settings agree here can be matched against each other."""
    return {k: v for k, v in settings.items() if k != TTA_KEY}
