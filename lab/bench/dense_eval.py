"""Night-thermal localization through the engine: sparse SIFT, sparse LLFE and the dense stage.

    irfix-lab bench dense [--data ../shared/data] [--offsets 25 50 100] [--out DIR]

Flights are cut from the real STGL FLIR Boson night-thermal map (``GT.json``: thermal ==
satellite[512:1024, 512:1024], ±8 px) and localized in the Bing satellite image, written as a
GeoTIFF (UTM 40N, 1 m/px) and indexed like any reference. Each of ``PATHS`` is 8 frames along a
line with its own heading; every frame gets its own heading error (uniform ±10°), scale error
(the altitude off by up to ±10 %), tilt (up to 20° about a random axis) and sensor noise. The
prior is off by the given offset in a random direction with ``prior_sigma_m`` = the offset.

Negatives: the same frames and priors against a reference where the frame is nowhere: the
satellite image transposed (the same ground statistics, mirrored, so no rotation of the frame
matches it; the searched windows are "elsewhere"). A wrong ``ok`` is ``status: ok`` more than
20 m from the truth; any ``ok`` or placement on a negative is wrong.

Per method and prior offset: share of frames within 10 m and 20 m of the truth (any placed
status), median error, wrong-``ok`` rate on positives and negatives, NEES of the placed fixes
(mean of eᵀΣ⁻¹e; 2 when σ is honest), p50 latency.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from affine import Affine
from numpy.typing import NDArray

from service.compose import open_references
from service.engine import EngineConfig, Fix, Prior, Reference, fix_to_dict, localize
from service.imageio import decode_image
from service.jobs import JobRunner
from service.store import NewFrame, Store
from tiles.extract import FeatureExtractor, load_extractor
from tiles.geodesy import haversine_m, map_to_lonlat, parse_crs
from tiles.index import IndexSettings, build_index

log = logging.getLogger(__name__)

CRS = "EPSG:32640"
WEST, NORTH = 300_000.0, 2_700_000.0
THERMAL_OFFSET = 512  # thermal px + 512 = satellite px (GT.json)
HFOV_DEG = 50.0
# (name, heading of the frames' top edge, frame w×h, first centre and step in thermal px)
PATHS: tuple[tuple[str, float, tuple[int, int], tuple[float, float], tuple[float, float]], ...] = (
    ("north", 0.0, (384, 288), (215.0, 170.0), (12.0, 24.0)),
    ("east", 90.0, (320, 256), (160.0, 190.0), (28.0, 20.0)),
    ("south-west", 225.0, (256, 256), (205.0, 305.0), (14.0, -14.0)),
    ("north-west", 320.0, (256, 256), (305.0, 305.0), (-14.0, -13.0)),
)
FRAMES_PER_PATH = 8
WRONG_OK_M = 20.0
GT_SHIFT_PX = (6.0, 1.0)  # the data README: best gradient alignment is this far from GT.json
ATTITUDE_ERROR_DEG = 2.0  # the pitch and roll the prior gives are off by up to this


@dataclass(frozen=True)
class Frame:
    path: str
    index: int
    image: NDArray[np.uint8]
    centre_px: tuple[float, float]  # truth: the frame centre in satellite px
    heading_deg: float  # truth
    gsd_m: float  # truth
    pitch_deg: float = 0.0  # truth: the camera's tilt (service convention, models.rotation)
    roll_deg: float = 0.0


@dataclass(frozen=True)
class Row:
    method: str
    offset_m: float
    negative: bool
    path: str
    index: int
    status: str
    error_m: float | None
    error_en_m: tuple[float, float] | None  # east, north
    nees: float | None
    latency_ms: float
    reason: str


def stgl_images(data: Path) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    base = data / "cross_modal" / "stgl_boson"
    sat = cv2.imread(str(base / "satellite_1536.png"))
    thermal = cv2.imread(str(base / "thermal_512.png"), cv2.IMREAD_GRAYSCALE)
    if sat is None or thermal is None:
        raise FileNotFoundError(f"STGL pair not found under {base}")
    return np.asarray(cv2.cvtColor(sat, cv2.COLOR_BGR2RGB), np.uint8), np.asarray(thermal)


def frame_warp(centre: tuple[float, float], size: tuple[int, int], heading_deg: float,
               gsd_ratio: float, tilt_deg: float, tilt_axis_deg: float) -> NDArray[np.float64]:
    """(3, 3) frame px → thermal px of a camera over ``centre`` whose top edge faces
    ``heading_deg``, ``gsd_ratio`` thermal px per frame px at the centre, tilted."""
    w, h = size
    f = 0.5 * w / math.tan(math.radians(HFOV_DEG) / 2)
    t, a = math.radians(tilt_deg), math.radians(tilt_axis_deg)
    axis = np.array([math.cos(a), math.sin(a), 0.0])
    rot, _ = cv2.Rodrigues(axis * t)
    k = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    tilt = k @ rot @ np.linalg.inv(k)  # frame px of the nadir camera → tilted camera
    c, s = math.cos(math.radians(heading_deg)), math.sin(math.radians(heading_deg))
    turn = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])  # frame up → heading (clockwise)
    to_ground = np.array([[gsd_ratio, 0, 0], [0, gsd_ratio, 0], [0, 0, 1]]) @ \
        np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1]])
    m = np.array([[1, 0, centre[0]], [0, 1, centre[1]], [0, 0, 1]]) @ turn @ to_ground @ \
        np.linalg.inv(tilt)
    centre_back = m @ np.array([w / 2, h / 2, 1.0])
    shift = np.array([[1, 0, centre[0] - centre_back[0] / centre_back[2]],
                      [0, 1, centre[1] - centre_back[1] / centre_back[2]], [0, 0, 1]])
    return shift @ m


def attitude(tilt_deg: float, axis_deg: float) -> tuple[float, float]:
    """(pitch, roll) in the service's convention of ``frame_warp``'s tilt: the direction of
    the nadir in the tilted camera, R·(0, 0, 1) = (−sin r, sin p·cos r, cos p·cos r)."""
    a = math.radians(axis_deg)
    rot, _ = cv2.Rodrigues(np.array([math.cos(a), math.sin(a), 0.0]) * math.radians(tilt_deg))
    d = rot @ np.array([0.0, 0.0, 1.0])
    return math.degrees(math.atan2(d[1], d[2])), -math.degrees(math.asin(float(d[0])))


def cut_flights(thermal: NDArray[np.uint8], seed: int = 0) -> list[Frame]:
    """The frames of ``PATHS`` with their truth (see the module docstring)."""
    rng = np.random.default_rng(seed)
    out = []
    for name, heading, size, start, step in PATHS:
        for i in range(FRAMES_PER_PATH):
            centre = (start[0] + i * step[0], start[1] + i * step[1])
            gsd = float(rng.uniform(0.9, 1.1))
            tilt, axis = float(rng.uniform(0, 20)), float(rng.uniform(0, 360))
            m = frame_warp(centre, size, heading, gsd, tilt, axis)
            img = cv2.warpPerspective(thermal, m, size, flags=cv2.WARP_INVERSE_MAP |
                                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            noisy = img.astype(np.float32) + rng.normal(0, 2.0, img.shape)
            image = np.clip(cv2.GaussianBlur(noisy, (0, 0), 0.7), 0, 255).astype(np.uint8)
            out.append(Frame(name, i, image, (centre[0] + THERMAL_OFFSET,
                                              centre[1] + THERMAL_OFFSET), heading, gsd,
                             *attitude(tilt, axis)))
    return out


def to_lonlat(col: float, row: float) -> tuple[float, float]:
    lon, lat = map_to_lonlat(parse_crs(CRS), WEST + col, NORTH - row)
    return float(lon), float(lat)


def prior_for(frame: Frame, offset_m: float, rng: np.random.Generator,
              with_attitude: bool = True) -> Prior:
    """The prior of a frame: heading and altitude with their errors, the camera's pitch and
    roll within ±``ATTITUDE_ERROR_DEG`` (unless not ``with_attitude``), position off by
    ``offset_m`` in a random direction."""
    a = rng.uniform(0, 2 * math.pi)
    lon, lat = to_lonlat(frame.centre_px[0] + offset_m * math.cos(a),
                         frame.centre_px[1] + offset_m * math.sin(a))
    scale_error = float(rng.uniform(0.9, 1.1))
    width = frame.image.shape[1]
    altitude = frame.gsd_m * scale_error * width / (2 * math.tan(math.radians(HFOV_DEG) / 2))
    heading = (frame.heading_deg + float(rng.uniform(-10, 10))) % 360
    pitch, roll = (frame.pitch_deg + float(rng.uniform(-1, 1)) * ATTITUDE_ERROR_DEG,
                   frame.roll_deg + float(rng.uniform(-1, 1)) * ATTITUDE_ERROR_DEG)
    return Prior(lat=lat, lon=lon, sigma_m=offset_m, altitude_m=altitude, hfov_deg=HFOV_DEG,
                 heading_deg=heading, pitch_deg=pitch if with_attitude else None,
                 roll_deg=roll if with_attitude else None)


def error_and_nees(fix: Fix, frame: Frame,
                   ) -> tuple[float | None, tuple[float, float] | None, float | None]:
    """Error to the truth (m), its east/north parts, NEES (None where not placed)."""
    if fix.lat is None or fix.lon is None:
        return None, None, None
    lon, lat = to_lonlat(*frame.centre_px)
    err = haversine_m(lat, lon, fix.lat, fix.lon)
    k = math.pi / 180 * 6_371_008.8
    e = np.array([(fix.lon - lon) * k * math.cos(math.radians(lat)), (fix.lat - lat) * k])
    en = (float(e[0]), float(e[1]))
    if fix.covariance_m is None:
        return err, en, None
    return err, en, float(e @ np.linalg.solve(np.array(fix.covariance_m), e))


def index_reference(tmp: Path, name: str, satellite: NDArray[np.uint8],
                    extractor: FeatureExtractor) -> Path:
    import rasterio

    tif = tmp / f"{name}.tif"
    if not tif.exists():
        with rasterio.open(tif, "w", driver="GTiff", width=satellite.shape[1],
                           height=satellite.shape[0], count=3, dtype="uint8", crs=CRS,
                           transform=Affine(1.0, 0, WEST, 0, -1.0, NORTH), tiled=True,
                           blockxsize=256, blockysize=256) as dst:
            dst.write(np.moveaxis(satellite, -1, 0))
    cache = tmp / f"cache-{name}-{extractor.name}"
    build_index(tif, cache, extractor, IndexSettings(tile_px=512, overlap_px=64))
    return cache


METHODS: dict[str, tuple[str, str, bool]] = {  # name → (extractor, dense mode, attitude)
    "sift": ("sift", "off", True),
    "llfe-sparse": ("llfe-fast-fr", "off", True),
    "dense-cfog": ("llfe-fast-fr", "only", True),
    "dense-cfog-no-attitude": ("llfe-fast-fr", "only", False),
}


def run(data: Path, offsets: Sequence[float], methods: Sequence[str], tmp: Path,
        seed: int = 0) -> list[Row]:
    satellite, thermal = stgl_images(data)
    frames = cut_flights(thermal, seed)
    rows: list[Row] = []
    extractors: dict[str, FeatureExtractor] = {}
    for method in methods:
        ext_name, dense, with_attitude = METHODS[method]
        if ext_name not in extractors:
            extractors[ext_name] = load_extractor(ext_name, threads=0)
        extractor = extractors[ext_name]
        caches = [index_reference(tmp, "stgl", satellite, extractor),
                  index_reference(tmp, "elsewhere", np.ascontiguousarray(
                      satellite.transpose(1, 0, 2)), extractor)]
        config = dataclasses.replace(EngineConfig(), dense=dense)  # type: ignore[arg-type]
        with contextlib.ExitStack() as stack:
            true_ref, elsewhere = open_references(stack, caches, extractor)
            for offset in offsets:
                rng = np.random.default_rng(seed + int(offset))
                for frame in frames:
                    prior = prior_for(frame, offset, rng, with_attitude)
                    for negative, ref in ((False, true_ref), (True, elsewhere)):
                        rows.append(_one(method, frame, prior, [ref], extractor, config,
                                         offset, negative))
                log.info("%s, prior %g m: done", method, offset)
    return rows


FLIGHT_METHODS = ("flight: dense-cfog",)
FRAME_INTERVAL_S = 1.0


@dataclass
class _FlightEngine:
    """The job runner's localize function for one reference, timing each frame."""

    reference: Reference
    extractor: FeatureExtractor
    config: EngineConfig
    latency_ms: dict[str, float]

    def __call__(self, blob: bytes, name: str, prior: Prior, extra: dict[str, Any],
                 ) -> dict[str, Any]:
        image = decode_image(blob, name)[0]
        t = time.perf_counter()
        fix = localize(image, prior, [self.reference], self.extractor, self.config)
        self.latency_ms[name] = (time.perf_counter() - t) * 1000
        return {**fix_to_dict(fix), **extra}


