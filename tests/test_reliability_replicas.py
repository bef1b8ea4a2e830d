"""Service replicas on one PostgreSQL database, with real processes: two ``irfix serve``
(real uvicorn) on a throwaway PostgreSQL server and one read-only tile cache; the replica
running a flight job is SIGKILLed and the other one finishes it.

Guarantees (docs/RELIABILITY.md §3, docs/DEPLOYMENT.md): every frame's fix exactly once, the
event log consistent (strictly increasing ``seq``, one fix event per frame, progress never
back), per-key flights served by either replica, the cache untouched; a bad
``IRFIX_DATABASE_URL`` stops ``irfix serve`` at start-up with exit status 2.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from lab.commands.load import build_reference
from lab.drivers.failover import KEY_NAME, cache_digest, replicas, run_trial
from lab.drivers.postgres import PostgresCluster
from tests.conftest_pg import new_database, running_cluster

psycopg = pytest.importorskip("psycopg")
pytest.importorskip("httpx")

N_FRAMES = 40
LEASE_S = 2.0


@pytest.fixture(scope="module")
def pg_cluster() -> Iterator[PostgresCluster]:
    yield from running_cluster()


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The synthetic reference of ``irfix-lab load`` (UTM 33N, 0.5 m), indexed with SIFT."""
    cache, grey = build_reference(tmp_path_factory.mktemp("replicas"))
    return {"cache": cache, "grey": grey}


def rows(url: str, sql: str, args: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    with psycopg.connect(url) as conn:
        return list(conn.execute(sql, args).fetchall())


def test_sigkill_of_the_replica_running_a_job_another_finishes_it(
        world: dict[str, Any], pg_cluster: PostgresCluster, tmp_path: Path) -> None:
    url = new_database(pg_cluster)
    digest = cache_digest(world["cache"])
    with replicas(world["cache"], url, tmp_path, LEASE_S) as (a, b):
        result = run_trial(0, a, b, url, world["grey"], N_FRAMES, kill_after=3)
        assert b.stop() == 0, b.log_tail()
    assert result.problems == () and result.events_ok, result
    assert 3 <= result.done_at_kill < N_FRAMES, result
    assert result.lost == 0 and result.duplicated == 0, result
    assert result.takeover_s <= LEASE_S + 3.0, result  # B's fixes: lease expiry + poll + frame
    # independently of the driver, from the database
    (job_id, state, done, total, lease), = rows(
        url, "SELECT id, state, done, total, lease_owner FROM jobs")
    assert (state, done, total, lease) == ("done", N_FRAMES, N_FRAMES, None)
    frames = rows(url, "SELECT frame_id, COUNT(*) FROM fixes WHERE job_id=%s GROUP BY frame_id",
                  (job_id,))
    assert sorted(f for f, _ in frames) == [f"f{i:03d}.png" for i in range(N_FRAMES)]
    assert rows(url, "SELECT COUNT(*) FROM job_frames WHERE job_id=%s AND (done=0 OR data IS "
                     "NOT NULL)", (job_id,)) == [(0,)]
    fix_events = rows(url, "SELECT data::json->>'frame_id' FROM events WHERE kind='fix' AND "
                           "flight_id=%s ORDER BY seq", (f"{KEY_NAME}/failover-00",))
    assert len(fix_events) == len({f for f, in fix_events}) == N_FRAMES
    assert cache_digest(world["cache"]) == digest  # the shared cache stayed read-only


def serve(world: dict[str, Any], tmp_path: Path, url: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("IRFIX_")}
    return subprocess.run([sys.executable, "-m", "service.cli", "serve", "--cache",
                           str(world["cache"]), "--model", "sift", "--db",
                           str(tmp_path / "unused.sqlite"), "--port", "0"],
                          capture_output=True, text=True, timeout=120,
                          env={**env, "IRFIX_DATABASE_URL": url},
                          cwd=Path(__file__).resolve().parents[1])


@pytest.mark.parametrize(("url", "message"), [
    ("mysql://u:s3cret@localhost/irfix", "scheme must be postgresql://"),
    ("postgresql://u:s3cret@127.0.0.1:{closed}/irfix", "cannot open the service database"),
])
def test_a_bad_database_url_stops_serve_with_exit_2(world: dict[str, Any], tmp_path: Path,
                                                    pg_cluster: PostgresCluster, url: str,
                                                    message: str) -> None:
    out = serve(world, tmp_path, url.format(closed=pg_cluster.port + 1))
    assert out.returncode == 2, out.stderr[-3000:]
    assert message in out.stderr and "s3cret" not in out.stderr + out.stdout
    assert not (tmp_path / "unused.sqlite").exists()  # no fallback to SQLite
