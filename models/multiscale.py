"""Multi-scale extraction: the network run on resized copies of an image, keypoints mapped
back and merged (as in R2D2 / D2-Net's multi-scale inference).

Why: ``llfe-fast`` runs its backbone at half resolution, so its heatmap peaks sit on a 2 px
grid and one network pass sees one scale. An upsampled copy (×√2, ×2) gives finer keypoint
positions; a downsampled one (×1/√2) lets a keypoint match its partner in an image that is
magnified or tilted. Everything here is pure numpy/OpenCV; ``models.runtime`` calls it.

Scale-set descriptors (``descriptor_scales`` of ``models.runtime.LLFEModel``) are the
other way to use the copies: the
keypoints come from one pass at the image's own size, and each is described again on the
resized copies (``Features.scale_set``). The matcher compares two keypoints by their best
pair of descriptions at neighbouring scales (``models.match``), so there is one keypoint per
place — no twins for the ratio test — and a keypoint still matches its partner in an image
zoomed by up to 2×. Chosen on the validation split over merged ``multi`` (docs/BENCHMARKS.md,
session 13). Each copy's heatmap also relocalises the keypoints (``ScaleDescriptors.xy``), and
``models.match.matched_points`` places a match by the largest copies at its relative scale:
the detector's single pass is not scale covariant, this brings back the precision SIFT gets
from its own scale (session 14).

Coordinates: pixel-corner convention (``models.types.Features``), so a point x in a copy
resized from W to w px wide is x · W / w in the original.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from models.rotation import resize_image
from models.types import Features

SINGLE_SCALE: tuple[float, ...] = (1.0,)
"""The default: one pass at the image's own size."""
SCALE_PRESETS: dict[str, tuple[float, ...]] = {
    "single": SINGLE_SCALE,
    "multi": (1.41, 1.0),
    "fine": (2.0, 1.41, 1.0),
}
"""Named scale sets (``--extract-scales multi``). ``multi`` was chosen on the validation split
(training cities) among five sets as the best RGB↔RGB MMA@3 / homography accuracy for its
cost; docs/BENCHMARKS.md has the accuracy and cost of each."""
MIN_SCALE, MAX_SCALE = 0.25, 2.0  # above 2 the copy of a large image gets too big
DESCRIPTOR_SCALE_PRESETS: dict[str, tuple[float, ...]] = {
    "single": SINGLE_SCALE,
    "set2": (0.71, 1.0),
    "set3": (0.71, 1.0, 1.41),
}
"""Named descriptor-scale sets (``--descriptor-scales set3``): ``single`` is plain
descriptors; ``set2`` describes every keypoint at 0.71 and 1 (relative zooms 0.71–1.41 when
both images are so described), ``set3`` also at 1.41."""


def check_scales(scales: Sequence[float]) -> tuple[float, ...]:
    """Validated scale factors, in the given order; raises ``ValueError`` naming the problem."""
    out = tuple(float(s) for s in scales)
    if not out:
        raise ValueError("scales must name at least one factor")
    for s in out:
        if not (math.isfinite(s) and MIN_SCALE <= s <= MAX_SCALE):
            raise ValueError(f"scale factors must lie in [{MIN_SCALE}, {MAX_SCALE}], got {s}")
    if len(set(out)) != len(out):
        raise ValueError(f"scale factors must be distinct, got {list(out)}")
    return out


def _parse(text: str, presets: dict[str, tuple[float, ...]], what: str,
           check: Callable[[Sequence[float]], tuple[float, ...]]) -> tuple[float, ...]:
    """A preset name in ``presets`` or comma-separated factors validated by ``check``."""
    name = text.strip().lower()
    if name in presets:
        return presets[name]
    try:
        values = [float(v) for v in name.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{what} must be one of {sorted(presets)} or comma-separated "
                         f"numbers, got {text!r}") from None
    return check(values)


def parse_scales(text: str) -> tuple[float, ...]:
    """A preset name (``SCALE_PRESETS``) or comma-separated factors, e.g. ``"1.41,1,0.71"``."""
    return _parse(text, SCALE_PRESETS, "scales", check_scales)


