"""Engine stages on small synthetic GeoTIFFs (SIFT extractors: fast and deterministic)."""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from models.rotation import ROTATIONS_45, camera_tilt, rotate_image
from models.types import Features
from service.engine import (
    TRACK_WINDOW_MIN_SHARE,
    EngineConfig,
    Prior,
    Reference,
    frame_gsd_m,
    gather_reference,
    homography_covariance,
    localize,
    placement_covariance,
    prepare_frame,
    rotation_order,
    tracked_window,
    validate_prior,
)
from tests.conftest_tiles import utm_geotiff
from tiles.extract import SiftExtractor
from tiles.geodesy import haversine_m, map_to_lonlat, parse_crs
from tiles.index import IndexSettings, build_index
from tiles.raster import open_reference
from tiles.store import TileStore, open_store

GSD = 0.5


class UprightSift(SiftExtractor):
    """SIFT with every keypoint's orientation forced to 0: *not* rotation invariant, like LLFE."""

    name = "sift-upright"
    fixed_size_px: float | None = None  # set: every keypoint's scale forced to it as well

    @property
    def sha256(self) -> str:
        return hashlib.sha256(b"upright " + super().sha256.encode()).hexdigest()

    def extract(self, image: NDArray[Any], *, valid: NDArray[np.bool_] | None = None,
                max_keypoints: int = 2048, score_threshold: float = 0.0) -> Features:
        from models.preprocess import normalize

        grey = (normalize(image, valid) * 255).astype(np.uint8)
        mask = None if valid is None else valid.astype(np.uint8) * 255
        sift = cv2.SIFT_create(nfeatures=max_keypoints,  # type: ignore[attr-defined]
                               contrastThreshold=self.contrast_threshold)
        kps = sift.detect(grey, mask)
        h, w = grey.shape
        if not kps:
            return Features.empty(128, (w, h))
        seen: set[tuple[float, float]] = set()
        upright = []
        for k in kps:  # SIFT repeats a point once per orientation: keep one, upright
            if (round(k.pt[0], 1), round(k.pt[1], 1)) not in seen:
                seen.add((round(k.pt[0], 1), round(k.pt[1], 1)))
                k.angle = 0.0
                if self.fixed_size_px is not None:
                    k.size = self.fixed_size_px
                upright.append(k)
        kps = upright
        kps, desc = sift.compute(grey, kps)
        if desc is None:
            return Features.empty(128, (w, h))
        xy = np.array([k.pt for k in kps], np.float32) + 0.5
        desc = desc.astype(np.float32)
        desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
        scores = np.array([k.response for k in kps], np.float32)
        scores = scores / max(float(scores.max()), 1e-9)
        order = np.argsort(-scores, kind="stable")[:max_keypoints]
        return Features(xy[order], scores[order], desc[order], (w, h))

    @property
    def preprocessing(self) -> Mapping[str, object]:
        return {**super().preprocessing, "upright": True, "fixed_size_px": self.fixed_size_px}


class FixedScaleSift(UprightSift):
    """Upright SIFT at one fixed keypoint size: neither rotation nor scale invariant, like LLFE."""

    name = "sift-fixed-scale"
    fixed_size_px = 12.0


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """A 1100×900 px (550 m × 450 m) UTM reference, indexed in 256 px tiles with SIFT."""
    tmp = tmp_path_factory.mktemp("engine")
    tif = utm_geotiff(tmp / "ref.tif", height=900, width=1100, gsd_m=GSD, nodata_corner=False,
                      seed=3)
    extractor = UprightSift()
    build_index(tif, tmp / "cache", extractor, IndexSettings(tile_px=256, overlap_px=32))
    with open_reference(tif) as reader:
        pixels = reader.read_bounds(reader.frame.bounds).pixels
    with open_store(tmp / "cache") as store:
        yield {"pixels": pixels, "store": store, "extractor": extractor,
               "ref": Reference("synthetic", store)}


