"""Benchmark of ``POST /localize`` over real HTTP (numbers for docs/BENCHMARKS.md).

    python -m lab.drivers.benchmark [--model llfe-fast-fr|llfe-fast|X.onnx] [--requests 20]
        [--reference ../shared/data/geotiff/rasterio/cogeo.tif] [--extract-scales multi]
        [--heatmap-tta N] [--index-heatmap-tta N] [--descriptor-scales set3]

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
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from models.multiscale import SINGLE_SCALE
from models.registry import DEFAULT_MODEL
from models.tta import NO_TTA
from service.api import create_app
from service.commands import (
    add_descriptor_scales,
    add_extract_scales,
    add_frame_descriptor_scales,
    add_heatmap_tta,
)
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
          work: Path, index_extractor: FeatureExtractor | None = None,
          frame_scales: tuple[Sequence[float], Sequence[float]] | None = None,
          ) -> dict[str, Any]:
    """Latency of ``extractor``'s frames against a cache built by ``index_extractor``
    (default: the same extractor); ``frame_scales`` = (the extractor's descriptor scales, the
    frames' subset of them) sets ``IRFIX_FRAME_DESCRIPTOR_SCALES``."""
    import httpx

    cache = work / f"cache-{extractor.name}"
    t0 = time.perf_counter()
    report = build_index(reference, cache, index_extractor or extractor,
                         IndexSettings(tile_px=512, overlap_px=64))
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
    scales: dict[str, Any] = {} if frame_scales is None else {
        "descriptor_scales": ",".join(map(str, frame_scales[0])),
        "frame_descriptor_scales": ",".join(map(str, frame_scales[1]))}
    settings = Settings(caches=(cache,), db=work / f"db-{extractor.name}.sqlite", **scales)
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
    add_extract_scales(p)  # the model's (index and frames); SIFT always runs as it is
    add_heatmap_tta(p, what="the model's frames: ")
    add_heatmap_tta(p, flag="--index-heatmap-tta", what="the model's tiles: ")
    add_descriptor_scales(p)  # the model's (index and frames)
    add_frame_descriptor_scales(p, what="the model: ")
    args = p.parse_args(argv)
    if not args.reference.exists():
        print(f"reference not found: {args.reference}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        runs = ((args.model, args.extract_scales, args.heatmap_tta, args.index_heatmap_tta,
                 args.descriptor_scales, args.frame_descriptor_scales),
                ("sift", SINGLE_SCALE, NO_TTA, NO_TTA, SINGLE_SCALE, None))
        for name, scales, tta, index_tta, described, frames in runs:
            index = None if index_tta == tta else load_extractor(
                name, scales=scales, heatmap_tta=index_tta, descriptor_scales=described)
            out = bench(load_extractor(name, scales=scales, heatmap_tta=tta,
                                       descriptor_scales=described), args.reference,
                        args.requests, not args.no_heading, Path(tmp), index,
                        None if frames is None else (described, frames))
            print(json.dumps({**out, "extract_scales": list(scales), "heatmap_tta": tta,
                              "index_heatmap_tta": index_tta, "descriptor_scales": list(described),
                              "frame_descriptor_scales": list(frames or described)}),
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
