"""Benchmark output: markdown tables, JSON and matplotlib PNG plots (the only file writers)."""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lab.bench.localization import LocRecord, LocRow
from lab.bench.matching import MatchingRow, MatchRecord
from lab.bench.methods import Skipped
from lab.bench.metrics import cumulative_curve

log = logging.getLogger(__name__)

DATASET_LABELS = {
    "srif_optical_infrared": "SRIF opt–IR",
    "nirvis_rs": "NIR-VIS-RS",
    "stgl_boson": "STGL thermal–sat",
    "landsat8_tir": "Landsat-8 TIR",
    "landsat5_tm": "Landsat-5 TM",
    "custom": "custom",
}


def _f(x: float, digits: int = 2) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _k(budget: int) -> str:
    return f"{budget / 1024:g}K" if budget % 1024 == 0 else str(budget)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _triple(rows: dict[float, MatchingRow], vps: Sequence[float], attr: str) -> str:
    return "/".join(_f(getattr(rows[v], attr)) if v in rows else "—" for v in vps)


def matching_markdown(rows: Sequence[MatchingRow], title: str, skipped: Sequence[Skipped] = (),
                      missing: Sequence[str] = (), setup: str = "") -> str:
    """Tables 3–4 style: one table per keypoint budget, then F1 per dataset."""
    vps = sorted({r.viewpoint for r in rows})
    vp_label = "/".join(f"{v:g}°" for v in vps)
    methods = list(dict.fromkeys(r.method for r in rows))
    budgets = sorted({r.budget for r in rows}, reverse=True)
    datasets = [d for d in DATASET_LABELS if any(r.dataset == d for r in rows)]
    out = [f"### {title}", ""] + ([setup, ""] if setup else [])
    for budget in budgets:
        table = []
        for m in methods:
            sel = {r.viewpoint: r for r in rows
                   if r.method == m and r.budget == budget and r.dataset == "all"}
            if not sel:
                continue
            tp_all = [r for r in sel.values()]
            ce = [r.centre_error.median for r in tp_all]
            co = [r.corner_error.median for r in tp_all]
            counts = sel[vps[0]].counts
            table.append([m, _triple(sel, vps, "precision"), _triple(sel, vps, "recall"),
                          _triple(sel, vps, "f1"),
                          "/".join(_f(x, 1) for x in ce), "/".join(_f(x, 1) for x in co),
                          f"{sel[vps[0]].mean_frame_keypoints:.0f}",
                          f"{counts.tp + counts.fn}+{counts.tn + counts.fp}"])
        out += [f"**{_k(budget)} keypoints** — viewpoint change {vp_label}; centre/corner "
                "error = median over TPs, px in the reference", "",
                _table(["method", f"precision {vp_label}", f"recall {vp_label}",
                        f"F1 {vp_label}", "centre err px", "corner err px", "frame kp",
                        "pairs +/− per angle"], table), ""]
    for budget in budgets:
        table = []
        for m in methods:
            cells = [m]
            for d in datasets:
                sel = {r.viewpoint: r for r in rows
                       if r.method == m and r.budget == budget and r.dataset == d}
                cells.append(_triple(sel, vps, "f1") if sel else "—")
            table.append(cells)
        out += [f"**F1 per dataset, {_k(budget)} keypoints** ({vp_label})", "",
                _table(["method", *[DATASET_LABELS[d] for d in datasets]], table), ""]
    out += _notes(skipped, missing)
    return "\n".join(out)


def localization_markdown(rows: Sequence[LocRow], title: str, skipped: Sequence[Skipped] = (),
                          missing: Sequence[str] = (), setup: str = "") -> str:
    table = [[r.flight, r.method, _k(r.budget), str(r.frames), _f(r.success_rate),
              _f(r.rmse_px.median), _f(r.rmse_px.mean), _f(r.le_m.median, 1),
              _f(r.position_error_m.median, 1), _f(r.latency_ms.median, 0)]
             for r in sorted(rows, key=lambda r: (r.flight, -r.budget))]
    out = [f"### {title}", "", *([setup, ""] if setup else []),
           _table(["flight", "method", "kp", "frames", "success", "RMSE px (median)",
                   "RMSE px (mean)", "LE m (median)", "centre err m (median)",
                   "latency ms (median)"], table), ""]
    out += _notes(skipped, missing)
    return "\n".join(out)


