"""Access control (docs/RELIABILITY.md §5): API keys, per-key ownership, CORS, opaque ids."""

from __future__ import annotations

import ast
import contextlib
import hmac
import inspect
import json
import logging
import sqlite3
import textwrap
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

import service.api.security as security
from service.api import create_app
from service.api.app import create_app as create_app_fn
from service.api.live import LiveServer
from service.api.observability import JsonFormatter
from service.api.security import KeyRing, parse_key, presented_key
from service.errors import ConfigurationError
from service.settings import Settings
from service.store import NewFrame, Store, scoped
from tests.test_service_api import frame_png, is_problem, latlon, path_frames, wait_job
from tests.test_service_api import world as world  # the module-scoped fixture

KEY_A = "alice-k3y-0123456789abcdef"
KEY_B = "bob-k3y-fedcba9876543210xyz"
WRONG = KEY_A[:-1] + "X"  # a near miss of a real key
A = {"X-API-Key": KEY_A}
B = {"Authorization": f"Bearer {KEY_B}"}


@pytest.fixture
def keyed(world: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
          ) -> Iterator[TestClient]:
    monkeypatch.setattr(security, "AUTH_FAILURE_LIMIT", 1000)  # these tests fail on purpose
    settings = Settings(caches=(world["cache"],), db=tmp_path / "db.sqlite", model="sift",
                        api_keys=(f"alice={KEY_A}", f"bob={KEY_B}"))  # type: ignore[arg-type]
    with TestClient(create_app(settings)) as c:
        yield c


def localize(c: TestClient, world: dict[str, Any], headers: dict[str, str],
             **form: str) -> Any:
    lat, lon = latlon(world, 480, 400)
    return c.post("/localize", headers=headers,
                  files={"frame": ("f.png", frame_png(world, 480, 400), "image/png")},
                  data={"lat": str(lat), "lon": str(lon), "heading_deg": "0", **form})


ROUTES = [("GET", "/ready"), ("GET", "/references"), ("GET", "/trajectory/x"),
          ("GET", "/jobs/x"), ("GET", "/metrics"), ("GET", "/openapi.json"), ("GET", "/docs"),
          ("POST", "/localize"), ("POST", "/flights/x/frames"), ("GET", "/nowhere"),
          ("GET", "/"), ("GET", "/viewer"), ("GET", "/redoc"), ("GET", "/tiles/0/0/0.png"),
          ("GET", "/static/viewer.js")]


def test_every_endpoint_but_health_needs_a_key(keyed: TestClient) -> None:
    assert keyed.get("/health").status_code == 200
    for method, path in ROUTES:
        for headers, invalid in (({}, False), ({"X-API-Key": WRONG}, True),
                                 ({"Authorization": f"Bearer {WRONG}"}, True),
                                 ({"Authorization": f"Basic {KEY_A}"}, False)):
            r = keyed.request(method, path, headers=headers)
            is_problem(r, 401, "API key")
            challenge = r.headers["www-authenticate"]
            assert challenge.startswith('Bearer realm="irfix"')
            assert ('error="invalid_token"' in challenge) is invalid
            assert r.json()["request_id"] == r.headers["x-request-id"]
        for headers in (A, B):
            assert keyed.request(method, path, headers=headers).status_code != 401, path


