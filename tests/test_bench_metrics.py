"""Decision rules and statistics (paper eqs. 11–17)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lab.bench.metrics import (
    EARTH_RADIUS_M,
    Counts,
    ErrorStats,
    Outcome,
    classify_negative,
    classify_positive,
    cumulative_curve,
    haversine_m,
    rmse,
)


def test_decision_rules() -> None:
    assert classify_positive(True, 0.61) is Outcome.TP
    assert classify_positive(True, 0.6) is Outcome.FN  # strictly greater than 0.6
    assert classify_positive(False, 0.9) is Outcome.FN
    assert classify_negative(False, 1.0) is Outcome.TN
    assert classify_negative(True, 0.05) is Outcome.TN
    assert classify_negative(True, 0.5) is Outcome.FP


def test_precision_recall_f1() -> None:
    c = Counts.of([Outcome.TP] * 6 + [Outcome.FN] * 4 + [Outcome.FP] * 2 + [Outcome.TN] * 8)
    assert (c.tp, c.fn, c.fp, c.tn) == (6, 4, 2, 8)
    assert c.precision == pytest.approx(0.75)
    assert c.recall == pytest.approx(0.6)
    assert c.f1 == pytest.approx(2 * 0.75 * 0.6 / 1.35)
    empty = Counts.of([Outcome.FN, Outcome.TN])
    assert (empty.precision, empty.recall, empty.f1) == (0.0, 0.0, 0.0)


def test_haversine_known_distances() -> None:
    one_degree = math.pi / 180 * EARTH_RADIUS_M
    assert float(haversine_m(10.0, 20.0, 11.0, 20.0)) == pytest.approx(one_degree)
    # along the equator, and a longitude step shrinks with cos(latitude)
    assert float(haversine_m(0.0, 0.0, 0.0, 1.0)) == pytest.approx(one_degree)
    assert float(haversine_m(60.0, 0.0, 60.0, 0.001)) == pytest.approx(
        one_degree * 0.001 * 0.5, rel=1e-4)
    # symmetric, zero on the same point, antipodes = half the circumference
    assert float(haversine_m(1.0, 2.0, 3.0, 4.0)) == pytest.approx(
        float(haversine_m(3.0, 4.0, 1.0, 2.0)))
    assert float(haversine_m(5.0, 5.0, 5.0, 5.0)) == 0.0
    assert float(haversine_m(0.0, 0.0, 0.0, 180.0)) == pytest.approx(math.pi * EARTH_RADIUS_M)


def test_rmse_is_a_root_mean_square() -> None:
    assert rmse(np.array([3.0, 4.0])) == pytest.approx(math.sqrt(12.5))
    assert math.isnan(rmse(np.array([])))


def test_error_stats_and_cumulative_curve() -> None:
    s = ErrorStats.of([1.0, 2.0, 3.0, math.inf])
    assert (s.n, s.median, s.mean) == (3, 2.0, 2.0)
    assert math.isnan(ErrorStats.of([]).median)
    curve = cumulative_curve([1.0, 2.0, math.inf, 5.0], np.array([0.5, 2.0, 10.0]))
    np.testing.assert_allclose(curve, [0.0, 0.5, 0.75])
