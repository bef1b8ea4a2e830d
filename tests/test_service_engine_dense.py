"""The engine's dense stage on a synthetic GeoTIFF: a contrast-inverted, blurred frame (another
modality) placed through ``localize`` with the reference's pixels read from the GeoTIFF."""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Iterator
from typing import Any

import cv2
import numpy as np
import pytest

from service.compose import reference_pixels
from service.engine import EngineConfig, Prior, Reference, frame_gsd_m, localize
from tests.conftest_tiles import utm_geotiff
from tiles.extract import SiftExtractor
from tiles.geodesy import haversine_m, map_to_lonlat, parse_crs
from tiles.index import IndexSettings, build_index
from tiles.raster import open_reference
from tiles.store import open_store

GSD = 0.5
HFOV = 60.0


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("dense")
    tif = utm_geotiff(tmp / "ref.tif", height=800, width=900, gsd_m=GSD, nodata_corner=False,
                      seed=5)
    extractor = SiftExtractor()
    build_index(tif, tmp / "cache", extractor, IndexSettings(tile_px=256, overlap_px=32))
    with open_reference(tif) as reader:
        pixels = reader.read_bounds(reader.frame.bounds).pixels
    with contextlib.ExitStack() as stack:
        store = stack.enter_context(open_store(tmp / "cache"))
        source = reference_pixels(stack, store)
        assert source is not None
        yield {"pixels": pixels, "store": store, "extractor": extractor,
               "ref": Reference("synthetic", store, source),
               "blind": Reference("synthetic", store)}


def thermal_like(pixels: np.ndarray, col: float, row: float, size: int, turn_deg: float,
                 ) -> np.ndarray:
    """A frame around (col, row), its content turned counter-clockwise by ``turn_deg`` (the
    frame's top edge faces ``turn_deg`` clockwise from north), grey, inverted and blurred."""
    grey = cv2.cvtColor(pixels, cv2.COLOR_RGB2GRAY)
    m = cv2.getRotationMatrix2D((col, row), turn_deg, 1.0)
    m[:, 2] += [size / 2 - col, size / 2 - row]
    frame = cv2.warpAffine(grey, m, (size, size), borderMode=cv2.BORDER_REFLECT)
    return cv2.GaussianBlur(255 - frame, (0, 0), 1.2)


def latlon(store: Any, col: float, row: float) -> tuple[float, float]:
    f = store.grid.frame
    lon, lat = map_to_lonlat(parse_crs(f.crs), f.west + col * f.gsd_m, f.north - row * f.gsd_m)
    return float(lat), float(lon)


def prior_near(store: Any, col: float, row: float, size: int, **kw: Any) -> Prior:
    lat, lon = latlon(store, col + 30, row - 24)  # 19 m off
    altitude = GSD * size / (2 * math.tan(math.radians(HFOV) / 2))
    return Prior(lat, lon, sigma_m=25.0, altitude_m=altitude, hfov_deg=HFOV, **kw)


DENSE_ONLY = dataclasses.replace(EngineConfig(), dense="only")


def test_dense_only_places_a_frame_sparse_matching_is_not_asked_about(
        world: dict[str, Any]) -> None:
    store, size = world["store"], 224
    col, row = 470.0, 380.0
    frame = thermal_like(world["pixels"], col, row, size, turn_deg=30.0)  # top faces 30°
    prior = prior_near(store, col, row, size, heading_deg=36.0)  # 6° heading error
    fix = localize(frame, prior, [world["ref"]], world["extractor"], DENSE_ONLY)
    assert fix.status == "low_confidence", fix.reason
    assert "dense registration" in fix.reason
    assert fix.lat is not None and fix.lon is not None
    err = haversine_m(*latlon(store, col, row), fix.lat, fix.lon)
    assert err < 2.0, (err, fix.diagnostics)
    assert fix.heading_deg is not None and abs((fix.heading_deg - 30.0 + 180) % 360 - 180) < 3
    assert fix.homography is not None and fix.footprint is not None
    assert fix.frame_gsd_m == pytest.approx(GSD, rel=0.05)
    assert fix.sigma_m is not None and fix.sigma_m >= DENSE_ONLY.dense_sigma_floor_px * GSD
    assert "dense" in fix.diagnostics and "dense" in fix.timings_ms
    assert fix.diagnostics["hypotheses"] == []  # sparse matching did not run


