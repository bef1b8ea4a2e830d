"""Reading user images: PNG, JPEG, TIFF, BMP, WebP, PNM through OpenCV, GeoTIFF and JPEG 2000
through rasterio; 8/16-bit or float, 1–4 bands.

``decode_image`` decodes bytes (uploads) and prefers the raw radiometric uint16 frame of a DJI
R-JPEG over its palette rendering; ``read_image`` is the same for a file.

Hostile input: the size an image declares in its header (``header_size``) is checked against
the pixel limit *before* anything is decoded, so a small file claiming 100,000 × 100,000 px
costs nothing; a format whose header is not parsed here never reaches OpenCV, and rasterio
only gets the GTiff and JPEG 2000 drivers (no VRT, which can name other files or URLs).
"""

from __future__ import annotations

import logging
import re
import struct
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from service.errors import InvalidImageError
from service.rjpeg import decode_rjpeg, jpeg_segments, jpeg_size

log = logging.getLogger(__name__)
MAX_PIXELS = 100_000_000
MAX_BANDS = 64
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TIFF_MAGICS = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")
RASTERIO_DRIVERS = ["GTiff", "JP2OpenJPEG"]
_PNG_SAMPLES = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}
_PNM = re.compile(rb"P([1-6])(?:\s|#[^\n]*\n)+(\d{1,12})(?:\s|#[^\n]*\n)+(\d{1,12})\s")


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


def _tiff_size(data: bytes) -> tuple[int, int, int] | None:
    """(width, height, samples per pixel) from the first IFD of a TIFF or BigTIFF."""
    order = "<" if data[:2] == b"II" else ">"
    big = data[2:4] in (b"+\x00", b"\x00+")
    head = "Q" if big else "I"
    try:
        (offset,) = struct.unpack_from(order + head, data, 8 if big else 4)
        (count,) = struct.unpack_from(order + ("Q" if big else "H"), data, offset)
        entry, first = (20, offset + 8) if big else (12, offset + 2)
        tags: dict[int, int] = {}
        for k in range(min(int(count), 4096)):
            pos = first + k * entry
            tag, typ = struct.unpack_from(order + "HH", data, pos)
            if tag not in (256, 257, 277):
                continue
            value_at = pos + (12 if big else 8)
            fmt = {3: "H", 4: "I", 16: "Q"}.get(typ)
            if fmt is None:
                return None
            (tags[tag],) = struct.unpack_from(order + fmt, data, value_at)
    except struct.error:
        return None
    if 256 not in tags or 257 not in tags:
        return None
    return tags[256], tags[257], tags.get(277, 1)


def _webp_size(data: bytes) -> tuple[int, int, int] | None:
    chunk = data[12:16]
    if chunk == b"VP8X" and len(data) >= 30:
        w = int.from_bytes(data[24:27], "little") + 1
        h = int.from_bytes(data[27:30], "little") + 1
        return w, h, 4
    if chunk == b"VP8L" and len(data) >= 25:
        bits = int.from_bytes(data[21:25], "little")
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1, 4
    if chunk == b"VP8 " and len(data) >= 30:
        w, h = struct.unpack("<HH", data[26:30])
        return w & 0x3FFF, h & 0x3FFF, 3
    return None


