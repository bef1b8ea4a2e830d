"""Localization benchmark: georeference, flights and the per-frame errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from lab.bench import geometry as geo
from lab.bench.datasets import ImageSource
from lab.bench.localization import (
    Flight,
    Georef,
    LocalizationConfig,
    landsat8_flight,
    render_frame,
    run_localization,
    search_window,
    sine_path,
    stgl_flight,
    summarize_localization,
)
from lab.bench.methods import OpenCVMethod
from lab.bench.metrics import haversine_m
from tests.test_bench_helpers import SHARED_DATA, texture

UTM40 = Georef("EPSG:32640", (1.0, 0.0, 300_000.0, 0.0, -1.0, 2_700_000.0))


def test_georef_one_pixel_is_one_metre() -> None:
    lon, lat = UTM40.to_lonlat(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    assert 54 < lon[0] < 56 and 24 < lat[0] < 25
    d_east = float(haversine_m(lat[0], lon[0], lat[1], lon[1]))
    d_south = float(haversine_m(lat[0], lon[0], lat[2], lon[2]))
    # UTM scale factor near the zone edge is ~1.0003; haversine uses a sphere: within 1 %
    assert d_east == pytest.approx(1.0, rel=0.01)
    assert d_south == pytest.approx(1.0, rel=0.01)


def test_sine_path_keeps_frames_inside_the_map() -> None:
    poses = sine_path(512, 512, 20)
    assert len(poses) == 20
    for cx, cy, rotation in poses:
        assert abs(rotation) <= np.radians(10.0)
        h = geo.similarity(1.0, rotation, cx, cy) @ geo.translation(-80, -64)
        quad = geo.project_polygon(h, geo.rectangle(160, 128))
        assert quad is not None and quad.min() >= 0 and quad.max() <= 512


def test_search_window_contains_the_frame_and_stays_inside_the_reference(tmp_path: Path,
                                                                         ) -> None:
    flight = Flight("toy", ImageSource(("x",)), ImageSource(("x",)),
                    ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), UTM40,
                    sine_path(600, 500, 6))
    for k in range(6):
        x, y, w, h = search_window(flight, k, (600, 500), seed=0)
        assert (w, h) == (384, 384) and 0 <= x <= 600 - w and 0 <= y <= 500 - h
        cx, cy, _ = flight.frames[k]
        assert x <= cx <= x + w and y <= cy <= y + h
        assert search_window(flight, k, (600, 500), seed=0) == (x, y, w, h)
    assert search_window(flight, 0, (200, 150), seed=0) == (0, 0, 200, 150)


def test_flight_with_same_modality_is_localized_exactly(tmp_path: Path) -> None:
    """Frames cut from the reference itself: SIFT must succeed with sub-pixel RMSE, and the
    localization error in metres must equal the pixel error at 1 m/px."""
    ref = texture(400, 400, seed=5)
    path = tmp_path / "map.png"
    cv2.imwrite(str(path), ref)
    flight = Flight("toy", ImageSource((str(path),)), ImageSource((str(path),)),
                    ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), UTM40,
                    sine_path(400, 400, 4))
    frame = render_frame(ref, flight, 1)
    assert frame.shape == (128, 160)
    records = run_localization([flight], [OpenCVMethod("sift")],
                               LocalizationConfig(budgets=(1024,)))
    assert len(records) == 4
    assert all(r.success for r in records), [r.reason for r in records]
    assert all(r.rmse_px < 1.0 for r in records)
    assert all(abs(r.le_m - r.rmse_px) < 1.0 for r in records)
    row = summarize_localization(records)[0]
    assert row.success_rate == 1.0 and row.frames == 4


def test_rejected_frames_count_as_failures(tmp_path: Path) -> None:
    a, b = texture(400, 400, seed=5), texture(400, 400, seed=6)
    cv2.imwrite(str(tmp_path / "a.png"), a)
    cv2.imwrite(str(tmp_path / "b.png"), b)
    flight = Flight("toy", ImageSource((str(tmp_path / "a.png"),)),
                    ImageSource((str(tmp_path / "b.png"),)),
                    ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), UTM40,
                    sine_path(400, 400, 3))
    records = run_localization([flight], [OpenCVMethod("sift")],
                               LocalizationConfig(budgets=(512,)))
    assert not any(r.success for r in records)
    assert summarize_localization(records)[0].success_rate == 0.0


def test_real_flights_ground_truth() -> None:
    if not (SHARED_DATA / "cross_modal").is_dir():
        pytest.skip(f"real data not present: {SHARED_DATA}")
    stgl = stgl_flight(SHARED_DATA, 5)
    # frame → satellite window: the thermal map sits at window px 256..768
    h = np.array(stgl.h_map_to_ref) @ stgl.frame_to_map(0)
    quad, _ = geo.apply(h, geo.rectangle(160, 128))
    assert quad.min() >= 256 and quad.max() <= 768
    l8 = landsat8_flight(SHARED_DATA, 5)
    assert l8.georef.crs == "EPSG:32616" and l8.georef.affine[0] == 30.0
