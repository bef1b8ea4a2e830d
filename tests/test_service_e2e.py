"""End to end over real HTTP: a uvicorn server on loopback, a reference GeoTIFF made from real
imagery, one batch upload of a flight of real frames along a path, and the trajectory checked
against the known positions in metres.

Scenes (see docs/SERVICE.md, "Test data"):

* NIR-VIS-RS ``Desert/1``: reference = the visible image, given a UTM georeference at 1 m/px;
  frames = crops of the *real NIR band* (registered onto the visible grid with the dataset's
  ground-truth homography) along a diagonal path. Another band of the same ground: the
  "should work" case. Runs with SIFT always; with LLFE when trained weights are shipped.
* STGL ``stgl_boson``: reference = the Bing satellite image, frames = crops of the real FLIR
  Boson night-time thermal map along a path. The hard, real thermal case.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from affine import Affine

from models.registry import DEFAULT_MODEL, MODELS
from service.api import create_app
from service.api.live import LiveServer
from service.settings import Settings
from tests.conftest_tiles import write_geotiff
from tiles.extract import FeatureExtractor, load_extractor
from tiles.geodesy import haversine_m, map_to_lonlat, parse_crs
from tiles.index import IndexSettings, build_index

httpx = pytest.importorskip("httpx")
uvicorn = pytest.importorskip("uvicorn")

pytestmark = [pytest.mark.slow, pytest.mark.realdata]

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
CRS = "EPSG:32611"
WEST, NORTH = 400_000.0, 3_800_000.0
T0 = 1_717_000_000.0


def trained_model() -> str:
    """The model for trained-quality tests: IRFIX_MODEL if set, else the shipped default."""
    env = os.environ.get("IRFIX_MODEL")
    if env:
        return env
    if not MODELS[DEFAULT_MODEL].path.exists():
        pytest.skip(f"trained weights not shipped yet ({MODELS[DEFAULT_MODEL].path}); "
                    "set IRFIX_MODEL=/path/to.onnx to run with a checkpoint")
    return DEFAULT_MODEL


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data not present: {path}")
    return path


def geotiff_from_rgb(path: Path, rgb: np.ndarray, gsd_m: float) -> Path:
    return write_geotiff(path, np.moveaxis(rgb, -1, 0).copy(), crs=CRS,
                         transform=Affine(gsd_m, 0, WEST, 0, -gsd_m, NORTH))


def to_latlon(col: float, row: float, gsd_m: float) -> tuple[float, float]:
    lon, lat = map_to_lonlat(parse_crs(CRS), WEST + col * gsd_m, NORTH - row * gsd_m)
    return float(lat), float(lon)


def fly(tmp: Path, extractor: FeatureExtractor, reference: Path, frames: list[dict[str, Any]],
        tile_px: int) -> dict[str, Any]:
    """Index the reference, serve it, upload the flight in one request, wait, fetch the track;
    errors in metres of the fixes and of the smoothed track."""
    build_index(reference, tmp / "cache", extractor,
                IndexSettings(tile_px=tile_px, overlap_px=tile_px // 8))
    settings = Settings(caches=(tmp / "cache",), db=tmp / "service.sqlite")
    telemetry = [{k: v for k, v in f.items() if k in (
        "file", "timestamp", "lat", "lon", "prior_sigma_m", "heading_deg", "altitude_m",
        "hfov_deg")} for f in frames]
    files: list[tuple[str, tuple[str, bytes, str]]] = [
        ("files", (f["file"], f["data"], "image/png")) for f in frames[::-1]]
    files.append(("telemetry", ("telemetry.json", json.dumps(telemetry).encode(),
                                "application/json")))
    with LiveServer(create_app(settings, extractor=extractor)) as live, \
            httpx.Client(base_url=live.url, timeout=120) as http:
        assert http.get("/ready").json()["ready"] is True
        r = http.post("/flights/e2e/frames", files=files)
        assert r.status_code == 202, r.text
        job_url = r.json()["status_url"]
        deadline = time.monotonic() + 600
        while (job := http.get(job_url).json())["state"] not in ("done", "failed"):
            assert time.monotonic() < deadline, job
            time.sleep(0.25)
        assert job["state"] == "done", job
        traj = http.get("/trajectory/e2e").json()
        gpx = http.get("/trajectory/e2e", params={"format": "gpx"}).text
    truth = {f["file"]: (f["true_lat"], f["true_lon"]) for f in frames}
    assert [f["frame_id"] for f in traj["fixes"]] == [f["file"] for f in frames]
    fix_err, nees, statuses = [], [], []
    for fx in traj["fixes"]:
        statuses.append(fx["status"])
        if fx["status"] in ("ok", "low_confidence"):
            lat, lon = truth[fx["frame_id"]]
            fix_err.append(haversine_m(lat, lon, fx["lat"], fx["lon"]))
            e, n = _en_error(lat, lon, fx["lat"], fx["lon"])
            cov = np.array(fx["covariance_m"])
            nees.append(float(np.array([e, n]) @ np.linalg.solve(cov, np.array([e, n]))))
    track_err = [haversine_m(*truth[p["frame_id"]], p["lat"], p["lon"]) for p in traj["track"]]
    return {"statuses": statuses, "fix_err": fix_err, "track_err": track_err, "nees": nees,
            "fixes": traj["fixes"],
            "track": traj["track"], "job": job, "gpx": gpx}


def _en_error(lat: float, lon: float, lat2: float, lon2: float) -> tuple[float, float]:
    k = np.pi / 180 * 6_371_008.8
    return (lon2 - lon) * k * np.cos(np.radians(lat)), (lat2 - lat) * k


def nirvis_flight(n: int = 10) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """Desert/1: the visible reference and real NIR frames along a path (priors off by ~30 m,
    two frames without a prior)."""
    base = need(SHARED / "cross_modal" / "nirvis_rs" / "Desert")
    vis = cv2.cvtColor(cv2.imread(str(base / "VIS_1.png")), cv2.COLOR_BGR2RGB)
    nir_tf = cv2.imread(str(base / "NIR_TF_1.png"), cv2.IMREAD_GRAYSCALE)
    g = np.loadtxt(base / "GT_1.txt")  # VIS px → NIR_TF px
    nir = cv2.warpPerspective(nir_tf, np.linalg.inv(g), (vis.shape[1], vis.shape[0]),
                              flags=cv2.INTER_LINEAR)
    fw, fh = 224, 180
    frames = []
    for i in range(n):
        cx, cy = 150 + 22 * i, 160 + 18 * i  # frame centre, reference px
        x0, y0 = cx - fw // 2, cy - fh // 2
        ok, png = cv2.imencode(".png", nir[y0:y0 + fh, x0:x0 + fw])
        assert ok
        lat, lon = to_latlon(cx, cy, 1.0)
        plat, plon = to_latlon(cx + 25, cy + 15, 1.0)
        row: dict[str, Any] = {"file": f"nir_{i:02d}.png", "timestamp": T0 + 2.0 * i,
                               "heading_deg": 0.0, "data": png.tobytes(), "true_lat": lat,
                               "true_lon": lon}
        if i not in (4, 5):
            row.update(lat=plat, lon=plon, prior_sigma_m=40.0)
        frames.append(row)
    return vis, frames


def summary(result: dict[str, Any]) -> str:
    f, t = result["fix_err"], result["track_err"]
    return (f"statuses {result['statuses']}; fix error median {statistics.median(f):.2f} m "
            f"max {max(f):.2f} m; track median {statistics.median(t):.2f} m max {max(t):.2f} m; "
            f"mean NEES {np.mean(result['nees']):.2f}")


@pytest.fixture
def report(request: pytest.FixtureRequest) -> Iterator[dict[str, Any]]:
    out: dict[str, Any] = {}
    yield out
    if out:  # numbers for docs/BENCHMARKS.md, visible with -s or -rA
        print(f"\n{request.node.name}: {json.dumps(out)}")


@pytest.mark.parametrize("model", ["sift", "llfe"])
def test_nir_flight_against_visible_reference(tmp_path: Path, model: str,
                                              report: dict[str, Any]) -> None:
    vis, frames = nirvis_flight()
    extractor = load_extractor("sift" if model == "sift" else trained_model())
    ref = geotiff_from_rgb(tmp_path / "desert1.tif", vis, 1.0)
    result = fly(tmp_path, extractor, ref, frames, tile_px=256)
    report.update(model=extractor.name, summary=summary(result))
    good = [s for s in result["statuses"] if s in ("ok", "low_confidence")]
    assert len(good) >= 8, summary(result)
    assert statistics.median(result["fix_err"]) < 3.0, summary(result)
    assert max(result["fix_err"]) < 10.0, summary(result)
    assert statistics.median(result["track_err"]) < 3.0, summary(result)
    assert max(result["track_err"]) < 10.0, summary(result)
    # covariance calibration against ground truth: errors inside the 99 % ellipse
    inside = np.mean(np.array(result["nees"]) <= 9.21)
    assert inside >= 0.7, summary(result)
    assert result["gpx"].count("<trkpt") == len(frames)
    speed = [p["speed_mps"] for p in result["track"]][2:-2]
    assert np.median(speed) == pytest.approx(np.hypot(22, 18) / 2.0, rel=0.25)


@pytest.fixture(scope="module")
def stgl_flight(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The STGL night-thermal flight, uploaded once as one batch: 8 frames of the real FLIR
    Boson map along a diagonal path, priors 28 m off (σ 40 m), heading, altitude and FOV."""
    tmp_path = tmp_path_factory.mktemp("stgl")
    base = need(SHARED / "cross_modal" / "stgl_boson")
    extractor = load_extractor(trained_model())
    sat = cv2.cvtColor(cv2.imread(str(base / "satellite_1536.png")), cv2.COLOR_BGR2RGB)
    thermal = cv2.imread(str(base / "thermal_512.png"), cv2.IMREAD_UNCHANGED)
    crop = 256  # the reference is satellite[256:1280, 256:1280]: 1024 px at ~1 m
    ref = geotiff_from_rgb(tmp_path / "stgl.tif", np.ascontiguousarray(
        sat[crop:crop + 1024, crop:crop + 1024]), 1.0)
    fw, fh = 256, 208
    frames = []
    for i in range(8):
        tx, ty = 130 + 36 * i, 110 + 40 * i  # centre in thermal px
        x0, y0 = tx - fw // 2, ty - fh // 2
        ok, png = cv2.imencode(".png", thermal[y0:y0 + fh, x0:x0 + fw])
        assert ok
        cx, cy = tx + 512 - crop, ty + 512 - crop  # thermal px → reference px (GT.json)
        lat, lon = to_latlon(cx, cy, 1.0)
        plat, plon = to_latlon(cx - 20, cy + 20, 1.0)
        frames.append({"file": f"thermal_{i:02d}.png", "timestamp": T0 + 2.0 * i,
                       "heading_deg": 0.0, "lat": plat, "lon": plon, "prior_sigma_m": 40.0,
                       "altitude_m": fw / (2 * np.tan(np.radians(25.0))), "hfov_deg": 50.0,
                       "data": png.tobytes(), "true_lat": lat, "true_lon": lon})
    result = fly(tmp_path, extractor, ref, frames, tile_px=512)
    result["model"] = extractor.name
    return result


