"""API hygiene found by fuzzing and use: 405 carries ``Allow``, empty optional numeric form
fields mean "not given", a prior far outside every reference is 422 even where the
reference's projection blows up, and ``/references`` shows no server path."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from rasterio.transform import Affine

from service.api import create_app
from service.settings import Settings
from tests.conftest_tiles import textured, write_geotiff
from tests.test_service_api import client, frame_png, is_problem, latlon, world  # noqa: F401
from tiles.extract import SiftExtractor
from tiles.geodesy import distance_to_lonlat_bounds_m, haversine_m
from tiles.index import IndexSettings, build_index
from tiles.store import open_store


def test_405_names_the_allowed_methods(client: TestClient) -> None:  # noqa: F811
    for method, path, allow in (("PUT", "/localize", "POST"), ("DELETE", "/health", "GET"),
                                ("POST", "/trajectory/x", "GET")):
        r = client.request(method, path)
        is_problem(r, 405)
        assert r.headers["allow"] == allow


def test_empty_optional_numeric_fields_mean_not_given(client: TestClient,  # noqa: F811
                                                      world: dict[str, Any]) -> None:  # noqa: F811
    lat, lon = latlon(world, 500, 400)
    png = frame_png(world, 500, 400)
    empty = {k: "" for k in ("prior_sigma_m", "altitude_m", "heading_deg", "hfov_deg",
                             "timestamp", "replace")}
    r = client.post("/localize", files={"frame": ("a.png", png, "image/png")},
                    data={"lat": str(lat), "lon": str(lon), **empty})
    assert r.status_code == 200 and r.json()["status"] == "ok", r.text
    r = client.post("/flights/empty-fields/frames", files=[("files", ("a.png", png,
                                                                       "image/png"))],
                    data={"lat": str(lat), "lon": str(lon),
                          **{k: v for k, v in empty.items() if k != "timestamp"}})
    assert r.status_code == 202, r.text
    is_problem(client.post("/localize", files={"frame": ("a.png", png, "image/png")},
                           data={"lat": "", "lon": str(lon)}), 422, "lat")


def test_references_show_no_server_path(client: TestClient, world: dict[str, Any],  # noqa: F811
                                        ) -> None:
    text = client.get("/references").text
    assert str(world["cache"]) not in text and str(world["tmp"]) not in text
    assert json.loads(text)[0]["name"] == world["cache"].name


@pytest.fixture(scope="module")
def california(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small reference in UTM zone 10N: at (0, 0), 123° from its central meridian, the
    projection's scale factor is infinite."""
    tmp = tmp_path_factory.mktemp("utm10")
    data = textured(320, 320, 1, "uint8", 4)
    data[data == 0] = 1
    tif = write_geotiff(tmp / "ref.tif", data, crs="EPSG:32610",
                        transform=Affine(1.0, 0, 550_000.0, 0, -1.0, 4_180_000.0), nodata=0)
    build_index(tif, tmp / "cache", SiftExtractor(), IndexSettings(tile_px=256, overlap_px=32))
    return tmp / "cache"


def test_a_prior_far_outside_is_not_searched_where_the_projection_blows_up(
        california: Path, tmp_path: Path) -> None:
    with open_store(california) as store:
        index = store.spatial_index()
        assert index.in_circle(0.0, 0.0, 2000.0)  # the raw map-unit circle covers it all
        assert store.tiles_in_circle(0.0, 0.0, 2000.0) == []
        b = store.manifest.lonlat_bounds
        lat, lon = (b.south + b.north) / 2, (b.west + b.east) / 2
        assert store.tiles_in_circle(lat, lon, 50.0)
    settings = Settings(caches=(california,), db=tmp_path / "db.sqlite", model="sift")
    png = np.zeros((64, 64), np.uint8).tobytes()  # never decoded: refused before
    with TestClient(create_app(settings)) as c:
        for lat0, lon0 in ((0.0, 0.0), (-37.8, 144.9), (lat, lon + 3.0)):
            is_problem(c.post("/localize", files={"frame": ("a.raw", png, "image/png")},
                              data={"lat": str(lat0), "lon": str(lon0)}),
                       422, "outside every loaded reference")


def test_distance_to_a_lonlat_box() -> None:
    box = (10.0, 50.0, 11.0, 51.0)
    assert distance_to_lonlat_bounds_m(50.5, 10.5, *box) == 0.0
    assert distance_to_lonlat_bounds_m(52.0, 10.5, *box) == pytest.approx(
        haversine_m(52.0, 10.5, 51.0, 10.5))
    assert distance_to_lonlat_bounds_m(50.5, 12.0, *box) == pytest.approx(
        haversine_m(50.5, 12.0, 50.5, 11.0))
    # a box across the antimeridian (west > east)
    assert distance_to_lonlat_bounds_m(0.0, 179.9, 179.0, -1.0, -179.0, 1.0) == 0.0
    assert distance_to_lonlat_bounds_m(0.0, -178.0, 179.0, -1.0, -179.0, 1.0) == pytest.approx(
        haversine_m(0.0, -178.0, 0.0, -179.0))
