"""Decision rules and statistics of the benchmarks (paper eqs. 11–17, with eq. 16–17 fixed).

- Positive pair (the frame's scene is in the reference): TP if a homography is accepted and the
  IoU of the estimated and the true footprint is > 0.6, else FN (a wrong localization is a
  miss, as in the paper).
- Negative pair (a frame against a reference of another scene): TN if the homography is
  rejected or the estimated footprint lies essentially outside the reference (its overlap with
  the reference rectangle, IoU-style ``area(F ∩ R) / area(F)``, is < 0.1), else FP.
- Precision = TP / (TP + FP), recall = TP / (TP + FN), F1 their harmonic mean; 0 when the
  denominator is 0.
- RMSE (eq. 16 as intended): sqrt(mean ‖p_est − p_true‖²) over the evaluation points; the
  printed equation divides the root of the sum by N, which is not an RMSE.
- Localization error (eq. 17 fixed): great-circle distance by the haversine formula
  d = 2R·asin(sqrt(sin²(Δφ/2) + cos φ1·cos φ2·sin²(Δλ/2))), R = 6 378 137 m (the paper's
  radius). The printed equation squares the sine before halving, uses cos(Lat1) twice and
  mixes degrees with the kilometre radius.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

EARTH_RADIUS_M = 6_378_137.0
IOU_POSITIVE = 0.6
IOU_NEGATIVE = 0.1


class Outcome(StrEnum):
    TP = "TP"
    FN = "FN"
    TN = "TN"
    FP = "FP"


def classify_positive(accepted: bool, footprint_iou: float,
                      threshold: float = IOU_POSITIVE) -> Outcome:
    return Outcome.TP if accepted and footprint_iou > threshold else Outcome.FN


def classify_negative(accepted: bool, overlap: float,
                      threshold: float = IOU_NEGATIVE) -> Outcome:
    return Outcome.FP if accepted and overlap >= threshold else Outcome.TN


@dataclass(frozen=True)
class Counts:
    tp: int = 0
    fp: int = 0
    tn: int = 0
    fn: int = 0

    @staticmethod
    def of(outcomes: list[Outcome]) -> Counts:
        def n(kind: Outcome) -> int:
            return sum(o is kind for o in outcomes)

        return Counts(n(Outcome.TP), n(Outcome.FP), n(Outcome.TN), n(Outcome.FN))

    @property
    def precision(self) -> float:
        d = self.tp + self.fp
        return self.tp / d if d else 0.0

    @property
    def recall(self) -> float:
        d = self.tp + self.fn
        return self.tp / d if d else 0.0

    @property
    def f1(self) -> float:
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if p + r > 0 else 0.0


@dataclass(frozen=True)
class ErrorStats:
    """Summary of finite error values (NaN fields when there are none)."""

    n: int
    median: float
    mean: float
    p90: float

    @staticmethod
    def of(values: list[float] | NDArray[np.floating]) -> ErrorStats:
        v = np.asarray(values, dtype=np.float64)
        v = v[np.isfinite(v)]
        if v.size == 0:
            return ErrorStats(0, math.nan, math.nan, math.nan)
        return ErrorStats(int(v.size), float(np.median(v)), float(v.mean()),
                          float(np.percentile(v, 90)))


def rmse(errors: NDArray[np.floating]) -> float:
    e = np.asarray(errors, dtype=np.float64)
    return float(np.sqrt(np.mean(e ** 2))) if e.size else math.nan


def haversine_m(lat1: NDArray[np.floating] | float, lon1: NDArray[np.floating] | float,
                lat2: NDArray[np.floating] | float, lon2: NDArray[np.floating] | float,
                radius_m: float = EARTH_RADIUS_M) -> NDArray[np.float64]:
    """Great-circle distance in metres between points given in degrees (broadcasts)."""
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dphi = p2 - p1
    dlmb = np.radians(np.asarray(lon2, np.float64) - np.asarray(lon1, np.float64))
    a = np.sin(dphi / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dlmb / 2) ** 2
    return np.asarray(2 * radius_m * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0))), np.float64)


def cumulative_curve(values: list[float], thresholds: NDArray[np.floating],
                     total: int | None = None) -> NDArray[np.float64]:
    """Fraction of all cases (``total``, default len(values)) with error ≤ each threshold.

    Non-finite values (failures) count in the total but never under a threshold.
    """
    v = np.asarray(values, dtype=np.float64)
    n = total if total is not None else v.size
    if n == 0:
        return np.zeros(len(thresholds))
    v = v[np.isfinite(v)]
    return np.array([(v <= t).sum() / n for t in thresholds], dtype=np.float64)
