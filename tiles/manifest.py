"""Cache manifest: the identity of an index, its key, and atomic JSON persistence.

The cache key is the sha256 of everything that changes stored features: the reference's
identity and CRS, the working frame, tiling, model sha256, preprocessing settings and the
schema version. A cache whose key differs from the requested one is stale.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tiles.errors import CacheError
from tiles.grid import Bounds, TileGrid, WorkingFrame
from tiles.raster import ReferenceIdentity

SCHEMA_VERSION = 2
"""Cache layout written by this version: 2 stores descriptors as int8, each scaled by its
largest component (128 bytes for 128-d); 1 stored them as float16. Both are read."""
READABLE_SCHEMAS = (1, 2)
MANIFEST_NAME = "manifest.json"


@dataclass(frozen=True)
class ModelInfo:
    """Identity of the feature model the cache was built with."""

    name: str
    sha256: str
    descriptor_dim: int


@dataclass(frozen=True)
class CacheStats:
    """Counts of a finished (or partial) index."""

    tiles_done: int
    tiles_with_features: int
    keypoints: int
    size_bytes: int


@dataclass(frozen=True)
class Manifest:
    """Everything needed to reuse — or reject — a cache."""

    schema_version: int
    cache_key: str
    reference: ReferenceIdentity
    reference_crs: str
    lonlat_bounds: Bounds
    grid: TileGrid
    model: ModelInfo
    preprocessing: Mapping[str, object]
    tiles_file: str
    created_utc: str
    complete: bool = False
    stats: CacheStats | None = None


def cache_key(reference: ReferenceIdentity, reference_crs: str, grid: TileGrid,
              model: ModelInfo, preprocessing: Mapping[str, object]) -> str:
    """sha256 of everything that changes the stored features."""
    payload = {
        "schema_version": SCHEMA_VERSION, "reference": reference.key_fields(),
        "reference_crs": reference_crs, "frame": dataclasses.asdict(grid.frame),
        "tile_px": grid.tile_px, "overlap_px": grid.overlap_px,
        "model": dataclasses.asdict(model), "preprocessing": dict(preprocessing),
    }
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def tiles_file_name(key: str) -> str:
    return f"tiles-{key[:16]}.sqlite"


def manifest_to_dict(m: Manifest) -> dict[str, Any]:
    out = dataclasses.asdict(m)
    out["preprocessing"] = json.loads(json.dumps(dict(m.preprocessing), default=str))
    out["lonlat_bounds"] = dict(m.lonlat_bounds._asdict())
    return out


def manifest_from_dict(d: Mapping[str, Any]) -> Manifest:
    """Inverse of ``manifest_to_dict``; raises ``CacheError`` on a malformed manifest."""
    try:
        grid = d["grid"]
        stats = d.get("stats")
        return Manifest(
            schema_version=int(d["schema_version"]), cache_key=str(d["cache_key"]),
            reference=ReferenceIdentity(**d["reference"]), reference_crs=str(d["reference_crs"]),
            lonlat_bounds=Bounds(**d["lonlat_bounds"]),
            grid=TileGrid(WorkingFrame(**grid["frame"]), int(grid["tile_px"]),
                          int(grid["overlap_px"])),
            model=ModelInfo(**d["model"]), preprocessing=dict(d["preprocessing"]),
            tiles_file=str(d["tiles_file"]), created_utc=str(d["created_utc"]),
            complete=bool(d.get("complete", False)),
            stats=CacheStats(**stats) if stats else None)
    except (KeyError, TypeError, ValueError) as exc:
        raise CacheError(f"malformed manifest: {exc!r}") from exc


def write_json_atomic(path: Path, obj: object) -> None:
    """Write JSON through a temp file in the same directory, fsync, then ``os.replace``."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(obj, fh, indent=2, sort_keys=True)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def read_manifest(cache_dir: Path) -> Manifest | None:
    """The finished index's manifest, None when there is none; ``CacheError`` if unreadable."""
    path = cache_dir / MANIFEST_NAME
    if not path.exists():
        return None
    try:
        return manifest_from_dict(json.loads(path.read_text(encoding="utf-8")))
    except (OSError, json.JSONDecodeError) as exc:
        raise CacheError(f"{path}: unreadable manifest: {exc}") from exc
