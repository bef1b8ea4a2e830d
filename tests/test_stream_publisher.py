"""The publisher following the store's event log: which flight, which frame, in what order;
and the stream settings."""

from __future__ import annotations

import socket
import threading
from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

from service.errors import ConfigurationError
from service.settings import Settings
from service.store import Store
from service.stream.position import Position
from service.stream.publisher import Publisher, Stream
from service.trajectory import flight_track

T0 = 1714557600.0
M_PER_DEG = 111_320.0


class Collect:
    """A sink that keeps what it is given."""

    def __init__(self) -> None:
        self.got: list[Position] = []
        self.arrived = threading.Event()

    def publish(self, position: Position) -> None:
        self.got.append(position)
        self.arrived.set()


def fix(i: int, status: str = "ok", lat0: float = 47.0) -> dict[str, Any]:
    if status != "ok":
        return {"status": status, "reason": "no match", "lat": None, "lon": None}
    return {"status": "ok", "lat": lat0 + i * 5 / M_PER_DEG, "lon": 16.0, "sigma_m": 1.0,
            "covariance_m": [[1.0, 0.0], [0.0, 1.0]]}


def put(store: Store, flight: str, i: int, status: str = "ok", t: float | None = None) -> None:
    store.put_fix(flight, f"f{i:03d}", T0 + i if t is None else t, fix(i, status))


@pytest.fixture
def store(tmp_path: Path) -> Any:
    with Store(tmp_path / "db.sqlite") as s:
        yield s


def test_history_is_not_resent_and_each_new_fix_is(store: Store) -> None:
    for i in range(3):
        put(store, "a", i)
    sink = Collect()
    pub = Publisher(store, [sink])
    pub.start()
    try:
        assert not sink.arrived.wait(0.3)
        put(store, "a", 3)
        assert sink.arrived.wait(5)
    finally:
        pub.stop()
    [p] = sink.got
    point = flight_track(store.fixes("a")).points[-1]
    assert (p.frame_id, p.t, p.source, p.quality) == ("f003", T0 + 3, "fix", "fix")
    assert (p.lat, p.lon) == (point.lat, point.lon)
    assert p.velocity_mps == point.velocity_mps and p.position_cov_m2 == point.position_cov_m2
    assert p.velocity_mps is not None and p.velocity_mps[1] == pytest.approx(5.0, abs=0.3)


def test_a_burst_sends_only_its_newest_frame(store: Store) -> None:
    sink = Collect()
    pub = Publisher(store, [sink])
    for i in range(40):
        put(store, "a", i)
    pub.step(0)
    assert [p.frame_id for p in sink.got] == ["f039"]


def test_never_back_in_time(store: Store) -> None:
    sink = Collect()
    pub = Publisher(store, [sink])
    put(store, "a", 5)
    pub.step(0)
    put(store, "a", 2)  # a late frame
    assert pub.step(0) is None
    store.put_fix("a", "f005", T0 + 5, fix(5))  # the same frame again
    assert pub.step(0) is None
    put(store, "a", 6)
    pub.step(0)
    assert [p.frame_id for p in sink.got] == ["f005", "f006"]


def test_the_named_flight_or_else_the_latest(store: Store) -> None:
    named, latest = Collect(), Collect()
    pub_named = Publisher(store, [named], flight_id="a")
    pub_latest = Publisher(store, [latest])
    put(store, "a", 0)
    for pub in (pub_named, pub_latest):
        pub.step(0)
    store.put_fix("b", "x0", T0 - 100, {**fix(0, lat0=-3.75), "lon": -49.89})
    store.put_fix("b", "x1", T0 - 99, {**fix(1, lat0=-3.75), "lon": -49.89})
    for pub in (pub_named, pub_latest):
        pub.step(0)
    put(store, "a", 1)
    for pub in (pub_named, pub_latest):
        pub.step(0)
    assert [p.frame_id for p in named.got] == ["f000", "f001"]
    # flight b's frames are older than a's, but b is a new flight: its own time line
    assert [p.frame_id for p in latest.got] == ["f000", "x1", "f001"]
    assert latest.got[1].lat == pytest.approx(-3.75 + 5 / M_PER_DEG, abs=1e-6)


def test_frames_without_a_fix(store: Store) -> None:
    sink = Collect()
    pub = Publisher(store, [sink])
    put(store, "a", 0, "no_match")
    pub.step(0)
    for i in (1, 2, 3):
        put(store, "a", i)
    put(store, "a", 4, "no_match")
    pub.step(0)
    none, predicted = sink.got
    assert (none.quality, none.lat, none.t) == ("none", None, T0)
    assert predicted.frame_id == "f004" and predicted.quality == "estimated"
    assert predicted.source == "predicted"
    assert predicted.lat == pytest.approx(47.0 + 4 * 5 / M_PER_DEG, abs=2 / M_PER_DEG)
    assert predicted.sigma_m is not None and predicted.sigma_m > 1.0


def test_a_failing_output_does_not_starve_the_others(store: Store,
                                                     caplog: pytest.LogCaptureFixture) -> None:
    class Broken:
        def publish(self, position: Position) -> None:
            raise RuntimeError("link down")

    sink = Collect()
    pub = Publisher(store, [Broken(), sink])
    put(store, "a", 0)
    pub.step(0)
    assert [p.frame_id for p in sink.got] == ["f000"]
    assert "Broken could not send" in caplog.text


def test_progress_events_alone_send_nothing(store: Store) -> None:
    sink = Collect()
    pub = Publisher(store, [sink])
    store.create_job("j1", "a", [], {})
    store.set_job_state("j1", "running")
    assert store.last_seq() > 0
    assert pub.step(0) is None and not sink.got


def test_stream_settings() -> None:
    assert not Stream.wanted(Settings())
    s = Settings(nmea_listen="127.0.0.1:0", stream_flight="demo-1")
    assert Stream.wanted(s) and s.stream_flight == "demo-1"
    assert Stream.wanted(Settings(mavlink_out="udpout:127.0.0.1:14550"))
    with pytest.raises(ValidationError, match="mavlink_gps_id"):
        Settings(mavlink_gps_id=-1)
    with pytest.raises(ValidationError, match="HOST:PORT"):
        Settings(nmea_listen="10110")
    with pytest.raises(ValidationError, match="stream_flight"):
        Settings(stream_flight="no spaces")
    assert Settings(stream_flight="pilot-1/demo").stream_flight == "pilot-1/demo"  # with keys
    for bad in ("a/b/c", "/demo", "pilot/"):
        with pytest.raises(ValidationError, match="stream_flight"):
            Settings(stream_flight=bad)
    assert Settings(nmea_listen="").nmea_listen is None


def test_a_port_in_use_is_a_configuration_error(store: Store) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(ConfigurationError, match=f"IRFIX_NMEA_LISTEN=127.0.0.1:{port}"):
            Stream(Settings(nmea_listen=f"127.0.0.1:{port}"), store)
