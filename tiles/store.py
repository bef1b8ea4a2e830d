"""Tile store: the SQLite file of per-tile features, its writer and its LRU-cached reader.

Layout of a cache directory::

    manifest.json              the finished index (written atomically: temp file + os.replace)
    tiles-<key16>.sqlite       one row per processed tile: bounds, keypoints (tile pixels and
                               map coordinates), scores, int8 descriptors (float16 in
                               caches of schema 1, which are still read)

While a build runs, its SQLite file is in WAL mode and ``manifest.json`` still describes the
previous index (if any); each tile is one transaction, so an interrupted build resumes where
it stopped. The build ends by switching the file to rollback-journal mode (one immutable file)
and atomically replacing ``manifest.json``, the single commit point. A cache whose key
(reference identity, model, preprocessing, frame, tiling, schema version) differs from the
requested one is stale and never mixed with new tiles.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import logging
import os
import sqlite3
import threading
import time
from collections import OrderedDict
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.types import Features
from tiles.errors import CacheError, IncompleteCacheError, StaleCacheError
from tiles.geodesy import distance_to_lonlat_bounds_m
from tiles.grid import Bounds, TileGrid, TileKey, pixel_to_map
from tiles.lookup import SpatialIndex
from tiles.manifest import (
    MANIFEST_NAME,
    READABLE_SCHEMAS,
    SCHEMA_VERSION,
    CacheStats,
    Manifest,
    manifest_from_dict,
    manifest_to_dict,
    read_manifest,
)
from tiles.raster import reference_identity

log = logging.getLogger(__name__)

FOOTPRINT_SLACK_M = 1000.0
"""``tiles_in_circle`` asks the R-tree only within this much (plus 1 %) of the footprint: the
box test is approximate near the poles; the tiles' own bounds decide."""

DEFAULT_CACHE_BYTES = 128 << 20

FINALIZE_WAIT_S = 10.0
"""How long ``TileWriter.finalize`` waits for other connections to the tile file (a reader of
a partial cache) to close before it gives up: leaving WAL mode needs the file to itself."""


@dataclass(frozen=True)
class TileFeatures:
    """Stored features of one tile.

    ``xy`` are tile pixels (corner origin), ``map_xy`` the same points in the working CRS;
    ``descriptors`` are int8, each row scaled by its largest component (float16 from a
    schema-1 cache): directions only, ``to_features`` gives float32 unit vectors.
    """

    key: TileKey
    bounds: Bounds
    xy: NDArray[np.float32]
    map_xy: NDArray[np.float64]
    scores: NDArray[np.float32]
    descriptors: NDArray[Any]  # int8 (schema 2) or float16 (schema 1), (N, D)
    valid_fraction: float

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    @property
    def nbytes(self) -> int:
        return int(self.xy.nbytes + self.map_xy.nbytes + self.scores.nbytes
                   + self.descriptors.nbytes)

    def to_features(self, tile_px: int) -> Features:
        return Features(self.xy, self.scores, unit_descriptors(self.descriptors),
                        (tile_px, tile_px))

    def descriptor_blob(self) -> bytes:
        """The stored descriptors (int8)."""
        return np.ascontiguousarray(quantize_descriptors(self.descriptors)).tobytes()


def quantize_descriptors(desc: NDArray[np.generic]) -> NDArray[np.int8]:
    """(N, D) descriptors → int8 directions: each row scaled so its largest component is
    ±127 and rounded (int8 rows are returned as they are). Matching compares directions
    (cosines), so the scale is not kept; the rounding moves a unit descriptor's cosine to
    another by about 1e-3."""
    d = np.asarray(desc)
    if d.dtype == np.int8:
        return d
    d32 = d.astype(np.float32)
    peak = np.maximum(np.abs(d32).max(axis=1, keepdims=True) if d32.size else 1.0, 1e-12)
    return np.clip(np.rint(d32 * (127.0 / peak)), -127, 127).astype(np.int8)