def run_flights(data: Path, offsets: Sequence[float], methods: Sequence[str], tmp: Path,
                seed: int = 0) -> list[Row]:
    """Each path as one batch job through ``service.jobs.JobRunner`` (the service's path:
    frame-to-frame odometry, the track narrowing each frame's search), every frame with its
    own prior as telemetry; negatives against the elsewhere reference."""
    satellite, thermal = stgl_images(data)
    frames = cut_flights(thermal, seed)
    extractor = load_extractor("llfe-fast-fr", threads=0)
    caches = [index_reference(tmp, "stgl", satellite, extractor),
              index_reference(tmp, "elsewhere", np.ascontiguousarray(
                  satellite.transpose(1, 0, 2)), extractor)]
    rows: list[Row] = []
    with contextlib.ExitStack() as stack:
        refs = open_references(stack, caches, extractor)
        for method in methods:
            config = dataclasses.replace(EngineConfig(), dense="only")
            for offset in offsets:
                rng = np.random.default_rng(seed + int(offset))
                priors = [prior_for(f, offset, rng) for f in frames]
                for negative, ref in ((False, refs[0]), (True, refs[1])):
                    engine = _FlightEngine(ref, extractor, config, {})
                    for path in dict.fromkeys(f.path for f in frames):
                        picked = [(f, p) for f, p in zip(frames, priors, strict=True)
                                  if f.path == path]
                        rows += _flight(method, picked, engine, offset, negative, tmp)
                log.info("%s, prior %g m: done", method, offset)
    return rows


