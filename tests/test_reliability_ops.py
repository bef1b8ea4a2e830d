"""Operability (docs/RELIABILITY.md §6): request ids, structured logs, Prometheus metrics."""

from __future__ import annotations

import io
import json
import logging
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from service.api import create_app
from service.api.live import LiveServer
from service.api.observability import JsonFormatter, configure_logging, request_id_from
from service.settings import Settings
from tests.test_service_api import frame_png, is_problem, latlon, path_frames, wait_job
from tests.test_service_api import world as world  # the module-scoped fixture

KEY = "ops-key-0123456789abcdef"


@pytest.fixture
def client(world: dict[str, Any], tmp_path: Path) -> Iterator[TestClient]:
    settings = Settings(caches=(world["cache"],), db=tmp_path / "db.sqlite", model="sift")
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        yield c


def localize(c: TestClient, world: dict[str, Any], rid: str | None = None,
             frame: bytes | None = None) -> Any:
    lat, lon = latlon(world, 480, 400)
    return c.post("/localize", headers={"X-Request-ID": rid} if rid else {},
                  files={"frame": ("f.png", frame or frame_png(world, 480, 400), "image/png")},
                  data={"lat": str(lat), "lon": str(lon), "heading_deg": "0"})


def samples(c: TestClient, headers: dict[str, str] | None = None) -> dict[tuple[str, str], float]:
    """``{(sample name, sorted labels as k=v,...): value}`` of ``GET /metrics``."""
    r = c.get("/metrics", headers=headers or {})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    out = {}
    for fam in text_string_to_metric_families(r.text):
        for s in fam.samples:
            out[(s.name, ",".join(f"{k}={v}" for k, v in sorted(s.labels.items())))] = s.value
    return out


