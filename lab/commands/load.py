"""``irfix-lab load``: many clients localizing frames at once; throughput, latency, and a check that
no fix is lost, duplicated or out of timestamp order.

    irfix-lab load [--clients 8] [--frames 200] [--flights 4] [--url URL]
               [--concurrency N] [--max-queue N] [--frame-px 128] [--seed 0] [--json]

Without ``--url`` it builds a synthetic reference (textured GeoTIFF, SIFT cache) in a temporary
directory and starts its own ``irfix serve`` on it (a child process on loopback, stopped with
SIGTERM at the end). Each client posts ``--frames`` crops of the reference to ``POST /localize``
over keep-alive connections; the frames of every flight are spread over all clients and each
client posts its share in random order, so frames arrive out of timestamp order. A 429 is
retried after its ``Retry-After``. With ``--url`` the frames go to that server, with priors
inside its first reference (they will mostly be ``no_match``: the frames are synthetic).

Exit status 0 when every frame got a fix, with no 5xx, none lost, none duplicated and every
trajectory in timestamp order; 1 otherwise; 2 when the run could not start.
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import itertools
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
import uuid
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)

PROG = "irfix-lab load"
T0 = 1_717_000_000.0
MAX_ATTEMPTS = 200
MAX_RETRY_WAIT_S = 5.0
TRANSPORT_RETRIES = 3
REF_W, REF_H, REF_GSD_M = 1000, 800, 0.5
REF_CRS, REF_WEST, REF_NORTH = "EPSG:32633", 600_000.0, 5_340_000.0
MARGIN_PX = 100


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("load", help="load-test the HTTP service (throughput, latency, "
                                           "no lost or duplicated fix)",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--clients", type=int, default=8, help="parallel clients (default 8)")
    p.add_argument("--frames", type=int, default=200, help="frames per client (default 200)")
    p.add_argument("--flights", type=int, default=4, help="flights the frames belong to")
    p.add_argument("--url", help="an irfix server to load (default: start one)")
    p.add_argument("--api-key", help="with --url: sent as X-API-Key (default: IRFIX_LOAD_API_KEY)",
                   default=os.environ.get("IRFIX_LOAD_API_KEY"))
    p.add_argument("--concurrency", type=int, help="own server: IRFIX_CONCURRENCY")
    p.add_argument("--max-queue", type=int, help="own server: IRFIX_MAX_QUEUE")
    p.add_argument("--frame-px", type=int, default=128, help="frame width in px (default 128)")
    p.add_argument("--seed", type=int, default=0, help="random seed (frame order, positions)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(handler=run)


# --- synthetic reference and frames -----------------------------------------------------------


def reference_grey(seed: int) -> NDArray[np.uint8]:
    """The synthetic reference's grey pixels (no 0: that is its nodata)."""
    from lab.bench.synthetic import texture

    return np.asarray(texture(REF_H, REF_W, bands=3, seed=seed, floor=1)[2], np.uint8)  # ×1.0


def write_reference(path: Path, grey: NDArray[np.uint8]) -> Path:
    """``grey`` as an RGB GeoTIFF in UTM 33N at ``REF_GSD_M``."""
    import rasterio
    from affine import Affine

    rgb = np.stack([grey, (grey * 0.9).astype(np.uint8), (grey * 0.8).astype(np.uint8)])
    profile = {"driver": "GTiff", "width": grey.shape[1], "height": grey.shape[0], "count": 3,
               "dtype": "uint8", "tiled": True, "blockxsize": 256, "blockysize": 256,
               "crs": REF_CRS, "nodata": 0,
               "transform": Affine(REF_GSD_M, 0, REF_WEST, 0, -REF_GSD_M, REF_NORTH)}
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(rgb)
    return path


