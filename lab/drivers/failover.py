"""Failover of service replicas on one PostgreSQL database (``irfix-lab bench failover``).

Two ``irfix serve`` child processes (real uvicorn) share one PostgreSQL database and one
read-only tile cache (the synthetic SIFT reference of ``irfix-lab load``), with an API key so
flights are key-scoped. Each trial uploads a flight to replica A, SIGKILLs A once some of its
frames are done, and waits for replica B to take the job over (A's lease expires) and finish
it; then it counts, from the database itself, frames lost (no fix) and duplicated (more than
one fix event), checks the event log (strictly increasing ``seq``, progress never going back,
the last one ``done``) and that B serves the whole trajectory. A is restarted for the next
trial, with the roles swapped.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import logging
import random
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from numpy.typing import NDArray

from lab.commands.load import ServerProcess, frame_png, pixel_latlon

log = logging.getLogger(__name__)

API_KEY = "failover-test-key-0123456789"
KEY_NAME = "ops"
FRAME_PX = 256


@dataclass(frozen=True)
class TrialResult:
    """One SIGKILL of the replica running a job."""

    trial: int
    frames: int
    done_at_kill: int  # fixes committed when A was killed
    lost: int  # frames without a fix
    duplicated: int  # fix events beyond one per frame
    takeover_s: float  # SIGKILL → the first fix committed by B
    finish_s: float  # SIGKILL → the job done
    events_ok: bool
    problems: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return self.lost == 0 and self.duplicated == 0 and self.events_ok and not self.problems


def flight_upload(grey: NDArray[np.uint8], frames: int,
                  ) -> list[tuple[str, tuple[str, bytes, str]]]:
    """``frames`` frames along a diagonal of the synthetic reference with JSON telemetry
    (priors ~10 m off), posted in reverse order (tests/test_reliability_crash.py uses it too)."""
    files, telemetry = [], []
    for i in range(frames):
        col, row = 180 + 16 * (i % 40), 180 + 11 * (i % 40)
        lat, lon = pixel_latlon(col + 14, row)
        name = f"f{i:03d}.png"
        files.append(("files", (name, frame_png(grey, col, row, FRAME_PX), "image/png")))
        telemetry.append({"file": name, "timestamp": 1_717_000_000 + i, "lat": lat, "lon": lon,
                          "prior_sigma_m": 30})
    files.reverse()
    files.append(("telemetry", ("telemetry.json", json.dumps(telemetry).encode(),
                                "application/json")))
    return files


def cache_digest(cache: Path) -> str:
    """SHA-256 over the cache's files (the replicas must not change it)."""
    h = hashlib.sha256()
    for path in sorted(p for p in cache.rglob("*") if p.is_file()):
        h.update(path.relative_to(cache).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()


class KeyedServer(ServerProcess):
    """``ServerProcess`` whose readiness probe presents the API key."""

    def _ready(self) -> bool:
        try:
            return httpx.get(self.url + "/ready", headers={"X-API-Key": API_KEY},
                             timeout=2).status_code == 200
        except httpx.HTTPError:
            return False


def replica(cache: Path, url: str, workdir: Path, name: str, lease_s: float) -> ServerProcess:
    env = {"IRFIX_DATABASE_URL": url, "IRFIX_JOB_LEASE_S": str(lease_s),
           "IRFIX_JOB_POLL_S": "0.2", "IRFIX_API_KEYS": json.dumps([f"{KEY_NAME}={API_KEY}"])}
    return KeyedServer([cache], workdir / f"unused-{name}.sqlite", workdir / f"{name}.log",
                       env=env)


@contextlib.contextmanager
def replicas(cache: Path, url: str, workdir: Path, lease_s: float,
             ) -> Iterator[list[ServerProcess]]:
    """Two started replicas (killed at the end, whatever state they are in)."""
    procs = [replica(cache, url, workdir, n, lease_s) for n in ("a", "b")]
    try:
        for p in procs:
            p.start(timeout_s=120)
        yield procs
    finally:
        for p in procs:
            if p.proc is not None and p.proc.poll() is None:
                p.kill()


def _client(proc: ServerProcess) -> httpx.Client:
    return httpx.Client(base_url=proc.url, timeout=60, headers={"X-API-Key": API_KEY})


def _wait(check: Any, timeout_s: float, what: str, poll_s: float = 0.02) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} within {timeout_s:g} s")
        time.sleep(poll_s)


def _utc(text: str) -> float:
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


