"""Concurrency and load on loopback: parallel clients posting frames of several flights out of
order, the inference concurrency bound, and load shedding (429 + Retry-After) when the wait
queue is full. The longer run is ``irfix-lab load`` (docs/RELIABILITY.md §4)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

import service.api.context as context_module
from lab.cli import main
from lab.commands.load import build_reference, load, multipart, synthetic_positions
from service.api import create_app
from service.api.limits import Admission, heavy_request
from service.api.live import LiveServer
from service.settings import Settings

httpx = pytest.importorskip("httpx")
uvicorn = pytest.importorskip("uvicorn")


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    cache, grey = build_reference(tmp_path_factory.mktemp("load"))
    return {"cache": cache, "grey": grey}


class Gauge:
    """Wraps the engine's ``localize``: the most calls ever running at once."""

    def __init__(self, inner: Any, delay_s: float = 0.0) -> None:
        self.inner, self.delay_s = inner, delay_s
        self.now = self.peak = self.calls = 0
        self.lock = threading.Lock()

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        with self.lock:
            self.now += 1
            self.calls += 1
            self.peak = max(self.peak, self.now)
        try:
            time.sleep(self.delay_s)
            return self.inner(*args, **kwargs)
        finally:
            with self.lock:
                self.now -= 1


@pytest.fixture
def live(world: dict[str, Any], tmp_path: Path, request: pytest.FixtureRequest,
         monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[LiveServer, Gauge]]:
    concurrency, max_queue, delay = request.param
    gauge = Gauge(context_module.localize, delay)
    monkeypatch.setattr(context_module, "localize", gauge)
    settings = Settings(caches=(world["cache"],), db=tmp_path / "db.sqlite", model="sift",
                        concurrency=concurrency, max_queue=max_queue)
    with LiveServer(create_app(settings)) as server:
        yield server, gauge


@pytest.mark.parametrize("live", [(2, 16, 0.0)], indirect=True)
def test_8_clients_4_flights_out_of_order(live: tuple[LiveServer, Gauge],
                                          world: dict[str, Any]) -> None:
    server, gauge = live
    clients, frames, flights = 8, 12, 4
    position = synthetic_positions(world["grey"], flights, 128, seed=1)
    result = load(server.url, clients, frames, flights, position, seed=1)
    assert result.statuses == {200: clients * frames}  # no 5xx, no 429, no transport error
    assert result.accepted == clients * frames and result.failed == 0
    assert result.checks == {"fixes": clients * frames, "lost": 0, "duplicated": 0,
                             "foreign": 0, "out_of_order": 0, "wrong_time": 0}
    assert result.ok
    assert result.fix_statuses.get("ok", 0) >= 0.9 * clients * frames, result.fix_statuses
    assert gauge.peak == 2 and gauge.calls == clients * frames  # the bound held, and was used
    with httpx.Client(base_url=server.url) as http:  # independently of the load module
        for k in range(flights):
            traj = http.get(f"/trajectory/{result.run_id}-{k}").json()
            ts = [f["t"] for f in traj["fixes"]]
            ids = [f["frame_id"] for f in traj["fixes"]]
            per_flight = clients * len(range(k, frames, flights))  # 3 per flight and client
            assert len(ids) == len(set(ids)) == per_flight
            assert ts == sorted(ts) and len(set(ts)) == len(ts)
            received = [f["received_utc"] for f in traj["fixes"]]
            assert received != sorted(received)  # they really arrived out of order


@pytest.mark.parametrize("live", [(1, 1, 1.0)], indirect=True)
def test_overload_is_refused_with_429_and_retry_after(live: tuple[LiveServer, Gauge],
                                                      world: dict[str, Any]) -> None:
    server, gauge = live
    (lat, lon), png = synthetic_positions(world["grey"], 1, 128, seed=2)(0, 0.5)
    n = 8
    gate = threading.Barrier(n)
    answers: list[Any] = [None] * n

    def post(i: int) -> None:
        body, ctype = multipart({"lat": repr(lat), "lon": repr(lon), "prior_sigma_m": "30",
                                 "flight_id": "busy", "frame_id": f"b{i}",
                                 "timestamp": str(1_717_000_000 + i)}, "frame", "f.png", png)
        with httpx.Client(base_url=server.url, timeout=60) as http:
            gate.wait()
            answers[i] = http.post("/localize", content=body, headers={"content-type": ctype})

    threads = [threading.Thread(target=post, args=(i,)) for i in range(n)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(60)
    accepted = [(i, r) for i, r in enumerate(answers) if r.status_code == 200]
    refused = [r for r in answers if r.status_code == 429]
    assert len(accepted) + len(refused) == n, [r.status_code for r in answers]
    assert 1 <= len(accepted) <= 2 < n - 2 <= len(refused)  # capacity = concurrency + max_queue
    for r in refused:
        assert r.headers["content-type"].startswith("application/problem+json")
        assert int(r.headers["retry-after"]) >= 1
        body = r.json()
        assert body["status"] == 429 and body["type"] == "urn:irfix:problem:overloaded"
        assert "max_queue 1" in body["detail"]
    assert all(r.json()["status"] == "ok" for _, r in accepted)
    assert gauge.peak == 1
    with httpx.Client(base_url=server.url, timeout=60) as http:
        fixes = http.get("/trajectory/busy").json()["fixes"]
        assert sorted(f["frame_id"] for f in fixes) == sorted(f"b{i}" for i, _ in accepted)
        assert http.get("/health").status_code == 200  # light routes are never refused
        body, ctype = multipart({"lat": repr(lat), "lon": repr(lon)}, "frame", "f.png", png)
        again = http.post("/localize", content=body, headers={"content-type": ctype})
        assert again.status_code == 200  # the queue drained: accepted again


def test_admission_counts_and_retry_after() -> None:
    adm = Admission(concurrency=2, max_queue=1)
    assert [adm.try_enter() for _ in range(4)] == [True, True, True, False]
    assert adm.active == 3 and adm.rejected == 1
    adm.leave(4.0)
    assert adm.try_enter() and not adm.try_enter()
    assert 1 <= adm.retry_after_s() <= 60
    assert heavy_request("POST", "/localize") and heavy_request("POST", "/flights/a/frames")
    assert not heavy_request("GET", "/trajectory/a") and not heavy_request("POST", "/flights/a")


def test_irfix_load_command(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["load", "--clients", "3", "--frames", "4", "--flights", "2"]) == 0
    out = capsys.readouterr().out
    assert "| 12 | 12 | 0 |" in out and "p95 ms" in out and "result: OK" in out
    assert "0 lost, 0 duplicated" in out and "exit status 0" in out
