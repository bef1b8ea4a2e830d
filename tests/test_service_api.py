"""HTTP API through FastAPI's TestClient on a small synthetic reference (SIFT extractor)."""

from __future__ import annotations

import csv
import io
import json
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from service.api.openapi import openapi_yaml
from service.settings import Settings
from service.store import NewFrame, Store
from tests.conftest import REPO
from tests.conftest_tiles import utm_geotiff
from tiles.extract import SiftExtractor
from tiles.geodesy import haversine_m, map_to_lonlat, parse_crs
from tiles.index import IndexSettings, build_index
from tiles.raster import open_reference

FW, FH = 256, 208


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("api")
    tif = utm_geotiff(tmp / "ref.tif", height=800, width=1000, gsd_m=0.5, nodata_corner=False,
                      seed=5)
    report = build_index(tif, tmp / "cache", SiftExtractor(),
                         IndexSettings(tile_px=256, overlap_px=32))
    with open_reference(tif) as reader:
        pixels = reader.read_bounds(reader.frame.bounds).pixels
    return {"tmp": tmp, "cache": tmp / "cache", "pixels": pixels,
            "frame": report.manifest.grid.frame}


def latlon(world: dict[str, Any], col: float, row: float) -> tuple[float, float]:
    f = world["frame"]
    lon, lat = map_to_lonlat(parse_crs(f.crs), f.west + col * f.gsd_m, f.north - row * f.gsd_m)
    return float(lat), float(lon)


