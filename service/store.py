"""The service database: flights, fixes and jobs in one SQLite file in WAL mode.

Every write is one transaction, so a crash leaves either all or nothing of it: a batch upload
(job + all its frames) is one transaction, and each processed frame (its fix, the frame marked
done, its bytes released, the job's counter) is another. A restarted server finds unfinished
jobs with ``unfinished_jobs`` and resumes them from their pending frames. Completing a frame
claims it first (``done=0 → 1``), so a frame is never recorded twice, even by two workers.
``synchronous=FULL``: a commit (the 202 of an upload, a stored fix) is on disk before the
answer, so a power cut loses nothing acknowledged either.

``ServiceStore`` is the interface the service uses; ``service.pgstore.PgStore`` implements it
on PostgreSQL for replicas sharing one database (``IRFIX_DATABASE_URL``, docs/DEPLOYMENT.md).
"""

from __future__ import annotations

import json
import logging
import math
import re
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, Protocol

from service.errors import InvalidParameterError, StoreError

log = logging.getLogger(__name__)

FLIGHT_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
JobState = Literal["queued", "running", "done", "failed"]
EventKind = Literal["fix", "progress"]
EVENT_POLL_S = 0.5
"""``wait_for_events`` looks at the database at least this often (another process's writes)."""
TRACK_FIELDS = ("covariance_m", "heading_deg", "odometry", "telemetry", "prior", "prior_source")
"""The fields of a stored fix that the trajectory reads (``service.trajectory.observations``)."""

_SCHEMA = """
CREATE TABLE IF NOT EXISTS flights (
    id TEXT PRIMARY KEY, created_utc TEXT NOT NULL
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS fixes (
    flight_id TEXT NOT NULL REFERENCES flights(id), frame_id TEXT NOT NULL,
    t REAL NOT NULL, received_utc TEXT NOT NULL, job_id TEXT, status TEXT NOT NULL,
    lat REAL, lon REAL, result TEXT NOT NULL,
    PRIMARY KEY (flight_id, frame_id)
) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS fixes_by_time ON fixes (flight_id, t);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, flight_id TEXT NOT NULL REFERENCES flights(id), state TEXT NOT NULL,
    total INTEGER NOT NULL, done INTEGER NOT NULL DEFAULT 0, created_utc TEXT NOT NULL,
    updated_utc TEXT NOT NULL, error TEXT, defaults TEXT NOT NULL
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS job_frames (
    job_id TEXT NOT NULL REFERENCES jobs(id), idx INTEGER NOT NULL, frame_id TEXT NOT NULL,
    t REAL NOT NULL, prior TEXT, data BLOB, done INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (job_id, idx)
) WITHOUT ROWID;
CREATE UNIQUE INDEX IF NOT EXISTS job_frames_by_name ON job_frames (job_id, frame_id);
CREATE TABLE IF NOT EXISTS events (
    seq INTEGER PRIMARY KEY AUTOINCREMENT, flight_id TEXT NOT NULL, kind TEXT NOT NULL,
    data TEXT NOT NULL, time_utc TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS events_by_flight ON events (flight_id, seq);
"""


# Additive migrations, applied to new and existing database files alike: (table, column, type).
# ``owner`` is the name of the API key that created a flight or job (NULL: no keys configured).
_COLUMNS = (("flights", "owner", "TEXT"), ("jobs", "owner", "TEXT"))


def _migrate(db: sqlite3.Connection) -> None:
    _add_columns(db)
    _scope_owned_flights(db)


def _scope_owned_flights(db: sqlite3.Connection) -> None:
    """Give the owned flights of an older database their key-scoped ids (``scoped``)."""
    old = db.execute("SELECT id, owner FROM flights WHERE owner IS NOT NULL AND "
                     "instr(id, ?) = 0", (OWNER_SEP,)).fetchall()
    if not old:
        return
    db.execute("BEGIN IMMEDIATE")
    try:
        db.execute("PRAGMA defer_foreign_keys=ON")
        for flight, owner in old:
            new = scoped(flight, owner)
            for table in ("fixes", "jobs", "events"):
                db.execute(f"UPDATE {table} SET flight_id=? WHERE flight_id=?", (new, flight))
            db.execute("UPDATE flights SET id=? WHERE id=?", (new, flight))
        db.execute("COMMIT")
    except BaseException:
        db.execute("ROLLBACK")
        raise
    log.info("%d owned flight(s) moved to key-scoped ids", len(old))