def test_stgl_thermal_flight_track_against_satellite(stgl_flight: dict[str, Any],
                                                     report: dict[str, Any]) -> None:
    """The flight's track: every frame placed within 10 m (±8 px ground truth, GT.json), the
    placement the frame-to-frame odometry contradicts rejected, no wrong ``ok``, and every
    point within 3σ of the truth."""
    r = stgl_flight
    report.update(model=r["model"], statuses=r["statuses"], fix_err=r["fix_err"],
                  track_err=r["track_err"])
    assert "ok" not in r["statuses"] or all(
        e <= 20.0 for e, s in zip(r["fix_err"], r["statuses"], strict=False) if s == "ok")
    assert max(r["track_err"]) < 10.0, r["track_err"]
    for fx, err in zip(r["fixes"], r["fix_err"], strict=True):
        point = next(p for p in r["track"] if p["frame_id"] == fx["frame_id"])
        assert point["gated"] == (err > 50.0), (fx["frame_id"], err)  # the 180 m placement
        assert err > 50.0 or point["source"] == "fix"
    for p, err in zip(r["track"], r["track_err"], strict=True):
        assert err < 3.0 * p["sigma_m"], (p["frame_id"], err, p["sigma_m"])
    steps = [fx["odometry"] for fx in r["fixes"][1:]]
    assert all("d_east_m" in s for s in steps), steps


