"""Flights as sequences: simulated UAV flights through the service's job path and alone.

    irfix-lab bench flights [--methods llfe sift] [--flights NAME ...|all] [--json PATH]

Frames are rendered from real reference imagery (``lab.bench.flightsim``): the rasterio COG
(``geotiff/rasterio/cogeo.tif``, EPSG:3857, ~0.47 m/px on the ground, ~480 m across) and the
STGL Bing satellite image (``cross_modal/stgl_boson/satellite_1536.png``, given UTM 40N at
1 m/px, 1536 m across). The COG takes the slow flight at 120 m (footprint 112 × 90 m); the
STGL image the fast ones at 250 m (233 × 187 m) — at 25 m/s a 40 s flight covers 1 km.

Per method (``llfe`` = the default LLFE model, ``sift`` = the OpenCV baseline; each with its
own index of the same references) and flight, two runs:

* tracking: the whole flight as one batch job (``Store.create_job`` + the service's own
  ``JobRunner.run_job``, odometry and all), priors from telemetry or from the track; then
  ``trajectory.flight_track`` over the stored fixes; ms per frame from commit to commit;
* cold: every frame alone through ``localize_bytes`` with its own telemetry; a frame without
  gets the previous frame's truth + 50 m (σ 100 m, no heading).

The gap flight's reference is a copy of the STGL GeoTIFF with a nodata hole over ten frames'
footprints (the frames themselves come from the original imagery).

The ``thermal-*`` flights are rendered from the real STGL night-thermal map
(``cross_modal/stgl_boson/thermal_512.png``, FLIR Boson, 512 m across) placed on the satellite's
grid where the data README's alignment puts it (``GT.json``'s 512 px plus 6 px east and 1 px
south, ``lab.bench.dense_eval.STGL``), against the satellite as the reference: the product's
case, with fix errors of metres (the truth itself is ±8 px by the README) instead of the
centimetres of frames rendered from the reference. 256×204 frames at 220 m (205 × 163 m,
0.8 m/px), so that a turn stays on the map.

Reported: share of frames placed; fix and smoothed-track error (median, p95, max, m); the
smoothed error inside the gap; NEES of the smoothed track (mean of eᵀP⁻¹e with P the point's
``position_cov_m2``; 2 when honest, with the χ²(2N)/N 95 % band) and the share beyond 3σ
(eᵀP⁻¹e > 11.83); p50 and mean ms per frame (in brackets: the engine alone); frames over their time
budget (where fixes report one); then the issue's goals, ✓ or ✗.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from lab.bench.dense_eval import STGL, scene_images
from lab.bench.flightsim import (
    Camera,
    FlightPlan,
    Leg,
    RefImage,
    SimFrame,
    fits,
    fly,
    hole_px,
    in_hole,
    inside,
    load_reference,
    write_png_reference,
    write_with_hole,
)
from models.registry import DEFAULT_MODEL
from service.engine import Prior
from service.sequence import PRIOR_FIELDS
from service.settings import Settings
from service.store import NewFrame, PendingFrame
from service.trajectory import Track, flight_track
from tiles.extract import FeatureExtractor, load_extractor
from tiles.geodesy import haversine_m, lonlat_to_map, map_to_lonlat, parse_crs
from tiles.index import IndexSettings, build_index

if TYPE_CHECKING:
    from service.api.context import ServiceContext

log = logging.getLogger(__name__)

T0 = 1_717_000_000.0
CHI2_2DOF_3SIGMA = 11.83
WRONG_FIX_M = 20.0
GOAL_TRACK_M, GOAL_GAP_M, GOAL_SPEEDUP = 3.0, 10.0, 2.0
PLACED = ("ok", "low_confidence")
METHODS: dict[str, str] = {"llfe": DEFAULT_MODEL, "sift": "sift"}
STGL_CRS, STGL_WEST, STGL_NORTH = "EPSG:32640", 300_000.0, 2_700_000.0

COGEO_CAM = Camera(size_px=(320, 256), hfov_deg=50.0, altitude_m=120.0)
STGL_CAM = Camera(size_px=(320, 256), hfov_deg=50.0, altitude_m=250.0)
THERMAL_CAM = Camera(size_px=(256, 204), hfov_deg=50.0, altitude_m=220.0)
THERMAL = "stgl-thermal"
FLIGHTS: dict[str, FlightPlan] = {p.name: p for p in (
    # 5 m/s every 2 s: 150 m east, a 90° left turn at 10 °/s (9 s, radius 29 m), 150 m north
    FlightPlan("turn90-5mps-2s", "cogeo", 5.0, 2.0, (-120.0, -100.0), 90.0,
               (Leg(20.0), Leg(9.0, -10.0), Leg(30.0)), COGEO_CAM, seed=1),
    # 25 m/s every 1 s: 350 m east, a U-turn right at 18 °/s (10 s, radius 80 m), 350 m west
    FlightPlan("uturn-25mps-1s", "stgl", 25.0, 1.0, (-400.0, 250.0), 90.0,
               (Leg(14.0), Leg(10.0, 18.0), Leg(14.0)), STGL_CAM, seed=2),
    # 15 m/s every 0.5 s: 90 m north-east, a 90° left turn at 9 °/s (10 s, radius 95 m), 90 m
    FlightPlan("turn90-15mps-0.5s", "stgl", 15.0, 0.5, (-300.0, -400.0), 45.0,
               (Leg(6.0), Leg(10.0, -9.0), Leg(6.0)), STGL_CAM, seed=3),
    # 15 m/s every 1 s: 180 m east, a 90° right turn at 9 °/s (10 s, radius 95 m), 270 m
    # south; frames 10–19, through the turn, over a nodata hole in the reference
    FlightPlan("gap-turn-15mps-1s", "stgl", 15.0, 1.0, (-450.0, -150.0), 90.0,
               (Leg(12.0), Leg(10.0, 9.0), Leg(18.0)), STGL_CAM, gap=(10, 10), seed=4),
    # night thermal over the satellite: 10 m/s every 1 s, 80 m east, a U-turn left at 15 °/s
    # (12 s, radius 38 m), 80 m west; 70 m east, a 90° left turn at 12 °/s (radius 48 m), 80 m
    # north
    FlightPlan("thermal-uturn-10mps-1s", "stgl", 10.0, 1.0, (-80.0, -60.0), 90.0,
               (Leg(8.0), Leg(12.0, -15.0), Leg(8.0)), THERMAL_CAM, imagery=THERMAL, seed=7),
    FlightPlan("thermal-turn90-10mps-1s", "stgl", 10.0, 1.0, (-90.0, -70.0), 90.0,
               (Leg(7.0), Leg(7.5, -12.0), Leg(8.0)), THERMAL_CAM, imagery=THERMAL, seed=8),
    # more (not in the default set): a slow U-turn, a fast straight line on the COG
    FlightPlan("uturn-5mps-1s", "cogeo", 5.0, 1.0, (-110.0, 60.0), 90.0,
               (Leg(24.0), Leg(12.0, 15.0), Leg(24.0)), COGEO_CAM, seed=5),
    FlightPlan("straight-15mps-0.5s", "cogeo", 15.0, 0.5, (-150.0, -130.0), 45.0,
               (Leg(20.0),), COGEO_CAM, seed=6),
)}
DEFAULT_FLIGHTS = ("turn90-5mps-2s", "uturn-25mps-1s", "turn90-15mps-0.5s",
                   "gap-turn-15mps-1s", "thermal-uturn-10mps-1s", "thermal-turn90-10mps-1s")


@dataclass(frozen=True)
class FrameRow:
    """One frame of one run: its fix, its smoothed point, the errors and the time spent."""

    method: str
    flight: str
    mode: str  # tracking | cold
    frame: int
    in_gap: bool
    has_telemetry: bool
    status: str
    stage: str | None  # keypoints | dense (placed fixes)
    prior_source: str | None
    fix_error_m: float | None
    track_error_m: float | None
    nees: float | None
    ms: float | None
    engine_ms: float | None  # the fix's own timings_ms.total (localize alone)
    budget_s: float | None
    spent_s: float | None


@dataclass(frozen=True)
class Stats:
    median: float
    p95: float
    max: float

    @staticmethod
    def of(values: Sequence[float]) -> Stats | None:
        if not values:
            return None
        v = np.asarray(values, np.float64)
        return Stats(float(np.median(v)), float(np.percentile(v, 95)), float(v.max()))


@dataclass(frozen=True)
class RunSummary:
    """One (method, flight, mode) run."""

    method: str
    flight: str
    mode: str
    frames: int
    placed_share: float
    wrong_fixes: int  # placed more than WRONG_FIX_M from the truth
    track_share: float
    fix_error_m: Stats | None
    track_error_m: Stats | None
    gap_track_error_m: Stats | None
    nees_mean: float | None
    nees_band: tuple[float, float] | None
    beyond_3sigma_share: float | None
    ms_p50: float | None
    ms_mean: float | None  # the flight's time per frame (total / frames)
    engine_ms_p50: float | None
    over_budget: int | None


# ---------------------------------------------------------------------------------------------
# metrics


def nees(error_en_m: tuple[float, float], cov_m2: Sequence[Sequence[float]]) -> float:
    """eᵀ P⁻¹ e."""
    e = np.asarray(error_en_m, np.float64)
    return float(e @ np.linalg.solve(np.asarray(cov_m2, np.float64), e))


def chi2_quantile(dof: int, p: float) -> float:
    """χ² quantile (Wilson–Hilferty; within 0.5 % for dof ≥ 10)."""
    z = {0.025: -1.959964, 0.975: 1.959964, 0.5: 0.0}[p]
    a = 2.0 / (9.0 * dof)
    return float(dof * (1 - a + z * math.sqrt(a)) ** 3)


def nees_band(points: int) -> tuple[float, float]:
    """95 % band of the mean of ``points`` independent χ²(2) values."""
    return (chi2_quantile(2 * points, 0.025) / points, chi2_quantile(2 * points, 0.975) / points)


def error_en_m(crs: str, truth_lonlat: tuple[float, float], lonlat: tuple[float, float],
               ) -> tuple[float, float]:
    """East/north error (m) in the metric ``crs`` (the track's)."""
    c = parse_crs(crs)
    te, tn = lonlat_to_map(c, *truth_lonlat)
    e, n = lonlat_to_map(c, *lonlat)
    return float(e - te), float(n - tn)


def over_budget(fix: dict[str, Any]) -> tuple[float | None, float | None]:
    """(budget_s, spent_s) from ``diagnostics["budget"]`` when the fix has one."""
    budget = (fix.get("diagnostics") or {}).get("budget")
    if not isinstance(budget, dict):
        return None, None
    limit = next((budget[k] for k in ("budget_s", "limit_s", "total_s") if k in budget), None)
    spent = budget.get("spent_s")
    return (None if limit is None else float(limit)), (None if spent is None else float(spent))


# ---------------------------------------------------------------------------------------------
# references and caches


def reference_for(name: str, data: Path, work: Path) -> RefImage:
    """``cogeo`` (the real COG as is) or ``stgl`` (the satellite PNG as a UTM 40N GeoTIFF)."""
    if name == "cogeo":
        path = data / "geotiff" / "rasterio" / "cogeo.tif"
        if not path.exists():
            raise FileNotFoundError(f"reference not found: {path}")
        return load_reference(name, path)
    png = data / "cross_modal" / "stgl_boson" / "satellite_1536.png"
    bgr = cv2.imread(str(png))
    if bgr is None:
        raise FileNotFoundError(f"reference not found: {png}")
    rgb = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), np.uint8)
    tif = write_png_reference(rgb, work / "refs" / "stgl-satellite.tif", STGL_CRS, STGL_WEST,
                              STGL_NORTH, 1.0)
    return load_reference(name, tif)


