"""The dense benchmark's summary (``lab.bench.dense_eval.summarize``): fix and track errors
against ``GT.json`` and against the truth moved by the data README's alignment."""

from __future__ import annotations

import pytest

from lab.bench.dense_eval import STGL, Row, summarize


def _row(error_en: tuple[float, float], track_en: tuple[float, float],
         negative: bool = False) -> Row:
    err = (error_en[0] ** 2 + error_en[1] ** 2) ** 0.5
    track = (track_en[0] ** 2 + track_en[1] ** 2) ** 0.5
    return Row("flight: dense", 50.0, negative, "north", 0, "low_confidence", err, error_en,
               1.0, 100.0, "", None, track, track_en, ((4.0, 0.0), (0.0, 4.0)))


def test_track_against_both_truths() -> None:
    assert STGL.gt_shift_px == (6.0, 1.0) and STGL.gsd_m == 1.0
    # the truth moved by (6, 1) px: 6 m east, 1 m south (image y is south)
    rows = [_row((6.0, -1.0), (6.0, -1.0)), _row((11.0, 0.0), (12.0, -1.0)),
            _row((0.0, 0.0), (0.0, 0.0), negative=True)]
    (s,) = summarize(STGL, rows)
    assert s["within_near"] == 0.5 and s["within_near_shifted_gt"] == 1.0
    assert s["track_within_near"] == 0.5 and s["track_within_near_shifted_gt"] == 1.0
    assert s["track_nees"] == pytest.approx((37.0 + 145.0) / 4.0 / 2)
    assert s["track_nees_shifted_gt"] == pytest.approx((0.0 + 36.0 / 4.0) / 2)
