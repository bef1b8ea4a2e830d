"""NMEA out read by gpsd, a real client: gpsd connects to irfix's NMEA server as to a TCP GPS,
and its JSON reports (TPV, GST) must carry our positions and accuracies."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from service.api import create_app
from service.api.live import LiveServer
from service.settings import Settings
from service.stream.nmea_server import NmeaServer
from service.stream.position import Position
from tests.conftest_tiles import utm_geotiff
from tiles.extract import SiftExtractor
from tiles.geodesy import map_to_lonlat, parse_crs
from tiles.index import IndexSettings, build_index
from tiles.raster import open_reference

GPSD = shutil.which("gpsd") or shutil.which("gpsd", path="/usr/sbin:/sbin")
pytestmark = pytest.mark.skipif(
    GPSD is None, reason="gpsd is not installed (Debian package gpsd, .ci/debian-packages.txt)")

Report = dict[str, Any]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


class Watcher:
    """A client of gpsd's JSON protocol (``?WATCH``) on its control socket."""

    def __init__(self, port: int) -> None:
        deadline = time.monotonic() + 10
        while True:
            try:
                self.sock = socket.create_connection(("127.0.0.1", port), timeout=1)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        self.sock.sendall(b'?WATCH={"enable":true,"json":true};\n')
        self.buf = b""
        self.reports: list[Report] = []

    def until(self, done: Callable[[list[Report]], bool], timeout_s: float,
              tick: Callable[[], None] | None = None) -> list[Report]:
        """Read reports until ``done(reports)``; ``tick`` runs between reads (every 0.25 s)."""
        deadline = time.monotonic() + timeout_s
        self.sock.settimeout(0.25)
        while not done(self.reports):
            if time.monotonic() > deadline:
                raise AssertionError(f"gpsd reported no such thing in {timeout_s} s: "
                                     f"{self.reports[-8:]}")
            try:
                chunk = self.sock.recv(65536)
            except TimeoutError:
                chunk = b""
            if tick is not None:
                tick()
            self.buf += chunk
            *lines, self.buf = self.buf.split(b"\n")
            self.reports += [json.loads(line) for line in lines if line.strip()]
        return self.reports


@contextmanager
def gpsd_on(source_port: int, log: Path) -> Iterator[Watcher]:
    """gpsd reading ``tcp://127.0.0.1:source_port`` (read-only, foreground), watched."""
    assert GPSD is not None
    port = free_port()
    with log.open("wb") as err:
        proc = subprocess.Popen([GPSD, "-N", "-n", "-b", "-S", str(port),
                                 f"tcp://127.0.0.1:{source_port}"], stdout=err, stderr=err)
        try:
            watcher = Watcher(port)
            yield watcher
        finally:
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    watcher.sock.close()


def tpv_at(lat: float, lon: float, tol_deg: float = 1e-6) -> Callable[[list[Report]], bool]:
    def done(reports: list[Report]) -> bool:
        return any(r.get("class") == "TPV" and "lat" in r and abs(r["lat"] - lat) < tol_deg
                   and abs(r["lon"] - lon) < tol_deg for r in reports)
    return done


def test_gpsd_reads_our_position_speed_and_accuracy(tmp_path: Path) -> None:
    server = NmeaServer("127.0.0.1", 0)
    server.start()
    t0 = 1714557600.0  # 2024-05-01T10:00:00Z
    sent: list[float] = []

    def publish() -> None:
        t = t0 + len(sent)
        sent.append(t)
        server.publish(Position("f", t, -3.7512345, -49.8912345, "fix", (3.0, 4.0),
                                ((4.0, 1.0), (1.0, 2.25)), ((0.01, 0.0), (0.0, 0.01))))

    try:
        with gpsd_on(server.address[1], tmp_path / "gpsd.log") as gpsd:
            wait_until(lambda: server.client_count == 1, 10, "gpsd to connect")
            reports = gpsd.until(tpv_at(-3.7512345, -49.8912345), 10, tick=publish)
            gpsd.until(lambda rs: any(r.get("class") == "GST" and "lat" in r for r in rs), 5)
    finally:
        server.close()
    tpv = next(r for r in reports if r.get("class") == "TPV" and "lat" in r)
    assert tpv["mode"] == 2  # a horizontal fix: irfix sends no altitude
    assert tpv["speed"] == pytest.approx(5.0, abs=0.01)  # 9.72 kn back in m/s
    assert tpv["track"] == pytest.approx(36.9, abs=0.05)
    assert tpv["time"].startswith("2024-05-01T10:00:")
    gst = next(r for r in gpsd.reports if r.get("class") == "GST" and "lat" in r)
    # σ north = √2.25, σ east = √4; the ellipse of ((4, 1), (1, 2.25)) by eigen-decomposition
    values, vectors = np.linalg.eigh(np.array([[4.0, 1.0], [1.0, 2.25]]))
    east, north = vectors[:, 1]
    assert gst["lat"] == pytest.approx(1.5, abs=0.006)
    assert gst["lon"] == pytest.approx(2.0, abs=0.006)
    assert gst["major"] == pytest.approx(np.sqrt(values[1]), abs=0.006)
    assert gst["minor"] == pytest.approx(np.sqrt(values[0]), abs=0.006)
    assert gst["orient"] == pytest.approx(np.degrees(np.arctan2(east, north)) % 180, abs=0.06)
    assert "alt" not in gst


