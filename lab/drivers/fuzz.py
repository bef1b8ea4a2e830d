"""Schema fuzzing of the service with schemathesis (the ``test`` extra): every operation of
``openapi.yaml`` gets generated requests — valid by the schema and deliberately invalid ones —
and every response is checked: never a 5xx, a documented status code, a documented content
type and a body that validates against the documented schema.

    from lab.drivers.fuzz import fuzz, synthetic_cache
    from service.api.live import LiveServer
    with LiveServer(create_app(settings, extractor=SiftExtractor())) as live:
        report = fuzz(live.url, Path("openapi.yaml"), examples=2000)

``synthetic_cache`` builds a tiny textured GeoTIFF reference and its SIFT tile cache, so a
fuzz run needs no real data (``irfix-lab fuzz`` without ``--url`` serves one).
"""

from __future__ import annotations

import logging
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

CHECK_NAMES = ("not_a_server_error", "status_code_conformance", "content_type_conformance",
               "response_schema_conformance")
#: Synthetic reference: UTM 33N, 0.5 m/px, top-left corner (easting, northing).
SYNTH_CRS = "EPSG:32633"
SYNTH_ORIGIN = (600_000.0, 5_340_000.0)


@dataclass
class OperationReport:
    """What the fuzzer sent to one operation and what came back."""

    operation: str
    examples: int = 0
    failures: int = 0
    statuses: Counter[int] = field(default_factory=Counter)
    samples: list[str] = field(default_factory=list)
    budget: int = 0

    def record(self, status: int, failure: str | None, keep: int = 3) -> None:
        self.examples += 1
        self.statuses[status] += 1
        if failure is not None:
            self.failures += 1
            if len(self.samples) < keep:
                self.samples.append(failure)


def synthetic_cache(directory: Path, *, height: int = 512, width: int = 640,
                    gsd_m: float = 0.5, seed: int = 5) -> Path:
    """Write a small textured UTM GeoTIFF under ``directory`` and index it with SIFT; the
    cache directory (for ``Settings(caches=...)`` with ``model="sift"``)."""
    import rasterio
    from affine import Affine
    from rasterio.errors import NotGeoreferencedWarning

    from lab.bench.synthetic import texture
    from tiles.extract import SiftExtractor
    from tiles.index import IndexSettings, build_index

    directory.mkdir(parents=True, exist_ok=True)
    tif = directory / "reference.tif"
    data = texture(height, width, seed=seed, floor=1)
    profile = {"driver": "GTiff", "width": width, "height": height, "count": 3,
               "dtype": "uint8", "crs": SYNTH_CRS, "tiled": True, "blockxsize": 256,
               "blockysize": 256,
               "transform": Affine(gsd_m, 0, SYNTH_ORIGIN[0], 0, -gsd_m, SYNTH_ORIGIN[1])}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        with rasterio.open(tif, "w", **profile) as ds:
            ds.write(data)
    cache = directory / "cache"
    build_index(tif, cache, SiftExtractor(), IndexSettings(tile_px=256, overlap_px=32))
    return cache


def _describe(exc: BaseException) -> str:
    failures = getattr(exc, "exceptions", None)
    if failures:
        return "; ".join(f"{getattr(f, 'title', type(f).__name__)}: "
                         f"{' '.join(str(getattr(f, 'message', f)).split())[:300]}"
                         for f in failures)
    text = " ".join(str(exc).split())
    return text[:300] if text else type(exc).__name__


def _in_coverage(case: Any, prior: tuple[float, float] | None, k: int) -> None:
    """Every other valid case with a lat/lon form gets a prior inside the reference, so that
    the fuzzer reaches the frame decoding and localization, not only the coverage check."""
    body = case.body
    if prior is not None and k % 2 == 0 and isinstance(body, dict) and "lat" in body:
        body["lat"], body["lon"] = prior
        if k % 4 == 0:  # and only the frame(s): the decoder and the engine get the bytes
            for key in [k for k in body if k not in ("lat", "lon", "frame", "files")]:
                del body[key]


