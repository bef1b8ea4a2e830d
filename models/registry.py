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
        # default: stage 1 + seventeen stage-2 iterations (5, then 3, 3, 3, 3; models/MODEL_CARD.md)
        ModelSpec("llfe-fast", "llfe-fast.onnx",
                  "b36827354223eca8ddd015218428fc82f9aac370077dfa911439e84fe0a8a4fc",
                  "llfe-fast"),
        # the stage-1 model it was fine-tuned from, kept for comparison and old caches
        ModelSpec("llfe-fast-stage1", "llfe-fast-stage1.onnx",
                  "b9b8c3aaf07d7cab89082d74796907bb780b1c848f32fd105728fdc03c0c8c6c",
                  "llfe-fast"),
    )
}
DEFAULT_MODEL = "llfe-fast"
