"""Feature extraction on reference tiles: the extractor protocol, a SIFT baseline, masking.

The index builder takes any ``FeatureExtractor`` (``models.runtime.LLFEModel`` in production,
``SiftExtractor`` as a classical baseline and in tests).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np
from numpy.typing import NDArray

from models.keypoints import keep_valid
from models.preprocess import normalize
from models.types import Features
from tiles.raster import RasterPatch


@runtime_checkable
class FeatureExtractor(Protocol):
    """What the index builder needs from a feature model."""

    @property
    def name(self) -> str: ...

    @property
    def sha256(self) -> str: ...

    @property
    def descriptor_dim(self) -> int: ...

    @property
    def preprocessing(self) -> Mapping[str, object]: ...

    def extract(self, image: NDArray[Any], *, valid: NDArray[np.bool_] | None = None,
                max_keypoints: int = 2048, score_threshold: float = 0.0) -> Features: ...


@dataclass(frozen=True)
class ExtractionSettings:
    """Per-tile extraction parameters (part of the cache key)."""

    max_keypoints: int = 2048
    score_threshold: float = 0.0
    mask_erosion_px: int = 4

    def as_dict(self) -> dict[str, object]:
        return {"max_keypoints": self.max_keypoints, "score_threshold": self.score_threshold,
                "mask_erosion_px": self.mask_erosion_px, "window": "data"}


def erode_mask(valid: NDArray[np.bool_], radius_px: int) -> NDArray[np.bool_]:
    """Valid mask shrunk by ``radius_px`` so no keypoint sees a nodata edge."""
    if radius_px <= 0 or valid.all() or not valid.any():
        return valid
    kernel = np.ones((2 * radius_px + 1, 2 * radius_px + 1), np.uint8)
    out = cv2.erode(valid.astype(np.uint8), kernel, borderType=cv2.BORDER_REPLICATE)
    return out.astype(bool)


MIN_CROP_PX = 32  # a cropped patch is never narrower than this (the extractors' minimum is 16)


def data_window(valid: NDArray[np.bool_], min_side_px: int = MIN_CROP_PX,
                ) -> tuple[int, int, int, int]:
    """(row0, row1, col0, col1): the bounding box of ``valid``'s True pixels, widened where
    needed to ``min_side_px`` within the array (the whole array when nothing is valid)."""
    h, w = valid.shape
    rows, cols = np.flatnonzero(valid.any(axis=1)), np.flatnonzero(valid.any(axis=0))
    if rows.size == 0:
        return 0, h, 0, w

    def widen(lo: int, hi: int, size: int) -> tuple[int, int]:
        grow = max(min(min_side_px, size) - (hi - lo), 0)
        lo = max(lo - grow // 2, 0)
        return lo, max(hi, min(lo + min(min_side_px, size), size))

    r0, r1 = widen(int(rows[0]), int(rows[-1]) + 1, h)
    c0, c1 = widen(int(cols[0]), int(cols[-1]) + 1, w)
    return r0, r1, c0, c1


def extract_patch(extractor: FeatureExtractor, patch: RasterPatch,
                  settings: ExtractionSettings) -> Features:
    """Features of one reference patch, none on (or next to) nodata. The extractor sees only
    the bounding box of the patch's data (an edge tile's or a collar's nodata costs
    nothing); keypoints are in the patch's pixels."""
    size = (patch.width, patch.height)
    valid = erode_mask(patch.valid, settings.mask_erosion_px)
    if not valid.any():
        return Features.empty(extractor.descriptor_dim, size)
    r0, r1, c0, c1 = data_window(patch.valid)
    features = extractor.extract(patch.pixels[r0:r1, c0:c1], valid=valid[r0:r1, c0:c1],
                                 max_keypoints=settings.max_keypoints,
                                 score_threshold=settings.score_threshold)
    features = keep_valid(features, valid[r0:r1, c0:c1])
    return Features(features.xy + np.array([c0, r0], np.float32), features.scores,
                    features.descriptors, size)


class SiftExtractor:
    """OpenCV SIFT behind the ``FeatureExtractor`` protocol (baseline, fast tests).

    Input goes through ``models.preprocess.normalize`` like LLFE's; descriptors are
    L2-normalised; scores are the detector responses squashed to [0, 1].
    """

    name = "sift"
    descriptor_dim = 128

    def __init__(self, contrast_threshold: float = 0.02) -> None:
        self.contrast_threshold = contrast_threshold

    @property
    def sha256(self) -> str:
        text = f"opencv-sift {cv2.__version__} contrast={self.contrast_threshold}"
        return hashlib.sha256(text.encode()).hexdigest()

    @property
    def preprocessing(self) -> Mapping[str, object]:
        return {"normalize": "models.preprocess.normalize", "percentiles": [1.0, 99.0]}

    def extract(self, image: NDArray[Any], *, valid: NDArray[np.bool_] | None = None,
                max_keypoints: int = 2048, score_threshold: float = 0.0) -> Features:
        grey = normalize(image, valid)
        h, w = grey.shape
        mask = None if valid is None else valid.astype(np.uint8) * 255
        sift = cv2.SIFT_create(nfeatures=max_keypoints,  # type: ignore[attr-defined]
                               contrastThreshold=self.contrast_threshold)
        kps, desc = sift.detectAndCompute((grey * 255).astype(np.uint8), mask)
        if not kps or desc is None:
            return Features.empty(self.descriptor_dim, (w, h))
        xy = np.array([k.pt for k in kps], np.float32) + 0.5  # OpenCV: origin at pixel centre
        scores = 1.0 - np.exp(-np.array([k.response for k in kps], np.float32) / 0.02)
        desc = desc.astype(np.float32)
        desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
        order = np.argsort(-scores, kind="stable")
        order = order[scores[order] >= score_threshold][:max_keypoints]
        return Features(xy[order], scores[order].astype(np.float32), desc[order], (w, h))


def load_extractor(name: str, threads: int = 0) -> FeatureExtractor:
    """``sift`` → the OpenCV baseline; anything else → ``models.runtime.load_model(name)``
    with ``threads`` (0: all cores). Either way numpy's BLAS gets one thread
    (``models.runtime.limit_blas_threads``)."""
    from models.runtime import limit_blas_threads, load_model

    if name.lower() == "sift":
        limit_blas_threads()
        return SiftExtractor()

    model: FeatureExtractor = load_model(name, threads=threads or None)
    return model