def run_trial(trial: int, a: ServerProcess, b: ServerProcess, url: str,
              grey: NDArray[np.uint8], frames: int, kill_after: int,
              timeout_s: float = 180.0) -> TrialResult:
    """Upload to ``a``, SIGKILL it after ``kill_after`` fixes, let ``b`` finish; measure."""
    from service.pgstore import PgStore

    flight = f"failover-{trial:02d}"
    with _client(a) as ha:
        r = ha.post(f"/flights/{flight}/frames", files=flight_upload(grey, frames))
        if r.status_code != 202:
            raise RuntimeError(f"upload answered {r.status_code}: {r.text[:500]}")
        job_id = r.json()["job_id"]
        _wait(lambda: ha.get(f"/jobs/{job_id}").json()["done"] >= kill_after, timeout_s,
              f"{kill_after} frames done")
    problems: list[str] = []
    with PgStore(url) as store:
        holder, _ = store.lease(job_id)
        if holder is None or f":{a.pid}:" not in holder:
            problems.append(f"lease held by {holder}, not by replica A (pid {a.pid})")
        with _client(b) as hb:  # B serves the flight A accepted
            seen = hb.get(f"/jobs/{job_id}").json()
            if seen.get("id") != job_id:
                problems.append(f"B does not see the job: {seen}")
            killed_at = time.time()
            t0 = time.monotonic()
            a.signal(signal.SIGKILL)
            a.wait(30)
            done_at_kill = int(_rows(url, "SELECT COUNT(*) FROM fixes WHERE job_id=%s",
                                     (job_id,))[0][0])
            job = _wait(lambda: _finished(hb, job_id), timeout_s, "job finished by B", 0.05)
            finish_s = time.monotonic() - t0
            traj = hb.get(f"/trajectory/{flight}").json()
        if job["state"] != "done":
            problems.append(f"job {job['state']}: {job.get('error')}")
        ids = [f["frame_id"] for f in traj.get("fixes", [])]
        if ids != [f"f{i:03d}.png" for i in range(frames)]:
            problems.append(f"trajectory from B: {len(ids)} fixes, not each frame once in order")
        stored = f"{KEY_NAME}/{flight}"
        fixed = _rows(url, "SELECT frame_id, received_utc FROM fixes WHERE job_id=%s",
                      (job_id,))
        later = [_utc(r[1]) for r in fixed if _utc(r[1]) > killed_at]
        takeover_s = min(later) - killed_at if later else float("nan")
        fix_events = [e for e in store.events(stored, 0, 100_000) if e.kind == "fix"]
        names = [e.data["frame_id"] for e in fix_events]
        events_ok = _events_consistent(store, stored, frames, problems)
    lost = frames - len({r[0] for r in fixed} & {f"f{i:03d}.png" for i in range(frames)})
    return TrialResult(trial, frames, done_at_kill, lost, len(names) - len(set(names)),
                       round(takeover_s, 2), round(finish_s, 2), events_ok, tuple(problems))


def _finished(client: httpx.Client, job_id: str) -> dict[str, Any] | None:
    job: dict[str, Any] = client.get(f"/jobs/{job_id}").json()
    return job if job.get("state") in ("done", "failed") else None


def _rows(url: str, sql: str, args: tuple[Any, ...]) -> list[tuple[Any, ...]]:
    import psycopg

    with psycopg.connect(url) as conn:
        return list(conn.execute(sql, args).fetchall())


def _events_consistent(store: Any, flight: str, frames: int, problems: list[str]) -> bool:
    """Strictly increasing seq, one fix event per frame, progress never back, last done."""
    events = store.events(flight, 0, 100_000)
    seqs = [e.seq for e in events]
    progress = [e.data for e in events if e.kind == "progress"]
    checks = {
        "seq not strictly increasing": all(x < y for x, y in itertools.pairwise(seqs)),
        "progress went back": all(p["done"] <= q["done"]
                                  for p, q in itertools.pairwise(progress)),
        "last progress not done": bool(progress) and progress[-1]["state"] == "done"
        and progress[-1]["done"] == frames,
        "fix events ≠ frames": sum(e.kind == "fix" for e in events) == frames,
    }
    bad = [name for name, ok in checks.items() if not ok]
    problems.extend(bad)
    return not bad


def run_trials(cache: Path, grey: NDArray[np.uint8], url: str, workdir: Path, *,
               trials: int, frames: int, lease_s: float, seed: int = 0,
               ) -> list[TrialResult]:
    """``trials`` failovers on two replicas; the killed one restarts for the next trial."""
    rng = random.Random(seed)
    results = []
    with replicas(cache, url, workdir, lease_s) as procs:
        for trial in range(trials):
            a, b = procs[trial % 2], procs[(trial + 1) % 2]
            kill_after = rng.randint(2, max(frames // 2, 2))
            result = run_trial(trial, a, b, url, grey, frames, kill_after)
            log.warning("trial %d: %s", trial, result)
            results.append(result)
            if trial + 1 < trials:
                a.start(timeout_s=120)
    return results


def store_throughput(store: Any, threads: int, fixes: int) -> float:
    """Fixes per second ``store`` commits with ``threads`` writers in this process, each
    through ``complete_frame`` (claim, fix, job counter and two events in one transaction)."""
    import threading

    from service.store import NewFrame

    per = fixes // threads
    jobs = [f"tp{threads}-{w}" for w in range(threads)]
    for job in jobs:
        store.create_job(job, job, [NewFrame(f"{i:05d}", float(i), None, b"x")
                                    for i in range(per)], {})
    pending = {job: list(store.pending_frames(job)) for job in jobs}

    def write(job: str) -> None:
        for frame in pending[job]:
            store.complete_frame(job, job, frame, {"status": "ok", "lat": 1.0, "lon": 2.0})

    workers = [threading.Thread(target=write, args=(job,)) for job in jobs]
    t0 = time.perf_counter()
    for t in workers:
        t.start()
    for t in workers:
        t.join()
    return per * threads / (time.perf_counter() - t0)
