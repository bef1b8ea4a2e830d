"""``irfix-lab bench failover``: replicas on PostgreSQL under SIGKILL (issue goal: 0 frames
lost or duplicated over 20 trials), and the fixes/s the stores commit.

    irfix-lab bench failover --trials 20 [--frames 40] [--lease 2] [--database-url URL]

Without ``--database-url`` it starts a throwaway PostgreSQL server (``lab.drivers.postgres``,
fsync on). Each trial is ``lab.drivers.failover.run_trial``. Tables go to stdout (markdown);
exit 1 when any trial lost or duplicated a frame or broke the event log, 2 on a setup error.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import logging
import math
import platform
import statistics
import sys
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lab.drivers.failover import TrialResult

log = logging.getLogger("irfix.bench.failover")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trials", type=int, default=20, help="SIGKILLs (default 20)")
    p.add_argument("--frames", type=int, default=40, help="frames per flight job (default 40)")
    p.add_argument("--lease", type=float, default=2.0, metavar="S",
                   help="IRFIX_JOB_LEASE_S of the replicas (default 2)")
    p.add_argument("--database-url", default=None, metavar="URL",
                   help="an empty PostgreSQL database to use (default: a throwaway server)")
    p.add_argument("--store-fixes", type=int, default=2000, metavar="N",
                   help="fixes per store throughput run (0: skip; default 2000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the kill points")


@contextlib.contextmanager
def _database(url: str | None) -> Iterator[tuple[str, str]]:
    """(URL of the replicas' database, URL of an empty one for the throughput runs)."""
    if url:
        yield url, url
        return
    from lab.drivers.postgres import PostgresCluster

    with PostgresCluster.start(fsync=True) as pg:
        yield pg.create_database("failover"), pg.create_database("throughput")


def trials_markdown(rows: Sequence[TrialResult]) -> str:
    lines = ["| trial | frames | done at kill | B's first fix after kill s | job done after "
             "kill s | lost | duplicated | events | ok |",
             "|---:|---:|---:|---:|---:|---:|---:|---|---|"]
    for r in rows:
        lines.append(f"| {r.trial} | {r.frames} | {r.done_at_kill} | {r.takeover_s:.2f} | "
                     f"{r.finish_s:.2f} | {r.lost} | {r.duplicated} | "
                     f"{'ok' if r.events_ok else 'BROKEN'} | "
                     f"{'yes' if r.ok else 'NO: ' + '; '.join(r.problems)} |")
    take = [r.takeover_s for r in rows if math.isfinite(r.takeover_s)]
    total_frames = sum(r.frames for r in rows)
    lines.append("")
    lines.append(f"**{len(rows)} trials, {total_frames} frames: "
                 f"{sum(r.lost for r in rows)} lost, {sum(r.duplicated for r in rows)} "
                 f"duplicated, {sum(not r.events_ok for r in rows)} broken event logs.** "
                 + (f"Takeover (SIGKILL → B's first fix): median {statistics.median(take):.2f} s, "
                    f"max {max(take):.2f} s." if take else ""))
    return "\n".join(lines)


def _throughput(url: str, fixes: int) -> str:
    from lab.drivers.failover import store_throughput
    from service.pgstore import PgStore
    from service.store import Store

    lines = ["| store | writer threads | fixes/s |", "|---|---:|---:|"]
    for threads in (1, 4):
        with PgStore(url) as pg:
            lines.append(f"| PostgreSQL (one replica's pool) | {threads} | "
                         f"{store_throughput(pg, threads, fixes):.0f} |")
    with tempfile.TemporaryDirectory() as tmp:
        for threads in (1, 4):
            with Store(Path(tmp) / f"s{threads}.sqlite") as lite:
                lines.append(f"| SQLite (WAL, synchronous=FULL) | {threads} | "
                             f"{store_throughput(lite, threads, fixes):.0f} |")
    return "\n".join(lines)


def run_command(args: argparse.Namespace) -> int:
    from lab.commands.load import build_reference
    from lab.drivers.failover import run_trials
    from lab.drivers.postgres import PostgresUnavailableError

    if args.trials < 1 or args.frames < 4 or args.lease <= 0:
        print("irfix-lab bench failover: error: need --trials >= 1, --frames >= 4, --lease > 0",
              file=sys.stderr)
        return 2
    started = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    try:
        with _database(args.database_url) as (url, spare), \
                tempfile.TemporaryDirectory(prefix="irfix-failover-") as tmp:
            cache, grey = build_reference(Path(tmp))
            results = run_trials(cache, grey, url, Path(tmp), trials=args.trials,
                                 frames=args.frames, lease_s=args.lease, seed=args.seed)
            throughput = _throughput(spare, args.store_fixes) if args.store_fixes else ""
    except PostgresUnavailableError as exc:
        print(f"irfix-lab bench failover: error: {exc}", file=sys.stderr)
        return 2
    print(f"## Failover — {args.trials} SIGKILLs of the replica running a "
          f"{args.frames}-frame job (lease {args.lease:g} s)\n")
    print(f"Command: `irfix-lab bench failover {' '.join(sys.argv[3:])}`; {started}; "
          f"{platform.node()} ({platform.machine()}, Python {platform.python_version()}).\n")
    print(trials_markdown(results))
    if throughput:
        print(f"\n### Store throughput ({args.store_fixes} fixes per run)\n\n{throughput}")
    return 0 if all(r.ok for r in results) else 1
