"""Benchmarks of reference indexing and tile lookup (numbers for docs/BENCHMARKS.md).

    python -m lab.bench.indexing indexing REFERENCE.tif [--model sift|llfe-fast|X.onnx] [--gsd M]
    python -m lab.bench.indexing lookup [--areas 100 10000] [--queries 2000]

Prints one JSON object per measurement.
"""

from __future__ import annotations

import argparse
import importlib
import json
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tiles.extract import FeatureExtractor, SiftExtractor
from tiles.geodesy import map_to_lonlat, parse_crs
from tiles.grid import TileGrid, TileKey, WorkingFrame
from tiles.index import IndexSettings, build_index
from tiles.lookup import SpatialIndex
from tiles.store import open_store


def _latency_us(fn: Callable[[int], object], n: int) -> dict[str, float]:
    """Median and 99th percentile of ``fn(i)`` over ``n`` calls, in microseconds."""
    times = []
    for i in range(n):
        start = time.perf_counter()
        fn(i)
        times.append((time.perf_counter() - start) * 1e6)
    return {"median_us": round(statistics.median(times), 1),
            "p99_us": round(float(np.percentile(times, 99)), 1)}


def bench_indexing(reference: Path, extractor: FeatureExtractor,
                   settings: IndexSettings) -> dict[str, Any]:
    """Index ``reference`` from scratch into a temp cache; throughput and cache size."""
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "cache"
        start = time.perf_counter()
        report = build_index(reference, cache, extractor, settings)
        elapsed = time.perf_counter() - start
        m = report.manifest
        f = m.grid.frame
        area_km2 = f.width * f.height * f.gsd_m ** 2 / 1e6
        size = sum(p.stat().st_size for p in cache.iterdir())
        with open_store(cache) as store:
            keys = store.tile_keys()
            cold = _latency_us(lambda i: store.get(keys[i % len(keys)]), len(keys))
            warm = _latency_us(lambda i: store.get(keys[i % len(keys)]), 200)
            spatial = store.spatial_index()
            lon, lat = m.lonlat_bounds.west, m.lonlat_bounds.south
            lookup = _latency_us(lambda i: spatial.in_circle(lat, lon, 200.0), 200)
    stats = m.stats
    assert stats is not None
    return {
        "benchmark": "indexing", "reference": str(reference), "model": extractor.name,
        "working_crs": f.crs, "gsd_m": round(f.gsd_m, 4), "frame_px": [f.width, f.height],
        "area_km2": round(area_km2, 4), "tiles": len(m.grid), "tile_px": m.grid.tile_px,
        "overlap_px": m.grid.overlap_px, "keypoints": stats.keypoints,
        "elapsed_s": round(elapsed, 2), "tiles_per_s": round(len(m.grid) / elapsed, 2),
        "km2_per_s": round(area_km2 / elapsed, 4),
        "megapixels_per_s": round(f.width * f.height / 1e6 / elapsed, 3),
        "cache_bytes": size, "cache_mib_per_km2": round(size / 2**20 / area_km2, 1),
        "bytes_per_keypoint": round(size / max(stats.keypoints, 1), 1),
        "tile_read_cold": cold, "tile_read_warm": warm, "circle_lookup": lookup,
    }


def synthetic_grid(area_km2: float, gsd_m: float = 0.5, tile_px: int = 512,
                   overlap_px: int = 64) -> TileGrid:
    """A square UTM tile grid of about ``area_km2``."""
    side_px = round(np.sqrt(area_km2) * 1000 / gsd_m)
    frame = WorkingFrame("EPSG:32633", 450_000.0, 5_400_000.0, gsd_m, side_px, side_px)
    return TileGrid(frame, tile_px, overlap_px)


def bench_lookup(area_km2: float, queries: int, seed: int = 0) -> dict[str, Any]:
    """R-tree build time and query latency on a synthetic grid (random query centres)."""
    grid = synthetic_grid(area_km2)
    start = time.perf_counter()
    index = SpatialIndex.from_grid(grid)
    build_s = time.perf_counter() - start
    b = grid.frame.bounds
    rng = np.random.default_rng(seed)
    xs = rng.uniform(b.west, b.east, queries)
    ys = rng.uniform(b.south, b.north, queries)
    lons, lats = map_to_lonlat(parse_crs(grid.frame.crs), xs, ys)
    d = 0.005  # ≈ 500 m polygon squares

    def square(i: int) -> list[tuple[float, float]]:
        lo, la = float(lons[i]), float(lats[i])
        return [(lo - d, la - d), (lo + d, la - d), (lo + d, la + d), (lo - d, la + d)]

    hits = [len(index.in_circle(float(lats[i]), float(lons[i]), 300.0)) for i in range(20)]
    return {
        "benchmark": "lookup", "area_km2": area_km2, "tiles": len(grid),
        "build_s": round(build_s, 3),
        "circle_300m": _latency_us(lambda i: index.in_circle(float(lats[i]), float(lons[i]),
                                                             300.0), queries),
        "circle_2km": _latency_us(lambda i: index.in_circle(float(lats[i]), float(lons[i]),
                                                            2000.0), queries),
        "polygon_1km": _latency_us(lambda i: index.in_polygon(square(i)), queries),
        "neighbours": _latency_us(lambda i: grid.neighbours(TileKey(i % grid.cols, 0)), queries),
        "mean_tiles_circle_300m": round(float(np.mean(hits)), 1),
    }


def _extractor(name: str) -> FeatureExtractor:
    if name == "sift":
        return SiftExtractor()
    runtime = importlib.import_module("models.runtime")  # optional: only for real models
    model: FeatureExtractor = runtime.load_model(name)
    return model


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lab.bench.indexing", description=__doc__)
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("indexing")
    p.add_argument("reference", type=Path)
    p.add_argument("--model", default="sift")
    p.add_argument("--gsd", type=float, default=None)
    p.add_argument("--tile", type=int, default=512)
    p.add_argument("--overlap", type=int, default=64)
    q = sub.add_parser("lookup")
    q.add_argument("--areas", type=float, nargs="+", default=[100.0, 10_000.0])
    q.add_argument("--queries", type=int, default=2000)
    args = parser.parse_args(argv)
    if args.what == "indexing":
        settings = IndexSettings(gsd_m=args.gsd, tile_px=args.tile, overlap_px=args.overlap)
        print(json.dumps(bench_indexing(args.reference, _extractor(args.model), settings)))
    else:
        for area in args.areas:
            print(json.dumps(bench_lookup(area, args.queries)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
