"""The trajectory exports open in GIS tools: each GeoJSON layer converts with GDAL's
``ogr2ogr`` to a GeoPackage and a Shapefile without an error or warning, and ``ogrinfo``
reads back one layer of one geometry type with our features; the GPX reads as GPX with each
track point's σ in metres. Skips, saying why, when GDAL's tools are absent (Debian
``gdal-bin``, installed by ``.ci/run``)."""

from __future__ import annotations

import math
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from service.settings import Settings
from service.store import Store
from tests.test_service_api import latlon, world  # noqa: F401  (module fixture)

pytestmark = pytest.mark.skipif(shutil.which("ogr2ogr") is None or shutil.which("ogrinfo")
                                is None, reason="GDAL's ogr2ogr/ogrinfo not installed "
                                                "(Debian gdal-bin)")
N = 8


def run(*args: str) -> str:
    out = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "ERROR" not in out.stderr and "Warning" not in out.stderr, out.stderr
    return out.stdout


SHAPEFILE = ("-mapFieldType", "DateTime=String")
"""A Shapefile has no date-time field type (a time of day would be cut to a date): ISO times
go over as text, as docs/SERVICE.md says; ``t`` (epoch seconds) is a number anyway."""


@pytest.fixture(scope="module")
def exports(world: dict[str, Any], tmp_path_factory: pytest.TempPathFactory,  # noqa: F811
            ) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("gdal")
    db = tmp / "db.sqlite"
    with Store(db) as store:
        for i in range(N):  # a straight 5 m/s line of fixes, one no_match among them
            lat, lon = latlon(world, 300 + 10 * i, 400)
            ok = i != 3
            store.put_fix("gis-1", f"f{i}.png", 1000.0 + i, {
                "status": "ok" if ok else "no_match", "reason": "" if ok else "few inliers",
                "lat": lat if ok else None, "lon": lon if ok else None,
                "sigma_m": 1.0 if ok else None, "inliers": 40 if ok else 3,
                "covariance_m": [[1.0, 0.0], [0.0, 1.0]] if ok else None,
                "time": f"1970-01-01T00:16:{40 + i:02d}.000Z"})
    settings = Settings(caches=(world["cache"],), db=db, model="sift")
    out: dict[str, Path] = {}
    with TestClient(create_app(settings)) as c:
        for layer in ("track", "points", "fixes"):
            r = c.get("/trajectory/gis-1", params={"format": "geojson", "layer": layer})
            assert r.status_code == 200, r.text
            out[layer] = tmp / f"{layer}.geojson"
            out[layer].write_bytes(r.content)
        out["gpx"] = tmp / "track.gpx"
        out["gpx"].write_bytes(c.get("/trajectory/gis-1", params={"format": "gpx"}).content)
    return out


@pytest.mark.parametrize(("layer", "geometry", "count"), [
    ("track", "Line String", 1), ("points", "Point", N), ("fixes", "Point", N - 1)])
def test_each_geojson_layer_converts_to_geopackage_and_shapefile(
        exports: dict[str, Path], tmp_path: Path, layer: str, geometry: str, count: int) -> None:
    src = exports[layer]
    info = run("ogrinfo", "-ro", "-al", "-so", str(src))
    assert f"Geometry: {geometry}" in info and f"Feature Count: {count}" in info, info
    for driver, name, extra in (("GPKG", "out.gpkg", ()),
                                ("ESRI Shapefile", "out.shp", SHAPEFILE)):
        dst = tmp_path / name
        run("ogr2ogr", "-f", driver, *extra, str(dst), str(src))
        back = run("ogrinfo", "-ro", "-al", "-so", str(dst))
        assert f"Geometry: {geometry}" in back and f"Feature Count: {count}" in back, back
        if layer == "fixes":
            rows = run("ogrinfo", "-ro", "-al", "-q", str(dst))
            assert rows.count("status (String) = ok") == count, rows
            assert "f0.png" in rows and "f3.png" not in rows  # no position, no point
            assert "1970-01-01T00:16:47" in rows.replace("/", "-").replace(" ", "T"), rows


def test_gpx_reads_as_gpx_with_sigma_in_metres(exports: dict[str, Path]) -> None:
    import os

    env = {**os.environ, "GPX_USE_EXTENSIONS": "YES"}
    out = subprocess.run(["ogrinfo", "-ro", "-q", str(exports["gpx"]), "track_points"],
                         capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 0, out.stderr
    sigmas = [float(line.split("=")[1]) for line in out.stdout.splitlines()
              if "irfix_sigma_m" in line and "=" in line]
    assert len(sigmas) == N and all(0 < s < 5 and math.isfinite(s) for s in sigmas), out.stdout
    assert "hdop" not in exports["gpx"].read_text()
    waypoints = run("ogrinfo", "-ro", "-so", str(exports["gpx"]), "waypoints")
    assert f"Feature Count: {N - 1}" in waypoints, waypoints