def scales_label(scales: Sequence[float],
                 presets: dict[str, tuple[float, ...]] = SCALE_PRESETS) -> str:
    """The name of ``scales`` in ``presets``, else its factors joined by commas."""
    for name, preset in presets.items():
        if tuple(scales) == preset:
            return name
    return ",".join(f"{s:g}" for s in scales)


def check_descriptor_scales(scales: Sequence[float]) -> tuple[float, ...]:
    """Validated descriptor scales, sorted increasing; one must be 1 (the keypoints'
    own pass). Raises ``ValueError`` naming the problem."""
    out = tuple(sorted(check_scales(scales)))
    if 1.0 not in out:
        raise ValueError(f"descriptor scales must include 1 (the detection pass), got {list(out)}")
    return out


def check_extraction(scales: Sequence[float], descriptor_scales: Sequence[float],
                     ) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Validated extraction ``scales`` and ``descriptor_scales``; ``ValueError`` when either is
    invalid or both are multi-scale (merged copies and scale sets do not combine)."""
    out = check_scales(scales), check_descriptor_scales(descriptor_scales)
    if out[0] != SINGLE_SCALE and out[1] != SINGLE_SCALE:
        raise ValueError("multi-scale extraction and scale-set descriptors do not combine: "
                         "choose one")
    return out


def check_frame_scales(frames: Sequence[float], described: Sequence[float],
                       ) -> tuple[float, ...]:
    """Validated frame descriptor scales: a scale set (``check_descriptor_scales``) within
    ``described``, the scales the references are described at; ``ValueError`` naming the
    scales that are not."""
    out = check_descriptor_scales(frames)
    extra = sorted(set(out) - set(described))
    if extra:
        raise ValueError(f"frame descriptor scales {list(out)} are not a subset of the "
                         f"references' {list(described)}: that set does not have {extra}; "
                         f"give a subset of it that includes 1")
    return out


def parse_descriptor_scales(text: str) -> tuple[float, ...]:
    """A preset name (``DESCRIPTOR_SCALE_PRESETS``) or comma-separated factors including 1."""
    return _parse(text, DESCRIPTOR_SCALE_PRESETS, "descriptor scales", check_descriptor_scales)


def resize_input(image01: NDArray[np.float32], valid: NDArray[np.bool_] | None,
                 scale: float) -> tuple[NDArray[np.float32], NDArray[np.bool_] | None]:
    """A normalised (H, W) image and its valid mask resized by ``scale``: area averaging
    when shrinking, bilinear when enlarging; a pixel of the copy is valid only when all the
    source pixels it covers are (so no keypoint of the copy sits on nodata)."""
    img = np.asarray(resize_image(image01, scale)[0], np.float32)
    if valid is None:
        return img, None
    frac = np.asarray(resize_image(valid.astype(np.float32), scale)[0], np.float32)
    return img, frac >= 0.999


def to_original(features: Features, image_size: tuple[int, int]) -> Features:
    """Features of a resized copy expressed in the original image of ``image_size`` (W, H)
    (the dense map, which describes the copy, is dropped)."""
    sx = image_size[0] / features.image_size[0]
    sy = image_size[1] / features.image_size[1]
    xy = (features.xy * np.array([sx, sy], np.float32)).astype(np.float32)
    return Features(xy, features.scores, features.descriptors, image_size)


def merge(parts: Sequence[Features], image_size: tuple[int, int], max_keypoints: int,
          descriptor_dim: int) -> Features:
    """The union of per-scale features (already in original coordinates), best
    ``max_keypoints`` by score; ties keep the order of ``parts``."""
    parts = [p for p in parts if len(p)]
    if not parts:
        return Features.empty(descriptor_dim, image_size)
    scores = np.concatenate([p.scores for p in parts])
    order = np.argsort(-scores, kind="stable")[:max_keypoints]
    return Features(np.concatenate([p.xy for p in parts])[order], scores[order],
                    np.concatenate([p.descriptors for p in parts])[order], image_size)

