"""Pure helpers of ``training.evaluate`` (no data needed)."""

import numpy as np
import pytest


def test_local_stretch_is_the_largest_scale_change_in_any_direction() -> None:
    from training.evaluate import EvalPair, local_stretch, stretch_suite

    assert local_stretch(np.eye(3), 10, 20) == pytest.approx(1.0)
    assert local_stretch(np.diag([2.0, 2.0, 1.0]), 5, 5) == pytest.approx(2.0)
    assert local_stretch(np.diag([0.5, 0.5, 1.0]), 5, 5) == pytest.approx(2.0)
    assert local_stretch(np.diag([1.5, 0.9, 1.0]), 5, 5) == pytest.approx(1.5)
    h = np.array([[1.1, 0.2, 3.0], [-0.1, 0.9, 2.0], [1e-3, 2e-3, 1.0]])
    eps, x, y = 1e-5, 40.0, 70.0

    def f(u: float, v: float) -> np.ndarray:
        p = h @ np.array([u, v, 1.0])
        return p[:2] / p[2]

    jac = np.stack([f(x + eps, y) - f(x - eps, y), f(x, y + eps) - f(x, y - eps)], 1) / (2 * eps)
    sv = np.linalg.svd(jac, compute_uv=False)
    assert local_stretch(h, x, y) == pytest.approx(max(sv[0], 1 / sv[1]), rel=1e-6)
    img = np.zeros((64, 64), np.float32)
    assert stretch_suite(EvalPair("naip-rgb", img, img, np.diag([1.8, 1.0, 1.0])), 1.5) \
        == "naip-rgb (stretch > 1.5)"
    assert stretch_suite(EvalPair("naip-rgb", img, img, np.eye(3)), 1.5) \
        == "naip-rgb (stretch ≤ 1.5)"


def test_evaluate_rejects_a_stretch_split_below_one(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("torch")
    from service.cli import main

    assert main(["evaluate", "--stretch-split", "0.5"]) == 2
    assert "--stretch-split" in capsys.readouterr().err
