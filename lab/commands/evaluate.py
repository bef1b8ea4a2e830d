"""``irfix evaluate``: feature evidence for the model card (needs the 'train' extra).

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

from models.multiscale import DESCRIPTOR_SCALE_PRESETS, SINGLE_SCALE, scales_label
from models.registry import MODELS
from models.tta import TTA_CHOICES
from service.commands import descriptor_scales_arg, scales_arg

if TYPE_CHECKING:
    from lab.training.evaluate import MaskedExtractor, Method, SearchRow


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
    p.add_argument("--subpixel", action="store_true",
                   help="with --refine, also score each trained model's refinement rows with "
                        "the subpixel step (models.subpixel: matched points moved to their "
                        "dense descriptor correlation peak)")
    p.add_argument("--subpixel-sweep", action="store_true",
                   help="with --refine, also score the plain refinement row under a grid of "
                        "subpixel settings (radius, temperature), for choosing them on "
                        "--split validation")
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
    p.add_argument("--extract-scales", nargs="+", type=scales_arg, default=[],
                   metavar="SCALES",
                   help="also score each trained model with multi-scale extraction "
                        "(models.multiscale): a preset (single, multi, fine) or comma-separated "
                        "factors such as 1.41,1,0.71; one row per value")
    p.add_argument("--reference-scales", nargs="+", type=scales_arg, default=[],
                   metavar="SCALES",
                   help="also score each trained model with the second image of every pair "
                        "(the reference, which the service indexes offline) extracted at these "
                        "scales with twice the keypoints, and the first (the frame) at one "
                        "scale; one row per value, e.g. 1.41,1,0.71")
    p.add_argument("--descriptor-scales", nargs="+", type=descriptor_scales_arg, default=[],
                   metavar="SCALES",
                   help="also score each trained model with scale-set descriptors (every "
                        "keypoint described on resized copies, matched by its best pair at "
                        "neighbouring scales; models.multiscale): a preset (set3 = "
                        "0.71,1,1.41) or factors including 1; three rows per value: both "
                        "images so described, the first (the frame) only, the second (the "
                        "reference) only; with --refine also the first and the third refined"),
    p.add_argument("--heatmap-tta", nargs="+", type=int, choices=TTA_CHOICES[1:], default=[],
                   metavar="N",
                   help="also score each trained model with its heatmap averaged over N "
                        "flipped/transposed copies (models.tta), at single scale and at every "
                        "--extract-scales value; one row per combination")
    p.add_argument("--duplicate-radius", type=float, default=0.0, metavar="PX",
                   help="every row's matcher treats keypoints closer than PX as one place in "
                        "its ratio test and mutual check (models.match; default 0: off)")
    p.add_argument("--json", type=Path, default=None, help="write results here")
    p.set_defaults(handler=run)


def _methods(args: argparse.Namespace, tmp: Path,
             ) -> tuple[dict[str, Method], dict[str, SearchRow]]:
    """The plain methods, and (with ``--rotation-search`` / ``--scale-search``) each trained
    model's hypothesis-search rows, sharing one loaded session per model."""
    import torch

    from lab.training.evaluate import (
        SearchRow,
        TwoSided,
        onnx_extractor,
        onnx_masked_extractors,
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
            print(f"irfix evaluate: skipping {name}: no weights at {path}", file=sys.stderr)
            continue
        masked, dense = onnx_masked_extractors(path, args.max_keypoints)
        plain = methods[name] = unmasked(masked)
        for scales in args.extract_scales:
            row_name = f"{name} scales {scales_label(scales)}"
            multi = onnx_masked_extractors(path, args.max_keypoints, scales)[0]
            methods[row_name] = unmasked(multi)
            if args.refine:  # multi-scale features keep no dense map: no subpixel row
                rotation[f"{row_name} + refinement"] = SearchRow(row_name, multi, (0.0,),
                                                                 refine=True)
        for scales in args.reference_scales:
            second = onnx_masked_extractors(path, 2 * args.max_keypoints, scales)[0]
            methods[f"{name} reference {scales_label(scales)}"] = TwoSided(plain,
                                                                           unmasked(second))
        for described in args.descriptor_scales:
            row_name = f"{name} descriptors {scales_label(described, DESCRIPTOR_SCALE_PRESETS)}"
            sets_masked = onnx_masked_extractors(path, args.max_keypoints,
                                                 descriptor_scales=described)[0]
            sets = unmasked(sets_masked)
            methods[row_name] = sets
            methods[f"{row_name}, frame only"] = TwoSided(sets, plain)
            methods[f"{row_name}, reference only"] = TwoSided(plain, sets)
            if args.refine:  # the service's pipeline on either side's choice of descriptors
                rotation[f"{row_name} + refinement"] = SearchRow(row_name, sets_masked, (0.0,),
                                                                 refine=True)
                rotation[f"{row_name}, reference only + refinement"] = SearchRow(
                    f"{row_name}, reference only", masked, (0.0,), refine=True)
        for scales in [SINGLE_SCALE, *args.extract_scales]:
            for tta in args.heatmap_tta:
                label = "" if scales == SINGLE_SCALE else f" scales {scales_label(scales)}"
                methods[f"{name}{label} tta {tta}"] = unmasked(
                    onnx_masked_extractors(path, args.max_keypoints, scales, tta)[0])
        rows = {"": SearchRow(name, masked, (0.0,))}
        if args.rotation_search:
            rows[" + rotation search"] = SearchRow(name, masked)
        if args.scale_search:
            rows[" + rotation/scale search"] = SearchRow(name, masked, scales=SCALES_SQRT2)
        rotation.update(_with_refinement(name, rows, args.refine))
        if args.refine and args.subpixel:
            rotation.update({f"{name}{suffix} + refinement + subpixel": dataclasses.replace(
                row, refine=True, refine_extract=dense) for suffix, row in rows.items()})
        if args.refine and args.subpixel_sweep:
            rotation.update(_subpixel_grid(name, rows[""], dense))
    for net_name in sorted(CONFIGS):  # every architecture, for accuracy and timing
        torch.manual_seed(0)
        rand = export_onnx(build(net_name).eval(), tmp / f"{net_name}-random.onnx",
                           check_shapes=((64, 64),))
        methods[f"{net_name} (random init)"] = onnx_extractor(rand.path, args.max_keypoints)
    sift = methods["sift"] = sift_extractor(args.max_keypoints)
    if args.reference_scales:  # the same keypoint budgets for SIFT (its own scale space)
        methods["sift reference 2× keypoints"] = TwoSided(
            sift, sift_extractor(2 * args.max_keypoints))
    if args.refine:
        rotation["sift + refinement"] = SearchRow(
            "sift", sift_masked_extractor(args.max_keypoints), (0.0,), refine=True)
    return methods, rotation


def _subpixel_grid(name: str, row: SearchRow, dense: MaskedExtractor) -> dict[str, SearchRow]:
    """Refinement rows of ``row`` under a grid of subpixel settings (``--subpixel-sweep``)."""
    from models.refine import RefineConfig
    from models.subpixel import SubpixelConfig

    out = {}
    for radius in (1.5, 2.0, 3.0):
        for temperature in (0.01, 0.02, 0.05):
            cfg = RefineConfig(subpixel=SubpixelConfig(radius_px=radius,
                                                       temperature=temperature))
            out[f"{name} + refinement + subpixel r{radius:g} t{temperature:g}"] = \
                dataclasses.replace(row, refine=True, refine_extract=dense, refine_config=cfg)
    return out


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
        print(f"irfix evaluate: error: needs the 'train' extra: {exc}", file=sys.stderr)
        return 2
    if args.stretch_split is not None and not args.stretch_split >= 1.0:
        print(f"irfix evaluate: error: --stretch-split must be >= 1, got {args.stretch_split}",
              file=sys.stderr)
        return 2
    if args.draws < 1 or args.first_draw < 0 or args.pairs < 1:
        print(f"irfix evaluate: error: --pairs and --draws must be >= 1 and --first-draw >= 0, "
              f"got {args.pairs}, {args.draws}, {args.first_draw}", file=sys.stderr)
        return 2
    unknown = sorted(set(args.suites or ()) - set(SUITES))
    if unknown:
        print(f"irfix evaluate: error: unknown --suites {unknown}; the suites are "
              f"{list(SUITES)}", file=sys.stderr)
        return 2
    if not (args.data / "train").is_dir():
        print(f"irfix evaluate: error: {args.data / 'train'} not found", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        methods, rotation = _methods(args, Path(tmp))
        if args.compare_to not in methods and args.compare_to not in rotation:
            print(f"irfix evaluate: error: --compare-to {args.compare_to!r} is not a row; the "
                  f"rows are {sorted([*methods, *rotation])}", file=sys.stderr)
            return 2
        from models.match import MatchConfig

        scored = score_all(args.data, methods, args.pairs, rotation_methods=rotation,
                           stretch_threshold=args.stretch_split, split=args.split,
                           match_config=MatchConfig(duplicate_radius_px=args.duplicate_radius),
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
        timing_methods = {f"{m} onnxruntime": fn for m, fn in single.items() if m != "sift"}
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
