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

import dataclasses
import logging
import math
import queue
import threading
from collections.abc import Callable
from typing import Any

from numpy.typing import NDArray

from models.odometry import FrameFeatures, OdometryConfig, Stretch
from service.engine import Prior
from service.errors import InvalidImageError, StoreError
from service.odometry import (
    DEFAULT_ODOMETRY,
    FEATURES_KEY,
    SequenceFrame,
    engine_step,
    extrapolated_motion,
    odometry_step,
    predicted_heading,
    predicted_homography,
)
from service.store import PendingFrame, ServiceStore
from service.trajectory import Observation, observations, predict_prior, step_of
from tiles.geodesy import haversine_m

log = logging.getLogger(__name__)

LocalizeFn = Callable[[bytes, str, Prior, dict[str, Any]], dict[str, Any]]
"""(frame bytes, frame name, prior, extra fields for the fix) → fix dictionary."""
DecodeFn = Callable[[bytes, str], NDArray[Any]]
"""(frame bytes, frame name) → pixels (raises ``InvalidImageError``)."""

PRIOR_FIELDS = ("lat", "lon", "prior_sigma_m", "altitude_m", "heading_deg", "hfov_deg",
                "pitch_deg", "roll_deg")
MIN_CARRIED_SIGMA_M = 10.0
MAX_CARRIED_SIGMA_M = 500.0
DEFAULT_TELEMETRY_SIGMA_M = 60.0


def resolve_prior(frame_prior: dict[str, Any] | None, defaults: dict[str, Any],
                  history: list[Observation], t: float, accel_sigma: float, *,
                  heading_hint_deg: float | None = None) -> tuple[Prior | None, str]:
    """The prior of one frame of a job and where its position came from:

    - ``track``: the flight's smoothed track (fixes and odometry so far) predicts the frame
      more tightly than its own telemetry and agrees with it — the search is narrowed;
    - ``telemetry``: the frame's own position;
    - ``motion_model``: no telemetry position; the track carried forward;
    - ``upload_defaults``: the upload's default position.

    (None, reason) when there is no position at all. Without a heading, ``heading_hint_deg``
    (the previous frame's heading turned by the measured frame-to-frame rotation) or else the
    heading of the flight's last fix is tried first.
    """
    merged = {k: v for k, v in defaults.items() if k in PRIOR_FIELDS and v is not None}
    own = {k: v for k, v in (frame_prior or {}).items() if k in PRIOR_FIELDS and v is not None}
    predicted = predict_prior(history, t, accel_sigma)
    source = "telemetry"
    if "lat" in own and "lon" in own:
        if predicted is not None and _narrower(own, predicted):
            own = {**own, **_carried(predicted)}
            source = "track"
    elif predicted is not None:
        own = {**own, **_carried(predicted)}
        source = "motion_model"
    elif "lat" in merged and "lon" in merged:
        source = "upload_defaults"
    else:
        return None, "no prior position: no telemetry, no earlier fix, no flight default"
    merged.update(own)
    hint = None
    if merged.get("heading_deg") is None:
        hint = heading_hint_deg if heading_hint_deg is not None else next(
            (o.heading_deg for o in reversed(history) if o.usable and o.heading_deg is not None),
            None)
    return Prior(lat=float(merged["lat"]), lon=float(merged["lon"]),
                 sigma_m=_opt(merged.get("prior_sigma_m")),
                 altitude_m=_opt(merged.get("altitude_m")),
                 heading_deg=_opt(merged.get("heading_deg")),
                 hfov_deg=_opt(merged.get("hfov_deg")), heading_hint_deg=hint,
                 pitch_deg=_opt(merged.get("pitch_deg")),
                 roll_deg=_opt(merged.get("roll_deg"))), source


def _carried(predicted: tuple[float, float, float]) -> dict[str, float]:
    lat, lon, sigma = predicted
    return {"lat": lat, "lon": lon,
            "prior_sigma_m": min(max(3.0 * sigma, MIN_CARRIED_SIGMA_M), MAX_CARRIED_SIGMA_M)}


def _narrower(own: dict[str, Any], predicted: tuple[float, float, float]) -> bool:
    """The track's prediction is tighter than the telemetry and consistent with it (3σ)."""
    lat, lon, sigma = predicted
    own_sigma = float(own.get("prior_sigma_m") or DEFAULT_TELEMETRY_SIGMA_M)
    carried = max(3.0 * sigma, MIN_CARRIED_SIGMA_M)
    apart = haversine_m(lat, lon, float(own["lat"]), float(own["lon"]))
    return carried < own_sigma and apart <= 3.0 * math.hypot(own_sigma, sigma)