def _add_columns(db: sqlite3.Connection) -> None:
    for table, column, kind in _COLUMNS:
        have = {r[1] for r in db.execute(f"PRAGMA table_info({table})")}
        if column not in have:
            try:
                db.execute(f"ALTER TABLE {table} ADD COLUMN {column} {kind}")
            except sqlite3.OperationalError:  # another process added it in the meantime
                if column not in {r[1] for r in db.execute(f"PRAGMA table_info({table})")}:
                    raise


OWNER_SEP = "/"
"""Between a key's name and its flight id in a stored flight id: each API key has its own
flight ids (``/`` is in neither a flight id nor a key name)."""


def scoped(flight_id: str, owner: str | None) -> str:
    """The stored id of an API key's flight (the flight id itself on a server without keys)."""
    return flight_id if owner is None else f"{owner}{OWNER_SEP}{flight_id}"


def unscoped(stored_id: str) -> str:
    """The flight id its key knows from a stored id."""
    return stored_id.rpartition(OWNER_SEP)[2]


def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def check_flight_id(flight_id: str) -> str:
    """A flight id is 1–64 characters of letters, digits, '.', '_' or '-'."""
    if not FLIGHT_ID.fullmatch(flight_id):
        raise InvalidParameterError(
            f"flight id {flight_id[:80]!r} must be 1–64 letters, digits, '.', '_' or '-'")
    return flight_id


@dataclass(frozen=True)
class PendingFrame:
    """A frame of a job still to be localized."""

    idx: int
    frame_id: str
    t: float
    prior: dict[str, Any] | None
    data: bytes


@dataclass(frozen=True)
class NewFrame:
    """A frame of a batch upload, before it is stored."""

    frame_id: str
    t: float
    prior: dict[str, Any] | None
    data: bytes


@dataclass(frozen=True)
class Event:
    """One entry of the event log: a frame's fix was stored (``fix``: the fix as
    ``Store.fixes`` gives it) or a job moved (``progress``: job_id, state, done, total,
    progress). ``seq`` increases strictly over the whole database, so a reader resumes after
    the last one it saw."""

    seq: int
    flight_id: str
    kind: EventKind
    data: dict[str, Any]
    time_utc: str


class ServiceStore(Protocol):
    """What the service needs of its database: ``Store`` (SQLite, one process) and
    ``service.pgstore.PgStore`` (PostgreSQL, shared by replicas) both provide it.

    Job leases: ``shared`` stores may be used by several replicas at once, so a replica runs a
    job only while it holds the job's lease (``claim_job`` / ``claim_next_job``, kept alive by
    ``renew_job``); a lease that is not renewed expires and another replica takes the job over.
    A store that is not ``shared`` belongs to one process: its claims always succeed and
    ``unfinished_jobs`` at start-up is the whole recovery."""

    shared: bool
    lease_s: float
    """How long a job claim lasts without ``renew_job`` (s)."""

    def __enter__(self) -> ServiceStore: ...
    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None: ...
    def close(self) -> None: ...
    def flight_exists(self, flight_id: str, owner: str | None = None) -> bool: ...
    def flights(self) -> list[str]: ...
    def put_fix(self, flight_id: str, frame_id: str, t: float, fix: dict[str, Any],
                job_id: str | None = None, owner: str | None = None) -> None: ...
    def update_fixes(self, flight_id: str, fixes: Sequence[dict[str, Any]]) -> None: ...
    def existing_frames(self, flight_id: str, frame_ids: Sequence[str]) -> list[str]: ...
    def fixes(self, flight_id: str) -> list[dict[str, Any]]: ...
    def recent_fixes(self, flight_id: str, before_t: float, limit: int = 50,
                     ) -> list[dict[str, Any]]: ...
    def create_job(self, job_id: str, flight_id: str, frames: Sequence[NewFrame],
                   defaults: dict[str, Any], owner: str | None = None) -> None: ...
    def job(self, job_id: str, owner: str | None = None) -> dict[str, Any] | None: ...
    def pending_frames(self, job_id: str) -> Iterator[PendingFrame]: ...
    def complete_frame(self, job_id: str, flight_id: str, frame: PendingFrame,
                       fix: dict[str, Any]) -> bool: ...
    def set_job_state(self, job_id: str, state: JobState, error: str | None = None) -> None: ...
    def unfinished_jobs(self) -> list[str]: ...
    def claim_job(self, job_id: str) -> bool: ...
    def claim_next_job(self) -> str | None: ...
    def renew_job(self, job_id: str) -> bool: ...
    def release_job(self, job_id: str) -> None: ...
    def job_stats(self) -> tuple[dict[str, int], int]: ...
    def events(self, flight_id: str | None, after_seq: int = 0, limit: int = 1000,
               ) -> list[Event]: ...
    def last_seq(self) -> int: ...
    def latest_flight(self) -> str | None: ...
    def wait_for_events(self, after_seq: int, timeout_s: float) -> bool: ...