def test_stgl_thermal_fixes_frame_by_frame(stgl_flight: dict[str, Any]) -> None:
    """The dense stage frame by frame, each frame searched around its own telemetry: most
    frames within 10 m (measured: 6 of 8; 180, 10.4, 6.0, 4.8, 5.5, 5.1, 9.7, 2.1 m). A
    placement alone is ``low_confidence``; the flight confirms a run of four placements that
    moved as the odometry says (``service.confirmation``): frames 1–4 when frame 4 arrives,
    then each later one. Frame 0, 180 m off, stays ``low_confidence``; no ``ok`` is wrong
    (> 20 m, the ±8 px truth included), and all but frame 1 (10.4 m) are within 10 m."""
    errors, statuses = stgl_flight["fix_err"], stgl_flight["statuses"]
    assert statistics.median(errors) < 10.0, errors
    assert sum(e < 10.0 for e in errors) > len(errors) / 2, errors
    assert statuses == ["low_confidence"] + ["ok"] * 7, statuses
    ok = [e for e, s in zip(errors, statuses, strict=True) if s == "ok"]
    assert max(ok) < 20.0 and sum(e < 10.0 for e in ok) >= 6, (errors, statuses)
    assert all("confirmation" in fx["diagnostics"] for fx in stgl_flight["fixes"]
               if fx["status"] == "ok")