def test_a_key_sees_only_its_own_flights_and_jobs(keyed: TestClient,
                                                  world: dict[str, Any]) -> None:
    r = localize(keyed, world, A, flight_id="alice-f")
    assert r.status_code == 200 and r.json()["status"] == "ok", r.text
    fid = r.json()["frame_id"]
    frames = path_frames(world, 2)
    up = keyed.post("/flights/alice-batch/frames", headers=A,
                    files=[("files", (n, d, "image/png")) for n, _, _, d in frames],
                    data={"lat": str(frames[0][1]), "lon": str(frames[0][2])})
    assert up.status_code == 202, up.text
    job_id = up.json()["job_id"]
    keyed.headers.update(A)
    assert wait_job(keyed, job_id)["state"] == "done"
    keyed.headers.pop("X-API-Key")
    for path in ("/trajectory/alice-f", "/trajectory/alice-batch"):
        assert keyed.get(path, headers=A).status_code == 200
        theirs, unknown = keyed.get(path, headers=B), keyed.get("/trajectory/nobody", headers=B)
        is_problem(theirs, 404)  # exactly what an unknown flight gets: nothing to tell apart
        assert theirs.json()["type"] == unknown.json()["type"]
        assert theirs.json()["title"] == unknown.json()["title"]
    assert keyed.get(f"/jobs/{job_id}", headers=A).json()["id"] == job_id
    is_problem(keyed.get(f"/jobs/{job_id}", headers=B), 404)
    # flight ids are per key: bob's "alice-f" is his own flight, nothing of alice's is shown,
    # changed or refused (a 409 would tell him that the id exists)
    mine = localize(keyed, world, B, flight_id="alice-f", frame_id=fid)
    assert mine.status_code == 200, mine.text
    up = keyed.post("/flights/alice-f/frames", headers=B,
                    files=[("files", (n, d, "image/png")) for n, _, _, d in frames],
                    data={"lat": str(frames[0][1]), "lon": str(frames[0][2])})
    assert up.status_code == 202 and up.json()["flight_id"] == "alice-f", up.text
    keyed.headers.update(B)
    assert wait_job(keyed, up.json()["job_id"])["flight_id"] == "alice-f"
    keyed.headers.pop("X-API-Key", None)
    keyed.headers.pop("Authorization")
    assert [f["frame_id"] for f in keyed.get("/trajectory/alice-f", headers=A).json()[
        "fixes"]] == [fid]
    assert len(keyed.get("/trajectory/alice-f", headers=B).json()["fixes"]) == 1 + len(frames)
    is_problem(localize(keyed, world, A, flight_id="alice-f", frame_id=fid), 409, "already")
    store = keyed.app.state.ctx.store  # type: ignore[attr-defined]
    owners = dict(store._query("SELECT id, owner FROM flights"))
    assert owners == {"alice/alice-f": "alice", "alice/alice-batch": "alice",
                      "bob/alice-f": "bob"}
    assert KEY_A not in json.dumps(store._query("SELECT * FROM jobs"))


def test_failed_key_checks_are_counted_and_rate_limited_per_address(
        world: dict[str, Any], tmp_path: Path) -> None:
    settings = Settings(caches=(world["cache"],), db=tmp_path / "db.sqlite", model="sift",
                        api_keys=(f"alice={KEY_A}", f"bob={KEY_B}"))  # type: ignore[arg-type]
    app = create_app(settings)
    with TestClient(app) as guesser, TestClient(app, client=("10.0.0.9", 5000)) as other:
        assert guesser.get("/ready", headers=A).status_code == 200  # alice flies from here
        limit = security.AUTH_FAILURE_LIMIT
        for i in range(limit):
            is_problem(guesser.get("/ready", headers={"X-API-Key": WRONG + str(i)}), 401)
        for headers in ({"X-API-Key": WRONG}, {}, B):  # bob's key was not seen from here
            r = guesser.get("/ready", headers=headers)
            is_problem(r, 429, "failed API key checks", "retry in")
            assert 1 <= int(r.headers["retry-after"]) <= security.AUTH_WINDOW_S
            assert r.json()["type"] == "urn:irfix:problem:auth-rate-limited"
        assert guesser.get("/ready", headers=A).status_code == 200  # a known key still flies
        assert guesser.get("/health").status_code == 200  # public paths are not limited
        assert other.get("/ready", headers=B).status_code == 200  # another address is not
        is_problem(other.get("/ready"), 401)
        metrics = guesser.get("/metrics", headers=A).text
    assert f'irfix_auth_failures_total{{reason="unknown"}} {float(limit)}' in metrics
    assert 'irfix_auth_failures_total{reason="rate_limited"} 3.0' in metrics
    assert 'irfix_auth_failures_total{reason="missing"} 1.0' in metrics


def test_the_limiter_window_slides_and_memory_is_bounded() -> None:
    now = [0.0]
    lim = security.FailureLimiter(limit=3, window_s=10.0, clock=lambda: now[0], max_clients=2)
    for t in (0.0, 1.0, 2.0):
        now[0] = t
        assert lim.blocked_for_s("a") == 0.0
        lim.failed("a")
    assert lim.blocked_for_s("a") == pytest.approx(8.0)  # the first failure leaves at 10 s
    now[0] = 10.0
    assert lim.blocked_for_s("a") == 0.0
    lim.failed("a")
    assert lim.blocked_for_s("a") == pytest.approx(1.0)
    lim.failed("b")
    lim.failed("c")  # a third address: the least recently seen ("a") is forgotten
    assert lim.blocked_for_s("a") == 0.0
    lim.succeeded("c", "alice")
    assert lim.known("c", "alice") and not lim.known("c", "bob") and not lim.known("b", "alice")


