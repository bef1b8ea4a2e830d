"""``irfix`` command line: one sub-command per pipeline stage.

Each sub-command lives in its own module under ``service/commands/`` and exposes
``register(subparsers)``; the module's handler returns a process exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

COMMAND_MODULES = (
    "service.commands.extract",
    "service.commands.match",
    "service.commands.train",
    "service.commands.export",
    "service.commands.index",
    "service.commands.evaluate",
    "service.commands.bench",
    "service.commands.serve",
    "service.commands.fuzz",
    "service.commands.load",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="irfix",
        description="Localize UAV infrared frames against georeferenced satellite imagery "
                    "with LLFE learned local features.")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more logging (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.handler(args))
    except KeyboardInterrupt:
        print("irfix: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
