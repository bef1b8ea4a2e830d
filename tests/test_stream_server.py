"""The NMEA TCP server: a client that does not read is dropped without holding up the service
or the other clients; the client limit; a prompt close. Real sockets on loopback."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from service.stream.nmea import sentences
from service.stream.nmea_server import NmeaServer, parse_listen
from service.stream.position import Position

EPOCH = Position("f", 1714557600.0, -3.75, -49.89, "fix", (3.0, 4.0), ((1.0, 0.0), (0.0, 1.0)),
                 ((0.01, 0.0), (0.0, 0.01)))


def wait_until(cond: object, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():  # type: ignore[operator]
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


class Reader(threading.Thread):
    """A client that reads everything until the server closes."""

    def __init__(self, address: tuple[str, int]) -> None:
        super().__init__(daemon=True)
        self.sock = socket.create_connection(address)
        self.data = bytearray()

    def run(self) -> None:
        while chunk := self.sock.recv(65536):
            self.data += chunk


def test_parse_listen() -> None:
    assert parse_listen("127.0.0.1:10110") == ("127.0.0.1", 10110)
    assert parse_listen("0.0.0.0:0") == ("0.0.0.0", 0)
    assert parse_listen("[::1]:10110") == ("::1", 10110)
    for bad in ("10110", "host:", ":10110", "host:port", "host:70000"):
        with pytest.raises(ValueError, match="HOST:PORT"):
            parse_listen(bad)


def test_a_client_that_does_not_read_is_dropped_and_holds_up_nothing() -> None:
    server = NmeaServer("127.0.0.1", 0, send_timeout_s=2.0)
    server.start()
    try:
        stuck = socket.socket()
        stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stuck.connect(server.address)
        good = Reader(server.address)
        good.start()
        wait_until(lambda: server.client_count == 2)
        slowest = 0.0
        sent = 0
        while server.dropped == 0 and sent < 20_000:
            t0 = time.perf_counter()
            server.publish(EPOCH)
            slowest = max(slowest, time.perf_counter() - t0)
            sent += 1
            if sent % 10 == 0:
                time.sleep(0.005)  # a pace the good reader keeps up with
        wait_until(lambda: server.dropped == 1, 5)
        assert server.client_count == 1
        assert slowest < 0.5, f"publish blocked for {slowest:.3f} s"  # a send waits 2 s
        one = "".join(sentences(EPOCH))
        wait_until(lambda: len(good.data) >= sent * len(one), 5)
        assert bytes(good.data) == one.encode() * sent  # every epoch, whole and in order
        stuck.settimeout(5)
        while stuck.recv(65536):  # the server closed the stuck client's connection
            pass
    finally:
        server.close()
    good.join(5)
    assert not good.is_alive()  # close() ends the other connections too


def test_clients_beyond_the_limit_are_refused() -> None:
    server = NmeaServer("127.0.0.1", 0, max_clients=1)
    server.start()
    try:
        first = Reader(server.address)
        first.start()
        wait_until(lambda: server.client_count == 1)
        second = socket.create_connection(server.address, timeout=5)
        assert second.recv(100) == b""  # closed at once
        server.publish(EPOCH)
        wait_until(lambda: len(first.data) > 0)
        assert first.data.startswith(b"$GPGGA,100000.00,0345.00000,S,04953.40000,W,1,")
    finally:
        server.close()


def test_close_is_prompt_with_a_blocked_writer() -> None:
    server = NmeaServer("127.0.0.1", 0, send_timeout_s=30)
    server.start()
    stuck = socket.socket()
    stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stuck.connect(server.address)
    wait_until(lambda: server.client_count == 1)
    for _ in range(50):
        server.publish(EPOCH)
    t0 = time.monotonic()
    server.close()
    assert time.monotonic() - t0 < 2
    with pytest.raises(OSError):
        socket.create_connection(server.address, timeout=1)
    stuck.close()
