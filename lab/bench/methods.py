"""Feature methods behind one interface, all matched and verified the same way.

Every method turns an image (any dtype, (H, W) or (H, W, C)) and an optional valid-pixel mask
into ``models.types.Features`` (corner convention, L2-normalised float32 descriptors). Matching
is ``models.match.match_features`` (mutual NN + ratio 0.95 on cosine distance) for every method
except the LightGlue variants, which replace only the matcher; RANSAC is always
``models.homography.estimate_homography``. All methods see the same input: the grey image
percentile-stretched by ``models.preprocess.normalize`` (uint8 for OpenCV).

OpenCV keypoints are pixel-centre based (centre of pixel i at x = i): +0.5 converts them.
Binary descriptors (ORB 256 bits, AKAZE/MLDB 486 bits) are unpacked to ±1/√n floats, so
cosine similarity = 1 − 2·Hamming/n and the nearest neighbour by cosine is the nearest by
Hamming; the ratio test then acts on √Hamming (ratio 0.95 on √h ≈ 0.90 on h).
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from models.errors import ModelError
from models.keypoints import keep_valid as on_valid
from models.match import MatchConfig, Matches, match_features
from models.preprocess import normalize
from models.registry import MODELS
from models.runtime import LLFEModel, load_model
from models.types import Features

log = logging.getLogger(__name__)

OPENCV_METHODS = ("sift", "orb", "akaze")
PEER_METHODS = ("xfeat", "aliked", "aliked+lightglue")
MASK_ERODE_PX = 4


class Method(Protocol):
    """A feature extractor (+ matcher). ``name`` is unique in a run."""

    name: str
    family: str

    def extract(self, image: NDArray[np.generic], valid: NDArray[np.bool_] | None,
                max_keypoints: int) -> Features: ...

    def match(self, query: Features, reference: Features) -> Matches: ...


@dataclass(frozen=True)
class Skipped:
    """A requested method that cannot run, and why."""

    name: str
    reason: str


def grey_u8(image: NDArray[np.generic], valid: NDArray[np.bool_] | None) -> NDArray[np.uint8]:
    return np.round(normalize(image, valid) * 255).astype(np.uint8)


def eroded(valid: NDArray[np.bool_] | None, px: int = MASK_ERODE_PX) -> NDArray[np.bool_] | None:
    if valid is None:
        return None
    k = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    return cv2.erode(valid.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT,
                     borderValue=0).astype(bool)


def keep_valid(feats: Features, valid: NDArray[np.bool_] | None) -> Features:
    """Drop keypoints on or near invalid pixels (for extractors without a mask input)."""
    mask = eroded(valid)
    return feats if mask is None else on_valid(feats, mask)


def binary_to_float(desc: NDArray[np.uint8], nbits: int) -> NDArray[np.float32]:
    """Packed binary descriptors → ±1/√n float32 (unit norm)."""
    bits = np.unpackbits(desc, axis=1)[:, :nbits].astype(np.float32)
    return ((bits * 2 - 1) / np.sqrt(nbits)).astype(np.float32)


def l2n(desc: NDArray[np.floating]) -> NDArray[np.float32]:
    d = np.asarray(desc, np.float32)
    return (d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)).astype(np.float32)


class SharedMatcher:
    """Default ``match``: the project matcher with one config for every method."""

    match_config = MatchConfig()

    def match(self, query: Features, reference: Features) -> Matches:
        return match_features(query, reference, self.match_config)


def with_ratios(methods: Sequence[Method], configs: Sequence[MatchConfig]) -> list[Method]:
    """Methods using the shared matcher, once per matcher config (same extractor, so the
    features are computed once); with several configs the names get `` r=<ratio>``. Methods
    with their own matcher (LightGlue) are kept once."""
    out: list[Method] = []
    for m in methods:
        if not isinstance(m, SharedMatcher):
            out.append(m)
            continue
        for config in configs:
            clone = copy.copy(m)
            clone.match_config = config
            clone.extractor = getattr(m, "extractor", m.name)  # type: ignore[attr-defined]
            if len(configs) > 1:
                clone.name = f"{m.name} r={config.ratio:g}"
            out.append(clone)
    return out


def _akaze_factory() -> Any:
    """cv2 AKAZE constructor: core in OpenCV 4, ``xfeatures2d`` (contrib) in OpenCV 5."""
    if hasattr(cv2, "AKAZE_create"):
        return cv2.AKAZE_create
    xf = getattr(cv2, "xfeatures2d", None)
    if xf is not None and hasattr(xf, "AKAZE"):
        return xf.AKAZE.create
    raise ImportError(f"OpenCV {cv2.__version__} has no AKAZE: OpenCV 5 moved it to "
                      "opencv-contrib (cv2.xfeatures2d); install opencv-contrib-python-headless "
                      "of the same version instead of opencv-python-headless to enable it")


class OpenCVMethod(SharedMatcher):
    family = "opencv"

    def __init__(self, kind: str) -> None:
        if kind not in OPENCV_METHODS:
            raise ValueError(kind)
        self.name = kind
        self.kind = kind
        self._akaze: Any = _akaze_factory() if kind == "akaze" else None

    def _detector(self, k: int) -> cv2.Feature2D:
        if self.kind == "sift":
            return cv2.SIFT.create(nfeatures=k)
        if self.kind == "orb":
            return cv2.ORB.create(nfeatures=k)
        return self._akaze(threshold=1e-4)

    def extract(self, image: NDArray[np.generic], valid: NDArray[np.bool_] | None,
                max_keypoints: int) -> Features:
        grey = grey_u8(image, valid)
        size = (int(grey.shape[1]), int(grey.shape[0]))
        mask = eroded(valid)
        m8 = None if mask is None else mask.astype(np.uint8) * 255
        kps, desc = self._detector(max_keypoints).detectAndCompute(grey, m8)
        dim = {"sift": 128, "orb": 256, "akaze": 486}[self.kind]
        if not kps or desc is None:
            return Features.empty(dim, size)
        resp = np.array([kp.response for kp in kps], np.float32)
        order = np.argsort(-resp, kind="stable")[:max_keypoints]
        xy = np.array([kp.pt for kp in kps], np.float32)[order] + 0.5
        d = (l2n(np.asarray(desc, np.float32)[order]) if self.kind == "sift"
             else binary_to_float(np.asarray(desc, np.uint8)[order], dim))
        top = float(resp[order].max()) if resp.size else 1.0
        scores = (resp[order] / top if top > 0 else resp[order]).astype(np.float32)
        return Features(xy.astype(np.float32), scores, d, size)


class LLFEMethod(SharedMatcher):
    family = "irfix"

    def __init__(self, name: str, model: LLFEModel) -> None:
        self.name = name
        self.model = model

    def extract(self, image: NDArray[np.generic], valid: NDArray[np.bool_] | None,
                max_keypoints: int) -> Features:
        return self.model.extract(image, valid=valid, max_keypoints=max_keypoints)


def llfe_methods(names: Sequence[str], model_paths: Sequence[Path],
                 threads: int | None = None) -> tuple[list[Method], list[Skipped]]:
    """Registered models whose weights exist and load, plus extra ONNX files."""
    methods: list[Method] = []
    skipped: list[Skipped] = []

    def load(label: str, what: str) -> LLFEMethod:
        return LLFEMethod(label, load_model(what, threads=threads))

    for name in names:
        spec = MODELS[name]
        if not spec.path.is_file():
            skipped.append(Skipped(name, f"weights file {spec.path} does not exist"))
            continue
        try:
            methods.append(load(name, name))
        except ModelError as exc:
            skipped.append(Skipped(name, f"cannot load: {exc}"))
    used = {m.name for m in methods}
    for path in model_paths:
        label = f"llfe:{path.stem}"
        while label in used:
            label += "'"
        try:
            methods.append(load(label, str(path)))
            used.add(label)
        except ModelError as exc:
            skipped.append(Skipped(label, f"cannot load {path}: {exc}"))
    for s in skipped:
        log.warning("skipping %s: %s", s.name, s.reason)
    return methods, skipped