def thermal_world(ref: RefImage, data: Path,
                  ) -> tuple[RefImage, tuple[float, float, float, float]]:
    """The STGL night-thermal map on the satellite reference's grid, placed by the data
    README's alignment (frames are rendered from it; the service indexes the satellite), and
    the box it covers (reference px)."""
    _, thermal = scene_images(STGL, data)
    shift_x, shift_y = STGL.gt_shift_px or (0.0, 0.0)
    x0, y0 = int(STGL.offset_px + shift_x), int(STGL.offset_px + shift_y)
    h, w = thermal.shape[:2]
    canvas = np.zeros_like(ref.pixels)
    canvas[y0:y0 + h, x0:x0 + w] = thermal[..., None] if thermal.ndim == 2 else thermal[..., :3]
    return dataclasses.replace(ref, name=THERMAL, pixels=canvas), (x0, y0, x0 + w, y0 + h)


def gap_reference(ref: RefImage, plan: FlightPlan, frames: Sequence[SimFrame], work: Path,
                  ) -> tuple[Path, frozenset[int]]:
    """The reference with the plan's hole (written once) and the frames wholly inside it."""
    if plan.gap is None:
        return ref.path, frozenset()
    first, count = plan.gap
    box = hole_px(frames[first:first + count])
    tif = work / "refs" / f"{plan.name}-hole-{'-'.join(map(str, box))}.tif"
    if not tif.exists():
        write_with_hole(ref.path, tif, box)
    return tif, frozenset(in_hole(frames, box))


