"""Inference on onnxruntime: an explicit loader that checks the weights' sha256.

Usage::

    model = load_model("llfe-fast-fr")       # or a path to an .onnx file
    feats = model.extract(image, max_keypoints=2048)

``load_model`` never downloads anything; a name must be in ``models.registry.MODELS``.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Iterator
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from models.errors import ImageInputError, ModelIntegrityError, ModelNotFoundError
from models.keypoints import DetectorConfig, detect
from models.preprocess import DEFAULT_PERCENTILES, normalize
from models.registry import DEFAULT_MODEL, MODELS
from models.types import Features

log = logging.getLogger(__name__)
MIN_SIDE_PX = 16
WINDOW_PX = 768  # larger images are processed in windows (bounded memory)
MARGIN_PX = 48  # ≥ half the receptive field: window cores see full context
PAD_MULTIPLE = 2  # the strided configuration's stem: inputs are padded to even sides


def file_sha256(path: Path) -> str:
    """Hex sha256 of a file, read in 1 MiB chunks."""
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _window_boxes(height: int, width: int) -> Iterator[tuple[int, int, int, int, int, int]]:
    """Windows of a large (H, W) image: (y0, x0) the core's origin (cores of ``WINDOW_PX``
    tile the image) and (ya, yb, xa, xb) the extent with its ``MARGIN_PX`` context."""
    for y0 in range(0, height, WINDOW_PX):
        for x0 in range(0, width, WINDOW_PX):
            yield (y0, x0, max(0, y0 - MARGIN_PX), min(height, y0 + WINDOW_PX + MARGIN_PX),
                   max(0, x0 - MARGIN_PX), min(width, x0 + WINDOW_PX + MARGIN_PX))


def _pad_even(image01: NDArray[np.float32]) -> NDArray[np.float32]:
    """``image01`` with its last row/column replicated to sides that are multiples of
    ``PAD_MULTIPLE`` (see ``LLFEModel._detect``)."""
    height, width = image01.shape
    pad_y, pad_x = (-height) % PAD_MULTIPLE, (-width) % PAD_MULTIPLE
    if not (pad_y or pad_x):
        return image01
    return np.pad(image01, ((0, pad_y), (0, pad_x)), mode="edge")


class LLFEModel:
    """An LLFE network on onnxruntime plus the NMS/softargmax post-processing."""

    def __init__(self, session: ort.InferenceSession, name: str, sha256: str,
                 detector: DetectorConfig | None = None) -> None:
        self._session = session
        self.name = name
        self.sha256 = sha256
        self.detector = detector or DetectorConfig()
        self._input = session.get_inputs()[0].name
        desc, _ = self.dense(np.zeros((MIN_SIDE_PX, MIN_SIDE_PX), np.float32))
        self.descriptor_dim = int(desc.shape[0])

    @property
    def preprocessing(self) -> dict[str, object]:
        """Settings that change the features: part of any feature-cache key."""
        return {"grey": "rec601", "percentiles": list(DEFAULT_PERCENTILES),
                "detector": asdict(self.detector), "pad_multiple": PAD_MULTIPLE}

    def dense(self, image01: NDArray[np.float32]) -> tuple[NDArray[np.float32],
                                                           NDArray[np.float32]]:
        """Dense outputs for a normalised (H, W) image: descriptors (D, H, W), heatmap (H, W)."""
        tensor = np.ascontiguousarray(image01[None, None], dtype=np.float32)
        desc, heat = self._session.run(None, {self._input: tensor})
        return desc[0], heat[0, 0]

    def extract(self, image: NDArray[np.generic], *, valid: NDArray[np.bool_] | None = None,
                max_keypoints: int | None = None,
                score_threshold: float | None = None) -> Features:
        """Keypoints and descriptors of a raw image (H, W) or (H, W, C), any numeric dtype.

        ``valid`` (H, W) marks pixels with data: no keypoint is placed on or next to nodata.
        """
        arr = np.asarray(image)
        if arr.ndim not in (2, 3) or min(arr.shape[:2]) < MIN_SIDE_PX:
            raise ImageInputError(
                f"image must be (H, W[, C]) with sides >= {MIN_SIDE_PX} px, got {arr.shape}")
        config = self.detector
        if max_keypoints is not None:
            config = replace(config, max_keypoints=int(max_keypoints))
        if score_threshold is not None:
            config = replace(config, score_threshold=float(score_threshold))
        image01 = normalize(arr, valid)
        height, width = image01.shape
        if max(height, width) <= WINDOW_PX + 2 * MARGIN_PX:
            return self._detect(image01, valid, config)
        return self._extract_windows(image01, valid, config)

    def _detect(self, image01: NDArray[np.float32], valid: NDArray[np.bool_] | None,
                config: DetectorConfig) -> Features:
        """Dense outputs and keypoints of one (H, W) piece, padded to sides that are a
        multiple of ``PAD_MULTIPLE``: with a stride-2 stem an odd side makes the network's
        upsampling stretch the output by (⌈W/2⌉·2)/W, misplacing keypoints by up to ½ px
        across the image. The padding (edge replicated) is masked out of detection."""
        height, width = image01.shape
        image01 = _pad_even(image01)
        pad_y, pad_x = image01.shape[0] - height, image01.shape[1] - width
        if pad_y or pad_x:
            inside = np.ones((height, width), bool) if valid is None else valid
            valid = np.pad(inside, ((0, pad_y), (0, pad_x)), constant_values=False)
        desc, heat = self.dense(image01)
        f = detect(desc, heat, config, valid)
        return Features(f.xy, f.scores, f.descriptors, (width, height))

    def _extract_windows(self, image01: NDArray[np.float32], valid: NDArray[np.bool_] | None,
                         config: DetectorConfig) -> Features:
        """Windowed extraction: each window's core keeps its keypoints; global top-k."""
        height, width = image01.shape
        parts: list[Features] = []
        for y0, x0, ya, yb, xa, xb in _window_boxes(height, width):
            if min(yb - ya, xb - xa) < MIN_SIDE_PX:
                continue
            win_valid = None if valid is None else valid[ya:yb, xa:xb]
            f = self._detect(image01[ya:yb, xa:xb], win_valid, config)
            xy = f.xy + np.array([xa, ya], np.float32)
            core = ((xy[:, 0] >= x0) & (xy[:, 0] < x0 + WINDOW_PX)
                    & (xy[:, 1] >= y0) & (xy[:, 1] < y0 + WINDOW_PX))
            parts.append(Features(xy[core], f.scores[core], f.descriptors[core],
                                  (width, height)))
        if not parts:
            return Features.empty(self.descriptor_dim, (width, height))
        scores = np.concatenate([p.scores for p in parts])
        order = np.argsort(-scores, kind="stable")[: config.max_keypoints]
        return Features(np.concatenate([p.xy for p in parts])[order], scores[order],
                        np.concatenate([p.descriptors for p in parts])[order], (width, height))


