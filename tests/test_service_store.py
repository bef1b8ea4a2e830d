"""Service database: WAL mode, atomic batch jobs, resume after a restart."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.errors import InvalidParameterError, StoreError
from service.store import NewFrame, Store, check_flight_id


def test_wal_mode_and_fixes_in_time_order(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as store:
        assert store.journal_mode == "wal"
        store.put_fix("f1", "b", 20.0, {"status": "ok", "lat": 1.0, "lon": 2.0})
        store.put_fix("f1", "a", 10.0, {"status": "no_match"})
        assert [f["frame_id"] for f in store.fixes("f1")] == ["a", "b"]
        assert [f["frame_id"] for f in store.recent_fixes("f1", 15.0)] == ["a"]
        assert [f["frame_id"] for f in store.recent_fixes("f1", 99.0, limit=1)] == ["b"]
        assert store.flight_exists("f1") and not store.flight_exists("f2")
    with Store(tmp_path / "s.sqlite") as again:  # a restart loses nothing
        assert len(again.fixes("f1")) == 2


def test_job_is_all_or_nothing_and_resumes(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite"
    frames = [NewFrame(f"x{i}", float(10 - i), None, b"data%d" % i) for i in range(3)]
    with Store(path) as store:
        store.create_job("j1", "fl", frames, {"lat": 1.0})
        with pytest.raises(StoreError):  # duplicate job id: nothing of it is written
            store.create_job("j1", "fl", frames[:1], {})
        job = store.job("j1")
        assert job is not None and (job["state"], job["total"], job["done"]) == ("queued", 3, 0)
        pending = list(store.pending_frames("j1"))
        assert [p.frame_id for p in pending] == ["x2", "x1", "x0"]  # timestamp order
        store.set_job_state("j1", "running")
        store.complete_frame("j1", "fl", pending[0], {"status": "ok", "lat": 1.0, "lon": 2.0})
    with Store(path) as store:  # "crash" and restart
        assert store.unfinished_jobs() == ["j1"]
        job = store.job("j1")
        assert job is not None and job["done"] == 1
        assert job["progress"] == pytest.approx(1 / 3, abs=1e-3)
        assert job["statuses"] == {"ok": 1}
        assert [p.frame_id for p in store.pending_frames("j1")] == ["x1", "x0"]
        assert store.job("nope") is None


def test_flight_ids_are_checked() -> None:
    assert check_flight_id("flight-01.a_b") == "flight-01.a_b"
    for bad in ("", "../etc", "a b", "x" * 65):
        with pytest.raises(InvalidParameterError, match="flight id"):
            check_flight_id(bad)


def test_unusable_database_path(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(StoreError, match="cannot open"):
        Store(tmp_path / "file" / "db.sqlite")


def test_a_flight_carries_its_last_heading_as_a_hint(tmp_path: Path) -> None:
    from service.jobs import observations, resolve_prior

    with Store(tmp_path / "s.sqlite") as store:
        store.put_fix("fl", "a", 10.0, {"status": "ok", "lat": 1.0, "lon": 2.0,
                                        "heading_deg": 41.5})
        store.put_fix("fl", "b", 11.0, {"status": "no_match"})
        history = observations(store.recent_fixes("fl", 12.0))
    assert history[0].heading_deg == 41.5 and history[1].heading_deg is None
    prior, source = resolve_prior({"lat": 1.0, "lon": 2.0}, {}, history, 12.0, 1.5)
    assert prior is not None and source == "telemetry"
    assert prior.heading_deg is None and prior.heading_hint_deg == 41.5
    told, _ = resolve_prior({"lat": 1.0, "lon": 2.0, "heading_deg": 10.0}, {}, history, 12.0,
                            1.5)
    assert told is not None and told.heading_deg == 10.0 and told.heading_hint_deg is None
    first, _ = resolve_prior({"lat": 1.0, "lon": 2.0}, {}, [], 12.0, 1.5)
    assert first is not None and first.heading_hint_deg is None


def test_update_fixes_rewrites_a_fix_and_keeps_when_it_arrived(tmp_path: Path) -> None:
    with Store(tmp_path / "s.sqlite") as store:
        store.put_fix("f1", "a", 10.0, {"status": "low_confidence", "lat": 1.0, "lon": 2.0})
        before = store.fixes("f1")[0]
        after_seq = store.last_seq()
        store.update_fixes("f1", [{"frame_id": "a", "status": "ok", "lat": 1.0, "lon": 2.0,
                                   "reason": ""}, {"frame_id": "never", "status": "ok"}])
        (fix,) = store.fixes("f1")
        assert fix["status"] == "ok" and fix["received_utc"] == before["received_utc"]
        events = store.events("f1", after_seq)
        assert [(e.kind, e.data["frame_id"], e.data["status"]) for e in events] == \
            [("fix", "a", "ok")]  # none for a frame the flight does not have
        assert events[0].data["t"] == 10.0
