"""LLFE feature model: network definition, losses, preprocessing and ONNX runtime.

Inference (``models.runtime``) needs only numpy, OpenCV and onnxruntime; the torch modules
(``lab.training.network``, ``lab.training.losses``) are imported only for training and export.
"""

from models.errors import ModelError, ModelIntegrityError, ModelNotFoundError
from models.types import Features

__all__ = ["Features", "ModelError", "ModelIntegrityError", "ModelNotFoundError"]
