"""``irfix serve``: the HTTP localization service (FastAPI on uvicorn).

    irfix serve --cache DIR [--cache DIR ...] [--db irfix-service.sqlite] [--model llfe-fast]
                [--host 127.0.0.1] [--port 8080]
    irfix serve --write-openapi openapi.yaml

Every option can also come from the environment (``IRFIX_CACHES``, ``IRFIX_DB``,
``IRFIX_MODEL`` …, see ``service.settings``); options given here win.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from types import FrameType
from typing import Any

log = logging.getLogger(__name__)
PROG = "irfix serve"


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("serve", help="run the HTTP localization service",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cache", action="append", type=Path, metavar="DIR", dest="caches",
                   help="reference tile cache built by `irfix index` (repeatable)")
    p.add_argument("--db", type=Path, help="service database (SQLite, WAL)")
    p.add_argument("--model", help="model name, .onnx path or 'sift' (the caches' extractor)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080)")
    p.add_argument("--threads", type=int, help="onnxruntime threads (default: all cores)")
    p.add_argument("--max-upload-mb", type=float, help="largest single frame upload (MiB)")
    p.add_argument("--write-openapi", type=Path, metavar="FILE",
                   help="write the OpenAPI spec as YAML and exit")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from service.errors import ServiceError
    from service.settings import Settings
    from tiles.errors import TilesError

    if args.write_openapi:
        from service.api.openapi import openapi_yaml

        args.write_openapi.write_text(openapi_yaml(), encoding="utf-8")
        return 0
    overrides: dict[str, Any] = {}
    if args.caches:
        overrides["caches"] = tuple(args.caches)
    if args.db:
        overrides["db"] = args.db
    if args.model:
        overrides["model"] = args.model
    if args.threads is not None:
        overrides["threads"] = args.threads
    if args.max_upload_mb is not None:
        overrides["max_upload_bytes"] = int(args.max_upload_mb * (1 << 20))
    try:
        settings = Settings(**overrides)
        for cache in settings.caches:
            if not cache.is_dir():
                raise ServiceError(f"--cache {cache}: no such directory")
        import uvicorn

        from service.api import create_app
        from service.api.context import ServiceContext
        from service.api.live import attach

        probe = ServiceContext(settings)  # fail fast (exit 2) on a bad model or cache
        probe.open(start_jobs=False)
        extractor = probe.extractor
        probe.close()
        app = create_app(settings, extractor=extractor)
    except (ServiceError, TilesError, ValidationError, ValueError, OSError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        from models.errors import ModelError

        if isinstance(exc, ModelError):
            print(f"{PROG}: error: model {settings.model!r}: {exc}", file=sys.stderr)
            return 2
        raise
    with _graceful_sigterm():
        server = uvicorn.Server(uvicorn.Config(
            app, host=args.host, port=args.port, log_level="info", access_log=False,
            timeout_graceful_shutdown=SHUTDOWN_TIMEOUT_S))
        attach(app, server)
        server.run()
    return 0


SHUTDOWN_TIMEOUT_S = 30


@contextlib.contextmanager
def _graceful_sigterm() -> Iterator[None]:
    """SIGTERM → uvicorn's graceful shutdown (in-flight requests answered, the job runner lets
    its frame commit), then exit 0: uvicorn re-raises the signal once done, and this handler
    takes it instead of the default one that would kill the process (status 143)."""
    def stopped(signum: int, frame: FrameType | None) -> None:
        log.info("stopped by SIGTERM after a graceful shutdown")

    previous = signal.signal(signal.SIGTERM, stopped)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
