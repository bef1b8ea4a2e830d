"""The PostgreSQL service database (``service.pgstore``) on a real, throwaway server: the
SQLite store's behaviour, migrations under concurrent start-up, commit-ordered event ``seq``,
job leases, and two job runners sharing one database."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from lab.drivers.postgres import PostgresCluster
from service.errors import ConfigurationError, InvalidParameterError, StoreError
from service.jobs import JobRunner
from service.pgstore import MIGRATIONS, PgStore, redacted
from service.store import NewFrame, scoped
from tests.conftest_pg import new_database, running_cluster

psycopg = pytest.importorskip("psycopg")


@pytest.fixture(scope="module")
def pg_cluster() -> Iterator[PostgresCluster]:
    yield from running_cluster()


@pytest.fixture
def pg_url(pg_cluster: PostgresCluster) -> str:
    return new_database(pg_cluster)


def rows(url: str, sql: str, args: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    with psycopg.connect(url) as conn:
        return list(conn.execute(sql, args).fetchall())


def test_fixes_jobs_and_restart_as_with_sqlite(pg_url: str) -> None:
    frames = [NewFrame(f"x{i}", float(10 - i), None, b"data%d" % i) for i in range(3)]
    with PgStore(pg_url) as store:
        store.put_fix("f1", "b", 20.0, {"status": "ok", "lat": 1.0, "lon": 2.0})
        store.put_fix("f1", "a", 10.0, {"status": "no_match"})
        assert [f["frame_id"] for f in store.fixes("f1")] == ["a", "b"]
        assert [f["frame_id"] for f in store.recent_fixes("f1", 15.0)] == ["a"]
        assert [f["frame_id"] for f in store.recent_fixes("f1", 99.0, limit=1)] == ["b"]
        assert store.flight_exists("f1") and not store.flight_exists("f2")
        store.create_job("j1", "fl", frames, {"lat": 1.0})
        with pytest.raises(StoreError):  # duplicate job id: nothing of it is written
            store.create_job("j1", "fl", frames[:1], {})
        assert rows(pg_url, "SELECT COUNT(*) FROM job_frames") == [(3,)]
        pending = list(store.pending_frames("j1"))
        assert [p.frame_id for p in pending] == ["x2", "x1", "x0"]  # timestamp order
        assert store.existing_frames("fl", ["x1", "zz"]) == ["x1"]
        store.set_job_state("j1", "running")
        assert store.complete_frame("j1", "fl", pending[0], {"status": "ok", "lat": 1.0,
                                                             "lon": 2.0})
        assert not store.complete_frame("j1", "fl", pending[0], {"status": "ok"})
        before = store.fixes("f1")[0]
        seq = store.last_seq()
        store.update_fixes("f1", [{"frame_id": "a", "status": "ok", "lat": 1.0, "lon": 2.0},
                                  {"frame_id": "never", "status": "ok"}])
        assert store.fixes("f1")[0]["status"] == "ok"
        assert store.fixes("f1")[0]["received_utc"] == before["received_utc"]
        assert [(e.data["frame_id"], e.data["status"]) for e in store.events("f1", seq)] == \
            [("a", "ok")]
    with PgStore(pg_url) as store:  # "crash" and restart
        assert store.unfinished_jobs() == ["j1"]
        job = store.job("j1")
        assert job is not None and job["done"] == 1 and job["statuses"] == {"ok": 1}
        assert job["progress"] == pytest.approx(1 / 3, abs=1e-3)
        assert [p.frame_id for p in store.pending_frames("j1")] == ["x1", "x0"]
        assert store.job("nope") is None
        assert len(store.fixes("f1")) == 2
        assert store.job_stats() == ({"running": 1}, 2)
        assert rows(pg_url, "SELECT data IS NULL FROM job_frames WHERE frame_id='x2'") == \
            [(True,)]


def test_flights_are_scoped_per_key(pg_url: str) -> None:
    with PgStore(pg_url) as store:
        store.put_fix(scoped("f", "alice"), "a", 1.0, {"status": "ok"}, owner="alice")
        with pytest.raises(InvalidParameterError, match="not a flight id of key"):
            store.put_fix("bob/f", "a", 1.0, {"status": "ok"}, owner="alice")
        store.create_job("j", scoped("f", "bob"), [NewFrame("a", 1.0, None, b"x")], {},
                         owner="bob")
        assert store.flights() == ["alice/f", "bob/f"]
        assert store.flight_exists("alice/f", "alice") and not store.flight_exists("alice/f",
                                                                                   "bob")
        assert store.job("j", "alice") is None and store.job("j", "bob") is not None


def test_bad_urls_are_refused_without_the_password(pg_cluster: PostgresCluster) -> None:
    with pytest.raises(ConfigurationError, match="scheme must be postgresql") as bad:
        PgStore("mysql://u:s3cret@h/db")
    assert "s3cret" not in str(bad.value)
    closed = f"postgresql://u:s3cret@127.0.0.1:{pg_cluster.port + 1}/db"  # nothing listens
    with pytest.raises(StoreError, match="cannot open the service database") as down:
        PgStore(closed)
    assert "s3cret" not in str(down.value) and redacted(closed) in str(down.value)


def test_replicas_starting_at_once_apply_each_migration_once(pg_url: str) -> None:
    stores: list[PgStore] = []
    errors: list[BaseException] = []
    barrier = threading.Barrier(6)

    def start() -> None:
        barrier.wait()
        try:
            stores.append(PgStore(pg_url))
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=start) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors and len(stores) == 6
    assert rows(pg_url, "SELECT version FROM schema_migrations ORDER BY version") == \
        [(v,) for v, _ in MIGRATIONS]
    assert all(s.schema_version == MIGRATIONS[-1][0] for s in stores)
    for s in stores:
        s.close()


def test_a_reader_resuming_after_seq_misses_no_event(pg_url: str) -> None:
    """Writers on separate connections commit events concurrently while a reader follows the
    log by ``after_seq`` only: it sees every event, in strictly increasing order."""
    writers, per_writer = 6, 60
    stores = [PgStore(pg_url) for _ in range(writers + 1)]
    reader, seen = stores[-1], []
    done = threading.Event()

    def write(w: int) -> None:
        for i in range(per_writer):
            stores[w].put_fix(f"fl{w}", f"{i:03d}", float(i), {"status": "ok"})

    def follow() -> None:
        last = 0
        while True:
            finished = done.is_set()  # read before the batch: the last batch sees all
            for event in reader.events(None, last, 50):
                seen.append(event.seq)
                last = event.seq
            if finished:
                return

    threads = [threading.Thread(target=write, args=(w,)) for w in range(writers)]
    tail = threading.Thread(target=follow)
    tail.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    done.set()
    tail.join(60)
    stored = [r[0] for r in rows(pg_url, "SELECT seq FROM events ORDER BY seq")]
    assert len(stored) == writers * per_writer
    assert seen == stored  # nothing skipped, nothing twice, strictly increasing
    for s in stores:
        s.close()


def test_wait_for_events_wakes_on_another_replicas_commit(pg_url: str) -> None:
    with PgStore(pg_url) as a, PgStore(pg_url) as b:
        assert not b.wait_for_events(0, 0.2)
        threading.Timer(0.3, a.put_fix, ("f", "x", 1.0, {"status": "ok"})).start()
        t0 = time.monotonic()
        assert b.wait_for_events(0, 10.0)
        assert time.monotonic() - t0 < 2.0


def test_a_lease_keeps_other_replicas_off_until_it_expires(pg_url: str) -> None:
    with PgStore(pg_url, lease_s=0.6, replica="a") as a, \
            PgStore(pg_url, lease_s=0.6, replica="b") as b:
        a.create_job("j", "fl", [NewFrame(f"x{i}", float(i), None, b"x") for i in range(3)], {})
        assert a.lease("j")[0] == "a"  # the accepting replica holds it from the start
        assert b.claim_next_job() is None and not b.claim_job("j")
        assert a.renew_job("j") and a.claim_job("j")
        time.sleep(0.8)  # a stops renewing (killed)
        assert b.claim_next_job() == "j" and b.lease("j")[0] == "b"
        assert not a.renew_job("j") and not a.claim_job("j")
        frame = next(iter(a.pending_frames("j")))  # a was computing this frame …
        assert b.complete_frame("j", "fl", frame, {"status": "ok", "by": "b"})
        assert not a.complete_frame("j", "fl", frame, {"status": "ok", "by": "a"})  # … too late
        assert [f["by"] for f in b.fixes("fl")] == ["b"]
        b.release_job("j")
        assert a.claim_next_job() == "j"  # released: no wait for the lease
        a.set_job_state("j", "done")
        a.release_job("j")
        assert b.claim_next_job() is None and not b.claim_job("j")  # finished jobs stay done


def test_two_runners_share_the_jobs_and_store_each_fix_once(pg_url: str) -> None:
    """Jobs accepted by replica a; a is slow, so b takes over the ones whose lease (taken at
    upload) expires before a gets to them. Every frame ends with exactly one fix."""
    n_jobs, n_frames = 6, 8
    ran: dict[str, list[str]] = {"a": [], "b": []}

    def localize(name: str, delay: float) -> Any:
        def fn(data: bytes, frame: str, prior: Any, extra: dict[str, Any]) -> dict[str, Any]:
            ran[name].append(frame)
            time.sleep(delay)  # a stand-in for the engine's time per frame (test only)
            return {**extra, "status": "ok", "lat": prior.lat, "lon": prior.lon,
                    "replica": name}
        return fn

    with PgStore(pg_url, lease_s=0.8, replica="a") as a, \
            PgStore(pg_url, lease_s=0.8, replica="b") as b:
        ra = JobRunner(a, localize("a", 0.05), poll_s=0.1, odometry=None)
        rb = JobRunner(b, localize("b", 0.01), poll_s=0.1, odometry=None)
        for j in range(n_jobs):
            a.create_job(f"j{j}", f"fl{j}", [
                NewFrame(f"j{j}f{i}", float(i), {"lat": 1.0, "lon": 2.0}, b"x")
                for i in range(n_frames)], {})
        ra.start()
        rb.start()
        for j in range(n_jobs):
            ra.submit(f"j{j}")
        deadline = time.monotonic() + 60
        while a.unfinished_jobs() and time.monotonic() < deadline:
            time.sleep(0.05)
        ra.stop()
        rb.stop()
        assert a.unfinished_jobs() == []
        for j in range(n_jobs):
            job = a.job(f"j{j}")
            assert job is not None and job["state"] == "done", job
            assert job["done"] == n_frames and job["statuses"] == {"ok": n_frames}
            assert [f["frame_id"] for f in a.fixes(f"fl{j}")] == \
                [f"j{j}f{i}" for i in range(n_frames)]
        assert ran["a"] and ran["b"], ran  # both replicas worked
        fix_events = rows(pg_url, "SELECT data::json->>'frame_id' FROM events "
                                  "WHERE kind='fix'")
        assert len(fix_events) == len({r[0] for r in fix_events}) == n_jobs * n_frames
        assert rows(pg_url, "SELECT COUNT(*) FROM jobs WHERE lease_owner IS NOT NULL") == [(0,)]
