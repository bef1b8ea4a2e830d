"""Localization benchmark (paper §4.3) on flights built from real thermal imagery.

No real IR flight with a matching georeferenced RGB reference exists in the data, so flights
are cut from real thermal maps along a path and located in the RGB reference. Frames are
north-up up to a residual yaw error (seeded, uniform within ±``YAW_ERROR_DEG``), as after
de-rotating a frame by the INS heading; the direction of travel itself is removed:

- ``stgl``: frames from the STGL FLIR Boson thermal map (512²), reference the 1024² satellite
  window used by the matching benchmark. Synthetic georeference: the full 1536² satellite image
  is given UTM zone 40N (EPSG:32640, the UAE), 1 m/px, north up, top-left corner at
  E 300 000 m, N 2 700 000 m (≈ 24.4° N, 55.0° E).
- ``landsat8``: frames from Landsat-8 TIRS B10 located in the B4/B3/B2 RGB composite, real
  georeference from the GeoTIFFs (EPSG:32616, 30 m).
- ``stgl-rgb-control`` (opt-in): the ``stgl`` path with frames cut from the satellite image
  itself, a same-modality control that checks the pipeline and ground truth.

Each frame is searched in a ``SEARCH_PX``² window of the reference centred on a position prior
(the true centre plus a seeded error of up to ±``PRIOR_ERROR_PX`` px per axis, like an INS
prediction), as the paper cuts its reference into sub-images.

Per frame: homography frame → reference, then on a 10×10 grid of frame points the RMSE (eq. 16,
in reference px) and the localization error (eq. 17 with a correct haversine; mean over the
grid, in metres), plus the error of the frame centre (the UAV's nadir position). A frame is a
success if a homography is accepted and its footprint IoU with the truth is > 0.6 (the §4.1
TP rule). Latency = frame extraction + matching + RANSAC (reference features are computed once
per window offline, as a tile index would). Error statistics are over successes.
"""

from __future__ import annotations

import logging
import math
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from lab.bench import geometry as geo
from lab.bench.datasets import STGL_WINDOW, BenchDataError, ImageSource, read_image
from lab.bench.methods import Method
from lab.bench.metrics import ErrorStats, haversine_m, rmse
from models.homography import HomographyConfig, estimate_homography
from models.types import Features

log = logging.getLogger(__name__)

FRAME_SIZE = (160, 128)
SEARCH_PX = 384  # side of the reference search window around the position prior
YAW_ERROR_DEG = 10.0  # residual frame rotation after de-rotation by the INS heading
PRIOR_ERROR_PX = 40.0  # the prior is off by up to this much in x and y (seeded)
STGL_CRS = "EPSG:32640"
STGL_ORIGIN = (300_000.0, 2_700_000.0)  # easting, northing of the satellite's top-left corner


@dataclass(frozen=True)
class Georef:
    """Reference pixel (corner convention) → map coordinates: an affine (a, b, c, d, e, f),
    X = a·x + b·y + c, Y = d·x + e·y + f, in ``crs``."""

    crs: str
    affine: tuple[float, float, float, float, float, float]

    def to_lonlat(self, xy: NDArray[np.floating]) -> tuple[NDArray[np.float64],
                                                            NDArray[np.float64]]:
        a, b, c, d, e, f = self.affine
        x, y = np.asarray(xy, np.float64)[:, 0], np.asarray(xy, np.float64)[:, 1]
        lon, lat = _transformer(self.crs).transform(a * x + b * y + c, d * x + e * y + f)
        return np.asarray(lon, np.float64), np.asarray(lat, np.float64)


@lru_cache(maxsize=8)
def _transformer(crs: str) -> Any:
    from pyproj import Transformer

    return Transformer.from_crs(crs, "EPSG:4326", always_xy=True)


@dataclass(frozen=True)
class Flight:
    name: str
    thermal: ImageSource  # the map frames are cut from
    reference: ImageSource
    h_map_to_ref: tuple[tuple[float, float, float], ...]
    georef: Georef
    frames: tuple[tuple[float, float, float], ...]  # (cx, cy, rotation rad) in map px
    frame_size: tuple[int, int] = FRAME_SIZE
    search_px: int = SEARCH_PX
    prior_error_px: float = PRIOR_ERROR_PX

    def frame_to_map(self, k: int) -> geo.Matrix:
        cx, cy, rotation = self.frames[k]
        w, h = self.frame_size
        return geo.normalized(geo.similarity(1.0, rotation, cx, cy) @ geo.translation(-w / 2,
                                                                                      -h / 2))