def unit_descriptors(desc: NDArray[np.generic]) -> NDArray[np.float32]:
    """Stored descriptors (int8 or float16) → float32 unit vectors."""
    out = np.asarray(desc, np.float32)
    out = out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-12)
    return np.ascontiguousarray(out, np.float32)


# ---------------------------------------------------------------------------------------------
# pure functions


def make_tile_features(grid: TileGrid, key: TileKey, features: Features,
                       valid_fraction: float) -> TileFeatures:
    """Attach map coordinates and bounds to a tile's features; descriptors → int8."""
    xy = np.ascontiguousarray(features.xy, np.float32).reshape(-1, 2)
    mx, my = pixel_to_map(grid.transform(key), xy[:, 0], xy[:, 1])
    dim = features.descriptors.shape[1] if features.descriptors.ndim == 2 else 0
    return TileFeatures(
        key=key, bounds=grid.bounds(key), xy=xy, map_xy=np.stack([mx, my], axis=1),
        scores=np.ascontiguousarray(features.scores, np.float32).reshape(-1),
        descriptors=quantize_descriptors(
            np.asarray(features.descriptors, np.float32).reshape(-1, dim)),
        valid_fraction=float(valid_fraction))


# ---------------------------------------------------------------------------------------------
# file helpers (I/O edge)


