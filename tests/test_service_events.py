"""The event log (``Store.events``) and ``GET /flights/{flight}/events`` (Server-Sent Events)
through a real uvicorn server: a batch's fixes and progress arrive live, and a client that
reconnects with ``Last-Event-ID`` gets exactly what it missed."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.api import create_app
from service.api.live import LiveServer
from service.settings import Settings
from service.store import NewFrame, Store
from tests.test_service_api import frame_png, latlon, world  # noqa: F401  (module fixture)


def fix(status: str = "ok", lat: float | None = 51.3, lon: float | None = 12.4) -> dict[str, Any]:
    return {"status": status, "reason": "", "lat": lat, "lon": lon, "sigma_m": 1.0}


def test_the_log_records_fixes_and_job_steps_in_order(tmp_path: Path) -> None:
    with Store(tmp_path / "db.sqlite") as store:
        assert store.last_seq() == 0 and store.latest_flight() is None
        store.put_fix("a", "f1", 10.0, fix())
        store.create_job("j1", "b", [NewFrame("g1", 11.0, None, b"x"),
                                     NewFrame("g2", 12.0, None, b"y")], {})
        frames = list(store.pending_frames("j1"))
        store.set_job_state("j1", "running")
        store.complete_frame("j1", "b", frames[0], fix("no_match", None, None))
        assert not store.complete_frame("j1", "b", frames[0], fix())  # claimed once: no event
        every = store.events(None)
        assert [e.seq for e in every] == sorted({e.seq for e in every})
        assert [(e.flight_id, e.kind) for e in every] == [
            ("a", "fix"), ("b", "progress"), ("b", "progress"), ("b", "fix"), ("b", "progress")]
        assert every[0].data["frame_id"] == "f1" and every[0].data["t"] == 10.0
        assert every[3].data == {**store.fixes("b")[0]}  # the fix as GET /trajectory lists it
        assert [e.data["state"] for e in every if e.kind == "progress"] == [
            "queued", "running", "running"]
        assert every[-1].data == {"job_id": "j1", "state": "running", "done": 1, "total": 2,
                                  "progress": 0.5}
        assert [e.kind for e in store.events("b", after_seq=every[2].seq)] == ["fix", "progress"]
        assert store.events("b", limit=1)[0].seq == every[1].seq
        assert store.latest_flight() == "b" and store.last_seq() == every[-1].seq


def test_a_waiting_reader_wakes_on_a_write_and_times_out_without_one(tmp_path: Path) -> None:
    with Store(tmp_path / "db.sqlite") as store:
        t0 = time.monotonic()
        assert not store.wait_for_events(0, 0.3)
        assert time.monotonic() - t0 >= 0.29
        writer = threading.Timer(0.2, store.put_fix, ("a", "f1", 1.0, fix()))
        writer.start()
        t0 = time.monotonic()
        assert store.wait_for_events(0, 5.0)
        assert time.monotonic() - t0 < 1.0
        writer.join()


def test_another_process_writes_are_seen(tmp_path: Path) -> None:
    """Two Store objects on one file (two processes, or replicas) share one log."""
    with Store(tmp_path / "db.sqlite") as reader, Store(tmp_path / "db.sqlite") as writer:
        threading.Timer(0.1, writer.put_fix, ("a", "f1", 1.0, fix())).start()
        assert reader.wait_for_events(0, 5.0)
        assert reader.events("a")[0].data["frame_id"] == "f1"


def read_events(url: str, n: int, headers: dict[str, str] | None = None,
                timeout_s: float = 60.0) -> list[dict[str, Any]]:
    """The first ``n`` events of an SSE stream, parsed (id, event, data)."""
    out: list[dict[str, Any]] = []
    cur: dict[str, Any] = {}
    with httpx.stream("GET", url, headers=headers, timeout=timeout_s) as r:
        assert r.status_code == 200, r.read()
        assert r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if not line:
                if "event" in cur:
                    out.append(cur)
                    if len(out) == n:
                        return out
                cur = {}
                continue
            key, _, value = line.partition(": ")
            if key == "data":
                cur["data"] = json.loads(value)
            elif key in ("id", "event"):
                cur[key] = int(value) if key == "id" else value
    raise AssertionError(f"stream ended after {len(out)} of {n} events")


@pytest.fixture(scope="module")
def server(world: dict[str, Any], tmp_path_factory: pytest.TempPathFactory,  # noqa: F811
           ) -> Iterator[LiveServer]:
    db = tmp_path_factory.mktemp("events") / "db.sqlite"
    settings = Settings(caches=(world["cache"],), db=db, model="sift")
    with LiveServer(create_app(settings)) as live:
        yield live


def test_a_batch_streams_live_and_resumes_after_the_last_event_id(
        server: LiveServer, world: dict[str, Any]) -> None:  # noqa: F811
    lat, lon = latlon(world, 500, 400)
    url = f"{server.url}/flights/live-1/events"
    assert httpx.get(url).status_code == 404  # no such flight yet
    files = [("files", (f"f{i}.png", frame_png(world, 380 + 60 * i, 400), "image/png"))
             for i in range(3)]
    r = httpx.post(f"{server.url}/flights/live-1/frames", files=files,
                   data={"lat": str(lat), "lon": str(lon), "prior_sigma_m": "30"}, timeout=60)
    assert r.status_code == 202, r.text
    job = r.json()["job_id"]
    # queued, running, then a fix and a progress step per frame, then done
    events = read_events(url, 2 + 2 * 3 + 1)
    kinds = [e["event"] for e in events]
    assert kinds == ["progress", "progress", *["fix", "progress"] * 3, "progress"]
    assert [e["id"] for e in events] == sorted(e["id"] for e in events)
    fixes = [e["data"] for e in events if e["event"] == "fix"]
    assert {f["frame_id"] for f in fixes} == {"f0.png", "f1.png", "f2.png"}
    assert all(f["job_id"] == job and f["status"] for f in fixes)
    assert events[-1]["data"]["state"] == "done" and events[-1]["data"]["progress"] == 1.0
    stored = httpx.get(f"{server.url}/trajectory/live-1").json()["fixes"]
    assert sorted(f["frame_id"] for f in stored) == sorted(f["frame_id"] for f in fixes)
    # resume: Last-Event-ID (what EventSource sends) or ?after= give the events after it
    third = events[2]["id"]
    again = read_events(url, 2, headers={"Last-Event-ID": str(third)})
    assert [e["id"] for e in again] == [events[3]["id"], events[4]["id"]]
    assert read_events(f"{url}?after={third}", 1)[0]["id"] == events[3]["id"]
    # a single /localize of the flight arrives on a stream that is already open
    got: list[dict[str, Any]] = []
    reader = threading.Thread(target=lambda: got.extend(read_events(
        url, 1, headers={"Last-Event-ID": str(events[-1]["id"])}, timeout_s=30)))
    reader.start()
    time.sleep(0.5)
    r = httpx.post(f"{server.url}/localize", files={"frame": ("one.png", frame_png(
        world, 500, 400), "image/png")}, data={"lat": str(lat), "lon": str(lon),
        "flight_id": "live-1", "frame_id": "one"}, timeout=60)
    assert r.status_code == 200, r.text
    reader.join(30)
    assert [(e["event"], e["data"]["frame_id"]) for e in got] == [("fix", "one")]
    assert got[0]["data"]["lat"] == r.json()["lat"]


def test_a_bad_last_event_id_is_a_problem(server: LiveServer) -> None:
    r = httpx.get(f"{server.url}/flights/live-1/events", headers={"Last-Event-ID": "abc"})
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert "Last-Event-ID" in r.json()["detail"]
