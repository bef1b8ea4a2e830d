"""``irfix index``: precompute LLFE features of a reference GeoTIFF into a tile cache.

    irfix index REFERENCE.tif --cache DIR [--gsd METRES] [--tile PX] [--overlap PX]
    irfix index REFERENCE.tif --cache DIR --ray local|auto|HOST:PORT [--ray-workers N]
    irfix index --info DIR
"""

from __future__ import annotations

import argparse
import logging
import sys
from functools import partial
from pathlib import Path
from typing import Any

from models.registry import DEFAULT_MODEL
from tiles.distributed import RayOptions, RayProcessor, RayStats
from tiles.errors import TilesError
from tiles.extract import ExtractionSettings, FeatureExtractor, load_extractor
from tiles.index import IndexProgress, IndexReport, IndexSettings, TileProcessor, build_index
from tiles.store import CacheInfo, describe_cache

log = logging.getLogger(__name__)

PROG = "irfix index"


def register(subparsers: Any) -> None:
    """Add the ``index`` sub-command."""
    p = subparsers.add_parser(
        "index", help="index a reference GeoTIFF into a tile cache of precomputed features",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("reference", nargs="?", metavar="REFERENCE",
                   help="reference raster (GeoTIFF, COG, anything rasterio opens)")
    p.add_argument("--cache", metavar="DIR", help="cache directory (created if missing)")
    p.add_argument("--info", metavar="DIR", help="describe an existing cache and exit")
    p.add_argument("--gsd", type=float, metavar="METRES", dest="gsd_m",
                   help="working ground sample distance in metres (default: native)")
    p.add_argument("--tile", type=int, default=512, metavar="PX", dest="tile_px",
                   help="tile size in pixels (default 512)")
    p.add_argument("--overlap", type=int, default=64, metavar="PX", dest="overlap_px",
                   help="tile overlap in pixels (default 64)")
    p.add_argument("--crs", metavar="CRS",
                   help="working CRS (default: native if metric and true to scale, else UTM)")
    p.add_argument("--model", default=DEFAULT_MODEL,
                   help="LLFE model name or .onnx path; 'sift' for the OpenCV SIFT baseline")
    p.add_argument("--max-keypoints", type=int, default=2048, metavar="N",
                   help="keypoints per tile (default 2048)")
    p.add_argument("--checksum", action="store_true",
                   help="identify the reference by sha256 instead of path + size + mtime")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="extract tiles on Ray: 'local' (a runtime on this machine), 'auto' (the "
                        "cluster this node joined) or HOST:PORT of a head; the cache is written "
                        "here (docs/INDEXING.md)")
    p.add_argument("--ray-workers", type=int, metavar="N",
                   help="Ray workers, one CPU each (default: every CPU of the cluster)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Handler: returns the process exit code (0 ok, 2 error)."""
    try:
        if args.info:
            print(format_info(describe_cache(args.info)))
            return 0
        if not args.reference or not args.cache:
            return _fail("give REFERENCE and --cache DIR (or --info DIR)")
        settings = IndexSettings(
            gsd_m=args.gsd_m, tile_px=args.tile_px, overlap_px=args.overlap_px, crs=args.crs,
            extraction=ExtractionSettings(max_keypoints=args.max_keypoints),
            checksum=args.checksum)
        _check_settings(settings)
        processor = _ray_processor(args)
        extractor = load_extractor(args.model, threads=1 if processor is not None else 0)
        report = build_with_progress(args.reference, args.cache, extractor, settings,
                                     processor=processor)
    except TilesError as exc:
        return _fail(str(exc))
    except (ValueError, OSError) as exc:
        return _fail(str(exc))
    except Exception as exc:
        if _is_model_error(exc):
            return _fail(f"model {args.model!r}: {exc}")
        raise
    print(format_report(report))
    if processor is not None and processor.stats is not None:
        print(format_ray_stats(processor.stats))
    return 0


def _ray_processor(args: argparse.Namespace) -> RayProcessor | None:
    """The Ray tile processor of ``--ray`` (None without it); ``ValueError`` on bad options."""
    if args.ray is None:
        if args.ray_workers is not None:
            raise ValueError("--ray-workers needs --ray ADDRESS")
        return None
    options = RayOptions(address=args.ray, workers=args.ray_workers)
    model = Path(args.model)
    name = str(model.resolve()) if model.exists() else args.model  # workers' cwd differs
    return RayProcessor(options, partial(load_extractor, name, threads=1))


def build_with_progress(reference: str | Path, cache: str | Path, extractor: FeatureExtractor,
                        settings: IndexSettings, *,
                        processor: TileProcessor | None = None) -> IndexReport:
    """``build_index`` with a tqdm progress bar on stderr (shown on a terminal only); also
    what ``irfix localize`` indexes a reference with on first use. ``processor``: see
    ``build_index`` (e.g. ``tiles.distributed.RayProcessor``)."""
    from tqdm import tqdm

    bar: Any = None

    def progress(p: IndexProgress) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(total=p.total, initial=p.skipped, unit="tile", file=sys.stderr,
                       disable=None, dynamic_ncols=True, desc="indexing")
        bar.update(1)
        bar.set_postfix(keypoints=p.keypoints, refresh=False)

    try:
        return build_index(reference, cache, extractor, settings, on_progress=progress,
                           processor=processor)
    finally:
        if bar is not None:
            bar.close()


def _check_settings(settings: IndexSettings) -> None:
    if settings.gsd_m is not None and not settings.gsd_m > 0:
        raise ValueError(f"--gsd must be positive, got {settings.gsd_m}")
    if settings.tile_px < 16:
        raise ValueError(f"--tile must be ≥ 16 px, got {settings.tile_px}")
    if not 0 <= settings.overlap_px <= settings.tile_px // 2:
        raise ValueError(f"--overlap must be between 0 and half the tile, got "
                         f"{settings.overlap_px}")
    if settings.extraction.max_keypoints < 1:
        raise ValueError("--max-keypoints must be ≥ 1")


def _is_model_error(exc: Exception) -> bool:
    try:
        from models.errors import ModelError
    except ImportError:  # pragma: no cover
        return False
    return isinstance(exc, ModelError | ImportError)


def _fail(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 2


def format_report(report: IndexReport) -> str:
    """One line summarising a build."""
    m = report.manifest
    s = m.stats
    kp = s.keypoints if s else 0
    rate = f", {report.tiles_per_s:.2f} tiles/s" if report.tiles_computed else ""
    return (f"{report.cache_dir}: {report.status}; {report.tiles_total} tiles "
            f"({report.tiles_computed} computed, {report.tiles_skipped} reused), {kp} keypoints, "
            f"{report.elapsed_s:.1f} s{rate}")


def format_ray_stats(s: RayStats) -> str:
    """Where a Ray build's time went (worker times summed over the workers)."""
    return (f"ray: {s.workers} workers on {s.nodes} node(s), {s.tiles} tiles in {s.batches} "
            f"batches, {s.restarts} restarted; start {s.startup_s:.1f} s, extraction "
            f"{s.elapsed_s:.1f} s (workers: read {s.read_s:.1f} s, extract {s.extract_s:.1f} s; "
            f"driver: fetch {s.fetch_s:.1f} s, write {s.write_s:.1f} s, idle {s.wait_s:.1f} s)")


def format_info(info: CacheInfo) -> str:
    """Human-readable description of a cache for ``--info``."""
    m, s, g = info.manifest, info.stats, info.manifest.grid
    f = g.frame
    b = f.lonlat_bounds()
    state = "complete" if info.complete else f"incomplete ({s.tiles_done}/{info.tiles_total})"
    area_km2 = f.width * f.height * f.gsd_m ** 2 / 1e6
    lines = [
        f"cache:      {info.cache_dir} ({state})",
        f"reference:  {m.reference.path}"
        + (f" ({m.reference.size_bytes} bytes)" if m.reference.size_bytes else ""),
        f"source CRS: {_short_crs(m.reference_crs)}",
        f"working:    {_short_crs(f.crs)}, GSD {f.gsd_m:.4g} m, {f.width}×{f.height} px, "
        f"{area_km2:.4g} km²",
        f"extent:     west {b.west:.6f}, south {b.south:.6f}, east {b.east:.6f}, "
        f"north {b.north:.6f} (lon/lat, WGS 84)",
        f"tiles:      {g.cols}×{g.rows} = {len(g)} of {g.tile_px} px, overlap {g.overlap_px} px; "
        f"{s.tiles_done} done, {s.tiles_with_features} with features",
        f"keypoints:  {s.keypoints}",
        f"size:       {_human_bytes(s.size_bytes)}",
        f"model:      {m.model.name} sha256 {m.model.sha256}",
        f"schema:     {m.schema_version}, created {m.created_utc}",
    ]
    return "\n".join(lines)


def _short_crs(crs: str) -> str:
    return crs if len(crs) < 60 else crs.split('"')[1] if '"' in crs else crs[:60] + "…"


def _human_bytes(n: int) -> str:
    size = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{size:.1f} {unit}" if unit != "B" else f"{n} B"
        size /= 1024
    return f"{n} B"  # pragma: no cover
