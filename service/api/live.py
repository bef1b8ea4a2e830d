"""A real uvicorn server in a thread on an ephemeral loopback port (fuzzing, tests, benches).

    with LiveServer(create_app(settings)) as server:
        httpx.get(server.url + "/health")
"""

from __future__ import annotations

import socket
import threading
import time
from typing import Any


def attach(app: Any, server: Any) -> None:
    """Let the app see its uvicorn server: long-lived responses (the event stream) end once
    ``server.should_exit`` is set, so a graceful shutdown does not wait on them."""
    app.state.server = server


class LiveServer:
    """uvicorn serving ``app`` in a thread on an ephemeral loopback port."""

    def __init__(self, app: Any, start_timeout_s: float = 60.0) -> None:
        import uvicorn

        # IPPROTO_TCP (not 0) so that asyncio sets TCP_NODELAY on every accepted connection,
        # as it does for the sockets uvicorn binds itself: without it Nagle's algorithm holds
        # a response's body until the client's delayed ACK of its headers (~40 ms a request)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        self.sock.bind(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        self.server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False,
                                                    timeout_graceful_shutdown=10))
        attach(app, self.server)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]},
                                       daemon=True)
        self.start_timeout_s = start_timeout_s

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + self.start_timeout_s
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                self.sock.close()
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.05)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(30)
        self.sock.close()