def limit_blas_threads() -> None:
    """Limit numpy's BLAS to one thread, process-wide.

    After each matrix product (descriptor matching, the smoother's solves) OpenBLAS keeps its
    worker threads spinning for a while; on a small machine they take the cores onnxruntime
    (or OpenCV) runs on next, and an extraction takes up to twice as long. The products
    here are small: the largest (a frame's 2,048 descriptors against 10⁴ reference ones)
    took 65 ms on one thread against 71 ms on two for LLFE's, 62 against 42 ms for SIFT's
    (docs/BENCHMARKS.md, "Speed", runs on a machine that drifts by ±30 %).
    """
    threadpool_limits(1, user_api="blas")


def _session(path: Path, threads: int | None) -> ort.InferenceSession:
    options = ort.SessionOptions()
    n = threads or int(os.environ.get("IRFIX_THREADS", "0") or 0)
    if n > 0:
        options.intra_op_num_threads = n
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), sess_options=options,
                                providers=["CPUExecutionProvider"])


def load_model(name_or_path: str = DEFAULT_MODEL, *, expected_sha256: str | None = None,
               threads: int | None = None, detector: DetectorConfig | None = None,
               ) -> LLFEModel:
    """Load a shipped model by name, or an ONNX file by path, after checking its sha256.

    A registry name is checked against the registry's sha256; a path is checked against
    ``expected_sha256`` when given. Loading limits numpy's BLAS to one thread
    (``limit_blas_threads``).
    """
    if name_or_path in MODELS:
        spec = MODELS[name_or_path]
        path, name = spec.path, spec.name
        expected: str | None = expected_sha256 or spec.sha256
    else:
        path = Path(name_or_path)
        name, expected = path.stem, expected_sha256
        if path.suffix != ".onnx" and not path.exists():
            raise ModelNotFoundError(
                f"unknown model {name_or_path!r}: not a registered name ({sorted(MODELS)}) "
                "nor an existing .onnx file")
    if not path.is_file():
        raise ModelNotFoundError(f"model weights not found: {path}")
    digest = file_sha256(path)
    if expected is not None and digest != expected:
        raise ModelIntegrityError(
            f"sha256 of {path} is {digest}, expected {expected}: the file is corrupt or "
            "was replaced")
    log.info("loading %s (%s) sha256=%s", name, path, digest[:12])
    limit_blas_threads()
    return LLFEModel(_session(path, threads), name, digest, detector)
