"""``irfix-lab evaluate``: feature evidence for the model card (needs the 'train' extra).

Trained model vs the same network at random initialisation vs OpenCV SIFT on held-out real
aerial crops with known random homographies, plus 640×512 extraction time (torch vs
onnxruntime). Prints markdown tables; ``--json`` writes the numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from models.registry import MODELS

if TYPE_CHECKING:
    from lab.training.evaluate import Method, SearchRow


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("evaluate", help="MMA / homography accuracy: trained vs random vs SIFT")
    p.add_argument("--data", type=Path, default=Path("../shared/data"),
                   help="shared data root (holds train/ and geotiff/)")
    p.add_argument("--models", nargs="+", default=sorted(MODELS),
                   help="registered model names or .onnx paths (missing weights are skipped)")
    p.add_argument("--pairs", type=int, default=20,
                   help="held-out images per suite (NAIP: up to 31 tiles; GeoTIFF: split "
                        "over the 4 rasters), one pair each per draw")
    p.add_argument("--draws", type=int, default=1,
                   help="random crops and homographies per image (default 1); more draws "
                        "score more pairs of the same held-out ground")
    p.add_argument("--first-draw", type=int, default=0,
                   help="the number of the first draw (default 0, the pairs of every earlier "
                        "run; 1 skips them)")
    p.add_argument("--suites", nargs="+", default=None, metavar="SUITE",
                   help="score only these suites (lab.training.evaluate.SUITES: an unknown name "
                        "is an error that lists them; default: all)")
    p.add_argument("--compare-to", default="sift", metavar="ROW",
                   help="the row every other row is compared with on the same pairs: MMA@3 "
                        "difference with a 95%% bootstrap interval, and the homographies "
                        "(within 3 px) only one of the two gets, with a sign test "
                        "(default: sift)")
    p.add_argument("--max-keypoints", type=int, default=1024)
    p.add_argument("--rotation-search", action="store_true",
                   help="also score each trained model under the 8 rotation hypotheses 45° apart "
                        "(models.rotation), the way the service matches a frame of unknown "
                        "heading")
    p.add_argument("--scale-search", action="store_true",
                   help="also score each trained model under scales 1, 1/√2, √2 × the 8 "
                        "rotations (models.rotation), the way the service matches a frame of "
                        "unknown heading and altitude")
    p.add_argument("--refine", action="store_true",
                   help="also score each row's winner after the warp-and-rematch refinement "
                        "(models.refine), for the trained models and SIFT alike")
    p.add_argument("--split", choices=("holdout", "validation"), default="holdout",
                   help="holdout: the held-out cities, SRIF pairs and GeoTIFFs (default); "
                        "validation: pairs from the training NAIP cities, for choosing "
                        "settings without looking at the held-out pairs")
    p.add_argument("--rotation-sweep", type=int, default=0, metavar="TILES",
                   help="also measure MMA / H accuracy against pure in-plane rotation "
                        "0–180° on this many held-out tiles")
    p.add_argument("--stretch-split", type=float, default=None, metavar="S",
                   help="also score the RGB↔RGB pairs in two groups: those whose homography "
                        "stretches the image centre by at most S in every direction, and the "
                        "rest (e.g. 1.5)")
    p.add_argument("--stretch-breakdown", action="store_true",
                   help="also count, per local-stretch bin of the RGB↔RGB pairs, the share of "
                        "keypoints that are repeatable (detected within 2 px in the other "
                        "view) and correctly matched (within 3 px): the detector's and the "
                        "descriptor's part of what tilt costs each method; for the repeatable "
                        "ones, how often the descriptor's nearest neighbour is right and how "
                        "similar it stays to its true partner")
    p.add_argument("--no-timing", action="store_true",
                   help="skip the 640×512 extraction-time table (every model on onnxruntime "
                        "and every architecture on torch: about half a minute)")
    p.add_argument("--json", type=Path, default=None, help="write results here")
    p.set_defaults(handler=run)


def _methods(args: argparse.Namespace, tmp: Path,
             ) -> tuple[dict[str, Method], dict[str, SearchRow]]:
    """The plain methods, and (with ``--rotation-search`` / ``--scale-search``) each trained
    model's hypothesis-search rows, sharing one loaded session per model."""
    import torch

    from lab.training.evaluate import (
        SearchRow,
        onnx_extractor,
        onnx_masked_extractor,
        sift_extractor,
        sift_masked_extractor,
        unmasked,
    )
    from lab.training.export import export_onnx
    from lab.training.network import CONFIGS, build
    from models.rotation import SCALES_SQRT2

    methods: dict[str, Method] = {}
    rotation: dict[str, SearchRow] = {}
    for name in args.models:
        spec = MODELS.get(name)
        path = spec.path if spec else Path(name)
        if not path.is_file():
            print(f"irfix-lab evaluate: skipping {name}: no weights at {path}", file=sys.stderr)
            continue
        masked = onnx_masked_extractor(path, args.max_keypoints)
        methods[name] = unmasked(masked)
        rows = {"": SearchRow(name, masked, (0.0,))}
        if args.rotation_search:
            rows[" + rotation search"] = SearchRow(name, masked)
        if args.scale_search:
            rows[" + rotation/scale search"] = SearchRow(name, masked, scales=SCALES_SQRT2)
        rotation.update(_with_refinement(name, rows, args.refine))
    for net_name in sorted(CONFIGS):  # every architecture, for accuracy and timing
        torch.manual_seed(0)
        rand = export_onnx(build(net_name).eval(), tmp / f"{net_name}-random.onnx",
                           check_shapes=((64, 64),))
        methods[f"{net_name} (random init)"] = onnx_extractor(rand.path, args.max_keypoints)
    methods["sift"] = sift_extractor(args.max_keypoints)
    if args.refine:
        rotation["sift + refinement"] = SearchRow(
            "sift", sift_masked_extractor(args.max_keypoints), (0.0,), refine=True)
    return methods, rotation


