"""Exceptions raised by the models package (one flat hierarchy)."""


class ModelError(Exception):
    """Base class of every error raised by ``models``."""


class ModelNotFoundError(ModelError):
    """The requested model name or weights file does not exist."""


class ModelIntegrityError(ModelError):
    """The weights file does not have the expected sha256."""


class ImageInputError(ModelError):
    """An image given for feature extraction has an unusable shape or type."""