def _notes(skipped: Sequence[Skipped], missing: Sequence[str]) -> list[str]:
    out = []
    if skipped:
        out += ["Methods skipped: " + "; ".join(f"`{s.name}` ({s.reason})" for s in skipped),
                ""]
    if missing:
        out += ["Datasets missing: " + "; ".join(missing), ""]
    return out


def _jsonable(obj: Any) -> Any:
    if is_dataclass(obj) and not isinstance(obj, type):
        d = asdict(obj)
        for name in ("precision", "recall", "f1"):
            if hasattr(obj, name):
                d[name] = getattr(obj, name)
        return _jsonable(d)
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_jsonable(payload), indent=1, sort_keys=False) + "\n")


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("matplotlib not installed (pip install .[bench]): no plots written")
        return None
    return plt


def plot_matching(rows: Sequence[MatchingRow], records: Sequence[MatchRecord],
                  out_dir: Path) -> list[Path]:
    """f1_vs_viewpoint.png and corner_error_cdf.png; [] without matplotlib."""
    plt = _pyplot()
    if plt is None:
        return []
    out_dir.mkdir(parents=True, exist_ok=True)
    budgets = sorted({r.budget for r in rows}, reverse=True)
    methods = list(dict.fromkeys(r.method for r in rows))
    fig, axes = plt.subplots(1, len(budgets), figsize=(5.5 * len(budgets), 4), squeeze=False)
    for ax, budget in zip(axes[0], budgets, strict=True):
        for m in methods:
            sel = sorted((r for r in rows if r.method == m and r.budget == budget
                          and r.dataset == "all"), key=lambda r: r.viewpoint)
            ax.plot([r.viewpoint for r in sel], [r.f1 for r in sel], marker="o", label=m)
        ax.set(title=f"{_k(budget)} keypoints", xlabel="viewpoint change (deg)", ylabel="F1",
               ylim=(-0.02, 1.02))
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    f1_path = out_dir / "f1_vs_viewpoint.png"
    fig.savefig(f1_path, dpi=110)
    plt.close(fig)

    thresholds = np.linspace(0, 50, 101)
    fig, axes = plt.subplots(1, len(budgets), figsize=(5.5 * len(budgets), 4), squeeze=False)
    for ax, budget in zip(axes[0], budgets, strict=True):
        for m in methods:
            pos = [r for r in records if r.method == m and r.budget == budget
                   and r.kind == "positive"]
            errs = [r.corner_error_px if r.outcome == "TP" else math.inf for r in pos]
            ax.plot(thresholds, cumulative_curve(errs, thresholds), label=m)
        ax.set(title=f"{_k(budget)} keypoints, all viewpoints",
               xlabel="mean corner error (px)", ylabel="fraction of positive pairs (TP)",
               ylim=(-0.02, 1.02))
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    cdf_path = out_dir / "corner_error_cdf.png"
    fig.savefig(cdf_path, dpi=110)
    plt.close(fig)
    return [f1_path, cdf_path]


def plot_localization(records: Sequence[LocRecord], out_dir: Path) -> list[Path]:
    plt = _pyplot()
    if plt is None:
        return []
    out_dir.mkdir(parents=True, exist_ok=True)
    flights = list(dict.fromkeys(r.flight for r in records))
    fig, axes = plt.subplots(1, len(flights), figsize=(5.5 * len(flights), 4), squeeze=False)
    for ax, flight in zip(axes[0], flights, strict=True):
        rs = [r for r in records if r.flight == flight]
        top = max([r.le_m for r in rs if r.success] + [1.0])
        thresholds = np.linspace(0, min(top * 1.2, 2000), 101)
        for key in dict.fromkeys((r.method, r.budget) for r in rs):
            errs = [r.le_m if r.success else math.inf for r in rs
                    if (r.method, r.budget) == key]
            ax.plot(thresholds, cumulative_curve(errs, thresholds),
                    label=f"{key[0]}@{_k(key[1])}")
        ax.set(title=f"flight {flight}", xlabel="localization error (m)",
               ylabel="fraction of frames", ylim=(-0.02, 1.02))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = out_dir / "localization_error_cdf.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]
