"""``irfix-lab bench indexing-ray``: indexing throughput, serial vs Ray with 1, 2, … workers.

    irfix-lab bench indexing-ray [--reference REF.tif] [--model llfe-fast-fr|sift]
                                 [--workers 1 2] [--tile 512] [--overlap 64] [--json PATH]

Builds the same reference from scratch into temporary caches: serially (onnxruntime's default
threads, as ``irfix index`` does, and one thread), then twice on a local Ray runtime of N CPUs
with N workers: cold, as a user's command (Ray's start included), and again on the warm
runtime. Per run: tiles/s and Mpx/s of the extraction phase (Ray: the warm build), the whole
command's time, where the time went (workers: read, extract; driver: fetch, write, idle), and
whether every stored tile is byte-identical to the serial build's.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import logging
import os
import platform
import sqlite3
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

from models.registry import DEFAULT_MODEL
from tiles.distributed import RayOptions, RayProcessor, ray_runtime
from tiles.extract import load_extractor
from tiles.index import IndexSettings, build_index
from tiles.manifest import read_manifest

log = logging.getLogger("irfix.bench")

DEFAULT_REFERENCE = (Path(__file__).resolve().parents[3] / "shared" / "data" / "geotiff"
                     / "rasterio" / "cogeo.tif")


@dataclass(frozen=True)
class RunRow:
    """One build: throughput, time split (Ray runs) and identity with the serial build."""

    run: str
    workers: int
    tiles: int
    wall_s: float
    phase_s: float
    tiles_per_s: float
    mpx_per_s: float
    wall_tiles_per_s: float
    startup_s: float | None = None
    read_s: float | None = None
    extract_s: float | None = None
    fetch_s: float | None = None
    write_s: float | None = None
    idle_s: float | None = None
    identical: bool | None = None
    differing_tiles: int | None = None


def _spin(n: int) -> float:
    """Seconds of a fixed pure-Python loop (one core's worth of work)."""
    start = time.perf_counter()
    total = 0
    for i in range(n):
        total += i * i
    return time.perf_counter() - start


def cpu_parallelism(processes: int = 2, n: int = 4_000_000) -> float:
    """How many cores' worth of work ``processes`` concurrent processes get done right now
    (``processes`` on an idle machine with that many free cores; less when they share)."""
    import multiprocessing

    alone = min(_spin(n) for _ in range(2))
    with multiprocessing.get_context("spawn").Pool(processes) as pool:
        pool.map(_spin, [n // 10] * processes)  # start-up out of the timing
        together = pool.map(_spin, [n] * processes)
    return round(processes * alone / max(together), 2)


def tile_digests(cache: Path) -> dict[tuple[int, int], str]:
    """sha256 of every stored tile row (bounds, counts, keypoints, scores, descriptors)."""
    m = read_manifest(cache)
    assert m is not None
    with contextlib.closing(sqlite3.connect(cache / m.tiles_file)) as db:
        rows = db.execute("SELECT * FROM tiles").fetchall()
    return {(r[0], r[1]): hashlib.sha256(repr(r[2:]).encode()).hexdigest() for r in rows}


def _row(run: str, workers: int, cache: Path, wall_s: float, phase_s: float,
         reference: dict[tuple[int, int], str] | None, **split: float) -> RunRow:
    m = read_manifest(cache)
    assert m is not None
    f, tiles = m.grid.frame, len(m.grid)
    mpx = f.width * f.height / 1e6
    digests = tile_digests(cache)
    differing = None if reference is None else sum(
        digests.get(k) != v for k, v in reference.items()) + len(set(digests) - set(reference))
    return RunRow(run=run, workers=workers, tiles=tiles, wall_s=round(wall_s, 2),
                  phase_s=round(phase_s, 2), tiles_per_s=round(tiles / phase_s, 3),
                  mpx_per_s=round(mpx / phase_s, 3), wall_tiles_per_s=round(tiles / wall_s, 3),
                  identical=None if differing is None else differing == 0,
                  differing_tiles=differing,
                  **{k: round(v, 2) for k, v in split.items()})


def run_serial(reference: Path, model: str, settings: IndexSettings, threads: int,
               workdir: Path) -> tuple[RunRow, dict[tuple[int, int], str]]:
    """Serial build with ``threads`` onnxruntime threads (0: its default)."""
    cache = workdir / f"serial-{threads}"
    extractor = load_extractor(model, threads=threads)
    start = time.perf_counter()
    report = build_index(reference, cache, extractor, settings)
    wall = time.perf_counter() - start
    label = "serial, onnxruntime default threads" if threads == 0 else f"serial, {threads} thread"
    return _row(label, 0, cache, wall, report.elapsed_s, None), tile_digests(cache)


def run_ray(reference: Path, model: str, settings: IndexSettings, workers: int,
            batch_tiles: int, workdir: Path,
            serial: dict[tuple[int, int], str] | None) -> RunRow:
    """Two builds on one fresh local Ray runtime of ``workers`` CPUs, one worker per CPU: the
    first as a user's command runs (runtime start included: ``wall_s``), the second on the
    warm runtime (new workers, steady state: throughput and time split)."""
    model_path = Path(model)
    name = str(model_path.resolve()) if model_path.exists() else model
    factory = partial(load_extractor, name, threads=1)
    options = RayOptions("local", workers=workers, batch_tiles=batch_tiles)
    start = time.perf_counter()
    with ray_runtime(options):
        init_s = time.perf_counter() - start
        cold = RayProcessor(options, factory)
        build_index(reference, workdir / f"ray-{workers}-cold", factory(), settings,
                    processor=cold)
        wall = time.perf_counter() - start
        warm = RayProcessor(options, factory)
        build_index(reference, workdir / f"ray-{workers}", factory(), settings, processor=warm)
    c, s = cold.stats, warm.stats
    assert c is not None and s is not None
    if serial is not None and tile_digests(workdir / f"ray-{workers}-cold") != serial:
        log.warning("the cold Ray build with %d workers differs from the serial build", workers)
    return _row(f"Ray, {workers} worker{'s' if workers > 1 else ''}", workers,
                workdir / f"ray-{workers}", wall, s.elapsed_s, serial,
                startup_s=init_s + c.startup_s, read_s=s.read_s, extract_s=s.extract_s,
                fetch_s=s.fetch_s, write_s=s.write_s, idle_s=s.wait_s)


def table(rows: Sequence[RunRow]) -> str:
    """Markdown table; speed-up against the first Ray run (1 worker)."""
    base = next((r for r in rows if r.workers == 1), None)
    lines = ["| run | tiles/s | Mpx/s | speed-up | whole command s (tiles/s) | Ray start s "
             "| read / extract s (workers) | fetch / write / idle s (driver) | identical |",
             "|---|---|---|---|---|---|---|---|---|"]

    def num(v: float | None) -> str:
        return "—" if v is None else f"{v:.2f}"

    for r in rows:
        speedup = f"{r.tiles_per_s / base.tiles_per_s:.2f}×" if base and r.workers else "—"
        same = "—" if r.identical is None else ("yes" if r.identical else
                                                f"no ({r.differing_tiles} tiles)")
        lines.append(
            f"| {r.run} | {r.tiles_per_s:.2f} | {r.mpx_per_s:.3f} | {speedup} | "
            f"{r.wall_s:.1f} ({r.wall_tiles_per_s:.2f}) | {num(r.startup_s)} | "
            f"{num(r.read_s)} / {num(r.extract_s)} | {num(r.fetch_s)} / {num(r.write_s)} / "
            f"{num(r.idle_s)} | {same} |")
    return "\n".join(lines)


def ceiling(rows: Sequence[RunRow]) -> str:
    """Where one driver stops scaling: its per-tile time in the widest run against a worker's
    per-tile time in the least contended run (on a cluster every worker has its own core)."""
    ray_rows = [r for r in rows if r.workers]
    r = max(ray_rows, key=lambda r: r.workers)
    driver_s = ((r.fetch_s or 0.0) + (r.write_s or 0.0)) / r.tiles
    worker_s = min(((w.extract_s or 0.0) + (w.read_s or 0.0)) / w.tiles for w in ray_rows)
    limit = 1 / max(driver_s, 1e-6)
    return (f"driver: {driver_s * 1e3:.1f} ms per tile fetched and written → at most "
            f"{limit:.0f} tiles/s from one driver; a worker takes {worker_s:.2f} s per tile "
            f"(read + extract) → one driver keeps up with about {limit * worker_s:.0f} workers")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's options (``irfix-lab bench indexing-ray``)."""
    parser.add_argument("--reference", type=Path, default=DEFAULT_REFERENCE,
                        help="reference raster (default ../shared/data/geotiff/rasterio/"
                             "cogeo.tif)")
    parser.add_argument("--model", default=DEFAULT_MODEL,
                        help=f"model name, .onnx path or 'sift' (default {DEFAULT_MODEL})")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2],
                        help="Ray worker counts to run (default 1 2)")
    parser.add_argument("--batch-tiles", type=int, default=RayOptions.batch_tiles,
                        help="most tiles per Ray task (default as irfix index: "
                             f"{RayOptions.batch_tiles}, fewer on small references)")
    parser.add_argument("--tile", type=int, default=512)
    parser.add_argument("--overlap", type=int, default=64)
    parser.add_argument("--gsd", type=float, default=None)
    parser.add_argument("--json", type=Path, default=None, metavar="PATH",
                        help="also write the rows as JSON")


def _machine() -> dict[str, object]:
    import onnxruntime
    import ray

    return {"python": platform.python_version(), "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
            "onnxruntime": onnxruntime.__version__, "ray": ray.__version__}


def run_command(args: argparse.Namespace) -> int:
    """Run with parsed options: the table to stdout, JSON to ``--json``."""
    prog = "irfix-lab bench indexing-ray"
    if not args.reference.exists():
        print(f"{prog}: error: reference not found: {args.reference}", file=sys.stderr)
        return 2
    if min(args.workers) < 1 or args.batch_tiles < 1:
        print(f"{prog}: error: --workers and --batch-tiles must be ≥ 1", file=sys.stderr)
        return 2
    settings = IndexSettings(gsd_m=args.gsd, tile_px=args.tile, overlap_px=args.overlap)
    load, parallel = os.getloadavg(), cpu_parallelism(max(args.workers))
    print(f"load average {load[0]:.2f} before the run; {max(args.workers)} busy processes "
          f"get {parallel:.2f} cores' worth of work done")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        default, serial = run_serial(args.reference, args.model, settings, 0, work)
        one, _ = run_serial(args.reference, args.model, settings, 1, work)
        rows = [default, one, *(run_ray(args.reference, args.model, settings, n,
                                        args.batch_tiles, work, serial)
                                for n in args.workers)]
    print(table(rows))
    print(ceiling(rows))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({
            "benchmark": "indexing-ray", "command": "irfix-lab " + " ".join(sys.argv[1:]),
            "reference": str(args.reference), "model": args.model,
            "date": time.strftime("%Y-%m-%d"), "machine": _machine(),
            "load_average": load, "cpu_parallelism": parallel,
            "cpu_parallelism_after": cpu_parallelism(max(args.workers)),
            "rows": [asdict(r) for r in rows]}, indent=1))
    return 0
