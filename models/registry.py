"""Table of shipped LLFE models: name → weights file and its sha256.

Weights live in ``models/weights/`` inside the package; nothing is ever downloaded.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"


@dataclass(frozen=True)
class ModelSpec:
    """A shipped model: ONNX file name (in ``WEIGHTS_DIR``), sha256 and network config."""

    name: str
    filename: str
    sha256: str
    config: str

    @property
    def path(self) -> Path:
        return WEIGHTS_DIR / self.filename


MODELS: dict[str, ModelSpec] = {
    spec.name: spec
    for spec in (
        # stage 1 + twenty-two stage-2 iterations (5, 3 × 5, 2; the last 5 with the
        # keypoint reprojection loss; models/MODEL_CARD.md)
        ModelSpec("llfe-fast", "llfe-fast.onnx",
                  "f449f840c69403c7622cbcaa92758c6f9a81e347e84c5023508954a486be0369",
                  "llfe-fast"),
        # default: llfe-fast plus a full-resolution detector head trained on top of it,
        # frozen (lab.training.fine_head): the same descriptors, better placed keypoints
        ModelSpec("llfe-fast-fr", "llfe-fast-fr.onnx",
                  "9b90fedaa730ab588da00b6d2c5bb4cd1e768c0a4274fe9202c22fc4f2faeea6",
                  "llfe-fast-fr"),
        # llfe-fast-fr distilled into narrower layers (lab.training.distill): half the
        # extraction time, a little less accurate (models/MODEL_CARD.md)
        ModelSpec("llfe-lite", "llfe-lite.onnx",
                  "572b5ff1038746c9bbf55af2f96e32680ecffe9967b83de76fce792f45569a6e",
                  "llfe-lite"),
        # the stage-1 model it was fine-tuned from, kept for comparison and old caches
        ModelSpec("llfe-fast-stage1", "llfe-fast-stage1.onnx",
                  "b9b8c3aaf07d7cab89082d74796907bb780b1c848f32fd105728fdc03c0c8c6c",
                  "llfe-fast"),
    )
}
DEFAULT_MODEL = "llfe-fast-fr"
