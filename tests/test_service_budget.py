"""A frame's time budget: hypotheses in order of likelihood, none started once the budget is
spent, the answer says so; an HTTP request waits a bounded time for an inference slot."""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from numpy.typing import NDArray
from pydantic import ValidationError

from models.types import Features
from service.api import create_app
from service.api.context import ServiceContext
from service.compose import engine_config
from service.engine import EngineConfig, Prior, Reference, hypothesis_order, localize
from service.errors import BusyError, http_status, problem_headers
from service.settings import Settings
from tests.conftest_tiles import utm_geotiff
from tiles.extract import SiftExtractor
from tiles.geodesy import haversine_m, map_to_lonlat, parse_crs
from tiles.index import IndexSettings, build_index
from tiles.raster import open_reference
from tiles.store import open_store

HYPOTHESIS_S = 0.2  # what the slow extractor adds to every hypothesis
BUDGET_S = 1.0
SLACK_S = 0.3  # matching, geometry, a loaded CI machine
FW, FH = 240, 200


class SlowSift(SiftExtractor):
    """SIFT that takes ``HYPOTHESIS_S`` longer per extraction (same sha256: reads SIFT
    caches) and records when each extraction started."""

    def __init__(self) -> None:
        super().__init__()
        self.starts: list[float] = []

    def extract(self, image: NDArray[Any], *, valid: NDArray[np.bool_] | None = None,
                max_keypoints: int = 2048, score_threshold: float = 0.0) -> Features:
        self.starts.append(time.monotonic())
        time.sleep(HYPOTHESIS_S)
        return super().extract(image, valid=valid, max_keypoints=max_keypoints,
                               score_threshold=score_threshold)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """A 800×640 px SIFT reference, a frame cut from it and a textured frame from elsewhere."""
    tmp = tmp_path_factory.mktemp("budget")
    tif = utm_geotiff(tmp / "ref.tif", height=640, width=800, gsd_m=0.5, nodata_corner=False,
                      seed=11)
    build_index(tif, tmp / "cache", SiftExtractor(), IndexSettings(tile_px=256, overlap_px=32))
    with open_reference(tif) as reader:
        pixels = reader.read_bounds(reader.frame.bounds).pixels
    grey = cv2.cvtColor(np.ascontiguousarray(pixels), cv2.COLOR_RGB2GRAY)
    other = utm_geotiff(tmp / "other.tif", height=FH, width=FW, nodata_corner=False, seed=12)
    with open_reference(other) as reader:
        elsewhere = cv2.cvtColor(np.ascontiguousarray(
            reader.read_bounds(reader.frame.bounds).pixels), cv2.COLOR_RGB2GRAY)
    with open_store(tmp / "cache") as store:
        f = store.grid.frame
        lon, lat = map_to_lonlat(parse_crs(f.crs), f.west + 400 * f.gsd_m,
                                 f.north - 320 * f.gsd_m)
        yield {"cache": tmp / "cache", "ref": Reference("synthetic", store),
               "frame": grey[320 - FH // 2:320 + FH // 2, 400 - FW // 2:400 + FW // 2].copy(),
               "elsewhere": elsewhere, "lat": float(lat), "lon": float(lon)}


def known_scale(world: dict[str, Any], **kwargs: Any) -> Prior:
    """A prior at the frame's centre with altitude and FOV (one scale, 8 rotations)."""
    hfov = float(np.degrees(2 * np.arctan(FW * 0.5 / 2 / 100.0)))  # 0.5 m/px at 100 m
    return Prior(world["lat"], world["lon"], 20.0, altitude_m=100.0, hfov_deg=hfov, **kwargs)


def test_an_unmatched_frame_stops_within_its_budget_and_says_so(
        world: dict[str, Any]) -> None:
    slow = SlowSift()
    config = EngineConfig(frame_budget_s=BUDGET_S, dense="off")
    t0 = time.monotonic()
    fix = localize(world["elsewhere"], known_scale(world), [world["ref"]], slow, config)
    elapsed = time.monotonic() - t0
    budget = fix.diagnostics["budget"]
    assert fix.status == "no_match" and fix.lat is None
    assert fix.reason.startswith(f"time budget of {BUDGET_S:g} s spent after "
                                 f"{budget['hypotheses_tried']} of 8 hypotheses"), fix.reason
    assert budget["exhausted"] is True and budget["cut"] == ["hypotheses"]
    assert budget["budget_s"] == BUDGET_S and budget["hypotheses_total"] == 8
    assert 2 <= budget["hypotheses_tried"] < 8  # 8 would take ≥ 1.6 s
    assert budget["hypotheses_tried"] == len(fix.diagnostics["hypotheses"]) == len(slow.starts)
    # each hypothesis started only where one as long as the one before it ends in time
    for before, start in itertools.pairwise(slow.starts):
        assert start + (start - before) < t0 + BUDGET_S
    assert elapsed < BUDGET_S + SLACK_S  # no overshoot: the hypotheses cost the same
    assert budget["spent_s"] == pytest.approx(elapsed, abs=0.05)


def test_a_verified_fix_is_kept_when_the_budget_runs_out(world: dict[str, Any]) -> None:
    # nothing reaches the early accept, so the search goes on until the budget stops it
    config = EngineConfig(frame_budget_s=BUDGET_S, early_accept_inliers=10 ** 6)
    fix = localize(world["frame"], known_scale(world), [world["ref"]], SlowSift(), config)
    assert fix.status == "ok", fix.reason
    assert fix.lat is not None and fix.lon is not None
    assert haversine_m(world["lat"], world["lon"], fix.lat, fix.lon) < 1.0
    assert fix.diagnostics["rotation_deg"] == 0.0  # the first hypothesis, kept
    budget = fix.diagnostics["budget"]
    assert budget["exhausted"] is True and budget["hypotheses_tried"] < 8
    assert budget["cut"] == ["hypotheses", "refinement"]
    assert "refinement" not in fix.diagnostics  # not started after the deadline


def test_a_frame_done_in_time_says_the_budget_was_not_exhausted(world: dict[str, Any]) -> None:
    fix = localize(world["frame"], known_scale(world), [world["ref"]], SiftExtractor(),
                   EngineConfig(frame_budget_s=30.0))
    assert fix.status == "ok", fix.reason
    budget = fix.diagnostics["budget"]
    assert budget["exhausted"] is False and budget["cut"] == []
    assert budget["hypotheses_tried"] == 1 and budget["hypotheses_total"] == 8
    assert 0 < budget["spent_s"] < 30.0
    far = localize(world["frame"], Prior(world["lat"] + 1.0, world["lon"]), [world["ref"]],
                   SiftExtractor())
    assert far.status == "out_of_coverage" and far.diagnostics["budget"]["exhausted"] is False


def test_hypotheses_run_the_hint_first_and_scale_one_first() -> None:
    config = EngineConfig()
    hint = Prior(0.0, 0.0, heading_hint_deg=100.0)
    order = hypothesis_order(hint, config, expect_unit_scale=False)
    assert order[:3] == ((1.0, 100.0), (1.0, 90.0), (1.0, 135.0)) and len(order) == 5 * 9
    assert [sc for sc, _ in order[::9]] == pytest.approx(config.scales_without_altitude)
    assert all(rot == 100.0 for _, rot in order[::9])  # the hint first at every scale
    plain = hypothesis_order(Prior(0.0, 0.0), config, expect_unit_scale=False)
    assert plain[:8] == tuple((1.0, r) for r in config.rotations_deg)  # scale 1 first
    shuffled = EngineConfig(scales_without_altitude=(2.0, 0.5, 1.0))
    assert [sc for sc, _ in hypothesis_order(Prior(0.0, 0.0), shuffled, False)[::8]] == [
        1.0, 2.0, 0.5]
    assert hypothesis_order(Prior(0.0, 0.0, heading_deg=30.0, heading_hint_deg=100.0), config,
                            expect_unit_scale=True) == ((1.0, 30.0),)


def test_the_hinted_hypothesis_is_tried_first_within_the_budget(world: dict[str, Any]) -> None:
    fix = localize(world["elsewhere"], known_scale(world, heading_hint_deg=200.0),
                   [world["ref"]], SlowSift(), EngineConfig(frame_budget_s=BUDGET_S,
                                                            dense="off"))
    tried = [h["rotation_deg"] for h in fix.diagnostics["hypotheses"]]
    assert tried[:2] == [200.0, 180.0] and fix.diagnostics["budget"]["exhausted"]


def test_the_budget_setting_validates(monkeypatch: pytest.MonkeyPatch) -> None:
    assert engine_config(Settings()).frame_budget_s == Settings().frame_budget_s == 5.0
    monkeypatch.setenv("IRFIX_FRAME_BUDGET_S", "2.5")
    assert engine_config(Settings()).frame_budget_s == 2.5
    for bad in ("0", "-1", "nan", "inf"):
        monkeypatch.setenv("IRFIX_FRAME_BUDGET_S", bad)
        with pytest.raises(ValidationError, match="frame_budget_s must be a finite number of "
                                                  "seconds > 0"):
            Settings()
    with pytest.raises(ValueError, match="frame_budget_s"):
        EngineConfig(frame_budget_s=0.0)


def settings_for(world: dict[str, Any], tmp_path: Path) -> Settings:
    return Settings(caches=(world["cache"],), db=tmp_path / "db.sqlite", model="sift",
                    concurrency=1, frame_budget_s=BUDGET_S)


def png(image: NDArray[Any]) -> bytes:
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def test_a_request_behind_a_slow_frame_is_answered_within_two_budgets(
        world: dict[str, Any], tmp_path: Path) -> None:
    # no heading, no altitude: 8 rotations × 5 scales, ≥ 8 s each without the budget
    form = {"lat": str(world["lat"]), "lon": str(world["lon"]), "prior_sigma_m": "20"}
    body = png(world["elsewhere"])
    answers: dict[int, tuple[int, dict[str, Any], float]] = {}
    with TestClient(create_app(settings_for(world, tmp_path), extractor=SlowSift())) as c:
        gate = threading.Barrier(2)
        t0 = time.monotonic()

        def post(i: int) -> None:
            gate.wait()
            time.sleep(0.05 * i)  # the second arrives while the first holds the slot
            r = c.post("/localize", data=form, files={"frame": ("f.png", body, "image/png")})
            answers[i] = (r.status_code, r.json(), time.monotonic() - t0)

        threads = [threading.Thread(target=post, args=(i,)) for i in range(2)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(30)
    assert sorted(answers) == [0, 1]
    for status, fix, _ in answers.values():
        assert status == 200 and fix["status"] == "no_match", fix
        assert fix["diagnostics"]["budget"]["exhausted"] is True
        assert fix["diagnostics"]["budget"]["hypotheses_total"] == 40
    one_frame = BUDGET_S + HYPOTHESIS_S + SLACK_S
    assert max(t for _, _, t in answers.values()) < 2 * one_frame


def test_an_http_request_waits_a_bounded_time_for_a_slot_and_jobs_wait_on(
        world: dict[str, Any], tmp_path: Path) -> None:
    with TestClient(create_app(settings_for(world, tmp_path))) as c:
        ctx: ServiceContext = c.app.state.ctx  # type: ignore[attr-defined]
        assert ctx.slot_wait_s == 2 * BUDGET_S
        body = png(world["frame"])
        prior = known_scale(world)
        ctx._slots.acquire()  # a frame that overran everything holds the only slot
        try:
            t0 = time.monotonic()
            r = c.post("/localize", data={"lat": str(world["lat"]), "lon": str(world["lon"])},
                       files={"frame": ("f.png", body, "image/png")})
            waited = time.monotonic() - t0
            queued: list[dict[str, Any]] = []
            job = threading.Thread(target=lambda: queued.append(
                ctx.localize_queued(body, "f.png", prior, {})))
            job.start()
            time.sleep(ctx.slot_wait_s + 0.3)
            assert job.is_alive() and not queued  # the job runner's call waits on
        finally:
            ctx._slots.release()
        job.join(30)
    assert r.status_code == 503 and r.headers["content-type"].startswith(
        "application/problem+json")
    problem = r.json()
    assert problem["type"] == "urn:irfix:problem:busy" and problem["status"] == 503
    assert f"no inference slot came free within {2 * BUDGET_S:g} s" in problem["detail"]
    assert ctx.slot_wait_s <= waited < ctx.slot_wait_s + SLACK_S
    assert queued and queued[0]["status"] == "ok"


def test_a_busy_error_says_when_to_retry() -> None:
    exc = BusyError("no slot", retry_after_s=5)
    assert http_status(exc) == (503, "Service busy")
    assert problem_headers(exc) == {"Retry-After": "5"}
    assert problem_headers(ValueError("x")) == {}


def test_the_busy_answer_carries_retry_after(world: dict[str, Any], tmp_path: Path) -> None:
    with TestClient(create_app(settings_for(world, tmp_path))) as c:
        ctx: ServiceContext = c.app.state.ctx  # type: ignore[attr-defined]
        ctx._slots.acquire()
        try:
            r = c.post("/localize", data={"lat": str(world["lat"]), "lon": str(world["lon"])},
                       files={"frame": ("f.png", png(world["frame"]), "image/png")})
        finally:
            ctx._slots.release()
    assert r.status_code == 503 and int(r.headers["retry-after"]) >= 1