def truth(store: TileStore, col: float, row: float) -> tuple[float, float]:
    f = store.grid.frame
    lon, lat = map_to_lonlat(parse_crs(f.crs), f.west + col * f.gsd_m, f.north - row * f.gsd_m)
    return float(lat), float(lon)


def test_prepare_frame_maps_points_consistently() -> None:
    img = np.zeros((100, 200), np.uint8)
    img[10, 20] = 255
    p = prepare_frame(img, Prior(0, 0, altitude_m=100, hfov_deg=90), target_gsd_m=1.0,
                      rotation_deg=90)
    # 200 px over a 200 m footprint: GSD 1 m → no rescale; rotated 90° clockwise: 100×200
    assert frame_gsd_m(200, 100, 90) == pytest.approx(1.0)
    assert p.image.shape == (200, 100) and p.scale == pytest.approx(1.0)
    x, y, w = p.from_original @ np.array([20.5, 10.5, 1.0])
    row, col = np.unravel_index(int(np.argmax(p.image)), p.image.shape)
    assert (col + 0.5, row + 0.5) == pytest.approx((x / w, y / w), abs=0.75)
    assert p.valid is not None and p.valid.mean() > 0.95
    half = prepare_frame(img, Prior(0, 0, altitude_m=50, hfov_deg=90), 1.0, 0.0)
    assert half.image.shape == (50, 100) and half.scale == pytest.approx(0.5)


def test_gather_reference_keeps_each_overlap_point_once(world: dict[str, Any]) -> None:
    ref: Reference = world["ref"]
    keys = ref.store.tile_keys()[:6]
    union = gather_reference(ref, keys)
    total = sum(len(t) for t in (ref.store.get(k) for k in keys) if t is not None)
    assert 0 < len(union.features) < total
    xy = np.round(union.features.xy.astype(np.float64), 1)
    assert len(np.unique(xy, axis=0)) >= 0.97 * len(xy)  # no duplicated overlap points


def test_each_point_of_an_overlap_is_kept_by_exactly_one_tile(world: dict[str, Any]) -> None:
    """A ground point seen by several loaded tiles is kept once: by the tile whose core (its
    centre's step-wide cell) holds it, or where that tile is not loaded, by the loaded tile
    whose centre is nearest."""
    from types import SimpleNamespace

    from service.engine import _owned

    grid = world["ref"].grid
    step, size = grid.step_px, grid.tile_px
    everything = [SimpleNamespace(key=k) for k in grid.tile_keys()]
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, [grid.frame.width, grid.frame.height], (400, 2))
    for loaded in (everything, everything[1::2]):
        origins = np.array([[t.key.col * step, t.key.row * step] for t in loaded], np.float64)
        copies = [(i, j) for i, p in enumerate(pts) for j, o in enumerate(origins)
                  if ((p >= o) & (p < o + size)).all()]
        point, tile = (np.array(c) for c in zip(*copies, strict=True))
        keep = _owned(grid, loaded, origins, pts[point], tile)
        seen = [p for p in range(len(pts)) if (point == p).any()]
        assert sorted(point[keep].tolist()) == seen  # once each
        for p_, t_ in zip(point[keep], tile[keep], strict=True):
            offsets = np.abs(pts[p_] - origins[tile[point == p_]] - size / 2)  # (copies, 2)
            mine = np.abs(pts[p_] - origins[t_] - size / 2)
            if loaded is everything:  # the nearest centre along each axis
                assert (mine <= offsets.min(axis=0) + 1e-9).all()
            assert mine.max() <= offsets.max(axis=1).min() + 1e-9