def _fuzz_mode(operation: Any, mode: Any, base_url: str, examples: int, seed: int,
               report: OperationReport, session: Any, timeout_s: float,
               prior: tuple[float, float] | None) -> None:
    """Send up to ``examples`` requests of one generation mode (valid or invalid)."""
    import requests
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hseed
    from hypothesis.errors import Unsatisfiable
    from schemathesis import checks
    from schemathesis.core.failures import FailureGroup

    check_fns = [getattr(checks, name) for name in CHECK_NAMES]

    @hseed(seed)
    @settings(max_examples=examples, database=None, deadline=None,
              phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
    @given(case=operation.as_strategy(generation_mode=mode))
    def one(case: Any) -> None:
        if mode.name == "POSITIVE":
            _in_coverage(case, prior, report.examples)
        where = f"{case.method} {case.formatted_path}"
        try:
            response = case.call(base_url=base_url, session=session, timeout=timeout_s)
        except requests.RequestException as exc:  # reset, timeout: the server failed
            report.record(0, f"{where}: {_describe(exc)}")
            return
        try:
            case.validate_response(response, checks=check_fns)
        except FailureGroup as exc:
            report.record(response.status_code,
                          f"{response.status_code} {where}: {_describe(exc)}")
            return
        report.record(response.status_code, None)

    try:
        one()
    except Unsatisfiable:  # nothing of this mode can be generated (e.g. no invalid value)
        log.info("%s: no %s example can be generated", report.operation, mode.value)


def _fuzz_operation(operation: Any, base_url: str, budget: int, seed: int,
                    report: OperationReport, timeout_s: float,
                    prior: tuple[float, float] | None) -> None:
    """Up to ``budget`` requests, half valid and half invalid by the schema; what one mode
    cannot use (too few distinct requests) goes to the other."""
    import requests
    from schemathesis import GenerationMode

    with requests.Session() as session:
        modes = (GenerationMode.NEGATIVE, GenerationMode.POSITIVE)
        for i, mode in enumerate(modes):
            left = budget - report.examples
            share = left // (len(modes) - i)
            if share > 0:
                _fuzz_mode(operation, mode, base_url, share, seed + i, report, session,
                           timeout_s, prior)


def reference_centre(base_url: str, timeout_s: float = 30.0) -> tuple[float, float] | None:
    """(lat, lon) of the centre of the server's first reference (``GET /references``)."""
    import requests

    try:
        refs = requests.get(f"{base_url}/references", timeout=timeout_s).json()
        west, south, east, north = refs[0]["lonlat_bounds"]
    except (requests.RequestException, ValueError, LookupError, TypeError):
        return None
    return (south + north) / 2, (west + east) / 2


def fuzz(base_url: str, spec: Path, examples: int, *, seed: int = 0,
         timeout_s: float = 30.0) -> list[OperationReport]:
    """Fuzz every operation of ``spec`` on the server at ``base_url`` with ``examples``
    requests in all: split evenly, and what an operation with few distinct requests (no
    parameters) cannot use goes to the operations after it, then to a second round. Half
    the valid requests with a prior get one inside the server's first reference."""
    import schemathesis
    from schemathesis.core.result import Err

    schema = schemathesis.openapi.from_path(spec)
    operations = []
    for result in schema.get_all_operations():
        if isinstance(result, Err):
            raise result.err()  # the spec itself is invalid
        operations.append(result.ok())
    reports = [OperationReport(f"{op.method.upper()} {op.path}") for op in operations]
    prior = reference_centre(base_url, timeout_s)
    for round_ in range(2):
        todo = [i for i, r in enumerate(reports) if round_ == 0 or r.examples >= r.budget]
        for k, i in enumerate(todo):
            left = examples - sum(r.examples for r in reports)
            share = left // (len(todo) - k)
            if share <= 0:
                continue
            report = reports[i]
            before = report.examples
            report.budget = before + share
            _fuzz_operation(operations[i], base_url, report.budget, seed + 101 * round_ + 7 * i,
                            report, timeout_s, prior)
            log.info("%s: %d examples, %d failures", report.operation,
                     report.examples - before, report.failures)
    return reports


def format_table(reports: list[OperationReport]) -> str:
    """Plain-text table: operation, examples, failures, status codes seen."""
    rows = [(r.operation, str(r.examples), str(r.failures),
             " ".join(f"{s}×{n}" for s, n in sorted(r.statuses.items()))) for r in reports]
    total = ("total", str(sum(r.examples for r in reports)),
             str(sum(r.failures for r in reports)), "")
    head = ("operation", "examples", "failures", "statuses")
    widths = [max(len(row[c]) for row in [head, *rows, total]) for c in range(4)]

    def line(row: tuple[str, ...]) -> str:
        return "  ".join(cell.ljust(w) if c in (0, 3) else cell.rjust(w)
                         for c, (cell, w) in enumerate(zip(row, widths, strict=True))).rstrip()

    sep = "  ".join("-" * w for w in widths)
    return "\n".join([line(head), sep, *map(line, rows), sep, line(total)])