def frame_png(world: dict[str, Any], col: int, row: int, bits: int = 8) -> bytes:
    rgb = world["pixels"][row - FH // 2:row + FH // 2, col - FW // 2:col + FW // 2]
    grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    if bits == 16:  # a radiometric-looking 16-bit frame
        img: np.ndarray = grey.astype(np.uint16) * 200 + 1000
    else:  # another tone curve, like another band
        img = (255 * (grey / 255.0) ** 0.6).astype(np.uint8)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


@pytest.fixture
def client(world: dict[str, Any], tmp_path: Path) -> Iterator[TestClient]:
    settings = Settings(caches=(world["cache"],), db=tmp_path / "db.sqlite", model="sift",
                        max_upload_bytes=2 << 20)
    with TestClient(create_app(settings)) as c:
        yield c


def is_problem(r: Any, status: int, *words: str) -> None:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["status"] == status and body["title"] and body["type"]
    for w in words:
        assert w in body["detail"], body["detail"]


def test_health_ready_references(client: TestClient) -> None:
    assert client.get("/health").json()["status"] == "ok"
    ready = client.get("/ready")
    assert ready.status_code == 200 and ready.json()["ready"] is True
    refs = client.get("/references").json()
    assert len(refs) == 1 and refs[0]["model"] == "sift" and refs[0]["gsd_m"] == 0.5


def test_not_ready_without_references(tmp_path: Path) -> None:
    settings = Settings(caches=(), db=tmp_path / "db.sqlite", model="sift")
    with TestClient(create_app(settings)) as c:
        is_problem(c.get("/ready"), 503, "no reference")
        r = c.post("/localize", data={"lat": "1", "lon": "2"},
                   files={"frame": ("f.png", b"x", "image/png")})
        is_problem(r, 503)


@pytest.mark.parametrize("bits", [8, 16])
def test_localize_a_frame(client: TestClient, world: dict[str, Any], bits: int) -> None:
    lat, lon = latlon(world, 480, 400)
    r = client.post("/localize", files={"frame": ("f.png", frame_png(world, 480, 400, bits),
                                                  "image/png")},
                    data={"lat": str(lat + 3e-4), "lon": str(lon), "prior_sigma_m": "50",
                          "flight_id": "single", "timestamp": "2024-05-01T10:00:00Z",
                          "heading_deg": "0"})
    assert r.status_code == 200, r.text
    fix = r.json()
    assert fix["status"] == "ok", fix["reason"]
    assert haversine_m(lat, lon, fix["lat"], fix["lon"]) < 0.5
    assert len(fix["homography"]) == 3 and len(fix["covariance_m"]) == 2
    assert fix["inliers"] >= 25 and 0 < fix["inlier_ratio"] <= 1
    assert {"decode", "extract", "match", "ransac", "total"} <= set(fix["timings_ms"])
    assert fix["diagnostics"]["frame_dtype"] == ("uint16" if bits == 16 else "uint8")
    assert fix["time"].startswith("2024-05-01T10:00:00")
    traj = client.get("/trajectory/single").json()
    assert len(traj["fixes"]) == 1 and len(traj["track"]) == 1


def test_bad_requests_are_problems(client: TestClient, world: dict[str, Any]) -> None:
    lat, lon = latlon(world, 480, 400)
    good = frame_png(world, 480, 400)
    form = {"lat": str(lat), "lon": str(lon)}
    is_problem(client.post("/localize", data=form,
                           files={"frame": ("notes.txt", b"hello, not an image", "text/plain")}),
               415, "notes.txt")
    is_problem(client.post("/localize", data=form,
                           files={"frame": ("cut.png", good[: len(good) // 3], "image/png")}),
               415, "cut.png")
    big = b"\x89PNG" + bytes(3 << 20)
    is_problem(client.post("/localize", data=form, files={"frame": ("big.png", big)}), 413,
               "limit")
    is_problem(client.post("/localize", data={"lat": "95", "lon": str(lon)},
                           files={"frame": ("f.png", good)}), 422, "lat")
    is_problem(client.post("/localize", data={"lat": str(lat), "lon": "-181"},
                           files={"frame": ("f.png", good)}), 422, "lon")
    is_problem(client.post("/localize", data={"lat": str(lat)},
                           files={"frame": ("f.png", good)}), 422, "lon")
    is_problem(client.post("/localize", data={"lat": str(lat), "lon": str(lon),
                                              "prior_sigma_m": "-3"},
                           files={"frame": ("f.png", good)}), 422, "prior_sigma_m")
    is_problem(client.post("/localize", data={"lat": str(lat), "lon": str(lon),
                                              "pitch_deg": "30", "roll_deg": "40"},
                           files={"frame": ("f.png", good)}), 422, "off nadir")
    is_problem(client.post("/localize", data={"lat": "10", "lon": "10"},
                           files={"frame": ("f.png", good)}), 422, "outside every")
    is_problem(client.get("/trajectory/nope"), 404, "nope")
    is_problem(client.get("/jobs/123"), 404, "123")
    is_problem(client.get("/nowhere"), 404)
    client.post("/localize", data={**form, "flight_id": "fmt"}, files={"frame": ("f.png", good)})
    is_problem(client.get("/trajectory/fmt?format=kml"), 422, "kml")
    assert client.get("/trajectory/fmt").status_code == 200
    assert not Store(client.app.state.ctx.settings.db).flight_exists("nope")  # type: ignore[attr-defined]


def path_frames(world: dict[str, Any], n: int = 8) -> list[tuple[str, float, float, bytes]]:
    out = []
    for i in range(n):
        col, row = 250 + 60 * i, 220 + 45 * i
        lat, lon = latlon(world, col, row)
        out.append((f"frame_{i:02d}.png", lat, lon, frame_png(world, col, row)))
    return out


def wait_job(client: TestClient, job_id: str, timeout: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/jobs/{job_id}").json()
        assert 0.0 <= job["progress"] <= 1.0
        if job["state"] in ("done", "failed") or time.monotonic() > deadline:
            return job
        time.sleep(0.2)


def test_batch_upload_zip_and_telemetry(client: TestClient, world: dict[str, Any]) -> None:
    frames = path_frames(world)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, _, _, data in frames[::-1]:  # arrival order is not time order
            zf.writestr(name, data)
    tele = io.StringIO()
    w = csv.writer(tele)
    w.writerow(["file", "timestamp", "lat", "lon", "prior_sigma_m", "heading_deg"])
    for i, (name, lat, lon, _) in enumerate(frames):
        if i in (3, 4):  # no prior: carried forward by the motion model
            w.writerow([name, 1_700_000_000 + 2 * i, "", "", "", "0"])
        else:
            w.writerow([name, 1_700_000_000 + 2 * i, lat + 2e-4, lon, 40, 0])
    r = client.post("/flights/f1/frames",
                    files=[("files", ("flight.zip", buf.getvalue(), "application/zip")),
                           ("telemetry", ("telemetry.csv", tele.getvalue().encode(),
                                          "text/csv"))])
    assert r.status_code == 202, r.text
    job = wait_job(client, r.json()["job_id"])
    assert job["state"] == "done" and job["done"] == job["total"] == len(frames)
    assert job["progress"] == 1.0 and job["statuses"].get("ok", 0) >= 7
    traj = client.get("/trajectory/f1").json()
    assert [f["frame_id"] for f in traj["fixes"]] == [f[0] for f in frames]
    carried = traj["fixes"][3]
    assert carried["prior_source"] == "motion_model"
    for fx, (_, lat, lon, _) in zip(traj["fixes"], frames, strict=True):
        assert haversine_m(lat, lon, fx["lat"], fx["lon"]) < 1.0
    assert len(traj["track"]) == len(frames) and "velocity_mps" in traj["track"][0]
    assert traj["heading_offset"] is None  # positions of σ 40 m calibrate nothing
    gj = client.get("/trajectory/f1?format=geojson")
    assert gj.headers["content-type"].startswith("application/geo+json")
    assert [f["geometry"]["type"] for f in gj.json()["features"]] == ["LineString"]
    fixes_layer = client.get("/trajectory/f1?format=geojson&layer=fixes").json()["features"]
    assert len(fixes_layer) == len(frames)
    assert {f["geometry"]["type"] for f in fixes_layer} == {"Point"}
    is_problem(client.get("/trajectory/f1?format=geojson&layer=all"), 422, "layer")
    assert "<trkpt" in client.get("/trajectory/f1?format=gpx").text
    rows = list(csv.DictReader(io.StringIO(client.get("/trajectory/f1?format=csv").text)))
    assert len(rows) == len(frames)


def test_batch_upload_errors_write_nothing(client: TestClient, world: dict[str, Any]) -> None:
    frames = path_frames(world, 2)
    files = [("files", (n, d, "image/png")) for n, _, _, d in frames]
    lat, lon = frames[0][1], frames[0][2]
    is_problem(client.post("/flights/f2/frames", files=files), 422, "no prior")
    is_problem(client.post("/flights/f2/frames", files=[*files, ("files", ("bad.png", b"xx"))],
                           data={"lat": str(lat), "lon": str(lon)}), 415, "bad.png")
    is_problem(client.post("/flights/f2/frames", files=files, data={"lat": "0", "lon": "0"}),
               422, "outside every")
    is_problem(client.post("/flights/f2/frames",
                           files=[*files, ("telemetry", ("t.json", b"{not json"))],
                           data={"lat": str(lat), "lon": str(lon)}), 422, "t.json")
    is_problem(client.post("/flights/bad%20id/frames", files=files), 422, "flight id")
    is_problem(client.post("/flights/f2/frames", data={"lat": str(lat), "lon": str(lon)}),
               422, "no frame")
    is_problem(client.post("/flights/f2/frames", files=files,
                           data={"lat": str(lat), "lon": str(lon), "heading_offset_deg": "200"}),
               422, "heading_offset_deg")
    is_problem(client.get("/trajectory/f2"), 404)  # nothing half-written
    ok = client.post("/flights/f2/frames", files=files,
                     data={"lat": str(lat), "lon": str(lon), "prior_sigma_m": "60"})
    assert ok.status_code == 202
    assert wait_job(client, ok.json()["job_id"])["state"] == "done"
    # the same frames again: 409 naming them, nothing replaced; replace=true replaces
    before = client.get("/trajectory/f2").json()["fixes"]
    is_problem(client.post("/flights/f2/frames", files=files,
                           data={"lat": str(lat), "lon": str(lon)}), 409, frames[0][0])
    assert client.get("/trajectory/f2").json()["fixes"] == before
    again = client.post("/flights/f2/frames", files=files,
                        data={"lat": str(lat), "lon": str(lon), "replace": "true"})
    assert again.status_code == 202
    assert wait_job(client, again.json()["job_id"])["state"] == "done"
    after = client.get("/trajectory/f2").json()["fixes"]
    assert [f["frame_id"] for f in after] == [f["frame_id"] for f in before]
    assert {f["job_id"] for f in after} == {again.json()["job_id"]}
    one = {"lat": str(lat), "lon": str(lon), "flight_id": "f2", "frame_id": frames[0][0]}
    is_problem(client.post("/localize", files={"frame": (frames[0][0], frames[0][3])},
                           data=one), 409, "replace=true")
    assert client.post("/localize", files={"frame": (frames[0][0], frames[0][3])},
                       data={**one, "replace": "true"}).status_code == 200


def test_cache_of_another_extractor_refuses_to_start(world: dict[str, Any],
                                                     tmp_path: Path) -> None:
    from service.errors import ConfigurationError

    settings = Settings(caches=(world["cache"],), db=tmp_path / "db.sqlite")
    app = create_app(settings, extractor=SiftExtractor(contrast_threshold=0.05))
    with pytest.raises(ConfigurationError, match="reference cache"), TestClient(app):
        pass


def test_restart_resumes_an_unfinished_job(world: dict[str, Any], tmp_path: Path) -> None:
    db = tmp_path / "db.sqlite"
    frames = path_frames(world, 3)
    with Store(db) as store:  # as left by a server killed right after accepting the upload
        store.create_job("j-resume", "fr", [
            NewFrame(n, 100.0 + i, {"lat": lat, "lon": lon, "prior_sigma_m": 30.0}, d)
            for i, (n, lat, lon, d) in enumerate(frames)], {})
        store.set_job_state("j-resume", "running")
    settings = Settings(caches=(world["cache"],), db=db, model="sift")
    with TestClient(create_app(settings)) as c:
        job = wait_job(c, "j-resume")
        assert job["state"] == "done" and job["done"] == 3


def test_openapi_yaml_is_up_to_date() -> None:
    path = REPO / "openapi.yaml"
    assert path.read_text(encoding="utf-8") == openapi_yaml(), (
        "openapi.yaml drifted from the app: run `python -m service.api.openapi > openapi.yaml`")
    spec = json.loads(json.dumps(create_app(Settings()).openapi()))
    assert {"/localize", "/trajectory/{flight}", "/flights/{flight}/frames", "/jobs/{job_id}",
            "/references", "/health", "/ready"} <= set(spec["paths"])


def test_serve_command_fails_fast_and_writes_openapi(tmp_path: Path) -> None:
    from service.cli import main

    assert main(["serve", "--cache", str(tmp_path / "missing"), "--model", "sift"]) == 2
    out = tmp_path / "spec.yaml"
    assert main(["serve", "--write-openapi", str(out)]) == 0
    assert out.read_text(encoding="utf-8") == openapi_yaml()


def test_localize_turns_the_telemetry_heading_by_the_heading_offset(
        client: TestClient, world: dict[str, Any]) -> None:
    name, lat, lon, data = path_frames(world, 1)[0]
    form = {"lat": str(lat), "lon": str(lon), "heading_deg": "350", "flight_id": "boresight",
            "heading_offset_deg": "15"}
    fix = client.post("/localize", files={"frame": (name, data)}, data=form)
    assert fix.status_code == 200, fix.text
    assert fix.json()["prior"]["heading_deg"] == pytest.approx(5.0)
    assert fix.json()["status"] == "ok"
    is_problem(client.post("/localize", files={"frame": (name, data)},
                           data={**form, "heading_offset_deg": "-181", "frame_id": "x"}),
               422, "heading_offset_deg")
