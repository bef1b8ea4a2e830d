"""Crash safety with real processes: ``irfix serve`` SIGKILLed / SIGTERMed in the middle of a
flight job and restarted on the same database, ``irfix index`` SIGKILLed and rerun.

Guarantees (docs/RELIABILITY.md §3): every frame of an accepted upload is localized exactly
once (a committed fix is never redone, an uncommitted one is redone after the restart), the
database passes ``PRAGMA integrity_check``, SIGTERM exits 0 after the frame in flight commits,
and an interrupted index resumes to the same cache a clean build gives.
"""

from __future__ import annotations

import contextlib
import json
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from affine import Affine

from lab.commands.load import ServerProcess, build_reference
from lab.drivers.failover import flight_upload
from service.jobs import JobRunner
from service.store import NewFrame, Store
from tests.conftest_tiles import textured, write_geotiff
from tiles.extract import ExtractionSettings, SiftExtractor
from tiles.index import IndexSettings, build_index

httpx = pytest.importorskip("httpx")

N_FRAMES = 40
FRAME_PX = 256


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The synthetic reference of ``irfix-lab load`` (UTM 33N, 0.5 m), indexed with SIFT."""
    tmp = tmp_path_factory.mktemp("crash")
    cache, grey = build_reference(tmp)
    return {"cache": cache, "grey": grey}


def db_rows(db: Path, sql: str, args: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    with contextlib.closing(sqlite3.connect(db, timeout=30)) as conn:
        return conn.execute(sql, args).fetchall()


def integrity(db: Path) -> str:
    return "; ".join(str(r[0]) for r in db_rows(db, "PRAGMA integrity_check"))


def committed_fixes(db: Path, job_id: str) -> dict[str, tuple[str, str]]:
    """frame id → (received time, stored fix) of the job's committed fixes."""
    return {f: (r, res) for f, r, res in db_rows(
        db, "SELECT frame_id, received_utc, result FROM fixes WHERE job_id=?", (job_id,))}


@contextlib.contextmanager
def server(world: dict[str, Any], db: Path, log: Path) -> Iterator[ServerProcess]:
    proc = ServerProcess([world["cache"]], db, log).start()
    try:
        yield proc
    finally:
        if proc.proc is not None and proc.proc.poll() is None:
            proc.kill()


def start_job_and_interrupt(world: dict[str, Any], db: Path, log: Path,
                            sig: signal.Signals) -> tuple[str, int, float]:
    """Upload the flight, send ``sig`` once 3+ frames are done: (job id, exit status, seconds
    from the signal to the exit)."""
    with server(world, db, log) as proc, httpx.Client(base_url=proc.url, timeout=60) as http:
        r = http.post("/flights/crash/frames", files=flight_upload(world["grey"], N_FRAMES))
        assert r.status_code == 202, r.text
        job_id = r.json()["job_id"]
        deadline = time.monotonic() + 60
        while (job := http.get(f"/jobs/{job_id}").json())["done"] < 3:
            assert time.monotonic() < deadline, job
            time.sleep(0.02)
        assert job["done"] < N_FRAMES, f"job finished before the {sig.name}: {job}"
        t0 = time.monotonic()
        proc.signal(sig)
        status = proc.wait(30)
        return job_id, status, time.monotonic() - t0


def resume_and_check(world: dict[str, Any], db: Path, log: Path, job_id: str) -> dict[str, Any]:
    """Restart on the same database and check that every frame was localized exactly once."""
    before = committed_fixes(db, job_id)
    assert 3 <= len(before) < N_FRAMES
    assert db_rows(db, "SELECT done FROM jobs WHERE id=?", (job_id,))[0][0] == len(before)
    with server(world, db, log) as proc, httpx.Client(base_url=proc.url, timeout=60) as http:
        deadline = time.monotonic() + 120
        while (job := http.get(f"/jobs/{job_id}").json())["state"] not in ("done", "failed"):
            assert time.monotonic() < deadline, job
            time.sleep(0.1)
        traj = http.get("/trajectory/crash").json()
        assert proc.stop() == 0, proc.log_tail()
    assert job["state"] == "done" and job["done"] == job["total"] == N_FRAMES, job
    assert sum(job["statuses"].values()) == N_FRAMES
    ids = [f["frame_id"] for f in traj["fixes"]]
    assert ids == [f"f{i:03d}.png" for i in range(N_FRAMES)]  # once each, in timestamp order
    assert sum(f["status"] == "ok" for f in traj["fixes"]) >= N_FRAMES - 2
    after = committed_fixes(db, job_id)
    assert len(after) == N_FRAMES
    assert {k: after[k] for k in before} == before  # committed before the crash: not redone
    assert db_rows(db, "SELECT COUNT(*) FROM job_frames WHERE job_id=? AND (done=0 OR data IS "
                       "NOT NULL)", (job_id,)) == [(0,)]
    assert integrity(db) == "ok"
    return job


def test_sigkill_mid_job_loses_nothing_and_redoes_nothing(world: dict[str, Any],
                                                          tmp_path: Path) -> None:
    db, log = tmp_path / "service.sqlite", tmp_path / "serve.log"
    job_id, status, _ = start_job_and_interrupt(world, db, log, signal.SIGKILL)
    assert status == -signal.SIGKILL
    assert integrity(db) == "ok"  # straight after the kill (the WAL is replayed on open)
    assert db_rows(db, "SELECT state FROM jobs WHERE id=?", (job_id,)) == [("running",)]
    resume_and_check(world, db, log, job_id)


