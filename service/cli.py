"""``irfix`` command line: the product's sub-commands, one module each.

Each sub-command lives in its own module under ``service/commands/`` and exposes
``register(subparsers)``; the module's handler returns a process exit code. The lab's commands
(training, evaluation, benchmarks, load and fuzz drivers) are ``irfix-lab`` (``lab.cli``).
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
    "service.commands.index",
    "service.commands.localize",
    "service.commands.serve",
)

DESCRIPTION = ("Localize UAV infrared frames against georeferenced satellite imagery "
               "with LLFE learned local features.")


def build_parser(modules: Sequence[str] = COMMAND_MODULES, prog: str = "irfix",
                 description: str = DESCRIPTION) -> argparse.ArgumentParser:
    """A parser with one sub-command per module of ``modules``."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more logging (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in modules:
        importlib.import_module(name).register(sub)
    return parser


def run(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> int:
    """Parse ``argv``, set up logging and run the chosen sub-command's handler."""
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.handler(args))
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130


def main(argv: Sequence[str] | None = None) -> int:
    return run(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