def sine_path(width: int, height: int, n: int, frame_size: tuple[int, int] = FRAME_SIZE,
              amplitude: float = 0.25, yaw_error_deg: float = YAW_ERROR_DEG, seed: int = 0,
              ) -> tuple[tuple[float, float, float], ...]:
    """n frame poses (cx, cy, rotation) along one sine period across a map, each fully inside
    it; rotation = a seeded residual yaw error within ±``yaw_error_deg``."""
    margin = math.hypot(*frame_size) / 2 + 2
    xs = np.linspace(margin, width - margin, n)
    amp = min(amplitude * height, height / 2 - margin)
    t = np.linspace(0.0, 1.0, n)
    ys = height / 2 + amp * np.sin(2 * np.pi * t)
    rng = np.random.default_rng([seed, width, height, n])
    yaw = np.radians(rng.uniform(-yaw_error_deg, yaw_error_deg, n))
    return tuple((float(x), float(y), float(a)) for x, y, a in zip(xs, ys, yaw, strict=True))


def stgl_flight(root: Path, n_frames: int = 20) -> Flight:
    folder = root / "cross_modal" / "stgl_boson"
    if not folder.is_dir():
        raise BenchDataError(f"dataset folder missing: {folder}")
    x0, y0, _, _ = STGL_WINDOW
    e0, n0 = STGL_ORIGIN
    georef = Georef(STGL_CRS, (1.0, 0.0, e0 + x0, 0.0, -1.0, n0 - y0))
    h_map = geo.translation(512 - x0, 512 - y0)
    return Flight("stgl", ImageSource((str(folder / "thermal_512.png"),)),
                  ImageSource((str(folder / "satellite_1536.png"),), STGL_WINDOW),
                  _tuple(h_map), georef, sine_path(512, 512, n_frames))


def stgl_rgb_control_flight(root: Path, n_frames: int = 20) -> Flight:
    """Control: the same path over the same ground, frames cut from the *satellite* image
    (no modality gap). Any method should localize these; zeros here mean a bug."""
    base = stgl_flight(root, n_frames)
    x0, y0, _, _ = STGL_WINDOW
    poses = tuple((cx + 512, cy + 512, a) for cx, cy, a in base.frames)
    return Flight("stgl-rgb-control", ImageSource(base.reference.paths), base.reference,
                  _tuple(geo.translation(-x0, -y0)), base.georef, poses)


def landsat8_flight(root: Path, n_frames: int = 20) -> Flight:
    folder = root / "cross_modal" / "landsat8_tir"
    if not folder.is_dir():
        raise BenchDataError(f"dataset folder missing: {folder}")
    import rasterio

    with rasterio.open(folder / "l8_B4.tif") as ds:
        t = ds.transform
        crs = ds.crs.to_string()
        width, height = ds.width, ds.height
    georef = Georef(crs, (t.a, t.b, t.c, t.d, t.e, t.f))
    return Flight("landsat8", ImageSource((str(folder / "l8_B10.tif"),)),
                  ImageSource(tuple(str(folder / f"l8_B{b}.tif") for b in (4, 3, 2))),
                  _tuple(np.eye(3)), georef, sine_path(width, height, n_frames))


def _tuple(m: geo.Matrix) -> tuple[tuple[float, float, float], ...]:
    return tuple((float(r[0]), float(r[1]), float(r[2])) for r in geo.normalized(m))


FLIGHTS: dict[str, Callable[[Path, int], Flight]] = {
    "stgl": stgl_flight,
    "landsat8": landsat8_flight,
    "stgl-rgb-control": stgl_rgb_control_flight,
}


@dataclass(frozen=True)
class LocRecord:
    flight: str
    method: str
    budget: int
    frame: int
    n_matches: int
    n_inliers: int
    accepted: bool
    reason: str
    iou: float
    success: bool
    rmse_px: float
    le_m: float
    position_error_m: float
    latency_s: float


@dataclass(frozen=True)
class LocalizationConfig:
    budgets: tuple[int, ...] = (2048, 6144)
    seed: int = 0
    grid: int = 10
    homography: HomographyConfig = field(default_factory=HomographyConfig)


def search_window(flight: Flight, k: int, ref_size: tuple[int, int], seed: int,
                  ) -> tuple[int, int, int, int]:
    """(x, y, w, h) of the reference window searched for frame k: a square of
    ``search_px`` centred on a position prior (the true frame centre plus a seeded error of up
    to ``prior_error_px`` per axis), shifted to lie inside the reference."""
    h_true = np.array(flight.h_map_to_ref) @ flight.frame_to_map(k)
    centre, _ = geo.apply(h_true, np.array([[flight.frame_size[0] / 2,
                                             flight.frame_size[1] / 2]]))
    rng = np.random.default_rng([seed, zlib.crc32(flight.name.encode()), k])
    prior = centre[0] + rng.uniform(-flight.prior_error_px, flight.prior_error_px, 2)
    w = min(flight.search_px, ref_size[0])
    h = min(flight.search_px, ref_size[1])
    x = int(np.clip(round(prior[0] - w / 2), 0, ref_size[0] - w))
    y = int(np.clip(round(prior[1] - h / 2), 0, ref_size[1] - h))
    return x, y, w, h


def render_frame(thermal: NDArray[np.generic], flight: Flight, k: int) -> NDArray[np.generic]:
    """Frame k: the thermal map resampled through the frame → map similarity."""
    return geo.warp(thermal, geo.inv(flight.frame_to_map(k)), flight.frame_size)


