"""The publisher: a thread that follows the store's event log and sends the position of the
streamed flight's newest frame to the NMEA clients and the MAVLink link.

For each batch of new events it takes the newest frame among the flight's new fix events
(``IRFIX_STREAM_FLIGHT``, else the flight of the newest fix), smooths the flight's last
``TRACK_WINDOW`` fixes up to it (``flight_track``: the same smoother as ``GET /trajectory``,
bounded work whatever the flight's length) and publishes that frame's point. It starts at the
end of the log (history is never resent) and publishes a flight's frames in time order only:
a fix of a frame older than one already sent (a late or replaced frame) is not sent.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Sequence
from typing import Protocol

from service.errors import ConfigurationError
from service.settings import Settings
from service.store import Event, ServiceStore
from service.stream.mavlink import MavlinkSender
from service.stream.nmea_server import NmeaServer, parse_listen
from service.stream.position import Position
from service.trajectory import flight_track

log = logging.getLogger(__name__)

TRACK_WINDOW = 30
"""Fixes of the recent past smoothed with each new frame (the position's context)."""
WAIT_S = 0.5
"""How long one wait for new events lasts before the stop flag is looked at again."""
EVENT_BATCH = 1000


class Sink(Protocol):
    def publish(self, position: Position) -> None: ...


def newest_fix(events: Sequence[Event], flight_id: str) -> Event | None:
    """The event of the flight's newest frame (by frame time, then frame id) among ``events``."""
    fixes = [e for e in events if e.kind == "fix" and e.flight_id == flight_id]
    return max(fixes, key=lambda e: (float(e.data["t"]), str(e.data["frame_id"])),
               default=None)


def position_at(store: ServiceStore, flight_id: str, frame_id: str, t: float,
                accel_sigma_mps2: float = 1.5) -> Position:
    """The smoothed position of one frame from the flight's last ``TRACK_WINDOW`` fixes up to
    it; a ``Position`` without coordinates when the track has none there."""
    track = flight_track(store.recent_fixes(flight_id, t, TRACK_WINDOW), accel_sigma_mps2)
    for p in reversed(track.points):
        if p.frame_id == frame_id:
            return Position.of_point(p)
    return Position(frame_id, t)


class Publisher:
    """Follows ``store``'s events in a thread and hands each new position to ``sinks``."""

    def __init__(self, store: ServiceStore, sinks: Sequence[Sink], flight_id: str | None = None,
                 accel_sigma_mps2: float = 1.5) -> None:
        self.store = store
        self.sinks = tuple(sinks)
        self.flight_id = flight_id
        self.accel_sigma_mps2 = accel_sigma_mps2
        self.published = 0
        self._after = 0
        self._last: tuple[str, float, str] | None = None  # flight, t, frame of the last sent
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="irfix-publisher", daemon=True)

    def start(self) -> None:
        self._after = self.store.last_seq()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.step(WAIT_S)
            except Exception:  # a bad record or a failing read must not end the stream
                log.exception("publisher: events after seq %d", self._after)
                self._stop.wait(WAIT_S)

    def step(self, timeout_s: float) -> Position | None:
        """Wait up to ``timeout_s`` for events, handle one batch; the position sent, if any."""
        if not self.store.wait_for_events(self._after, timeout_s):
            return None
        events = self.store.events(None, self._after, EVENT_BATCH)
        if not events:
            return None
        self._after = events[-1].seq
        flight = self.flight_id or self.store.latest_flight()
        event = None if flight is None else newest_fix(events, flight)
        if flight is None or event is None:
            return None
        t, frame_id = float(event.data["t"]), str(event.data["frame_id"])
        if self._last is not None and self._last[0] == flight and \
                (t, frame_id) <= self._last[1:]:
            return None  # not newer than what was sent: never back in time
        position = position_at(self.store, flight, frame_id, t, self.accel_sigma_mps2)
        self._last = (flight, t, frame_id)
        for sink in self.sinks:
            try:
                sink.publish(position)
            except Exception:  # one output's failure must not starve the others
                log.exception("publisher: %s could not send %s", type(sink).__name__, position)
        self.published += 1
        return position


class Stream:
    """The NMEA server, the MAVLink sender and the publisher feeding them, as the settings
    ask (``IRFIX_NMEA_LISTEN``, ``IRFIX_MAVLINK_OUT``, ``IRFIX_MAVLINK_GPS_ID``,
    ``IRFIX_STREAM_FLIGHT``)."""

    def __init__(self, settings: Settings, store: ServiceStore) -> None:
        self.nmea: NmeaServer | None = None
        self.mavlink: MavlinkSender | None = None
        if settings.nmea_listen:
            try:
                self.nmea = NmeaServer(*parse_listen(settings.nmea_listen))
            except OSError as exc:
                raise ConfigurationError(f"IRFIX_NMEA_LISTEN={settings.nmea_listen}: cannot "
                                         f"listen there: {exc}") from exc
        if settings.mavlink_out:
            self.mavlink = MavlinkSender(settings.mavlink_out, settings.mavlink_gps_id)
        sinks: list[Sink] = [s for s in (self.nmea, self.mavlink) if s is not None]
        self.publisher = Publisher(store, sinks, settings.stream_flight,
                                   settings.accel_sigma_mps2)

    @classmethod
    def wanted(cls, settings: Settings) -> bool:
        return bool(settings.nmea_listen or settings.mavlink_out)

    def start(self) -> None:
        for part in (self.nmea, self.mavlink):
            if part is not None:
                part.start()
        self.publisher.start()

    def stop(self) -> None:
        self.publisher.stop()
        if self.mavlink is not None:
            self.mavlink.stop()
        if self.nmea is not None:
            with contextlib.suppress(OSError):
                self.nmea.close()
