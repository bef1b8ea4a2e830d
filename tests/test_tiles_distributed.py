"""Indexing on Ray: identical to the serial build, a killed worker, a killed driver, the CLI.

One local Ray runtime (2 CPUs, loopback) for the module; SIFT on a small synthetic reference.
"""

from __future__ import annotations

import contextlib
import http.server
import logging
import os
import re
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from service.cli import main as cli_main
from tests.conftest import REPO
from tests.conftest_tiles import utm_geotiff
from tiles.distributed import (
    RayOptions,
    RayProcessor,
    WorkerInfo,
    batch_size,
    batches,
    build_index_ray,
    parse_address,
    raster_fingerprint,
)
from tiles.errors import ClusterError, RasterReadError
from tiles.extract import SiftExtractor
from tiles.grid import TileKey
from tiles.index import IndexProgress, IndexSettings, build_index
from tiles.raster import open_reference
from tiles.store import read_manifest

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[ray]')")

SETTINGS = IndexSettings(tile_px=128, overlap_px=16)  # 6 × 7 = 42 tiles
CLI_GRID = ["--model", "sift", "--tile", "128", "--overlap", "16"]
TILES = 42


class SlowSift(SiftExtractor):
    """SIFT (same name, sha256 and features) that takes 50 ms more per tile, so that a build
    is still running when the test kills a process."""

    def extract(self, image: Any, **kwargs: Any) -> Any:
        time.sleep(0.05)
        return super().extract(image, **kwargs)


class OtherSift(SiftExtractor):
    """Another model (another sha256): what a node with other weights would compute with."""

    def __init__(self) -> None:
        super().__init__(contrast_threshold=0.03)


class RangeHandler(http.server.BaseHTTPRequestHandler):
    """Serves the files of ``directory`` with HTTP range requests, as a COG host does."""

    protocol_version = "HTTP/1.1"
    directory = Path()

    def _serve(self, body: bool) -> None:
        path = self.directory / Path(self.path.split("?")[0]).name
        data = path.read_bytes() if path.is_file() else b""
        match = re.fullmatch(r"bytes=(\d+)-(\d*)", self.headers.get("Range", ""))
        if not data:
            self.send_response(404)
        elif match:
            start, end = int(match[1]), min(int(match[2] or len(data) - 1), len(data) - 1)
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{end}/{len(data)}")
            data = data[start:end + 1]
        else:
            self.send_response(200)
        self.send_header("Accept-Ranges", "bytes")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        if body:
            self.wfile.write(data)

    def do_GET(self) -> None:
        self._serve(True)

    def do_HEAD(self) -> None:
        self._serve(False)

    def log_message(self, *args: object) -> None:
        pass


@contextlib.contextmanager
def http_server(directory: Path) -> Iterator[str]:
    """``directory`` served on a free loopback port for the ``with`` block; yields its URL."""
    handler = type("Handler", (RangeHandler,), {"directory": directory})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5)


def tile_rows(cache: Path) -> dict[tuple[int, int], tuple[object, ...]]:
    """Every stored row by tile key: bounds, counts, keypoint and descriptor bytes."""
    m = read_manifest(cache)
    name = m.tiles_file if m is not None else next(cache.glob("tiles-*.sqlite")).name
    with contextlib.closing(sqlite3.connect(cache / name)) as db:
        rows = db.execute("SELECT * FROM tiles").fetchall()
    return {(r[0], r[1]): tuple(r[2:]) for r in rows}


def stored_tiles(cache: Path) -> int:
    path = next(cache.glob("tiles-*.sqlite"), None)
    if path is None:
        return 0
    try:
        with contextlib.closing(sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True,
                                                timeout=1)) as db:
            return int(db.execute("SELECT COUNT(*) FROM tiles").fetchone()[0])
    except sqlite3.Error:  # the schema is not created yet
        return 0


@pytest.fixture(scope="module")
def cluster() -> Any:
    """The module's Ray runtime; yields its address (HOST:PORT) for other drivers."""
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING,
             _node_ip_address="127.0.0.1")
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return utm_geotiff(tmp_path_factory.mktemp("ref") / "utm.tif", height=600, width=700)