def test_request_id_echoed_and_in_every_log_line(client: TestClient, world: dict[str, Any],
                                                 caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    r = localize(client, world, rid="trace-42.a:b")
    assert r.status_code == 200 and r.headers["x-request-id"] == "trace-42.a:b"
    mine = [rec for rec in caplog.records if getattr(rec, "request_id", None) == "trace-42.a:b"]
    access = [rec for rec in mine if rec.name == "irfix.access"]
    frame = [rec for rec in mine if rec.getMessage().startswith("frame f.png: ok")]
    assert len(access) == 1 and access[0].fields["route"] == "/localize"  # type: ignore[attr-defined]
    assert len(frame) == 1 and frame[0].thread != access[0].thread  # logged in the thread pool
    other = client.get("/health")
    generated = other.headers["x-request-id"]
    assert re.fullmatch(r"[0-9a-f]{32}", generated)
    assert {getattr(rec, "request_id", None) for rec in caplog.records
            if rec.name == "irfix.access" and "/health" in rec.getMessage()} == {generated}
    assert request_id_from([]) != request_id_from([])


@pytest.mark.parametrize("bad", ["has space", "x" * 129, "<script>", "a/b", "é"])
def test_an_insane_request_id_is_replaced(client: TestClient, bad: str) -> None:
    r = client.get("/health", headers={"X-Request-ID": bad.encode("utf-8")})
    assert re.fullmatch(r"[0-9a-f]{32}", r.headers["x-request-id"])


def test_problem_bodies_carry_the_request_id(client: TestClient, world: dict[str, Any],
                                             tmp_path: Path) -> None:
    def boom() -> None:
        raise RuntimeError("bug in /usr/lib/secret/path.py line 42")

    client.app.add_api_route("/boom", boom)  # type: ignore[attr-defined]
    for method, path, status in (("GET", "/jobs/nope", 404), ("GET", "/nowhere", 404),
                                 ("POST", "/flights/bad%20id/frames", 422),
                                 ("GET", "/boom", 500)):
        r = client.request(method, path, headers={"X-Request-ID": f"rid-{status}"})
        is_problem(r, status)
        assert r.json()["request_id"] == r.headers["x-request-id"] == f"rid-{status}", path
        if status == 500:  # library internals stay in the log, not in the answer
            assert "secret" not in r.text and "server log" in r.json()["detail"]
    r = client.post("/localize", data={"lat": "95", "lon": "0"},
                    files={"frame": ("f.png", frame_png(world, 480, 400))})
    is_problem(r, 422)
    assert r.json()["request_id"] == r.headers["x-request-id"]
    settings = Settings(caches=(world["cache"],), db=tmp_path / "k.sqlite", model="sift",
                        api_keys=(KEY,))  # type: ignore[arg-type]
    with TestClient(create_app(settings)) as c:
        r = c.get("/ready", headers={"X-Request-ID": "rid-401"})
        is_problem(r, 401)
        assert r.json()["request_id"] == r.headers["x-request-id"] == "rid-401"


def test_metrics_route_templates_and_fix_counts(client: TestClient,
                                                world: dict[str, Any]) -> None:
    for i in range(3):
        client.get(f"/jobs/job-{i}")
        client.get(f"/trajectory/flight-{i}")
    before = samples(client)
    assert localize(client, world).json()["status"] == "ok"
    noise = np.random.default_rng(0).integers(0, 255, (208, 256), dtype=np.uint8)
    import cv2

    nm = localize(client, world, frame=cv2.imencode(".png", noise)[1].tobytes()).json()
    after = samples(client)
    assert after[("irfix_fixes_total", "status=ok")] == before.get(
        ("irfix_fixes_total", "status=ok"), 0) + 1
    assert after[("irfix_fixes_total", f"status={nm['status']}")] == before.get(
        ("irfix_fixes_total", f"status={nm['status']}"), 0) + 1
    assert nm["status"] == "no_match"
    count = after[("irfix_http_request_duration_seconds_count", "method=GET,route=/jobs/{job_id}")]
    assert count == 3
    assert after[("irfix_http_request_duration_seconds_bucket",
                  "le=+Inf,method=POST,route=/localize")] == 2
    assert after[("irfix_http_requests_total",
                  "method=GET,route=/trajectory/{flight},status=404")] == 3
    labels = " ".join(lab for _, lab in after)
    assert "job-0" not in labels and "flight-1" not in labels  # raw paths never become labels
    assert after[("irfix_localize_in_flight", "")] == 0
    assert after[("irfix_localize_duration_seconds_count", "")] == 2
    assert after[("irfix_jobs", "state=queued")] == 0


def test_metrics_job_states_and_pending_frames(client: TestClient,
                                               world: dict[str, Any]) -> None:
    frames = path_frames(world, 3)
    r = client.post("/flights/m1/frames",
                    files=[("files", (n, d, "image/png")) for n, _, _, d in frames],
                    data={"lat": str(frames[0][1]), "lon": str(frames[0][2])})
    assert r.status_code == 202
    during = samples(client)
    queued_or_running = during[("irfix_jobs", "state=queued")] + during[
        ("irfix_jobs", "state=running")]
    assert queued_or_running + during[("irfix_jobs", "state=done")] == 1
    assert 0 <= during[("irfix_job_frames_pending", "")] <= 3
    assert wait_job(client, r.json()["job_id"])["state"] == "done"
    done = samples(client)
    assert done[("irfix_jobs", "state=done")] == 1 and done[("irfix_job_frames_pending", "")] == 0
    fixes = sum(v for (name, _), v in done.items() if name == "irfix_fixes_total")
    assert fixes == 3  # job frames are counted too


def test_metrics_needs_the_key_unless_public(world: dict[str, Any], tmp_path: Path) -> None:
    base = {"caches": (world["cache"],), "db": tmp_path / "db.sqlite", "model": "sift",
            "api_keys": (KEY,)}
    with TestClient(create_app(Settings(**base))) as c:  # type: ignore[arg-type]
        is_problem(c.get("/metrics"), 401)
        assert ("irfix_http_requests_total",
                "method=GET,route=/metrics,status=401") in samples(c, {"X-API-Key": KEY})
    with TestClient(create_app(Settings(**base, metrics_public=True))) as c:  # type: ignore[arg-type]
        assert c.get("/metrics").status_code == 200
        is_problem(c.get("/references"), 401)


def test_json_log_lines(world: dict[str, Any], tmp_path: Path) -> None:
    """A real server with ``log_format=json``: every line a JSON object with the request id."""
    stream = io.StringIO()
    handler = logging.StreamHandler(stream)  # a plain stream handler, like the CLI's
    root = logging.getLogger()
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.DEBUG)
    try:
        settings = Settings(caches=(world["cache"],), db=tmp_path / "db.sqlite", model="sift",
                            log_format="json")
        with LiveServer(create_app(settings)) as srv, httpx.Client(base_url=srv.url) as c:
            lat, lon = latlon(world, 480, 400)
            r = c.post("/localize", headers={"X-Request-ID": "json-1"},
                       files={"frame": ("f.png", frame_png(world, 480, 400), "image/png")},
                       data={"lat": str(lat), "lon": str(lon), "heading_deg": "0"})
            assert r.status_code == 200 and r.headers["x-request-id"] == "json-1"
            c.get("/jobs/x", headers={"X-Request-ID": "json-2"})
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
    lines = [json.loads(line) for line in stream.getvalue().splitlines() if line.strip()]
    assert lines and all({"ts", "level", "logger", "message", "request_id"} <= set(x)
                         for x in lines)
    one = [x for x in lines if x["request_id"] == "json-1"]
    assert {x["logger"] for x in one} >= {"irfix.access", "service.api.observability"}
    access = next(x for x in one if x["logger"] == "irfix.access")
    assert access["route"] == "/localize" and access["status"] == 200 and access["key_name"] is None
    assert any(x["request_id"] == "json-2" and x.get("status") == 404 for x in lines)
    assert any(x["request_id"] == "-" for x in lines)  # start-up lines: no request


