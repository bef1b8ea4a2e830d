"""The service database on PostgreSQL (``IRFIX_DATABASE_URL``), shared by service replicas.

The same interface and guarantees as the SQLite ``service.store.Store`` (``ServiceStore``),
for several ``irfix serve`` processes on one database:

- every write is one transaction; a frame is completed by claiming it (``done 0 → 1`` under
  the row lock), so its fix is stored exactly once, whichever replica computes it;
- a replica runs a job only under its lease (``jobs.lease_owner`` / ``lease_until``, on the
  database's clock): the replica that accepts an upload holds it from the start, its runner
  renews it, and once a lease expires (the replica was SIGKILLed, lost its network …) another
  replica claims the job (``FOR UPDATE SKIP LOCKED``) and resumes from its pending frames;
- event ``seq`` values become visible in increasing order: a transaction takes the
  ``EVENTS_LOCK`` advisory lock just before it inserts its events and holds it until it has
  committed, so no event with a smaller ``seq`` can commit after one with a larger ``seq``.
  A reader that resumes after ``seq`` N therefore misses nothing (a sequence alone does not
  give this: two transactions may commit in the other order than they drew their numbers);
- ``wait_for_events`` wakes on ``LISTEN irfix_events`` (each event transaction notifies at
  commit), polling every ``EVENT_POLL_S`` as well;
- the schema is versioned (``schema_migrations``); migrations run under an advisory lock, so
  replicas that start at once apply each one exactly once.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any
from urllib.parse import urlsplit, urlunsplit

from service.errors import ConfigurationError, InvalidParameterError, StoreError
from service.store import (
    EVENT_POLL_S,
    EventKind,
    JobState,
    NewFrame,
    PendingFrame,
    SqlReads,
    scoped,
    unscoped,
    utc_now,
)

log = logging.getLogger(__name__)

SCHEMES = ("postgresql", "postgres")
POOL_SIZE = 4
"""Connections one store opens at most (plus one that listens for events)."""
CONNECT_TIMEOUT_S = 10
MIGRATION_LOCK = 0x1F1C_0001
"""Advisory lock keys (one namespace per database)."""
EVENTS_LOCK = 0x1F1C_0002
CHANNEL = "irfix_events"

MIGRATIONS: tuple[tuple[int, str], ...] = (
    (1, """
CREATE TABLE flights (id TEXT PRIMARY KEY, created_utc TEXT NOT NULL, owner TEXT);
CREATE TABLE fixes (
    flight_id TEXT NOT NULL REFERENCES flights(id), frame_id TEXT NOT NULL,
    t DOUBLE PRECISION NOT NULL, received_utc TEXT NOT NULL, job_id TEXT, status TEXT NOT NULL,
    lat DOUBLE PRECISION, lon DOUBLE PRECISION, result TEXT NOT NULL,
    PRIMARY KEY (flight_id, frame_id));
CREATE INDEX fixes_by_time ON fixes (flight_id, t);
CREATE INDEX fixes_by_job ON fixes (job_id);
CREATE TABLE jobs (
    id TEXT PRIMARY KEY, flight_id TEXT NOT NULL REFERENCES flights(id), state TEXT NOT NULL,
    total INTEGER NOT NULL, done INTEGER NOT NULL DEFAULT 0, created_utc TEXT NOT NULL,
    updated_utc TEXT NOT NULL, error TEXT, defaults TEXT NOT NULL, owner TEXT);
CREATE TABLE job_frames (
    job_id TEXT NOT NULL REFERENCES jobs(id), idx INTEGER NOT NULL, frame_id TEXT NOT NULL,
    t DOUBLE PRECISION NOT NULL, prior TEXT, data BYTEA, done INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (job_id, idx), UNIQUE (job_id, frame_id));
CREATE TABLE events (
    seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY, flight_id TEXT NOT NULL,
    kind TEXT NOT NULL, data TEXT NOT NULL, time_utc TEXT NOT NULL);
CREATE INDEX events_by_flight ON events (flight_id, seq);
"""),
    (2, """
ALTER TABLE jobs ADD COLUMN lease_owner TEXT, ADD COLUMN lease_until TIMESTAMPTZ;
CREATE INDEX jobs_unfinished ON jobs (created_utc) WHERE state IN ('queued', 'running');
"""),
)
"""(version, SQL): applied in order, each once, in the transaction that records it."""


def redacted(url: str) -> str:
    """The URL without its password (for messages and logs)."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    host = parts.hostname or ""
    netloc = f"{parts.username or ''}:***@{host}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit(parts._replace(netloc=netloc))