@pytest.fixture(scope="module")
def serial(reference: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    cache = tmp_path_factory.mktemp("serial") / "c"
    build_index(reference, cache, SiftExtractor(), SETTINGS)
    return cache


def assert_identical(cache: Path, serial: Path) -> None:
    built, expected = read_manifest(cache), read_manifest(serial)
    assert built is not None and expected is not None and built.complete
    assert built.cache_key == expected.cache_key and built.stats and expected.stats
    # the file's size depends on the order tiles were inserted in, not on what they hold
    assert replace(built.stats, size_bytes=0) == replace(expected.stats, size_bytes=0)
    rows, want = tile_rows(cache), tile_rows(serial)
    assert sorted(rows) == sorted(want) and len(rows) == TILES
    assert rows == want  # bounds, counts, xy, map_xy, scores and descriptors, byte for byte


# --- pure parts -------------------------------------------------------------------------------


def test_addresses_and_batches() -> None:
    assert parse_address("local") is None and parse_address("auto") is None
    assert parse_address("10.0.0.5:6379") == ("10.0.0.5", 6379)
    assert parse_address("[::1]:6379") == ("::1", 6379)
    for bad in ("", "head", "head:", ":6379", "head:port", "head:70000", "ray://head:10001"):
        with pytest.raises(ValueError, match="HOST:PORT"):
            parse_address(bad)
    with pytest.raises(ValueError, match="workers"):
        RayOptions(workers=0)
    keys = [TileKey(c, 0) for c in range(7)]
    assert batches(keys, 3) == [keys[:3], keys[3:6], keys[6:]]
    assert batch_size(1000, 10, 4) == 4 and batch_size(42, 2, 4) == 4
    assert batch_size(9, 2, 4) == 1 and batch_size(40, 4, 8) == 2 and batch_size(1, 8, 4) == 1


def test_workers_that_disagree_with_the_driver_are_refused(reference: Path) -> None:
    sift = SiftExtractor()
    with open_reference(reference) as ref:
        info = ref.info
    good = WorkerInfo(1, "node-a", raster_fingerprint(info), sift.sha256)
    RayProcessor._check([good], info, sift)
    with pytest.raises(ClusterError, match="node-b has model sha256"):
        RayProcessor._check([good, WorkerInfo(2, "node-b", good.raster, OtherSift().sha256)],
                            info, sift)
    other = (info.width + 1, *good.raster[1:])
    with pytest.raises(ClusterError, match="node-c reads another raster"):
        RayProcessor._check([WorkerInfo(3, "node-c", other, sift.sha256)], info, sift)


# --- on the module's runtime ------------------------------------------------------------------


def test_ray_build_is_identical_to_serial(cluster: str, reference: Path, serial: Path,
                                          tmp_path: Path) -> None:
    seen: list[IndexProgress] = []
    processor = RayProcessor(RayOptions(workers=2), SiftExtractor)
    report = build_index(reference, tmp_path / "c", SiftExtractor(), SETTINGS,
                         on_progress=seen.append, processor=processor)
    assert report.status == "built" and report.tiles_computed == TILES
    assert_identical(tmp_path / "c", serial)
    assert [p.done for p in seen] == list(range(1, TILES + 1))  # the CLI's progress bar
    stats = processor.stats
    assert stats is not None and (stats.workers, stats.tiles, stats.restarts) == (2, TILES, 0)
    assert stats.batches == TILES // 4 + 1 and stats.extract_s > 0 and stats.read_s > 0
    assert build_index_ray(reference, tmp_path / "c", SiftExtractor, SETTINGS).status \
        == "up-to-date"


def test_killed_worker_is_restarted_and_the_build_is_identical(
        cluster: str, reference: Path, serial: Path, tmp_path: Path) -> None:
    processor = RayProcessor(RayOptions(workers=2, batch_tiles=2), SlowSift)
    killed: list[tuple[int, int]] = []

    def kill_one(p: IndexProgress) -> None:
        if p.done == 6 and not killed:
            pid = processor.worker_pids[0]
            os.kill(pid, signal.SIGKILL)
            killed.append((pid, p.done))

    build_index(reference, tmp_path / "c", SiftExtractor(), SETTINGS, on_progress=kill_one,
                processor=processor)
    assert killed and killed[0][1] < TILES
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0][0], 0)  # that process is gone: a new one finished its batches
    assert processor.stats is not None and processor.stats.restarts >= 1
    assert_identical(tmp_path / "c", serial)


DRIVER = """
import sys
from tests.test_tiles_distributed import SETTINGS, SlowSift
from tiles.distributed import RayOptions, build_index_ray
build_index_ray(sys.argv[1], sys.argv[2], SlowSift, SETTINGS,
                RayOptions(address=sys.argv[3], workers=2, batch_tiles=1))
"""


