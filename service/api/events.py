"""``GET /flights/{flight}/events``: a flight's event log as Server-Sent Events.

Each stored fix is an ``event: fix`` (the fix as ``GET /trajectory/{flight}`` lists it), each
job step an ``event: progress`` (job_id, state, done, total, progress). Every event carries its
``id`` (the store's ``seq``), so a client that reconnects with ``Last-Event-ID`` (EventSource
does so by itself) gets exactly the events it missed. A comment line every
``KEEPALIVE_S`` keeps proxies from closing an idle stream. The stream ends when the client goes
away or the server shuts down (uvicorn's ``should_exit``, see ``service.api.live``).
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator, Awaitable, Callable

from starlette.concurrency import run_in_threadpool

from service.errors import InvalidParameterError
from service.store import Event, ServiceStore

KEEPALIVE_S = 15.0
POLL_S = 0.25
"""How often a waiting stream looks for new events, a client gone or the server stopping."""
RETRY_MS = 2000
BATCH = 500


def parse_last_event_id(header: str | None, query: int | None) -> int:
    """The seq to resume after: the ``Last-Event-ID`` header wins over ``?after=``; 0: all."""
    if header is not None and header.strip():
        text = header.strip()
        if not text.isdigit() or len(text) > 18:
            raise InvalidParameterError(f"Last-Event-ID {text[:30]!r} is not an event id "
                                        "(a non-negative integer)")
        return int(text)
    return max(query or 0, 0)


def format_event(event: Event) -> str:
    """One SSE message: ``id``, ``event`` and a one-line JSON ``data``."""
    data = json.dumps(event.data, separators=(",", ":"), allow_nan=False)
    return f"id: {event.seq}\nevent: {event.kind}\ndata: {data}\n\n"


async def stream(store: ServiceStore, flight: str, after_seq: int,
                 stopped: Callable[[], bool], gone: Callable[[], Awaitable[bool]],
                 ) -> AsyncIterator[str]:
    """The flight's events after ``after_seq``, then new ones as they are stored, until
    ``stopped()`` or ``await gone()`` is true. Waiting holds no thread: the store is asked
    every ``POLL_S`` (an indexed read)."""
    yield f"retry: {RETRY_MS}\n\n"
    last = after_seq
    idle = 0.0
    while not stopped():
        events = await run_in_threadpool(store.events, flight, last, BATCH)
        for event in events:
            yield format_event(event)
            last = event.seq
        if len(events) == BATCH:
            continue
        if events:
            idle = 0.0
        elif idle >= KEEPALIVE_S:
            idle = 0.0
            yield ": keep-alive\n\n"
        if await gone():
            return
        await asyncio.sleep(POLL_S)
        idle += POLL_S
