"""Map tiles, the browser pages, browser sign-in and the vendored files (no browser here:
tests/test_viewer_browser.py drives Chromium)."""

from __future__ import annotations

import hashlib
import json
import re
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import morecantile
import numpy as np
import pytest
from affine import Affine
from fastapi.testclient import TestClient

from service.api import create_app
from service.api.maptiles import stretch_range
from service.api.security import SESSION_COOKIE, KeyRing, parse_key
from service.settings import Settings
from tests.conftest import REPO
from tests.conftest_tiles import utm_geotiff, write_geotiff
from tiles.extract import SiftExtractor
from tiles.geodesy import parse_crs, transformer
from tiles.index import IndexSettings, build_index

WEB = morecantile.tms.get("WebMercatorQuad")
STATIC = REPO / "service" / "api" / "static"
VENDOR = STATIC / "vendor"
KEY = "viewer-k3y-0123456789abcdef"


@pytest.fixture(scope="module")
def refs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Two indexed references: 8-bit RGB with a nodata corner, and 16-bit grey elsewhere."""
    tmp = tmp_path_factory.mktemp("viewer")
    rgb = utm_geotiff(tmp / "rgb.tif", height=512, width=640, gsd_m=0.5, seed=7)
    rng = np.random.default_rng(1)
    grey = (rng.normal(20000, 2000, (1, 400, 400)).clip(0, 65535).astype(np.uint16))
    grey[0, :200, :200] = cv2.GaussianBlur(grey[0, :200, :200], (0, 0), 3)
    g16 = write_geotiff(tmp / "g16.tif", grey, crs="EPSG:32633",
                        transform=Affine(1.0, 0, 610_000.0, 0, -1.0, 5_340_000.0))
    caches = []
    for tif in (rgb, g16):
        build_index(tif, tmp / tif.stem, SiftExtractor(), IndexSettings(tile_px=256,
                                                                        overlap_px=32))
        caches.append(tmp / tif.stem)
    return {"tmp": tmp, "rgb": rgb, "g16": g16, "caches": tuple(caches)}


@pytest.fixture(scope="module")
def client(refs: dict[str, Any]) -> Iterator[TestClient]:
    settings = Settings(caches=refs["caches"], db=refs["tmp"] / "db.sqlite", model="sift")
    with TestClient(create_app(settings, extractor=SiftExtractor())) as c:
        yield c


@pytest.fixture(scope="module")
def keyed(refs: dict[str, Any]) -> Iterator[TestClient]:
    settings = Settings(caches=refs["caches"], db=refs["tmp"] / "keyed.sqlite", model="sift",
                        api_keys=(f"viewer={KEY}",))  # type: ignore[arg-type]
    with TestClient(create_app(settings, extractor=SiftExtractor())) as c:
        yield c


def lonlat_of(tif: Path, col: float, row: float) -> tuple[float, float]:
    import rasterio

    with rasterio.open(tif) as ds:
        x, y = ds.transform @ (col, row)
        crs = parse_crs(ds.crs)
    lon, lat = transformer(crs, parse_crs("EPSG:4326")).transform(x, y)
    return float(lon), float(lat)


def tile_of(lon: float, lat: float, z: int) -> morecantile.Tile:
    return WEB.tile(lon, lat, z)


def png(r: Any) -> np.ndarray:
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.shape == (256, 256, 4)
    return img


def tile_pixel(t: morecantile.Tile, lon: float, lat: float) -> tuple[int, int]:
    """(row, col) of lon/lat in tile t."""
    b = WEB.xy_bounds(t)
    x, y = transformer(parse_crs("EPSG:4326"), parse_crs("EPSG:3857")).transform(lon, lat)
    return int((b.top - y) / (b.top - b.bottom) * 256), int((x - b.left) / (b.right - b.left) * 256)


def test_a_tile_shows_the_reference_pixels_at_their_place(client: TestClient,
                                                           refs: dict[str, Any]) -> None:
    import rasterio

    with rasterio.open(refs["rgb"]) as ds:
        data = ds.read().astype(np.float64)
    valid = data[0] > 0  # nodata 0
    # this synthetic texture spans under half of 0–255: drawn stretched 2–98 %, one range
    low, high = np.percentile(data[:, valid], (2, 98), axis=1)
    lo, hi = low.min(), high.max()
    assert hi - lo < 128
    expected = np.clip((data - lo) / (hi - lo) * 255, 0, 255)
    for col, row in ((400, 300), (500, 150), (250, 420)):
        lon, lat = lonlat_of(refs["rgb"], col + 0.5, row + 0.5)
        t = tile_of(lon, lat, 20)  # ~0.1 m tile pixels on a 0.5 m reference
        img = png(client.get(f"/tiles/20/{t.x}/{t.y}.png"))
        r, c = tile_pixel(t, lon, lat)
        b, g, red, a = (int(v) for v in img[r, c])
        assert a == 255
        want = expected[:, row, col]
        assert np.abs(np.array([red, g, b]) - want).max() <= 3, ([red, g, b], want)


def test_outside_coverage_is_transparent_and_a_tile_of_nothing_is_404(
        client: TestClient, refs: dict[str, Any]) -> None:
    # the nodata corner (top-left quarter of rgb.tif) and the ground west of the reference
    lon, lat = lonlat_of(refs["rgb"], 40, 40)
    t = tile_of(lon, lat, 17)
    img = png(client.get(f"/tiles/17/{t.x}/{t.y}.png"))
    r, c = tile_pixel(t, lon, lat)
    assert img[r, c, 3] == 0
    lon_in, lat_in = lonlat_of(refs["rgb"], 400, 300)
    t_in = tile_of(lon_in, lat_in, 17)
    inside = png(client.get(f"/tiles/17/{t_in.x}/{t_in.y}.png"))
    r, c = tile_pixel(t_in, lon_in, lat_in)
    assert inside[r, c, 3] == 255
    far = tile_of(lon + 1.0, lat, 12)
    r404 = client.get(f"/tiles/12/{far.x}/{far.y}.png")
    assert r404.status_code == 404 and r404.headers["content-type"].startswith(
        "application/problem+json")
    assert "outside every loaded reference" in r404.json()["detail"]


@pytest.mark.parametrize("path", ["/tiles/25/0/0.png", "/tiles/3/8/0.png", "/tiles/3/0/-1.png",
                                  "/tiles/x/0/0.png", "/tiles/3/0/1.5.png"])
def test_bad_tile_coordinates_are_422(client: TestClient, path: str) -> None:
    r = client.get(path)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")


def test_sixteen_bit_grey_is_stretched_and_far_zooms_are_cheap(client: TestClient,
                                                               refs: dict[str, Any]) -> None:
    lon, lat = lonlat_of(refs["g16"], 300, 300)  # the unblurred noise: a 2–98 % stretch
    t = tile_of(lon, lat, 18)
    img = png(client.get(f"/tiles/18/{t.x}/{t.y}.png"))
    opaque = img[..., 3] == 255
    assert opaque.mean() > 0.5
    grey = img[..., 0][opaque]
    assert (img[..., 0] == img[..., 2])[opaque].all()  # one band drawn grey
    assert grey.min() == 0 and grey.max() == 255 and 60 < grey.mean() < 200
    start = time.monotonic()  # zoom 0 covers both references: too small to draw, still fast
    world = png(client.get("/tiles/0/0/0.png"))
    assert time.monotonic() - start < 5 and world[..., 3].max() == 0


def test_stretch_keeps_full_range_bytes_colour_balance_and_widens_a_flat_band() -> None:
    valid = np.ones((4, 4), bool)
    full = np.stack([np.linspace(0, 255, 16).reshape(4, 4)] * 3)
    assert stretch_range("uint8", full, valid) == ((0.0, 255.0),) * 3
    dark = full[:1] / 10  # 8-bit data using a tenth of the range is stretched
    lo, hi = stretch_range("uint8", dark, valid)[0]
    assert 0 <= lo < 2 and 23 < hi < 26
    sand = np.stack([full[0] / 4 + 120, full[0] / 4 + 100, full[0] / 4 + 60])  # warm cast
    ranges = stretch_range("uint16", sand, valid)
    assert len(set(ranges)) == 1 and ranges[0][0] < 62 and ranges[0][1] > 180
    assert stretch_range("uint16", np.full((1, 4, 4), 500.0), valid) == ((499.0, 501.0),)
    assert stretch_range("uint16", full, np.zeros((4, 4), bool)) == ((0.0, 255.0),) * 3


def test_tiles_carry_cache_headers_and_answer_304(client: TestClient,
                                                  refs: dict[str, Any]) -> None:
    lon, lat = lonlat_of(refs["rgb"], 400, 300)
    t = tile_of(lon, lat, 18)
    url = f"/tiles/18/{t.x}/{t.y}.png"
    r = client.get(url)
    assert r.status_code == 200 and "max-age=" in r.headers["cache-control"]
    etag = r.headers["etag"]
    again = client.get(url, headers={"If-None-Match": etag})
    assert again.status_code == 304 and again.content == b""
    assert client.get(url, headers={"If-None-Match": '"other"'}).status_code == 200
    other = client.get(f"/tiles/18/{t.x + 1}/{t.y}.png")
    assert other.headers["etag"] != etag


def test_pages_link_each_other_and_load_nothing_from_elsewhere(client: TestClient) -> None:
    landing = client.get("/")
    assert landing.status_code == 200 and landing.headers["content-type"].startswith("text/html")
    for link in ("viewer", "docs", "redoc", "openapi.json"):
        assert f'href="{link}"' in landing.text
    viewer = client.get("/viewer")
    assert "default-src 'self'" in viewer.headers["content-security-policy"]
    assert 'id="map"' in viewer.text and "data-fix-count" in viewer.text
    pages = {p: client.get(p).text for p in ("/", "/viewer", "/docs", "/redoc", "/login")}
    pages["viewer.js"] = (STATIC / "viewer.js").read_text(encoding="utf-8")
    for name, text in pages.items():
        urls = re.findall(r"""(?:src|href)\s*=\s*["']([^"']+)""", text)
        assert urls or name == "viewer.js"
        assert not [u for u in urls if re.match(r"(https?:)?//", u)], name
        assert "cdn.jsdelivr" not in text and "fonts.googleapis" not in text, name
    for url in ("/static/vendor/swagger-ui-dist/swagger-ui-bundle.js",
                "/static/vendor/redoc/bundles/redoc.standalone.js",
                "/static/vendor/leaflet/leaflet.js", "/static/viewer.js"):
        assert client.get(url).status_code == 200, url
    assert "/static/vendor/swagger-ui-dist/swagger-ui-bundle.js" in pages["/docs"]
    assert client.get("/openapi.json").json()["paths"]["/tiles/{z}/{x}/{y}.png"]


def test_browser_sign_in_cookie(keyed: TestClient, refs: dict[str, Any]) -> None:
    lon, lat = lonlat_of(refs["rgb"], 400, 300)
    t = tile_of(lon, lat, 18)
    tile = f"/tiles/18/{t.x}/{t.y}.png"
    for path in (tile, "/viewer", "/docs", "/", "/static/viewer.js"):
        assert keyed.get(path).status_code == 401, path
    assert keyed.get(tile, headers={"X-API-Key": KEY}).status_code == 200
    assert keyed.get("/login").status_code == 200  # the form is public
    bad = keyed.post("/login", data={"key": KEY[:-1] + "X", "next": "/viewer"},
                     follow_redirects=False)
    assert bad.status_code == 401 and SESSION_COOKIE not in bad.headers.get("set-cookie", "")
    cross = keyed.post("/login", data={"key": KEY}, headers={"Origin": "https://evil.example"},
                       follow_redirects=False)
    assert cross.status_code == 403 and "set-cookie" not in cross.headers
    r = keyed.post("/login", data={"key": KEY, "next": "/viewer?flight=a"},
                   follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/viewer?flight=a"
    cookie = r.headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie.replace("Strict", "strict")
    token = r.cookies[SESSION_COOKIE]
    assert KEY not in token
    jar = {"Cookie": f"{SESSION_COOKIE}={token}"}
    for path in (tile, "/viewer", "/docs", "/redoc", "/openapi.json", "/trajectory/none"):
        assert keyed.get(path, headers=jar).status_code in (200, 404), path
    # the cookie reads, never writes: a cross-site form cannot post a frame with it
    is_401 = keyed.post("/localize", headers=jar, data={"lat": "1", "lon": "2"})
    assert is_401.status_code == 401
    forged = token[:-4] + ("0000" if not token.endswith("0000") else "1111")
    assert keyed.get(tile, headers={"Cookie": f"{SESSION_COOKIE}={forged}"}).status_code == 401
    open_redirect = keyed.post("/login", data={"key": KEY, "next": "//evil.example/x"},
                               follow_redirects=False)
    assert open_redirect.headers["location"] == "/"
    out = keyed.post("/logout", follow_redirects=False)
    assert out.status_code == 303 and f'{SESSION_COOKIE}=""' in out.headers["set-cookie"]


def test_session_tokens_expire_and_die_with_their_key() -> None:
    ring = KeyRing([parse_key(f"a={'k' * 20}", "t"), parse_key(f"b={'j' * 20}", "t")])
    a = ring.keys[0]
    token = ring.session_token(a, now=1000.0)
    assert ring.session(token, now=1001.0) == a
    assert ring.session(token, now=1000.0 + 13 * 3600) is None  # expired
    assert KeyRing([ring.keys[1]]).session(token, now=1001.0) is None  # key removed
    renamed = token.replace(token.split(".")[1], "Yg")  # claims to be key "b"
    assert ring.session(renamed, now=1001.0) is None
    for junk in ("", "x", "1.2.3", "9999999999.!!.00", "9999999999..", "a.b.c.d"):
        assert ring.session(junk, now=1001.0) is None


def test_login_without_keys_says_so(client: TestClient) -> None:
    r = client.get("/login")
    assert r.status_code == 200 and "no API keys" in r.text


def test_vendored_files_match_the_manifest_and_the_lock() -> None:
    manifest = json.loads((VENDOR / "MANIFEST.json").read_text(encoding="utf-8"))
    package = json.loads((REPO / "web" / "package.json").read_text(encoding="utf-8"))
    lock = json.loads((REPO / "web" / "package-lock.json").read_text(encoding="utf-8"))
    assert set(manifest["packages"]) == set(package["dependencies"])
    listed = set()
    for name, entry in manifest["packages"].items():
        assert entry["version"] == package["dependencies"][name]
        assert entry["version"] == lock["packages"][f"node_modules/{name}"]["version"]
        assert entry["integrity"] == lock["packages"][f"node_modules/{name}"]["integrity"]
        assert f"{name}/LICENSE" in entry["files"]
        for rel, digest in entry["files"].items():
            data = (VENDOR / rel).read_bytes()
            assert hashlib.sha256(data).hexdigest() == digest, f"{rel} differs from MANIFEST"
            listed.add(rel)
    on_disk = {p.relative_to(VENDOR).as_posix() for p in VENDOR.rglob("*") if p.is_file()}
    assert on_disk - {"MANIFEST.json"} == listed
    redoc = (VENDOR / "redoc" / "bundles" / "redoc.standalone.js").read_text(encoding="utf-8")
    assert "cdn.redoc.ly" not in redoc and manifest["packages"]["redoc"]["patched"]


def test_static_files_ship_with_the_package() -> None:
    patterns = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))[
        "tool"]["setuptools"]["package-data"]["service"]
    root = REPO / "service"
    shipped = {p for pattern in patterns for p in root.glob(pattern) if p.is_file()}
    files = {p for p in STATIC.rglob("*") if p.is_file()}
    assert files and files <= shipped, sorted(str(p) for p in files - shipped)


def test_sign_in_counts_failures_with_the_api_limiter(refs: dict[str, Any],
                                                      tmp_path: Path) -> None:
    settings = Settings(caches=refs["caches"], db=tmp_path / "db.sqlite", model="sift",
                        api_keys=(f"viewer={KEY}",))  # type: ignore[arg-type]
    with TestClient(create_app(settings, extractor=SiftExtractor())) as c:
        limit = c.app.state.auth_limiter.limit  # type: ignore[attr-defined]
        for _ in range(limit):
            assert c.post("/login", data={"key": "x" * 20}).status_code == 401
        r = c.post("/login", data={"key": KEY})  # even the right key waits now
        assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
        assert c.get("/references").status_code == 429  # the API shares the count
