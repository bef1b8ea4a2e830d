"""The NMEA 0183 TCP server: every connected client gets every position's sentences.

Each client has a bounded queue and its own writer thread with a send timeout. ``publish``
never blocks: a client whose queue is full (it reads too slowly) or whose send times out or
fails is dropped, and the others are not held up. Data a client sends is ignored.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import socket
import threading

from service.stream.nmea import sentences
from service.stream.position import Position

log = logging.getLogger(__name__)

MAX_CLIENTS = 16
CLIENT_QUEUE_EPOCHS = 64
"""Epochs (one position's sentences) a client may fall behind before it is dropped."""
SEND_TIMEOUT_S = 5.0
SEND_BUFFER_BYTES = 32 << 10
"""The kernel's send buffer per client (fixed, not auto-tuned to megabytes): with the queue,
what a client may fall behind before it is dropped."""
ACCEPT_POLL_S = 0.2


def parse_listen(value: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6; port 0: any free port) → (host, port)."""
    host, sep, port = value.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{value!r} is not HOST:PORT (e.g. 127.0.0.1:10110)")
    return host, int(port)


class _Client:
    def __init__(self, sock: socket.socket, peer: str, server: NmeaServer) -> None:
        self.sock = sock
        self.peer = peer
        self.queue: queue.Queue[bytes | None] = queue.Queue(CLIENT_QUEUE_EPOCHS)
        self._server = server
        self.thread = threading.Thread(target=self._write, name=f"irfix-nmea {peer}",
                                       daemon=True)

    def _write(self) -> None:
        try:
            while (data := self.queue.get()) is not None:
                self.sock.sendall(data)
        except OSError as exc:  # timeout, reset, broken pipe
            self._server.drop(self, f"send failed: {exc or type(exc).__name__}")
        finally:
            self.sock.close()


class NmeaServer:
    """A TCP server on ``host:port`` sending NMEA sentences to all its clients."""

    def __init__(self, host: str, port: int, max_clients: int = MAX_CLIENTS,
                 send_timeout_s: float = SEND_TIMEOUT_S) -> None:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._listener = socket.socket(family, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listener.bind((host, port))
        self._listener.listen()
        self._listener.settimeout(ACCEPT_POLL_S)
        self.address: tuple[str, int] = self._listener.getsockname()[:2]
        self.max_clients = max_clients
        self.send_timeout_s = send_timeout_s
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._accept, name="irfix-nmea-accept",
                                        daemon=True)
        self.dropped = 0

    def start(self) -> None:
        self._thread.start()
        log.info("NMEA 0183 out on tcp://%s:%d", *self.address)

    @property
    def client_count(self) -> int:
        with self._lock:
            return len(self._clients)

    def publish(self, position: Position) -> None:
        self.broadcast("".join(sentences(position)).encode("ascii"))

    def broadcast(self, data: bytes) -> None:
        """Queue ``data`` for every client; drop those whose queue is full."""
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            try:
                c.queue.put_nowait(data)
            except queue.Full:
                self.drop(c, f"fell {CLIENT_QUEUE_EPOCHS} epochs behind")

    def drop(self, client: _Client, why: str) -> None:
        with self._lock:
            if client not in self._clients:
                return
            self._clients.remove(client)
            self.dropped += 1
        log.warning("NMEA client %s dropped: %s", client.peer, why)
        with contextlib.suppress(OSError):  # wakes a writer blocked in sendall
            client.sock.shutdown(socket.SHUT_RDWR)
        self._release(client)

    @staticmethod
    def _release(client: _Client) -> None:
        """Unblock the writer: a sentinel in its queue (a full queue: empty it first)."""
        while True:
            try:
                client.queue.put_nowait(None)
                return
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    client.queue.get_nowait()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                sock, addr = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            peer = f"{addr[0]}:{addr[1]}"
            with self._lock:
                full = len(self._clients) >= self.max_clients
                if not full:
                    sock.settimeout(self.send_timeout_s)
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
                    client = _Client(sock, peer, self)
                    self._clients.append(client)
            if full:
                log.warning("NMEA client %s refused: %d clients already", peer,
                            self.max_clients)
                sock.close()
                continue
            log.info("NMEA client %s connected", peer)
            client.thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self._listener.close()
        with self._lock:
            clients, self._clients = self._clients, []
        for c in clients:
            with contextlib.suppress(OSError):
                c.sock.shutdown(socket.SHUT_RDWR)
            self._release(c)
            c.thread.join(5)
