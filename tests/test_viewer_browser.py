"""The viewer, /docs and /redoc in headless Chromium (Debian's, driven by Playwright) against a
real uvicorn server on loopback with API keys on: the browser signs in at /login, and every
request a page makes is recorded — none may go to a host other than the loopback server.

Skips, saying why, without Playwright (the ``test`` extra) or without ``chromium`` (Debian
package, .ci/debian-packages.txt). One server and one browser for the module.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest

from service.api import create_app
from service.api.live import LiveServer
from service.settings import Settings
from service.store import scoped
from tests.test_service_api import frame_png, latlon
from tests.test_service_api import world as world  # the module-scoped fixture
from tiles.extract import SiftExtractor

sync_api = pytest.importorskip("playwright.sync_api",
                               reason="playwright is not installed (pip install '.[test]')")
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
if not Path(CHROMIUM).exists():
    pytest.skip("Debian chromium is not installed (.ci/debian-packages.txt)",
                allow_module_level=True)

FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run",
         "--disable-default-apps", "--disable-extensions", "--no-default-browser-check"]
KEY = "browser-k3y-0123456789abcdef"
HEADERS = {"X-API-Key": KEY}
FLIGHT = "viewer-test"
TIMEOUT_MS = 15_000


@dataclass
class Flight:
    server: LiveServer
    world: dict[str, Any]
    posted: int = 0
    drawable: int = 0
    total: int = 0
    extra: list[str] = field(default_factory=list)

    def post_frame(self, i: int) -> dict[str, Any]:
        col, row = 300 + 90 * i, 250 + 60 * i
        lat, lon = latlon(self.world, col, row)
        r = httpx.post(self.server.url + "/localize", headers=HEADERS, timeout=60,
                       files={"frame": (f"f{i}.png", frame_png(self.world, col, row),
                                        "image/png")},
                       data={"lat": str(lat + 2e-4), "lon": str(lon), "heading_deg": "0",
                             "prior_sigma_m": "40", "flight_id": FLIGHT,
                             "frame_id": f"frame-{i:02d}", "timestamp": str(1.7e9 + 2 * i)})
        assert r.status_code == 200, r.text
        return dict(r.json())


@pytest.fixture(scope="module")
def flight(world: dict[str, Any], tmp_path_factory: pytest.TempPathFactory
           ) -> Iterator[Flight]:
    """A keyed server with one flight: 4 localized frames, a no_match with a prior (drawn at
    the prior) and one with no position at all (not drawn)."""
    tmp = tmp_path_factory.mktemp("browser")
    settings = Settings(caches=(world["cache"],), db=tmp / "db.sqlite", model="sift",
                        api_keys=(f"tester={KEY}",))  # type: ignore[arg-type]
    app = create_app(settings, extractor=SiftExtractor())
    with LiveServer(app) as server:
        out = Flight(server, world)
        for i in range(4):
            assert out.post_frame(i)["status"] == "ok"
        store = app.state.ctx.store
        lat, lon = latlon(world, 700, 500)
        store.put_fix(scoped(FLIGHT, "tester"), "nomatch-a", 1.7e9 + 8, {
            "status": "no_match", "reason": "no hypothesis verified", "inliers": 3,
            "prior": {"lat": lat, "lon": lon, "prior_sigma_m": 40.0}}, owner="tester")
        store.put_fix(scoped(FLIGHT, "tester"), "nomatch-b", 1.7e9 + 10, {
            "status": "no_match", "reason": "featureless frame"}, owner="tester")
        out.posted, out.drawable, out.total = 4, 5, 6
        yield out


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)  # a fresh profile
        try:
            yield b
        finally:
            b.close()


def local(url: str) -> bool:
    parts = urlsplit(url)
    return parts.scheme in ("data", "blob") or parts.hostname in ("127.0.0.1", "localhost",
                                                                   "::1")


@dataclass
class Tab:
    page: Any
    requests: list[str]
    responses: list[Any]
    errors: list[str]

    def external(self) -> list[str]:
        return [u for u in self.requests if not local(u)]


@pytest.fixture
def tab(browser: Any, flight: Flight) -> Iterator[Tab]:
    """A fresh browser context, signed in through the /login form; every request recorded
    and any to another host refused."""
    context = browser.new_context()
    context.set_default_timeout(TIMEOUT_MS)
    t = Tab(context.new_page(), [], [], [])
    context.on("request", lambda req: t.requests.append(req.url))
    context.on("response", lambda resp: t.responses.append(resp))
    context.route("**/*", lambda route: route.continue_() if local(route.request.url)
                  else route.abort())
    t.page.on("console", lambda m: t.errors.append(m.text) if m.type == "error" else None)
    t.page.on("pageerror", lambda exc: t.errors.append(str(exc)))
    t.page.goto(flight.server.url + "/login?next=/")
    t.page.fill("input[name=key]", KEY)
    t.page.click("button[type=submit]")
    t.page.wait_for_url(flight.server.url + "/")
    try:
        yield t
    finally:
        context.close()


def map_data(page: Any) -> dict[str, str]:
    return dict(page.eval_on_selector("#map", "el => ({...el.dataset})"))


def test_viewer_draws_the_flight_over_its_reference_offline(tab: Tab, flight: Flight) -> None:
    traj = httpx.get(f"{flight.server.url}/trajectory/{FLIGHT}", headers=HEADERS).json()
    page = tab.page
    page.click("text=Map viewer")
    page.wait_for_selector('#map[data-state="ready"]')  # no flight chosen yet
    assert map_data(page)["fixCount"] == "0"
    page.fill("#flight-input", FLIGHT)
    page.click("#pick button")
    page.wait_for_url(f"**/viewer?flight={FLIGHT}")
    page.wait_for_selector('#map[data-state="ready"]')
    data = map_data(page)
    assert int(data["fixCount"]) == flight.drawable  # the fix without a position is not drawn
    assert int(data["fixTotal"]) == flight.total == len(traj["fixes"])
    assert int(data["trackPoints"]) == len(traj["track"]) > 0
    page.wait_for_function("() => document.querySelectorAll('img.leaflet-tile-loaded').length")
    tiles = [r for r in tab.responses if "/tiles/" in r.url]
    assert tiles and all(r.status == 200 and r.headers["content-type"] == "image/png"
                         for r in tiles), [(r.url, r.status) for r in tiles]
    sizes = page.eval_on_selector_all("img.leaflet-tile-loaded",
                                      "els => els.map(e => [e.naturalWidth, e.naturalHeight])")
    assert sizes and all(s == [256, 256] for s in sizes)
    legend = page.inner_text(".legend")
    for status in ("ok", "no_match"):
        n = sum(f["status"] == status for f in traj["fixes"])
        assert f"{status.replace('_', ' ')}: {n}" in legend, legend
    # markers (fixes + track points), footprint and ellipse polygons, the track line
    paths = page.eval_on_selector_all(".leaflet-map-pane path", "els => els.length")
    assert paths >= flight.drawable + 2 * flight.posted + len(traj["track"]) + 1
    assert tab.external() == [], tab.external()
    assert not tab.errors, tab.errors


def test_docs_and_redoc_render_offline(tab: Tab, flight: Flight) -> None:
    spec = httpx.get(flight.server.url + "/openapi.json", headers=HEADERS).json()
    operations = sum(len(item) for item in spec["paths"].values())
    page = tab.page
    page.goto(flight.server.url + "/docs")
    page.wait_for_selector(".opblock")
    assert page.eval_on_selector_all(".opblock", "els => els.length") == operations
    page.goto(flight.server.url + "/redoc")
    page.wait_for_selector("[data-section-id^='operation/']")
    redoc_ops = page.eval_on_selector_all("[data-section-id^='operation/']",
                                          "els => new Set(els.map(e => e.dataset.sectionId)).size")
    assert redoc_ops == operations
    assert any("/openapi.json" in u for u in tab.requests)
    assert tab.external() == [], tab.external()
    assert not tab.errors, tab.errors


def test_viewer_updates_live(tab: Tab, flight: Flight) -> None:
    """A fix stored while the page is open arrives over GET /flights/{id}/events
    (EventSource, with the session cookie) without a reload, and the track is re-fetched."""
    page = tab.page
    page.goto(f"{flight.server.url}/viewer?flight={FLIGHT}")
    page.wait_for_selector('#map[data-state="ready"]')
    page.wait_for_selector('#map[data-live="open"]')
    before = map_data(page)
    flight.post_frame(4 + len(flight.extra))
    flight.extra.append("posted")
    flight.drawable += 1
    flight.total += 1
    page.wait_for_function("n => document.getElementById('map').dataset.fixCount == n",
                           arg=int(before["fixCount"]) + 1)
    page.wait_for_function("n => document.getElementById('map').dataset.trackPoints == n",
                           arg=int(before["trackPoints"]) + 1)
    assert tab.external() == [], tab.external()
    assert not tab.errors, tab.errors


def test_viewer_says_when_a_flight_is_unknown(tab: Tab, flight: Flight) -> None:
    page = tab.page
    page.goto(f"{flight.server.url}/viewer?flight=no-such-flight")
    page.wait_for_selector('#map[data-state="error"]')
    assert "no-such-flight" in page.inner_text("#status")
    assert "no flight" in page.inner_text("#status")
    assert map_data(page)["fixCount"] == "0" and map_data(page)["live"] == "off"
    assert tab.external() == [], tab.external()