def header_size(data: bytes) -> tuple[str, int, int, int] | None:
    """(format, width, height, samples per pixel) as declared by the header of a PNG, JPEG,
    TIFF, BMP, WebP or PNM file, without decoding anything; None for other formats or a
    header that cannot be read."""
    if data.startswith(PNG_MAGIC) and len(data) >= 26 and data[12:16] == b"IHDR":
        w, h = struct.unpack(">II", data[16:24])
        return "png", w, h, _PNG_SAMPLES.get(data[25], 4)
    if data.startswith(b"\xff\xd8"):
        segments = jpeg_segments(data)
        size = jpeg_size(segments)
        if size is None:
            return None
        bands = next((p[5] for m, p in segments if m in (0xC0, 0xC1, 0xC2) and len(p) > 5), 3)
        return "jpeg", size[0], size[1], int(bands)
    if data[:4] in TIFF_MAGICS:
        tiff = _tiff_size(data)
        return None if tiff is None else ("tiff", *tiff)
    if data.startswith(b"BM") and len(data) >= 30:
        w, h = struct.unpack("<ii", data[18:26])
        return "bmp", abs(w), abs(h), max(int.from_bytes(data[28:30], "little") // 8, 1)
    if data.startswith(b"RIFF") and data[8:12] == b"WEBP":
        webp = _webp_size(data)
        return None if webp is None else ("webp", *webp)
    m = _PNM.match(data[:512])
    if m:
        return "pnm", int(m.group(2)), int(m.group(3)), 3 if m.group(1) in b"36" else 1
    return None


def check_declared_size(header: tuple[str, int, int, int], name: str, max_pixels: int) -> None:
    """Refuse, before decoding, an image whose header declares too many pixels or bands."""
    fmt, w, h, bands = header
    if w * h > max_pixels:
        raise ImageReadError(f"{name}: the {fmt.upper()} header declares {w}×{h} px, larger "
                             f"than the limit of {max_pixels} px (not decoded)")
    if min(w, h) < 16:
        raise ImageReadError(f"{name}: the {fmt.upper()} header declares {w}×{h} px "
                             "(need ≥ 16×16 px)")
    if bands > MAX_BANDS:
        raise ImageReadError(f"{name}: the {fmt.upper()} header declares {bands} bands "
                             f"(at most {MAX_BANDS})")


def _bytes_from_rasterio(data: bytes, name: str, max_pixels: int) -> NDArray[np.generic] | None:
    import warnings

    from rasterio.errors import NotGeoreferencedWarning, RasterioError
    from rasterio.io import MemoryFile

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            with MemoryFile(data) as mem, mem.open(driver=RASTERIO_DRIVERS) as src:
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
    ``name`` for an empty, unknown, corrupt, too large or unusable image; the size declared
    by the header is checked before decoding."""
    if not data:
        raise ImageReadError(f"{name}: file is empty")
    header = header_size(data)
    kind = "" if header is None else header[0]
    if data.startswith(PNG_MAGIC) and b"IEND" not in data[-64:]:
        raise ImageReadError(f"{name}: truncated or corrupt PNG (no IEND chunk)")
    if data.startswith(b"\xff\xd8") and b"\xff\xd9" not in data[-4096:]:
        raise ImageReadError(f"{name}: truncated or corrupt JPEG (no end-of-image marker)")
    if header is None and data.startswith((PNG_MAGIC, b"\xff\xd8", *TIFF_MAGICS)):
        fmt = "PNG" if data.startswith(PNG_MAGIC) else "JPEG" if data[:1] == b"\xff" else "TIFF"
        raise ImageReadError(f"{name}: truncated or corrupt {fmt} (its header gives no image "
                             "size)")
    if header is not None:
        check_declared_size(header, name, max_pixels)
    if radiometric and kind == "jpeg":
        raw = decode_rjpeg(data)
        if raw is not None:
            return _check(raw, name), "rjpeg"
    img: NDArray[np.generic] | None = None
    how = "opencv"
    if kind == "tiff":
        # GDAL first: OpenCV 5 decodes some multi-band (e.g. 3- or 4-band uint16) TIFFs as one
        # band without complaint; OpenCV stays the fallback for what GDAL refuses
        img, how = _bytes_from_rasterio(data, name, max_pixels), "rasterio"
    if img is None and kind:
        decoded = _opencv_decode(data, name)
        if decoded is not None and not (decoded.ndim == 3 and decoded.shape[2] > 4):
            img, how = _opencv_rgb(decoded), "opencv"
    if img is None and not kind:  # a format with no parsed header: GDAL only (GTiff, JP2)
        img, how = _bytes_from_rasterio(data, name, max_pixels), "rasterio"
    if img is None and header is not None:
        raise ImageReadError(f"{name}: truncated or corrupt {kind.upper()} (its "
                             f"{header[1]}×{header[2]} px header is fine, the pixel data "
                             "cannot be decoded)")
    if img is None:
        raise ImageReadError(f"{name}: not an image OpenCV or rasterio can decode "
                             "(unknown format or corrupt file)")
    if img.shape[0] * img.shape[1] > max_pixels:
        raise ImageReadError(f"{name}: {img.shape[1]}×{img.shape[0]} px is larger than "
                             f"{max_pixels} px")
    return _check(img, name), how


def _opencv_decode(data: bytes, name: str) -> NDArray[Any] | None:
    """``cv2.imdecode`` of a file whose header was checked; None when OpenCV cannot."""
    try:
        decoded = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        log.info("%s: OpenCV refused the image: %s", name, exc)
        return None
    return None if decoded is None else np.asarray(decoded)
