"""Screenshot of the map viewer drawing a real flight over real imagery (docs/img/viewer.png).

    python -m lab.drivers.viewer_shot [--data ../shared/data] [--out docs/img/viewer.png]
        [--method sift|llfe] [--flight gap-turn-15mps-1s]

Renders one benchmark flight (lab/bench/flights.py: frames through a camera model over real
imagery — by default the STGL satellite image with a nodata hole under the turn, so the fixes
there are ``no_match`` and the odometry bridges them; telemetry priors 30–50 m off), indexes
the reference,
runs the flight through the service's own job runner inside a real uvicorn server on
loopback, and photographs ``/viewer?flight=…`` in headless Chromium (Debian's, driven by
Playwright). Nothing is copied from ``--data`` into the repository; the work files go to a
temporary folder. The PNG is reduced to a 256-colour palette to stay small.
"""

from __future__ import annotations

import argparse
import io
import logging
import shutil
import sys
import tempfile
from pathlib import Path

from lab.bench.flights import FLIGHTS, METHODS, cache_for, prepare, reference_for, run_tracking
from service.api import create_app
from service.api.live import LiveServer
from service.settings import Settings
from tiles.extract import load_extractor

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[2]
DEFAULT_DATA = REPO.parent / "shared" / "data"
DEFAULT_OUT = REPO / "docs" / "img" / "viewer.png"
VIEWPORT = (960, 640)
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run"]
MAX_BYTES = 300_000


def shoot(url: str, out: Path) -> None:
    """Open ``url`` in headless Chromium, wait for the map and its tiles, save a PNG."""
    from PIL import Image
    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=FLAGS)
        try:
            width, height = VIEWPORT
            page = browser.new_page(viewport={"width": width, "height": height},
                                    device_scale_factor=1)
            page.goto(url)
            page.wait_for_selector('#map[data-state="ready"]', timeout=30_000)
            page.wait_for_load_state("networkidle")
            page.wait_for_function(
                "() => !document.querySelector('img.leaflet-tile:not(.leaflet-tile-loaded)')")
            page.wait_for_timeout(500)  # the last tiles' fade-in
            shot = page.screenshot(type="png")
        finally:
            browser.close()
    image = Image.open(io.BytesIO(shot)).convert("RGB")
    for colours in (256, 160, 96):
        buf = io.BytesIO()
        image.quantize(colors=colours, method=Image.Quantize.MEDIANCUT).save(
            buf, "PNG", optimize=True)
        if buf.tell() <= MAX_BYTES:
            break
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(buf.getvalue())
    log.info("wrote %s (%d KB, %d colours)", out, buf.tell() // 1024, colours)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--method", choices=sorted(METHODS), default="sift")
    parser.add_argument("--flight", choices=sorted(FLIGHTS), default="gap-turn-15mps-1s")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    plan = FLIGHTS[args.flight]
    with tempfile.TemporaryDirectory(prefix="irfix-shot-") as tmp:
        work = Path(tmp)
        flight = prepare(plan, reference_for(plan.reference, args.data, work), work, None)
        extractor = load_extractor(METHODS[args.method])
        cache = cache_for(flight.reference_tif, extractor, work)
        settings = Settings(caches=(cache,), db=work / "viewer.sqlite",
                            model=METHODS[args.method])
        app = create_app(settings, extractor=extractor)
        with LiveServer(app) as server:
            fixes, _ = run_tracking(app.state.ctx, plan, flight.frames, flight.blobs)
            statuses = sorted({str(f["status"]) for f in fixes})
            log.info("flight %s: %d fixes (%s)", plan.name, len(fixes), ", ".join(statuses))
            shoot(f"{server.url}/viewer?flight={plan.name}", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
