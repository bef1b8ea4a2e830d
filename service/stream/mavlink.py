"""MAVLink out: ``GPS_INPUT`` of each position and a 1 Hz ``HEARTBEAT``, as a companion
computer sends them (pymavlink, MAVLink 2, the ``common`` dialect).

``gps_input`` is pure: a ``Position`` → the message's fields. ``MavlinkSender`` owns the
connection in its own thread, so a slow or absent link never holds up the service; it keeps
only the newest position not yet sent.

What is sent (docs/AUTOPILOT.md): a position placed by the frame's own fix is ``fix_type`` 3
(the fix type autopilots use; the altitude is flagged as ignored, irfix has none); one placed
without a fix (odometry, motion model, telemetry prior) is ``fix_type`` 1, no fix, with the
estimated position for display; a frame with no position at all is ``fix_type`` 1 with every
position field flagged as ignored — what a receiver that has lost its fix sends. Positions are
sent once each, when their frame's fix is stored; nothing is repeated or extrapolated, so when
frames stop the autopilot's GPS timeout takes over.
"""

from __future__ import annotations

import calendar
import logging
import os
import threading
import time
from dataclasses import asdict, dataclass
from typing import Any

from service.stream.position import Position

log = logging.getLogger(__name__)

# GPS_INPUT_IGNORE_FLAG (MAVLink common)
IGNORE_ALT = 1
IGNORE_HDOP = 2
IGNORE_VDOP = 4
IGNORE_VEL_HORIZ = 8
IGNORE_VEL_VERT = 16
IGNORE_SPEED_ACCURACY = 32
IGNORE_HORIZONTAL_ACCURACY = 64
IGNORE_VERTICAL_ACCURACY = 128
NO_POSITION_FLAGS = (IGNORE_ALT | IGNORE_HDOP | IGNORE_VDOP | IGNORE_VEL_HORIZ | IGNORE_VEL_VERT
                     | IGNORE_SPEED_ACCURACY | IGNORE_HORIZONTAL_ACCURACY
                     | IGNORE_VERTICAL_ACCURACY)
# GPS_FIX_TYPE
FIX_TYPE_NO_FIX = 1
FIX_TYPE_3D = 3
# HEARTBEAT of a companion computer
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
SYSTEM_ID = 1
"""The vehicle's system id (a companion computer shares its vehicle's)."""
COMPONENT_ID = 191
"""MAV_COMP_ID_ONBOARD_COMPUTER."""
HEARTBEAT_PERIOD_S = 1.0
RECONNECT_S = 5.0

GPS_EPOCH_UNIX_S = calendar.timegm((1980, 1, 6, 0, 0, 0))
WEEK_S = 7 * 86400
LEAP_SECONDS = tuple(calendar.timegm((y, m, 1, 0, 0, 0)) for y, m in (
    (1981, 7), (1982, 7), (1983, 7), (1985, 7), (1988, 1), (1990, 1), (1991, 1), (1992, 7),
    (1993, 7), (1994, 7), (1996, 1), (1997, 7), (1999, 1), (2006, 1), (2009, 1), (2012, 7),
    (2015, 7), (2017, 1)))
"""UTC instants (epoch s) from which GPS time is one more second ahead of UTC (18 s since
2017-01-01; the IERS has announced none after it)."""


def gps_minus_utc_s(t: float) -> int:
    """GPS time − UTC (s) at UTC epoch seconds ``t``."""
    return sum(1 for when in LEAP_SECONDS if t >= when)


def gps_week(t: float) -> tuple[int, int]:
    """(GPS week, milliseconds into the week) of UTC epoch seconds ``t``."""
    ms = round((t - GPS_EPOCH_UNIX_S + gps_minus_utc_s(t)) * 1000.0)
    week, week_ms = divmod(ms, WEEK_S * 1000)
    return int(week), int(week_ms)


@dataclass(frozen=True)
class GpsInput:
    """The fields of MAVLink ``GPS_INPUT`` (names and units as the message has them)."""

    time_usec: int
    gps_id: int
    ignore_flags: int
    time_week_ms: int
    time_week: int
    fix_type: int
    lat: int  # degE7
    lon: int  # degE7
    alt: float  # m above mean sea level
    hdop: float
    vdop: float
    vn: float  # m/s
    ve: float
    vd: float
    speed_accuracy: float  # m/s
    horiz_accuracy: float  # m
    vert_accuracy: float  # m
    satellites_visible: int
    yaw: int  # cdeg, 0: not available


def _deg_e7(v: float) -> int:
    return round(v * 1e7)


