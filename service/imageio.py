"""Reading user images: any format OpenCV or rasterio reads, 8/16-bit or float, 1–4 bands."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)
MAX_PIXELS = 100_000_000


class ImageReadError(ValueError):
    """The file is missing, not an image, corrupt, or unusable."""


def _from_opencv(path: Path) -> NDArray[np.generic] | None:
    data = np.fromfile(str(path), dtype=np.uint8)
    if data.size == 0:
        raise ImageReadError(f"{path}: file is empty")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    return np.asarray(img)


def _from_rasterio(path: Path) -> NDArray[np.generic] | None:
    import rasterio
    from rasterio.errors import RasterioError

    try:
        with rasterio.open(path) as src:
            if src.width * src.height > MAX_PIXELS:
                raise ImageReadError(
                    f"{path}: {src.width}×{src.height} px is larger than {MAX_PIXELS} px")
            data = src.read(indexes=list(range(1, min(src.count, 4) + 1)))
    except RasterioError:
        return None
    img = np.transpose(data, (1, 2, 0))
    return img[:, :, 0] if img.shape[2] == 1 else img


def read_image(path: Path) -> NDArray[np.generic]:
    """(H, W) or (H, W, C) array in the file's own dtype; RGB order for colour images."""
    if not path.is_file():
        raise ImageReadError(f"{path}: no such file")
    img = _from_opencv(path)
    if img is None or (img.ndim == 3 and img.shape[2] > 4):
        img = _from_rasterio(path)
    if img is None:
        raise ImageReadError(f"{path}: not an image OpenCV or rasterio can decode "
                             "(unknown format or corrupt file)")
    if img.ndim not in (2, 3) or min(img.shape[:2]) < 16:
        raise ImageReadError(f"{path}: unusable image shape {img.shape} (need ≥ 16×16 px)")
    if img.dtype.kind == "f" and not np.isfinite(img).any():
        raise ImageReadError(f"{path}: no finite pixel values")
    return img
