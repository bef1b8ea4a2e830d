"""Synthetic test and demo imagery: a deterministic multi-scale texture that detectors like.

Used by the test suite and by the self-serving ``irfix-lab fuzz`` / ``irfix-lab load``
commands, which need a reference with features but no real data.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray


def texture(height: int, width: int, bands: int = 3, dtype: str = "uint8", seed: int = 0,
            floor: int = 0) -> NDArray[np.generic]:
    """(bands, H, W) image of multi-scale noise with blobs (corners at every scale, no repeats).

    Band b is the texture scaled by 0.8 + 0.1·b; values span ``floor``..255 (uint8) or
    ``floor``..4000 (other dtypes); ``floor=1`` keeps 0 free for nodata.
    """
    rng = np.random.default_rng(seed)
    img = np.zeros((height, width), np.float32)
    for sigma, weight in ((1.5, 0.3), (4.0, 0.5), (12.0, 1.0)):
        noise = rng.standard_normal((height, width)).astype(np.float32)
        img += weight * cv2.GaussianBlur(noise, (0, 0), sigma) * sigma
    for _ in range(max(height * width // 4000, 4)):
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        cv2.circle(img, (x, y), int(rng.integers(3, 12)), float(rng.uniform(-3, 3)), -1)
    img = (img - img.min()) / max(float(np.ptp(img)), 1e-6)
    top = 255 if dtype == "uint8" else 4000
    out = np.stack([img * (0.8 + 0.1 * b) for b in range(bands)], axis=0)
    return np.clip(out * top, floor, top).astype(dtype)
