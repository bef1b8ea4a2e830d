"""A flight as a sequence of frames: each frame's prior from the flight's track, its odometry
step from the frame before it, and the track's prediction of where it lies on the reference.

``FlightSequence`` keeps the latest frame of one flight; ``localize`` runs the next frame. The
job runner uses one per batch job; ``POST /localize`` with a ``flight_id`` one per live flight
(``LiveFlights``), so frames sent one by one are tracked as a batch is.

A pair of consecutive frames is registered from the keypoints the engine found on both
(``service.odometry.engine_step``: the new frame is localized first, its placement predicted at
constant velocity from the previous step) or, when the engine found none on the frame before or
there is no step to extrapolate, by SIFT before the new frame is localized
(``service.odometry.odometry_step``: that step then predicts the new frame).

A frame without heading, altitude or field of view takes them from the frame before it: the
heading turned by the (measured or extrapolated) rotation, the altitude scaled by the scale
change, the camera's field of view; so it is searched as a frame with telemetry is.

A dense placement (``low_confidence`` on its own) becomes ``ok`` when the flight confirms it:
the frames before it placed in a row, each by a search around its own telemetry, moved as
the odometry says (``service.confirmation``; its ``diagnostics.confirmation``).
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from numpy.typing import NDArray

from models.odometry import FrameFeatures, OdometryConfig, Stretch
from service.calibration import flight_offset
from service.confirmation import (
    DEFAULT_CONFIRMATION,
    ConfirmConfig,
    Placement,
    confirm,
    placement_of,
)
from service.engine import Prior
from service.errors import BusyError, InvalidImageError
from service.odometry import (
    DEFAULT_ODOMETRY,
    FEATURES_KEY,
    SequenceFrame,
    carried_camera,
    engine_step,
    extrapolated_motion,
    odometry_step,
    predicted_heading,
    predicted_homography,
)
from service.store import PendingFrame
from service.trajectory import Observation, predict_prior, step_of
from tiles.geodesy import haversine_m

LocalizeFn = Callable[[bytes, str, Prior, dict[str, Any]], dict[str, Any]]
"""(frame bytes, frame name, prior, extra fields for the fix) → fix dictionary."""
DecodeFn = Callable[[bytes, str], NDArray[Any]]
"""(frame bytes, frame name) → pixels (raises ``InvalidImageError``)."""

PRIOR_FIELDS = ("lat", "lon", "prior_sigma_m", "altitude_m", "heading_deg", "hfov_deg",
                "pitch_deg", "roll_deg")
CALIBRATION_MEMORY = 256  # frames whose steps the flight's heading offset is measured on
MIN_CARRIED_SIGMA_M = 10.0
MAX_CARRIED_SIGMA_M = 500.0
DEFAULT_TELEMETRY_SIGMA_M = 60.0


def resolve_prior(frame_prior: dict[str, Any] | None, defaults: dict[str, Any],
                  history: list[Observation], t: float, accel_sigma: float, *,
                  carried: dict[str, float] | None = None) -> tuple[Prior | None, str]:
    """The prior of one frame of a job and where its position came from:

    - ``track``: the flight's smoothed track (fixes and odometry so far) predicts the frame
      more tightly than its own telemetry and agrees with it — the keypoint search is
      narrowed (the dense stage searches around the frame's own position,
      ``Prior.own_position``, where the flight could confirm its placement);
    - ``telemetry``: the frame's own position;
    - ``motion_model``: no telemetry position; the track carried forward;
    - ``upload_defaults``: the upload's default position.

    (None, reason) when there is no position at all. ``carried``: heading, altitude and field
    of view the flight's previous frame gives this one (``FlightSequence``), used where
    neither the frame nor the upload gives them. The upload's ``heading_offset_deg`` is added
    to a telemetry heading (not to a carried one, which already has it). Still without a
    heading, the heading of the flight's last fix is tried first (``Prior.heading_hint_deg``).
    """
    merged = {k: v for k, v in defaults.items() if k in PRIOR_FIELDS and v is not None}
    own = {k: v for k, v in (frame_prior or {}).items() if k in PRIOR_FIELDS and v is not None}
    predicted = predict_prior(history, t, accel_sigma)
    source = "telemetry"
    own_position = None
    if "lat" in own and "lon" in own:
        if predicted is not None and _narrower(own, predicted):
            own_position = (float(own["lat"]), float(own["lon"]),
                            float(own.get("prior_sigma_m") or DEFAULT_TELEMETRY_SIGMA_M))
            own = {**own, **_carried(predicted)}
            source = "track"
    elif predicted is not None:
        own = {**own, **_carried(predicted)}
        source = "motion_model"
    elif "lat" in merged and "lon" in merged:
        source = "upload_defaults"
    else:
        return None, "no prior position: no telemetry, no earlier fix, no flight default"
    merged = with_heading_offset({**merged, **own}, defaults)
    for k, v in (carried or {}).items():
        if merged.get(k) is None:
            merged[k] = v
    hint = None
    if merged.get("heading_deg") is None:
        hint = next(
            (o.heading_deg for o in reversed(history) if o.usable and o.heading_deg is not None),
            None)
    return Prior(lat=float(merged["lat"]), lon=float(merged["lon"]),
                 sigma_m=_opt(merged.get("prior_sigma_m")),
                 altitude_m=_opt(merged.get("altitude_m")),
                 heading_deg=_opt(merged.get("heading_deg")),
                 hfov_deg=_opt(merged.get("hfov_deg")), heading_hint_deg=hint,
                 pitch_deg=_opt(merged.get("pitch_deg")),
                 roll_deg=_opt(merged.get("roll_deg")), own_position=own_position), source


def with_heading_offset(fields: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    """``fields`` with the upload's ``heading_offset_deg`` (the camera's boresight,
    ``service.calibration``) added to their telemetry ``heading_deg``."""
    offset = defaults.get("heading_offset_deg")
    if offset is None or fields.get("heading_deg") is None:
        return fields
    return {**fields, "heading_deg": (float(fields["heading_deg"]) + float(offset)) % 360.0}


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


class FlightSequence:
    """The latest frame of one flight, and the next frame's localization as part of it.

    Not thread-safe: one flight's frames run one after another (``LiveFlights.hold``)."""

    def __init__(self, decode: DecodeFn | None, odometry: OdometryConfig | None,
                 accel_sigma: float, confirmation: ConfirmConfig = DEFAULT_CONFIRMATION) -> None:
        """``decode`` and ``odometry`` (both set): consecutive frames are registered to each
        other; otherwise every frame only gets its prior from the track. ``confirmation``:
        when the flight makes a dense placement ``ok``."""
        self.decode = decode
        self.odometry = odometry
        self.accel_sigma = accel_sigma
        self.previous: SequenceFrame | None = None
        self.confirmation = confirmation
        self.chain: list[Placement] = []  # the latest placements in a row (confirmation)
        self.chain_fixes: list[dict[str, Any]] = []  # their fixes
        self.upgraded: list[dict[str, Any]] = []  # earlier fixes a confirmation made ok
        self.calibration: list[dict[str, Any]] = []  # what shows the heading offset
        self.offset_deg = 0.0  # the heading offset the latest frame's telemetry got

    def localize(self, localize: LocalizeFn, frame: PendingFrame, defaults: dict[str, Any],
                 history: list[Observation], name: str | None = None,
                 extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """The fix of ``frame`` (with its ``odometry`` record from the frame before it, when
        the pair registers). ``history``: the flight's stored fixes before it
        (``trajectory.observations``); ``name``: the file name its bytes decode by (default
        its frame id). A frame not later than the latest one is localized on its own prior
        and leaves the sequence as it was.

        Without the upload's ``heading_offset_deg``, the offset the flight's GNSS stretch
        shows so far (``service.calibration.flight_offset``) is added to the telemetry
        heading, so odometry after a loss of GNSS does not drift by it; the fix's
        ``heading_offset`` says which offset its heading got."""
        previous = self.previous
        if previous is not None and previous.t is not None and frame.t <= previous.t:
            fix = self._localize(localize, frame, defaults, history, name, extra)
            fix.pop(FEATURES_KEY, None)
            return fix
        defaults, offset = self._offset(defaults)
        image = self._decode(frame, name)
        guide = self._extrapolated(previous, image, frame.t)  # then registered after
        record, features = (None, None) if guide else self._sift(image, previous)
        if previous is not None and record is not None and "d_east_m" in record:
            history = [*history, Observation(frame.frame_id, frame.t, "pending",
                                             odometry=step_of(record))]
        predicted = _prediction(previous, guide or record)
        carried = _carried_telemetry(previous, guide, record, image)
        fix = self._localize(localize, frame, defaults, history, name, extra, predicted,
                             carried)
        features = _engine_features(fix, image) or features
        if guide is not None and previous is not None and image is not None:
            record, features = self._after(previous, image, features)
        if record is not None:
            if record.get("heading_source") == "telemetry" and self.offset_deg:
                record["heading_offset_deg"] = self.offset_deg  # the previous frame's
            fix["odometry"] = record
        if offset is not None:
            fix["heading_offset"] = offset
        self.offset_deg = float(offset["deg"]) if offset is not None else 0.0
        self._note(fix)
        if image is not None:
            telemetry = fix.get("prior") or with_heading_offset(
                {**defaults, **(frame.prior or {})}, defaults)
            self.previous = SequenceFrame.of(frame.frame_id, image, fix, telemetry, features,
                                             t=frame.t, previous=previous,
                                             range_measured=_has_range(frame, defaults))
        self._confirm(fix)
        return fix

    def _offset(self, defaults: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any] | None]:
        """The defaults with the heading offset to add, and the fix's record of it."""
        if defaults.get("heading_offset_deg") is not None:
            return defaults, {"deg": float(defaults["heading_offset_deg"]), "source": "upload"}
        found = flight_offset(self.calibration)
        if found is None:
            return defaults, None
        return ({**defaults, "heading_offset_deg": found["deg"]},
                {**found, "source": "flight"})

    def _note(self, fix: dict[str, Any]) -> None:
        """Keep what the frame adds to the heading calibration (its telemetry, its step)."""
        kept: dict[str, Any] = {k: fix[k] for k in ("frame_id", "telemetry", "odometry")
                                if k in fix}
        self.calibration = [*self.calibration[-(CALIBRATION_MEMORY - 1):], kept]

    def _confirm(self, fix: dict[str, Any]) -> None:
        """Extend the chain of placements with ``fix`` and make a dense placement ``ok``
        when the flight confirms it (``service.confirmation``), with the earlier placements of
        the run that confirmed it (``take_upgraded``)."""
        placement = placement_of(fix, self.confirmation) if _independent(fix) else None
        if placement is None:
            self.chain, self.chain_fixes = [], []
            return
        linked = (self.chain and (fix.get("odometry") or {}).get("from_frame")
                  == self.chain[-1].frame_id and placement.step_m is not None)
        keep = self.confirmation.frames - 1
        self.chain = [*self.chain[-keep:], placement] if linked else [placement]
        self.chain_fixes = [*self.chain_fixes[-keep:], fix] if linked else [fix]
        confirmed = confirm(self.chain, self.confirmation)
        if confirmed is None:
            return
        for confirmed_fix in self.chain_fixes:
            if confirmed_fix is not fix and confirmed_fix.get("status") == "ok":
                continue  # a keypoint fix, or confirmed before
            confirmed_fix["status"] = "ok"
            confirmed_fix["reason"] = ""  # an ok fix has none; diagnostics.confirmation says why
            confirmed_fix.setdefault("diagnostics", {})["confirmation"] = {
                **confirmed, "by_frame": fix.get("frame_id")}
            if confirmed_fix is not fix:
                self.upgraded.append(confirmed_fix)

    def take_upgraded(self) -> list[dict[str, Any]]:
        """The earlier fixes of the flight that a confirmation made ``ok`` since the last call
        (the run of placements that confirmed the latest frame), to store again."""
        out, self.upgraded = self.upgraded, []
        return out

    def _extrapolated(self, previous: SequenceFrame | None, image: NDArray[Any] | None,
                      t: float) -> dict[str, Any] | None:
        """The constant-velocity motion from ``previous`` when the pair will be registered
        from the engine's keypoints (``previous`` has them and a step to extrapolate)."""
        if (image is None or previous is None or previous.features is None
                or previous.features.source == "sift"):
            return None
        return extrapolated_motion(previous, t)

    def _after(self, previous: SequenceFrame, image: NDArray[Any],
               features: FrameFeatures | None,
               ) -> tuple[dict[str, Any] | None, FrameFeatures | None]:
        """The pair registered once the frame is localized: from both frames' engine
        keypoints, or by SIFT when the engine found none on this frame."""
        record = (engine_step(previous, features, self.odometry or DEFAULT_ODOMETRY)
                  if features is not None else None)
        if record is not None:
            return record, features
        record, sift = self._sift(image, dataclasses.replace(previous, features=None))
        return record, features or sift

    def _decode(self, frame: PendingFrame, name: str | None) -> NDArray[Any] | None:
        """The frame's pixels for the odometry; None when it is off or the frame does not
        decode."""
        if self.decode is None or self.odometry is None:
            return None
        try:
            return self.decode(frame.data, name or frame.frame_id)
        except InvalidImageError:
            return None

    def _sift(self, image: NDArray[Any] | None, previous: SequenceFrame | None,
              ) -> tuple[dict[str, Any] | None, FrameFeatures | None]:
        """(the SIFT odometry record of ``image`` from ``previous``, the frame's SIFT
        features); Nones without both."""
        if image is None or previous is None or self.odometry is None:
            return None, None
        return odometry_step(previous, image, self.odometry)

    def _localize(self, localize: LocalizeFn, frame: PendingFrame, defaults: dict[str, Any],
                  history: list[Observation], name: str | None, extra: dict[str, Any] | None,
                  predicted: tuple[str, tuple[tuple[float, ...], ...], int | None] | None = None,
                  carried: dict[str, float] | None = None) -> dict[str, Any]:
        prior, source = resolve_prior(frame.prior, defaults, history, frame.t, self.accel_sigma,
                                      carried=carried)
        if prior is not None and predicted is not None:
            prior = dataclasses.replace(prior, predicted_reference=predicted[0],
                                        predicted_px=predicted[1],
                                        predicted_inliers=predicted[2])
        out: dict[str, Any] = {"frame_id": frame.frame_id, "t": frame.t, **(extra or {}),
                               "prior_source": source}
        own = frame.prior or {}
        if own.get("lat") is not None and own.get("lon") is not None:
            out["telemetry"] = {"lat": own["lat"], "lon": own["lon"],
                                "sigma_m": own.get("prior_sigma_m")}
        if prior is None:
            return {**out, "status": "no_match", "reason": source}
        out["prior"] = {k: v for k, v in prior.__dict__.items()
                        if v is not None and not (isinstance(v, float) and math.isnan(v))}
        try:
            return localize(frame.data, name or frame.frame_id, prior, out)
        except InvalidImageError as exc:  # validated at upload; a decoder change could still
            return {**out, "status": "no_match", "reason": str(exc)}


