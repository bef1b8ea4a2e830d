"""Schema fuzzing (docs/RELIABILITY.md §1): schemathesis against the committed ``openapi.yaml``
on a real uvicorn server on loopback — no 5xx, and every response has a documented status,
content type and body schema. ``irfix-lab fuzz --examples 2000`` is the longer run.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from pydantic import BaseModel

from lab.drivers.fuzz import format_table, fuzz
from service.api import create_app
from service.api.live import LiveServer
from service.settings import Settings
from tests.conftest import REPO
from tests.conftest_tiles import utm_geotiff
from tiles.extract import SiftExtractor
from tiles.index import IndexSettings, build_index

pytest.importorskip("schemathesis")  # the `test` extra
SPEC = REPO / "openapi.yaml"
EXAMPLES = 200


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    tmp = tmp_path_factory.mktemp("fuzz")
    tif = utm_geotiff(tmp / "ref.tif", height=512, width=640, gsd_m=0.5, nodata_corner=False,
                      seed=3)
    build_index(tif, tmp / "cache", SiftExtractor(), IndexSettings(tile_px=256, overlap_px=32))
    settings = Settings(caches=(tmp / "cache",), db=tmp / "db.sqlite", model="sift",
                        max_upload_bytes=2 << 20, max_batch_bytes=8 << 20)
    with LiveServer(create_app(settings, extractor=SiftExtractor())) as server:
        yield server


def test_schema_fuzzing_finds_no_failure(live: LiveServer) -> None:
    reports = fuzz(live.url, SPEC, EXAMPLES, seed=1)
    table = format_table(reports)
    samples = [f"{r.operation}: {s}" for r in reports for s in r.samples]
    assert sum(r.failures for r in reports) == 0, table + "\n" + "\n".join(samples)
    spec_ops = {f"{m.upper()} {p}" for p, item in json.loads(json.dumps(
        create_app(Settings()).openapi()))["paths"].items() for m in item}
    assert {r.operation for r in reports} == spec_ops
    assert all(r.examples >= 1 for r in reports), table
    assert sum(r.examples for r in reports) >= 0.9 * EXAMPLES, table
    statuses = {s for r in reports for s in r.statuses}
    assert not any(s >= 500 or s == 0 for s in statuses), table
    assert {200, 404, 415, 422} <= statuses, table  # valid, unknown, bad image, bad field


class Thing(BaseModel):
    name: str
    size: int


def broken_app() -> FastAPI:
    """An app that breaks each check once: an undocumented status, a body off its schema,
    a wrong content type and a 500."""
    from fastapi.responses import JSONResponse, PlainTextResponse

    app = FastAPI()

    @app.get("/status", response_model=Thing)
    def status() -> Any:
        return JSONResponse({"name": "x", "size": 1}, status_code=418)

    @app.get("/body", response_model=Thing)
    def body() -> Any:
        return JSONResponse({"name": 5})

    @app.get("/ctype", response_model=Thing)
    def ctype() -> Any:
        return PlainTextResponse("name=x")

    @app.get("/crash/{n}", response_model=Thing)
    def crash(n: int) -> Any:
        return {"name": "x", "size": 1 // (n - n)}

    return app


@pytest.fixture(scope="module")
def broken(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[LiveServer, Path]]:
    app = broken_app()
    spec = tmp_path_factory.mktemp("broken") / "openapi.json"
    spec.write_text(json.dumps(app.openapi()), encoding="utf-8")
    with LiveServer(app) as server:
        yield server, spec


def test_the_checks_catch_each_kind_of_bug(broken: tuple[LiveServer, Path]) -> None:
    server, spec = broken
    reports = {r.operation: r for r in fuzz(server.url, spec, 20)}
    assert set(reports) == {"GET /status", "GET /body", "GET /ctype", "GET /crash/{n}"}
    for r in reports.values():  # every broken response, and only those, is a failure
        broken_ = r.statuses[500] if r.operation == "GET /crash/{n}" else r.examples
        assert r.failures >= 1 and r.failures == broken_, (r.operation, r.statuses, r.samples)
    assert "Undocumented" in reports["GET /status"].samples[0]
    assert "schema" in reports["GET /body"].samples[0].lower()
    assert "content-type" in reports["GET /ctype"].samples[0].lower()
    assert "server error" in reports["GET /crash/{n}"].samples[0].lower()


def test_fuzz_command(live: LiveServer, broken: tuple[LiveServer, Path],
                      capsys: pytest.CaptureFixture[str]) -> None:
    from lab.cli import main

    assert main(["fuzz", "--examples", "16", "--url", live.url]) == 0
    out = capsys.readouterr().out
    assert "POST /localize" in out and "0 failure(s)" in out
    server, spec = broken
    assert main(["fuzz", "--examples", "8", "--url", server.url, "--spec", str(spec)]) == 1
    assert "FAIL GET /crash/{n}" in capsys.readouterr().out
    assert main(["fuzz", "--examples", "8", "--spec", str(spec.parent / "missing.yaml")]) == 2


def test_fuzz_command_serves_its_own_synthetic_reference(
        capsys: pytest.CaptureFixture[str]) -> None:
    from lab.cli import main

    assert main(["fuzz", "--examples", "24"]) == 0
    out = capsys.readouterr().out
    assert "GET /trajectory/{flight}" in out and "0 failure(s)" in out
