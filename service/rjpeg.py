"""DJI R-JPEG: the raw radiometric frame hidden in a thermal JPEG's APP3 segments.

DJI thermal cameras (Zenmuse H20T, M2EA, M30T …) store a palette rendering as the JPEG image
and the raw sensor frame — little-endian uint16, row-major, the JPEG's own width × height —
as the concatenation of the payloads of the file's APP3 (``0xFFE3``) segments.
"""

from __future__ import annotations

import struct

import numpy as np
from numpy.typing import NDArray

SOI = b"\xff\xd8"
APP3 = 0xE3
SOS = 0xDA
SOF_MARKERS = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD,
                         0xCE, 0xCF})


def jpeg_segments(data: bytes) -> list[tuple[int, bytes]]:
    """(marker, payload) of the header segments of a JPEG, up to the first SOS."""
    if not data.startswith(SOI):
        return []
    out: list[tuple[int, bytes]] = []
    pos = 2
    n = len(data)
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            break
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # stand-alone markers
            pos += 2
            continue
        (length,) = struct.unpack(">H", data[pos + 2:pos + 4])
        if length < 2 or pos + 2 + length > n:
            break
        out.append((marker, data[pos + 4:pos + 2 + length]))
        if marker == SOS:
            break
        pos += 2 + length
    return out


def jpeg_size(segments: list[tuple[int, bytes]]) -> tuple[int, int] | None:
    """(width, height) from the SOF segment."""
    for marker, payload in segments:
        if marker in SOF_MARKERS and len(payload) >= 5:
            height, width = struct.unpack(">HH", payload[1:5])
            return int(width), int(height)
    return None


def decode_rjpeg(data: bytes) -> NDArray[np.uint16] | None:
    """The raw (H, W) uint16 radiometric frame of a DJI R-JPEG, or None when ``data`` is not
    one (not a JPEG, no APP3 payload, or a payload that is not width × height × 2 bytes)."""
    segments = jpeg_segments(data)
    size = jpeg_size(segments)
    if size is None:
        return None
    raw = b"".join(p for m, p in segments if m == APP3)
    width, height = size
    if not raw or len(raw) != width * height * 2:
        return None
    frame = np.frombuffer(raw, dtype="<u2").reshape(height, width)
    if int(frame.max()) == int(frame.min()):
        return None
    return frame.astype(np.uint16)