def _with_refinement(name: str, rows: dict[str, SearchRow], refine: bool,
                     ) -> dict[str, SearchRow]:
    """The search rows of model ``name`` (keyed by suffix; "" is the plain model, scored by
    ``evaluate`` itself) and, with ``refine``, each of them refined."""
    out = {f"{name}{suffix}": row for suffix, row in rows.items() if suffix}
    if refine:
        out.update({f"{name}{suffix} + refinement": dataclasses.replace(row, refine=True)
                    for suffix, row in rows.items()})
    return out


def _json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float (a median corner error of failed pairs) as None,
    so that ``--json`` writes strict JSON."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def run(args: argparse.Namespace) -> int:
    try:
        from lab.training.evaluate import (
            SUITES,
            TwoSided,
            compare,
            compare_markdown,
            markdown,
            rotation_sweep,
            score_all,
            stretch_breakdown,
            stretch_markdown,
            summarise_all,
            sweep_markdown,
            time_extraction,
            torch_extractor,
        )
        from lab.training.network import CONFIGS
    except ImportError as exc:
        print(f"irfix-lab evaluate: error: needs the 'train' extra: {exc}", file=sys.stderr)
        return 2
    if args.stretch_split is not None and not args.stretch_split >= 1.0:
        print(f"irfix-lab evaluate: error: --stretch-split must be >= 1, got {args.stretch_split}",
              file=sys.stderr)
        return 2
    if args.draws < 1 or args.first_draw < 0 or args.pairs < 1:
        print(f"irfix-lab evaluate: error: --pairs and --draws must be >= 1 and --first-draw >= 0, "
              f"got {args.pairs}, {args.draws}, {args.first_draw}", file=sys.stderr)
        return 2
    unknown = sorted(set(args.suites or ()) - set(SUITES))
    if unknown:
        print(f"irfix-lab evaluate: error: unknown --suites {unknown}; the suites are "
              f"{list(SUITES)}", file=sys.stderr)
        return 2
    if not (args.data / "train").is_dir():
        print(f"irfix-lab evaluate: error: {args.data / 'train'} not found", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        methods, rotation = _methods(args, Path(tmp))
        if args.compare_to not in methods and args.compare_to not in rotation:
            print(f"irfix-lab evaluate: error: --compare-to {args.compare_to!r} is not a row; the "
                  f"rows are {sorted([*methods, *rotation])}", file=sys.stderr)
            return 2
        scored = score_all(args.data, methods, args.pairs, rotation_methods=rotation,
                           stretch_threshold=args.stretch_split, split=args.split,
                           draws=args.draws, first_draw=args.first_draw, suites=args.suites)
        results = summarise_all(scored)
        versus = compare(scored, args.compare_to)
        # one extractor for both images: the rows the breakdown, sweep and timing apply to
        single = {m: fn for m, fn in methods.items() if not isinstance(fn, TwoSided)}
        trained = {m: fn for m, fn in single.items() if "random" not in m}
        stretch = (stretch_breakdown(args.data, trained, args.pairs, split=args.split)
                   if args.stretch_breakdown else {})
        sweep = (rotation_sweep(args.data, trained, args.rotation_sweep)
                 if args.rotation_sweep > 0 else {})
        timing: dict[str, float] = {}
        if not args.no_timing:
            timing_methods = {f"{m} onnxruntime": fn for m, fn in single.items()
                              if m != "sift"}
            for net_name in CONFIGS:
                timing_methods[f"{net_name} torch"] = torch_extractor(None, net_name,
                                                                      args.max_keypoints)
            timing_methods["sift"] = single["sift"]
            timing = time_extraction(timing_methods)
    print(markdown(results))
    print()
    if versus:
        print(compare_markdown(versus, args.compare_to))
        print()
    if timing:
        print("| 640×512 extraction | ms (median of 5) | × SIFT |")
        print("|---|---|---|")
        for name, ms in timing.items():
            print(f"| {name} | {ms:.0f} | {ms / timing['sift']:.1f} |")
    if stretch:
        print()
        print(stretch_markdown(stretch))
    if sweep:
        print()
        print(sweep_markdown(sweep, "mma@3"))
        print()
        print(sweep_markdown(sweep, "hacc@5"))
    print(f"\nmachine: {platform.machine()}, {platform.processor() or 'cpu'}, "
          f"python {platform.python_version()}")
    if args.json:
        args.json.write_text(json.dumps(_json_safe({"matching": results, "timing_ms": timing,
                                         "rotation_sweep": sweep,
                                         "compare": {"baseline": args.compare_to,
                                                     "rows": versus},
                                         "stretch_breakdown": stretch}), indent=2,
                                        allow_nan=False))
    return 0