def _prediction(previous: SequenceFrame | None, motion: dict[str, Any] | None,
                ) -> tuple[str, tuple[tuple[float, ...], ...], int | None] | None:
    """The predicted homography of the new frame from ``previous`` and the motion to it
    (measured or extrapolated), with the previous fix's inliers; None without them. (Its
    heading is carried as the frame's ``heading_deg`` when it has none:
    ``_carried_telemetry``.)"""
    if previous is None or motion is None or "matrix" not in motion:
        return None
    found = predicted_homography(previous, motion)
    return None if found is None else (*found, previous.inliers)


def _has_range(frame: PendingFrame, defaults: dict[str, Any]) -> bool:
    """The frame's altitude is its own (or the upload's), not carried from the one before."""
    return ((frame.prior or {}).get("altitude_m") is not None
            or defaults.get("altitude_m") is not None)


def _carried_telemetry(previous: SequenceFrame | None, guide: dict[str, Any] | None,
                       record: dict[str, Any] | None, image: NDArray[Any] | None,
                       ) -> dict[str, float]:
    """What a frame without heading, altitude or field of view of its own takes from the
    frame before it, moved by the measured or extrapolated motion (``guide``: constant turn
    rate, off by the change of turn rate over one interval, well inside the ±30° the
    features tolerate): the heading turned by the rotation and the camera
    (``carried_camera``)."""
    motion = guide or record
    if previous is None or image is None or motion is None or "matrix" not in motion:
        return {}
    out = carried_camera(previous, motion, int(image.shape[1]))
    heading = predicted_heading(previous, motion)
    if heading is not None:
        out["heading_deg"] = heading
    return out


