"""Reading user images: any format OpenCV or rasterio reads, 8/16-bit or float, 1–4 bands.

``decode_image`` decodes bytes (uploads) and prefers the raw radiometric uint16 frame of a DJI
R-JPEG over its palette rendering; ``read_image`` is the same for a file.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from service.errors import InvalidImageError
from service.rjpeg import decode_rjpeg

log = logging.getLogger(__name__)
MAX_PIXELS = 100_000_000
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class ImageReadError(InvalidImageError, ValueError):
    """The file is missing, not an image, corrupt, or unusable."""


def _check(img: NDArray[np.generic], name: str) -> NDArray[np.generic]:
    if img.ndim not in (2, 3) or min(img.shape[:2]) < 16:
        raise ImageReadError(f"{name}: unusable image shape {img.shape} (need ≥ 16×16 px)")
    if img.dtype.kind == "f" and not np.isfinite(img).any():
        raise ImageReadError(f"{name}: no finite pixel values")
    if img.dtype.kind not in "uif":
        raise ImageReadError(f"{name}: unsupported pixel type {img.dtype}")
    return img


def _bytes_from_rasterio(data: bytes, name: str, max_pixels: int) -> NDArray[np.generic] | None:
    import warnings

    from rasterio.errors import NotGeoreferencedWarning, RasterioError
    from rasterio.io import MemoryFile

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            with MemoryFile(data) as mem, mem.open() as src:
                if src.width * src.height > max_pixels:
                    raise ImageReadError(f"{name}: {src.width}×{src.height} px is larger than "
                                         f"{max_pixels} px")
                arr = src.read(indexes=list(range(1, min(src.count, 4) + 1)))
    except RasterioError:
        return None
    img = np.transpose(arr, (1, 2, 0))
    return img[:, :, 0] if img.shape[2] == 1 else img


def read_image(path: Path, *, max_pixels: int = MAX_PIXELS) -> NDArray[np.generic]:
    """(H, W) or (H, W, C) array of an image file in its own dtype; RGB order for colour.

    Same rules as ``decode_image`` (a DJI R-JPEG gives its raw radiometric frame).
    """
    if not path.is_file():
        raise ImageReadError(f"{path}: no such file")
    return decode_image(path.read_bytes(), str(path), max_pixels=max_pixels)[0]


def _opencv_rgb(decoded: NDArray[Any]) -> NDArray[np.generic]:
    """OpenCV's BGR(A) channel order → RGB(A)."""
    if decoded.ndim == 3 and decoded.shape[2] == 3:
        return np.asarray(cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB))
    if decoded.ndim == 3 and decoded.shape[2] == 4:
        return np.asarray(cv2.cvtColor(decoded, cv2.COLOR_BGRA2RGBA))
    return np.asarray(decoded)


def decode_image(data: bytes, name: str = "upload", *, max_pixels: int = MAX_PIXELS,
                 radiometric: bool = True) -> tuple[NDArray[np.generic], str]:
    """Decode an uploaded image: (array, how) with ``how`` one of ``"rjpeg"`` (raw uint16 DJI
    radiometric frame), ``"opencv"`` or ``"rasterio"``. Raises ``ImageReadError`` naming
    ``name`` for an empty, unknown, corrupt, too large or unusable image."""
    if not data:
        raise ImageReadError(f"{name}: file is empty")
    kind = "png" if data.startswith(PNG_MAGIC) else "jpeg" if data.startswith(b"\xff\xd8") else ""
    if kind == "png" and b"IEND" not in data[-64:]:
        raise ImageReadError(f"{name}: truncated or corrupt PNG (no IEND chunk)")
    if kind == "jpeg" and b"\xff\xd9" not in data[-4096:]:
        raise ImageReadError(f"{name}: truncated or corrupt JPEG (no end-of-image marker)")
    if radiometric and data[:2] == b"\xff\xd8":
        raw = decode_rjpeg(data)
        if raw is not None:
            return _check(raw, name), "rjpeg"
    img: NDArray[np.generic] | None = None
    how = "opencv"
    buf = np.frombuffer(data, dtype=np.uint8)
    decoded = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if len(data) > 16 else None
    if decoded is not None and not (decoded.ndim == 3 and decoded.shape[2] > 4):
        img = _opencv_rgb(decoded)
    elif not kind:  # PNG and JPEG are OpenCV's: only other formats go to GDAL
        img, how = _bytes_from_rasterio(data, name, max_pixels), "rasterio"
    if img is None:
        raise ImageReadError(f"{name}: not an image OpenCV or rasterio can decode "
                             "(unknown format or corrupt file)")
    if img.shape[0] * img.shape[1] > max_pixels:
        raise ImageReadError(f"{name}: {img.shape[1]}×{img.shape[0]} px is larger than "
                             f"{max_pixels} px")
    return _check(img, name), how
