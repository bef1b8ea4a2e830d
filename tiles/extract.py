"""Feature extraction on reference tiles: the extractor protocol, a SIFT baseline, masking.

The index builder takes any ``FeatureExtractor`` (``models.runtime.LLFEModel`` in production,
``SiftExtractor`` as a classical baseline and in tests).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np
from numpy.typing import NDArray

from models.keypoints import keep_valid
from models.multiscale import SINGLE_SCALE
from models.preprocess import normalize
from models.tta import NO_TTA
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


@runtime_checkable
class DenseFeatureExtractor(FeatureExtractor, Protocol):
    """An extractor that can also keep its dense descriptor map (``Features.dense``), for
    the subpixel step of the refinement pass (``models.subpixel``)."""

    def extract_dense(self, image: NDArray[Any], *, valid: NDArray[np.bool_] | None = None,
                      max_keypoints: int = 2048) -> Features: ...


@runtime_checkable
class ScaleSetExtractor(FeatureExtractor, Protocol):
    """An extractor that may describe keypoints at several scales (``Features.scale_set``)
    and can make twins that describe at scale 1 only, or at other scales."""

    def without_scale_sets(self) -> FeatureExtractor: ...

    def with_descriptor_scales(self, scales: Sequence[float]) -> FeatureExtractor: ...


@dataclass(frozen=True)
class ExtractionSettings:
    """Per-tile extraction parameters (part of the cache key)."""

    max_keypoints: int = 2048
    score_threshold: float = 0.0
    mask_erosion_px: int = 4

    def as_dict(self) -> dict[str, object]:
        return {"max_keypoints": self.max_keypoints, "score_threshold": self.score_threshold,
                "mask_erosion_px": self.mask_erosion_px}


def erode_mask(valid: NDArray[np.bool_], radius_px: int) -> NDArray[np.bool_]:
    """Valid mask shrunk by ``radius_px`` so no keypoint sees a nodata edge."""
    if radius_px <= 0 or valid.all() or not valid.any():
        return valid
    kernel = np.ones((2 * radius_px + 1, 2 * radius_px + 1), np.uint8)
    out = cv2.erode(valid.astype(np.uint8), kernel, borderType=cv2.BORDER_REPLICATE)
    return out.astype(bool)


def extract_patch(extractor: FeatureExtractor, patch: RasterPatch,
                  settings: ExtractionSettings) -> Features:
    """Features of one reference patch, none on (or next to) nodata."""
    size = (patch.width, patch.height)
    valid = erode_mask(patch.valid, settings.mask_erosion_px)
    if not valid.any():
        return Features.empty(extractor.descriptor_dim, size)
    features = extractor.extract(patch.pixels, valid=valid,
                                 max_keypoints=settings.max_keypoints,
                                 score_threshold=settings.score_threshold)
    return keep_valid(features, valid)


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


def load_extractor(name: str, threads: int = 0, scales: Sequence[float] = SINGLE_SCALE,
                   heatmap_tta: int = NO_TTA,
                   descriptor_scales: Sequence[float] = SINGLE_SCALE) -> FeatureExtractor:
    """``sift`` → the OpenCV baseline; anything else → ``models.runtime.load_model(name)``
    with ``threads`` (0: all cores), multi-scale ``scales`` and scale-set
    ``descriptor_scales`` (``models.multiscale``) and ``heatmap_tta`` (``models.tta``). SIFT
    has its own scale space and no heatmap, so it takes none of them: ``ValueError``."""
    if name.lower() == "sift":
        if tuple(scales) != SINGLE_SCALE:
            raise ValueError("extract scales apply to LLFE models only, not to 'sift'")
        if heatmap_tta != NO_TTA:
            raise ValueError("heatmap TTA applies to LLFE models only, not to 'sift'")
        if tuple(descriptor_scales) != SINGLE_SCALE:
            raise ValueError("descriptor scales apply to LLFE models only, not to 'sift'")
        return SiftExtractor()
    from models.runtime import load_model

    model: FeatureExtractor = load_model(name, threads=threads or None, scales=scales,
                                         heatmap_tta=heatmap_tta,
                                         descriptor_scales=descriptor_scales)
    return model


def frame_extractor(indexed: FeatureExtractor, descriptor_scales: Sequence[float],
                    ) -> FeatureExtractor:
    """The extractor for frames matched against caches built by ``indexed``: its twin on the
    same session describing at ``descriptor_scales`` (e.g. once, against a scale-set cache).
    ``ValueError`` for other than (1,) when ``indexed`` has no scale sets (SIFT)."""
    if isinstance(indexed, ScaleSetExtractor):
        return indexed.with_descriptor_scales(descriptor_scales)
    if tuple(descriptor_scales) != SINGLE_SCALE:
        raise ValueError(f"descriptor scales apply to LLFE models only, not to {indexed.name!r}")
    return indexed
