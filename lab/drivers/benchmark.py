"""Benchmark of ``POST /localize`` over real HTTP (numbers for docs/BENCHMARKS.md).

    python -m lab.drivers.benchmark [--model llfe-fast-fr|llfe-fast|X.onnx] [--requests 20]
        [--reference ../shared/data/geotiff/rasterio/cogeo.tif]

Indexes the reference (512 px tiles, 64 px overlap: a 1024² raster is a 3×3 grid) once with
the LLFE model and once with SIFT, serves each with uvicorn on loopback, and sends a
640×512 frame (a grey, tone-mapped crop of the reference, so both extractors verify) whose
prior makes the whole 3×3 neighbourhood the candidate set. Prints one JSON object per
extractor: client latency p50/p95 and the mean share of each engine stage.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from models.registry import DEFAULT_MODEL
from service.api import create_app
from service.settings import Settings
from tiles.extract import FeatureExtractor, load_extractor
from tiles.geodesy import map_to_lonlat, parse_crs
from tiles.index import IndexSettings, build_index
from tiles.raster import open_reference

DEFAULT_REFERENCE = (Path(__file__).resolve().parents[3] / "shared" / "data" / "geotiff"
                     / "rasterio" / "cogeo.tif")


def _serve(app: Any) -> tuple[Any, threading.Thread, socket.socket, str]:
    import uvicorn

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)
    return server, thread, sock, f"http://127.0.0.1:{sock.getsockname()[1]}"


def bench(extractor: FeatureExtractor, reference: Path, requests: int, heading: bool,
          work: Path) -> dict[str, Any]:
    """Latency of ``extractor``'s frames against a cache built by the same extractor."""
    import httpx

    cache = work / f"cache-{extractor.name}"
    t0 = time.perf_counter()
    report = build_index(reference, cache, extractor, IndexSettings(tile_px=512, overlap_px=64))
    index_s = time.perf_counter() - t0
    grid = report.manifest.grid
    f = grid.frame
    with open_reference(reference, frame=f) as reader:
        pixels = reader.read_bounds(f.bounds).pixels
    cx, cy = f.width // 2, f.height // 2
    crop = np.ascontiguousarray(pixels[cy - 256:cy + 256, cx - 320:cx + 320])
    grey = cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY) if crop.ndim == 3 else crop
    frame = (255 * (grey / 255.0) ** 0.7).astype(np.uint8)
    ok, png = cv2.imencode(".png", frame)
    assert ok
    lon, lat = map_to_lonlat(parse_crs(f.crs), f.west + cx * f.gsd_m, f.north - cy * f.gsd_m)
    form = {"lat": str(lat), "lon": str(lon), "prior_sigma_m": "30"}
    if heading:
        form["heading_deg"] = "0"
    settings = Settings(caches=(cache,), db=work / f"db-{extractor.name}.sqlite")
    server, thread, sock, url = _serve(create_app(settings, extractor=extractor))
    latencies, stages, statuses, tiles = [], [], [], 0
    try:
        with httpx.Client(base_url=url, timeout=120) as http:
            for i in range(requests + 2):
                t = time.perf_counter()
                r = http.post("/localize", data=form,
                              files={"frame": ("frame.png", png.tobytes(), "image/png")})
                elapsed = (time.perf_counter() - t) * 1000
                r.raise_for_status()
                fix = r.json()
                if i < 2:  # warm-up: caches, onnxruntime arenas
                    continue
                latencies.append(elapsed)
                stages.append(fix["timings_ms"])
                statuses.append(fix["status"])
                tiles = len(fix["diagnostics"].get("candidate_tiles", []))
    finally:
        server.should_exit = True
        thread.join(30)
        sock.close()
    total = statistics.mean(s["total"] + s.get("decode", 0.0) for s in stages)
    names = sorted({k for s in stages for k in s} - {"total"})
    share = {k: round(statistics.mean(s.get(k, 0.0) for s in stages) / total, 3) for k in names}
    mean_ms = {k: round(statistics.mean(s.get(k, 0.0) for s in stages), 1) for k in names}
    return {"extractor": extractor.name, "reference": str(reference), "gsd_m": round(f.gsd_m, 3),
            "grid": [grid.cols, grid.rows], "candidate_tiles": tiles, "frame_px": [640, 512],
            "heading_given": heading, "requests": len(latencies),
            "p50_ms": round(float(np.percentile(latencies, 50)), 1),
            "p95_ms": round(float(np.percentile(latencies, 95)), 1),
            "engine_ms": round(total, 1), "stage_share": share, "stage_mean_ms": mean_ms,
            "statuses": {s: statuses.count(s) for s in set(statuses)},
            "index_s": round(index_s, 1)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default=DEFAULT_MODEL)
    p.add_argument("--reference", type=Path, default=DEFAULT_REFERENCE)
    p.add_argument("--requests", type=int, default=20)
    p.add_argument("--no-heading", action="store_true",
                   help="omit heading_deg: the engine tries up to 8 rotations")
    args = p.parse_args(argv)
    if not args.reference.exists():
        print(f"reference not found: {args.reference}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        for name in (args.model, "sift"):
            out = bench(load_extractor(name), args.reference, args.requests,
                        not args.no_heading, Path(tmp))
            print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
