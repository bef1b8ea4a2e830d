"""Distributed indexing on Ray: a pool of actors extracts tiles, the driver writes the cache.

    build_index_ray(reference, cache_dir, partial(load_extractor, "llfe-fast-fr", threads=1),
                    settings, RayOptions(address="local"))

The driver (this process) plans the grid, skips the tiles already in the cache and hands
batches of tile keys to one ``TileWorker`` actor per CPU. Each actor opens the reference itself
(a path every node sees, or a COG URL) and loads the extractor once, with one thread: the number
of workers is the parallelism. It reads its own windows and returns finished ``TileFeatures``
(map coordinates, int8 descriptors). The driver is the single writer of the SQLite cache.
It writes each result as it arrives, with a bounded number of batches in flight (``ray.wait``),
so everything the build shares with ``build_index`` holds: the same tiles and bytes, the same
manifest and cache key, resume after a killed driver. A killed worker process is restarted by
Ray and its batches are retried (``max_restarts`` / ``max_task_retries``).

Ray is optional (``pip install 'irfix[ray]'``); it is imported only when a build starts.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tiles.errors import ClusterError, TilesError
from tiles.extract import ExtractionSettings, FeatureExtractor, extract_patch
from tiles.grid import TileGrid, TileKey
from tiles.index import (
    IndexProgress,
    IndexReport,
    IndexSettings,
    ProgressCallback,
    build_index,
)
from tiles.raster import ReferenceInfo, ReferenceReader, open_reference
from tiles.store import TileFeatures, TileWriter, make_tile_features

log = logging.getLogger(__name__)

ExtractorFactory = Callable[[], FeatureExtractor]
"""Builds the extractor inside each worker (picklable: a module-level function or class, or a
``functools.partial`` of one, e.g. ``partial(load_extractor, name, threads=1)``)."""

RAY_MISSING = "Ray is not installed: pip install 'irfix[ray]' (on the driver and every node)"
CONNECT_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class RayOptions:
    """Where and how wide to run.

    ``address``: ``local`` starts a Ray runtime in this process (loopback only), ``auto`` joins
    the cluster this machine belongs to (``ray start``), ``HOST:PORT`` joins that head.
    ``workers``: actors, one CPU each (default: every CPU of the cluster; for ``local`` also
    the runtime's CPU count). ``batch_tiles`` tiles per task, ``in_flight`` tasks queued per
    worker (bounds the driver's memory), ``max_restarts`` per worker and retries per task.
    ``runtime_env``: Ray's runtime environment of the workers (e.g. ``{"env_vars": {…}}``).
    """

    address: str = "local"
    workers: int | None = None
    batch_tiles: int = 4
    in_flight: int = 2
    max_restarts: int = 3
    start_timeout_s: float = 300.0
    runtime_env: Mapping[str, Any] | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        parse_address(self.address)
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"Ray workers must be ≥ 1, got {self.workers}")
        if self.batch_tiles < 1 or self.in_flight < 1 or self.max_restarts < 0:
            raise ValueError("batch_tiles and in_flight must be ≥ 1, max_restarts ≥ 0")


@dataclass(frozen=True)
class RayStats:
    """Where the time of a distributed build went.

    ``startup_s``: joining or starting Ray and the workers' start (reference opened, model
    loaded); ``elapsed_s``: first batch queued → last tile written; ``read_s``, ``extract_s``:
    the workers' window reads and extraction, summed over them; ``fetch_s``, ``write_s``,
    ``wait_s``: the driver getting results, writing SQLite, and idle; ``restarts``: worker
    processes that replaced a dead one.
    """

    workers: int
    nodes: int
    tiles: int
    batches: int
    restarts: int
    startup_s: float
    elapsed_s: float
    read_s: float
    extract_s: float
    fetch_s: float
    write_s: float
    wait_s: float


@dataclass(frozen=True)
class WorkerJob:
    """What every worker needs: the reference as the nodes see it, the grid, the extractor."""

    reference: str
    grid: TileGrid
    extraction: ExtractionSettings
    factory: ExtractorFactory


@dataclass(frozen=True)
class WorkerInfo:
    """A started worker: process, host, and what it will compute with."""

    pid: int
    host: str
    raster: tuple[object, ...]
    extractor_sha256: str


@dataclass(frozen=True)
class BatchResult:
    """Finished tiles of one batch with the worker's own timings."""

    tiles: tuple[TileFeatures, ...]
    pid: int
    read_s: float
    extract_s: float


def parse_address(address: str) -> tuple[str, int] | None:
    """(host, port) of ``HOST:PORT``, None for ``local``/``auto``; ``ValueError`` otherwise."""
    if address in ("local", "auto"):
        return None
    host, sep, port = address.rpartition(":")
    if sep and host and port.isdigit() and 0 < int(port) < 65536 and "/" not in address:
        return host.strip("[]"), int(port)
    raise ValueError(f"--ray {address!r}: expected 'local', 'auto' or HOST:PORT of a Ray head "
                     "(e.g. 10.0.0.5:6379)")


def raster_fingerprint(info: ReferenceInfo) -> tuple[object, ...]:
    """What must agree between the driver's and a worker's view of the reference."""
    return (info.width, info.height, info.count, info.dtype, info.transform, info.crs,
            info.bands, info.nodata)


def worker_path(path: str) -> str:
    """The reference as workers open it: an absolute path (their working directory is not the
    driver's), or the URL / GDAL virtual path as given."""
    p = Path(path)
    return str(p.resolve()) if p.exists() else path


def batches(keys: Sequence[TileKey], size: int) -> list[list[TileKey]]:
    """``keys`` in consecutive runs of ``size`` (neighbouring tiles share source blocks)."""
    return [list(keys[i:i + size]) for i in range(0, len(keys), size)]


def batch_size(tiles: int, workers: int, largest: int) -> int:
    """Tiles per task: ``largest``, smaller when fewer than 4 batches per worker would be left
    (the last batches would leave workers idle)."""
    return max(1, min(largest, tiles // (4 * workers)))


# ---------------------------------------------------------------------------------------------
# worker side


class TileWorker:
    """A Ray actor: opens the reference and builds the extractor once (lazily, so that a
    restarted process reopens them), then extracts batches of tiles. The reader stays open
    for the life of the process (``ray.kill`` ends it)."""

    def __init__(self, job: WorkerJob) -> None:
        self._job = job
        self._stack = ExitStack()
        self._reader: ReferenceReader | None = None
        self._extractor: FeatureExtractor | None = None

    def _open(self) -> tuple[ReferenceReader, FeatureExtractor]:
        if self._reader is None or self._extractor is None:
            import cv2

            cv2.setNumThreads(1)  # the worker count is the parallelism
            self._reader = self._stack.enter_context(
                open_reference(self._job.reference, frame=self._job.grid.frame))
            self._extractor = self._job.factory()
        return self._reader, self._extractor

    def ready(self) -> WorkerInfo:
        reader, extractor = self._open()
        return WorkerInfo(os.getpid(), socket.gethostname(), raster_fingerprint(reader.info),
                          extractor.sha256)

    def pid(self) -> int:
        return os.getpid()

    def extract(self, keys: Sequence[TileKey]) -> BatchResult:
        reader, extractor = self._open()
        grid, tiles, read_s, extract_s = self._job.grid, [], 0.0, 0.0
        for key in keys:
            t0 = time.perf_counter()
            patch = reader.read_tile(grid, key)
            t1 = time.perf_counter()
            features = extract_patch(extractor, patch, self._job.extraction)
            tiles.append(make_tile_features(grid, key, features, float(patch.valid.mean())))
            read_s, extract_s = read_s + t1 - t0, extract_s + time.perf_counter() - t1
        return BatchResult(tuple(tiles), os.getpid(), read_s, extract_s)


# ---------------------------------------------------------------------------------------------
# driver side


def import_ray() -> Any:
    """The ``ray`` module, or ``ClusterError`` saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise ClusterError(RAY_MISSING) from exc
    return ray


def check_reachable(address: str) -> None:
    """Fail fast (``ClusterError``) when a HOST:PORT head does not answer: ``ray.init`` would
    retry for minutes."""
    target = parse_address(address)
    if target is None:
        return
    try:
        socket.create_connection(target, timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ClusterError(f"cannot reach a Ray head at {address} ({reason}); start one with "
                           "`ray start --head` (docs/INDEXING.md)") from exc


@contextmanager
def ray_runtime(options: RayOptions) -> Iterator[Any]:
    """Connect to (or start) the Ray runtime of ``options``; shut down what this started. An
    already connected process (a library caller's own ``ray.init``) is used as it is."""
    ray = import_ray()
    check_reachable(options.address)
    if ray.is_initialized():
        yield ray
        return
    kwargs: dict[str, Any] = {"logging_level": logging.WARNING}
    kwargs["address"] = options.address  # "local": a new runtime, whatever RAY_ADDRESS says
    if options.address == "local":
        kwargs.update(num_cpus=options.workers, include_dashboard=False,
                      _node_ip_address="127.0.0.1")
    try:
        ray.init(**kwargs)
    except ConnectionError as exc:
        raise ClusterError(f"no Ray cluster found for {options.address!r} (start one with "
                           "`ray start --head`, or give --ray HOST:PORT)") from exc
    except (RuntimeError, ValueError) as exc:
        raise ClusterError(f"cannot start or join Ray at {options.address!r}: "
                           f"{_first_line(exc)}") from exc
    try:
        yield ray
    finally:
        ray.shutdown()


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


class RayProcessor:
    """``tiles.index.TileProcessor`` on Ray (see the module docstring).

    ``stats`` describes the last build; ``worker_pids`` the workers of the running one.
    """

    def __init__(self, options: RayOptions, factory: ExtractorFactory) -> None:
        self.options = options
        self.factory = factory
        self.stats: RayStats | None = None
        self.worker_pids: list[int] = []
        self._nodes = 0

    def __call__(self, reader: ReferenceReader, grid: TileGrid, extractor: FeatureExtractor,
                 extraction: ExtractionSettings, writer: TileWriter, todo: list[TileKey],
                 skipped: int, on_progress: ProgressCallback | None) -> None:
        if not todo:
            return
        start = time.monotonic()
        with ray_runtime(self.options) as ray:
            job = WorkerJob(worker_path(reader.path), grid, extraction, self.factory)
            actors = self._start(ray, job, reader.info, extractor)
            startup_s = time.monotonic() - start
            try:
                run = _Run(ray, actors, self.options.in_flight, writer, len(grid), skipped,
                           on_progress)
                run.drive(batches(todo, batch_size(len(todo), len(actors),
                                                   self.options.batch_tiles)))
            finally:
                for actor in actors:
                    ray.kill(actor)
                self.worker_pids = []
        self.stats = run.stats(len(actors), self._nodes, startup_s)

    def _start(self, ray: Any, job: WorkerJob, info: ReferenceInfo,
               extractor: FeatureExtractor) -> list[Any]:
        t0 = time.monotonic()
        cpus = int(ray.cluster_resources().get("CPU", 1))
        count = self.options.workers or max(cpus, 1)
        if count > cpus:
            log.warning("%d Ray workers asked, the cluster has %d CPUs: some wait for a node",
                        count, cpus)
        retries = self.options.max_restarts
        actor_cls = ray.remote(TileWorker).options(
            num_cpus=1, max_restarts=retries, max_task_retries=retries,
            scheduling_strategy="SPREAD", runtime_env=dict(self.options.runtime_env or {}) or None)
        actors = [actor_cls.remote(job) for _ in range(count)]
        try:
            infos: list[WorkerInfo] = ray.get([a.ready.remote() for a in actors],
                                              timeout=self.options.start_timeout_s)
            self._check(infos, info, extractor)
        except BaseException as exc:
            for actor in actors:
                ray.kill(actor)
            if isinstance(exc, ray.exceptions.GetTimeoutError):
                raise ClusterError(f"{count} Ray workers did not start within "
                                   f"{self.options.start_timeout_s:g} s (the cluster has "
                                   f"{cpus} CPUs)") from exc
            if isinstance(exc, ray.exceptions.RayTaskError | ray.exceptions.RayActorError):
                raise _worker_error(ray, exc) from exc
            raise
        self.worker_pids = [i.pid for i in infos]
        self._nodes = len({i.host for i in infos})
        log.info("%d Ray workers on %d nodes ready in %.1f s", count, self._nodes,
                 time.monotonic() - t0)
        return actors

    @staticmethod
    def _check(infos: Sequence[WorkerInfo], info: ReferenceInfo,
               extractor: FeatureExtractor) -> None:
        expected = raster_fingerprint(info)
        for w in infos:
            if w.extractor_sha256 != extractor.sha256:
                raise ClusterError(
                    f"the worker on {w.host} has model sha256 {w.extractor_sha256[:12]}, the "
                    f"driver {extractor.sha256[:12]}: install the same irfix and weights on "
                    "every node")
            if w.raster != expected:
                raise ClusterError(f"the worker on {w.host} reads another raster at "
                                   f"{info.identity.path}: every node must see the same file")


def _worker_error(ray: Any, exc: BaseException) -> TilesError:
    """A worker's failure: its own ``TilesError`` as it is, anything else as a
    ``ClusterError`` (an actor that died more often than it may restart, a bug)."""
    if isinstance(exc, ray.exceptions.RayTaskError):
        cause = getattr(exc, "cause", None)
        if isinstance(cause, TilesError):
            return cause
        return ClusterError(f"a Ray worker failed: {_first_line(cause or exc)}")
    return ClusterError(f"a Ray worker died and could not be restarted: {_first_line(exc)}")


class _Run:
    """The driver's loop: keep every worker ``in_flight`` batches deep, write what arrives."""

    def __init__(self, ray: Any, actors: Sequence[Any], in_flight: int, writer: TileWriter,
                 total: int, skipped: int, on_progress: ProgressCallback | None) -> None:
        self.ray, self.actors, self.depth, self.writer = ray, actors, in_flight, writer
        self.total, self.skipped, self.on_progress = total, skipped, on_progress
        self.pending: dict[Any, Any] = {}
        self.done = self.keypoints = self.batches = 0
        self.read_s = self.extract_s = self.fetch_s = self.write_s = self.wait_s = 0.0
        self.pids: set[int] = set()
        self.start = time.monotonic()
        self.end: float | None = None

    def drive(self, work: list[list[TileKey]]) -> None:
        queue = deque(work)
        for _ in range(self.depth):
            for actor in self.actors:
                self._submit(actor, queue)
        log_every = max(len(work) // 10, 1)
        while self.pending:
            t0 = time.monotonic()
            ready, _ = self.ray.wait(list(self.pending), num_returns=1)
            t1 = time.monotonic()
            actor = self.pending.pop(ready[0])
            try:
                result: BatchResult = self.ray.get(ready[0])
            except (self.ray.exceptions.RayTaskError, self.ray.exceptions.RayActorError) as exc:
                raise _worker_error(self.ray, exc) from exc
            self.wait_s, self.fetch_s = self.wait_s + t1 - t0, self.fetch_s + time.monotonic() - t1
            self._submit(actor, queue)  # keep the worker busy while this one is written
            self._write(result)
            if self.batches % log_every == 0 or not self.pending:
                log.info("tile %d/%d (%d keypoints, %.2f tiles/s)", self.skipped + self.done,
                         self.total, self.keypoints, self.done / self._elapsed())
        self.end = time.monotonic()

    def _submit(self, actor: Any, queue: deque[list[TileKey]]) -> None:
        if queue:
            self.pending[actor.extract.remote(queue.popleft())] = actor

    def _write(self, result: BatchResult) -> None:
        t0 = time.monotonic()
        for tile in result.tiles:
            self.writer.put(tile)
            self.done += 1
            self.keypoints += len(tile)
            if self.on_progress is not None:
                self.on_progress(IndexProgress(self.skipped + self.done, self.total,
                                               self.skipped, self.keypoints, self._elapsed()))
        self.write_s += time.monotonic() - t0
        self.batches += 1
        self.pids.add(result.pid)
        self.read_s += result.read_s
        self.extract_s += result.extract_s

    def _elapsed(self) -> float:
        return max((self.end or time.monotonic()) - self.start, 1e-9)

    def stats(self, workers: int, nodes: int, startup_s: float) -> RayStats:
        elapsed = self._elapsed()
        return RayStats(workers=workers, nodes=nodes, tiles=self.done, batches=self.batches,
                        restarts=max(len(self.pids) - workers, 0),
                        startup_s=round(startup_s, 3), elapsed_s=round(elapsed, 3),
                        read_s=round(self.read_s, 3), extract_s=round(self.extract_s, 3),
                        fetch_s=round(self.fetch_s, 3), write_s=round(self.write_s, 3),
                        wait_s=round(self.wait_s, 3))


def build_index_ray(reference: str | Path, cache_dir: str | Path, factory: ExtractorFactory,
                    settings: IndexSettings | None = None,
                    options: RayOptions | None = None, *,
                    on_progress: ProgressCallback | None = None) -> IndexReport:
    """``build_index`` with the tiles computed on Ray: same cache, same bytes, same report.

    ``factory`` is called once here (the manifest's model identity) and once per worker.
    Raises what ``build_index`` raises, and ``ClusterError``.
    """
    return build_index(reference, cache_dir, factory(), settings or IndexSettings(),
                       on_progress=on_progress,
                       processor=RayProcessor(options or RayOptions(), factory))
