"""``irfix-lab export``: training checkpoint → ONNX, checked against torch."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("export", help="export a checkpoint to ONNX (needs the 'train' extra)")
    p.add_argument("checkpoint", type=Path, help="checkpoint.pt written by 'irfix-lab train'")
    p.add_argument("--out", type=Path, required=True, help="output .onnx file")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    try:
        from lab.training.export import export_onnx, load_checkpoint
    except ImportError as exc:
        print(f"irfix-lab export: error: needs the 'train' extra: {exc}", file=sys.stderr)
        return 2
    if not args.checkpoint.is_file():
        print(f"irfix-lab export: error: no such checkpoint: {args.checkpoint}", file=sys.stderr)
        return 2
    try:
        net = load_checkpoint(args.checkpoint)
    except Exception as exc:  # torch raises many types for a bad file
        print(f"irfix-lab export: error: cannot read checkpoint {args.checkpoint}: {exc}",
              file=sys.stderr)
        return 2
    report = export_onnx(net, args.out)
    print(json.dumps({"path": str(report.path), "sha256": report.sha256,
                      "max_abs_diff_descriptors": report.max_abs_diff_descriptors,
                      "max_abs_diff_heatmap": report.max_abs_diff_heatmap}))
    return 0
