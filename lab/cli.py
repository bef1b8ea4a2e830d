"""``irfix-lab`` command line: training, export, evaluation, benchmarks, load and fuzzing."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from service.cli import build_parser, run

COMMAND_MODULES = (
    "lab.commands.train",
    "lab.commands.export",
    "lab.commands.evaluate",
    "lab.commands.bench",
    "lab.commands.fuzz",
    "lab.commands.load",
)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser(COMMAND_MODULES, prog="irfix-lab",
                          description="irfix's lab: train and export LLFE models, evaluate "
                                      "features, benchmark matching and the service, load and "
                                      "fuzz a running service.")
    return run(parser, argv)


if __name__ == "__main__":
    sys.exit(main())