def cache_for(tif: Path, extractor: FeatureExtractor, work: Path) -> Path:
    """The index of ``tif`` for ``extractor`` under ``work/cache`` (reused when up to date)."""
    cache = work / "cache" / f"{tif.stem}-{extractor.name}"
    report = build_index(tif, cache, extractor, IndexSettings(tile_px=512, overlap_px=64))
    log.info("index %s: %s (%.1f s)", cache.name, report.status, report.elapsed_s)
    return cache


# ---------------------------------------------------------------------------------------------
# the two runs


def png_bytes(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def frame_id(plan: FlightPlan, frame: SimFrame) -> str:
    return f"{plan.name}-{frame.index:03d}.png"


def run_tracking(ctx: ServiceContext, plan: FlightPlan, frames: Sequence[SimFrame],
                 blobs: Sequence[bytes]) -> tuple[list[dict[str, Any]], dict[str, float]]:
    """The flight as one batch job run by the service's own job runner (``run_job``, called
    here rather than from its thread): the stored fixes and each frame's wall time (ms, by
    frame id: from the previous frame's commit to its own, prior, odometry and all)."""
    if ctx.store is None or ctx.runner is None:
        raise RuntimeError("service context not open")
    job = f"job-{plan.name}"
    ctx.store.create_job(job, plan.name, [
        NewFrame(frame_id(plan, f), T0 + f.t_s, f.telemetry, b)
        for f, b in zip(frames, blobs, strict=True)], defaults=flight_defaults(plan))
    start = datetime.now(UTC)
    ctx.runner.run_job(job)
    fixes = ctx.store.fixes(plan.name)
    ms, last = {}, start
    for fx in sorted(fixes, key=lambda f: str(f["received_utc"])):
        done = datetime.fromisoformat(str(fx["received_utc"]).replace("Z", "+00:00"))
        ms[str(fx["frame_id"])] = (done - last).total_seconds() * 1000
        last = done
    return fixes, ms


def flight_defaults(plan: FlightPlan) -> dict[str, Any]:
    """The upload's defaults: the camera's FOV and the planned height (no position)."""
    return {"altitude_m": plan.camera.altitude_m, "hfov_deg": plan.camera.hfov_deg}


def cold_prior(plan: FlightPlan, frames: Sequence[SimFrame], k: int,
               rng: np.random.Generator, local_crs: str) -> Prior:
    """A frame's own telemetry, else the previous frame's truth + 50 m (σ 100, no heading)."""
    tel = frames[k].telemetry
    if tel is not None:
        return Prior(lat=tel["lat"], lon=tel["lon"], sigma_m=tel["prior_sigma_m"],
                     altitude_m=tel["altitude_m"], heading_deg=tel["heading_deg"],
                     hfov_deg=tel["hfov_deg"])
    prev = frames[max(k - 1, 0)]
    a = float(rng.uniform(0, 2 * math.pi))
    lon, lat = map_to_lonlat(parse_crs(local_crs), prev.east_m + 50 * math.sin(a),
                             prev.north_m + 50 * math.cos(a))
    return Prior(lat=float(lat), lon=float(lon), sigma_m=100.0,
                 altitude_m=plan.camera.altitude_m, hfov_deg=plan.camera.hfov_deg)


def run_cold(ctx: ServiceContext, plan: FlightPlan, frames: Sequence[SimFrame],
             blobs: Sequence[bytes], local_crs: str,
             ) -> tuple[list[dict[str, Any]], dict[str, float]]:
    """Every frame alone through ``localize_bytes``: the fixes and ms per frame."""
    rng = np.random.default_rng(plan.seed + 1000)
    fixes, ms = [], {}
    for k, (f, b) in enumerate(zip(frames, blobs, strict=True)):
        name = frame_id(plan, f)
        prior = cold_prior(plan, frames, k, rng, local_crs)
        t = time.perf_counter()
        fixes.append(ctx.localize_bytes(b, name, prior, {"frame_id": name, "t": T0 + f.t_s}))
        ms[name] = (time.perf_counter() - t) * 1000
    return fixes, ms


def run_live(ctx: ServiceContext, plan: FlightPlan, frames: Sequence[SimFrame],
             blobs: Sequence[bytes], local_crs: str,
             ) -> tuple[list[dict[str, Any]], dict[str, float]]:
    """The frames sent one by one as ``POST /localize`` with a ``flight_id`` runs them
    (``ServiceContext.localize_in_flight``), each with the cold run's prior: the fixes and ms
    per frame."""
    rng = np.random.default_rng(plan.seed + 1000)
    fixes, ms = [], {}
    for k, (f, b) in enumerate(zip(frames, blobs, strict=True)):
        name = frame_id(plan, f)
        prior = cold_prior(plan, frames, k, rng, local_crs)
        fields = {k: v for k, v in prior.__dict__.items() if k in PRIOR_FIELDS}
        fields["prior_sigma_m"] = prior.sigma_m
        t = time.perf_counter()
        fixes.append(ctx.localize_in_flight(f"live-{plan.name}",
                                            PendingFrame(0, name, T0 + f.t_s, fields, b), name,
                                            {}))
        ms[name] = (time.perf_counter() - t) * 1000
    return fixes, ms


# ---------------------------------------------------------------------------------------------
# scoring


def score(method: str, plan: FlightPlan, mode: str, frames: Sequence[SimFrame],
          fixes: Sequence[dict[str, Any]], track: Track, ms: dict[str, float],
          gap: frozenset[int]) -> list[FrameRow]:
    """One row per frame: fix and smoothed errors against the truth, NEES, time, budget."""
    by_fix = {str(fx["frame_id"]): fx for fx in fixes}
    by_point = {p.frame_id: p for p in track.points}
    rows = []
    for f in frames:
        name = frame_id(plan, f)
        fx = by_fix.get(name, {"status": "missing"})
        fix_err = (haversine_m(f.lat, f.lon, fx["lat"], fx["lon"])
                   if fx["status"] in PLACED and fx.get("lat") is not None else None)
        point = by_point.get(name)
        track_err = n = None
        if point is not None and track.crs is not None:
            track_err = float(haversine_m(f.lat, f.lon, point.lat, point.lon))
            e = error_en_m(track.crs, (f.lon, f.lat), (point.lon, point.lat))
            n = nees(e, point.position_cov_m2)
        budget, spent = over_budget(fx)
        stage = None if fix_err is None else (
            "dense" if "dense" in (fx.get("diagnostics") or {}) else "keypoints")
        rows.append(FrameRow(method, plan.name, mode, f.index, f.index in gap,
                             f.telemetry is not None, str(fx["status"]), stage,
                             fx.get("prior_source"),
                             None if fix_err is None else float(fix_err), track_err, n,
                             ms.get(name), _engine_ms(fx), budget, spent))
    return rows


def _engine_ms(fix: dict[str, Any]) -> float | None:
    total = (fix.get("timings_ms") or {}).get("total")
    return None if total is None else float(total)


def summarize(rows: Sequence[FrameRow]) -> list[RunSummary]:
    """One summary per (method, flight, mode), in the order the rows came."""
    keys = list(dict.fromkeys((r.method, r.flight, r.mode) for r in rows))
    return [summarize_run([r for r in rows if (r.method, r.flight, r.mode) == k]) for k in keys]


def summarize_run(rows: Sequence[FrameRow]) -> RunSummary:
    n = len(rows)
    fix_err = [r.fix_error_m for r in rows if r.fix_error_m is not None]
    track = [r for r in rows if r.track_error_m is not None]
    nees_values = [r.nees for r in track if r.nees is not None]
    ms = [r.ms for r in rows if r.ms is not None]
    engine_ms = [r.engine_ms for r in rows if r.engine_ms is not None]
    budgeted = [r for r in rows if r.budget_s is not None and r.spent_s is not None]
    return RunSummary(
        rows[0].method, rows[0].flight, rows[0].mode, n, len(fix_err) / max(n, 1),
        sum(e > WRONG_FIX_M for e in fix_err), len(track) / max(n, 1), Stats.of(fix_err),
        Stats.of([r.track_error_m for r in track if r.track_error_m is not None]),
        Stats.of([r.track_error_m for r in track if r.in_gap and r.track_error_m is not None]),
        statistics.mean(nees_values) if nees_values else None,
        nees_band(len(nees_values)) if nees_values else None,
        (sum(v > CHI2_2DOF_3SIGMA for v in nees_values) / len(nees_values)
         if nees_values else None),
        statistics.median(ms) if ms else None,
        statistics.mean(ms) if ms else None,
        statistics.median(engine_ms) if engine_ms else None,
        sum((r.spent_s or 0) > (r.budget_s or 0) for r in budgeted) if budgeted else None)


# ---------------------------------------------------------------------------------------------
# the benchmark


@dataclass(frozen=True)
class PreparedFlight:
    plan: FlightPlan
    ref: RefImage
    frames: tuple[SimFrame, ...]
    blobs: tuple[bytes, ...]
    reference_tif: Path
    gap: frozenset[int]


def prepare(plan: FlightPlan, ref: RefImage, work: Path, limit: int | None,
            world: tuple[RefImage, tuple[float, float, float, float]] | None = None,
            ) -> PreparedFlight:
    """Render the flight (checked to lie on its reference, or on ``world``'s box when it is
    rendered from that imagery) and its reference file."""
    frames = fly(ref if world is None else world[0], plan)
    on_it = (fits(ref, frames) if world is None
             else all(inside(f.footprint_px, world[1]) for f in frames))
    if not on_it:
        raise ValueError(f"flight {plan.name} leaves its "
                         f"{'reference' if world is None else 'imagery'}")
    tif, gap = gap_reference(ref, plan, frames, work)
    if limit is not None:
        frames = frames[:limit]
    log.info("flight %s: %d frames over %s, %d without telemetry, %d in the gap", plan.name,
             len(frames), ref.name, sum(f.telemetry is None for f in frames),
             len(gap & {f.index for f in frames}))
    return PreparedFlight(plan, ref, tuple(frames), tuple(png_bytes(f.image) for f in frames),
                          tif, gap)


def run_flight(method: str, extractor: FeatureExtractor, flight: PreparedFlight, work: Path,
               db_dir: Path) -> list[FrameRow]:
    """Tracking and cold runs of one flight with one method."""
    from service.api.context import ServiceContext  # FastAPI comes with it: not at CLI start

    cache = cache_for(flight.reference_tif, extractor, work)
    settings = Settings(caches=(cache,), db=db_dir / f"{method}-{flight.plan.name}.sqlite",
                        model=METHODS[method], threads=0)
    ctx = ServiceContext(settings)
    ctx.open(extractor)
    try:
        rows = []
        fixes, ms = run_tracking(ctx, flight.plan, flight.frames, flight.blobs)
        track = flight_track(fixes, settings.accel_sigma_mps2)
        rows += score(method, flight.plan, "tracking", flight.frames, fixes, track, ms,
                      flight.gap)
        fixes, ms = run_cold(ctx, flight.plan, flight.frames, flight.blobs,
                             flight.ref.local_crs)
        track = flight_track(fixes, settings.accel_sigma_mps2)
        rows += score(method, flight.plan, "cold", flight.frames, fixes, track, ms, flight.gap)
        fixes, ms = run_live(ctx, flight.plan, flight.frames, flight.blobs,
                             flight.ref.local_crs)
        track = flight_track(fixes, settings.accel_sigma_mps2)
        rows += score(method, flight.plan, "live", flight.frames, fixes, track, ms, flight.gap)
    finally:
        ctx.close()
    return rows


def run(data: Path, methods: Sequence[str], flights: Sequence[str], work: Path,
        limit: int | None = None, on_done: Callable[[str], None] | None = None,
        ) -> list[FrameRow]:
    """Every method over every flight (frames rendered once, shared by the methods)."""
    refs: dict[str, RefImage] = {}
    worlds: dict[str, tuple[RefImage, tuple[float, float, float, float]]] = {}
    prepared = []
    for name in flights:
        plan = FLIGHTS[name]
        if plan.reference not in refs:
            refs[plan.reference] = reference_for(plan.reference, data, work)
        ref = refs[plan.reference]
        if plan.imagery is not None and plan.imagery not in worlds:
            if plan.imagery != THERMAL:
                raise ValueError(f"flight {plan.name}: unknown imagery {plan.imagery!r}")
            worlds[plan.imagery] = thermal_world(ref, data)
        world = None if plan.imagery is None else worlds[plan.imagery]
        prepared.append(prepare(plan, ref, work, limit, world))
    rows: list[FrameRow] = []
    with tempfile.TemporaryDirectory(prefix="irfix-flights-") as tmp:
        for method in methods:
            extractor = load_extractor(METHODS[method], threads=0)
            for flight in prepared:
                t = time.perf_counter()
                rows += run_flight(method, extractor, flight, work, Path(tmp))
                log.info("%s %s: %.0f s", method, flight.plan.name, time.perf_counter() - t)
                if on_done is not None:
                    on_done(f"{method} {flight.plan.name}")
    return rows


# ---------------------------------------------------------------------------------------------
# output


def _num(v: float | None, fmt: str = ".1f") -> str:
    return "—" if v is None else format(v, fmt)


def _stats(s: Stats | None) -> str:
    return "—" if s is None else f"{s.median:.2f} / {s.p95:.2f} / {s.max:.2f}"


def markdown(summary: Sequence[RunSummary]) -> str:
    """The table: one line per (method, flight, run)."""
    lines = ["| method | flight | run | frames | placed / on track | wrong > 20 m | fix error m "
             "(med / p95 / max) | smoothed error m (med / p95 / max) | smoothed in gap max | "
             "NEES (95 % band) | > 3σ | ms/frame p50 / mean (engine p50) | over budget |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        band = "" if s.nees_band is None else f" ({s.nees_band[0]:.2f}–{s.nees_band[1]:.2f})"
        lines.append(
            f"| {s.method} | {s.flight} | {s.mode} | {s.frames} | {100 * s.placed_share:.0f} % "
            f"/ {100 * s.track_share:.0f} % | {s.wrong_fixes} | {_stats(s.fix_error_m)} | "
            f"{_stats(s.track_error_m)} | "
            f"{'—' if s.gap_track_error_m is None else _num(s.gap_track_error_m.max)} | "
            f"{_num(s.nees_mean, '.2f')}{band} | "
            f"{'—' if s.beyond_3sigma_share is None else f'{100 * s.beyond_3sigma_share:.0f} %'}"
            f" | {_num(s.ms_p50, '.0f')} / {_num(s.ms_mean, '.0f')} "
            f"({_num(s.engine_ms_p50, '.0f')}) | "
            f"{'n/a' if s.over_budget is None else s.over_budget} |")
    return "\n".join(lines)


def goals_markdown(summary: Sequence[RunSummary]) -> str:
    """The issue's goals per (method, flight), from the tracking run (speed: cold / tracking,
    and cold / live):
    smoothed max ≤ 3 m (≤ 10 m inside a gap; none for thermal flights, whose fixes are
    metres off), NEES in its band, ≥ 2× faster, no frame over its budget."""
    runs = {(s.method, s.flight, s.mode): s for s in summary}
    lines = ["| method | flight | smoothed max (goal) | NEES in band | speed-up cold/tracking, "
             "mean ms per frame (goal 2×) | cold/live | no frame over budget |",
             "|---|---|---|---|---|---|---|"]
    for (method, flight, mode), s in runs.items():
        if mode != "tracking":
            continue
        cold = runs.get((method, flight, "cold"))
        gap = s.gap_track_error_m is not None
        err, goal = (s.gap_track_error_m, GOAL_GAP_M) if gap else (s.track_error_m, GOAL_TRACK_M)
        band = s.nees_band
        nees_ok = (s.nees_mean is not None and band is not None
                   and band[0] <= s.nees_mean <= band[1])
        speedup = (None if cold is None or not cold.ms_mean or not s.ms_mean
                   else cold.ms_mean / s.ms_mean)  # a flight's time per frame
        live = runs.get((method, flight, "live"))
        live_x = (None if cold is None or live is None or not cold.ms_mean or not live.ms_mean
                  else cold.ms_mean / live.ms_mean)
        budget = "n/a" if s.over_budget is None else _mark(s.over_budget == 0)
        track_goal = (f"(≤ {goal:g}{' in gap' if gap else ''}) "
                      f"{_mark(err is not None and err.max <= goal)}")
        plan = FLIGHTS.get(flight)
        if plan is not None and plan.imagery is not None:  # the goal: fixes of about 1 m
            track_goal = "(no goal: thermal fixes are metres off)"
        lines.append(
            f"| {method} | {flight} | {_num(None if err is None else err.max)} m {track_goal}"
            f" | {_mark(nees_ok)} | {_num(speedup, '.2f')}× "
            f"{_mark(speedup is not None and speedup >= GOAL_SPEEDUP)} | "
            f"{'—' if live_x is None else f'{live_x:.2f}×'} | {budget} |")
    return "\n".join(lines)


def _mark(ok: bool) -> str:
    return "✓" if ok else "✗"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's options (``irfix-lab bench flights``)."""
    from lab.bench.datasets import DEFAULT_DATA_ROOT

    parser.add_argument("--data", type=Path, default=DEFAULT_DATA_ROOT,
                        help="data root holding geotiff/ and cross_modal/ (../shared/data)")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS),
                        help=f"llfe = {DEFAULT_MODEL}, sift = the OpenCV baseline")
    parser.add_argument("--flights", nargs="+", default=list(DEFAULT_FLIGHTS),
                        choices=[*FLIGHTS, "all"], metavar="NAME",
                        help=f"flights (default {' '.join(DEFAULT_FLIGHTS)}; 'all' adds "
                             f"{' '.join(n for n in FLIGHTS if n not in DEFAULT_FLIGHTS)})")
    parser.add_argument("--limit", type=int, default=None, metavar="N",
                        help="quick run: the first N frames of each flight")
    parser.add_argument("--work", type=Path, default=Path("runs/bench/flights"),
                        help="references and their indexes are cached here (git-ignored)")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH",
                        help="write the summary and every frame's row as JSON")


def run_command(args: argparse.Namespace) -> int:
    """Run with parsed options: the table to stdout, JSON to ``--json``."""
    flights = list(FLIGHTS) if "all" in args.flights else list(dict.fromkeys(args.flights))
    if args.limit is not None and args.limit < 2:
        print("irfix-lab bench flights: error: --limit must be >= 2", file=sys.stderr)
        return 2
    t = time.perf_counter()
    try:
        rows = run(args.data, args.methods, flights, args.work, args.limit)
    except FileNotFoundError as exc:
        print(f"irfix-lab bench flights: error: {exc}", file=sys.stderr)
        return 2
    summary = summarize(rows)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(
            {"benchmark": "flights", "command": "irfix-lab " + " ".join(sys.argv[1:]),
             "elapsed_s": round(time.perf_counter() - t, 1),
             "flights": {n: dataclasses.asdict(FLIGHTS[n]) for n in flights},
             "summary": [dataclasses.asdict(s) for s in summary],
             "rows": [dataclasses.asdict(r) for r in rows]}, indent=1), encoding="utf-8")
    sys.stdout.write(markdown(summary) + "\n\n" + goals_markdown(summary) + "\n")
    return 0