def _flight(method: str, picked: Sequence[tuple[Frame, Prior]], engine: _FlightEngine,
            offset: float, negative: bool, tmp: Path) -> list[Row]:
    """One path uploaded as one job: its rows."""
    upload = []
    for f, p in picked:
        ok, png = cv2.imencode(".png", f.image)
        assert ok
        upload.append(NewFrame(f"{f.path}-{f.index:02d}.png", FRAME_INTERVAL_S * f.index, {
            "lat": p.lat, "lon": p.lon, "prior_sigma_m": p.sigma_m, "altitude_m": p.altitude_m,
            "heading_deg": p.heading_deg, "hfov_deg": p.hfov_deg, "pitch_deg": p.pitch_deg,
            "roll_deg": p.roll_deg}, png.tobytes()))
    db = tmp / f"flight-{len(list(tmp.glob('flight-*.sqlite')))}.sqlite"
    with Store(db) as store:
        store.create_job("j", "f", upload, {})
        JobRunner(store, engine, decode=lambda b, n: decode_image(b, n)[0]).run_job("j")
        fixes = {fx["frame_id"]: fx for fx in store.fixes("f")}
    out = []
    for f, _ in picked:
        name = f"{f.path}-{f.index:02d}.png"
        fx = fixes[name]
        fix = Fix(fx["status"], fx.get("reason", ""), lat=fx.get("lat"), lon=fx.get("lon"),
                  covariance_m=fx.get("covariance_m"))
        err, en, nees = error_and_nees(fix, f)
        out.append(Row(method, offset, negative, f.path, f.index, fx["status"], err, en, nees,
                       engine.latency_ms.get(name, float("nan")), fx.get("reason", "")))
    return out


