"""``irfix-lab bench speed``: what a frame, a flight and an index cost, in one run.

For each extractor (the default LLFE model and SIFT) on one reference GeoTIFF:

1. **index** it (512 px tiles, 64 px overlap): megapixels/s at the working GSD, MiB/km²;
2. serve the index with a real uvicorn and time ``POST /localize`` of a 640×512 frame (a grey,
   tone-mapped crop of the reference) with heading, altitude and field of view given:
   client p50/p95 over HTTP and the mean share of each engine stage;
3. time one **bare OpenCV SIFT extraction** of the same frame before each request: the
   unit of the ratios (each request's time ÷ the unit timed just before it; their p50 and
   p95), which makes them comparable across machines and across a shared machine's load;
4. upload a **batch flight** of crops along a path, with a telemetry CSV (position 30 m off,
   heading, altitude, field of view), with onnxruntime on 1 and on 2 threads: frames/s from
   the 202 to the job's end.

    irfix-lab bench speed [--reference ../shared/data/geotiff/rasterio/cogeo.tif]
                          [--requests 20] [--flight-frames 16] [--json runs/bench/speed.json]
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import logging
import math
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from models.registry import DEFAULT_MODEL
from service.api import create_app
from service.api.live import LiveServer
from service.settings import Settings
from tiles.extract import FeatureExtractor, load_extractor
from tiles.geodesy import map_to_lonlat, parse_crs
from tiles.grid import WorkingFrame
from tiles.index import IndexSettings, build_index
from tiles.raster import open_reference

log = logging.getLogger(__name__)

DEFAULT_REFERENCE = (Path(__file__).resolve().parents[3] / "shared" / "data" / "geotiff"
                     / "rasterio" / "cogeo.tif")
FRAME_W, FRAME_H = 640, 512
HFOV_DEG = 60.0
PRIOR_OFFSET_M = 30.0
WARMUP = 2


@dataclass(frozen=True)
class Scene:
    """The reference's working frame and pixels, and where frames are cut."""

    frame: WorkingFrame
    pixels: NDArray[np.uint8]

    def crop(self, cx: int, cy: int) -> NDArray[np.uint8]:
        """A 640×512 grey crop centred on working pixel (cx, cy), another tone curve."""
        c = self.pixels[cy - FRAME_H // 2:cy + FRAME_H // 2, cx - FRAME_W // 2:cx + FRAME_W // 2]
        grey = cv2.cvtColor(np.ascontiguousarray(c), cv2.COLOR_RGB2GRAY) if c.ndim == 3 else c
        return (255 * (grey / 255.0) ** 0.7).astype(np.uint8)

    def lonlat(self, cx: float, cy: float) -> tuple[float, float]:
        f = self.frame
        lon, lat = map_to_lonlat(parse_crs(f.crs), f.west + cx * f.gsd_m, f.north - cy * f.gsd_m)
        return float(lon), float(lat)

    @property
    def altitude_m(self) -> float:
        """The height at which a 640 px wide, 60° camera sees the reference's GSD."""
        return self.frame.gsd_m * FRAME_W / (2 * math.tan(math.radians(HFOV_DEG) / 2))


@dataclass(frozen=True)
class Row:
    """One extractor's numbers."""

    extractor: str
    index_mpx_per_s: float
    cache_mib_per_km2: float
    localize_p50_ms: float
    localize_p95_ms: float
    sift_extraction_ms: float
    p50_ratio: float
    p95_ratio: float
    stage_ms: dict[str, float]
    statuses: dict[str, int]
    batch_fps: dict[str, float]


def _png(image: NDArray[np.uint8]) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    assert ok
    return buf.tobytes()


def index(reference: Path, extractor: FeatureExtractor, cache: Path) -> tuple[Scene, float, float]:
    """Build the index; (scene, megapixels/s, MiB/km²)."""
    t0 = time.perf_counter()
    report = build_index(reference, cache, extractor, IndexSettings(tile_px=512, overlap_px=64))
    elapsed = time.perf_counter() - t0
    f = report.manifest.grid.frame
    with open_reference(reference, frame=f) as reader:
        pixels = reader.read_bounds(f.bounds).pixels
    size = sum(p.stat().st_size for p in cache.rglob("*") if p.is_file())
    area_km2 = f.width * f.height * f.gsd_m ** 2 / 1e6
    return (Scene(f, np.asarray(pixels)), f.width * f.height / 1e6 / elapsed,
            size / 2 ** 20 / area_km2)


def sift_extraction_ms(image: NDArray[np.uint8], repeats: int = 15) -> float:
    """Median time of one bare ``cv2.SIFT.detectAndCompute`` of ``image`` (after one
    untimed call)."""
    sift = cv2.SIFT_create()  # type: ignore[attr-defined]
    sift.detectAndCompute(image, None)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        sift.detectAndCompute(image, None)
        times.append((time.perf_counter() - t) * 1000)
    return float(np.median(times))


def localize_latency(server: LiveServer, scene: Scene, requests: int,
                     ) -> tuple[list[float], list[dict[str, float]], list[str], list[float]]:
    """Client times of ``requests`` ``POST /localize`` calls, their stage times and statuses,
    and, before each call, one bare SIFT extraction of the same frame (ms): the unit is timed
    in turn with the requests, so both see the machine in the same state."""
    import httpx

    f = scene.frame
    cx, cy = f.width // 2, f.height // 2
    frame = scene.crop(cx, cy)
    png = _png(frame)
    lon, lat = scene.lonlat(cx + PRIOR_OFFSET_M / f.gsd_m, cy)
    form = {"lat": str(lat), "lon": str(lon), "prior_sigma_m": "30", "heading_deg": "0",
            "altitude_m": f"{scene.altitude_m:.3f}", "hfov_deg": str(HFOV_DEG)}
    latencies, stages, statuses, sift_ms = [], [], [], []
    with httpx.Client(base_url=server.url, timeout=120) as http:
        for i in range(requests + WARMUP):
            unit = sift_extraction_ms(frame, repeats=1)
            t = time.perf_counter()
            r = http.post("/localize", data=form,
                          files={"frame": ("frame.png", png, "image/png")})
            elapsed = (time.perf_counter() - t) * 1000
            r.raise_for_status()
            if i < WARMUP:  # caches, onnxruntime arenas
                continue
            fix = r.json()
            sift_ms.append(unit)
            latencies.append(elapsed)
            stages.append(fix["timings_ms"])
            statuses.append(fix["status"])
    return latencies, stages, statuses, sift_ms


def flight_upload(scene: Scene, n: int) -> tuple[list[tuple[str, bytes]], bytes]:
    """``n`` frames along a diagonal path across the reference and their telemetry CSV."""
    f = scene.frame
    x0, x1 = FRAME_W // 2 + 8, f.width - FRAME_W // 2 - 8
    y0, y1 = FRAME_H // 2 + 8, f.height - FRAME_H // 2 - 8
    files, rows = [], []
    for i in range(n):
        a = i / max(n - 1, 1)
        cx, cy = round(x0 + a * (x1 - x0)), round(y0 + a * (y1 - y0))
        name = f"f{i:03d}.png"
        files.append((name, _png(scene.crop(cx, cy))))
        lon, lat = scene.lonlat(cx + PRIOR_OFFSET_M / f.gsd_m, cy)
        rows.append({"file": name, "timestamp": 1_700_000_000 + i, "lat": lat, "lon": lon,
                     "prior_sigma_m": 30, "heading_deg": 0,
                     "altitude_m": round(scene.altitude_m, 3), "hfov_deg": HFOV_DEG})
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    return files, buf.getvalue().encode()


def batch_fps(server: LiveServer, flight: str, files: Sequence[tuple[str, bytes]],
              telemetry: bytes) -> tuple[float, dict[str, int]]:
    """Frames/s of one flight upload, from the 202 to the job's end."""
    import httpx

    parts = [("files", (n, d, "image/png")) for n, d in files]
    parts.append(("telemetry", ("telemetry.csv", telemetry, "text/csv")))
    with httpx.Client(base_url=server.url, timeout=300) as http:
        r = http.post(f"/flights/{flight}/frames", files=parts)
        r.raise_for_status()
        t0 = time.perf_counter()
        job_url = r.json()["status_url"]
        while True:
            job = http.get(job_url).json()
            if job["state"] in ("done", "failed"):
                break
            time.sleep(0.05)
        elapsed = time.perf_counter() - t0
    if job["state"] != "done":
        raise RuntimeError(f"flight {flight}: job {job['state']}: {job.get('error')}")
    return len(files) / elapsed, dict(job["statuses"])


def run_one(name: str, reference: Path, requests: int, flight_frames: int, work: Path) -> Row:
    extractor = load_extractor(name)
    cache = work / f"cache-{extractor.name}"
    log.info("%s: indexing %s", extractor.name, reference.name)
    scene, mpx_s, mib_km2 = index(reference, extractor, cache)
    fps: dict[str, float] = {}
    statuses: dict[str, int] = {}
    for threads in ((2,) if name == "sift" else (1, 2)):  # OpenCV picks SIFT's threads
        ex = extractor if name == "sift" else load_extractor(name, threads=threads)
        settings = Settings(caches=(cache,), db=work / f"db-{extractor.name}-{threads}.sqlite")
        with LiveServer(create_app(settings, extractor=ex)) as server:
            if threads == 2:
                log.info("%s: %d /localize requests", extractor.name, requests)
                latencies, stages, st, units = localize_latency(server, scene, requests)
                statuses = {s: st.count(s) for s in sorted(set(st))}
            log.info("%s: a %d-frame flight on %d thread(s)", extractor.name, flight_frames,
                     threads)
            files, telemetry = flight_upload(scene, flight_frames)
            fps[f"{threads} thread{'s' if threads > 1 else ''}"], _ = batch_fps(
                server, f"speed-{threads}", files, telemetry)
    sift_ms = float(np.median(units))
    names = sorted({k for s in stages for k in s} - {"total"})
    p50, p95 = (float(np.percentile(latencies, q)) for q in (50, 95))
    ratios = np.array(latencies) / np.array(units)  # each request ÷ the unit timed just before
    r50, r95 = (float(np.percentile(ratios, q)) for q in (50, 95))
    return Row(extractor.name, round(mpx_s, 3), round(mib_km2, 2), round(p50, 1), round(p95, 1),
               round(sift_ms, 1), round(r50, 2), round(r95, 2),
               {k: round(statistics.mean(s.get(k, 0.0) for s in stages), 1) for k in names},
               statuses, {k: round(v, 2) for k, v in fps.items()})


def table(rows: Sequence[Row]) -> str:
    head = ("| extractor | /localize p50 / p95 | bare SIFT extraction | p50 / p95 ÷ SIFT "
            "extraction | batch frames/s (1 / 2 threads) | index Mpx/s | cache MiB/km² |\n"
            "|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        one = r.batch_fps.get("1 thread")
        lines.append(f"| {r.extractor} | {r.localize_p50_ms:.0f} / {r.localize_p95_ms:.0f} ms "
                     f"| {r.sift_extraction_ms:.0f} ms | {r.p50_ratio:.1f}× / "
                     f"{r.p95_ratio:.1f}× | {'—' if one is None else f'{one:.2f}'} / "
                     f"{r.batch_fps['2 threads']:.2f} | {r.index_mpx_per_s:.2f} | "
                     f"{r.cache_mib_per_km2:.1f} |")
    stages = sorted({k for r in rows for k in r.stage_ms})
    lines += ["", "| extractor | " + " | ".join(stages) + " |",
              "|---|" + "---|" * len(stages)]
    for r in rows:
        lines.append(f"| {r.extractor} | " + " | ".join(
            f"{r.stage_ms.get(k, 0.0):.0f}" for k in stages) + " |")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's options (``irfix-lab bench speed``)."""
    parser.add_argument("--reference", type=Path, default=DEFAULT_REFERENCE,
                        help="reference GeoTIFF (default ../shared/data/geotiff/rasterio/"
                             "cogeo.tif, 1030×1026 px at 0.47 m once in UTM)")
    parser.add_argument("--extractors", nargs="+", default=[DEFAULT_MODEL, "sift"],
                        help=f"model names or 'sift' (default {DEFAULT_MODEL} sift)")
    parser.add_argument("--requests", type=int, default=20,
                        help="timed /localize requests per extractor (after 2 warm-ups)")
    parser.add_argument("--flight-frames", type=int, default=16,
                        help="frames of the batch flight (640×512, telemetry CSV)")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH",
                        help="also write the rows as JSON")


def run_command(args: argparse.Namespace) -> int:
    """Run with parsed options: the tables to stdout, JSON to ``--json``."""
    if not args.reference.exists():
        print(f"irfix-lab bench speed: error: reference not found: {args.reference}",
              file=sys.stderr)
        return 2
    if args.requests < 1 or args.flight_frames < 2:
        print("irfix-lab bench speed: error: --requests ≥ 1 and --flight-frames ≥ 2",
              file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        rows = [run_one(n, args.reference, args.requests, args.flight_frames, Path(tmp))
                for n in args.extractors]
    print(table(rows))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"benchmark": "speed",
                                         "command": "irfix-lab " + " ".join(sys.argv[1:]),
                                         "rows": [asdict(r) for r in rows]}, indent=1))
    return 0
