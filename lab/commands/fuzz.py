"""``irfix-lab fuzz``: schema fuzzing of the HTTP service with schemathesis (the ``test`` extra).

    irfix-lab fuzz --examples 2000                       # serves a synthetic reference itself
    irfix-lab fuzz --examples 500 --url http://127.0.0.1:8080 [--spec openapi.yaml]

Every operation of the committed ``openapi.yaml`` gets generated requests, valid and invalid
by the schema; every response must be no 5xx, have a documented status code and content type
and a body that validates against the documented schema. Without ``--url`` a server is started
on a loopback port over a small synthetic GeoTIFF reference (SIFT features, temporary
database). Prints a table of operations, examples and failures to stdout; exit code 1 when any
response failed a check, 2 on a setup error (schemathesis missing, server did not start).
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

log = logging.getLogger("irfix.fuzz")
PROG = "irfix-lab fuzz"
SPEC = Path(__file__).resolve().parents[2] / "openapi.yaml"


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("fuzz", help="schema-fuzz the HTTP service (schemathesis)",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--examples", type=int, default=2000,
                   help="requests in all, split between the operations (default 2000)")
    p.add_argument("--url", help="fuzz this running server instead of a synthetic one")
    p.add_argument("--spec", type=Path, default=SPEC,
                   help=f"OpenAPI document (default: the committed {SPEC.name})")
    p.add_argument("--seed", type=int, default=0, help="hypothesis seed (default 0)")
    p.add_argument("--timeout", type=float, default=60.0,
                   help="seconds allowed per request (default 60)")
    p.set_defaults(handler=run)


def _error(msg: str) -> int:
    print(f"{PROG}: error: {msg}", file=sys.stderr)
    return 2


def _run_local(args: argparse.Namespace) -> tuple[list[Any], float]:
    """Serve a synthetic reference on loopback and fuzz it."""
    from lab.drivers.fuzz import fuzz, synthetic_cache
    from service.api import create_app
    from service.api.live import LiveServer
    from service.settings import Settings
    from tiles.extract import SiftExtractor

    with tempfile.TemporaryDirectory(prefix="irfix-fuzz-") as tmp:
        cache = synthetic_cache(Path(tmp) / "reference")
        settings = Settings(caches=(cache,), db=Path(tmp) / "service.sqlite", model="sift",
                            max_upload_bytes=4 << 20, max_batch_bytes=16 << 20)
        with LiveServer(create_app(settings, extractor=SiftExtractor())) as live:
            t0 = time.perf_counter()
            reports = fuzz(live.url, args.spec, args.examples, seed=args.seed,
                           timeout_s=args.timeout)
            return reports, time.perf_counter() - t0


def run(args: argparse.Namespace) -> int:
    try:
        import schemathesis  # noqa: F401
    except ImportError:
        return _error("needs schemathesis: pip install -e '.[test]'")
    from lab.drivers.fuzz import format_table, fuzz

    if not args.spec.is_file():
        return _error(f"--spec {args.spec}: no such file")
    if args.examples < 1:
        return _error("--examples must be ≥ 1")
    logging.getLogger("python_multipart").setLevel(logging.ERROR)  # malformed bodies, on purpose
    try:
        if args.url:
            t0 = time.perf_counter()
            reports = fuzz(args.url.rstrip("/"), args.spec, args.examples, seed=args.seed,
                           timeout_s=args.timeout)
            elapsed = time.perf_counter() - t0
        else:
            reports, elapsed = _run_local(args)
    except RuntimeError as exc:  # uvicorn did not start
        return _error(str(exc))
    sys.stdout.write(format_table(reports) + "\n")
    failures = sum(r.failures for r in reports)
    sys.stdout.write(f"\n{sum(r.examples for r in reports)} requests in {elapsed:.1f} s, "
                     f"{failures} failure(s)\n")
    for r in reports:
        for sample in r.samples:
            sys.stdout.write(f"FAIL {r.operation}: {sample}\n")
    return 1 if failures else 0