def test_keys_compared_in_constant_time_against_all_keys(
        monkeypatch: pytest.MonkeyPatch) -> None:
    ring = KeyRing(parse_key(f"k{i}={'x' * 20}{i}", "test") for i in range(5))
    calls: list[tuple[int, int]] = []
    real = hmac.compare_digest

    def spy(a: bytes, b: bytes) -> bool:
        calls.append((len(a), len(b)))
        return real(a, b)

    monkeypatch.setattr(security.hmac, "compare_digest", spy)
    for presented, expect in ((f"{'x' * 20}0", "k0"), (f"{'x' * 20}4", "k4"), ("nope", None),
                              ("y" * 5000, None)):
        calls.clear()
        found = ring.authenticate(presented)
        assert (found.name if found else None) == expect
        assert calls == [(32, 32)] * 5  # every key, equal-length digests: no early exit


def test_keys_are_never_logged(keyed: TestClient, world: dict[str, Any],
                               caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    assert localize(keyed, world, A, flight_id="logged").status_code == 200
    assert keyed.get("/trajectory/logged", headers=B).status_code == 404
    assert keyed.get("/ready", headers={"X-API-Key": WRONG}).status_code == 401
    assert keyed.get("/ready", headers={"Authorization": f"Bearer {KEY_B}x"}).status_code == 401
    assert any("unknown API key" in r.getMessage() for r in caplog.records)
    assert any(getattr(r, "fields", {}).get("key_name") == "alice" for r in caplog.records)
    dumped = caplog.text + "".join(JsonFormatter().format(r) + repr(r.__dict__)
                                   for r in caplog.records)
    for secret in (KEY_A, KEY_B, WRONG, KEY_A[4:20], KEY_B[4:20]):
        assert secret not in dumped
    settings = keyed.app.state.ctx.settings  # type: ignore[attr-defined]
    assert KEY_A not in repr(settings) and KEY_A not in str(settings.model_dump())


def test_key_sources_names_and_bad_keys(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                        ) -> None:
    keys_file = tmp_path / "keys"
    keys_file.write_text(textwrap.dedent(f"""\
        # ground station
        carol={'c' * 24}

        {'d' * 24}
        """), encoding="utf-8")
    monkeypatch.setenv("IRFIX_API_KEYS", json.dumps([f"eve={'e' * 24}"]))
    monkeypatch.setenv("IRFIX_API_KEYS_FILE", str(keys_file))
    ring = KeyRing.from_settings(Settings())
    names = [k.name for k in ring.keys]
    assert names[:2] == ["eve", "carol"] and names[2].startswith("key-")
    assert "d" * 12 not in names[2] and len(names[2]) == 16
    assert ring.authenticate("d" * 24) is ring.keys[2]
    assert ring.authenticate("carol=" + "c" * 24) is None  # the name is not part of the key
    for bad, why in ((["short=abc"], "16"), ([f"a={'x' * 20}", f"a={'y' * 20}"], "same name"),
                     ([f"a={'x' * 20}", f"b={'x' * 20}"], "twice"),
                     ([f"a={'x' * 10} {'y' * 10}"], "without spaces")):
        with pytest.raises(ConfigurationError, match=why) as err:
            KeyRing.from_settings(Settings(api_keys=bad))  # type: ignore[arg-type]
        assert "abc" not in str(err.value) and "x" * 10 not in str(err.value)
    monkeypatch.delenv("IRFIX_API_KEYS")
    monkeypatch.setenv("IRFIX_API_KEYS_FILE", str(tmp_path / "missing"))
    with pytest.raises(ConfigurationError, match="cannot read"):
        create_app_fn(Settings())
    assert presented_key([(b"authorization", b"bearer  tok")]) == "tok"
    assert presented_key([(b"x-api-key", b"")]) is None


def test_cors_off_by_default_and_opt_in(world: dict[str, Any], tmp_path: Path) -> None:
    evil, ground = "https://evil.example", "https://ground.example"
    preflight = {"Access-Control-Request-Method": "POST",
                 "Access-Control-Request-Headers": "x-api-key"}
    base = {"caches": (world["cache"],), "db": tmp_path / "db.sqlite", "model": "sift"}
    with TestClient(create_app(Settings(**base))) as c:
        for r in (c.get("/health", headers={"Origin": evil}),
                  c.get("/references", headers={"Origin": evil}),
                  c.options("/localize", headers={"Origin": evil, **preflight})):
            assert "access-control-allow-origin" not in r.headers
    keys = (f"alice={KEY_A}",)
    with TestClient(create_app(Settings(**base, cors_origins=(ground,), api_keys=keys))) as c:
        r = c.options("/localize", headers={"Origin": ground, **preflight})  # no key needed
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == ground
        r = c.get("/references", headers={"Origin": ground, **A})
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == ground
        assert "x-request-id" in r.headers["access-control-expose-headers"].lower()
        assert c.get("/references", headers={"Origin": ground}).status_code == 401
        r = c.get("/references", headers={"Origin": evil, **A})
        assert "access-control-allow-origin" not in r.headers
        r = c.options("/localize", headers={"Origin": evil, **preflight})
        assert "access-control-allow-origin" not in r.headers


def test_ids_in_paths_are_opaque(world: dict[str, Any], tmp_path: Path) -> None:
    """Over real HTTP (uvicorn decodes the path once, as in production)."""
    settings = Settings(caches=(world["cache"],), db=tmp_path / "db.sqlite", model="sift",
                        api_keys=(f"alice={KEY_A}",))  # type: ignore[arg-type]
    with LiveServer(create_app(settings)) as srv, httpx.Client(base_url=srv.url, headers=A,
                                                               timeout=30) as c:
        seen = {}
        for path in ("/trajectory/..%2F..%2Fetc%2Fpasswd", "/trajectory/..%252F..%252Fetc",
                     "/trajectory/%2e%2e", "/trajectory/..%5C..%5Cetc", "/jobs/..%2F..%2Fetc",
                     "/jobs/..%252F..%252Fetc%252Fpasswd", "/jobs/%2e%2e%2f%2e%2e%2fdb.sqlite"):
            r = c.get(path)  # unknown (404) or a malformed id (422): never a file
            is_problem(r, r.status_code)
            assert r.status_code in (404, 422) and "root:" not in r.text
            seen[path] = r.json()["instance"]
        assert seen["/trajectory/..%252F..%252Fetc"] == "/trajectory/..%2F..%2Fetc"
        files = [("files", ("a.png", b"x"))]
        r = c.post("/flights/..%2F..%2Fetc/frames", files=files)
        assert r.status_code in (404, 422) and "root:" not in r.text
        is_problem(c.post("/flights/..%252Fetc/frames", files=files), 422, "flight id")
        is_problem(c.post("/localize", files={"frame": ("../../x.png", b"x")},
                          data={"lat": "0", "lon": "0", "flight_id": "../../etc"}),
                   422, "flight id")
    assert {p.name.split("-")[0] for p in tmp_path.iterdir()} == {"db.sqlite"}  # nothing else


FS_CALLS = {"open", "Path", "PurePath", "join", "joinpath", "mkdir", "unlink", "rmdir",
            "read_text", "read_bytes", "write_text", "write_bytes", "exists", "is_file",
            "stat", "rename", "replace", "glob", "resolve", "open_store", "Store"}


def test_no_route_builds_a_path_from_an_id() -> None:
    tree = ast.parse(textwrap.dedent(inspect.getsource(create_app_fn)))
    ids = {"flight", "job_id", "flight_id", "frame_id", "fid"}
    routes = [f for f in ast.walk(tree) if isinstance(f, ast.FunctionDef) and any(
        isinstance(d, ast.Call) and isinstance(d.func, ast.Attribute)
        and d.func.attr in ("get", "post") for d in f.decorator_list)]
    assert {"trajectory", "upload_flight", "job", "localize_frame"} <= {f.name for f in routes}
    for fn in routes:
        for call in (n for n in ast.walk(fn) if isinstance(n, ast.Call)):
            name = call.func.attr if isinstance(call.func, ast.Attribute) else getattr(
                call.func, "id", "")
            if name in FS_CALLS:
                used = {n.id for a in [*call.args, *(k.value for k in call.keywords)]
                        for n in ast.walk(a) if isinstance(n, ast.Name)}
                assert not used & ids, f"{fn.name}: {name}(...) uses {used & ids}"


OLD_SCHEMA = """
CREATE TABLE flights (id TEXT PRIMARY KEY, created_utc TEXT NOT NULL) WITHOUT ROWID;
CREATE TABLE fixes (
    flight_id TEXT NOT NULL REFERENCES flights(id), frame_id TEXT NOT NULL,
    t REAL NOT NULL, received_utc TEXT NOT NULL, job_id TEXT, status TEXT NOT NULL,
    lat REAL, lon REAL, result TEXT NOT NULL, PRIMARY KEY (flight_id, frame_id)) WITHOUT ROWID;
CREATE TABLE jobs (
    id TEXT PRIMARY KEY, flight_id TEXT NOT NULL REFERENCES flights(id), state TEXT NOT NULL,
    total INTEGER NOT NULL, done INTEGER NOT NULL DEFAULT 0, created_utc TEXT NOT NULL,
    updated_utc TEXT NOT NULL, error TEXT, defaults TEXT NOT NULL) WITHOUT ROWID;
CREATE TABLE job_frames (
    job_id TEXT NOT NULL REFERENCES jobs(id), idx INTEGER NOT NULL, frame_id TEXT NOT NULL,
    t REAL NOT NULL, prior TEXT, data BLOB, done INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (job_id, idx)) WITHOUT ROWID;
INSERT INTO flights VALUES ('old', '2024-01-01T00:00:00Z');
INSERT INTO jobs VALUES ('old-job', 'old', 'done', 0, 0, 't', 't', NULL, '{}');
"""


def test_owner_columns_migrate_an_existing_database(tmp_path: Path) -> None:
    db = tmp_path / "old.sqlite"
    with contextlib.closing(sqlite3.connect(db)) as con, con:
        con.executescript(OLD_SCHEMA)
    for _ in range(2):  # the migration is idempotent
        with Store(db) as store:
            assert store.flight_exists("old") and not store.flight_exists("old", "alice")
            assert store.job("old-job") is not None and store.job("old-job", "alice") is None
    with Store(db) as store:
        store.create_job("new-job", scoped("new", "alice"),
                         [NewFrame("a.png", 1.0, None, b"x")], {}, owner="alice")
        assert store.job("new-job", "alice") is not None and store.job("new-job", "bob") is None
        assert store.flight_exists("alice/new", "alice")
        assert not store.flight_exists("alice/new", "bob") and not store.flight_exists("new")
        store.put_fix(scoped("new", "bob"), "b.png", 2.0, {"status": "no_match"}, owner="bob")
        with pytest.raises(Exception, match="not a flight id of key"):
            store.put_fix(scoped("new", "alice"), "c.png", 3.0, {"status": "no_match"},
                          owner="bob")
        assert store.fixes("alice/new") == [] and len(store.fixes("bob/new")) == 1


def test_owned_flights_of_an_older_database_get_key_scoped_ids(tmp_path: Path) -> None:
    """A database from before per-key flight ids (owner column, bare ids) is moved over: every
    table follows, and the key still finds its flight, fixes, job and events."""
    db = tmp_path / "owned.sqlite"
    with Store(db) as store:
        store.create_job("j", "f", [NewFrame("a.png", 1.0, None, b"x")], {})
        store.put_fix("f", "a.png", 1.0, {"status": "no_match"}, job_id="j")
        store.put_fix("open", "b.png", 2.0, {"status": "no_match"})
    # what an older server wrote: bare ids, with an owner
    with contextlib.closing(sqlite3.connect(db)) as con, con:
        con.execute("UPDATE flights SET owner='alice' WHERE id='f'")
        con.execute("UPDATE jobs SET owner='alice'")
    for _ in range(2):  # idempotent
        with Store(db) as store:
            assert store.flights() == ["alice/f", "open"]
            assert store.flight_exists("alice/f", "alice")
            assert [f["frame_id"] for f in store.fixes("alice/f")] == ["a.png"]
            assert store.job("j", "alice")["flight_id"] == "alice/f"  # type: ignore[index]
            assert {e.flight_id for e in store.events(None)} == {"alice/f", "open"}
            fk = store._query("PRAGMA foreign_key_check")
            assert fk == []


def test_openapi_documents_the_security_scheme() -> None:
    spec = create_app(Settings()).openapi()
    schemes = spec["components"]["securitySchemes"]
    assert schemes["ApiKeyHeader"] == {**schemes["ApiKeyHeader"], "type": "apiKey",
                                       "in": "header", "name": "X-API-Key"}
    assert schemes["BearerKey"]["scheme"] == "bearer"
    # no key needed until keys are configured: the empty requirement is listed beside them
    assert spec["security"] == [{"ApiKeyHeader": []}, {"BearerKey": []}, {}]
    keyed = create_app(Settings(api_keys=(f"alice={KEY_A}",))).openapi()  # type: ignore[arg-type]
    assert keyed["security"] == [{"ApiKeyHeader": []}, {"BearerKey": []}]
    assert spec["paths"]["/health"]["get"]["security"] == []
    for path, ops in spec["paths"].items():
        if path != "/health":
            assert all("401" in op["responses"] for op in ops.values()), path
