"""``irfix match REFERENCE FRAME --json``: homography FRAME px → REFERENCE px."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from models.errors import ModelError
from models.homography import HomographyConfig
from models.registry import DEFAULT_MODEL
from models.types import Features
from service.imageio import ImageReadError, read_image


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("match", help="match a frame against a reference image")
    p.add_argument("reference", type=Path, help="reference image (e.g. satellite RGB)")
    p.add_argument("frame", type=Path, help="frame image (e.g. IR, 8/16-bit)")
    p.add_argument("--json", action="store_true", help="print one JSON object (default)")
    p.add_argument("--max-keypoints", type=int, default=4096)
    p.add_argument("--threshold-px", type=float, default=3.0, help="RANSAC threshold")
    p.add_argument("--refit-px", type=float, default=1.5,
                   help="least-squares refit of the RANSAC homography on the matches within "
                        "this many px (models.homography; 0: off)")
    p.add_argument("--min-inliers", type=int, default=15)
    p.add_argument("--model", default=DEFAULT_MODEL, help="model name or .onnx path")
    p.add_argument("--rotation-step", type=int, default=0, metavar="DEG",
                   help="frame heading unknown: also try the frame turned by multiples of DEG "
                        "(e.g. 45; must divide 360) and keep the hypothesis with the most "
                        "inliers; the homography still maps the frame as given")
    p.add_argument("--max-scale", type=float, default=1.0, metavar="F",
                   help="frame scale unknown: also try the frame resized by powers of √2 "
                        "within [1/F, F] (e.g. 2), with every rotation")
    p.add_argument("--frame-gsd-ratio", type=float, metavar="R",
                   help="one frame pixel covers R reference pixels (from altitude and field "
                        "of view): enables the dense stage (models.dense) when keypoints do not "
                        "verify, with the whole reference as the search window")
    p.add_argument("--heading-deg", type=float, default=0.0, metavar="H",
                   help="with --frame-gsd-ratio: the frame's top edge faces H degrees "
                        "clockwise from the reference's up (known to about ±10°)")
    p.add_argument("--dense", choices=("fallback", "only"), default="fallback",
                   help="with --frame-gsd-ratio: run the dense stage when keypoints do not "
                        "verify (fallback) or instead of them (only)")
    p.add_argument("--no-refine", dest="refine", action="store_false",
                   help="skip the second matching pass on the frame warped onto the reference "
                        "(models.refine; on by default, as in the service)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from models.refine import RefineConfig
    from models.register import RegisterConfig, register_frame
    from models.rotation import rotation_hypotheses, scale_hypotheses
    from models.runtime import load_model

    try:
        rotations = rotation_hypotheses(args.rotation_step) if args.rotation_step else (0.0,)
    except ValueError as exc:
        print(f"irfix match: error: --rotation-step: {exc}", file=sys.stderr)
        return 2
    if not 1.0 <= args.max_scale <= 16.0:
        print(f"irfix match: error: --max-scale must be in [1, 16], got {args.max_scale}",
              file=sys.stderr)
        return 2
    for flag, value, ok in (("--threshold-px", args.threshold_px, args.threshold_px > 0),
                            ("--refit-px", args.refit_px, args.refit_px >= 0),
                            ("--min-inliers", args.min_inliers, args.min_inliers >= 4)):
        if not ok:
            print(f"irfix match: error: {flag} out of range: {value}", file=sys.stderr)
            return 2
    if args.frame_gsd_ratio is not None and not 0.05 <= args.frame_gsd_ratio <= 20:
        print(f"irfix match: error: --frame-gsd-ratio must be in [0.05, 20], got "
              f"{args.frame_gsd_ratio}", file=sys.stderr)
        return 2
    scales = scale_hypotheses(args.max_scale)
    try:
        reference = read_image(args.reference)
        frame = read_image(args.frame)
        model = load_model(args.model)
    except (ImageReadError, ModelError, ValueError) as exc:
        print(f"irfix match: error: {exc}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    if args.frame_gsd_ratio is not None and args.dense == "only":
        return _print_dense(frame, reference, args, t0)
    f_ref = model.extract(reference, max_keypoints=args.max_keypoints)
    config = RegisterConfig(
        homography=HomographyConfig(threshold_px=args.threshold_px, refit_px=args.refit_px,
                                    min_inliers=args.min_inliers),
        refine=RefineConfig() if args.refine else None, rotations_deg=rotations, scales=scales)

    def extract(img: NDArray[np.generic], valid: NDArray[np.bool_] | None) -> Features:
        return model.extract(img, valid=valid, max_keypoints=args.max_keypoints)

    reg = register_frame(extract, frame, f_ref, config)
    result = reg.homography
    if not result.ok and args.frame_gsd_ratio is not None:
        return _print_dense(frame, reference, args, t0, sparse_reason=result.reason)
    refined = reg.refined is not None and reg.refined.accepted
    n_matches = reg.matches if refined else reg.first_matches
    elapsed = (time.perf_counter() - t0) * 1000
    out: dict[str, object] = {
        "homography": None if result.matrix is None else result.matrix.tolist(),
        "inliers": result.n_inliers,
        "matches": n_matches,
        "time_ms": round(elapsed, 1),
    }
    if result.ok:
        out["refined"] = refined
    if args.rotation_step:
        out["rotation_deg"] = reg.rotation_deg
    if len(scales) > 1:
        out["scale"] = reg.scale
    if result.reason:
        out["reason"] = result.reason
    print(json.dumps(out))
    return 0


def _print_dense(frame: NDArray[np.generic], reference: NDArray[np.generic],
                 args: argparse.Namespace, t0: float, sparse_reason: str = "") -> int:
    """The dense stage over the whole reference; prints the same JSON keys as the sparse path
    plus ``method`` and ``dense`` (peak statistics)."""
    from models.dense import register_dense
    from models.errors import ImageInputError
    from models.rotation import resize_image, rotate_image

    scaled, m_scale = resize_image(frame, args.frame_gsd_ratio, min_side_px=16)
    turned = rotate_image(scaled, args.heading_deg)
    out: dict[str, object] = {"method": "dense", "homography": None}
    try:
        res = register_dense(turned.image, reference, frame_valid=turned.valid)
    except ImageInputError as exc:
        res, out["reason"] = None, str(exc)
    if res is not None:
        h = res.matrix @ turned.from_original @ m_scale
        out["homography"] = (h / h[2, 2]).tolist()
        out["dense"] = {"peak": round(res.peak, 4), "second": round(res.second, 4),
                        "psr": round(res.psr, 2), "subwindows_agree": res.subwindows_agree,
                        "subwindows": res.subwindows, "rotation_error_deg": res.rotation_deg,
                        "scale_error": round(res.scale, 4)}
        out["reason"] = "dense registration, not verified by keypoints"
    elif "reason" not in out:
        out["reason"] = "the frame has no structure to correlate or does not fit"
    if sparse_reason:
        out["sparse_reason"] = sparse_reason
    out["time_ms"] = round((time.perf_counter() - t0) * 1000, 1)
    print(json.dumps(out))
    return 0
