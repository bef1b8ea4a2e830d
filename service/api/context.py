"""What a running service holds: settings, the extractor, the open reference caches, the
database and the job runner; and the one function that turns uploaded bytes into a fix."""

from __future__ import annotations

import contextlib
import contextvars
import logging
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from numpy.typing import NDArray

from service.compose import (
    engine_config,
    indexing_extractor,
    open_references,
    query_extractor,
    service_store,
)
from service.engine import EngineConfig, Prior, Reference, covering, fix_to_dict, localize
from service.errors import BusyError, NotReadyError
from service.imageio import decode_image
from service.jobs import JobRunner
from service.odometry import DEFAULT_ODOMETRY, FEATURES_KEY
from service.sequence import LiveFlights
from service.settings import Settings
from service.store import PendingFrame, ServiceStore
from service.stream.publisher import Stream
from service.trajectory import iso, observations
from tiles.extract import FeatureExtractor

log = logging.getLogger(__name__)

SLOT_WAIT_BUDGETS = 2.0
"""An HTTP request waits at most this many frame budgets for an inference slot per round of
frames ahead of it (the admission queue bounds how many): each frame in flight ends within its
budget plus one hypothesis (docs/SERVICE.md, "Time budget")."""
_WAIT_ON: contextvars.ContextVar[bool] = contextvars.ContextVar("irfix_wait_on", default=False)
"""Set by ``localize_queued``: this call (a job frame) waits for a slot without a bound."""
_IN_SEQUENCE: contextvars.ContextVar[bool] = contextvars.ContextVar("irfix_in_sequence",
                                                                   default=False)
"""Set for a frame of a flight sequence (a job's or a live flight's): its fix carries the
frame's keypoints for the odometry (``FEATURES_KEY``), which the sequence takes out."""


@contextlib.contextmanager
def _set(flag: contextvars.ContextVar[bool]) -> Iterator[None]:
    """``flag`` is True within the block (for this thread or task)."""
    token = flag.set(True)
    try:
        yield
    finally:
        flag.reset(token)


