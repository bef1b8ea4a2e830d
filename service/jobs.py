"""Background localization of uploaded flights.

A job is a flight's batch of frames stored in the service database. One worker thread runs
jobs one after another; within a job, frames run in timestamp order. A frame without a prior
position gets the flight's last good fix carried forward by the constant-velocity motion model
(``trajectory.predict_prior``). Progress is the job's ``done / total`` in the database, so a
restarted server resumes exactly where it stopped.

Crash safety: each frame's fix is committed with the frame's claim (``Store.complete_frame``),
so a frame is either done (never redone) or pending (redone after a restart). ``stop`` lets
the frame in flight commit, then leaves the job ``running`` for the next start to resume; an
error while stopping does not fail the job.

Replicas (a ``shared`` store, PostgreSQL): the runner works on a job only under its lease.
A heartbeat thread renews the lease of the job in hand every third of the lease; when the
worker is idle it polls (``poll_s``) for a job no live replica holds, so a job whose replica
was killed is taken over once its lease expires and resumed from its pending frames. A lease
lost to another replica stops this one at the next frame; the frame claim keeps every fix
exactly once either way. A graceful stop releases the lease for another replica to take.
"""

from __future__ import annotations

import logging
import queue
import threading

from models.odometry import OdometryConfig
from service.errors import StoreError
from service.odometry import DEFAULT_ODOMETRY
from service.sequence import PRIOR_FIELDS, DecodeFn, FlightSequence, LocalizeFn, resolve_prior
from service.store import ServiceStore
from service.trajectory import observations

__all__ = ["PRIOR_FIELDS", "DecodeFn", "JobRunner", "LocalizeFn", "observations",
           "resolve_prior"]

log = logging.getLogger(__name__)


class JobRunner:
    """One worker thread that drains a queue of job ids (resumes unfinished ones at start);
    on a shared store it also takes over jobs whose replica's lease expired."""

    def __init__(self, store: ServiceStore, localize: LocalizeFn, *, accel_sigma: float = 1.5,
                 decode: DecodeFn | None = None,
                 odometry: OdometryConfig | None = DEFAULT_ODOMETRY,
                 poll_s: float = 0.5, heartbeat_s: float | None = None) -> None:
        """``decode`` and ``odometry`` (both set): consecutive frames of a job are registered
        to each other and the step is stored with the later frame's fix. ``poll_s``: how often
        an idle worker of a shared store looks for a job to take over; ``heartbeat_s``: how
        often it renews the lease of its job (default a third of the store's lease)."""
        self.store = store
        self.localize = localize
        self.accel_sigma = accel_sigma
        self.decode = decode
        self.odometry = odometry
        self.poll_s = poll_s
        self.heartbeat_s = heartbeat_s or store.lease_s / 3
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._heart: threading.Thread | None = None
        self._lost: set[str] = set()
        self.current: str | None = None

    def start(self) -> list[str]:
        """Start the worker; returns the unfinished jobs it resumes (on a shared store none:
        the worker claims them as their leases allow)."""
        resumed = [] if self.store.shared else self.store.unfinished_jobs()
        for job_id in resumed:
            log.info("resuming job %s", job_id)
            self._queue.put(job_id)
        self._thread = threading.Thread(target=self._loop, name="irfix-jobs", daemon=True)
        self._thread.start()
        if self.store.shared:
            self._heart = threading.Thread(target=self._heartbeat, name="irfix-job-lease",
                                           daemon=True)
            self._heart.start()
        return resumed

    def submit(self, job_id: str) -> None:
        self._queue.put(job_id)

    def stop(self, timeout: float = 30.0) -> None:
        """Finish the current frame, then stop (unfinished jobs resume at the next start)."""
        self._stop.set()
        self._queue.put(None)
        if self._thread is not None:
            self._thread.join(timeout)
        if self._heart is not None:
            self._heart.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _next(self) -> str | None:
        """The next job to run, its lease held; None to stop."""
        while not self._stop.is_set():
            try:
                job_id = self._queue.get(timeout=self.poll_s if self.store.shared else None)
            except queue.Empty:
                try:
                    job_id = self.store.claim_next_job()
                except StoreError as exc:
                    log.warning("looking for a job to take over: %s", exc)
                    continue
                if job_id is not None:
                    return job_id
                continue
            if job_id is None:
                return None
            if self._claim(job_id):
                return job_id
        return None

    def _claim(self, job_id: str) -> bool:
        try:
            if self.store.claim_job(job_id):
                return True
        except StoreError as exc:
            log.warning("job %s: cannot take its lease: %s", job_id, exc)
            return False
        log.info("job %s: held by another replica or finished; not run here", job_id)
        return False

    def _loop(self) -> None:
        while not self._stop.is_set():
            job_id = self._next()
            if job_id is None:
                break
            self._lost.discard(job_id)
            self.current = job_id
            try:
                self.run_job(job_id)
            except Exception as exc:  # a bug or a storage failure: the job fails, not the thread
                self._failed(job_id, exc)
            finally:
                self.current = None
                self._release(job_id)

    def _release(self, job_id: str) -> None:
        self._lost.discard(job_id)
        try:
            self.store.release_job(job_id)
        except StoreError as exc:  # it expires by itself
            log.warning("job %s: cannot release its lease: %s", job_id, exc)

    def _heartbeat(self) -> None:
        """Renew the lease of the job in hand; note a lease another replica took."""
        while not self._stop.wait(self.heartbeat_s):
            job_id = self.current
            if job_id is None or job_id in self._lost:
                continue
            try:
                if not self.store.renew_job(job_id):
                    log.warning("job %s: lease lost to another replica", job_id)
                    self._lost.add(job_id)
            except StoreError as exc:  # retried at the next beat, before the lease ends
                log.warning("job %s: lease not renewed: %s", job_id, exc)

    def _failed(self, job_id: str, exc: Exception) -> None:
        if self._stop.is_set():  # e.g. the database closed under us: resume at the next start
            log.warning("job %s interrupted by shutdown: %s", job_id, exc)
            return
        log.exception("job %s failed", job_id)
        try:
            self.store.set_job_state(job_id, "failed", f"{type(exc).__name__}: {exc}")
        except StoreError:
            log.exception("job %s: cannot record the failure", job_id)

    def run_job(self, job_id: str) -> None:
        """Localize the job's pending frames in timestamp order as one ``FlightSequence``."""
        job = self.store.job(job_id)
        if job is None or job["state"] in ("done", "failed"):
            return
        flight = job["flight_id"]
        defaults = job["defaults"]
        self.store.set_job_state(job_id, "running")
        sequence = FlightSequence(self.decode, self.odometry, self.accel_sigma)
        for frame in self.store.pending_frames(job_id):
            if self._stop.is_set():
                log.info("job %s paused at frame %s (shutdown)", job_id, frame.frame_id)
                return
            if job_id in self._lost:
                log.warning("job %s left at frame %s to the replica that holds its lease",
                            job_id, frame.frame_id)
                return
            history = observations(self.store.recent_fixes(flight, frame.t))
            fix = sequence.localize(self.localize, frame, defaults, history)
            if not self.store.complete_frame(job_id, flight, frame, fix):
                log.warning("job %s: frame %s was already done; fix discarded", job_id,
                            frame.frame_id)
            upgraded = sequence.take_upgraded()
            if upgraded:
                self.store.update_fixes(flight, upgraded)
        self.store.set_job_state(job_id, "done")
        log.info("job %s done (%d frames)", job_id, job["total"])