def test_a_rival_rotation_widens_the_dense_covariance_along_the_two_placements() -> None:
    """A placement alone keeps its σ; a rival 40 px east under another rotation with the same
    peak makes it a half/half mixture: σ² + ¼·(40 px · 0.5 m)² east, nothing north; a weak
    rival widens it less, a rival 30 px south (image y down) along north."""
    best = (0.4, (100.0, 100.0))
    alone = placement_covariance(2.0, 0.5, best, None)
    np.testing.assert_allclose(alone, np.eye(2) * 4.0)
    even = placement_covariance(2.0, 0.5, best, (0.4, (140.0, 100.0)))
    np.testing.assert_allclose(even, [[4.0 + 0.25 * 20.0 ** 2, 0.0], [0.0, 4.0]])
    weak = placement_covariance(2.0, 0.5, best, (0.1, (140.0, 100.0)))
    assert 4.0 < weak[0, 0] < even[0, 0] and weak[1, 1] == pytest.approx(4.0)
    south = placement_covariance(2.0, 1.0, best, (0.4, (100.0, 130.0)))
    np.testing.assert_allclose(south, [[4.0, 0.0], [0.0, 4.0 + 0.25 * 30.0 ** 2]])
    assert np.allclose(placement_covariance(2.0, 0.5, best, (0.0, (140.0, 100.0))), alone)


def test_covariance_is_calibrated_on_noisy_correspondences() -> None:
    """Monte Carlo: the propagated covariance predicts the centre's scatter (NEES ≈ 2)."""
    rng = np.random.default_rng(0)
    h = np.array([[0.9, -0.2, 300.0], [0.25, 0.95, 120.0], [1e-5, -2e-5, 1.0]])
    src = rng.uniform(0, 600, size=(80, 2))
    clean = np.c_[src, np.ones(80)] @ h.T
    clean = clean[:, :2] / clean[:, 2:]
    centre = np.array([300.0, 256.0, 1.0]) @ h.T
    centre = centre[:2] / centre[2]
    nees = []
    for _ in range(200):
        dst = clean + rng.normal(0, 1.5, clean.shape)
        fit, _ = cv2.findHomography(src, dst, 0)
        cov, rmse = homography_covariance(fit, src, dst, (300.0, 256.0), sigma_floor_px=0.0)
        p = fit @ np.array([300.0, 256.0, 1.0])
        err = p[:2] / p[2] - centre
        nees.append(float(err @ np.linalg.solve(cov, err)))
        assert 1.6 < rmse < 2.5  # 2-D RMSE: about sqrt(2) · 1.5 px
    assert 1.6 < float(np.mean(nees)) < 2.5  # χ²(2) has mean 2


@pytest.mark.parametrize(("col", "row", "heading"), [(520, 430, None), (240, 250, 0.0)])
def test_localize_frame_across_tile_borders(world: dict[str, Any], col: int, row: int,
                                            heading: float | None) -> None:
    store = world["store"]
    frame = world["pixels"][row - 128:row + 128, col - 160:col + 160]  # spans 4 tiles
    lat, lon = truth(store, col, row)
    fix = localize(frame, Prior(lat + 2e-4, lon - 2e-4, 50.0, heading_deg=heading),
                   [world["ref"]], world["extractor"])
    assert fix.status == "ok", fix.reason
    assert fix.lat is not None and fix.lon is not None
    assert haversine_m(lat, lon, fix.lat, fix.lon) < 0.5
    assert fix.heading_deg is not None and min(fix.heading_deg, 360 - fix.heading_deg) < 1.0
    assert len(fix.diagnostics["candidate_tiles"]) >= 4
    assert fix.inliers >= 25 and fix.rmse_px is not None and fix.rmse_px < 2.0
    assert fix.covariance_m is not None and fix.sigma_m is not None and fix.sigma_m < 2.0
    assert fix.footprint is not None and len(fix.footprint) == 5
    assert {"extract", "match", "ransac", "total"} <= set(fix.timings_ms)
    h = np.array(fix.homography)
    c = h @ np.array([160.0, 128.0, 1.0])
    assert (c[0] / c[2], c[1] / c[2]) == pytest.approx((fix.x, fix.y), abs=1e-6)


