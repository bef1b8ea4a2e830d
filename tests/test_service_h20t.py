"""The real DJI H20T thermal sequence as a GNSS-denied flight: one batch upload of the 24 R-JPEG
frames and the DJI telemetry export with every position removed but the first (the last GNSS
fix before denial), the reference unable to place any frame (there is no imagery of the site:
a synthetic reference stands in) — so every position comes from the frame-to-frame odometry on
the raw 16-bit frames, checked against the GNSS track.
"""

from __future__ import annotations

import csv
import io
import itertools
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyproj
import pytest
from affine import Affine
from fastapi.testclient import TestClient

from service.api import create_app
from service.settings import Settings
from tests.conftest_tiles import textured, write_geotiff
from tiles.extract import SiftExtractor
from tiles.geodesy import haversine_m, lonlat_to_map
from tiles.index import IndexSettings, build_index

pytestmark = [pytest.mark.slow, pytest.mark.realdata]

SEQUENCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "uav_thermal" / \
    "h20t_leipzig"
HFOV_DEG = math.degrees(2 * math.atan(640 * 12e-3 / 2 / 13.5))  # 13.5 mm lens, 12 µm pitch
DRIFT_XFAIL = ("odometry alone drifts more than 3 % of the distance flown: 8.7 % at most "
               "(frame 3, 1.5 m after 17.7 m), 5.6 % at the end (7.6 m after 135.6 m); the "
               "image's top edge faces ~9.4° while GimbalYawDegree says 6.0°, a 3.4° offset "
               "that alone is 6 % of every step (see docs/BENCHMARKS.md, frame-to-frame "
               "odometry)")


def _upload(client: TestClient, flight: str, rows: list[dict[str, str]], *, gnss_all: bool,
            form: dict[str, str]) -> dict[str, Any]:
    """The frames of ``rows`` and their DJI telemetry as one batch upload, every position
    removed but the first (``gnss_all``: none removed, σ 3 m); the flight's trajectory."""
    tele = io.StringIO()
    writer = csv.writer(tele)
    writer.writerow(["file", "datetime", "GpsLatitude", "GpsLongitude", "prior_sigma_m",
                     "GimbalYawDegree", "LRFTargetDistance"])
    for i, r in enumerate(rows):
        gnss = gnss_all or i == 0
        writer.writerow([r["file"], r["datetime"], r["GpsLatitude"] if gnss else "",
                         r["GpsLongitude"] if gnss else "", 3.0 if gnss else "",
                         r["GimbalYawDegree"], r["LRFTargetDistance"]])
    files = [("files", (r["file"], (SEQUENCE / r["file"]).read_bytes(), "image/jpeg"))
             for r in rows]
    files.append(("telemetry", ("telemetry.csv", tele.getvalue().encode(), "text/csv")))
    r = client.post(f"/flights/{flight}/frames", files=files,
                    data={"hfov_deg": str(HFOV_DEG), **form})
    assert r.status_code == 202, r.text
    deadline = time.monotonic() + 300
    while (job := client.get(r.json()["status_url"]).json())["state"] not in ("done", "failed"):
        assert time.monotonic() < deadline, job
        time.sleep(0.2)
    assert job["state"] == "done", job
    return dict(client.get(f"/trajectory/{flight}").json())