@contextlib.contextmanager
def locked(cache_dir: Path) -> Iterator[None]:
    """Exclusive advisory lock on the cache directory itself (no lock file is created)."""
    fd = os.open(cache_dir, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            raise CacheError(f"{cache_dir}: another irfix index is writing this cache") from exc
        yield
    finally:
        os.close(fd)


def remove_db(path: Path) -> None:
    """Delete an SQLite file and its WAL side files."""
    for p in (path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")):
        with contextlib.suppress(FileNotFoundError):
            p.unlink()


def directory_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.iterdir() if p.is_file())


# ---------------------------------------------------------------------------------------------
# SQLite


_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (name TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS tiles (
    col INTEGER NOT NULL, row INTEGER NOT NULL,
    west REAL NOT NULL, south REAL NOT NULL, east REAL NOT NULL, north REAL NOT NULL,
    n INTEGER NOT NULL, valid_fraction REAL NOT NULL,
    xy BLOB NOT NULL, map_xy BLOB NOT NULL, scores BLOB NOT NULL, descriptors BLOB NOT NULL,
    PRIMARY KEY (col, row)
) WITHOUT ROWID;
"""


def descriptor_dtype(schema_version: int) -> type[np.int8] | type[np.float16]:
    """How a cache of this schema stores descriptors."""
    return np.float16 if schema_version == 1 else np.int8


def _tile_from_row(row: tuple[Any, ...], dim: int,
                   dtype: type[np.int8] | type[np.float16] = np.int8) -> TileFeatures:
    col, r, west, south, east, north, n, vf, xy, mxy, sc, de = row
    if len(de) != n * dim * np.dtype(dtype).itemsize:
        raise CacheError(f"tile ({col}, {r}) holds {len(de)} descriptor bytes, the cache's "
                         f"model makes {n} × {dim} {np.dtype(dtype).name}")
    return TileFeatures(
        key=TileKey(col, r), bounds=Bounds(west, south, east, north),
        xy=np.frombuffer(xy, np.float32).reshape(n, 2),
        map_xy=np.frombuffer(mxy, np.float64).reshape(n, 2),
        scores=np.frombuffer(sc, np.float32),
        descriptors=np.frombuffer(de, dtype).reshape(n, dim),
        valid_fraction=vf)


class TileWriter:
    """Appends tiles to a cache's SQLite file (WAL, one transaction per tile)."""

    def __init__(self, path: Path, manifest: Manifest) -> None:
        self.path = path
        self.manifest = manifest
        try:
            self._db = sqlite3.connect(path, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.executescript(_SCHEMA)
            row = self._db.execute("SELECT value FROM meta WHERE name='cache_key'").fetchone()
        except sqlite3.Error as exc:
            raise CacheError(f"{path}: cannot open tile database: {exc}") from exc
        if row is None:
            text = json.dumps(manifest_to_dict(manifest), sort_keys=True)
            with self._db:
                self._db.execute("BEGIN")
                self._db.execute("INSERT INTO meta VALUES ('cache_key', ?)", (manifest.cache_key,))
                self._db.execute("INSERT INTO meta VALUES ('manifest', ?)", (text,))
        elif row[0] != manifest.cache_key:
            self._db.close()
            raise StaleCacheError(f"{path}: built for another cache key")

    def __enter__(self) -> TileWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def done(self) -> set[TileKey]:
        """Tiles already stored (finished in this or an earlier, interrupted run)."""
        return {TileKey(c, r) for c, r in self._db.execute("SELECT col, row FROM tiles")}

    def put(self, tile: TileFeatures) -> None:
        """Store one tile atomically (replacing any earlier row of the same key)."""
        b = tile.bounds
        values = (tile.key.col, tile.key.row, b.west, b.south, b.east, b.north, len(tile),
                  tile.valid_fraction, tile.xy.tobytes(), tile.map_xy.tobytes(),
                  tile.scores.tobytes(), tile.descriptor_blob())
        try:
            with self._db:
                self._db.execute("BEGIN")
                self._db.execute("INSERT OR REPLACE INTO tiles VALUES "
                                 "(?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", values)
        except sqlite3.Error as exc:
            raise CacheError(f"{self.path}: cannot write tile {tile.key}: {exc}") from exc

    def counts(self) -> tuple[int, int, int, int]:
        """(tiles done, tiles with valid pixels, tiles with features, keypoints)."""
        row = self._db.execute(
            "SELECT COUNT(*), COALESCE(SUM(valid_fraction > 0), 0), COALESCE(SUM(n > 0), 0), "
            "COALESCE(SUM(n), 0) FROM tiles").fetchone()
        return int(row[0]), int(row[1]), int(row[2]), int(row[3])

    def finalize(self, wait_s: float = FINALIZE_WAIT_S) -> None:
        """Checkpoint and leave WAL mode: the file becomes one self-contained, immutable file.

        Another open connection to the file blocks this; it is retried for ``wait_s``."""
        deadline = time.monotonic() + wait_s
        while True:
            try:
                self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
                self._db.execute("PRAGMA journal_mode=DELETE")
                return
            except sqlite3.Error as exc:
                if "locked" not in str(exc):
                    raise CacheError(f"{self.path}: cannot finalize: {exc}") from exc
                if time.monotonic() >= deadline:
                    raise CacheError(f"{self.path}: cannot finalize: {exc} (another connection "
                                     "holds the tile file open)") from exc
                time.sleep(0.05)

    def close(self) -> None:
        self._db.close()


def partial_manifests(cache_dir: Path) -> list[tuple[Path, Manifest]]:
    """Draft manifests of the tile databases in a cache directory (finished or not)."""
    out = []
    for path in sorted(cache_dir.glob("tiles-*.sqlite")):
        try:
            uri = f"{path.resolve().as_uri()}?mode=ro"
            with contextlib.closing(sqlite3.connect(uri, uri=True)) as db:
                row = db.execute("SELECT value FROM meta WHERE name='manifest'").fetchone()
            if row:
                out.append((path, manifest_from_dict(json.loads(row[0]))))
        except (sqlite3.Error, json.JSONDecodeError, CacheError) as exc:
            log.warning("%s: unreadable tile database: %s", path, exc)
    return out


# ---------------------------------------------------------------------------------------------
# reading


class TileStore:
    """Read-only access to a finished cache: tiles by key through a byte-bounded LRU, and
    spatial lookup. Safe to share between threads. Use through ``open_store``."""

    def __init__(self, cache_dir: Path, manifest: Manifest,
                 cache_bytes: int = DEFAULT_CACHE_BYTES) -> None:
        self.cache_dir = cache_dir
        self.manifest = manifest
        self.cache_bytes = cache_bytes
        path = cache_dir / manifest.tiles_file
        try:
            self._db = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro&immutable=1", uri=True,
                                       check_same_thread=False)
            self._db.execute("PRAGMA mmap_size=268435456")
            row = self._db.execute("SELECT value FROM meta WHERE name='cache_key'").fetchone()
        except sqlite3.Error as exc:
            raise CacheError(f"{path}: cannot open tile database: {exc}") from exc
        if row is None or row[0] != manifest.cache_key:
            self._db.close()
            raise CacheError(f"{path}: does not belong to {cache_dir / MANIFEST_NAME}")
        self._lock = threading.Lock()
        self._lru: OrderedDict[TileKey, TileFeatures] = OrderedDict()
        self._lru_bytes = 0
        self._spatial: SpatialIndex | None = None

    def __enter__(self) -> TileStore:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        self._db.close()

    @property
    def grid(self) -> TileGrid:
        return self.manifest.grid

    def tile_keys(self) -> list[TileKey]:
        """Tiles that have at least one keypoint."""
        with self._lock:
            rows = self._db.execute("SELECT col, row FROM tiles WHERE n > 0").fetchall()
        return [TileKey(c, r) for c, r in rows]

    def entries(self) -> list[tuple[TileKey, Bounds]]:
        """(key, map bounds) of the tiles that have at least one keypoint."""
        with self._lock:
            return self._entries_unlocked()

    def get(self, key: TileKey) -> TileFeatures | None:
        """A tile's features (None when the tile is not stored or has none)."""
        with self._lock:
            hit = self._lru.get(key)
            if hit is not None:
                self._lru.move_to_end(key)
                return hit
            row = self._db.execute("SELECT * FROM tiles WHERE col=? AND row=? AND n > 0",
                                   (key.col, key.row)).fetchone()
            if row is None:
                return None
            tile = _tile_from_row(row, self.manifest.model.descriptor_dim,
                                  descriptor_dtype(self.manifest.schema_version))
            self._remember(tile)
            return tile

    def _remember(self, tile: TileFeatures) -> None:
        self._lru[tile.key] = tile
        self._lru_bytes += tile.nbytes
        while self._lru_bytes > self.cache_bytes and len(self._lru) > 1:
            _, old = self._lru.popitem(last=False)
            self._lru_bytes -= old.nbytes

    @property
    def cached_bytes(self) -> int:
        return self._lru_bytes

    def spatial_index(self) -> SpatialIndex:
        """R-tree over the tiles with features (built on first use)."""
        with self._lock:
            if self._spatial is None:
                self._spatial = SpatialIndex.build(self.manifest.grid.frame.crs,
                                                   self._entries_unlocked())
            return self._spatial

    def _entries_unlocked(self) -> list[tuple[TileKey, Bounds]]:
        rows = self._db.execute(
            "SELECT col, row, west, south, east, north FROM tiles WHERE n > 0").fetchall()
        return [(TileKey(c, r), Bounds(w, s, e, n)) for c, r, w, s, e, n in rows]

    def tiles_in_circle(self, lat: float, lon: float, radius_m: float) -> list[TileKey]:
        """Tiles with features intersecting a circle, nearest first; none when the circle is
        off the reference's lon/lat footprint (a projection's scale factor far outside its
        zone would otherwise blow the radius up to the whole reference)."""
        b = self.manifest.lonlat_bounds
        off_m = distance_to_lonlat_bounds_m(lat, lon, b.west, b.south, b.east, b.north)
        if off_m > radius_m * 1.01 + FOOTPRINT_SLACK_M:
            return []
        return self.spatial_index().in_circle(lat, lon, radius_m)

    def tiles_in_polygon(self, vertices_lonlat: Sequence[tuple[float, float]]) -> list[TileKey]:
        """Tiles with features intersecting a (lon, lat) polygon."""
        return self.spatial_index().in_polygon(vertices_lonlat)

    def neighbours(self, key: TileKey, ring: int = 1) -> list[TileKey]:
        """Grid neighbours of ``key`` (whether or not they have features)."""
        return self.grid.neighbours(key, ring)


def check_fresh(manifest: Manifest, *, model_sha256: str | None = None,
                preprocessing: Mapping[str, object] | None = None,
                check_reference: bool = True) -> None:
    """Raise ``StaleCacheError`` if the cache no longer matches its model, preprocessing or
    reference file (a missing reference file is not an error: the cache is self-contained)."""
    if manifest.schema_version not in READABLE_SCHEMAS:
        raise StaleCacheError(f"cache schema {manifest.schema_version}, this version reads "
                              f"{', '.join(map(str, READABLE_SCHEMAS))} (writes "
                              f"{SCHEMA_VERSION}): rebuild it with `irfix index`")
    if model_sha256 is not None and model_sha256 != manifest.model.sha256:
        raise StaleCacheError(f"cache built with model {manifest.model.name} "
                              f"{manifest.model.sha256[:12]}, not {model_sha256[:12]}")
    if preprocessing is not None:
        stored = manifest.preprocessing.get("extractor")
        current = json.loads(json.dumps(dict(preprocessing), default=str))
        if not isinstance(stored, Mapping) or dict(stored) != current:
            raise StaleCacheError(f"cache preprocessing {stored} differs from {current}")
    ref = manifest.reference
    if check_reference and ref.size_bytes is not None:
        path = Path(ref.path)
        if not path.exists():
            log.warning("reference %s is not present; using the cache as is", path)
            return
        st = path.stat()
        if ref.sha256 is None and (st.st_size, st.st_mtime_ns) != (ref.size_bytes, ref.mtime_ns):
            raise StaleCacheError(f"reference {path} changed since the cache was built")
        if ref.sha256 is not None and (st.st_size != ref.size_bytes
                                       or reference_identity(path, checksum=True).sha256
                                       != ref.sha256):
            raise StaleCacheError(f"reference {path} content changed since the cache was built")


@contextlib.contextmanager
def open_store(cache_dir: str | Path, *, model_sha256: str | None = None,
               preprocessing: Mapping[str, object] | None = None, check_reference: bool = True,
               cache_bytes: int = DEFAULT_CACHE_BYTES) -> Iterator[TileStore]:
    """Open a finished cache for reading.

    Raises ``IncompleteCacheError`` (no finished index), ``StaleCacheError`` (model,
    preprocessing or reference changed) or ``CacheError``.
    """
    path = Path(cache_dir)
    if not path.is_dir():
        raise CacheError(f"{path}: no such cache directory")
    manifest = read_manifest(path)
    if manifest is None or not manifest.complete:
        raise IncompleteCacheError(f"{path}: no finished index (run `irfix index` first)")
    check_fresh(manifest, model_sha256=model_sha256, preprocessing=preprocessing,
                check_reference=check_reference)
    store = TileStore(path, manifest, cache_bytes)
    try:
        yield store
    finally:
        store.close()


@dataclass(frozen=True)
class CacheInfo:
    """Summary of a cache directory for ``irfix index --info``."""

    cache_dir: str
    manifest: Manifest
    complete: bool
    tiles_total: int
    stats: CacheStats


def describe_cache(cache_dir: str | Path) -> CacheInfo:
    """Summary of the finished index, or of an interrupted build when there is none."""
    path = Path(cache_dir)
    if not path.is_dir():
        raise CacheError(f"{path}: no such cache directory")
    manifest = read_manifest(path)
    if manifest is not None and manifest.complete and manifest.stats is not None:
        stats = dataclasses.replace(manifest.stats, size_bytes=directory_bytes(path))
        return CacheInfo(str(path), manifest, True, len(manifest.grid), stats)
    partial = partial_manifests(path)
    if not partial:
        raise CacheError(f"{path}: not an irfix cache (no manifest.json, no tile database)")
    db_path, draft = max(partial, key=lambda item: item[0].stat().st_mtime_ns)
    uri = f"{db_path.resolve().as_uri()}?mode=ro"
    with contextlib.closing(sqlite3.connect(uri, uri=True)) as db:
        done, with_kp, kp = db.execute(
            "SELECT COUNT(*), COALESCE(SUM(n > 0), 0), COALESCE(SUM(n), 0) FROM tiles").fetchone()
    stats = CacheStats(int(done), int(with_kp), int(kp), directory_bytes(path))
    return CacheInfo(str(path), draft, False, len(draft.grid), stats)