def test_configure_logging_leaves_harness_handlers_alone() -> None:
    logger = logging.getLogger("irfix.test.configure")
    plain, sub = logging.StreamHandler(io.StringIO()), logging.FileHandler(  # a subclass
        "/dev/null", delay=True)
    logger.handlers = [plain, sub]
    try:
        assert configure_logging("json", [logger]) == 1
        assert isinstance(plain.formatter, JsonFormatter) and sub.formatter is None
        configure_logging("text", [logger])
        assert "[%(request_id)s]" in str(plain.formatter._fmt)  # type: ignore[union-attr]
    finally:
        logger.handlers = []



def measure(n: int = 20000) -> dict[str, float]:
    """Overhead figures for docs/RELIABILITY.md §5–6 (``python -m tests.test_reliability_ops``):
    median µs per request of the request-id/metrics and API-key middleware around a no-op ASGI
    app (the real app's routes for the template lookup, 10 keys), of one key check among 100
    keys (hit on the first, on the last, a miss) and of one /metrics exposition."""
    import asyncio
    import statistics
    import tempfile
    import time

    from service.api.observability import RequestObservability
    from service.api.security import ApiKeyAuth, KeyRing, parse_key

    logging.getLogger("service.api.security").setLevel(logging.ERROR)
    logging.getLogger("irfix.access").setLevel(logging.WARNING)

    async def noop(scope: Any, receive: Any, send: Any) -> None:
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b""})

    async def sink(message: Any) -> None:
        return None

    def scope(path: str, key: str | None) -> dict[str, Any]:
        headers = [(b"x-api-key", key.encode())] if key else []
        return {"type": "http", "method": "GET", "path": path, "root_path": "",
                "headers": headers, "query_string": b""}

    def median_us(fn: Any, reps: int) -> float:
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return round(statistics.median(times) * 1e6, 2)

    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        keys = tuple(f"k{i}={'k' * 20}{i:03d}" for i in range(10))
        app = create_app(Settings(db=Path(tmp) / "db.sqlite", model="sift", api_keys=keys))  # type: ignore[arg-type]
        ring = KeyRing(parse_key(k, "m") for k in keys)
        metrics = app.state.metrics
        stack = RequestObservability(ApiKeyAuth(noop, ring, frozenset({"/health"})), metrics,
                                     lambda: app.router.routes)
        loop = asyncio.new_event_loop()
        for label, asgi, sc in (
                ("noop_app", noop, scope("/jobs/abc", None)),
                ("middleware_with_key", stack, scope("/jobs/abc", "k" * 20 + "009")),
                ("middleware_public_path", stack, scope("/health", None)),
                ("middleware_refused_401", stack, scope("/jobs/abc", "wrong" * 5))):
            out[f"{label}_us"] = median_us(
                lambda a=asgi, s=sc: loop.run_until_complete(a(dict(s), sink, sink)), n)
        loop.close()
        out["metrics_exposition_us"] = median_us(metrics.exposition, n // 20)
    ring = KeyRing(parse_key(f"k{i}={'k' * 20}{i:03d}", "m") for i in range(100))
    for label, key in (("first", "k" * 20 + "000"), ("last", "k" * 20 + "099"),
                       ("miss", "x" * 23)):
        out[f"check_100_keys_{label}_us"] = median_us(lambda k=key: ring.authenticate(k), n)
    return out


if __name__ == "__main__":
    print(json.dumps(measure(), indent=1))
