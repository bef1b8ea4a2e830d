"""``LiveServer``, the uvicorn the end-to-end tests and benchmarks serve through, sends as
``irfix serve`` does: every accepted connection has TCP_NODELAY (without it Nagle's algorithm
holds a response's body until the client's delayed ACK, ~40 ms a request)."""

from __future__ import annotations

import socket

import httpx
from fastapi import FastAPI

from service.api.live import LiveServer


def test_accepted_connections_send_without_delay() -> None:
    app = FastAPI()

    @app.get("/ping")
    def ping() -> dict[str, str]:
        return {"pong": "yes"}

    with LiveServer(app) as live, httpx.Client(base_url=live.url) as http:
        assert http.get("/ping").json() == {"pong": "yes"}  # the connection stays open
        connections = list(live.server.server_state.connections)
        assert connections
        for conn in connections:
            sock = conn.transport.get_extra_info("socket")
            assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