def _opt(v: Any) -> float | None:
    return None if v is None else float(v)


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
        """Localize the job's pending frames in timestamp order, each with the odometry step
        from the frame before it: from both frames' engine keypoints when the engine found
        some on the frame before (the frame's placement then predicted at constant velocity),
        else by SIFT before the frame is localized (the step then predicts it)."""
        job = self.store.job(job_id)
        if job is None or job["state"] in ("done", "failed"):
            return
        flight = job["flight_id"]
        defaults = job["defaults"]
        self.store.set_job_state(job_id, "running")
        previous: SequenceFrame | None = None
        for frame in self.store.pending_frames(job_id):
            if self._stop.is_set():
                log.info("job %s paused at frame %s (shutdown)", job_id, frame.frame_id)
                return
            if job_id in self._lost:
                log.warning("job %s left at frame %s to the replica that holds its lease",
                            job_id, frame.frame_id)
                return
            history = observations(self.store.recent_fixes(flight, frame.t))
            image = self._decode(frame)
            guide = (extrapolated_motion(previous, frame.t) if image is not None
                     and previous is not None and previous.features is not None
                     and previous.features.source != "sift" else None)
            after = guide is not None
            record, features = (None, None) if after else self._step(image, previous)
            guide = guide or record
            hint, predicted = None, None
            if previous is not None and guide is not None and "matrix" in guide:
                hint = predicted_heading(previous, guide)
                predicted = predicted_homography(previous, guide)
            if previous is not None and record is not None and "d_east_m" in record:
                history.append(Observation(frame.frame_id, frame.t, "pending",
                                           odometry=step_of(record)))
            fix = self._one(frame, defaults, history, hint, predicted)
            found = fix.pop(FEATURES_KEY, None)
            if image is not None and found is not None:
                features = FrameFeatures(found, Stretch(0.0, 1.0),
                                         (int(image.shape[0]), int(image.shape[1])),
                                         "engine:" + str(fix.get("diagnostics", {})
                                                         .get("model", "")))
            if after and previous is not None and image is not None:
                record = (engine_step(previous, features, self.odometry or DEFAULT_ODOMETRY)
                          if features is not None else None)
                if record is None:  # no keypoints on this frame: SIFT registers the pair
                    record, sift = self._step(image, dataclasses.replace(previous,
                                                                         features=None))
                    features = features or sift
            if record is not None:
                fix["odometry"] = record
            if image is not None:
                telemetry = fix.get("prior") or {**defaults, **(frame.prior or {})}
                previous = SequenceFrame.of(frame.frame_id, image, fix, telemetry, features,
                                            t=frame.t, previous=previous)
            if not self.store.complete_frame(job_id, flight, frame, fix):
                log.warning("job %s: frame %s was already done; fix discarded", job_id,
                            frame.frame_id)
        self.store.set_job_state(job_id, "done")
        log.info("job %s done (%d frames)", job_id, job["total"])

    def _decode(self, frame: PendingFrame) -> NDArray[Any] | None:
        """The frame's pixels for the odometry; None when it is off or the frame does not
        decode."""
        if self.decode is None or self.odometry is None:
            return None
        try:
            return self.decode(frame.data, frame.frame_id)
        except InvalidImageError:
            return None

    def _step(self, image: NDArray[Any] | None, previous: SequenceFrame | None,
              ) -> tuple[dict[str, Any] | None, FrameFeatures | None]:
        """(the SIFT odometry record of ``image`` from ``previous``, the frame's SIFT
        features); Nones without both."""
        if image is None or previous is None or self.odometry is None:
            return None, None
        return odometry_step(previous, image, self.odometry)

    def _one(self, frame: PendingFrame, defaults: dict[str, Any], history: list[Observation],
             hint: float | None = None,
             predicted: tuple[str, tuple[tuple[float, ...], ...]] | None = None,
             ) -> dict[str, Any]:
        prior, source = resolve_prior(frame.prior, defaults, history, frame.t, self.accel_sigma,
                                      heading_hint_deg=hint)
        if prior is not None and predicted is not None:
            prior = dataclasses.replace(prior, predicted_reference=predicted[0],
                                        predicted_px=predicted[1])
        extra: dict[str, Any] = {"frame_id": frame.frame_id, "t": frame.t,
                                 "prior_source": source}
        own = frame.prior or {}
        if own.get("lat") is not None and own.get("lon") is not None:
            extra["telemetry"] = {"lat": own["lat"], "lon": own["lon"],
                                  "sigma_m": own.get("prior_sigma_m")}
        if prior is None:
            return {**extra, "status": "no_match", "reason": source}
        extra["prior"] = {k: v for k, v in prior.__dict__.items()
                          if v is not None and not (isinstance(v, float) and math.isnan(v))}
        try:
            return self.localize(frame.data, frame.frame_id, prior, extra)
        except InvalidImageError as exc:  # validated at upload; a decoder change could still
            return {**extra, "status": "no_match", "reason": str(exc)}