def _one(method: str, frame: Frame, prior: Prior, refs: list[Reference],
         extractor: FeatureExtractor, config: EngineConfig, offset: float,
         negative: bool) -> Row:
    t = time.perf_counter()
    fix = localize(frame.image, prior, refs, extractor, config)
    ms = (time.perf_counter() - t) * 1000
    err, en, nees = error_and_nees(fix, frame)
    return Row(method, offset, negative, frame.path, frame.index, fix.status, err, en, nees, ms,
               fix.reason)


def summarize(rows: Sequence[Row]) -> list[dict[str, Any]]:
    out = []
    keys = sorted({(r.method, r.offset_m) for r in rows}, key=lambda k: (k[1], k[0]))
    for method, offset in keys:
        pos = [r for r in rows if (r.method, r.offset_m) == (method, offset) and not r.negative]
        neg = [r for r in rows if (r.method, r.offset_m) == (method, offset) and r.negative]
        errs = [r.error_m for r in pos if r.error_m is not None]
        shifted = [math.hypot(r.error_en_m[0] - GT_SHIFT_PX[0], r.error_en_m[1] + GT_SHIFT_PX[1])
                   for r in pos if r.error_en_m is not None]  # 1 m/px; image y is south
        nees = [r.nees for r in pos if r.nees is not None]
        wrong_pos = sum(r.status == "ok" and (r.error_m or 0) > WRONG_OK_M for r in pos)
        wrong_neg = sum(r.status == "ok" for r in neg)
        out.append({
            "method": method, "prior_offset_m": offset, "frames": len(pos),
            "within_10m": sum(e <= 10 for e in errs) / max(len(pos), 1),
            "within_20m": sum(e <= 20 for e in errs) / max(len(pos), 1),
            "within_10m_shifted_gt": sum(e <= 10 for e in shifted) / max(len(pos), 1),
            "median_error_m": statistics.median(errs) if errs else None,
            "ok": sum(r.status == "ok" for r in pos),
            "low_confidence": sum(r.status == "low_confidence" for r in pos),
            "wrong_ok": wrong_pos, "negatives": len(neg), "wrong_ok_negatives": wrong_neg,
            "placed_negatives": sum(r.error_m is not None for r in neg),
            "nees": statistics.mean(nees) if nees else None,
            "p50_ms": statistics.median(r.latency_ms for r in pos) if pos else None,
        })
    return out


