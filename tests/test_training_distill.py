"""Distillation (``lab.training.distill``): the loss, and the shipped ``llfe-lite`` against
its teacher on an image it was not trained on."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from lab.training.distill import DistillConfig, distill_loss  # noqa: E402
from lab.training.network import CONFIGS, LITE, LLFENet  # noqa: E402


def test_the_loss_is_zero_on_the_teacher_and_grows_away_from_it() -> None:
    g = torch.Generator().manual_seed(0)
    desc = torch.randn(2, 128, 16, 16, generator=g)
    heat = torch.rand(2, 1, 32, 32, generator=g)
    cfg = DistillConfig()
    same, rec = distill_loss((desc, heat), (desc, heat), cfg)
    assert rec["desc"] == pytest.approx(0.0, abs=1e-6) and rec["cos"] == pytest.approx(1.0)
    other, rec2 = distill_loss((torch.randn(2, 128, 16, 16, generator=g), heat), (desc, heat),
                               cfg)
    assert rec2["desc"] > 0.5 and float(other) > float(same)
    assert rec2["heat"] == pytest.approx(rec["heat"])  # same heatmaps, same BCE


def test_the_lite_network_has_a_third_of_the_multiply_adds() -> None:
    def macs_per_px(layers: tuple[tuple[int, int, int], ...]) -> int:
        total, c_in = 0, 1
        for c_out, k, _ in layers:
            total += c_in * c_out * k * k
            c_in = c_out
        return total

    assert CONFIGS["llfe-lite"] is LITE and LITE.descriptor_dim == 128
    ratio = macs_per_px(LITE.layers) / macs_per_px(CONFIGS["llfe-fast-fr"].layers)
    assert 0.3 < ratio < 0.4
    d, h = LLFENet(LITE).eval()(torch.rand(1, 1, 64, 80))
    assert d.shape == (1, 128, 64, 80) and h.shape == (1, 1, 64, 80)


def test_the_shipped_student_agrees_with_its_teacher(shared_data: object) -> None:
    """On a reference raster outside the training sources, the student's descriptors at the
    teacher's keypoints point the teacher's way, and match the teacher's own matches."""
    from pathlib import Path

    from models.match import match_features
    from models.registry import MODELS
    from models.runtime import load_model
    from tiles.raster import open_reference

    if not MODELS["llfe-lite"].path.exists():
        pytest.skip("llfe-lite weights not shipped")
    path = Path(str(shared_data)) / "geotiff" / "rasterio" / "cogeo.tif"
    if not path.exists():
        pytest.skip(f"{path} not present")
    with open_reference(path) as reader:
        pixels = reader.read_bounds(reader.frame.bounds).pixels
    image = np.asarray(pixels)[200:456, 200:520]
    teacher, student = load_model("llfe-fast-fr"), load_model("llfe-lite")
    ft = teacher.extract(image, max_keypoints=1024)
    fs = student.extract(image, max_keypoints=1024)
    # the student's descriptors where the teacher found its keypoints
    from models.keypoints import sample_descriptors
    from models.preprocess import normalize

    coarse, _ = student.dense(normalize(image, None))
    scale = (coarse.shape[2] / image.shape[1], coarse.shape[1] / image.shape[0])
    at_teacher = sample_descriptors(coarse, ft.xy, scale)
    cos = (at_teacher * ft.descriptors).sum(axis=1)
    assert float(np.median(cos)) > 0.8, float(np.median(cos))
    # and the student's own keypoints land where the teacher's do
    m = match_features(fs, ft)
    close = np.linalg.norm(fs.xy[m.index0] - ft.xy[m.index1], axis=1) < 2.0
    assert len(m) > 200 and close.mean() > 0.8, (len(m), float(close.mean()))
