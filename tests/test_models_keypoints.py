import numpy as np

from models.keypoints import DetectorConfig, detect, sample_descriptors


def gaussian_peaks(shape: tuple[int, int], centres: list[tuple[float, float]],
                   sigma: float = 1.2) -> np.ndarray:
    ys, xs = np.mgrid[0:shape[0], 0:shape[1]] + 0.5  # pixel centres, corner convention
    heat = np.zeros(shape, np.float32)
    for cx, cy in centres:
        heat = np.maximum(heat, np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * sigma**2)))
    return heat.astype(np.float32)


def test_subpixel_peaks_are_recovered() -> None:
    rng = np.random.default_rng(0)
    centres = [(10 + 12 * i + rng.uniform(-0.5, 0.5), 10 + 12 * j + rng.uniform(-0.5, 0.5))
               for i in range(5) for j in range(5)]
    heat = gaussian_peaks((80, 80), centres)
    f = detect(np.ones((8, 80, 80), np.float32), heat,
               DetectorConfig(max_keypoints=100, score_threshold=0.5))
    assert len(f) == len(centres)
    err = [np.hypot(f.xy[:, 0] - cx, f.xy[:, 1] - cy).min() for cx, cy in centres]
    integer = [np.hypot(np.floor(cx) + 0.5 - cx, np.floor(cy) + 0.5 - cy) for cx, cy in centres]
    assert np.mean(err) < 0.1 < np.mean(integer)  # softargmax beats the integer peak
    assert np.all(np.diff(f.scores) <= 0)


def test_topk_and_threshold() -> None:
    rng = np.random.default_rng(0)
    heat = rng.random((50, 50)).astype(np.float32)
    desc = rng.normal(size=(4, 50, 50)).astype(np.float32)
    f = detect(desc, heat, DetectorConfig(max_keypoints=7))
    assert len(f) == 7
    f2 = detect(desc, heat, DetectorConfig(max_keypoints=1000, score_threshold=0.99))
    assert np.all(f2.scores > 0.99)
    assert np.allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)


def test_no_keypoints_on_or_next_to_invalid() -> None:
    heat = gaussian_peaks((40, 40), [(10.5, 10.5), (30.5, 30.5)])
    valid = np.ones((40, 40), bool)
    valid[28:34, 28:34] = False
    f = detect(np.ones((2, 40, 40), np.float32), heat,
               DetectorConfig(score_threshold=0.5), valid)
    assert len(f) == 1 and abs(f.xy[0, 0] - 10.5) < 0.5


def test_coarse_descriptor_sampling_matches_upsampling() -> None:
    import cv2

    rng = np.random.default_rng(3)
    coarse = rng.normal(size=(3, 10, 12)).astype(np.float32)
    full = np.stack([cv2.resize(c, (24, 20), interpolation=cv2.INTER_LINEAR) for c in coarse])
    xy = np.array([[5.5, 7.5], [12.5, 9.5], [17.5, 3.5]], np.float32)
    a = sample_descriptors(coarse, xy, (0.5, 0.5))
    b = sample_descriptors(full, xy)
    assert np.allclose(a, b, atol=1e-5)


def test_descriptor_sampling_is_bilinear_at_every_point() -> None:
    """Each sample is the bilinear mix of its four neighbours (written out point by point),
    renormalised, including points clipped at the map's last row and column."""
    rng = np.random.default_rng(5)
    dense = rng.normal(size=(6, 9, 11)).astype(np.float32)
    xy = np.concatenate([rng.uniform(0, 22, (40, 1)), rng.uniform(0, 18, (40, 1))], 1)
    xy = np.vstack([xy, [[21.99, 17.99], [0.0, 0.0]]]).astype(np.float32)
    got = sample_descriptors(dense, xy, (0.5, 0.5))
    for (px, py), d in zip(xy, got, strict=True):
        x = min(max(px * 0.5 - 0.5, 0), 11 - 1.001)
        y = min(max(py * 0.5 - 0.5, 0), 9 - 1.001)
        i, j = int(np.floor(y)), int(np.floor(x))
        b, a = y - i, x - j
        want = (dense[:, i, j] * (1 - a) * (1 - b) + dense[:, i, j + 1] * a * (1 - b)
                + dense[:, i + 1, j] * (1 - a) * b + dense[:, i + 1, j + 1] * a * b)
        assert np.allclose(d, want / np.linalg.norm(want), atol=1e-5)
