"""Operability: a request id per request, structured logs and Prometheus metrics.

* **Request id.** An incoming ``X-Request-ID`` is kept when it is sane (1–128 characters of
  ``[A-Za-z0-9._:-]``), otherwise a new one is generated. It is echoed in the response header,
  put in problem+json bodies (``request_id``) and in every log record of the request, through a
  context variable (FastAPI's thread pool copies the context, so sync handlers see it too).
* **Logs.** Every record gets a ``request_id`` attribute ("-" outside a request). At start-up
  the plain stream handlers (the CLI's and uvicorn's) get the ``log_format`` formatter: text
  with ``[request_id]``, or JSON lines. One access line per request (logger ``irfix.access``).
* **Metrics** at ``GET /metrics`` (Prometheus text format, one registry per app): request
  latency per route *template* (bounded labels), request counts, fixes by status, frames being
  localized now, and job states / pending frames read from the database at scrape time.
"""

from __future__ import annotations

import contextvars
import json
import logging
import re
import time
import uuid
from collections.abc import AsyncIterator, Callable, Iterable, Mapping
from contextlib import asynccontextmanager
from datetime import UTC, datetime
from typing import Any

from fastapi import FastAPI
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.exposition import generate_latest
from prometheus_client.registry import Collector
from starlette.datastructures import MutableHeaders
from starlette.routing import BaseRoute, Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.context import ServiceContext
from service.settings import Settings

access_log = logging.getLogger("irfix.access")
log = logging.getLogger(__name__)

REQUEST_ID_HEADER = "X-Request-ID"
KEY_NAME_SCOPE = "irfix.key_name"  # set by service.api.security: the key's name, never the key
_SANE_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")
_METHODS = frozenset({"GET", "POST", "PUT", "PATCH", "DELETE", "HEAD", "OPTIONS"})
LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
JOB_STATES = ("queued", "running", "done", "failed")

REQUEST_ID: contextvars.ContextVar[str | None] = contextvars.ContextVar("irfix_request_id",
                                                                       default=None)


def current_request_id() -> str | None:
    """The id of the request being served (None outside a request)."""
    return REQUEST_ID.get()


def request_id_from(headers: Iterable[tuple[bytes, bytes]]) -> str:
    """The client's ``X-Request-ID`` when it is sane, else a fresh one."""
    for name, value in headers:
        if name.lower() == b"x-request-id":
            text = value.decode("latin-1")
            if _SANE_ID.match(text):
                return text
            break
    return uuid.uuid4().hex


# --- logging ------------------------------------------------------------------------------

_factory_installed = False


def install_record_factory() -> None:
    """Give every log record a ``request_id`` attribute (once per process)."""
    global _factory_installed
    if _factory_installed:
        return
    previous = logging.getLogRecordFactory()

    def factory(*args: Any, **kwargs: Any) -> logging.LogRecord:
        record = previous(*args, **kwargs)
        record.request_id = REQUEST_ID.get() or "-"
        return record

    logging.setLogRecordFactory(factory)
    _factory_installed = True


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts, level, logger, message, request_id, fields…, exc."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds")
            .replace("+00:00", "Z"),
            "level": record.levelname, "logger": record.name, "message": record.getMessage(),
            "request_id": getattr(record, "request_id", None) or REQUEST_ID.get() or "-"}
        fields = getattr(record, "fields", None)
        if isinstance(fields, Mapping):
            out.update({k: v for k, v in fields.items() if k not in out})
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str, ensure_ascii=False)


TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s [%(request_id)s] %(message)s"


def formatter_for(log_format: str) -> logging.Formatter:
    return JsonFormatter() if log_format == "json" else logging.Formatter(TEXT_FORMAT)


def configure_logging(log_format: str, loggers: Iterable[logging.Logger] | None = None) -> int:
    """Set the ``log_format`` formatter on the plain stream handlers of ``loggers`` (root and
    uvicorn's by default); test-harness handlers (subclasses) are left alone. Returns how many
    handlers were changed."""
    install_record_factory()
    if loggers is None:
        loggers = [logging.getLogger(n) for n in ("", "uvicorn", "uvicorn.error",
                                                  "uvicorn.access")]
    changed = 0
    for logger in loggers:
        for handler in logger.handlers:
            if type(handler) is logging.StreamHandler:
                handler.setFormatter(formatter_for(log_format))
                changed += 1
    return changed


# --- metrics ------------------------------------------------------------------------------


class StoreCollector(Collector):
    """Job states and pending frames, read from the database at scrape time."""

    def __init__(self, ctx: ServiceContext) -> None:
        self.ctx = ctx

    def collect(self) -> Iterable[GaugeMetricFamily]:
        jobs = GaugeMetricFamily("irfix_jobs", "batch jobs by state", labels=["state"])
        pending = GaugeMetricFamily("irfix_job_frames_pending",
                                    "frames of queued or running jobs not yet localized")
        store = self.ctx.store
        states, frames = store.job_stats() if store is not None else ({}, 0)
        for state in JOB_STATES:
            jobs.add_metric([state], float(states.get(state, 0)))
        pending.add_metric([], float(frames))
        yield jobs
        yield pending


