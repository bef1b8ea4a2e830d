"""Stage-2 evidence: the benchmark after each iteration, as the paper's Table 3.

    python -m lab.training.report runs/bench/stage2-*/matching.json

Reads the ``matching.json`` files written by ``irfix-lab bench matching`` (test split) and prints
one row per LLFE model (``llfe:iterK``) and baseline: F1 at 0/30/45° for 2K and 6K keypoints,
their mean (the selection score), and F1 per dataset at 6K. A model seen in several files keeps
its first rows (the benchmark is deterministic: the same model gives the same rows).
"""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)
DATASETS = ("srif_optical_infrared", "nirvis_rs", "stgl_boson", "landsat8_tir", "landsat5_tm")


def load_rows(paths: Iterable[Path]) -> dict[str, list[dict[str, Any]]]:
    """Rows per method name, from every matching.json (first file wins for a name)."""
    rows: dict[str, list[dict[str, Any]]] = {}
    for path in paths:
        data = json.loads(path.read_text())
        if data.get("benchmark") != "matching" or data.get("split") != "test":
            raise ValueError(f"{path}: not a test-split matching benchmark")
        seen: dict[str, list[dict[str, Any]]] = {}
        for row in data["rows"]:
            seen.setdefault(row["method"], []).append(row)
        for name, method_rows in seen.items():
            rows.setdefault(name, method_rows)
    return rows


def f1(rows: Sequence[dict[str, Any]], budget: int, dataset: str = "all") -> list[float]:
    """F1 at each viewpoint (sorted) for one budget and dataset."""
    sel = sorted((r for r in rows if r["budget"] == budget and r["dataset"] == dataset),
                 key=lambda r: r["viewpoint"])
    return [float(r["f1"]) for r in sel]


def score(rows: Sequence[dict[str, Any]]) -> float:
    """Selection score: mean F1 over the viewpoints and both budgets (all test pairs)."""
    values = f1(rows, 2048) + f1(rows, 6144)
    return sum(values) / len(values) if values else float("nan")


def _order(name: str) -> tuple[int, int, str]:
    if name.startswith("llfe:iter") and name[9:].isdigit():
        return 0, int(name[9:]), name
    return 1, 0, name


def table(rows: dict[str, list[dict[str, Any]]]) -> str:
    """Markdown table: one row per method, iterations first in order."""
    fmt = "/".join
    lines = ["| model | F1 2K 0°/30°/45° | F1 6K 0°/30°/45° | mean F1 | 6K per dataset "
             "(SRIF · NIR-VIS · STGL · L8 TIR · L5 TM, 0°) |", "|---|---|---|---|---|"]
    for name in sorted(rows, key=_order):
        r = rows[name]
        per = " · ".join(f"{(f1(r, 6144, d) or [float('nan')])[0]:.2f}" for d in DATASETS)
        lines.append(f"| {name} | {fmt(f'{v:.2f}' for v in f1(r, 2048))} | "
                     f"{fmt(f'{v:.2f}' for v in f1(r, 6144))} | {score(r):.3f} | {per} |")
    return "\n".join(lines)


def best_iteration(rows: dict[str, list[dict[str, Any]]]) -> tuple[str, float]:
    """The LLFE iteration with the highest score (ties: the earlier iteration)."""
    iters = [n for n in rows if _order(n)[0] == 0]
    if not iters:
        raise ValueError("no llfe:iterK rows")
    best = max(sorted(iters, key=_order), key=lambda n: score(rows[n]))
    return best, score(rows[best])


def main(argv: Sequence[str] | None = None) -> int:
    paths = [Path(a) for a in (sys.argv[1:] if argv is None else argv)]
    if not paths:
        sys.stderr.write("usage: python -m lab.training.report MATCHING.json [...]\n")
        return 2
    try:
        rows = load_rows(paths)
        best, value = best_iteration(rows)
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        sys.stderr.write(f"lab.training.report: error: {exc}\n")
        return 2
    sys.stdout.write(table(rows) + "\n\n")
    sys.stdout.write(f"best: {best} (mean F1 {value:.3f}); stage 1 = llfe:iter0 "
                     f"({score(rows['llfe:iter0']):.3f})\n" if "llfe:iter0" in rows else
                     f"best: {best} (mean F1 {value:.3f})\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