def gps_input(p: Position, gps_id: int = 0) -> GpsInput:
    """``GPS_INPUT`` of a position, for the autopilot's GPS instance ``gps_id``. No DOP (irfix
    has no satellite geometry), no vertical velocity, no yaw, no satellites; the altitude only
    when the position has one. Accuracies are 1-σ along the least certain direction."""
    week, week_ms = gps_week(p.t)
    flags = IGNORE_HDOP | IGNORE_VDOP | IGNORE_VEL_VERT
    lat = lon = 0
    alt = horiz = speed_sigma = vert = 0.0
    vn = ve = 0.0
    if p.lat is None or p.lon is None:
        flags = NO_POSITION_FLAGS
    else:
        lat, lon = _deg_e7(p.lat), _deg_e7(p.lon)
        if p.alt_msl_m is None:
            flags |= IGNORE_ALT | IGNORE_VERTICAL_ACCURACY
        else:
            alt = p.alt_msl_m
            if p.alt_sigma_m is None:
                flags |= IGNORE_VERTICAL_ACCURACY
            else:
                vert = p.alt_sigma_m
        if p.sigma_m is None:
            flags |= IGNORE_HORIZONTAL_ACCURACY
        else:
            horiz = p.sigma_m
        if p.velocity_mps is None:
            flags |= IGNORE_VEL_HORIZ | IGNORE_SPEED_ACCURACY
        else:
            ve, vn = p.velocity_mps
            sigma = p.speed_sigma_mps
            if sigma is None:
                flags |= IGNORE_SPEED_ACCURACY
            else:
                speed_sigma = sigma
    fix_type = FIX_TYPE_3D if p.quality == "fix" else FIX_TYPE_NO_FIX
    return GpsInput(round(p.t * 1e6), gps_id, flags, week_ms, week, fix_type, lat, lon, alt,
                    0.0, 0.0, vn, ve, 0.0, speed_sigma, horiz, vert, 0, 0)


def connect(device: str) -> Any:
    """A pymavlink connection speaking MAVLink 2 with the ``common`` dialect, as this
    companion computer (``SYSTEM_ID``, ``COMPONENT_ID``)."""
    os.environ["MAVLINK20"] = "1"  # pymavlink picks the wire protocol from the environment
    from pymavlink import mavutil

    return mavutil.mavlink_connection(device, source_system=SYSTEM_ID,
                                      source_component=COMPONENT_ID, dialect="common",
                                      autoreconnect=True)


class MavlinkSender:
    """Sends ``GPS_INPUT`` of each position handed to ``publish`` and a ``HEARTBEAT`` every
    ``HEARTBEAT_PERIOD_S``, from its own thread. A position not yet sent when a newer one
    arrives is replaced (the autopilot wants the newest). A connection that cannot be opened
    or written is retried every ``RECONNECT_S``."""

    def __init__(self, device: str, gps_id: int = 0,
                 heartbeat_period_s: float = HEARTBEAT_PERIOD_S) -> None:
        self.device = device
        self.gps_id = gps_id
        self.heartbeat_period_s = heartbeat_period_s
        self._pending: Position | None = None
        self._cond = threading.Condition()
        self._stop = False
        self._conn: Any = None
        self._thread = threading.Thread(target=self._run, name="irfix-mavlink", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def publish(self, position: Position) -> None:
        with self._cond:
            self._pending = position
            self._cond.notify()

    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(10)
        if self._conn is not None:
            self._conn.close()

    def _run(self) -> None:
        next_beat = time.monotonic()
        retry_at = 0.0
        while True:
            with self._cond:
                while not self._stop and self._pending is None and \
                        time.monotonic() < next_beat:
                    self._cond.wait(max(next_beat - time.monotonic(), 0.0))
                if self._stop:
                    return
                position, self._pending = self._pending, None
            if self._conn is None and time.monotonic() >= retry_at:
                self._conn = self._open()
                retry_at = time.monotonic() + RECONNECT_S
            if self._conn is None:  # nothing to send on; drop the position, keep the beat
                next_beat = time.monotonic() + self.heartbeat_period_s
                continue
            try:
                if time.monotonic() >= next_beat:
                    self._conn.mav.heartbeat_send(MAV_TYPE_ONBOARD_CONTROLLER,
                                                  MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE)
                    next_beat = time.monotonic() + self.heartbeat_period_s
                if position is not None:
                    self._conn.mav.gps_input_send(**asdict(gps_input(position, self.gps_id)))
            except OSError as exc:
                log.warning("MAVLink %s: write failed (%s); reconnecting in %g s", self.device,
                            exc, RECONNECT_S)
                self._conn.close()
                self._conn = None
                retry_at = time.monotonic() + RECONNECT_S
            except Exception:  # one bad message must not end the heartbeat
                log.exception("MAVLink %s: GPS_INPUT of %s not sent", self.device, position)

    def _open(self) -> Any:
        try:
            conn = connect(self.device)
        except Exception as exc:  # pymavlink raises whatever its transport raises
            log.warning("MAVLink %s: cannot open (%s); retrying in %g s", self.device, exc,
                        RECONNECT_S)
            return None
        log.info("MAVLink out: GPS_INPUT and HEARTBEAT to %s", self.device)
        return conn
