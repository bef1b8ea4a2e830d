"""MAVLink out: GPS_INPUT fields, GPS time, and the sender read by a real pymavlink receiver."""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest

from service.store import Store
from service.stream import mavlink as ml
from service.stream.mavlink import MavlinkSender, gps_input, gps_week
from service.stream.position import Position
from service.stream.publisher import Publisher
from service.trajectory import flight_track

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # after MAVLINK20: it picks the wire protocol
from pymavlink.dialects.v20 import common

T0 = datetime(2024, 5, 1, 10, 0, 0, tzinfo=UTC).timestamp()
FIX = Position("f", T0, -3.7512345, -49.8912345, "fix", (3.0, -4.0),
               ((4.0, 0.0), (0.0, 1.0)), ((0.04, 0.0), (0.0, 0.09)))


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def receiver() -> Iterator[tuple[Any, int]]:
    port = free_udp_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common")
    try:
        yield rx, port
    finally:
        rx.close()


def receive(rx: Any, kind: str, timeout_s: float = 5.0) -> Any:
    msg = rx.recv_match(type=kind, blocking=True, timeout=timeout_s)
    assert msg is not None, f"no {kind} within {timeout_s} s"
    return msg


def test_constants_are_the_common_dialect_s() -> None:
    assert ml.IGNORE_ALT == common.GPS_INPUT_IGNORE_FLAG_ALT
    assert ml.IGNORE_HDOP == common.GPS_INPUT_IGNORE_FLAG_HDOP
    assert ml.IGNORE_VDOP == common.GPS_INPUT_IGNORE_FLAG_VDOP
    assert ml.IGNORE_VEL_HORIZ == common.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
    assert ml.IGNORE_VEL_VERT == common.GPS_INPUT_IGNORE_FLAG_VEL_VERT
    assert ml.IGNORE_SPEED_ACCURACY == common.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
    assert ml.IGNORE_HORIZONTAL_ACCURACY == common.GPS_INPUT_IGNORE_FLAG_HORIZONTAL_ACCURACY
    assert ml.IGNORE_VERTICAL_ACCURACY == common.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY
    assert ml.FIX_TYPE_NO_FIX == common.GPS_FIX_TYPE_NO_FIX
    assert ml.FIX_TYPE_3D == common.GPS_FIX_TYPE_3D_FIX
    assert ml.MAV_TYPE_ONBOARD_CONTROLLER == common.MAV_TYPE_ONBOARD_CONTROLLER
    assert ml.MAV_AUTOPILOT_INVALID == common.MAV_AUTOPILOT_INVALID
    assert ml.MAV_STATE_ACTIVE == common.MAV_STATE_ACTIVE
    assert ml.COMPONENT_ID == common.MAV_COMP_ID_ONBOARD_COMPUTER


def test_gps_week_counts_leap_seconds() -> None:
    def expected(t: datetime, leap_s: int) -> tuple[int, int]:
        since = t - datetime(1980, 1, 6, tzinfo=UTC)
        ms = round(since.total_seconds() * 1000) + leap_s * 1000
        return ms // 604_800_000, ms % 604_800_000

    assert gps_week(datetime(1980, 1, 6, tzinfo=UTC).timestamp()) == (0, 0)
    may = datetime(2024, 5, 1, 10, 0, 0, 250_000, tzinfo=UTC)
    assert gps_week(may.timestamp()) == expected(may, 18) == (2312, 295_218_250)
    eve = datetime(2016, 12, 31, 23, 59, 59, tzinfo=UTC)
    new_year = datetime(2017, 1, 1, tzinfo=UTC)  # the 18th leap second
    assert gps_week(eve.timestamp()) == expected(eve, 17)
    assert gps_week(new_year.timestamp()) == expected(new_year, 18)
    assert gps_week(new_year.timestamp())[1] - gps_week(eve.timestamp())[1] == 2000
    assert ml.gps_minus_utc_s(datetime(1999, 6, 1, tzinfo=UTC).timestamp()) == 13


def test_gps_input_of_a_fix() -> None:
    m = gps_input(FIX)
    assert (m.fix_type, m.lat, m.lon) == (3, -37512345, -498912345)
    assert (m.vn, m.ve, m.vd) == (-4.0, 3.0, 0.0)  # the track's velocity is (east, north)
    assert m.horiz_accuracy == pytest.approx(2.0) and m.speed_accuracy == pytest.approx(0.3)
    assert m.ignore_flags == (ml.IGNORE_ALT | ml.IGNORE_HDOP | ml.IGNORE_VDOP
                              | ml.IGNORE_VEL_VERT | ml.IGNORE_VERTICAL_ACCURACY)
    assert m.time_usec == int(T0 * 1_000_000) and (m.time_week, m.time_week_ms) == gps_week(T0)
    assert (m.satellites_visible, m.yaw, m.gps_id) == (0, 0, 0)
    assert gps_input(FIX, gps_id=1).gps_id == 1