def check_url(url: str) -> str:
    """A ``postgresql://`` URL (``ConfigurationError`` naming the problem otherwise)."""
    scheme = urlsplit(url).scheme
    if scheme not in SCHEMES:
        raise ConfigurationError(f"database URL {redacted(url)[:120]!r}: scheme must be "
                                 f"postgresql://, not {scheme + '://' if scheme else 'none'}")
    return url


def _psycopg() -> Any:
    try:
        import psycopg
    except ImportError as exc:
        raise ConfigurationError("IRFIX_DATABASE_URL is a PostgreSQL URL but psycopg is not "
                                 "installed: pip install 'irfix[postgres]'") from exc
    return psycopg


class PgStore(SqlReads):
    """Thread-safe access to a PostgreSQL service database (a small pool of connections)."""

    shared = True
    PARAM = "%s"
    FRAME_ORDER = 'frame_id COLLATE "C"'

    def __init__(self, url: str, *, lease_s: float = 30.0, replica: str | None = None) -> None:
        self.url = check_url(url)
        self.lease_s = float(lease_s)
        self.replica = replica or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        """This process's name in ``jobs.lease_owner``."""
        self._pg = _psycopg()
        self._idle: list[Any] = []
        self._pool_lock = threading.Lock()
        self._slots = threading.BoundedSemaphore(POOL_SIZE)
        self._changed = threading.Condition()
        self._closed = threading.Event()
        self._listener: threading.Thread | None = None
        with self._conn() as conn:
            self._migrate(conn)

    @property
    def where(self) -> str:
        return redacted(self.url)

    def __enter__(self) -> PgStore:
        return self

    def close(self) -> None:
        self._closed.set()
        with self._pool_lock:
            idle, self._idle = self._idle, []
        for conn in idle:
            conn.close()
        if self._listener is not None:
            self._listener.join(5)

    # connections and transactions ----------------------------------------------------------

    def _connect(self) -> Any:
        try:
            return self._pg.connect(self.url, autocommit=True, connect_timeout=CONNECT_TIMEOUT_S)
        except self._pg.Error as exc:
            raise StoreError(f"{self.where}: cannot open the service database: "
                             f"{str(exc).strip()}") from exc

    @contextmanager
    def _conn(self) -> Iterator[Any]:
        """A pooled connection (autocommit; ``conn.transaction()`` for writes)."""
        if self._closed.is_set():
            raise StoreError(f"{self.where}: the service database is closed")
        self._slots.acquire()
        try:
            with self._pool_lock:
                conn = self._idle.pop() if self._idle else None
            if conn is None or conn.closed:
                conn = self._connect()
            try:
                yield conn
            finally:
                healthy = not conn.closed and conn.info.transaction_status == 0  # IDLE
                if healthy and not self._closed.is_set():
                    with self._pool_lock:
                        self._idle.append(conn)
                else:
                    conn.close()
        finally:
            self._slots.release()

    @contextmanager
    def _tx(self) -> Iterator[Any]:
        try:
            with self._conn() as conn, conn.transaction():
                yield conn
        except self._pg.Error as exc:
            raise StoreError(f"{self.where}: database write failed: "
                             f"{str(exc).strip()}") from exc
        with self._changed:
            self._changed.notify_all()

    def _query(self, sql: str, args: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        try:
            with self._conn() as conn:
                return list(conn.execute(sql, args).fetchall())
        except self._pg.Error as exc:
            raise StoreError(f"{self.where}: database read failed: "
                             f"{str(exc).strip()}") from exc

    def _migrate(self, conn: Any) -> None:
        """Apply the missing ``MIGRATIONS`` (under ``MIGRATION_LOCK``: replicas starting at
        once wait for each other, and the second finds nothing left to do)."""
        try:
            with conn.transaction():
                conn.execute("SELECT pg_advisory_xact_lock(%s)", (MIGRATION_LOCK,))
                conn.execute("CREATE TABLE IF NOT EXISTS schema_migrations ("
                             "version INTEGER PRIMARY KEY, applied_utc TEXT NOT NULL)")
                have = {r[0] for r in conn.execute("SELECT version FROM schema_migrations")}
                for version, sql in MIGRATIONS:
                    if version in have:
                        continue
                    conn.execute(sql)
                    conn.execute("INSERT INTO schema_migrations VALUES (%s, %s)",
                                 (version, utc_now()))
                    log.info("%s: schema migration %d applied", self.where, version)
        except self._pg.Error as exc:
            raise StoreError(f"{self.where}: cannot open the service database: "
                             f"{str(exc).strip()}") from exc

    @property
    def schema_version(self) -> int:
        return int(self._query("SELECT COALESCE(MAX(version), 0) FROM schema_migrations")[0][0])

    # the event log (writes) ----------------------------------------------------------------

    @staticmethod
    def _events(db: Any, events: Sequence[tuple[str, EventKind, dict[str, Any]]]) -> None:
        """Insert a transaction's events: its last statements, under ``EVENTS_LOCK`` (held
        to the commit), so ``seq`` order is commit order."""
        db.execute("SELECT pg_advisory_xact_lock(%s)", (EVENTS_LOCK,))
        now = utc_now()
        with db.cursor() as cur:
            cur.executemany("INSERT INTO events (flight_id, kind, data, time_utc) "
                            "VALUES (%s, %s, %s, %s)",
                            [(f, k, json.dumps(d, allow_nan=False), now) for f, k, d in events])
        db.execute("SELECT pg_notify(%s, '')", (CHANNEL,))

    @staticmethod
    def _progress(db: Any, job_id: str) -> tuple[str, EventKind, dict[str, Any]] | None:
        row = db.execute("SELECT flight_id, state, total, done FROM jobs WHERE id=%s",
                         (job_id,)).fetchone()
        if row is None:
            return None
        flight, state, total, done = row
        return flight, "progress", {"job_id": job_id, "state": state, "done": done,
                                    "total": total,
                                    "progress": round(done / total, 4) if total else 1.0}

    # flights and fixes ---------------------------------------------------------------------

    @staticmethod
    def _ensure_flight(db: Any, flight_id: str, owner: str | None = None) -> None:
        if owner is not None and flight_id != scoped(unscoped(flight_id), owner):
            raise InvalidParameterError(f"flight {flight_id!r} is not a flight id of key "
                                        f"{owner!r} (see store.scoped)")
        db.execute("INSERT INTO flights (id, created_utc, owner) VALUES (%s, %s, %s) "
                   "ON CONFLICT (id) DO NOTHING", (flight_id, utc_now(), owner))

    def put_fix(self, flight_id: str, frame_id: str, t: float, fix: dict[str, Any],
                job_id: str | None = None, owner: str | None = None) -> None:
        """Record (or replace) a frame's fix (in a flight of ``owner``, when given)."""
        with self._tx() as db:
            self._ensure_flight(db, flight_id, owner)
            self._events(db, [self._insert_fix(db, flight_id, frame_id, t, fix, job_id)])

    def update_fixes(self, flight_id: str, fixes: Sequence[dict[str, Any]]) -> None:
        """Rewrite stored fixes (by their ``frame_id``) with what the flight now knows of them
        (a confirmation after the fact), keeping when they were received; an event each."""
        with self._tx() as db:
            rewritten = [self._rewrite_fix(db, flight_id, fix) for fix in fixes]
            events: list[tuple[str, EventKind, dict[str, Any]]] = [
                (flight_id, "fix", data) for data in rewritten if data is not None]
            if events:
                self._events(db, events)

    @staticmethod
    def _insert_fix(db: Any, flight_id: str, frame_id: str, t: float, fix: dict[str, Any],
                    job_id: str | None) -> tuple[str, EventKind, dict[str, Any]]:
        """Store the fix; its event, for ``_events``."""
        now = utc_now()
        db.execute("INSERT INTO fixes VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s) "
                   "ON CONFLICT (flight_id, frame_id) DO UPDATE SET t=EXCLUDED.t, "
                   "received_utc=EXCLUDED.received_utc, job_id=EXCLUDED.job_id, "
                   "status=EXCLUDED.status, lat=EXCLUDED.lat, lon=EXCLUDED.lon, "
                   "result=EXCLUDED.result",
                   (flight_id, frame_id, t, now, job_id, fix["status"], fix.get("lat"),
                    fix.get("lon"), json.dumps(fix, allow_nan=False)))
        return flight_id, "fix", {**fix, "frame_id": frame_id, "t": t, "received_utc": now,
                                  "job_id": job_id}

    # jobs ----------------------------------------------------------------------------------

    def create_job(self, job_id: str, flight_id: str, frames: Sequence[NewFrame],
                   defaults: dict[str, Any], owner: str | None = None) -> None:
        """Store a job and all its frames in one transaction (owned by ``owner``), leased to
        this replica (its runner was handed the job; another takes it once the lease ends)."""
        now = utc_now()
        with self._tx() as db:
            self._ensure_flight(db, flight_id, owner)
            db.execute("INSERT INTO jobs (id, flight_id, state, total, done, created_utc, "
                       "updated_utc, error, defaults, owner, lease_owner, lease_until) "
                       "VALUES (%s, %s, 'queued', %s, 0, %s, %s, NULL, %s, %s, %s, "
                       "clock_timestamp() + make_interval(secs => %s))",
                       (job_id, flight_id, len(frames), now, now, json.dumps(defaults), owner,
                        self.replica, self.lease_s))
            with db.cursor() as cur:
                cur.executemany(
                    "INSERT INTO job_frames VALUES (%s, %s, %s, %s, %s, %s, 0)",
                    [(job_id, i, f.frame_id, f.t,
                      None if f.prior is None else json.dumps(f.prior), f.data)
                     for i, f in enumerate(frames)])
            self._events(db, [e for e in [self._progress(db, job_id)] if e])

    def job(self, job_id: str, owner: str | None = None) -> dict[str, Any] | None:
        """The job (None when unknown, or when ``owner`` is given and does not own it)."""
        sql = ("SELECT id, flight_id, state, total, done, created_utc, updated_utc, error, "
               "defaults FROM jobs WHERE id=%s")
        rows = (self._query(sql, (job_id,)) if owner is None else
                self._query(sql + " AND owner=%s", (job_id, owner)))
        if not rows:
            return None
        jid, flight, state, total, done, created, updated, error, defaults = rows[0]
        counts = self._query("SELECT status, COUNT(*) FROM fixes WHERE job_id=%s "
                             "GROUP BY status", (job_id,))
        return {"id": jid, "flight_id": flight, "state": state, "total": total, "done": done,
                "progress": round(done / total, 4) if total else 1.0,
                "statuses": {str(k): int(v) for k, v in counts},
                "created_utc": created, "updated_utc": updated, "error": error,
                "defaults": json.loads(defaults)}

    def pending_frames(self, job_id: str) -> Iterator[PendingFrame]:
        """The job's frames not yet done, in timestamp order, one at a time (bounded memory);
        a frame another replica completes meanwhile is skipped."""
        keys = self._query("SELECT idx FROM job_frames WHERE job_id=%s AND done=0 "
                           "ORDER BY t, idx", (job_id,))
        for (idx,) in keys:
            rows = self._query("SELECT frame_id, t, prior, data FROM job_frames "
                               "WHERE job_id=%s AND idx=%s AND done=0", (job_id, idx))
            if not rows:
                continue
            frame_id, t, prior, data = rows[0]
            yield PendingFrame(int(idx), frame_id, float(t),
                               None if prior is None else json.loads(prior), bytes(data))

    def complete_frame(self, job_id: str, flight_id: str, frame: PendingFrame,
                       fix: dict[str, Any]) -> bool:
        """Claim a job frame, record its fix, release its bytes and advance the job, atomically.
        False (and nothing written) when the frame was already done, by any replica."""
        with self._tx() as db:
            claimed = db.execute("UPDATE job_frames SET done=1, data=NULL "
                                 "WHERE job_id=%s AND idx=%s AND done=0", (job_id, frame.idx))
            if claimed.rowcount != 1:
                return False
            event = self._insert_fix(db, flight_id, frame.frame_id, frame.t, fix, job_id)
            db.execute("UPDATE jobs SET done=done+1, updated_utc=%s WHERE id=%s",
                       (utc_now(), job_id))
            self._events(db, [event, *[e for e in [self._progress(db, job_id)] if e]])
        return True

    def set_job_state(self, job_id: str, state: JobState, error: str | None = None) -> None:
        with self._tx() as db:
            db.execute("UPDATE jobs SET state=%s, error=%s, updated_utc=%s WHERE id=%s",
                       (state, error, utc_now(), job_id))
            self._events(db, [e for e in [self._progress(db, job_id)] if e])

    def unfinished_jobs(self) -> list[str]:
        """Jobs queued or running (on any replica), oldest first."""
        return [r[0] for r in self._query(
            "SELECT id FROM jobs WHERE state IN ('queued', 'running') "
            "ORDER BY created_utc, id")]

    # job leases ----------------------------------------------------------------------------

    _LEASE = "lease_owner=%s, lease_until=clock_timestamp() + make_interval(secs => %s)"
    _FREE = "(lease_owner IS NULL OR lease_until < clock_timestamp())"

    def claim_job(self, job_id: str) -> bool:
        """Take the lease of an unfinished job that is free, expired or already this
        replica's; False when another replica holds it or the job is finished."""
        with self._tx() as db:
            cur = db.execute(f"UPDATE jobs SET {self._LEASE} WHERE id=%s AND state IN "
                             f"('queued', 'running') AND ({self._FREE} OR lease_owner=%s)",
                             (self.replica, self.lease_s, job_id, self.replica))
            return bool(cur.rowcount == 1)

    def claim_next_job(self) -> str | None:
        """Lease the oldest unfinished job no live replica holds (queued and never taken,
        released at a graceful stop, or its replica's lease expired); None when there is
        none. Replicas polling at once skip each other's rows (``SKIP LOCKED``)."""
        with self._tx() as db:
            row = db.execute(
                f"UPDATE jobs SET {self._LEASE} WHERE id = (SELECT id FROM jobs WHERE state IN "
                f"('queued', 'running') AND {self._FREE} ORDER BY created_utc, id "
                "LIMIT 1 FOR UPDATE SKIP LOCKED) RETURNING id",
                (self.replica, self.lease_s)).fetchone()
        if row is not None:
            log.info("job %s claimed by replica %s", row[0], self.replica)
        return None if row is None else str(row[0])

    def renew_job(self, job_id: str) -> bool:
        """Extend this replica's lease (the heartbeat); False when it is no longer ours."""
        with self._tx() as db:
            cur = db.execute(f"UPDATE jobs SET {self._LEASE} WHERE id=%s AND lease_owner=%s",
                             (self.replica, self.lease_s, job_id, self.replica))
            return bool(cur.rowcount == 1)

    def release_job(self, job_id: str) -> None:
        """Give the lease up (a graceful stop: another replica may resume the job at once)."""
        with self._tx() as db:
            db.execute("UPDATE jobs SET lease_owner=NULL, lease_until=NULL "
                       "WHERE id=%s AND lease_owner=%s", (job_id, self.replica))

    def lease(self, job_id: str) -> tuple[str | None, float | None]:
        """(the replica holding the job's lease, seconds until it expires) — for operators
        and tests."""
        rows = self._query("SELECT lease_owner, EXTRACT(EPOCH FROM lease_until - "
                           "clock_timestamp()) FROM jobs WHERE id=%s", (job_id,))
        if not rows:
            return None, None
        owner, left = rows[0]
        return owner, None if left is None else float(left)

    # the event log (reads) -----------------------------------------------------------------

    def wait_for_events(self, after_seq: int, timeout_s: float) -> bool:
        """Block until an event after ``after_seq`` exists (True) or ``timeout_s`` passes
        (False). Any replica's commit wakes it (``LISTEN``), a poll every ``EVENT_POLL_S``
        covers a lost notification."""
        self._ensure_listener()
        deadline = time.monotonic() + max(timeout_s, 0.0)
        with self._changed:
            while self.last_seq() <= after_seq:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(min(left, EVENT_POLL_S))
        return True

    def _ensure_listener(self) -> None:
        with self._pool_lock:
            if self._listener is None:
                self._listener = threading.Thread(target=self._listen, daemon=True,
                                                  name="irfix-pg-listen")
                self._listener.start()

    def _listen(self) -> None:
        """Wake ``wait_for_events`` on each notification (reconnecting after errors)."""
        while not self._closed.is_set():
            try:
                with self._pg.connect(self.url, autocommit=True,
                                      connect_timeout=CONNECT_TIMEOUT_S) as conn:
                    conn.execute(f"LISTEN {CHANNEL}")
                    while not self._closed.is_set():
                        for _ in conn.notifies(timeout=EVENT_POLL_S):
                            with self._changed:
                                self._changed.notify_all()
            except self._pg.Error as exc:
                log.warning("%s: event listener: %s", self.where, str(exc).strip())
                self._closed.wait(EVENT_POLL_S)