def test_rotation_search_finds_an_unknown_heading(world: dict[str, Any]) -> None:
    store = world["store"]
    col, row = 600, 400
    north_up = world["pixels"][row - 150:row + 150, col - 150:col + 150]
    frame = np.ascontiguousarray(np.rot90(north_up, k=1))  # top edge now faces east
    lat, lon = truth(store, col, row)
    fix = localize(frame, Prior(lat, lon, 40.0), [world["ref"]], world["extractor"])
    assert fix.status == "ok", fix.reason
    assert fix.heading_deg == pytest.approx(90.0, abs=1.0)
    assert fix.diagnostics["rotation_deg"] == 90.0
    assert fix.lat is not None and fix.lon is not None
    assert haversine_m(lat, lon, fix.lat, fix.lon) < 0.5
    told = localize(frame, Prior(lat, lon, 40.0, heading_deg=90.0), [world["ref"]],
                    world["extractor"])
    assert told.status == "ok" and len(told.diagnostics["hypotheses"]) == 1


def test_a_frame_turned_45_degrees_is_found_between_the_right_angles(
        world: dict[str, Any]) -> None:
    store = world["store"]
    col, row = 600, 420
    north_up = world["pixels"][row - 200:row + 200, col - 200:col + 200]
    turned = rotate_image(north_up, 315.0)  # content turned 45° anticlockwise: top faces NE
    h, w = turned.image.shape[:2]
    frame = np.ascontiguousarray(turned.image[h // 2 - 130:h // 2 + 130, w // 2 - 130:w // 2 + 130])
    lat, lon = truth(store, col, row)
    fix = localize(frame, Prior(lat, lon, 40.0), [world["ref"]], world["extractor"])
    assert fix.status == "ok", fix.reason
    assert fix.diagnostics["rotation_deg"] == 45.0
    assert fix.heading_deg == pytest.approx(45.0, abs=1.5)
    assert fix.lat is not None and fix.lon is not None
    assert haversine_m(lat, lon, fix.lat, fix.lon) < 1.0
    # the upright extractor gets nowhere near as far under the right-angle hypotheses alone
    tried = {d["rotation_deg"]: d["inliers"] for d in fix.diagnostics["hypotheses"]}
    assert tried[45.0] > 3 * max(tried[r] for r in (0.0, 90.0, 180.0, 270.0))


@pytest.fixture(scope="module")
def fixed_scale_world(tmp_path_factory: pytest.TempPathFactory,
                      world: dict[str, Any]) -> Iterator[dict[str, Any]]:
    """The same reference indexed with ``FixedScaleSift``."""
    tmp = tmp_path_factory.mktemp("engine-fixed-scale")
    tif = utm_geotiff(tmp / "ref.tif", height=900, width=1100, gsd_m=GSD, nodata_corner=False,
                      seed=3)
    extractor = FixedScaleSift()
    build_index(tif, tmp / "cache", extractor, IndexSettings(tile_px=256, overlap_px=32))
    with open_store(tmp / "cache") as store:
        yield {"pixels": world["pixels"], "store": store, "extractor": extractor,
               "ref": Reference("synthetic", store)}


def test_a_frame_at_twice_the_gsd_is_found_under_the_scale_hypotheses(
        fixed_scale_world: dict[str, Any]) -> None:
    w = fixed_scale_world
    col, row = 560, 440
    crop = w["pixels"][row - 220:row + 220, col - 220:col + 220]
    frame = cv2.resize(crop, (220, 220), interpolation=cv2.INTER_AREA)  # 1 m/px, no altitude
    lat, lon = truth(w["store"], col, row)
    prior = Prior(lat, lon, 40.0, heading_deg=0.0)
    fix = localize(frame, prior, [w["ref"]], w["extractor"])
    assert fix.status == "ok", fix.reason
    # ×√2 already leaves a change this extractor bridges (and stops the search), or ×2
    assert fix.diagnostics["rescale"] in (pytest.approx(2 ** 0.5, abs=1e-3), 2.0)
    assert fix.lat is not None and fix.lon is not None
    assert haversine_m(lat, lon, fix.lat, fix.lon) < 1.5
    assert fix.frame_gsd_m == pytest.approx(1.0, rel=0.05)
    tried = [(d["scale"], d["inliers"]) for d in fix.diagnostics["hypotheses"]]
    assert tried[0][0] == 1.0 and tried[-1][1] > 3 * max(tried[0][1], 4), tried
    # without the hypotheses the fixed-scale extractor cannot bridge the 2× change
    unit = localize(frame, prior, [w["ref"]], w["extractor"],
                    EngineConfig(scales_without_altitude=(1.0,)))
    assert unit.status != "ok"
    # altitude and FOV given: the frame is rescaled once, no scale hypotheses
    told = localize(frame, Prior(lat, lon, 40.0, heading_deg=0.0, altitude_m=110.0,
                                 hfov_deg=90.0), [w["ref"]], w["extractor"])
    assert told.status == "ok" and len(told.diagnostics["hypotheses"]) == 1


def test_prepare_frame_rectifies_an_oblique_frame_to_the_reference_gsd() -> None:
    """With pitch and roll, the prepared frame is a nadir view at the target GSD: ground points
    seen by the tilted camera (``camera_tilt``) land one GSD apart per metre, north up."""
    w, h, hfov, height, heading = 320, 240, 50.0, 80.0, 30.0
    f = 0.5 * w / math.tan(math.radians(hfov) / 2)
    rng = np.random.default_rng(5)
    ground = rng.uniform(-20, 20, (30, 2))  # east, south of the camera (m)
    c, s = math.cos(math.radians(heading)), math.sin(math.radians(heading))
    cam = ground @ np.array([[c, s], [-s, c]]).T  # into the frame's axes (top edge = heading)
    rays = np.c_[cam, np.full(len(cam), height)] @ camera_tilt(15.0, -10.0).T
    raw = np.c_[w / 2 + f * rays[:, 0] / rays[:, 2], h / 2 + f * rays[:, 1] / rays[:, 2]]
    prior = Prior(0, 0, altitude_m=height, hfov_deg=hfov, pitch_deg=15.0, roll_deg=-10.0)
    p = prepare_frame(np.zeros((h, w), np.uint8), prior, target_gsd_m=0.5, rotation_deg=heading)
    got = np.c_[raw, np.ones(len(raw))] @ p.from_original.T
    got = got[:, :2] / got[:, 2:]
    # (canvas sides are whole pixels, rounded per axis: a quarter pixel)
    assert got - got[0] == pytest.approx((ground - ground[0]) / 0.5, abs=0.25)
    assert p.valid is not None and p.valid.shape == p.image.shape[:2]
    assert 0.3 < p.valid.mean() < 0.9  # the trapezoid of the oblique view, turned


def test_refinement_undoes_what_a_tilted_view_costs_a_non_covariant_extractor(
        fixed_scale_world: dict[str, Any]) -> None:
    w = fixed_scale_world
    col, row, side = 560, 440, 300
    tilt = np.array([[1.2, 0.2, 0], [-0.1, 0.8, 0], [8e-4, 1.2e-3, 1.0]])
    centre = np.array([[1, 0, -side / 2], [0, 1, -side / 2], [0, 0, 1.0]])
    to_ref = np.array([[1, 0, col], [0, 1, row], [0, 0, 1.0]]) @ tilt @ centre  # index px
    frame = cv2.warpPerspective(w["pixels"], to_ref, (side, side),
                                flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
    c = to_ref @ np.array([side / 2 - 0.5, side / 2 - 0.5, 1.0])
    lat, lon = truth(w["store"], c[0] / c[2] + 0.5, c[1] / c[2] + 0.5)
    prior = Prior(lat, lon, 30.0, heading_deg=0.0)
    errors = {}
    for refine in (False, True):
        fix = localize(frame, prior, [w["ref"]], w["extractor"],
                       EngineConfig(refine_passes=2 if refine else 0))
        assert fix.status == "ok" and fix.lat is not None and fix.lon is not None, fix.reason
        errors[refine] = haversine_m(lat, lon, fix.lat, fix.lon)
        assert ("refinement" in fix.diagnostics) == refine
        if refine:
            assert fix.diagnostics["refinement"]["accepted"], fix.diagnostics["refinement"]
            assert fix.inliers == fix.diagnostics["refinement"]["inliers_after"]
    assert errors[True] < 0.1 and errors[True] < 0.5 * errors[False], errors


def test_a_heading_hint_is_tried_first_and_only_ordered_the_search(
        world: dict[str, Any]) -> None:
    hint = Prior(0.0, 0.0, heading_hint_deg=100.0)
    assert rotation_order(hint, ROTATIONS_45)[:3] == (100.0, 90.0, 135.0)
    assert sorted(rotation_order(hint, ROTATIONS_45)[1:]) == sorted(ROTATIONS_45)
    assert rotation_order(Prior(0.0, 0.0, heading_deg=-90.0, heading_hint_deg=5.0),
                          ROTATIONS_45) == (270.0,)
    assert rotation_order(Prior(0.0, 0.0), ROTATIONS_45) == ROTATIONS_45
    store = world["store"]
    col, row = 600, 400
    frame = np.ascontiguousarray(np.rot90(world["pixels"][row - 150:row + 150,
                                                          col - 150:col + 150], k=1))
    lat, lon = truth(store, col, row)
    # the last fix said 93°: tried first, the frame (truly 90°) verifies at once
    fix = localize(frame, Prior(lat, lon, 40.0, heading_hint_deg=93.0), [world["ref"]],
                   world["extractor"])
    assert fix.status == "ok" and fix.diagnostics["rotation_deg"] == 93.0
    assert len(fix.diagnostics["hypotheses"]) == 1
    # a wrong hint costs tries, not the fix
    wrong = localize(frame, Prior(lat, lon, 40.0, heading_hint_deg=250.0), [world["ref"]],
                     world["extractor"])
    assert wrong.status == "ok" and wrong.diagnostics["rotation_deg"] == 90.0
    assert wrong.heading_deg == pytest.approx(90.0, abs=1.0)
    assert validate_prior(Prior(0.0, 0.0, heading_hint_deg=float("nan")))


def test_altitude_and_fov_rescale_a_finer_frame(world: dict[str, Any]) -> None:
    store = world["store"]
    col, row = 550, 450
    patch = world["pixels"][row - 100:row + 100, col - 120:col + 120]
    fine = cv2.resize(patch, (480, 400), interpolation=cv2.INTER_CUBIC)  # 0.25 m/px
    altitude = 100.0
    hfov = float(np.degrees(2 * np.arctan(480 * 0.25 / 2 / altitude)))
    lat, lon = truth(store, col, row)
    fix = localize(fine, Prior(lat, lon, 30.0, altitude_m=altitude, heading_deg=0.0,
                               hfov_deg=hfov), [world["ref"]], world["extractor"])
    assert fix.status == "ok", fix.reason
    assert fix.diagnostics["rescale"] == pytest.approx(0.5, abs=0.01)
    assert fix.frame_gsd_m == pytest.approx(0.25, rel=0.05)
    assert fix.lat is not None and fix.lon is not None
    assert haversine_m(lat, lon, fix.lat, fix.lon) < 0.5


def test_unmatchable_and_uncovered_frames_are_results_not_errors(world: dict[str, Any]) -> None:
    store = world["store"]
    lat, lon = truth(store, 500, 400)
    noise = np.random.default_rng(1).integers(0, 255, (256, 320), dtype=np.uint8)
    fix = localize(noise, Prior(lat, lon, 30.0, heading_deg=0.0), [world["ref"]],
                   world["extractor"])
    assert fix.status == "no_match" and fix.reason and fix.lat is None
    far = localize(noise, Prior(lat + 0.5, lon, 30.0), [world["ref"]], world["extractor"])
    assert far.status == "out_of_coverage" and far.lat is None


def test_validate_prior_names_the_problem() -> None:
    assert validate_prior(Prior(10, 20)) == []
    problems = validate_prior(Prior(95, 200, sigma_m=-1, hfov_deg=0))
    assert any("lat" in p for p in problems) and any("lon" in p for p in problems)
    assert any("prior_sigma_m" in p for p in problems) and any("hfov" in p for p in problems)
    assert any("off nadir" in p for p in validate_prior(Prior(10, 20, pitch_deg=46)))


def test_engine_config_defaults_try_every_45_degrees_right_angles_first() -> None:
    assert EngineConfig().rotations_deg == (0.0, 90.0, 180.0, 270.0, 45.0, 135.0, 225.0, 315.0)


def test_settings_set_the_scale_hypotheses_and_reject_a_factor_below_one() -> None:
    from pydantic import ValidationError

    from service.compose import engine_config
    from service.settings import Settings

    assert engine_config(Settings()).scales_without_altitude == pytest.approx(
        (1.0, 2 ** -0.5, 2 ** 0.5, 0.5, 2.0))
    assert engine_config(Settings(max_unknown_scale=1.0)).scales_without_altitude == (1.0,)
    with pytest.raises(ValidationError, match="max_unknown_scale"):
        Settings(max_unknown_scale=0.5)


def test_settings_set_the_homography_refit(monkeypatch: pytest.MonkeyPatch) -> None:
    from pydantic import ValidationError

    from service.compose import engine_config
    from service.engine import homography_config
    from service.settings import Settings

    assert homography_config(engine_config(Settings())).refit_px == 1.5
    monkeypatch.setenv("IRFIX_RANSAC_REFIT_PX", "0")
    assert homography_config(engine_config(Settings())).refit_px == 0.0
    with pytest.raises(ValidationError, match="ransac_refit_px"):
        Settings(ransac_refit_px=-1.0)


def test_reference_gsd(world: dict[str, Any]) -> None:
    assert world["ref"].gsd_m == pytest.approx(GSD)
    assert isinstance(Path(world["store"].cache_dir), Path)


def test_a_predicted_homography_is_matched_once_and_a_wrong_one_falls_back(
        world: dict[str, Any]) -> None:
    """The track's prediction (frame px → working px): one warp-and-match replaces the
    hypothesis search; a prediction that does not verify costs that one try, not the fix."""
    store = world["store"]
    col, row = 600, 400
    frame = np.ascontiguousarray(np.rot90(world["pixels"][row - 150:row + 150,
                                                          col - 150:col + 150], k=1))
    lat, lon = truth(store, col, row)
    # the frame's top edge faces east: frame (x, y) → working (col − 150 + y·…): exact, then
    # off by 6 px and 3°, as a prediction from the previous fix and the odometry would be
    exact = np.array([[0.0, -1.0, col + 150], [1.0, 0.0, row - 150], [0, 0, 1]])
    turn = np.radians(3.0)
    off = np.array([[np.cos(turn), -np.sin(turn), 6.0], [np.sin(turn), np.cos(turn), -4.0],
                    [0, 0, 1]]) @ exact
    for predicted in (exact, off):
        prior = Prior(lat, lon, 10.0, predicted_px=tuple(map(tuple, predicted)),
                      predicted_reference="synthetic")
        fix = localize(frame, prior, [world["ref"]], world["extractor"])
        assert fix.status == "ok", fix.reason
        assert fix.diagnostics["tracked"]["accepted"] is True
        assert fix.diagnostics["hypotheses"] == []  # no search
        assert fix.heading_deg == pytest.approx(90.0, abs=1.0)
        assert haversine_m(lat, lon, fix.lat or 0.0, fix.lon or 0.0) < 0.5
        assert "extract" not in fix.timings_ms and "track" in fix.timings_ms
    far = np.array([[1.0, 0, 300.0], [0, 1.0, 0.0], [0, 0, 1]]) @ exact  # 150 m east, wrong
    prior = Prior(lat, lon, 40.0, predicted_px=tuple(map(tuple, far)),
                  predicted_reference="synthetic")
    fix = localize(frame, prior, [world["ref"]], world["extractor"])
    assert fix.status == "ok" and fix.diagnostics["tracked"]["accepted"] is False
    assert len(fix.diagnostics["hypotheses"]) >= 1
    assert haversine_m(lat, lon, fix.lat or 0.0, fix.lon or 0.0) < 0.5
    other = Prior(lat, lon, 40.0, predicted_px=tuple(map(tuple, exact)),
                  predicted_reference="not-loaded")
    assert "tracked" not in localize(frame, other, [world["ref"]],
                                     world["extractor"]).diagnostics


def test_a_tracked_frame_is_matched_in_its_middle_when_the_last_frame_had_inliers_to_spare(
        world: dict[str, Any]) -> None:
    """With the previous frame's inliers (over its whole frame) well above what accepts a
    fix, only the middle of the frame is extracted and the fix is as good; where that middle
    gives fewer than ``early_accept_inliers`` the whole frame is matched after it."""
    store = world["store"]
    col, row = 600, 400
    frame = np.ascontiguousarray(world["pixels"][row - 150:row + 150, col - 150:col + 150])
    lat, lon = truth(store, col, row)
    exact = np.array([[1.0, 0.0, col - 150], [0.0, 1.0, row - 150], [0, 0, 1]])
    prior = Prior(lat, lon, 10.0, predicted_px=tuple(map(tuple, exact)),
                  predicted_reference="synthetic", predicted_inliers=2000)
    fix = localize(frame, prior, [world["ref"]], world["extractor"])
    window = fix.diagnostics["tracked"]["window"]
    assert fix.status == "ok" and window["used"] is True
    assert window["share"] == pytest.approx(TRACK_WINDOW_MIN_SHARE, abs=0.02)
    assert haversine_m(lat, lon, fix.lat or 0.0, fix.lon or 0.0) < 0.5
    whole = localize(frame, dataclasses.replace(prior, predicted_inliers=None),
                     [world["ref"]], world["extractor"])
    assert "window" not in whole.diagnostics["tracked"]
    # the footprint is the whole frame's, not the window's: corners within ~0.2 m
    assert np.array(fix.footprint) == pytest.approx(np.array(whole.footprint), abs=2e-6)
    strict = EngineConfig(early_accept_inliers=10_000)  # no middle is ever enough
    fallback = localize(frame, dataclasses.replace(prior, predicted_inliers=10 ** 6),
                        [world["ref"]], world["extractor"], strict)
    assert fallback.diagnostics["tracked"]["window"]["used"] is False
    assert fallback.status == "ok" and fallback.inliers > window["inliers"]


def test_the_tracked_window_is_the_frames_middle_and_keeps_its_pixel_mapping() -> None:
    image = np.arange(200 * 300, dtype=np.float32).reshape(200, 300)
    frame = prepare_frame(image, Prior(0.0, 0.0), 1.0, 0.0)
    config = EngineConfig(early_accept_inliers=60)
    assert tracked_window(frame, None, config) is None
    assert tracked_window(frame, 130, config) is None  # the window would be the whole frame
    win = tracked_window(frame, 240, config)  # 2 × 60 / 240: half the frame
    assert win is not None
    h, w = win.image.shape
    assert h * w / (200 * 300) == pytest.approx(0.5, abs=0.01)
    least = tracked_window(frame, 10_000, config)
    assert least is not None
    assert least.image.size / (200 * 300) == pytest.approx(TRACK_WINDOW_MIN_SHARE, abs=0.01)
    centre = win.from_original @ np.array([150.0, 100.0, 1.0])
    assert centre[:2] / centre[2] == pytest.approx((w / 2, h / 2), abs=1.0)
    x0, y0 = 150 - w // 2, 100 - h // 2
    assert np.array_equal(win.image, image[y0:y0 + h, x0:x0 + w])
    assert win.original_size == frame.original_size
