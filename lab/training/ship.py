"""The replacement rule, as a command: does a candidate model replace the default?

    python -m lab.training.ship --evaluate held.json --bench matching.json \\
        --candidate runs/x/model.onnx [--default llfe-fast-fr] [--margin 0.01]

``--evaluate`` is the ``--json`` output of ``irfix-lab evaluate`` on the held-out split with both
models in one run; ``--bench`` one or more ``matching.json`` of ``irfix-lab bench matching`` (test
split) holding both models and SIFT (the benchmark is deterministic, so runs combine).
The rule:

1. **held-out features**: the mean MMA@3 over ``SUITES`` (NAIP RGB↔RGB, RGB↔NIR, GeoTIFF) is
   at least the default's plus ``margin``;
2. **cross-modal**: the test-split mean F1 (0/30/45°, 2K and 6K keypoints,
   ``lab.training.report.score``) is at least SIFT's in the same run.

It also prints, without deciding on them, what MMA@3 does not see: H acc@3 and the median
corner error per suite, and the suites where the candidate's H acc@3 is lower than the
default's: MMA can move against homography quality, and the rule does not weigh them.
Exit status 0: ship; 1: do not ship; 2: bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lab.training.report import load_rows, score

SUITES = ("naip-rgb", "naip-rgb-nir", "geotiff-rgb")
BASELINE = "sift"


@dataclass(frozen=True)
class Verdict:
    """The rule's inputs and outcome for one candidate against the default."""

    mma3: dict[str, float]  # mean held-out MMA@3 over SUITES, per model
    f1: dict[str, float]  # test-split mean F1, per model and SIFT
    hacc3: dict[str, dict[str, float]]  # model → suite → H acc@3
    corner_px: dict[str, dict[str, float]]  # model → suite → median corner error
    margin: float
    candidate: str
    default: str

    @property
    def features_ok(self) -> bool:
        return self.mma3[self.candidate] >= self.mma3[self.default] + self.margin

    @property
    def cross_modal_ok(self) -> bool:
        return self.f1[self.candidate] >= self.f1[BASELINE]

    @property
    def ship(self) -> bool:
        return self.features_ok and self.cross_modal_ok

    @property
    def homography_losses(self) -> list[str]:
        """Suites where the candidate's H acc@3 is below the default's."""
        return [s for s in SUITES if self.hacc3[self.candidate][s] < self.hacc3[self.default][s]]


def _matching_cell(matching: dict[str, Any], suite: str, model: str) -> dict[str, Any]:
    try:
        cell: dict[str, Any] = matching[suite][model]
    except KeyError:
        raise ValueError(f"the evaluation has no {suite!r} row for {model!r}; run irfix "
                         "evaluate on the held-out split with both models") from None
    return cell


def decide(evaluation: dict[str, Any], bench_rows: dict[str, list[dict[str, Any]]],
           candidate: str, default: str, margin: float = 0.01,
           bench_candidate: str | None = None) -> Verdict:
    """The rule applied to an ``irfix-lab evaluate --json`` document and test-split rows
    (``lab.training.report.load_rows``); ``bench_candidate`` is the candidate's name in the
    benchmark when it differs (e.g. ``llfe-fast-fr+desc-set3`` for the evaluation row
    ``llfe-fast-fr descriptors set3``). Raises ``ValueError`` naming what is missing."""
    matching = evaluation.get("matching")
    if not isinstance(matching, dict):
        raise ValueError("the evaluation JSON has no 'matching' table (irfix-lab evaluate --json)")
    models = (candidate, default)
    cells = {m: {s: _matching_cell(matching, s, m) for s in SUITES} for m in models}
    in_bench = {candidate: bench_candidate or candidate, default: default, BASELINE: BASELINE}
    for name in in_bench.values():
        if name not in bench_rows:
            raise ValueError(f"the benchmark has no rows for {name!r}; known: "
                             f"{sorted(bench_rows)}")
    return Verdict(
        mma3={m: sum(float(c["mma@3"]) for c in cells[m].values()) / len(SUITES)
              for m in models},
        f1={n: score(bench_rows[b]) for n, b in in_bench.items()},
        hacc3={m: {s: float(c["hacc@3"]) for s, c in cells[m].items()} for m in models},
        corner_px={m: {s: _finite(c.get("corner_median_px")) for s, c in cells[m].items()}
                   for m in models},
        margin=margin, candidate=candidate, default=default)


def _finite(value: object) -> float:
    """A JSON number, or inf for null (``irfix-lab evaluate --json`` writes non-finite as null)."""
    return float(value) if isinstance(value, (int, float)) else math.inf


def report(v: Verdict) -> str:
    """Markdown: the two criteria, the homography columns, the verdict."""
    lines = ["| model | held-out mean MMA@3 | test-split mean F1 | "
             + " | ".join(f"{s} H acc@3, corner median px" for s in SUITES) + " |",
             "|---|---|---|" + "---|" * len(SUITES)]
    for m in (v.candidate, v.default):
        cols = " | ".join(f"{v.hacc3[m][s]:.2f}, {v.corner_px[m][s]:.3f}" for s in SUITES)
        lines.append(f"| {m} | {v.mma3[m]:.4f} | {v.f1[m]:.3f} | {cols} |")
    lines.append(f"| {BASELINE} | — | {v.f1[BASELINE]:.3f} |" + " — |" * len(SUITES))
    need = v.mma3[v.default] + v.margin
    lines += ["",
              f"- held-out features: {v.mma3[v.candidate]:.4f} vs {need:.4f} needed "
              f"(default + {v.margin:g}): {'pass' if v.features_ok else 'fail'}",
              f"- cross-modal: mean F1 {v.f1[v.candidate]:.3f} vs {BASELINE} "
              f"{v.f1[BASELINE]:.3f}: {'pass' if v.cross_modal_ok else 'fail'}",
              "- H acc@3 below the default's (advisory): "
              + (", ".join(v.homography_losses) or "none"),
              f"- verdict: {'SHIP' if v.ship else 'do not ship'} {v.candidate}"]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lab.training.ship", description=__doc__.split(
        "\n")[0])
    p.add_argument("--evaluate", type=Path, required=True,
                   help="irfix-lab evaluate --json output (held-out split, both models)")
    p.add_argument("--bench", type=Path, nargs="+", required=True,
                   help="matching.json files of irfix-lab bench matching (test split) holding "
                        "both models and sift (the first file naming a method wins)")
    p.add_argument("--candidate", required=True, help="the candidate's method name in both")
    p.add_argument("--bench-candidate", default=None, metavar="NAME",
                   help="the candidate's name in the benchmark, when it differs from "
                        "--candidate (e.g. llfe-fast-fr+desc-set3)")
    p.add_argument("--default", default="llfe-fast-fr", help="the shipped model's name")
    p.add_argument("--margin", type=float, default=0.01,
                   help="how much the candidate's mean MMA@3 must exceed the default's")
    args = p.parse_args(argv)
    try:
        evaluation = json.loads(args.evaluate.read_text())
        rows = load_rows(args.bench)
        verdict = decide(evaluation, rows, args.candidate, args.default, args.margin,
                         args.bench_candidate)
    except (OSError, ValueError, KeyError, TypeError, json.JSONDecodeError) as exc:
        sys.stderr.write(f"lab.training.ship: error: {exc}\n")
        return 2
    sys.stdout.write(report(verdict) + "\n")
    return 0 if verdict.ship else 1


if __name__ == "__main__":
    raise SystemExit(main())