def test_dense_stage_searches_around_the_frames_own_position(world: dict[str, Any]) -> None:
    """A flight's frame whose prior is the track's prediction (``lat``/``lon``, here 200 m
    off with σ 10 m: a window that misses the frame) is placed by the dense stage around its
    own telemetry (``own_position``), so its placement does not depend on the track."""
    store, size = world["store"], 224
    col, row = 470.0, 380.0
    frame = thermal_like(world["pixels"], col, row, size, turn_deg=30.0)
    own = prior_near(store, col, row, size, heading_deg=36.0)
    lat, lon = latlon(store, col - 400, row)  # the track's prediction, 200 m west
    tracked = dataclasses.replace(own, lat=lat, lon=lon, sigma_m=10.0)
    wrong = localize(frame, tracked, [world["ref"]], world["extractor"], DENSE_ONLY)
    assert wrong.lat is None or haversine_m(*latlon(store, col, row), wrong.lat,
                                            wrong.lon) > 50.0
    assert own.sigma_m is not None
    prior = dataclasses.replace(tracked, own_position=(own.lat, own.lon, own.sigma_m))
    fix = localize(frame, prior, [world["ref"]], world["extractor"], DENSE_ONLY)
    assert fix.status == "low_confidence", fix.reason
    assert fix.lat is not None and fix.lon is not None
    assert haversine_m(*latlon(store, col, row), fix.lat, fix.lon) < 2.0
    assert fix.diagnostics["dense_window"] == "own_position"
    assert fix.diagnostics["dense"]["reference_gsd_m"] == pytest.approx(GSD)
    assert fix.prior_distance_m == pytest.approx(
        haversine_m(own.lat, own.lon, fix.lat, fix.lon), abs=0.05)
    # an own window too wide for the flight to confirm a placement in it (3σ = 300 m > the
    # frame's 79 m half diagonal): the track's window is searched, as without own_position
    loose = dataclasses.replace(tracked, own_position=(own.lat, own.lon, 100.0))
    kept = localize(frame, loose, [world["ref"]], world["extractor"], DENSE_ONLY)
    assert "dense_window" not in kept.diagnostics
    assert (kept.lat, kept.lon) == (wrong.lat, wrong.lon)


