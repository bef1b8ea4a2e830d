"""Synthetic images and pair folders shared by the ``tests/test_bench_*.py`` modules (and a
check that they are what the other tests assume)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def texture(height: int, width: int, seed: int) -> NDArray[np.uint8]:
    """A deterministic multi-scale texture with corners and blobs (SIFT-friendly)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((height, width), np.float32)
    for sigma, weight in ((1.5, 0.5), (4.0, 1.0), (10.0, 1.5)):
        noise = rng.standard_normal((height, width)).astype(np.float32)
        img += weight * cv2.GaussianBlur(noise, (0, 0), sigma) * sigma
    for _ in range(40):
        x, y = rng.integers(0, width), rng.integers(0, height)
        w, h = rng.integers(6, 30, size=2)
        cv2.rectangle(img, (int(x), int(y)), (int(x + w), int(y + h)),
                      float(rng.uniform(-3, 3)), -1)
    img -= img.min()
    return np.round(img / img.max() * 255).astype(np.uint8)


def write_pairs(folder: Path, n_scenes: int = 2, ref_side: int = 320, frame_side: int = 200,
                invert: bool = True) -> Path:
    """A bring-your-own folder: frames are crops of the references (H = translation),
    inverted (a modality gap) unless ``invert`` is False."""
    folder.mkdir(parents=True, exist_ok=True)
    items = []
    for k in range(n_scenes):
        ref = texture(ref_side, ref_side, seed=100 + k)
        x0, y0 = 40 + 10 * k, 60
        frame = ref[y0:y0 + frame_side, x0:x0 + frame_side]
        cv2.imwrite(str(folder / f"ref{k}.png"), ref)
        cv2.imwrite(str(folder / f"frame{k}.png"), 255 - frame if invert else frame)
        items.append({"id": f"s{k}", "frame": f"frame{k}.png", "reference": f"ref{k}.png",
                      "H_frame_to_reference": [[1, 0, x0], [0, 1, y0], [0, 0, 1]]})
    (folder / "pairs.json").write_text(json.dumps(
        {"format": "irfix-bench-pairs/1", "convention": "corner", "pairs": items}))
    return folder


def test_helpers_are_deterministic_and_write_the_documented_format(tmp_path: Path) -> None:
    assert np.array_equal(texture(64, 80, 3), texture(64, 80, 3))
    assert not np.array_equal(texture(64, 80, 3), texture(64, 80, 4))
    folder = write_pairs(tmp_path / "p", n_scenes=1)
    doc = json.loads((folder / "pairs.json").read_text())
    assert doc["format"] == "irfix-bench-pairs/1" and len(doc["pairs"]) == 1