class Metrics:
    """The app's Prometheus registry and instruments."""

    def __init__(self, ctx: ServiceContext) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.latency = Histogram("irfix_http_request_duration_seconds",
                                 "HTTP request latency by route template",
                                 ["method", "route"], buckets=LATENCY_BUCKETS, registry=r)
        self.requests = Counter("irfix_http_requests", "HTTP requests by route and status",
                                ["method", "route", "status"], registry=r)
        self.fixes = Counter("irfix_fixes", "frames localized, by fix status (HTTP and jobs)",
                             ["status"], registry=r)
        self.localize_seconds = Histogram("irfix_localize_duration_seconds",
                                          "decode + localize time of one frame",
                                          buckets=LATENCY_BUCKETS, registry=r)
        self.in_flight = Gauge("irfix_localize_in_flight",
                               "frames being localized now (HTTP requests and job frames)",
                               registry=r)
        self.auth_failures = Counter("irfix_auth_failures",
                                     "requests refused for a missing or unknown API key, or "
                                     "rate-limited after too many (reason)",
                                     ["reason"], registry=r)
        r.register(StoreCollector(ctx))

    def exposition(self) -> bytes:
        return generate_latest(self.registry)


def instrument_localize(ctx: ServiceContext, metrics: Metrics) -> None:
    """Wrap ``ctx.localize_bytes`` (used by ``/localize`` and by the job runner, which takes it
    at ``ctx.open``) to count fixes by status and frames in flight."""
    inner = ctx.localize_bytes

    def localize_bytes(data: bytes, name: str, prior: Any, extra: dict[str, Any],
                       ) -> dict[str, Any]:
        t0 = time.perf_counter()
        metrics.in_flight.inc()
        try:
            out = inner(data, name, prior, extra)
        finally:
            metrics.in_flight.dec()
            metrics.localize_seconds.observe(time.perf_counter() - t0)
        metrics.fixes.labels(str(out.get("status", "unknown"))).inc()
        log.debug("frame %s: %s (%d inliers, %.0f ms)", name, out.get("status"),
                  int(out.get("inliers") or 0), (time.perf_counter() - t0) * 1000)
        return out

    setattr(ctx, "localize_bytes", localize_bytes)  # noqa: B010 (an instance override)


# --- middleware ---------------------------------------------------------------------------


def route_template(routes: Iterable[BaseRoute], scope: Scope) -> str:
    """The matched route's path template (``/jobs/{job_id}``), or ``unmatched``."""
    partial = None
    for route in routes:
        match, _ = route.matches(scope)
        if match is Match.FULL:
            return str(getattr(route, "path", "unmatched"))
        if match is Match.PARTIAL and partial is None:
            partial = str(getattr(route, "path", "unmatched"))
    return partial or "unmatched"


class RequestObservability:
    """Outermost middleware: request id, access log line, latency and status metrics."""

    def __init__(self, app: ASGIApp, metrics: Metrics, routes: Callable[[], list[BaseRoute]],
                 ) -> None:
        self.app = app
        self.metrics = metrics
        self.routes = routes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rid = request_id_from(scope.get("headers") or [])
        REQUEST_ID.set(rid)  # not reset: a 500 is rendered outside, by ServerErrorMiddleware
        route = route_template(self.routes(), scope)
        method = scope["method"] if scope["method"] in _METHODS else "other"
        status = 500
        t0 = time.perf_counter()

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                MutableHeaders(scope=message)[REQUEST_ID_HEADER] = rid
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            elapsed = time.perf_counter() - t0
            self.metrics.latency.labels(method, route).observe(elapsed)
            self.metrics.requests.labels(method, route, str(status)).inc()
            owner = scope.get(KEY_NAME_SCOPE)
            access_log.info("%s %s %d %.1f ms", method, scope["path"][:200], status,
                            elapsed * 1000, extra={"fields": {
                                "method": method, "route": route, "status": status,
                                "duration_ms": round(elapsed * 1000, 2), "key_name": owner}})


def install_observability(app: FastAPI, settings: Settings, ctx: ServiceContext) -> Metrics:
    """Add the request-id/metrics middleware (outermost: call it after every other
    ``add_middleware``), ``GET /metrics``, and the log formatter (now and at start-up)."""
    configure_logging(settings.log_format)  # again at start-up: uvicorn sets its handlers
    metrics = Metrics(ctx)
    instrument_localize(ctx, metrics)
    app.state.metrics = metrics
    app.add_middleware(RequestObservability, metrics=metrics, routes=lambda: app.router.routes)

    @app.get("/metrics", tags=["service"], response_class=Response, responses={200: {
        "content": {CONTENT_TYPE_LATEST.split(";")[0]: {"schema": {"type": "string"}}},
        "description": "Prometheus text exposition format"}})
    def prometheus_metrics() -> Response:
        """Prometheus metrics (needs the API key when keys are configured, unless
        ``metrics_public``)."""
        return Response(metrics.exposition(), media_type=CONTENT_TYPE_LATEST)

    inner = app.router.lifespan_context

    @asynccontextmanager
    async def lifespan(a: FastAPI) -> AsyncIterator[Any]:
        configure_logging(settings.log_format)
        async with inner(a) as state:
            yield state

    app.router.lifespan_context = lifespan
    return metrics