def _errors(rows: list[dict[str, str]], traj: dict[str, Any]) -> tuple[list[float], np.ndarray]:
    """Each track point's distance to its GNSS fix, and the distance flown (GNSS path)."""
    gnss = [(float(r["GpsLatitude"]), float(r["GpsLongitude"])) for r in rows]
    flown = np.concatenate([[0.0], np.cumsum([haversine_m(*a, *b)
                                              for a, b in itertools.pairwise(gnss)])])
    errors = [haversine_m(*g, p["lat"], p["lon"]) for g, p in zip(gnss, traj["track"],
                                                                   strict=True)]
    return errors, flown


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Any:
    if not (SEQUENCE / "trajectory_from_xmp.csv").exists():
        pytest.skip(f"real data not present: {SEQUENCE}")
    tmp = tmp_path_factory.mktemp("h20t")
    rows = _rows()
    lat0, lon0 = float(rows[0]["GpsLatitude"]), float(rows[0]["GpsLongitude"])
    crs = pyproj.CRS.from_epsg(32633)
    x0, y0 = lonlat_to_map(crs, lon0, lat0)
    ref = write_geotiff(tmp / "ref.tif", textured(400, 400, 3, "uint8", 3), crs="EPSG:32633",
                        transform=Affine(1.0, 0, x0 - 200.0, 0, -1.0, y0 + 270.0))
    build_index(ref, tmp / "cache", SiftExtractor(), IndexSettings(tile_px=256, overlap_px=32))
    settings = Settings(caches=(tmp / "cache",), db=tmp / "db.sqlite", model="sift",
                        dense="off")
    with TestClient(create_app(settings)) as c:
        yield c


def _rows() -> list[dict[str, str]]:
    return list(csv.DictReader((SEQUENCE / "trajectory_from_xmp.csv").open(newline="")))


@pytest.fixture(scope="module")
def denied_flight(client: TestClient) -> dict[str, Any]:
    rows = _rows()
    traj = _upload(client, "h20t", rows, gnss_all=False, form={})
    errors, flown = _errors(rows, traj)
    return {"traj": traj, "errors": errors, "flown": flown}


def test_every_frame_gets_a_position_by_odometry(denied_flight: dict[str, Any]) -> None:
    traj, errors = denied_flight["traj"], denied_flight["errors"]
    assert len(traj["track"]) == 24
    assert {f["status"] for f in traj["fixes"]} == {"no_match"}
    assert all("d_east_m" in f["odometry"] for f in traj["fixes"][1:])
    assert {p["source"] for p in traj["track"]} == {"odometry"}
    sigmas = [p["sigma_m"] for p in traj["track"]]
    assert all(b > a for a, b in itertools.pairwise(sigmas))  # it grows
    # a plain SIFT odometry drifts 31.6 % here (42.8 m, docs/BENCHMARKS.md); ours:
    assert errors[-1] < 0.10 * denied_flight["flown"][-1], errors
    # the laser ranges through canopy gaps (frames 5 and 7) are left out of the GSD: without
    # that the drift reaches 13.6 % at frame 8
    flown = denied_flight["flown"]
    assert max(e / f for e, f in zip(errors[1:], flown[1:], strict=True)) < 0.10, errors


@pytest.mark.xfail(strict=True, reason=DRIFT_XFAIL)
def test_odometry_drift_within_3_percent_of_the_distance_flown(
        denied_flight: dict[str, Any]) -> None:
    drift = [e / f for e, f in zip(denied_flight["errors"][1:], denied_flight["flown"][1:],
                                   strict=True)]
    assert max(drift) <= 0.03, [round(100 * d, 1) for d in drift]


def test_a_boresight_calibrated_on_one_half_reduces_the_drift_of_the_other(
        client: TestClient) -> None:
    """Frames 12–23 flown with GNSS give the camera's heading offset (the image's top edge
    faces ~3.4° clockwise of GimbalYawDegree); frames 0–11, denied after the first, uploaded
    with it as heading_offset_deg drift 1.9 % by their end instead of 5.5 %."""
    rows = _rows()
    calibration = _upload(client, "h20t-gnss", rows[12:], gnss_all=True, form={})
    offset = calibration["heading_offset"]
    assert offset is not None and offset["steps"] == 11, offset
    assert offset["deg"] == pytest.approx(3.4, abs=0.3) and offset["sigma_deg"] < 0.3
    plain, flown = _errors(rows[:12], _upload(client, "h20t-a", rows[:12], gnss_all=False,
                                              form={}))
    fixed, _ = _errors(rows[:12], _upload(client, "h20t-a-cal", rows[:12], gnss_all=False,
                                          form={"heading_offset_deg": str(offset["deg"])}))
    assert plain[-1] > 0.05 * flown[-1]
    assert fixed[-1] < 0.03 * flown[-1]
    assert sum(fixed[1:]) < 0.6 * sum(plain[1:])
