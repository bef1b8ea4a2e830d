"""What a running service holds: settings, the extractor, the open reference caches, the
database and the job runner; and the one function that turns uploaded bytes into a fix."""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from models.rotation import rotation_hypotheses, scale_hypotheses
from service.engine import EngineConfig, Prior, Reference, covering, fix_to_dict, localize
from service.errors import ConfigurationError, NotReadyError
from service.imageio import decode_image
from service.jobs import JobRunner
from service.settings import Settings
from service.store import Store
from service.trajectory import iso
from tiles.errors import TilesError
from tiles.extract import FeatureExtractor, frame_extractor, load_extractor
from tiles.store import open_store

log = logging.getLogger(__name__)


def engine_config(settings: Settings) -> EngineConfig:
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
        refine_passes=settings.refine_passes, subpixel=settings.subpixel)


@dataclass
class ServiceContext:
    """State of one app instance (created by the lifespan, closed at shutdown)."""

    settings: Settings
    extractor: FeatureExtractor | None = None
    references: list[Reference] = field(default_factory=list)
    store: Store | None = None
    runner: JobRunner | None = None
    config: EngineConfig = field(default_factory=EngineConfig)
    started: float = field(default_factory=time.time)
    _stack: contextlib.ExitStack = field(default_factory=contextlib.ExitStack)
    _slots: threading.Semaphore = field(default_factory=lambda: threading.Semaphore(1))

    def open(self, extractor: FeatureExtractor | None = None, *, start_jobs: bool = True) -> None:
        """Load the model, open every cache (checked against the model) and the database,
        start the job runner (resuming unfinished jobs) unless ``start_jobs`` is False (a
        start-up check must not process frames)."""
        s = self.settings
        self.config = engine_config(s)
        self._slots = threading.Semaphore(s.concurrency)
        try:
            indexed = extractor or load_extractor(s.model, s.threads, s.scales, s.heatmap_tta,
                                                  s.descriptor_scale_factors)
            self.extractor = indexed if s.frame_descriptor_scales is None else \
                frame_extractor(indexed, s.frame_descriptor_scale_factors)
        except ValueError as exc:
            raise ConfigurationError(f"model {s.model!r}: {exc}") from exc
        names: set[str] = set()
        for given in s.caches:
            cache = given.expanduser().resolve()  # tiles' SQLite URIs need absolute paths
            try:
                store = self._stack.enter_context(open_store(
                    cache, model_sha256=indexed.sha256, preprocessing=indexed.preprocessing))
            except TilesError as exc:
                raise ConfigurationError(f"reference cache {cache}: {exc}") from exc
            name = cache.name or str(cache)
            while name in names:
                name += "+"
            names.add(name)
            store.spatial_index()  # build the R-tree now, not on the first request
            self.references.append(Reference(name, store))
        self.store = self._stack.enter_context(Store(s.db))
        if not start_jobs:
            return
        self.runner = JobRunner(self.store, self.localize_bytes, accel_sigma=s.accel_sigma_mps2)
        resumed = self.runner.start()
        self._stack.callback(self.runner.stop)
        log.info("ready: model %s, %d reference(s), %d job(s) resumed",
                 self.extractor.name, len(self.references), len(resumed))

    def close(self) -> None:
        self._stack.close()

    @property
    def ready(self) -> tuple[bool, str]:
        if self.extractor is None:
            return False, "model not loaded"
        if not self.references:
            return False, "no reference cache loaded (give --cache DIR)"
        if self.store is None or self.runner is None or not self.runner.alive:
            return False, "job runner not running"
        return True, ""

    def require_ready(self) -> tuple[FeatureExtractor, Store]:
        ok, why = self.ready
        if not ok or self.extractor is None or self.store is None:
            raise NotReadyError(why)
        return self.extractor, self.store

    def covered(self, prior: Prior, frame_size: tuple[int, int] = (640, 512)) -> bool:
        return bool(covering(self.references, prior, frame_size, self.config))

    def localize_bytes(self, data: bytes, name: str, prior: Prior,
                       extra: dict[str, Any]) -> dict[str, Any]:
        """Decode and localize one frame; the fix as a JSON-ready dict merged with ``extra``."""
        extractor, _ = self.require_ready()
        t0 = time.perf_counter()
        image, how = decode_image(data, name, max_pixels=self.settings.max_frame_pixels)
        decode_ms = round((time.perf_counter() - t0) * 1000, 2)
        with self._slots:
            fix = localize(image, prior, self.references, extractor, self.config,
                           timings_ms={"decode": decode_ms})
        out = fix_to_dict(fix)
        out["diagnostics"] = {**out["diagnostics"], "decoder": how,
                              "frame_dtype": str(image.dtype),
                              "model": extractor.name}
        out.update(extra)
        if "t" in out:
            out["time"] = iso(float(out["t"]))
        return out
