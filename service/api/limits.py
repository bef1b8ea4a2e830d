"""Load shedding: a bounded wait queue in front of inference.

Inference itself is bounded by ``ServiceContext``'s semaphore (``settings.concurrency`` frames at
once). In front of it, ``AdmissionLimit`` (pure ASGI middleware) lets at most
``concurrency + max_queue`` heavy requests (``POST /localize``, ``POST /flights/{id}/frames``)
into the server at once, counted from the first byte of the request, before its body is read.
The next one is answered at once with 429, a ``Retry-After`` header and a problem+json body,
instead of waiting in an ever-growing queue of threads and sockets.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

from service.errors import OverloadedError, http_status, problem_type

PROBLEM_JSON = "application/problem+json"
MAX_RETRY_AFTER_S = 60
RESPONSE_429 = {
    "description": "server busy: every inference slot taken and the wait queue full; retry "
                   "after `Retry-After` seconds",
    "headers": {"Retry-After": {"description": "seconds to wait before retrying",
                                "schema": {"type": "integer", "minimum": 1}}},
    "content": {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}},
}


def heavy_request(method: str, path: str) -> bool:
    """The requests that take an inference slot or decode frames."""
    if method != "POST":
        return False
    if path == "/localize":
        return True
    parts = path.strip("/").split("/")
    return len(parts) == 3 and parts[0] == "flights" and parts[2] == "frames"


@dataclass
class Admission:
    """How many heavy requests are in the server, and what overload looked like so far.

    Touched only from the event loop (no lock needed: no await between check and update)."""

    concurrency: int
    max_queue: int
    active: int = 0
    admitted: int = 0
    rejected: int = 0
    mean_s: float = 0.5  # running mean duration of an admitted request (for Retry-After)

    @property
    def capacity(self) -> int:
        return self.concurrency + self.max_queue

    def try_enter(self) -> bool:
        if self.active >= self.capacity:
            self.rejected += 1
            return False
        self.active += 1
        self.admitted += 1
        return True

    def leave(self, elapsed_s: float) -> None:
        self.active -= 1
        self.mean_s += 0.1 * (elapsed_s - self.mean_s)

    def retry_after_s(self) -> int:
        """Time for the queue ahead to drain, in whole seconds (1 to 60)."""
        wait = self.mean_s * self.capacity / self.concurrency
        return min(max(math.ceil(wait), 1), MAX_RETRY_AFTER_S)


class AdmissionLimit:
    """ASGI middleware: refuse heavy requests over ``admission.capacity`` with 429."""

    def __init__(self, app: ASGIApp, admission: Admission,
                 limited: Callable[[str, str], bool] = heavy_request) -> None:
        self.app = app
        self.admission = admission
        self.limited = limited

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not self.limited(scope["method"], scope["path"]):
            await self.app(scope, receive, send)
            return
        adm = self.admission
        if not adm.try_enter():
            await self._refuse(scope, receive, send)
            return
        start = time.monotonic()
        try:
            await self.app(scope, receive, send)
        finally:
            adm.leave(time.monotonic() - start)

    async def _refuse(self, scope: Scope, receive: Receive, send: Send) -> None:
        adm = self.admission
        retry = adm.retry_after_s()
        exc = OverloadedError(f"{adm.active} requests in progress or waiting (limit "
                              f"{adm.capacity}: concurrency {adm.concurrency} + max_queue "
                              f"{adm.max_queue}); retry in {retry} s")
        status, title = http_status(exc)
        body = {"type": problem_type(exc), "title": title, "status": status,
                "detail": str(exc), "instance": scope["path"]}
        resp = JSONResponse(body, status_code=status, media_type=PROBLEM_JSON,
                            headers={"Retry-After": str(retry)})
        await resp(scope, receive, send)