def test_fallback_keeps_a_verified_sparse_fix(world: dict[str, Any]) -> None:
    store, size = world["store"], 256
    col, row = 400.0, 420.0
    grey = cv2.cvtColor(world["pixels"], cv2.COLOR_RGB2GRAY)
    frame = grey[int(row) - size // 2:int(row) + size // 2, int(col) - size // 2:
                 int(col) + size // 2]
    prior = prior_near(store, col, row, size, heading_deg=0.0)
    fix = localize(frame, prior, [world["ref"]], world["extractor"], EngineConfig())
    assert fix.status == "ok"
    assert "dense" not in fix.diagnostics and "dense" not in fix.timings_ms


def test_dense_stage_says_why_it_could_not_run(world: dict[str, Any]) -> None:
    store, size = world["store"], 224
    frame = thermal_like(world["pixels"], 450.0, 400.0, size, 0.0)
    no_scale = dataclasses.replace(prior_near(store, 450.0, 400.0, size), altitude_m=None)
    fix = localize(frame, no_scale, [world["ref"]], world["extractor"], DENSE_ONLY)
    assert fix.status == "no_match" and "needs altitude_m and hfov_deg" in fix.reason
    fix = localize(frame, prior_near(store, 450.0, 400.0, size), [world["blind"]],
                   world["extractor"], DENSE_ONLY)
    assert fix.status == "no_match" and "no reference pixels" in fix.reason
    capped = dataclasses.replace(DENSE_ONLY, max_search_radius_m=20.0)  # under the frame
    fix = localize(frame, prior_near(store, 450.0, 400.0, size), [world["ref"]],
                   world["extractor"], capped)
    assert fix.status == "no_match" and "larger than the searched window" in fix.reason
    assert "capped at 20 m: IRFIX_MAX_SEARCH_RADIUS_M" in fix.reason


@pytest.mark.parametrize("kind", ["uniform", "noise-free flat gradient"])
def test_featureless_frames_are_a_normal_no_match(world: dict[str, Any], kind: str) -> None:
    size = 160
    frame = np.full((size, size), 90, np.uint8) if kind == "uniform" else \
        np.tile(np.linspace(80, 82, size).astype(np.uint8), (size, 1))
    prior = prior_near(world["store"], 450.0, 400.0, size, heading_deg=0.0)
    fix = localize(frame, prior, [world["ref"]], world["extractor"], EngineConfig())
    assert fix.status in ("no_match", "low_confidence")
    assert fix.status == "no_match", fix.reason
    assert fix.reason


def test_frame_gsd_helper_matches_the_prior_used_here() -> None:
    altitude = GSD * 224 / (2 * math.tan(math.radians(HFOV) / 2))
    assert frame_gsd_m(224, altitude, HFOV) == pytest.approx(GSD)


def test_a_dense_placement_over_nodata_is_measured_as_such() -> None:
    """valid_fraction: the share of reference data under a placed footprint (the dense stage
    refuses placements under DENSE_MIN_VALID_FRACTION)."""
    from service.engine import DENSE_MIN_VALID_FRACTION, valid_fraction

    valid = np.ones((200, 200), bool)
    valid[:, 100:] = False  # the right half is a nodata hole
    shift = np.array([[1.0, 0, 20], [0, 1.0, 50], [0, 0, 1.0]])
    assert valid_fraction(valid, shift, (60, 40)) == pytest.approx(1.0)
    half = np.array([[1.0, 0, 70], [0, 1.0, 50], [0, 0, 1.0]])
    assert valid_fraction(valid, half, (60, 40)) == pytest.approx(0.5, abs=0.05)
    assert valid_fraction(valid, half, (60, 40)) < DENSE_MIN_VALID_FRACTION
    inside = np.array([[1.0, 0, 120], [0, 1.0, 50], [0, 0, 1.0]])
    assert valid_fraction(valid, inside, (60, 40)) == 0.0


def test_a_window_without_room_for_the_frame_over_data_is_ruled_out() -> None:
    """coverable: a necessary condition checked before any correlation — some placement must
    be able to have DENSE_MIN_VALID_FRACTION of its footprint over data."""
    from service.engine import PreparedFrame, coverable

    frame = PreparedFrame(np.zeros((40, 60), np.float32), None, np.eye(3), (60, 40), 0.0, 1.0)
    window = np.zeros((400, 400), bool)
    assert not coverable(window, frame)  # all nodata
    window[100:140, 100:160] = True  # exactly the frame's size
    assert coverable(window, frame)
    speckle = np.zeros((400, 400), bool)
    speckle[::4, ::4] = True  # data on 1 pixel in 16: no footprint can be 80 % covered
    assert not coverable(speckle, frame)
    assert coverable(np.ones((50, 70), bool), frame)  # a window barely larger than the frame


def test_overlapping_references_keep_the_placement_with_the_higher_psr(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Across references the dense fallback ranks placements as ``register_dense`` ranks its
    maps, by PSR, not by the raw peak (a MIND peak and a CFOG peak are not on one scale)."""
    import service.engine as engine

    def estimate(peak: float, psr: float) -> Any:
        result = engine.DenseResult(np.eye(3), 0.0, 1.0, peak, 0.0, psr, 0, 0, np.zeros((0, 2)),
                                    np.zeros((0, 2)), math.nan)
        return engine.DenseEstimate(None, None, result, (10, 10))  # type: ignore[arg-type]

    found = {"high-peak": estimate(0.20, 4.0), "high-psr": estimate(0.08, 9.0)}
    monkeypatch.setattr(engine, "dense_estimate",
                        lambda image, prior, ref, radius, config, progress=None: found[ref])
    monkeypatch.setattr(engine, "dense_fix",
                        lambda est, ref, prior, config, diag: ref)
    near: list[Any] = [("high-peak", 100.0, []), ("high-psr", 100.0, [])]
    picked, why = engine._dense_fallback(np.zeros((8, 8)), Prior(0.0, 0.0), near,
                                         EngineConfig(), {})
    assert (picked, why) == ("high-psr", "")
