"""Composition: settings → engine config, the frame extractor, the open references and the
service database.

The one place where ``Settings`` become the objects the engine runs with; the HTTP service
(``service.api.context``) and the CLI (``irfix localize``) both build from here.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Sequence
from pathlib import Path

from models.rotation import rotation_hypotheses, scale_hypotheses
from service.engine import EngineConfig, PixelSource, Reference
from service.errors import ConfigurationError
from service.settings import Settings
from service.store import ServiceStore, Store
from tiles.errors import TilesError
from tiles.extract import FeatureExtractor, load_extractor
from tiles.grid import Bounds
from tiles.raster import RasterPatch, open_reference
from tiles.store import TileStore, open_store

log = logging.getLogger(__name__)


def engine_config(settings: Settings) -> EngineConfig:
    """The engine's knobs from the settings."""
    return EngineConfig(
        default_prior_sigma_m=settings.default_prior_sigma_m,
        max_search_radius_m=settings.max_search_radius_m,
        max_candidate_tiles=settings.max_candidate_tiles,
        frame_max_keypoints=settings.frame_max_keypoints,
        ransac_threshold_px=settings.ransac_threshold_px,
        ransac_refit_px=settings.ransac_refit_px, min_inliers=settings.min_inliers,
        confident_inliers=settings.confident_inliers,
        rotations_deg=rotation_hypotheses(settings.rotation_step_deg),
        scales_without_altitude=scale_hypotheses(settings.max_unknown_scale),
        refine_passes=settings.refine_passes, dense=settings.dense,
        frame_budget_s=settings.frame_budget_s)


def indexing_extractor(settings: Settings) -> FeatureExtractor:
    """The extractor the reference caches must have been built with (``settings.model``);
    ``ConfigurationError`` naming the model when it cannot be loaded."""
    try:
        return load_extractor(settings.model, settings.threads)
    except ValueError as exc:
        raise ConfigurationError(f"model {settings.model!r}: {exc}") from exc


def query_extractor(settings: Settings, indexed: FeatureExtractor) -> FeatureExtractor:
    """The extractor for frames matched against caches built by ``indexed``: ``indexed``
    itself (frames and tiles are extracted alike)."""
    return indexed


def open_references(stack: contextlib.ExitStack, caches: Sequence[Path],
                    indexed: FeatureExtractor) -> list[Reference]:
    """Open every cache (checked against the extractor that built it) on ``stack``, with its
    R-tree built now, not on the first request; names are made unique."""
    references: list[Reference] = []
    names: set[str] = set()
    for given in caches:
        cache = given.expanduser().resolve()  # tiles' SQLite URIs need absolute paths
        try:
            store = stack.enter_context(open_store(
                cache, model_sha256=indexed.sha256, preprocessing=indexed.preprocessing))
        except TilesError as exc:
            raise ConfigurationError(f"reference cache {cache}: {exc}") from exc
        name = cache.name or str(cache)
        while name in names:
            name += "+"
        names.add(name)
        store.spatial_index()
        references.append(Reference(name, store, reference_pixels(stack, store)))
    return references


def reference_pixels(stack: contextlib.ExitStack, store: TileStore) -> PixelSource | None:
    """A thread-safe reader of the cache's GeoTIFF on its working grid (for the dense stage),
    or ``None`` with a warning when the file is gone or changed since it was indexed."""
    ident = store.manifest.reference
    try:
        reader = stack.enter_context(open_reference(ident.path, frame=store.grid.frame))
    except TilesError as exc:
        log.warning("reference %s: dense stage off: %s", ident.path, exc)
        return None
    if (reader.info.identity.size_bytes, reader.info.identity.mtime_ns) != \
            (ident.size_bytes, ident.mtime_ns) and not ident.sha256:
        log.warning("reference %s changed since it was indexed: dense stage off", ident.path)
        return None
    lock = threading.Lock()

    def read(bounds: Bounds) -> RasterPatch:
        with lock:
            return reader.read_bounds(bounds)
    return read


def service_store(settings: Settings) -> ServiceStore:
    """The service database the settings name: PostgreSQL at ``database_url`` (shared by
    replicas, job leases of ``job_lease_s``), else the SQLite file ``db`` (one process)."""
    if settings.database_url is not None:
        from service.pgstore import PgStore

        return PgStore(settings.database_url.get_secret_value(), lease_s=settings.job_lease_s)
    return Store(settings.db)