def markdown(summary: Sequence[dict[str, Any]]) -> str:
    def pct(v: float) -> str:
        return f"{100 * v:.0f} %"

    def num(v: float | None, fmt: str = ".1f") -> str:
        return "—" if v is None else format(v, fmt)

    lines = ["| prior off | method | within 10 m | within 20 m | within 10 m of GT + (6, 1) px "
             "| median error | ok / low_conf | wrong ok (pos; neg) | NEES | p50 |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(
            f"| {s['prior_offset_m']:g} m | {s['method']} | {pct(s['within_10m'])} | "
            f"{pct(s['within_20m'])} | {pct(s['within_10m_shifted_gt'])} | "
            f"{num(s['median_error_m'])} m | {s['ok']} / "
            f"{s['low_confidence']} of {s['frames']} | {s['wrong_ok']}; "
            f"{s['wrong_ok_negatives']} of {s['negatives']} | {num(s['nees'])} | "
            f"{num(s['p50_ms'], '.0f')} ms |")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's options (shared with ``irfix-lab bench dense``)."""
    parser.add_argument("--data", type=Path, default=Path("../shared/data"),
                        help="data root holding cross_modal/stgl_boson")
    parser.add_argument("--offsets", type=float, nargs="+", default=[25.0, 50.0, 100.0],
                        help="prior offsets in metres (also the prior's σ)")
    parser.add_argument("--methods", nargs="*", default=list(METHODS), choices=list(METHODS),
                        help="methods to run frame by frame")
    parser.add_argument("--flight-methods", nargs="*", default=list(FLIGHT_METHODS),
                        choices=list(FLIGHT_METHODS),
                        help="methods to run with each path uploaded as one batch")
    parser.add_argument("--seed", type=int, default=0, help="seed of the frame and prior errors")
    parser.add_argument("--out", type=Path, default=Path("runs/bench/dense"),
                        help="write dense.md and dense.json here")


def run_command(args: argparse.Namespace) -> int:
    """Run with parsed options: the table to stdout, markdown and JSON to ``--out``."""
    try:
        with tempfile.TemporaryDirectory() as tmp:
            rows = run(args.data, args.offsets, args.methods, Path(tmp), args.seed)
            rows += run_flights(args.data, args.offsets, args.flight_methods, Path(tmp),
                                args.seed)
    except FileNotFoundError as exc:
        print(f"irfix-lab bench dense: error: {exc}", file=sys.stderr)
        return 2
    summary = summarize(rows)
    table = markdown(summary)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "dense.md").write_text(table + "\n", encoding="utf-8")
    (args.out / "dense.json").write_text(json.dumps(
        {"summary": summary, "rows": [dataclasses.asdict(r) for r in rows]}, indent=1),
        encoding="utf-8")
    sys.stdout.write(table + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="irfix-lab bench dense",
                                     description=__doc__.split("\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    return run_command(args)


if __name__ == "__main__":
    raise SystemExit(main())