def build_reference(workdir: Path, seed: int = 0) -> tuple[Path, NDArray[np.uint8]]:
    """A synthetic reference indexed with SIFT: (cache dir, its grey pixels)."""
    from tiles.extract import SiftExtractor
    from tiles.index import IndexSettings, build_index

    grey = reference_grey(seed)
    tif = write_reference(workdir / "reference.tif", grey)
    build_index(tif, workdir / "cache", SiftExtractor(), IndexSettings(tile_px=256,
                                                                       overlap_px=32))
    return workdir / "cache", grey


def pixel_latlon(col: float, row: float) -> tuple[float, float]:
    """Lat/lon of a pixel of the synthetic reference."""
    from tiles.geodesy import map_to_lonlat, parse_crs

    lon, lat = map_to_lonlat(parse_crs(REF_CRS), REF_WEST + col * REF_GSD_M,
                             REF_NORTH - row * REF_GSD_M)
    return float(lat), float(lon)


def frame_png(grey: NDArray[np.uint8], col: float, row: float, width: int) -> bytes:
    """A crop centred on (col, row) with another tone curve (like another band), as PNG."""
    height = max(int(width * 0.8) // 2 * 2, 16)
    c, r = round(col), round(row)
    crop = grey[r - height // 2:r + height // 2, c - width // 2:c + width // 2]
    img = (255 * (crop / 255.0) ** 0.6).astype(np.uint8)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


# --- the plan -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Shot:
    """One frame to post: where it belongs and what to send."""

    client: int
    flight: str
    frame_id: str
    t: float
    lat: float
    lon: float
    data: bytes


Positions = Callable[[int, float], tuple[tuple[float, float], bytes]]
"""(flight index, path parameter 0–1) → ((lat, lon) of the prior, frame PNG)."""


def make_plan(clients: int, frames: int, flights: int, run_id: str, seed: int,
              position: Positions,
              ) -> list[list[Shot]]:
    """``frames`` shots per client: its i-th goes to flight ``i % flights`` as frame
    ``j = (i // flights) * clients + client`` of that flight (time ``T0 + j``), so every flight's
    frames are spread over all clients; each client posts its shots in random order."""
    rng = np.random.default_rng(seed)
    last_j = max(math.ceil(frames / flights) * clients - 1, 1)
    plans: list[list[Shot]] = []
    for c in range(clients):
        shots = []
        for i in range(frames):
            k, j = i % flights, (i // flights) * clients + c
            (lat, lon), data = position(k, j / last_j)
            flight = f"{run_id}-{k}"
            shots.append(Shot(c, flight, f"{flight}-{j:05d}", T0 + j, float(lat), float(lon),
                              data))
        rng.shuffle(shots)
        plans.append(shots)
    return plans


def synthetic_positions(grey: NDArray[np.uint8], flights: int, frame_px: int, seed: int,
                        ) -> Positions:
    """Frames along one straight path per flight across the synthetic reference; the prior is
    the true centre moved by about 10 m."""
    rng = np.random.default_rng(seed + 1)
    h, w = grey.shape
    ends = rng.uniform((MARGIN_PX, MARGIN_PX), (w - MARGIN_PX, h - MARGIN_PX),
                       size=(flights, 2, 2))

    def position(k: int, s: float) -> tuple[tuple[float, float], bytes]:
        col, row = ends[k, 0] + s * (ends[k, 1] - ends[k, 0])
        lat, lon = pixel_latlon(col + 14, row - 14)
        return (lat, lon), frame_png(grey, col, row, frame_px)

    return position


def remote_positions(bounds: Sequence[float], grey: NDArray[np.uint8], flights: int,
                     frame_px: int, seed: int,
                     ) -> Positions:
    """Priors inside a remote server's reference ``[west, south, east, north]``; the frames
    are crops of the synthetic texture."""
    west, south, east, north = bounds
    rng = np.random.default_rng(seed + 1)
    ends = rng.uniform(0.3, 0.7, size=(flights, 2, 2))
    h, w = grey.shape

    def position(k: int, s: float) -> tuple[tuple[float, float], bytes]:
        u, v = ends[k, 0] + s * (ends[k, 1] - ends[k, 0])
        lat, lon = south + v * (north - south), west + u * (east - west)
        return (lat, lon), frame_png(grey, MARGIN_PX + u * (w - 2 * MARGIN_PX),
                                     MARGIN_PX + v * (h - 2 * MARGIN_PX), frame_px)

    return position


# --- clients --------------------------------------------------------------------------------


def multipart(fields: Mapping[str, str], file_field: str, filename: str,
              data: bytes) -> tuple[bytes, str]:
    """A multipart/form-data body and its content type."""
    boundary = uuid.uuid4().hex
    parts = [f'--{boundary}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'
             .encode() for k, v in fields.items()]
    parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{file_field}"; '
                 f'filename="{filename}"\r\nContent-Type: image/png\r\n\r\n'.encode()
                 + data + b"\r\n")
    parts.append(f"--{boundary}--\r\n".encode())
    return b"".join(parts), f"multipart/form-data; boundary={boundary}"


@dataclass(frozen=True)
class Attempt:
    """One HTTP request: its status (0: transport error), latency and the fix status."""

    status: int
    latency_s: float
    fix_status: str | None = None
    detail: str = ""


@dataclass
class ClientLog:
    attempts: list[Attempt] = field(default_factory=list)
    accepted: list[Shot] = field(default_factory=list)
    failed: list[Shot] = field(default_factory=list)


class Client:
    """One keep-alive connection posting shots in order; retries 429 after Retry-After."""

    def __init__(self, url: str, api_key: str | None = None, timeout_s: float = 120.0) -> None:
        u = urllib.parse.urlsplit(url)
        self.host, self.port = u.hostname or "127.0.0.1", u.port or 80
        self.headers = auth_headers(api_key)
        self.timeout_s = timeout_s
        self.conn: http.client.HTTPConnection | None = None
        self.log = ClientLog()

    def run(self, shots: Sequence[Shot]) -> ClientLog:
        for shot in shots:
            (self.log.accepted if self._post(shot) else self.log.failed).append(shot)
        self._close()
        return self.log

    def _post(self, shot: Shot) -> bool:
        body, ctype = multipart({"lat": repr(shot.lat), "lon": repr(shot.lon),
                                 "prior_sigma_m": "30", "flight_id": shot.flight,
                                 "frame_id": shot.frame_id, "timestamp": repr(shot.t)},
                                "frame", f"{shot.frame_id}.png", shot.data)
        transport_errors = 0
        for _ in range(MAX_ATTEMPTS):
            status, headers, payload, latency = self._request(body, ctype)
            if status == 0:
                self.log.attempts.append(Attempt(0, latency, None, payload.decode()))
                transport_errors += 1
                if transport_errors > TRANSPORT_RETRIES:
                    return False
                continue  # a retried /localize is idempotent: the fix is keyed by frame id
            fix_status = None
            if status == 200:
                fix_status = str(json.loads(payload).get("status"))
            self.log.attempts.append(Attempt(status, latency, fix_status,
                                             "" if status == 200 else payload[:300].decode()))
            if status != 429:
                return status == 200
            time.sleep(min(float(headers.get("retry-after") or 1), MAX_RETRY_WAIT_S))
        return False

    def _request(self, body: bytes, ctype: str) -> tuple[int, dict[str, str], bytes, float]:
        start = time.perf_counter()
        try:
            if self.conn is None:
                self.conn = http.client.HTTPConnection(self.host, self.port,
                                                       timeout=self.timeout_s)
            self.conn.request("POST", "/localize", body, {**self.headers, "Content-Type": ctype})
            resp = self.conn.getresponse()
            payload = resp.read()
            headers = {k.lower(): v for k, v in resp.getheaders()}
            if resp.will_close:
                self._close()
            return resp.status, headers, payload, time.perf_counter() - start
        except (OSError, http.client.HTTPException) as exc:
            self._close()
            return 0, {}, f"{type(exc).__name__}: {exc}".encode(), time.perf_counter() - start

    def _close(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None


def auth_headers(api_key: str | None) -> dict[str, str]:
    return {} if not api_key else {"X-API-Key": api_key}


def run_clients(url: str, plans: Sequence[Sequence[Shot]], api_key: str | None = None,
                ) -> tuple[list[ClientLog], float]:
    """Every plan on its own thread, all at once: (logs, wall seconds)."""
    logs: list[ClientLog] = [ClientLog() for _ in plans]
    start_gate = threading.Barrier(len(plans) + 1)

    def work(i: int) -> None:
        start_gate.wait()
        logs[i] = Client(url, api_key).run(plans[i])

    threads = [threading.Thread(target=work, args=(i,), name=f"load-client-{i}")
               for i in range(len(plans))]
    for th in threads:
        th.start()
    start_gate.wait()
    start = time.perf_counter()
    for th in threads:
        th.join()
    return logs, time.perf_counter() - start


# --- checks and report ----------------------------------------------------------------------


def get_json(url: str, path: str, api_key: str | None = None, timeout_s: float = 60.0) -> Any:
    req = urllib.request.Request(url.rstrip("/") + path, headers=auth_headers(api_key))
    with urllib.request.urlopen(req, timeout=timeout_s) as resp:
        return json.loads(resp.read())


def check_trajectories(url: str, plans: Sequence[Sequence[Shot]], accepted: Sequence[Shot],
                       api_key: str | None = None) -> dict[str, int]:
    """Lost (accepted, not stored), duplicated, foreign (never posted), out-of-order and
    wrong-time fixes over every flight of the plan."""
    posted = {(s.flight, s.frame_id): s.t for shots in plans for s in shots}
    want = {(s.flight, s.frame_id) for s in accepted}
    counts = Counter({"fixes": 0, "lost": 0, "duplicated": 0, "foreign": 0,
                      "out_of_order": 0, "wrong_time": 0})
    for flight in sorted({f for f, _ in posted}):
        traj = trajectory(url, flight, api_key)
        ids = [(flight, f["frame_id"]) for f in traj["fixes"]]
        times = [float(f["t"]) for f in traj["fixes"]]
        track_times = [float(p["t"]) for p in traj["track"]]
        counts["fixes"] += len(ids)
        counts["duplicated"] += len(ids) - len(set(ids))
        counts["lost"] += len({k for k in want if k[0] == flight} - set(ids))
        counts["foreign"] += len(set(ids) - set(posted))
        counts["out_of_order"] += sum(b < a for seq in (times, track_times)
                                      for a, b in itertools.pairwise(seq))
        counts["wrong_time"] += sum(1 for k, t in zip(ids, times, strict=True)
                                    if k in posted and abs(posted[k] - t) > 1e-3)
    return dict(counts)


def trajectory(url: str, flight: str, api_key: str | None = None) -> dict[str, Any]:
    """A flight's trajectory; an empty one when the flight does not exist (nothing accepted)."""
    try:
        out: dict[str, Any] = get_json(url, f"/trajectory/{urllib.parse.quote(flight)}",
                                       api_key)
    except urllib.error.HTTPError as exc:
        if exc.code != 404:
            raise
        return {"fixes": [], "track": []}
    return out


def percentile_ms(values: Sequence[float], q: float) -> float | None:
    return None if not values else round(float(np.percentile(values, q)) * 1000, 1)


@dataclass
class LoadReport:
    clients: int
    frames: int
    flights: int
    url: str
    wall_s: float
    statuses: dict[int, int]
    accepted: int
    failed: int
    latency_ms: dict[str, float | None]
    throughput_fps: float
    fix_statuses: dict[str, int]
    checks: dict[str, int]
    run_id: str = ""
    server: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        c = self.checks
        if self.server.get("exit status", 0) != 0:
            return False
        return (self.failed == 0 and not any(s >= 500 or s == 0 for s in self.statuses)
                and not (c["lost"] or c["duplicated"] or c["foreign"] or c["out_of_order"]
                         or c["wrong_time"]))


def report(logs: Sequence[ClientLog], wall_s: float, checks: dict[str, int],
           plans: Sequence[Sequence[Shot]], url: str, flights: int) -> LoadReport:
    """Counts, latency percentiles of the accepted requests and throughput."""
    attempts = [a for lg in logs for a in lg.attempts]
    ok_lat = [a.latency_s for a in attempts if a.status == 200]
    accepted = sum(len(lg.accepted) for lg in logs)
    return LoadReport(
        clients=len(plans), frames=max((len(p) for p in plans), default=0), flights=flights,
        url=url, wall_s=round(wall_s, 2),
        statuses=dict(sorted(Counter(a.status for a in attempts).items())),
        accepted=accepted, failed=sum(len(lg.failed) for lg in logs),
        latency_ms={"p50": percentile_ms(ok_lat, 50), "p95": percentile_ms(ok_lat, 95),
                    "max": percentile_ms(ok_lat, 100),
                    "mean": None if not ok_lat else round(float(np.mean(ok_lat)) * 1000, 1)},
        throughput_fps=round(accepted / wall_s, 2) if wall_s > 0 else 0.0,
        fix_statuses=dict(Counter(a.fix_status for a in attempts if a.fix_status)),
        checks=checks)


def format_report(r: LoadReport) -> str:
    codes = ", ".join(f"{'transport error' if k == 0 else k}: {v}"
                      for k, v in r.statuses.items())
    lat = r.latency_ms
    c = r.checks
    server = ", ".join(f"{k} {v}" for k, v in r.server.items())
    rows = [
        f"{PROG}: {r.clients} clients × {r.frames} frames over {r.flights} flights → {r.url}"
        + (f" ({server})" if server else ""),
        "",
        "| frames | accepted | failed | wall s | throughput frames/s | p50 ms | p95 ms "
        "| max ms |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
        f"| {r.clients * r.frames} | {r.accepted} | {r.failed} | {r.wall_s} | "
        f"{r.throughput_fps} | {lat['p50']} | {lat['p95']} | {lat['max']} |",
        "",
        f"responses: {codes}",
        "fixes: " + ", ".join(f"{k} {v}" for k, v in sorted(r.fix_statuses.items())),
        f"trajectories: {c['fixes']} fixes; {c['lost']} lost, {c['duplicated']} duplicated, "
        f"{c['foreign']} foreign, {c['out_of_order']} out of order, {c['wrong_time']} with "
        "a wrong time",
        "result: " + ("OK" if r.ok else "FAILED"),
    ]
    return "\n".join(rows)


# --- the server ------------------------------------------------------------------------------


def free_port() -> int:
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServerProcess:
    """``irfix serve`` as a child process on a free loopback port, logging to a file."""

    def __init__(self, caches: Sequence[Path], db: Path, log_path: Path, *,
                 model: str = "sift", env: Mapping[str, str] | None = None) -> None:
        self.caches, self.db, self.log_path, self.model = list(caches), db, log_path, model
        self.env = dict(env or {})
        self.proc: subprocess.Popen[bytes] | None = None
        self.port = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def pid(self) -> int:
        if self.proc is None:
            raise RuntimeError("server not started")
        return self.proc.pid

    def start(self, timeout_s: float = 60.0) -> ServerProcess:
        """Start and wait until ``/ready`` answers 200."""
        self.port = free_port()
        cmd = [sys.executable, "-m", "service.cli", "serve", "--db", str(self.db),
               "--model", self.model, "--port", str(self.port)]
        for cache in self.caches:
            cmd += ["--cache", str(cache)]
        env = {k: v for k, v in os.environ.items() if not k.startswith("IRFIX_")}
        env.update({"PYTHONUNBUFFERED": "1", **self.env})  # only the settings given here
        with open(self.log_path, "ab") as out:
            self.proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
        deadline = time.monotonic() + timeout_s
        while not self._ready():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.kill()
                raise RuntimeError(f"irfix serve did not become ready:\n{self.log_tail()}")
            time.sleep(0.1)
        return self

    def _ready(self) -> bool:
        try:
            with urllib.request.urlopen(self.url + "/ready", timeout=2) as resp:
                return bool(resp.status == 200)
        except OSError:
            return False

    def signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(sig)

    def wait(self, timeout_s: float) -> int:
        if self.proc is None:
            raise RuntimeError("server not started")
        return self.proc.wait(timeout_s)

    def kill(self) -> None:
        """SIGKILL (no cleanup at all) and reap."""
        self.signal(signal.SIGKILL)
        if self.proc is not None:
            self.proc.wait(30)

    def stop(self, timeout_s: float = 30.0) -> int:
        """SIGTERM and wait (SIGKILL after ``timeout_s``); the exit status."""
        if self.proc is None:
            return 0
        self.signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            return self.proc.returncode

    def log_tail(self, chars: int = 4000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-chars:]
        except OSError:
            return ""

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.stop()


# --- the command ----------------------------------------------------------------------------


def load(url: str, clients: int, frames: int, flights: int, position: Positions,
         seed: int = 0, api_key: str | None = None) -> LoadReport:
    """Run the load against ``url`` and check the trajectories."""
    run_id = f"load-{uuid.uuid4().hex[:8]}"
    plans = make_plan(clients, frames, flights, run_id, seed, position)
    logs, wall = run_clients(url, plans, api_key)
    accepted = [s for lg in logs for s in lg.accepted]
    checks = check_trajectories(url, plans, accepted, api_key)
    result = report(logs, wall, checks, plans, url, flights)
    result.run_id = run_id
    return result


@contextlib.contextmanager
def own_server(args: argparse.Namespace) -> Iterator[tuple[str, Any, dict[str, Any]]]:
    """A synthetic reference and ``irfix serve`` on it: (url, frame positions, server info)."""
    env = {}
    if args.concurrency is not None:
        env["IRFIX_CONCURRENCY"] = str(args.concurrency)
    if args.max_queue is not None:
        env["IRFIX_MAX_QUEUE"] = str(args.max_queue)
    with tempfile.TemporaryDirectory(prefix="irfix-load-") as tmp:
        work = Path(tmp)
        cache, grey = build_reference(work, args.seed)
        server = ServerProcess([cache], work / "service.sqlite", work / "serve.log", env=env)
        with server:
            info: dict[str, Any] = {"own server": "sift", **{k.removeprefix("IRFIX_").lower(): v
                                                             for k, v in env.items()}}
            yield server.url, synthetic_positions(grey, args.flights, args.frame_px,
                                                  args.seed), info
            info["exit status"] = server.stop()


def run(args: argparse.Namespace) -> int:
    if min(args.clients, args.frames, args.flights) < 1 or args.frame_px < 32:
        print(f"{PROG}: error: --clients, --frames and --flights must be ≥ 1, --frame-px ≥ 32",
              file=sys.stderr)
        return 2
    try:
        if args.url:
            refs = get_json(args.url, "/references", args.api_key)
            if not refs:
                raise RuntimeError(f"{args.url} has no reference loaded")
            grey = reference_grey(args.seed)
            position = remote_positions(refs[0]["lonlat_bounds"], grey, args.flights,
                                        args.frame_px, args.seed)
            result = load(args.url, args.clients, args.frames, args.flights, position, args.seed,
                          args.api_key)
        else:
            with own_server(args) as (url, position, info):
                result = load(url, args.clients, args.frames, args.flights, position,
                              args.seed)
                result.server = info
    except (OSError, RuntimeError, ValueError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result.__dict__, indent=1) if args.json else format_report(result))
    return 0 if result.ok else 1