def _independent(fix: dict[str, Any]) -> bool:
    """The fix's placement came from a search that did not use the flight's track: a
    keypoint fix (verified on its own), or a dense placement searched around the frame's own
    telemetry or the upload's default position."""
    if "dense" not in (fix.get("diagnostics") or {}):
        return True
    source = fix.get("prior_source")
    return source in ("telemetry", "upload_defaults") or (
        source == "track" and (fix.get("diagnostics") or {}).get("dense_window")
        == "own_position")


def _engine_features(fix: dict[str, Any], image: NDArray[Any] | None) -> FrameFeatures | None:
    """The engine's keypoints of the frame, taken out of ``fix`` (never stored)."""
    found = fix.pop(FEATURES_KEY, None)
    if image is None or found is None:
        return None
    model = str((fix.get("diagnostics") or {}).get("model", ""))
    return FrameFeatures(found, Stretch(0.0, 1.0), (int(image.shape[0]), int(image.shape[1])),
                         "engine:" + model)


class LiveFlights:
    """The sequences of the flights whose frames arrive one by one (``POST /localize`` with a
    ``flight_id``), at most ``capacity`` of them (the least recently used is dropped), each
    held by one request at a time."""

    def __init__(self, decode: DecodeFn | None, odometry: OdometryConfig | None,
                 accel_sigma: float, capacity: int = 64) -> None:
        self._make = lambda: FlightSequence(decode, odometry, accel_sigma)
        self._capacity = capacity
        self._lock = threading.Lock()
        self._flights: OrderedDict[str, tuple[threading.Lock, FlightSequence]] = OrderedDict()

    @contextmanager
    def hold(self, flight: str, timeout_s: float | None = None) -> Iterator[FlightSequence]:
        """The flight's sequence, for this caller alone until the block ends; ``BusyError``
        when the flight's previous frame still holds it after ``timeout_s``."""
        with self._lock:
            entry = self._flights.pop(flight, None) or (threading.Lock(), self._make())
            self._flights[flight] = entry
            while len(self._flights) > self._capacity:
                self._flights.popitem(last=False)
        lock, sequence = entry
        if not lock.acquire(timeout=-1 if timeout_s is None else timeout_s):
            retry = max(math.ceil(timeout_s or 1.0), 1)
            raise BusyError(f"flight {flight!r}: its previous frame is still being localized "
                            f"after {timeout_s:g} s; retry in {retry} s", retry)
        try:
            yield sequence
        finally:
            lock.release()