def test_sigterm_mid_job_commits_the_frame_in_flight_and_exits_0(world: dict[str, Any],
                                                                  tmp_path: Path) -> None:
    db, log = tmp_path / "service.sqlite", tmp_path / "serve.log"
    job_id, status, seconds = start_job_and_interrupt(world, db, log, signal.SIGTERM)
    assert status == 0, log.read_text()[-3000:]
    assert seconds < 10
    (state, done), = db_rows(db, "SELECT state, done FROM jobs WHERE id=?", (job_id,))
    assert state == "running" and done < N_FRAMES  # paused, to resume; not failed
    fixes = db_rows(db, "SELECT COUNT(*) FROM fixes WHERE job_id=?", (job_id,))[0][0]
    frames_done = db_rows(db, "SELECT COUNT(*) FROM job_frames WHERE job_id=? AND done=1",
                          (job_id,))[0][0]
    assert fixes == frames_done == done  # the frame in flight committed whole, or not at all
    assert "interrupted by shutdown" not in log.read_text()
    resume_and_check(world, db, log, job_id)


def test_a_frame_is_completed_once_even_by_two_workers(tmp_path: Path) -> None:
    with Store(tmp_path / "db.sqlite") as store:
        store.create_job("j", "fl", [NewFrame("a.png", 1.0, None, b"x"),
                                     NewFrame("b.png", 2.0, None, b"y")], {})
        first = next(iter(store.pending_frames("j")))  # both workers read the same frame
        second = next(iter(store.pending_frames("j")))
        fix = {"status": "no_match", "reason": "test"}
        assert store.complete_frame("j", "fl", first, {**fix, "worker": 1}) is True
        assert store.complete_frame("j", "fl", second, {**fix, "worker": 2}) is False
        job = store.job("j")
        assert job is not None and job["done"] == 1 and job["statuses"] == {"no_match": 1}
        assert [f["worker"] for f in store.fixes("fl")] == [1]
        assert [f.frame_id for f in store.pending_frames("j")] == ["b.png"]


def test_an_error_while_stopping_leaves_the_job_to_resume(tmp_path: Path) -> None:
    with Store(tmp_path / "db.sqlite") as store:
        store.create_job("j", "fl", [NewFrame("a.png", 1.0, {"lat": 1.0, "lon": 2.0}, b"x")],
                         {})

        def dies_in_shutdown(*_: Any) -> dict[str, Any]:
            runner.stop(timeout=0)  # shutdown starts while the frame is in flight …
            raise RuntimeError("database closed under the worker")  # … and it fails

        runner = JobRunner(store, dies_in_shutdown)
        runner.start()
        deadline = time.monotonic() + 10
        while runner.alive and time.monotonic() < deadline:
            time.sleep(0.01)
        job = store.job("j")
        assert not runner.alive and job is not None
        assert job["state"] == "running" and job["error"] is None and job["done"] == 0
        assert store.unfinished_jobs() == ["j"]


# --- irfix index -----------------------------------------------------------------------------


def index_cmd(tif: Path, cache: Path) -> list[str]:
    return [sys.executable, "-m", "service.cli", "index", str(tif), "--cache", str(cache),
            "--model", "sift", "--tile", "128", "--overlap", "16", "--max-keypoints", "512"]


def tile_rows(cache: Path) -> dict[tuple[int, int], tuple[Any, ...]]:
    (db,) = cache.glob("tiles-*.sqlite")
    return {(r[0], r[1]): r[2:] for r in db_rows(db, "SELECT * FROM tiles")}


def tiles_done(cache: Path) -> int:
    for db in cache.glob("tiles-*.sqlite"):
        with contextlib.suppress(sqlite3.Error):
            return int(db_rows(db, "SELECT COUNT(*) FROM tiles")[0][0])
    return 0


def info(cache: Path) -> str:
    out = subprocess.run([sys.executable, "-m", "service.cli", "index", "--info", str(cache)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_sigkill_during_index_then_rerun_gives_the_clean_cache(tmp_path: Path) -> None:
    data = textured(1500, 1800, 3, "uint8", seed=11)
    data[data == 0] = 1
    tif = write_geotiff(tmp_path / "big.tif", data, crs="EPSG:32633", nodata=0,
                        transform=Affine(0.5, 0, 600_000.0, 0, -0.5, 5_340_000.0))
    clean = tmp_path / "clean"
    total = len(build_index(tif, clean, SiftExtractor(), IndexSettings(
        tile_px=128, overlap_px=16, extraction=ExtractionSettings(max_keypoints=512)),
        ).manifest.grid)
    cache = tmp_path / "killed"
    proc = subprocess.Popen(index_cmd(tif, cache), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while tiles_done(cache) < 20:
        assert proc.poll() is None, "irfix index finished before it could be killed"
        assert time.monotonic() < deadline
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait(30) == -signal.SIGKILL
    assert "incomplete" in info(cache)
    assert 20 <= tiles_done(cache) < total

    rerun = subprocess.run(index_cmd(tif, cache), capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert "resumed" in rerun.stdout
    described = info(cache)
    assert "(complete)" in described and f"{total} done" in described, described
    killed_tiles, clean_tiles = tile_rows(cache), tile_rows(clean)
    assert len(killed_tiles) == total and killed_tiles.keys() == clean_tiles.keys()
    assert killed_tiles == clean_tiles  # same bounds, keypoints and descriptors, byte for byte
    manifest = json.loads((cache / "manifest.json").read_text())
    assert manifest["complete"] is True
    assert manifest["stats"] == {**json.loads((clean / "manifest.json").read_text())["stats"],
                                 "size_bytes": manifest["stats"]["size_bytes"]}
    (db,) = cache.glob("tiles-*.sqlite")
    assert integrity(db) == "ok"