class SqlReads:
    """The reads both stores share, written once: a subclass gives ``_query`` and its
    driver's parameter marker ``PARAM`` (``?`` for sqlite3, ``%s`` for psycopg)."""

    PARAM = "?"
    FRAME_ORDER = "frame_id"
    """How frame ids sort after the time: byte order in both (PostgreSQL needs ``COLLATE``)."""

    def _query(self, sql: str, args: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        raise NotImplementedError

    def _rewrite_fix(self, db: Any, flight_id: str, fix: dict[str, Any],
                     ) -> dict[str, Any] | None:
        """``update_fixes``' statement for one fix on connection ``db``: the fix's event data
        (its arrival time kept), or None when the flight has no such frame."""
        q = self.PARAM
        row = db.execute(f"UPDATE fixes SET status={q}, lat={q}, lon={q}, result={q} "
                         f"WHERE flight_id={q} AND frame_id={q} "
                         f"RETURNING t, received_utc, job_id",
                         (fix["status"], fix.get("lat"), fix.get("lon"),
                          json.dumps(fix, allow_nan=False), flight_id,
                          str(fix["frame_id"]))).fetchone()
        if row is None:
            return None
        return {**fix, "t": row[0], "received_utc": row[1], "job_id": row[2]}

    def close(self) -> None:
        raise NotImplementedError

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def flight_exists(self, flight_id: str, owner: str | None = None) -> bool:
        """Whether the stored flight id exists (and, given an owner, belongs to it)."""
        q = self.PARAM
        if owner is None:
            return bool(self._query(f"SELECT 1 FROM flights WHERE id={q}", (flight_id,)))
        return bool(self._query(f"SELECT 1 FROM flights WHERE id={q} AND owner={q}",
                                (flight_id, owner)))

    def flights(self) -> list[str]:
        return [r[0] for r in self._query("SELECT id FROM flights ORDER BY id")]

    def existing_frames(self, flight_id: str, frame_ids: Sequence[str]) -> list[str]:
        """Those of ``frame_ids`` that the flight already has: a fix, or a pending frame of one
        of its unfinished jobs."""
        q = self.PARAM
        wanted = set(frame_ids)
        rows = self._query(f"SELECT frame_id FROM fixes WHERE flight_id={q} UNION "
                           "SELECT f.frame_id FROM job_frames f JOIN jobs j ON j.id=f.job_id "
                           f"WHERE j.flight_id={q} AND f.done=0", (flight_id, flight_id))
        return sorted(r[0] for r in rows if r[0] in wanted)

    def fixes(self, flight_id: str) -> list[dict[str, Any]]:
        """A flight's fixes in timestamp order (whatever order they arrived in)."""
        rows = self._query("SELECT frame_id, t, received_utc, job_id, result FROM fixes "
                           f"WHERE flight_id={self.PARAM} ORDER BY t, {self.FRAME_ORDER}",
                           (flight_id,))
        return [{**json.loads(result), "frame_id": frame_id, "t": t, "received_utc": received,
                 "job_id": job_id} for frame_id, t, received, job_id, result in rows]

    def recent_fixes(self, flight_id: str, before_t: float, limit: int = 50,
                     ) -> list[dict[str, Any]]:
        """The last ``limit`` fixes of a flight at or before ``before_t``, in time order (what
        the motion model needs to carry the track forward; bounded work per frame)."""
        q = self.PARAM
        rows = self._query("SELECT frame_id, t, status, lat, lon, result FROM fixes "
                           f"WHERE flight_id={q} AND t<={q} "
                           f"ORDER BY t DESC, {self.FRAME_ORDER} DESC LIMIT {q}",
                           (flight_id, before_t, limit))
        out = []
        for frame_id, t, status, lat, lon, result in reversed(rows):
            fix = json.loads(result)
            out.append({"frame_id": frame_id, "t": t, "status": status, "lat": lat, "lon": lon,
                        **{k: fix.get(k) for k in TRACK_FIELDS}})
        return out

    def job_stats(self) -> tuple[dict[str, int], int]:
        """({state: number of jobs}, frames of queued/running jobs not yet done) for metrics."""
        states = {str(k): int(v) for k, v in
                  self._query("SELECT state, COUNT(*) FROM jobs GROUP BY state")}
        pending = self._query("SELECT COALESCE(SUM(total - done), 0) FROM jobs "
                              "WHERE state IN ('queued', 'running')")
        return states, int(pending[0][0])

    def events(self, flight_id: str | None, after_seq: int = 0, limit: int = 1000,
               ) -> list[Event]:
        """Events after ``after_seq`` in order, of one flight (or of all, for ``None``)."""
        q = self.PARAM
        sql = f"SELECT seq, flight_id, kind, data, time_utc FROM events WHERE seq>{q}"
        args: list[Any] = [after_seq]
        if flight_id is not None:
            sql += f" AND flight_id={q}"
            args.append(flight_id)
        rows = self._query(sql + f" ORDER BY seq LIMIT {q}", [*args, max(int(limit), 1)])
        return [Event(int(seq), flight, kind, json.loads(data), when)
                for seq, flight, kind, data, when in rows]

    def last_seq(self) -> int:
        """The newest event's ``seq`` (0 when there is none)."""
        return int(self._query("SELECT COALESCE(MAX(seq), 0) FROM events")[0][0])

    def latest_flight(self) -> str | None:
        """The flight of the newest fix event (None before any fix)."""
        rows = self._query("SELECT flight_id FROM events WHERE kind='fix' "
                           "ORDER BY seq DESC LIMIT 1")
        return str(rows[0][0]) if rows else None


class Store(SqlReads):
    """Thread-safe access to the service database (one connection behind a lock)."""

    shared = False
    """One process owns an SQLite database file (``ServiceStore``): its claims never end."""
    lease_s = math.inf

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.path, isolation_level=None,
                                       check_same_thread=False, timeout=30.0)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute("PRAGMA foreign_keys=ON")
            self._db.executescript(_SCHEMA)
            _migrate(self._db)
        except (sqlite3.Error, OSError) as exc:
            raise StoreError(f"{self.path}: cannot open the service database: {exc}") from exc
        self._lock = threading.RLock()
        self._changed = threading.Condition()

    def __enter__(self) -> Store:
        return self

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @property
    def journal_mode(self) -> str:
        with self._lock:
            return str(self._db.execute("PRAGMA journal_mode").fetchone()[0])

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    yield self._db
                except BaseException:
                    self._db.execute("ROLLBACK")
                    raise
                self._db.execute("COMMIT")
            except sqlite3.Error as exc:
                raise StoreError(f"{self.path}: database write failed: {exc}") from exc
        with self._changed:
            self._changed.notify_all()

    def _query(self, sql: str, args: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        with self._lock:
            try:
                return self._db.execute(sql, args).fetchall()
            except sqlite3.Error as exc:
                raise StoreError(f"{self.path}: database read failed: {exc}") from exc

    # flights and fixes ---------------------------------------------------------------------

    @staticmethod
    def _ensure_flight(db: sqlite3.Connection, flight_id: str, owner: str | None = None,
                       ) -> None:
        if owner is not None and flight_id != scoped(unscoped(flight_id), owner):
            raise InvalidParameterError(f"flight {flight_id!r} is not a flight id of key "
                                        f"{owner!r} (see store.scoped)")
        db.execute("INSERT OR IGNORE INTO flights (id, created_utc, owner) VALUES (?, ?, ?)",
                   (flight_id, utc_now(), owner))

    def put_fix(self, flight_id: str, frame_id: str, t: float, fix: dict[str, Any],
                job_id: str | None = None, owner: str | None = None) -> None:
        """Record (or replace) a frame's fix (in a flight of ``owner``, when given)."""
        with self._tx() as db:
            self._ensure_flight(db, flight_id, owner)
            self._insert_fix(db, flight_id, frame_id, t, fix, job_id)

    def update_fixes(self, flight_id: str, fixes: Sequence[dict[str, Any]]) -> None:
        """Rewrite stored fixes (by their ``frame_id``) with what the flight now knows of them
        (a confirmation after the fact), keeping when they were received; an event each."""
        with self._tx() as db:
            for fix in fixes:
                data = self._rewrite_fix(db, flight_id, fix)
                if data is not None:
                    self._event(db, flight_id, "fix", data)

    @classmethod
    def _insert_fix(cls, db: sqlite3.Connection, flight_id: str, frame_id: str, t: float,
                    fix: dict[str, Any], job_id: str | None) -> None:
        now = utc_now()
        result = json.dumps(fix, allow_nan=False)
        db.execute("INSERT OR REPLACE INTO fixes VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                   (flight_id, frame_id, t, now, job_id, fix["status"], fix.get("lat"),
                    fix.get("lon"), result))
        cls._event(db, flight_id, "fix", {**fix, "frame_id": frame_id, "t": t,
                                          "received_utc": now, "job_id": job_id})

    @staticmethod
    def _event(db: sqlite3.Connection, flight_id: str, kind: EventKind,
               data: dict[str, Any]) -> None:
        db.execute("INSERT INTO events (flight_id, kind, data, time_utc) VALUES (?, ?, ?, ?)",
                   (flight_id, kind, json.dumps(data, allow_nan=False), utc_now()))

    @classmethod
    def _progress(cls, db: sqlite3.Connection, job_id: str) -> None:
        row = db.execute("SELECT flight_id, state, total, done FROM jobs WHERE id=?",
                         (job_id,)).fetchone()
        if row is not None:
            flight, state, total, done = row
            cls._event(db, flight, "progress", {
                "job_id": job_id, "state": state, "done": done, "total": total,
                "progress": round(done / total, 4) if total else 1.0})

    # jobs ----------------------------------------------------------------------------------

    def create_job(self, job_id: str, flight_id: str, frames: Sequence[NewFrame],
                   defaults: dict[str, Any], owner: str | None = None) -> None:
        """Store a job and all its frames in one transaction (owned by ``owner``)."""
        now = utc_now()
        with self._tx() as db:
            self._ensure_flight(db, flight_id, owner)
            db.execute("INSERT INTO jobs (id, flight_id, state, total, done, created_utc, "
                       "updated_utc, error, defaults, owner) "
                       "VALUES (?, ?, 'queued', ?, 0, ?, ?, NULL, ?, ?)",
                       (job_id, flight_id, len(frames), now, now, json.dumps(defaults), owner))
            db.executemany(
                "INSERT INTO job_frames VALUES (?, ?, ?, ?, ?, ?, 0)",
                [(job_id, i, f.frame_id, f.t, None if f.prior is None else json.dumps(f.prior),
                  f.data) for i, f in enumerate(frames)])
            self._progress(db, job_id)

    def job(self, job_id: str, owner: str | None = None) -> dict[str, Any] | None:
        """The job (None when unknown, or when ``owner`` is given and does not own it)."""
        sql = ("SELECT id, flight_id, state, total, done, created_utc, updated_utc, error, "
               "defaults FROM jobs WHERE id=?")
        rows = (self._query(sql, (job_id,)) if owner is None else
                self._query(sql + " AND owner=?", (job_id, owner)))
        if not rows:
            return None
        jid, flight, state, total, done, created, updated, error, defaults = rows[0]
        counts = dict(self._query("SELECT status, COUNT(*) FROM fixes WHERE job_id=? "
                                  "GROUP BY status", (job_id,)))
        return {"id": jid, "flight_id": flight, "state": state, "total": total, "done": done,
                "progress": round(done / total, 4) if total else 1.0,
                "statuses": {str(k): int(v) for k, v in counts.items()},
                "created_utc": created, "updated_utc": updated, "error": error,
                "defaults": json.loads(defaults)}

    def pending_frames(self, job_id: str) -> Iterator[PendingFrame]:
        """The job's frames not yet done, in timestamp order, one at a time (bounded memory)."""
        keys = self._query("SELECT idx FROM job_frames WHERE job_id=? AND done=0 "
                           "ORDER BY t, idx", (job_id,))
        for (idx,) in keys:
            rows = self._query("SELECT frame_id, t, prior, data FROM job_frames "
                               "WHERE job_id=? AND idx=?", (job_id, idx))
            frame_id, t, prior, data = rows[0]
            yield PendingFrame(int(idx), frame_id, float(t),
                               None if prior is None else json.loads(prior), bytes(data))

    def complete_frame(self, job_id: str, flight_id: str, frame: PendingFrame,
                       fix: dict[str, Any]) -> bool:
        """Claim a job frame, record its fix, release its bytes and advance the job, atomically.
        False (and nothing written) when the frame was already done."""
        with self._tx() as db:
            claimed = db.execute("UPDATE job_frames SET done=1, data=NULL "
                                 "WHERE job_id=? AND idx=? AND done=0", (job_id, frame.idx))
            if claimed.rowcount != 1:
                return False
            self._insert_fix(db, flight_id, frame.frame_id, frame.t, fix, job_id)
            db.execute("UPDATE jobs SET done=done+1, updated_utc=? WHERE id=?",
                       (utc_now(), job_id))
            self._progress(db, job_id)
        return True

    def set_job_state(self, job_id: str, state: JobState, error: str | None = None) -> None:
        with self._tx() as db:
            db.execute("UPDATE jobs SET state=?, error=?, updated_utc=? WHERE id=?",
                       (state, error, utc_now(), job_id))
            self._progress(db, job_id)

    def unfinished_jobs(self) -> list[str]:
        """Jobs queued or interrupted while running, oldest first."""
        return [r[0] for r in self._query(
            "SELECT id FROM jobs WHERE state IN ('queued', 'running') ORDER BY created_utc")]

    def claim_job(self, job_id: str) -> bool:
        """Always True: this process is the only one running the file's jobs."""
        return True

    def claim_next_job(self) -> str | None:
        """None: ``unfinished_jobs`` at start-up found every job there is to resume."""
        return None

    def renew_job(self, job_id: str) -> bool:
        return True

    def release_job(self, job_id: str) -> None:
        """Nothing to release (no leases in a one-process database)."""

    # the event log -------------------------------------------------------------------------

    def wait_for_events(self, after_seq: int, timeout_s: float) -> bool:
        """Block until an event after ``after_seq`` exists (True) or ``timeout_s`` passes
        (False). Writes of this process wake it at once, another process's within
        ``EVENT_POLL_S``."""
        deadline = time.monotonic() + max(timeout_s, 0.0)
        with self._changed:  # checked under the condition: no wake-up is lost
            while self.last_seq() <= after_seq:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(min(left, EVENT_POLL_S))
        return True