def test_gpsd_sees_no_fix_when_there_is_no_position(tmp_path: Path) -> None:
    server = NmeaServer("127.0.0.1", 0)
    server.start()
    count = [0]

    def publish() -> None:
        count[0] += 1
        server.publish(Position("f", 1714557600.0 + count[0]))

    try:
        with gpsd_on(server.address[1], tmp_path / "gpsd.log") as gpsd:
            wait_until(lambda: server.client_count == 1, 10, "gpsd to connect")
            reports = gpsd.until(lambda rs: sum(r.get("class") == "TPV" for r in rs) >= 3, 10,
                                 tick=publish)
    finally:
        server.close()
    tpvs = [r for r in reports if r.get("class") == "TPV"]
    assert all(r["mode"] == 1 and "lat" not in r and "speed" not in r for r in tpvs), tpvs


def frame_png(pixels: np.ndarray, col: int, row: int, w: int = 256, h: int = 208) -> bytes:
    grey = cv2.cvtColor(np.ascontiguousarray(pixels[row - h // 2:row + h // 2,
                                                    col - w // 2:col + w // 2]),
                        cv2.COLOR_RGB2GRAY)
    ok, buf = cv2.imencode(".png", grey)
    assert ok
    return buf.tobytes()


def test_gpsd_follows_a_flight_posted_to_the_service(tmp_path: Path) -> None:
    """Frames posted over HTTP → fixes in the store → the publisher → NMEA → gpsd: its TPV is
    the trajectory's newest point, its GST that point's covariance."""
    tif = utm_geotiff(tmp_path / "ref.tif", height=600, width=800, gsd_m=0.5,
                      nodata_corner=False, seed=5)
    report = build_index(tif, tmp_path / "cache", SiftExtractor(),
                         IndexSettings(tile_px=256, overlap_px=32))
    frame = report.manifest.grid.frame
    with open_reference(tif) as reader:
        pixels = reader.read_bounds(reader.frame.bounds).pixels
    settings = Settings(caches=(tmp_path / "cache",), db=tmp_path / "db.sqlite", model="sift",
                        nmea_listen="127.0.0.1:0")
    app = create_app(settings)
    with LiveServer(app) as live, httpx.Client(base_url=live.url, timeout=60) as http:
        stream = app.state.ctx.stream
        assert stream is not None and stream.nmea is not None
        with gpsd_on(stream.nmea.address[1], tmp_path / "gpsd.log") as gpsd:
            wait_until(lambda: stream.nmea.client_count == 1, 10, "gpsd to connect")
            for i, col in enumerate((380, 396)):  # 8 m east in 1 s
                lon, lat = map_to_lonlat(parse_crs(frame.crs), frame.west + col * frame.gsd_m,
                                         frame.north - 300 * frame.gsd_m)
                r = http.post("/localize", files={"frame": ("f.png", frame_png(pixels, col, 300),
                                                            "image/png")},
                              data={"lat": str(lat + 2e-4), "lon": str(lon),
                                    "prior_sigma_m": "50", "heading_deg": "0",
                                    "flight_id": "live", "frame_id": f"f{i}",
                                    "timestamp": f"2024-05-01T10:00:0{i}Z"})
                assert r.status_code == 200 and r.json()["status"] == "ok", r.text
            track = http.get("/trajectory/live").json()["track"]
            last = track[-1]
            gpsd.until(tpv_at(last["lat"], last["lon"]), 10)
            gpsd.until(lambda rs: any(r.get("class") == "GST"
                                      and r.get("time", "").startswith("2024-05-01T10:00:01")
                                      for r in rs), 5)
    assert len(track) == 2 and last["source"] == "fix"
    tpv = next(r for r in gpsd.reports if r.get("class") == "TPV" and "lat" in r
               and abs(r["lat"] - last["lat"]) < 1e-6 and abs(r["lon"] - last["lon"]) < 1e-6)
    assert tpv["time"] == "2024-05-01T10:00:01.000Z"
    assert tpv["mode"] == 2
    assert tpv["speed"] == pytest.approx(last["speed_mps"], abs=0.01)
    gst = next(r for r in gpsd.reports if r.get("class") == "GST"
               and r.get("time", "").startswith("2024-05-01T10:00:01"))
    cov = last["position_cov_m2"]
    assert gst["lat"] == pytest.approx(np.sqrt(cov[1][1]), abs=0.006)
    assert gst["lon"] == pytest.approx(np.sqrt(cov[0][0]), abs=0.006)
    assert gst["major"] == pytest.approx(last["sigma_m"], abs=0.006)
