"""``irfix extract IMAGE --out F.npz``: LLFE keypoints and descriptors of one image."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from models.errors import ModelError
from models.registry import DEFAULT_MODEL
from service.imageio import ImageReadError, read_image


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("extract", help="extract LLFE features of an image to .npz")
    p.add_argument("image", type=Path)
    p.add_argument("--out", type=Path, required=True,
                   help="output .npz (x, y, scores, descriptors, image_size, model, model_sha256)")
    p.add_argument("--max-keypoints", type=int, default=2048)
    p.add_argument("--model", default=DEFAULT_MODEL, help="model name or .onnx path")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from models.runtime import load_model

    if args.max_keypoints <= 0:
        print("irfix extract: error: --max-keypoints must be positive", file=sys.stderr)
        return 2
    try:
        image = read_image(args.image)
        model = load_model(args.model)
        t0 = time.perf_counter()
        feats = model.extract(image, max_keypoints=args.max_keypoints)
        elapsed = (time.perf_counter() - t0) * 1000
    except (ImageReadError, ModelError, ValueError) as exc:
        print(f"irfix extract: error: {exc}", file=sys.stderr)
        return 2
    tmp = args.out.with_name(args.out.name + ".tmp.npz")
    try:
        np.savez_compressed(tmp, x=feats.xy[:, 0], y=feats.xy[:, 1], scores=feats.scores,
                            descriptors=feats.descriptors,
                            image_size=np.array(feats.image_size), model=model.name,
                            model_sha256=model.sha256)
        tmp.replace(args.out)
    except OSError as exc:
        print(f"irfix extract: error: cannot write {args.out}: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"keypoints": len(feats), "out": str(args.out), "time_ms": round(elapsed, 1)}))
    return 0