def test_gps_input_with_an_altitude() -> None:
    m = gps_input(Position("f", T0, 1.0, 2.0, "fix", alt_msl_m=120.5, alt_sigma_m=4.0))
    assert m.alt == 120.5 and m.vert_accuracy == 4.0
    assert not m.ignore_flags & (ml.IGNORE_ALT | ml.IGNORE_VERTICAL_ACCURACY)
    assert m.ignore_flags & ml.IGNORE_VEL_HORIZ and m.ignore_flags & ml.IGNORE_SPEED_ACCURACY
    assert m.ignore_flags & ml.IGNORE_HORIZONTAL_ACCURACY  # no covariance: no accuracy


def test_gps_input_without_a_fix() -> None:
    estimated = gps_input(Position("f", T0, -3.75, -49.89, "odometry", (1.0, 0.0),
                                   ((9.0, 0.0), (0.0, 9.0)), ((1.0, 0.0), (0.0, 1.0))))
    assert estimated.fix_type == 1 and estimated.lat == -37500000
    assert estimated.horiz_accuracy == pytest.approx(3.0)
    nothing = gps_input(Position("f", T0))
    assert (nothing.fix_type, nothing.lat, nothing.lon) == (1, 0, 0)
    assert nothing.ignore_flags == ml.NO_POSITION_FLAGS == 255
    assert nothing.time_week_ms == gps_week(T0)[1]


def test_a_receiver_decodes_gps_input_and_a_1_hz_heartbeat(receiver: tuple[Any, int]) -> None:
    rx, port = receiver
    sender = MavlinkSender(f"udpout:127.0.0.1:{port}", gps_id=1)
    sender.start()
    try:
        first = receive(rx, "HEARTBEAT")
        t_first = time.monotonic()
        sender.publish(FIX)
        msg = receive(rx, "GPS_INPUT")
        second = receive(rx, "HEARTBEAT")
        period = time.monotonic() - t_first
    finally:
        sender.stop()
    assert 0.7 < period < 1.5  # 1 Hz, with a loaded machine's scheduling jitter
    for beat in (first, second):
        assert beat.type == common.MAV_TYPE_ONBOARD_CONTROLLER
        assert beat.autopilot == common.MAV_AUTOPILOT_INVALID
        assert beat.system_status == common.MAV_STATE_ACTIVE
        assert (beat.get_srcSystem(), beat.get_srcComponent()) == (1, 191)
    assert msg.get_msgbuf()[0] == 0xFD  # MAVLink 2 (GPS_INPUT's yaw is a v2 extension)
    assert (msg.lat, msg.lon, msg.fix_type) == (-37512345, -498912345, 3)
    assert msg.vn == pytest.approx(-4.0) and msg.ve == pytest.approx(3.0)
    assert msg.horiz_accuracy == pytest.approx(2.0) and msg.speed_accuracy == pytest.approx(0.3)
    assert (msg.time_week, msg.time_week_ms) == gps_week(T0)
    assert msg.time_usec == int(T0 * 1_000_000)
    assert msg.ignore_flags == gps_input(FIX).ignore_flags
    assert msg.satellites_visible == 0 and msg.yaw == 0 and msg.gps_id == 1


def test_a_flight_in_the_store_reaches_the_receiver(receiver: tuple[Any, int],
                                                    tmp_path: Path) -> None:
    """Fixes stored → the publisher → GPS_INPUT: the newest frame's smoothed position."""
    rx, port = receiver
    sender = MavlinkSender(f"udpout:127.0.0.1:{port}")
    with Store(tmp_path / "db.sqlite") as store:
        publisher = Publisher(store, [sender])
        sender.start()
        publisher.start()
        try:
            receive(rx, "HEARTBEAT")
            for i in range(3):  # 10 m/s north
                store.put_fix("flight", f"f{i}", T0 + i, {
                    "status": "ok", "lat": -3.75 + i * 10 / 111_320, "lon": -49.89,
                    "sigma_m": 1.0, "covariance_m": [[1.0, 0.0], [0.0, 1.0]]})
                msg = receive(rx, "GPS_INPUT")
                assert msg.time_usec == int((T0 + i) * 1_000_000)
        finally:
            publisher.stop()
            sender.stop()
        point = flight_track(store.fixes("flight")).points[-1]
    assert msg.lat == round(point.lat * 1e7) and msg.lon == round(point.lon * 1e7)
    assert msg.vn == pytest.approx(point.velocity_mps[1], abs=1e-4)
    assert msg.vn == pytest.approx(10.0, abs=0.5)
    assert msg.horiz_accuracy == pytest.approx(point.sigma_m, rel=1e-5)
    assert msg.fix_type == 3