@dataclass
class ServiceContext:
    """State of one app instance (created by the lifespan, closed at shutdown)."""

    settings: Settings
    extractor: FeatureExtractor | None = None
    references: list[Reference] = field(default_factory=list)
    store: ServiceStore | None = None
    runner: JobRunner | None = None
    stream: Stream | None = None  # NMEA / MAVLink out (docs/AUTOPILOT.md), when configured
    config: EngineConfig = field(default_factory=EngineConfig)
    started: float = field(default_factory=time.time)
    _stack: contextlib.ExitStack = field(default_factory=contextlib.ExitStack)
    _slots: threading.Semaphore = field(default_factory=lambda: threading.Semaphore(1))
    _waiting: int = 0
    _waiting_lock: threading.Lock = field(default_factory=threading.Lock)
    live: LiveFlights | None = None  # the sequences of flights sent frame by frame

    def open(self, extractor: FeatureExtractor | None = None, *, start_jobs: bool = True) -> None:
        """Load the model, open every cache (checked against the model) and the database,
        start the job runner (resuming unfinished jobs) unless ``start_jobs`` is False (a
        start-up check must not process frames)."""
        s = self.settings
        self.config = engine_config(s)
        self._slots = threading.Semaphore(s.concurrency)
        indexed = extractor or indexing_extractor(s)
        self.extractor = query_extractor(s, indexed)
        self.references = open_references(self._stack, s.caches, indexed)
        self.store = self._stack.enter_context(service_store(s))
        self.live = LiveFlights(self.decode, DEFAULT_ODOMETRY, s.accel_sigma_mps2)
        if not start_jobs:
            return
        stream = Stream(s, self.store) if Stream.wanted(s) else None  # its port, before jobs
        self.runner = JobRunner(self.store, self.localize_queued, accel_sigma=s.accel_sigma_mps2,
                                decode=self.decode, poll_s=s.job_poll_s)
        resumed = self.runner.start()
        self._stack.callback(self.runner.stop)
        if stream is not None:
            self.stream = stream
            stream.start()
            self._stack.callback(stream.stop)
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

    def require_ready(self) -> tuple[FeatureExtractor, ServiceStore]:
        ok, why = self.ready
        if not ok or self.extractor is None or self.store is None:
            raise NotReadyError(why)
        return self.extractor, self.store

    def covered(self, prior: Prior, frame_size: tuple[int, int] = (640, 512)) -> bool:
        return bool(covering(self.references, prior, frame_size, self.config))

    @property
    def slot_wait_s(self) -> float:
        """The longest an HTTP request waits for an inference slot when no other request is
        waiting; each round of ``concurrency`` requests waiting ahead adds as much again."""
        return SLOT_WAIT_BUDGETS * self.config.frame_budget_s

    def decode(self, data: bytes, name: str) -> NDArray[Any]:
        """A frame's pixels, as ``localize_bytes`` decodes them (for the flight odometry)."""
        return decode_image(data, name, max_pixels=self.settings.max_frame_pixels)[0]

    def localize_bytes(self, data: bytes, name: str, prior: Prior,
                       extra: dict[str, Any]) -> dict[str, Any]:
        """Decode and localize one frame of an HTTP request; the fix as a JSON-ready dict
        merged with ``extra``. ``BusyError`` (503) when no slot comes free in ``slot_wait_s``."""
        return self._localize(data, name, prior, extra, self.slot_wait_s)

    def localize_queued(self, data: bytes, name: str, prior: Prior,
                        extra: dict[str, Any]) -> dict[str, Any]:
        """``localize_bytes`` for the background job runner, waiting for a slot as long as it
        takes (a queued flight has no client waiting on the socket). It goes through
        ``self.localize_bytes``, so an instance override (the metrics) sees job frames too."""
        with _set(_WAIT_ON):
            return self.localize_sequenced(data, name, prior, extra)

    def localize_sequenced(self, data: bytes, name: str, prior: Prior,
                           extra: dict[str, Any]) -> dict[str, Any]:
        """``localize_bytes`` for a frame of a flight sequence (``service.sequence``): the
        fix also carries the frame's keypoints under ``FEATURES_KEY``."""
        with _set(_IN_SEQUENCE):
            return self.localize_bytes(data, name, prior, extra)

    def localize_in_flight(self, flight: str, frame: PendingFrame, name: str,
                           extra: dict[str, Any], owner: str | None = None,
                           defaults: dict[str, Any] | None = None) -> dict[str, Any]:
        """One frame sent on its own as the next of its live flight's sequence (``flight``:
        the stored flight id; ``frame.prior``: the request's prior fields; ``defaults``: the
        request's flight-wide fields, ``heading_offset_deg``), its fix stored while the flight
        is held so that the next frame's track includes it."""
        _, store = self.require_ready()
        if self.live is None:
            raise NotReadyError("the service context is not open")
        with self.live.hold(flight, self.slot_wait_s) as sequence:
            history = observations(store.recent_fixes(flight, frame.t))
            out = sequence.localize(self.localize_sequenced, frame, defaults or {}, history,
                                    name=name, extra=extra)
            store.put_fix(flight, frame.frame_id, frame.t, out, owner=owner)
            upgraded = sequence.take_upgraded()
            if upgraded:
                store.update_fixes(flight, upgraded)
        return out

    def _localize(self, data: bytes, name: str, prior: Prior, extra: dict[str, Any],
                  wait_s: float | None) -> dict[str, Any]:
        if _WAIT_ON.get():
            wait_s = None
        extractor, _ = self.require_ready()
        t0 = time.perf_counter()
        image, how = decode_image(data, name, max_pixels=self.settings.max_frame_pixels)
        decode_ms = round((time.perf_counter() - t0) * 1000, 2)
        if wait_s is not None:  # one bound per round of frames ahead of this one
            with self._waiting_lock:
                ahead = self._waiting
                self._waiting += 1
            wait_s *= 1 + ahead // max(self.settings.concurrency, 1)
        try:
            got = self._slots.acquire(timeout=wait_s)
        finally:
            if wait_s is not None:
                with self._waiting_lock:
                    self._waiting -= 1
        if not got:
            retry = max(math.ceil(self.config.frame_budget_s), 1)
            raise BusyError(f"no inference slot came free within {wait_s:g} s (concurrency "
                            f"{self.settings.concurrency}, a frame's time budget "
                            f"{self.config.frame_budget_s:g} s); retry in {retry} s", retry)
        try:
            fix = localize(image, prior, self.references, extractor, self.config,
                           timings_ms={"decode": decode_ms})
        finally:
            self._slots.release()
        out = fix_to_dict(fix)
        out["diagnostics"] = {**out["diagnostics"], "decoder": how,
                              "frame_dtype": str(image.dtype),
                              "model": extractor.name}
        out.update(extra)
        if "t" in out:
            out["time"] = iso(float(out["t"]))
        if _IN_SEQUENCE.get() and fix.frame_features is not None:  # for the flight's odometry
            out[FEATURES_KEY] = fix.frame_features
        return out