def test_killed_driver_resumes_identical(cluster: str, reference: Path, serial: Path,
                                         tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "c"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    log_path = tmp_path / "driver.log"
    with log_path.open("wb") as log_file:
        driver = subprocess.Popen([sys.executable, "-c", DRIVER, str(reference), str(cache),
                                   cluster], cwd=REPO, env=env, stdout=log_file,
                                  stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + 60
            while (stored_tiles(cache) < 8 and driver.poll() is None
                   and time.monotonic() < deadline):
                time.sleep(0.02)
            assert driver.poll() is None, log_path.read_text()
            driver.send_signal(signal.SIGKILL)
        finally:
            driver.kill()
            driver.wait(30)
    done = stored_tiles(cache)
    assert 8 <= done < TILES and read_manifest(cache) is None
    rc = cli_main(["index", str(reference), "--cache", str(cache), *CLI_GRID,
                   "--ray", cluster, "--ray-workers", "2"])
    out, err = capsys.readouterr()
    assert rc == 0, out + err
    assert f"resumed; {TILES} tiles ({TILES - done} computed, {done} reused)" in out
    assert "ray: 2 workers on 1 node(s)" in out
    assert_identical(cache, serial)


def test_workers_read_the_reference_over_http(cluster: str, reference: Path, serial: Path,
                                              tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    no_listing = {"GDAL_DISABLE_READDIR_ON_OPEN": "EMPTY_DIR"}  # as docs/INDEXING.md says
    monkeypatch.setenv("GDAL_DISABLE_READDIR_ON_OPEN", "EMPTY_DIR")
    options = RayOptions(workers=2, runtime_env={"env_vars": no_listing})
    with http_server(reference.parent) as base:
        url = f"{base}/{reference.name}"
        build_index(url, tmp_path / "c", SiftExtractor(), SETTINGS,
                    processor=RayProcessor(options, SiftExtractor))
    m = read_manifest(tmp_path / "c")
    assert m is not None and m.complete
    assert m.reference.path == url and m.reference.size_bytes is None  # identified by its URL
    assert tile_rows(tmp_path / "c") == tile_rows(serial)


def test_workers_that_cannot_read_the_reference_fail_the_build(
        cluster: str, reference: Path, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The driver reads the URL; the workers' HTTP goes to a closed port (a node that cannot
    reach the host): their ``RasterReadError`` ends the build, and nothing is left behind."""
    monkeypatch.setenv("GDAL_DISABLE_READDIR_ON_OPEN", "EMPTY_DIR")
    blocked = {"GDAL_DISABLE_READDIR_ON_OPEN": "EMPTY_DIR", "GDAL_HTTP_PROXY": "127.0.0.1:1",
               "GDAL_HTTP_MAX_RETRY": "0"}
    options = RayOptions(workers=2, runtime_env={"env_vars": blocked})
    with http_server(reference.parent) as base, pytest.raises(RasterReadError,
                                                               match="open") as failed:
        build_index(f"{base}/{reference.name}", tmp_path / "c", SiftExtractor(), SETTINGS,
                    processor=RayProcessor(options, SiftExtractor))
    assert isinstance(failed.value.__cause__, ray.exceptions.RayTaskError)  # from a worker
    assert not (tmp_path / "c").exists()


def test_worker_with_another_model_is_refused(cluster: str, reference: Path,
                                              tmp_path: Path) -> None:
    processor = RayProcessor(RayOptions(workers=1), OtherSift)
    with pytest.raises(ClusterError, match="model sha256"):
        build_index(reference, tmp_path / "c", SiftExtractor(), SETTINGS, processor=processor)
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize("case", ["unreachable", "malformed", "workers_without_ray",
                                  "zero_workers"])
def test_cli_ray_errors_exit_2(case: str, cluster: str, reference: Path, tmp_path: Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "c"
    extra = {"unreachable": ["--ray", "127.0.0.1:1"], "malformed": ["--ray", "head"],
             "workers_without_ray": ["--ray-workers", "2"],
             "zero_workers": ["--ray", "local", "--ray-workers", "0"]}[case]
    rc = cli_main(["index", str(reference), "--cache", str(cache), *CLI_GRID, *extra])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("irfix index: error: ") and len(err.strip().splitlines()) == 1
    assert {"unreachable": "cannot reach a Ray head at 127.0.0.1:1",
            "malformed": "expected 'local', 'auto' or HOST:PORT",
            "workers_without_ray": "--ray-workers needs --ray",
            "zero_workers": "workers must be ≥ 1"}[case] in err
    assert not cache.exists()



# --- the benchmark's report (no Ray needed) ---------------------------------------------------


def test_bench_table_speedup_identity_and_driver_ceiling(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    from lab.bench.indexing_ray import RunRow, ceiling, table
    from lab.cli import main as lab_main

    split = {"read_s": 0.5, "fetch_s": 0.02, "write_s": 0.08, "idle_s": 3.0}
    rows = [RunRow("serial, 1 thread", 0, 10, 5.0, 5.0, 2.0, 0.2, 2.0),
            RunRow("Ray, 1 worker", 1, 10, 11.0, 8.0, 1.25, 0.12, 0.9, startup_s=5.0,
                   extract_s=7.5, identical=True, differing_tiles=0, **split),
            RunRow("Ray, 2 workers", 2, 10, 9.0, 5.0, 2.0, 0.2, 1.1, startup_s=5.0,
                   extract_s=9.5, identical=False, differing_tiles=2, **split)]
    md = table(rows).splitlines()
    assert md[3].startswith("| Ray, 1 worker | 1.25 |") and "| 1.00× |" in md[3]
    assert "| 1.60× |" in md[4] and md[4].endswith("| no (2 tiles) |")
    # driver: 0.1 s per 10 tiles → 100 tiles/s; a worker at best 0.8 s per tile → 80 workers
    assert ceiling(rows).endswith("0.80 s per tile (read + extract) → one driver keeps up "
                                  "with about 80 workers")
    assert lab_main(["bench", "indexing-ray", "--reference", str(tmp_path / "none.tif")]) == 2
    assert "reference not found" in capsys.readouterr().err
