"""Pure helpers of ``lab.training.evaluate`` (no data needed)."""

import numpy as np
import pytest


def test_local_stretch_is_the_largest_scale_change_in_any_direction() -> None:
    from lab.training.evaluate import EvalPair, local_stretch, stretch_suite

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
    from lab.cli import main

    assert main(["evaluate", "--stretch-split", "0.5"]) == 2
    assert "--stretch-split" in capsys.readouterr().err


@pytest.mark.parametrize("flags", [["--draws", "0"], ["--first-draw", "-1"], ["--pairs", "0"]])
def test_evaluate_rejects_empty_draws(flags: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("torch")
    from lab.cli import main

    assert main(["evaluate", *flags]) == 2
    assert "--draws must be >= 1" in capsys.readouterr().err


def test_sign_test_is_the_exact_binomial_tail() -> None:
    from lab.training.evaluate import sign_test_p

    assert sign_test_p(0, 0) == 1.0
    assert sign_test_p(3, 3) == 1.0
    assert sign_test_p(5, 0) == pytest.approx(2 / 32)
    assert sign_test_p(0, 5) == pytest.approx(2 / 32)
    assert sign_test_p(1, 9) == pytest.approx(2 * 11 / 1024)
    assert sign_test_p(20, 0) < 1e-5


def test_compare_pairs_each_method_with_the_baseline_on_the_same_pairs() -> None:
    from lab.training.evaluate import PairResult, compare, compare_markdown

    def row(mma3: float, corner: float) -> PairResult:
        return PairResult(10, (0.0, mma3, mma3), corner)

    base = [row(0.5, 1.0), row(0.5, 1.0), row(0.5, 9.0), row(0.5, float("inf"))]
    better = [row(0.7, 1.0), row(0.6, 5.0), row(0.8, 2.0), row(0.9, 0.5)]
    scored = {"naip-rgb": {"sift": base, "model": better},
              "srif": {"model": better}}  # no baseline there: left out
    table = compare(scored, "sift", resamples=500)
    assert list(table) == ["naip-rgb"] and list(table["naip-rgb"]) == ["model"]
    r = table["naip-rgb"]["model"]
    assert r["pairs"] == 4 and r["mma@3 diff"] == pytest.approx(0.25)
    assert 0.1 - 1e-9 <= r["ci_low"] <= 0.25 <= r["ci_high"] <= 0.4 + 1e-9
    assert (r["wins"], r["losses"]) == (2, 1)  # pairs 3 and 4 gained, pair 2 lost
    assert r["sign_test_p"] == pytest.approx(1.0)
    text = compare_markdown(table, "sift")
    assert "| naip-rgb | model | 4 | +0.250 [" in text and "| 2 / 1 |" in text
    with pytest.raises(ValueError, match="metric"):
        compare(scored, "sift", metric="hacc@3")
    with pytest.raises(ValueError):  # lists of different lengths do not pair up
        compare({"s": {"sift": base, "short": better[:2]}}, "sift")


def test_evaluate_rejects_an_unknown_suite(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("torch")
    from lab.cli import main

    assert main(["evaluate", "--suites", "naip-rgb", "naip-rbg"]) == 2
    err = capsys.readouterr().err
    assert "unknown --suites ['naip-rbg']" in err and "'geotiff-rgb'" in err
