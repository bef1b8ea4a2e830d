"""``irfix localize``: one command from a reference GeoTIFF and frames to fixes.

A synthetic textured UTM GeoTIFF with frames cropped from it (always), the real rasterio COG
and the README's Landsat-5 red/NIR demo pair (../shared/data, skipped when absent); the
answer is compared with ``POST /localize`` on the same cache; caches under ``tmp_path`` only.
"""

from __future__ import annotations

import json
import os
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import rasterio
from fastapi.testclient import TestClient

import service.commands.localize as cli_localize
from models.registry import DEFAULT_MODEL, MODELS
from service.api import create_app
from service.cli import main
from service.jobs import observations
from service.settings import Settings
from service.store import Store
from service.trajectory import assemble
from tests.conftest_tiles import utm_geotiff, write_geotiff
from tiles.geodesy import haversine_m, map_to_lonlat, parse_crs
from tiles.raster import open_reference

MODEL = DEFAULT_MODEL if MODELS[DEFAULT_MODEL].path.exists() else "sift"
FW, FH = 256, 208
T0 = 1_717_000_000.0
COMPARED = ("status", "reason", "lat", "lon", "x", "y", "crs", "homography", "homography_px",
            "footprint", "heading_deg", "frame_gsd_m", "inliers", "matches", "inlier_ratio",
            "rmse_px", "rmse_m", "covariance_m", "sigma_m", "prior_distance_m")


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A 1000×800 px, 0.5 m textured UTM reference and two frames cropped from it (another
    tone curve, one 16-bit), with their true centres."""
    tmp = tmp_path_factory.mktemp("localize")
    tif = utm_geotiff(tmp / "ref.tif", height=800, width=1000, gsd_m=0.5, nodata_corner=False,
                      seed=5)
    with open_reference(tif) as reader:
        pixels = reader.read_bounds(reader.frame.bounds).pixels
        frame = reader.frame
    crs = parse_crs(frame.crs)

    def truth(col: float, row: float) -> tuple[float, float]:
        lon, lat = map_to_lonlat(crs, frame.west + col * frame.gsd_m,
                                 frame.north - row * frame.gsd_m)
        return float(lat), float(lon)

    frames = []
    (tmp / "frames").mkdir()
    for i, (col, row, bits) in enumerate(((400, 300, 8), (560, 420, 16))):
        path = write_frame(tmp / "frames" / f"frame{i}.png", pixels, col, row, bits)
        os.utime(path, (T0 + 2 * i, T0 + 2 * i))
        frames.append((path, truth(col, row)))
    return {"tmp": tmp, "tif": tif, "frames": frames, "centre": truth(500, 400),
            "root": tmp / "cache"}


def write_frame(path: Path, pixels: np.ndarray, col: int, row: int, bits: int) -> Path:
    rgb = pixels[row - FH // 2:row + FH // 2, col - FW // 2:col + FW // 2]
    grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    img = (grey.astype(np.uint16) * 200 + 1000 if bits == 16
           else (255 * (grey / 255.0) ** 0.6).astype(np.uint8))
    assert cv2.imwrite(str(path), img)
    return path


def run_cli(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    try:
        rc = main(["localize", *map(str, argv)])
    except SystemExit as exc:  # argparse
        rc = int(exc.code or 0)
    out, err = capsys.readouterr()
    return rc, out, err


def prior_args(lat: float, lon: float) -> list[object]:
    return ["--lat", lat, "--lon", lon, "--model", MODEL]


def only_dir(root: Path) -> Path:
    entries = list(root.iterdir())
    assert len(entries) == 1, entries
    return entries[0]


def snapshot(directory: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(directory)): (p.stat().st_mtime_ns, p.stat().st_size)
            for p in [directory, *directory.rglob("*")]}


def test_frames_are_localized_as_post_localize_does(
        world: dict[str, Any], capsys: pytest.CaptureFixture[str]) -> None:
    lat, lon = world["centre"]
    paths = [p for p, _ in world["frames"]]
    rc, out, err = run_cli(capsys, world["tif"], *paths, *prior_args(lat, lon), "--json",
                           "--cache", world["root"])
    assert rc == 0, err
    assert "indexing" in err and "2 frame(s): 2 ok" in err
    fixes = [json.loads(line) for line in out.splitlines()]
    assert [f["frame_id"] for f in fixes] == ["frame0.png", "frame1.png"]
    for fix, (_, (t_lat, t_lon)) in zip(fixes, world["frames"], strict=True):
        assert fix["status"] == "ok", fix["reason"]
        assert haversine_m(fix["lat"], fix["lon"], t_lat, t_lon) < 3.0
        assert fix["diagnostics"]["time_source"] == "mtime"
    assert [f["t"] for f in fixes] == [T0, T0 + 2]
    assert fixes[1]["diagnostics"]["frame_dtype"] == "uint16"
    settings = Settings(caches=(only_dir(world["root"]),), db=world["tmp"] / "api.sqlite",
                        model=MODEL)
    with TestClient(create_app(settings)) as client:
        for fix, path in zip(fixes, paths, strict=True):
            r = client.post("/localize", data={"lat": str(lat), "lon": str(lon)},
                            files={"frame": (path.name, path.read_bytes(), "image/png")})
            assert r.status_code == 200, r.text
            api = r.json()
            assert {k: fix[k] for k in COMPARED} == {k: api[k] for k in COMPARED}
            assert fix["diagnostics"]["hypotheses"] == api["diagnostics"]["hypotheses"]
            assert set(api) <= set(fix) and set(api["timings_ms"]) == set(fix["timings_ms"])


def test_human_output_has_position_sigma_ellipse_inliers_and_time(
        world: dict[str, Any], capsys: pytest.CaptureFixture[str]) -> None:
    lat, lon = world["centre"]
    path = world["frames"][0][0]
    rc, out, err = run_cli(capsys, world["tif"], path, *prior_args(lat, lon),
                           "--cache", world["root"])
    assert rc == 0, err
    line = out.strip()
    assert line.startswith("frame0.png  ok  lat ") and len(out.splitlines()) == 1
    for word in ("σ ", " m  ellipse ", "°", "inliers ", " ms"):
        assert word in line
    lat_s, lon_s = line.split("lat ")[1].split("  ")[0].split(" lon ")
    assert len(lat_s.split(".")[1]) == 7 and len(lon_s.split(".")[1]) == 7
    assert haversine_m(float(lat_s), float(lon_s), *world["frames"][0][1]) < 3.0


def test_error_ellipse_axes_and_orientation() -> None:
    major, minor, azimuth = cli_localize.error_ellipse([[1.0, 0.0], [0.0, 4.0]])
    assert (major, minor, azimuth) == pytest.approx((2.0, 1.0, 0.0))
    major, minor, azimuth = cli_localize.error_ellipse([[2.5, 1.5], [1.5, 2.5]])
    assert (major, minor, azimuth) == pytest.approx((2.0, 1.0, 45.0))  # north-east


def test_the_cache_is_reused_and_an_interrupted_index_leaves_nothing(
        world: dict[str, Any], capsys: pytest.CaptureFixture[str], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    lat, lon = world["centre"]
    frame = world["frames"][0][0]
    args = [world["tif"], frame, *prior_args(lat, lon), "--cache", tmp_path / "root"]
    real_build = cli_localize.build_with_progress

    def interrupted(*a: Any, **k: Any) -> Any:
        real_build(*a, **k)  # complete in the build directory, then Ctrl-C before the rename
        raise KeyboardInterrupt

    monkeypatch.setattr(cli_localize, "build_with_progress", interrupted)
    assert run_cli(capsys, *args)[0] == 130  # service.cli: "irfix: interrupted"
    assert list((tmp_path / "root").iterdir()) == []
    monkeypatch.setattr(cli_localize, "build_with_progress", real_build)
    (tmp_path / "root" / ".partial-x-999999999-0123abcd").mkdir()  # a dead run's leftovers
    rc, first_out, err = run_cli(capsys, *args)
    assert rc == 0 and "indexing" in err and "using cached index" not in err
    cache = only_dir(tmp_path / "root")
    before = snapshot(cache)
    rc, second_out, err = run_cli(capsys, *args)
    assert rc == 0 and f"using cached index {cache}" in err and "indexing" not in err
    assert snapshot(cache) == before and only_dir(tmp_path / "root") == cache
    assert first_out.split("inliers")[0] == second_out.split("inliers")[0]
    (cache / "manifest.json").write_text("{")  # a damaged cache is not trusted: rebuilt
    rc, third_out, err = run_cli(capsys, *args)
    assert rc == 0 and "indexing" in err and only_dir(tmp_path / "root") == cache
    assert third_out.split("inliers")[0] == first_out.split("inliers")[0]


def test_bad_input_exits_2_naming_the_problem_and_writes_nothing(
        world: dict[str, Any], capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    lat, lon = world["centre"]
    frame = world["frames"][0][0]
    plain = write_geotiff(tmp_path / "plain.tif", np.full((1, 64, 64), 7, np.uint8), crs=None,
                          transform=None)
    junk = tmp_path / "junk.png"
    junk.write_text("not an image")
    root = tmp_path / "root"
    cases = [
        ([plain, frame, *prior_args(lat, lon)], "not georeferenced"),
        ([world["tif"], frame, *prior_args(lat + 1.0, lon)], "outside the reference"),
        ([world["tif"], junk, *prior_args(lat, lon)], "junk.png"),
        ([world["tif"], tmp_path / "missing.png", *prior_args(lat, lon)], "missing.png"),
        ([tmp_path / "missing.tif", frame, *prior_args(lat, lon)], "missing.tif"),
        ([world["tif"], frame, *prior_args(95.0, lon)], "lat 95.0"),
        ([world["tif"], frame, *prior_args(lat, lon), "--flight", "F"], "--db"),
        ([world["tif"], frame, *prior_args(lat, lon), "--flight", "a/b", "--db",
          tmp_path / "db.sqlite"], "flight id"),
    ]
    for argv, words in cases:
        rc, out, err = run_cli(capsys, *argv, "--cache", root)
        assert rc == 2, (argv, err)
        assert err.startswith("irfix localize: error: ") and words in err, err
        assert len(err.strip().splitlines()) == 1 and out == ""
        assert not root.exists() and not (tmp_path / "db.sqlite").exists()


def test_an_unmatchable_frame_exits_1_with_status_and_reason(
        world: dict[str, Any], capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    lat, lon = world["centre"]
    noise = tmp_path / "noise.png"
    cv2.imwrite(str(noise), np.random.default_rng(1).integers(0, 256, (FH, FW), np.uint8))
    # north-up, known scale: one hypothesis (altitude for 0.5 m/px over 256 px at 60° HFOV)
    rc, out, err = run_cli(capsys, world["tif"], noise, *prior_args(lat, lon), "--cache",
                           world["root"], "--heading-deg", 0, "--hfov-deg", 60,
                           "--altitude-m", 0.5 * FW / 2 / np.tan(np.radians(30)))
    assert rc == 1, err
    assert out.startswith("noise.png  no_match") or out.startswith("noise.png  low_confidence")
    assert "reason: " in out and "0 ok, 1 not localized" in err


def test_a_flight_is_stored_and_served_as_a_trajectory(
        world: dict[str, Any], capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    lat, lon = world["centre"]
    db = tmp_path / "flights.sqlite"
    folder = world["tmp"] / "frames"  # frame0.png, frame1.png (in name order)
    rc, out, err = run_cli(capsys, world["tif"], folder, *prior_args(lat, lon), "--cache",
                           world["root"], "--json", "--flight", "F1", "--db", db)
    assert rc == 0, err
    assert "GET /trajectory/F1" in err
    printed = [json.loads(line) for line in out.splitlines()]
    with Store(db) as store:
        fixes = store.fixes("F1")
    assert [f["frame_id"] for f in fixes] == ["frame0.png", "frame1.png"]
    assert [f["t"] for f in fixes] == [T0, T0 + 2]
    assert [(f["lat"], f["lon"]) for f in fixes] == [(f["lat"], f["lon"]) for f in printed]
    track = assemble(observations(fixes))
    assert len(track.points) == 2
    settings = Settings(caches=(only_dir(world["root"]),), db=db, model=MODEL)
    with TestClient(create_app(settings)) as client:
        traj = client.get("/trajectory/F1").json()
    assert [f["frame_id"] for f in traj["fixes"]] == ["frame0.png", "frame1.png"]
    assert len(traj["track"]) == 2


def real(shared_data: Path, relative: str) -> Path:
    path = shared_data / relative
    if not path.exists():
        pytest.skip(f"real data not present: {path}")
    return path


def test_real_cog_reference_with_a_cropped_16_bit_frame(
        shared_data: Path, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    cog = real(shared_data, "geotiff/rasterio/cogeo.tif")
    col, row = 600, 420
    with rasterio.open(cog) as src:
        rgb = np.moveaxis(src.read(), 0, -1)
        x, y = src.xy(row, col, offset="ul")
        t_lon, t_lat = map_to_lonlat(parse_crs(src.crs.to_wkt()), x, y)
    frame = write_frame(tmp_path / "cog_frame.png", rgb, col, row, 16)
    rc, out, err = run_cli(capsys, cog, frame, *prior_args(t_lat + 0.0003, t_lon - 0.0003),
                           "--json", "--cache", tmp_path / "root")
    assert rc == 0, err
    fix = json.loads(out)
    assert fix["status"] == "ok"
    assert haversine_m(fix["lat"], fix["lon"], t_lat, t_lon) < 3.0


def test_readme_demo_landsat5_red_reference_nir_frame(
        shared_data: Path, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    base = "cross_modal/landsat5_tm/LT52240631988227CUB02"
    red, nir = real(shared_data, f"{base}_B3.TIF"), real(shared_data, f"{base}_B4.TIF")
    with rasterio.open(red) as src:  # same grid: the truth is the reference's centre
        x, y = src.xy(src.height / 2, src.width / 2, offset="ul")
        t_lon, t_lat = map_to_lonlat(parse_crs(src.crs.to_wkt()), x, y)
    rc, out, err = run_cli(capsys, red, nir, *prior_args(-3.75, -49.89), "--cache",
                           tmp_path / "root")
    assert rc == 0, err
    assert out.startswith("LT52240631988227CUB02_B4.TIF  ok  lat -3.75")
    lat, lon = (float(v) for v in out.split("lat ")[1].split("  ")[0].split(" lon "))
    assert haversine_m(lat, lon, float(t_lat), float(t_lon)) < 60.0  # 2 px of 30 m


def test_frame_time_comes_from_xmp_else_the_file_mtime(shared_data: Path,
                                                       tmp_path: Path) -> None:
    rjpeg = real(shared_data, "uav_thermal/h20t_leipzig/DJI_20220602143532_0191_T.JPG")
    t, source = cli_localize.frame_time(rjpeg, rjpeg.read_bytes())
    assert source == "xmp"
    assert t == datetime(2022, 6, 2, 14, 35, 32, tzinfo=timezone(timedelta(hours=2))).timestamp()
    png = tmp_path / "f.png"
    png.write_bytes(b"x")
    os.utime(png, (T0, T0))
    assert cli_localize.frame_time(png, b"x") == (T0, "mtime")
