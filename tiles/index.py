"""Index builder: reference raster → cache of per-tile features (incremental, resumable).

``build_index`` validates everything it can (reference, CRS, cache directory) before it
writes anything, then processes tiles row by row, one SQLite transaction each, and commits the
index by atomically replacing ``manifest.json``. An interrupted build resumes; a finished,
fresh cache is left as is; a stale one is rebuilt beside it and replaced only at the end. When
the build fails (e.g. the raster has no valid pixel), what this run created is removed.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal, Protocol

from tiles.errors import CacheError, EmptyRasterError
from tiles.extract import ExtractionSettings, FeatureExtractor, extract_patch
from tiles.grid import TileGrid, TileKey
from tiles.manifest import (
    MANIFEST_NAME,
    SCHEMA_VERSION,
    CacheStats,
    Manifest,
    ModelInfo,
    cache_key,
    manifest_to_dict,
    read_manifest,
    tiles_file_name,
    write_json_atomic,
)
from tiles.raster import ReferenceReader, open_reference, resampling_for
from tiles.store import TileWriter, locked, make_tile_features, remove_db

log = logging.getLogger(__name__)

Status = Literal["built", "resumed", "rebuilt", "up-to-date"]


@dataclass(frozen=True)
class IndexSettings:
    """How to index a reference (everything but ``checksum`` is part of the cache key)."""

    gsd_m: float | None = None
    tile_px: int = 512
    overlap_px: int = 64
    crs: str | None = None
    extraction: ExtractionSettings = field(default_factory=ExtractionSettings)
    checksum: bool = False


@dataclass(frozen=True)
class IndexProgress:
    """Progress of a build, reported after each tile."""

    done: int
    total: int
    skipped: int
    keypoints: int
    elapsed_s: float


@dataclass(frozen=True)
class IndexReport:
    """Outcome of ``build_index``."""

    cache_dir: str
    status: Status
    manifest: Manifest
    tiles_total: int
    tiles_skipped: int
    tiles_computed: int
    elapsed_s: float

    @property
    def tiles_per_s(self) -> float:
        return self.tiles_computed / self.elapsed_s if self.elapsed_s > 0 else 0.0


ProgressCallback = Callable[[IndexProgress], None]


class TileProcessor(Protocol):
    """Computes the features of the ``todo`` tiles and stores each with ``writer.put`` as it
    is done (resumability depends on it), reporting ``on_progress`` after each tile. The
    serial default is ``process_serial``; ``tiles.distributed.RayProcessor`` runs on Ray."""

    def __call__(self, reader: ReferenceReader, grid: TileGrid, extractor: FeatureExtractor,
                 extraction: ExtractionSettings, writer: TileWriter, todo: list[TileKey],
                 skipped: int, on_progress: ProgressCallback | None) -> None: ...


def preprocessing_settings(reader: ReferenceReader, extractor: FeatureExtractor,
                           settings: IndexSettings) -> dict[str, object]:
    """The preprocessing part of the cache key."""
    ratio = reader.frame.gsd_m / reader.native_gsd_m
    return {
        "extractor": dict(extractor.preprocessing),
        "extraction": settings.extraction.as_dict(),
        "bands": list(reader.info.bands),
        "resampling": resampling_for(ratio).name,
    }


def draft_manifest(reader: ReferenceReader, grid: TileGrid, extractor: FeatureExtractor,
                   preprocessing: Mapping[str, object]) -> Manifest:
    """The manifest of the index to build (not complete, no stats)."""
    model = ModelInfo(extractor.name, extractor.sha256, int(extractor.descriptor_dim))
    key = cache_key(reader.info.identity, reader.info.crs, grid, model, preprocessing)
    return Manifest(
        schema_version=SCHEMA_VERSION, cache_key=key, reference=reader.info.identity,
        reference_crs=reader.info.crs, lonlat_bounds=reader.info.lonlat_bounds, grid=grid,
        model=model, preprocessing=dict(preprocessing), tiles_file=tiles_file_name(key),
        created_utc=datetime.now(UTC).isoformat(timespec="seconds"))


def check_cache_dir(cache_dir: Path) -> None:
    """Refuse a cache path that is not a directory we may write, or a foreign non-empty one."""
    if cache_dir.exists():
        if not cache_dir.is_dir():
            raise CacheError(f"{cache_dir}: exists and is not a directory")
        if not os.access(cache_dir, os.W_OK | os.X_OK):
            raise CacheError(f"{cache_dir}: cache directory is not writable")
        names = {p.name for p in cache_dir.iterdir()}
        ours = {n for n in names
                if n.startswith((MANIFEST_NAME, f".{MANIFEST_NAME}.", "tiles-"))}
        if names and not ours:
            raise CacheError(f"{cache_dir}: not empty and not an irfix cache; "
                             "choose an empty or new directory")
        return
    parent = cache_dir.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise CacheError(f"{cache_dir}: cannot create the cache directory "
                         f"({parent} is not writable)")


def build_index(reference: str | Path, cache_dir: str | Path, extractor: FeatureExtractor,
                settings: IndexSettings = IndexSettings(), *,
                on_progress: ProgressCallback | None = None,
                processor: TileProcessor | None = None) -> IndexReport:
    """Index ``reference`` into ``cache_dir`` with ``extractor``; see the module docstring.
    ``processor`` computes the missing tiles (default ``process_serial``, in this process).

    Raises a ``TilesError`` subclass (``RasterReadError``, ``NotGeoreferencedError``,
    ``UnknownCRSError``, ``UnsupportedRasterError``, ``EmptyRasterError``, ``CacheError``).
    """
    cache = Path(cache_dir)
    with open_reference(reference, gsd_m=settings.gsd_m, crs=settings.crs,
                        checksum=settings.checksum) as reader:
        grid = TileGrid(reader.frame, settings.tile_px, settings.overlap_px)
        draft = draft_manifest(reader, grid, extractor,
                               preprocessing_settings(reader, extractor, settings))
        check_cache_dir(cache)
        created_dir = not cache.exists()
        try:
            cache.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CacheError(f"{cache}: cannot create the cache directory: {exc}") from exc
        try:
            with locked(cache):
                return _build_locked(reader, cache, draft, extractor, settings, on_progress,
                                     processor or process_serial)
        except BaseException as exc:
            if created_dir and not isinstance(exc, KeyboardInterrupt):
                shutil.rmtree(cache, ignore_errors=True)
            raise


def _build_locked(reader: ReferenceReader, cache: Path, draft: Manifest,
                  extractor: FeatureExtractor, settings: IndexSettings,
                  on_progress: ProgressCallback | None,
                  processor: TileProcessor) -> IndexReport:
    start = time.monotonic()
    try:
        current = read_manifest(cache)
    except CacheError as exc:
        log.warning("%s; it will be replaced", exc)
        current = None
    total = len(draft.grid)
    if (current is not None and current.complete and current.cache_key == draft.cache_key
            and (cache / current.tiles_file).is_file()):
        log.info("%s: index is up to date (%d tiles)", cache, total)
        return IndexReport(str(cache), "up-to-date", current, total, total, 0, 0.0)
    if current is not None and current.complete:
        log.warning("%s: cache is stale (reference, model or settings changed); rebuilding",
                    cache)
    db_path = cache / draft.tiles_file
    resumed = db_path.exists()
    try:
        with TileWriter(db_path, draft) as writer:
            done = writer.done()
            todo = [k for k in draft.grid.tile_keys() if k not in done]
            if done:
                log.info("resuming: %d of %d tiles already done", len(done), total)
            processor(reader, draft.grid, extractor, settings.extraction, writer, todo,
                     len(done), on_progress)
            tiles_done, with_data, with_kp, keypoints = writer.counts()
            if with_data == 0:
                raise EmptyRasterError(f"{reader.path}: the raster has no valid pixel "
                                       "(all nodata or transparent)")
            if with_kp == 0:
                raise EmptyRasterError(f"{reader.path}: no features found anywhere "
                                       "(featureless or nearly all nodata)")
            writer.finalize()
    except BaseException as exc:
        if not resumed and not isinstance(exc, KeyboardInterrupt):
            remove_db(db_path)
        raise
    stats = CacheStats(tiles_done, with_kp, keypoints, db_path.stat().st_size)
    final = replace(draft, complete=True, stats=stats)
    write_json_atomic(cache / MANIFEST_NAME, manifest_to_dict(final))
    _remove_other_databases(cache, keep=draft.tiles_file)
    status: Status = "resumed" if resumed else ("rebuilt" if current is not None else "built")
    elapsed = time.monotonic() - start
    log.info("%s: %s, %d tiles (%d with features), %d keypoints in %.1f s", cache, status,
             tiles_done, with_kp, keypoints, elapsed)
    return IndexReport(str(cache), status, final, total, total - len(todo), len(todo), elapsed)


def process_serial(reader: ReferenceReader, grid: TileGrid, extractor: FeatureExtractor,
                   extraction: ExtractionSettings, writer: TileWriter, todo: list[TileKey],
                   skipped: int, on_progress: ProgressCallback | None) -> None:
    """The ``TileProcessor`` of a local build: tile after tile, in this process."""
    start = time.monotonic()
    keypoints = 0
    log_every = max(len(todo) // 10, 1)
    for i, key in enumerate(todo, 1):
        patch = reader.read_tile(grid, key)
        features = extract_patch(extractor, patch, extraction)
        writer.put(make_tile_features(grid, key, features, float(patch.valid.mean())))
        keypoints += len(features)
        elapsed = time.monotonic() - start
        if on_progress is not None:
            on_progress(IndexProgress(skipped + i, len(grid), skipped, keypoints, elapsed))
        if i % log_every == 0 or i == len(todo):
            log.info("tile %d/%d (%d keypoints, %.2f tiles/s)", skipped + i, len(grid),
                     keypoints, i / max(elapsed, 1e-9))


def _remove_other_databases(cache: Path, keep: str) -> None:
    for path in cache.glob("tiles-*.sqlite"):
        if path.name != keep:
            with contextlib.suppress(OSError):
                remove_db(path)
                log.info("removed stale %s", path.name)
