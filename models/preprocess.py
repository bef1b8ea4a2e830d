"""Image → single-channel network input, shared by training and inference.

RGB(A) references become grey (Rec. 601 luma); 8/16-bit or float IR frames and grey images are
stretched robustly between the ``low``/``high`` percentiles of their *valid* pixels to [0, 1].
The same function runs during training, tile indexing and frame localization, so the model
always sees the same input distribution.
"""

from __future__ import annotations

import math
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from models.errors import ImageInputError

LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)
DEFAULT_PERCENTILES = (1.0, 99.0)


def to_grey(image: NDArray[np.generic]) -> NDArray[np.float32]:
    """(H, W) or (H, W, C) array of any numeric dtype → (H, W) float32, not rescaled.

    C = 3 or 4 is treated as RGB(A) (alpha ignored), C = 2 as grey + alpha; other band counts
    use the mean of the bands.
    """
    arr = np.asarray(image)
    if arr.ndim == 2:
        return arr.astype(np.float32, copy=False)
    if arr.ndim != 3 or arr.shape[2] == 0:
        raise ImageInputError(f"expected an (H, W) or (H, W, C) image, got shape {arr.shape}")
    channels = arr.shape[2]
    if channels == 1:
        return arr[:, :, 0].astype(np.float32)
    if channels == 2:
        return arr[:, :, 0].astype(np.float32)
    if channels in (3, 4):
        return (arr[:, :, :3].astype(np.float32) @ LUMA).astype(np.float32)
    return arr.astype(np.float32).mean(axis=2)


def percentiles_of(values: NDArray[np.generic], q: tuple[float, float]) -> tuple[float, float]:
    """``np.percentile(values, q)`` (linear interpolation between order statistics); for 8- and
    16-bit integers from a histogram, which gives the same order statistics without a sort."""
    if (values.dtype.kind not in "ui" or values.itemsize > 2 or values.size == 0
            or (values.dtype.kind == "i" and int(values.min()) < 0)):
        low, high = np.percentile(cast("NDArray[np.floating[Any]]", values), q)
        return float(low), float(high)
    cumulative = np.cumsum(np.bincount(values.astype(np.intp)))
    out = []
    for p in q:
        pos = p / 100.0 * (values.size - 1)
        below, above = math.floor(pos), math.ceil(pos)
        v0, v1 = np.searchsorted(cumulative, [below, above], side="right")
        out.append(float(v0) + (float(v1) - float(v0)) * (pos - below))
    return out[0], out[1]


def normalize(
    image: NDArray[np.generic],
    valid: NDArray[np.bool_] | None = None,
    percentiles: tuple[float, float] = DEFAULT_PERCENTILES,
) -> NDArray[np.float32]:
    """Image → (H, W) float32 in [0, 1] by a percentile stretch over the valid pixels.

    Args:
        image: (H, W) or (H, W, C) array, uint8, uint16, any int or float dtype.
        valid: optional (H, W) bool mask of pixels with data; invalid pixels become 0.
        percentiles: (low, high) percentiles mapped to 0 and 1.

    Non-finite values count as invalid. A constant image maps to all zeros.
    """
    grey = to_grey(image)
    mask = np.isfinite(grey)
    if valid is not None:
        if valid.shape != grey.shape:
            raise ImageInputError(f"mask shape {valid.shape} != image shape {grey.shape}")
        mask &= valid.astype(bool)
    out = np.zeros(grey.shape, np.float32)
    every = bool(mask.all())  # no mask indexing then (the same values, faster)
    if not every and not mask.any():
        return out
    raw = np.asarray(image)
    source = raw if raw.ndim == 2 and raw.dtype.kind in "ui" and raw.itemsize <= 2 else grey
    values = source.reshape(-1) if every else source[mask]
    if values.size > 200_000:  # percentiles of a strided sample are plenty and much faster
        values = values[:: values.size // 200_000]
    low, high = percentiles_of(values, percentiles)
    if not high > low:
        return out
    if every:
        return np.clip((grey - low) / (high - low), 0.0, 1.0).astype(np.float32)
    out[mask] = np.clip((grey[mask] - low) / (high - low), 0.0, 1.0)
    return out
