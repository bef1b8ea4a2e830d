"""Stage-1 pair generation: ground truth is consistent with the rendered images."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from lab.training.data import PairConfig, make_pair, tilt_homography


def test_tilt_homography_keeps_centre_and_tilts() -> None:
    H = tilt_homography(200, 40.0, 30.0)
    c = np.array([[[99.5, 99.5]]])
    assert np.allclose(cv2.perspectiveTransform(c, H), c, atol=1e-6)
    assert abs(H[2, 0]) + abs(H[2, 1]) > 1e-4  # real perspective, not affine
    assert np.allclose(tilt_homography(200, 0.0, 0.0), np.eye(3))


def test_pair_ground_truth_aligns_images() -> None:
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.random((300, 300), dtype=np.float32), (0, 0), 3)
    base = (base - base.min()) / (base.max() - base.min())
    p = make_pair(base, base, np.eye(3), np.random.default_rng(1), PairConfig(size=128))
    back = cv2.remap(p.img2, p.corr[..., 0], p.corr[..., 1], cv2.INTER_LINEAR)
    v = p.valid
    assert v.mean() > 0.2
    assert np.abs(back[v] - p.img1[v]).mean() < 0.02


def test_real_sources_load_and_sample(shared_data: Path) -> None:
    from lab.training.data import HOLDOUT_CITIES, PairSampler, load_images

    images = load_images(shared_data / "train", holdout=True)
    assert images.naip and images.srif and not images.thermal
    sampler = PairSampler(images, PairConfig(size=96), seed=3)
    _kind, p = sampler.sample(0)
    assert p.img1.shape == (96, 96) and p.corr.shape == (96, 96, 2)
    again = sampler.sample(0)[1]
    assert np.array_equal(p.img2, again.img2)  # deterministic by (seed, index)
    assert "bishop" in HOLDOUT_CITIES
    with pytest.raises(ValueError):
        PairSampler(load_images(shared_data / "nonexistent"), PairConfig())


def test_tilt_power_default_is_the_stage1_distribution() -> None:
    """tilt_power 2 (the default) reproduces the homographies every shipped model was
    trained and evaluated on, draw for draw: the pre-option formula, tilt = max · √u, with the
    draws in the same order."""
    import math

    from lab.training.data import random_homography

    cfg = PairConfig()
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    for _ in range(2000):
        tilt = cfg.max_tilt_deg * math.sqrt(b.uniform())
        scale = math.exp(b.uniform(*np.log(cfg.scale_range)))
        shift = b.uniform(-cfg.size / 10, cfg.size / 10, 2)
        expected = tilt_homography(cfg.size, tilt, b.uniform(0, 360),
                                   b.uniform(-cfg.max_rotation_deg, cfg.max_rotation_deg),
                                   scale, (float(shift[0]), float(shift[1])))
        assert np.array_equal(random_homography(a, cfg), expected)


def test_tilt_power_draws_more_strongly_tilted_pairs() -> None:
    from lab.training.data import random_homography
    from lab.training.evaluate import local_stretch

    def share_above(cfg: PairConfig, threshold: float) -> float:
        rng = np.random.default_rng(0)
        c = (cfg.size - 1) / 2
        s = [local_stretch(random_homography(rng, cfg), c, c) for _ in range(1500)]
        return float(np.mean(np.array(s) > threshold))

    base = share_above(PairConfig(size=160), 1.7)
    assert 0.15 < base < 0.3
    assert share_above(PairConfig(size=160, tilt_power=3.0), 1.7) > base + 0.05
    assert share_above(PairConfig(size=160, max_tilt_deg=50.0, tilt_power=3.0), 1.7) > 0.4
    assert share_above(PairConfig(size=160, max_tilt_deg=0.0), 1.34) == 0.0  # scale alone
