"""Inference on onnxruntime: an explicit loader that checks the weights' sha256.

Usage::

    model = load_model("llfe-fast-fr")       # or a path to an .onnx file
    feats = model.extract(image, max_keypoints=2048)

``load_model`` never downloads anything; a name must be in ``models.registry.MODELS``.
"""

from __future__ import annotations

import copy
import hashlib
import logging
import os
from collections.abc import Iterator, Sequence
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from models.errors import ImageInputError, ModelIntegrityError, ModelNotFoundError
from models.keypoints import (
    DetectorConfig,
    detect,
    keep_valid,
    relocalise,
    sample_descriptors,
)
from models.multiscale import (
    SINGLE_SCALE,
    check_extraction,
    merge,
    resize_input,
    to_original,
)
from models.preprocess import DEFAULT_PERCENTILES, normalize
from models.registry import DEFAULT_MODEL, MODELS
from models.tta import NO_TTA, TTA_KEY, average_heatmap, check_tta
from models.types import DenseDescriptors, Features, ScaleDescriptors

log = logging.getLogger(__name__)
MIN_SIDE_PX = 16
WINDOW_PX = 768  # larger images are processed in windows (bounded memory)
MARGIN_PX = 48  # ≥ half the receptive field: window cores see full context
PAD_MULTIPLE = 2  # the strided configuration's stem: inputs are padded to even sides
MAX_DENSE_BYTES = 256 << 20  # a kept dense map (float32) larger than this is not kept
RELOCALISE_PX = 1  # scale sets: a keypoint moves to the best heatmap pixel this near on a copy
# (copy px; chosen on the validation split over 2 px, docs/BENCHMARKS.md session 14)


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
                 detector: DetectorConfig | None = None,
                 scales: Sequence[float] = SINGLE_SCALE, heatmap_tta: int = NO_TTA,
                 descriptor_scales: Sequence[float] = SINGLE_SCALE) -> None:
        self._session = session
        self.name = name
        self.sha256 = sha256
        self.detector = detector or DetectorConfig()
        self.scales, self.descriptor_scales = check_extraction(scales, descriptor_scales)
        self.heatmap_tta = check_tta(heatmap_tta)
        self._input = session.get_inputs()[0].name
        desc, _ = self.dense(np.zeros((MIN_SIDE_PX, MIN_SIDE_PX), np.float32))
        self.descriptor_dim = int(desc.shape[0])
        self._probe_side = int(desc.shape[2])

    @property
    def preprocessing(self) -> dict[str, object]:
        """Settings that change the features: part of any feature-cache key (``scales``,
        ``heatmap_tta`` and ``descriptor_scales`` only when not their defaults, so older
        caches keep their key)."""
        out: dict[str, object] = {"grey": "rec601", "percentiles": list(DEFAULT_PERCENTILES),
                                  "detector": asdict(self.detector),
                                  "pad_multiple": PAD_MULTIPLE}
        if self.scales != SINGLE_SCALE:
            out["scales"] = list(self.scales)
        if self.heatmap_tta != NO_TTA:
            out[TTA_KEY] = self.heatmap_tta
        if self.descriptor_scales != SINGLE_SCALE:
            out["descriptor_scales"] = list(self.descriptor_scales)
        return out

    def dense(self, image01: NDArray[np.float32]) -> tuple[NDArray[np.float32],
                                                           NDArray[np.float32]]:
        """Dense outputs for a normalised (H, W) image: descriptors (D, H, W), heatmap (H, W)."""
        tensor = np.ascontiguousarray(image01[None, None], dtype=np.float32)
        desc, heat = self._session.run(None, {self._input: tensor})
        return desc[0], heat[0, 0]

    def extract(self, image: NDArray[np.generic], *, valid: NDArray[np.bool_] | None = None,
                max_keypoints: int | None = None,
                score_threshold: float | None = None, keep_dense: bool = False,
                scales: Sequence[float] | None = None,
                descriptor_scales: Sequence[float] | None = None) -> Features:
        """Keypoints and descriptors of a raw image (H, W) or (H, W, C), any numeric dtype.

        ``valid`` (H, W) marks pixels with data: no keypoint is placed on or next to nodata.
        ``keep_dense`` attaches the dense descriptor map (float32) as ``Features.dense``, for
        ``models.subpixel``; not when it would exceed ``MAX_DENSE_BYTES``, nor with
        multi-scale ``scales`` (default: the model's ``scales``), which run the network on
        each resized copy and merge the keypoints (``models.multiscale``).
        ``descriptor_scales`` (default: the model's) other than (1,) also describe every
        keypoint on resized copies (``Features.scale_set``; not with multi-scale ``scales``).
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
        use, described = check_extraction(
            self.scales if scales is None else scales,
            self.descriptor_scales if descriptor_scales is None else descriptor_scales)
        image01 = normalize(arr, valid)
        if use != SINGLE_SCALE:
            return self._extract_scales(image01, valid, config, use)
        features = self._extract_one(image01, valid, config, keep_dense)
        if described == SINGLE_SCALE:
            return features
        return self._with_scale_set(image01, features, described)

    def _with_scale_set(self, image01: NDArray[np.float32], features: Features,
                        scales: tuple[float, ...]) -> Features:
        """``features`` with each keypoint described on ``image01`` resized by each of
        ``scales``, and relocalised on that copy's heatmap (the block at 1 is
        ``features.descriptors`` and ``features.xy``; a copy smaller than ``MIN_SIDE_PX``
        reuses them too)."""
        height, width = image01.shape
        blocks, places = [], []
        for s in scales:
            img = image01 if s == 1.0 else resize_input(image01, None, s)[0]
            if s == 1.0 or min(img.shape) < MIN_SIDE_PX:
                blocks.append(features.descriptors.astype(np.float32))
                places.append(features.xy.astype(np.float32))
                continue
            factor = np.array([img.shape[1] / width, img.shape[0] / height], np.float32)
            desc, xy = self._describe(img, features.xy * factor)
            blocks.append(desc)
            places.append(xy / factor)
        return replace(features, scale_set=ScaleDescriptors(scales, np.stack(blocks),
                                                            np.stack(places)))

    def _describe(self, image01: NDArray[np.float32], xy: NDArray[np.float32],
                  ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """(N, D) descriptors of a normalised (H, W) image at (N, 2) pixel-corner points, and
        the points relocalised on its heatmap (``models.keypoints.relocalise``); one network
        pass per window when the image is large (memory stays bounded)."""
        height, width = image01.shape
        out = np.zeros((len(xy), self.descriptor_dim), np.float32)
        moved = np.array(xy, np.float32).reshape(-1, 2)
        whole = max(height, width) <= WINDOW_PX + 2 * MARGIN_PX
        boxes = [(0, 0, 0, height, 0, width)] if whole else list(_window_boxes(height, width))
        for y0, x0, ya, yb, xa, xb in boxes:
            core = np.ones(len(xy), bool) if whole else (
                (xy[:, 0] >= x0) & (xy[:, 1] >= y0)
                & (xy[:, 0] < x0 + WINDOW_PX) & (xy[:, 1] < y0 + WINDOW_PX))
            if not core.any():
                continue
            piece = image01[ya:yb, xa:xb]
            padded = _pad_even(piece)
            desc, heat = self.dense(padded)
            scale = (desc.shape[2] / padded.shape[1], desc.shape[1] / padded.shape[0])
            origin = np.array([xa, ya], np.float32)
            local = xy[core] - origin
            out[core] = sample_descriptors(desc, local, scale)
            moved[core] = relocalise(heat[:piece.shape[0], :piece.shape[1]], local,
                                     RELOCALISE_PX, self.detector) + origin
        return out, moved

    def _extract_one(self, image01: NDArray[np.float32], valid: NDArray[np.bool_] | None,
                     config: DetectorConfig, keep_dense: bool) -> Features:
        """Single-scale features of a normalised image (windowed when it is large)."""
        height, width = image01.shape
        keep = keep_dense and self._dense_bytes(height, width) <= MAX_DENSE_BYTES
        if max(height, width) <= WINDOW_PX + 2 * MARGIN_PX:
            return self._detect(image01, valid, config, keep)
        return self._extract_windows(image01, valid, config, keep)

    def _extract_scales(self, image01: NDArray[np.float32], valid: NDArray[np.bool_] | None,
                        config: DetectorConfig, scales: tuple[float, ...]) -> Features:
        """Features of every resized copy, in original coordinates, merged by score. No
        dense map is kept: it would describe one scale while the merged descriptors come
        from several, and the subpixel step against it made fixes worse (docs/BENCHMARKS.md,
        session 8), so ``models.refine`` skips that step for multi-scale features."""
        height, width = image01.shape
        parts: list[Features] = []
        for s in scales:
            img, val = (image01, valid) if s == 1.0 else resize_input(image01, valid, s)
            if min(img.shape) < MIN_SIDE_PX or (val is not None and not val.any()):
                continue
            parts.append(to_original(self._extract_one(img, val, config, False),
                                     (width, height)))
        merged = merge(parts, (width, height), config.max_keypoints, self.descriptor_dim)
        return merged if valid is None else keep_valid(merged, valid)

    def without_scale_sets(self) -> LLFEModel:
        """This model, on the same session, describing at scale 1 only: for an image already
        brought to its partner's scale (the refinement pass' warped frame), where the other
        scales only cost time (``tiles.extract.ScaleSetExtractor``)."""
        return self.with_descriptor_scales(SINGLE_SCALE)

    def with_descriptor_scales(self, scales: Sequence[float]) -> LLFEModel:
        """This model, on the same session, describing at ``scales`` instead (validated like
        ``load_model``'s): e.g. frames described once against a scale-set tile cache."""
        _, described = check_extraction(self.scales, scales)
        if described == self.descriptor_scales:
            return self
        twin = copy.copy(self)
        twin.descriptor_scales = described
        return twin

    def extract_dense(self, image: NDArray[np.generic], *,
                      valid: NDArray[np.bool_] | None = None,
                      max_keypoints: int | None = None) -> Features:
        """``extract`` with ``keep_dense=True`` (``tiles.extract.DenseFeatureExtractor``)."""
        return self.extract(image, valid=valid, max_keypoints=max_keypoints, keep_dense=True)

    def _dense_bytes(self, height: int, width: int) -> int:
        """Size of the float32 dense map of an (H, W) image, padded to even sides."""
        return 4 * self.descriptor_dim * (height + PAD_MULTIPLE) * (width + PAD_MULTIPLE) \
            // (self._stride * self._stride)

    @property
    def _stride(self) -> int:
        """Input pixels per descriptor-map pixel (1 or 2), measured on a 16² input."""
        return MIN_SIDE_PX // self._probe_side

    def _detect(self, image01: NDArray[np.float32], valid: NDArray[np.bool_] | None,
                config: DetectorConfig, keep_dense: bool = False) -> Features:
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
        heat = average_heatmap(lambda img: self.dense(img)[1], image01, heat, self.heatmap_tta)
        f = detect(desc, heat, config, valid)
        dense = None
        if keep_dense:  # the map of the padded image: its own size keeps the scale exact
            dense = DenseDescriptors(desc, image01.shape[::-1])
        return Features(f.xy, f.scores, f.descriptors, (width, height), dense)

    def _extract_windows(self, image01: NDArray[np.float32], valid: NDArray[np.bool_] | None,
                         config: DetectorConfig, keep_dense: bool = False) -> Features:
        """Windowed extraction: each window's core keeps its keypoints; global top-k. With
        ``keep_dense`` the cores' dense maps are stitched (window origins are multiples of
        the stride, so the map pixels line up exactly)."""
        height, width = image01.shape
        st = self._stride
        stitched = None
        if keep_dense:
            stitched = np.zeros((self.descriptor_dim, -(-height // st), -(-width // st)),
                                np.float32)
        parts: list[Features] = []
        for y0, x0, ya, yb, xa, xb in _window_boxes(height, width):
            if min(yb - ya, xb - xa) < MIN_SIDE_PX:
                continue
            win_valid = None if valid is None else valid[ya:yb, xa:xb]
            f = self._detect(image01[ya:yb, xa:xb], win_valid, config, keep_dense)
            if stitched is not None and f.dense is not None:
                r0, c0 = y0 // st, x0 // st
                r1 = min(stitched.shape[1], -(-(y0 + WINDOW_PX) // st))
                c1 = min(stitched.shape[2], -(-(x0 + WINDOW_PX) // st))
                stitched[:, r0:r1, c0:c1] = f.dense.values[
                    :, r0 - ya // st:r1 - ya // st, c0 - xa // st:c1 - xa // st]
            xy = f.xy + np.array([xa, ya], np.float32)
            core = ((xy[:, 0] >= x0) & (xy[:, 0] < x0 + WINDOW_PX)
                    & (xy[:, 1] >= y0) & (xy[:, 1] < y0 + WINDOW_PX))
            parts.append(Features(xy[core], f.scores[core], f.descriptors[core],
                                  (width, height)))
        dense = None
        if stitched is not None:
            dense = DenseDescriptors(stitched, (stitched.shape[2] * st, stitched.shape[1] * st))
        if not parts:
            return Features.empty(self.descriptor_dim, (width, height))
        scores = np.concatenate([p.scores for p in parts])
        order = np.argsort(-scores, kind="stable")[: config.max_keypoints]
        return Features(np.concatenate([p.xy for p in parts])[order], scores[order],
                        np.concatenate([p.descriptors for p in parts])[order], (width, height),
                        dense)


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
               scales: Sequence[float] = SINGLE_SCALE,
               heatmap_tta: int = NO_TTA,
               descriptor_scales: Sequence[float] = SINGLE_SCALE) -> LLFEModel:
    """Load a shipped model by name, or an ONNX file by path, after checking its sha256.

    A registry name is checked against the registry's sha256; a path is checked against
    ``expected_sha256`` when given. ``scales`` (``models.multiscale``) are the model's
    default extraction scales and ``heatmap_tta`` its heatmap augmentation
    (``models.tta``), ``descriptor_scales`` its scale-set descriptors (``models.multiscale``);
    invalid ones raise ``ValueError`` before anything is read.
    """
    scales, descriptor_scales = check_extraction(scales, descriptor_scales)
    heatmap_tta = check_tta(heatmap_tta)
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
    return LLFEModel(_session(path, threads), name, digest, detector, scales, heatmap_tta,
                     descriptor_scales)