def locate_frame(flight: Flight, k: int, frame: Features, ref: Features, method: Method,
                 config: LocalizationConfig, t_extract: float,
                 window_origin: tuple[float, float] = (0.0, 0.0)) -> LocRecord:
    """Locate frame k against reference features (of a window at ``window_origin``)."""
    t0 = time.perf_counter()
    matches = method.match(frame, ref)
    cv2.setRNGSeed(config.seed)
    result = estimate_homography(frame.xy[matches.index0].astype(np.float64),
                                 ref.xy[matches.index1].astype(np.float64), config.homography)
    latency = t_extract + time.perf_counter() - t0
    h_true = geo.normalized(np.array(flight.h_map_to_ref) @ flight.frame_to_map(k))
    rect = geo.rectangle(*flight.frame_size)
    if result.matrix is None:
        return LocRecord(flight.name, method.name, 0, k, len(matches), 0, False, result.reason,
                         0.0, False, math.inf, math.inf, math.inf, latency)
    h_est = geo.normalized(geo.translation(*window_origin) @ result.matrix)
    iou = geo.iou(geo.project_polygon(h_est, rect), geo.project_polygon(h_true, rect))
    pts = geo.grid_inside(rect, config.grid)
    est, _ = geo.apply(h_est, pts)
    true, _ = geo.apply(h_true, pts)
    px = np.linalg.norm(est - true, axis=1)
    lon_e, lat_e = flight.georef.to_lonlat(est)
    lon_t, lat_t = flight.georef.to_lonlat(true)
    le = float(np.mean(haversine_m(lat_t, lon_t, lat_e, lon_e)))
    centre = np.array([[flight.frame_size[0] / 2, flight.frame_size[1] / 2]])
    ce, _ = geo.apply(h_est, centre)
    ct, _ = geo.apply(h_true, centre)
    lo_e, la_e = flight.georef.to_lonlat(ce)
    lo_t, la_t = flight.georef.to_lonlat(ct)
    pos = float(haversine_m(la_t, lo_t, la_e, lo_e)[0])
    return LocRecord(flight.name, method.name, 0, k, len(matches), result.n_inliers, True, "",
                     iou, iou > 0.6, rmse(px), le, pos, latency)


def run_localization(flights: Sequence[Flight], methods: Sequence[Method],
                     config: LocalizationConfig, limit: int | None = None,
                     on_step: Callable[[str], None] | None = None) -> list[LocRecord]:
    records: list[LocRecord] = []
    for flight in flights:
        thermal = read_image(flight.thermal)
        reference = read_image(flight.reference)
        n = len(flight.frames) if limit is None else min(limit, len(flight.frames))
        frames = [render_frame(thermal, flight, k) for k in range(n)]
        ref_size = (int(reference.shape[1]), int(reference.shape[0]))
        windows = [search_window(flight, k, ref_size, config.seed) for k in range(n)]
        groups: dict[str, list[Method]] = {}
        for m in methods:
            groups.setdefault(getattr(m, "extractor", m.name), []).append(m)
        for group in groups.values():
            for budget in config.budgets:
                for k, img in enumerate(frames):
                    x, y, w, h = windows[k]
                    # reference features are precomputed in deployment: not in the latency
                    ref = group[0].extract(reference[y:y + h, x:x + w], None, budget)
                    t0 = time.perf_counter()
                    feats = group[0].extract(img, None, budget)
                    t_ext = time.perf_counter() - t0
                    for method in group:
                        rec = locate_frame(flight, k, feats, ref, method, config, t_ext,
                                           (float(x), float(y)))
                        records.append(replace(rec, budget=budget))
                        if on_step is not None:
                            on_step(f"{flight.name}:{method.name}@{budget}")
    order = {m.name: i for i, m in enumerate(methods)}
    records.sort(key=lambda r: (r.flight, order[r.method], -r.budget))
    return records


@dataclass(frozen=True)
class LocRow:
    flight: str
    method: str
    budget: int
    frames: int
    success_rate: float
    rmse_px: ErrorStats
    le_m: ErrorStats
    position_error_m: ErrorStats
    latency_ms: ErrorStats


def summarize_localization(records: Sequence[LocRecord]) -> list[LocRow]:
    groups: dict[tuple[str, str, int], list[LocRecord]] = {}
    for r in records:
        groups.setdefault((r.flight, r.method, r.budget), []).append(r)
    rows = []
    for (flight, method, budget), rs in groups.items():
        ok = [r for r in rs if r.success]
        rows.append(LocRow(flight, method, budget, len(rs), len(ok) / len(rs),
                           ErrorStats.of([r.rmse_px for r in ok]),
                           ErrorStats.of([r.le_m for r in ok]),
                           ErrorStats.of([r.position_error_m for r in ok]),
                           ErrorStats.of([r.latency_s * 1000 for r in rs])))
    return rows
