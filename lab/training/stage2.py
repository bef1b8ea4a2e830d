"""Stage-2 training (Algorithm 2): iterative cross-modal fine-tuning on pseudo-labels.

Each iteration k = 1..K:
  1. the model of iteration k-1 (iteration 0 = the stage-1 model) is exported to ONNX and
     matches every RGB–IR training pair of the split (``lab/training/split.json``);
  2. the matches are verified geometrically with pycolmap, as the paper did with COLMAP:
     LO-RANSAC homography, an epipolar check (LO-RANSAC fundamental matrix: most homography
     inliers must also satisfy it), and sanity bounds on the homography;
  3. each verified homography becomes dense pseudo ground truth (every reference pixel →
     frame pixel) and the pair joins the stage-1 sources in the training mix;
  4. the model is fine-tuned with the same losses (eq. 3–9) and exported.
The ground truth the pairs come with is never used for training; it only measures how good
the pseudo-labels are (their precision, reported per iteration).
Resume: finished iterations (``iterK/done.json``) are skipped; an unfinished one resumes from
its ``checkpoint.pt``; its pseudo-labels (``labels.json``) are reused.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from lab.training.data import (
    STAGE2_WEIGHTS,
    PairConfig,
    PairSampler,
    PseudoPair,
    TrainingImages,
)
from lab.training.pack import load_sources
from models.match import MatchConfig, match_features
from models.preprocess import normalize

log = logging.getLogger(__name__)
SPLIT_FILE = Path(__file__).with_name("split.json")
Matrix = NDArray[np.float64]
_SHIFT = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])


@dataclass(frozen=True)
class VerifyConfig:
    """Geometric verification of one pair's matches (pycolmap LO-RANSAC)."""

    max_error_px: float = 3.0
    min_inliers: int = 20
    min_inlier_ratio: float = 0.1
    min_epipolar_agreement: float = 0.8
    max_scale: float = 3.0  # |det|^(1/2) of the affine part within [1/max, max]
    max_anisotropy: float = 2.0  # ratio of the affine part's singular values
    max_keypoints: int = 2048
    ratio: float = 0.95
    rotations_deg: tuple[float, ...] = (0, 90, 180, 270)  # training covers ±45° in between
    seed: int = 0


@dataclass(frozen=True)
class Verified:
    """Outcome of verification. ``h_ref_to_frame`` is in the corner convention (or None)."""

    accepted: bool
    reason: str
    matches: int
    inliers: int
    epipolar_agreement: float
    h_ref_to_frame: Matrix | None
    inlier_ref: NDArray[np.float64] = field(repr=False)
    inlier_frame: NDArray[np.float64] = field(repr=False)


@dataclass(frozen=True)
class Stage2Config:
    """Stage-2 hyper-parameters."""

    net: str = "llfe-fast"
    iterations: int = 5
    steps_per_iteration: int = 400
    batch_pairs: int = 6
    crop_px: int = 160
    lr: float = 2.5e-4
    seed: int = 0
    max_minutes: float = 0.0  # wall-time budget of the whole run; 0 = none
    max_pairs: int = 0  # quick runs: label only the first N pairs of each dataset; 0 = all
    reproj_weight: float = 0.0  # weight of lab.training.losses.reprojection_loss; 0 = off
    verify: VerifyConfig = field(default_factory=VerifyConfig)


def _ransac_options(cfg: VerifyConfig) -> Any:
    import pycolmap

    opts = pycolmap.RANSACOptions()
    opts.max_error = cfg.max_error_px
    opts.confidence = 0.9999
    opts.max_num_trials = 10_000
    opts.random_seed = cfg.seed
    return opts


def homography_sane(h: Matrix, cfg: VerifyConfig) -> str:
    """"" when the homography is a plausible camera-to-map mapping, else the reason."""
    if not np.all(np.isfinite(h)) or abs(h[2, 2]) < 1e-12:
        return "non-finite homography"
    a = h[:2, :2] / h[2, 2]
    det = float(np.linalg.det(a))
    if det <= 0:
        return "homography flips the image"
    s = math.sqrt(det)
    if not 1 / cfg.max_scale <= s <= cfg.max_scale:
        return f"scale {s:.2f} outside 1/{cfg.max_scale:g}..{cfg.max_scale:g}"
    sv = np.linalg.svd(a, compute_uv=False)
    if sv[0] / max(sv[1], 1e-12) > cfg.max_anisotropy:
        return f"anisotropy {sv[0] / sv[1]:.2f} > {cfg.max_anisotropy:g}"
    return ""


def verify(p_ref: NDArray[np.floating], p_frame: NDArray[np.floating],
           cfg: VerifyConfig) -> Verified:
    """Verify tentative correspondences (M, 2) reference ↔ frame (corner convention)."""
    import pycolmap

    p_ref = np.asarray(p_ref, np.float64)
    p_frame = np.asarray(p_frame, np.float64)
    n = len(p_ref)
    empty = np.zeros((0, 2))

    def reject(reason: str, inliers: int = 0, agreement: float = 0.0) -> Verified:
        return Verified(False, reason, n, inliers, agreement, None, empty, empty)

    if n < cfg.min_inliers:
        return reject(f"{n} matches < {cfg.min_inliers}")
    opts = _ransac_options(cfg)
    hres = pycolmap.estimate_homography_matrix(p_ref, p_frame, opts)
    if hres is None:
        return reject("no homography")
    mask = np.asarray(hres["inlier_mask"], bool)
    k = int(mask.sum())
    if k < cfg.min_inliers or k < cfg.min_inlier_ratio * n:
        return reject(f"{k} homography inliers of {n}", k)
    h = np.asarray(hres["H"], np.float64)
    why = homography_sane(h, cfg)
    if why:
        return reject(why, k)
    fres = pycolmap.estimate_fundamental_matrix(p_ref, p_frame, opts)
    if fres is None:
        return reject("no fundamental matrix", k)
    agreement = float((np.asarray(fres["inlier_mask"], bool) & mask).sum() / k)
    if agreement < cfg.min_epipolar_agreement:
        return reject(f"epipolar agreement {agreement:.2f} < {cfg.min_epipolar_agreement}",
                      k, agreement)
    return Verified(True, "", n, k, agreement, h / h[2, 2], p_ref[mask], p_frame[mask])


def corner_to_centre(h: Matrix) -> Matrix:
    """Corner-convention homography → pixel centres at integers (training convention)."""
    out = np.linalg.inv(_SHIFT) @ h @ _SHIFT
    return np.asarray(out / out[2, 2], np.float64)


def _apply(h: Matrix, pts: NDArray[Any]) -> NDArray[np.float64]:
    q = np.c_[pts, np.ones(len(pts))] @ h.T
    return np.asarray(q[:, :2] / q[:, 2:3], np.float64)


def label_precision(v: Verified, h_true_ref_to_frame: Matrix,
                    ref_size: tuple[int, int], frame_size: tuple[int, int],
                    tol_px: float = 3.0) -> tuple[float, float]:
    """(share of verified inlier matches, share of dense pseudo correspondences) within
    ``tol_px`` of the ground truth. Dense: a 32×32 grid of reference points whose pseudo
    position lies inside the frame."""
    if v.h_ref_to_frame is None:
        return float("nan"), float("nan")
    err = np.linalg.norm(_apply(h_true_ref_to_frame, v.inlier_ref) - v.inlier_frame, axis=1)
    sparse = float((err <= tol_px).mean()) if len(err) else float("nan")
    w, h = ref_size
    xs, ys = np.meshgrid(np.linspace(0, w, 32), np.linspace(0, h, 32))
    grid = np.stack([xs.ravel(), ys.ravel()], axis=1)
    pseudo = _apply(v.h_ref_to_frame, grid)
    inside = ((pseudo[:, 0] >= 0) & (pseudo[:, 0] <= frame_size[0])
              & (pseudo[:, 1] >= 0) & (pseudo[:, 1] <= frame_size[1]))
    if not inside.any():
        return sparse, 0.0
    dense_err = np.linalg.norm(pseudo[inside] - _apply(h_true_ref_to_frame, grid[inside]), axis=1)
    return sparse, float((dense_err <= tol_px).mean())


def load_split(path: Path = SPLIT_FILE) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(path.read_text())
    return data


def training_pairs(data_root: Path, split_file: Path = SPLIT_FILE,
                   max_pairs: int = 0) -> list[Any]:
    """The RGB–IR pairs to pseudo-label (never the benchmark's test pairs)."""
    from lab.bench.datasets import dataset_pairs

    table = load_split(split_file)["pseudo_labelled"]
    pairs = []
    for dataset, selection in table.items():
        if (data_root / "cross_modal" / dataset).is_dir():
            found = dataset_pairs(data_root, dataset, selection)
            pairs.extend(found[:max_pairs] if max_pairs else found)
        else:
            log.warning("stage 2: %s absent under %s, skipped", dataset, data_root)
    return pairs


@dataclass(frozen=True)
class Label:
    """One pair's pseudo-label record (JSON-serialisable)."""

    pair_id: str
    dataset: str
    accepted: bool
    reason: str
    matches: int
    inliers: int
    epipolar_agreement: float
    h_ref_to_frame: list[list[float]] | None
    precision_matches: float | None
    precision_dense: float | None


def rotate(image: NDArray[Any], valid: NDArray[np.bool_] | None, deg: float,
           ) -> tuple[NDArray[Any], NDArray[np.bool_], Matrix]:
    """The image rotated by ``deg`` (counter-clockwise) on a canvas that holds all of it, its
    data mask, and the corner-convention homography original px → rotated px."""
    import cv2

    h, w = image.shape[:2]
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    nw, nh = math.ceil(abs(w * c) + abs(h * s)), math.ceil(abs(w * s) + abs(h * c))
    rot = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]])
    m = (np.array([[1, 0, nw / 2], [0, 1, nh / 2], [0, 0, 1.0]]) @ rot
         @ np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1.0]]))
    idx = np.linalg.inv(_SHIFT) @ m @ _SHIFT  # OpenCV works in pixel-index convention
    out = cv2.warpAffine(np.ascontiguousarray(image), idx[:2], (nw, nh), flags=cv2.INTER_LINEAR)
    base = np.ones((h, w), np.uint8) if valid is None else valid.astype(np.uint8)
    mask = cv2.warpAffine(base, idx[:2], (nw, nh), flags=cv2.INTER_NEAREST) > 0
    return out, mask, m


def match_pair(model: Any, frame: NDArray[Any], frame_valid: NDArray[np.bool_] | None,
               reference: NDArray[Any], cfg: VerifyConfig) -> Verified:
    """Match a frame to a reference with a rotation search (the frame's heading is unknown);
    keep the rotation whose verified homography has the most inliers. Frame coordinates in
    the result are the original (unrotated) frame's."""
    fr = model.extract(reference, max_keypoints=cfg.max_keypoints)
    best: Verified | None = None
    for deg in cfg.rotations_deg:
        img, mask, m = rotate(frame, frame_valid, deg) if deg else (
            frame, frame_valid, np.eye(3))
        ff = model.extract(img, valid=mask, max_keypoints=cfg.max_keypoints)
        mt = match_features(ff, fr, MatchConfig(ratio=cfg.ratio))
        p_frame = _apply(np.asarray(np.linalg.inv(m), np.float64), ff.xy[mt.index0])
        v = verify(fr.xy[mt.index1], p_frame, cfg)
        if best is None or (v.accepted, v.inliers) > (best.accepted, best.inliers):
            best = v
    assert best is not None  # rotations_deg is never empty (config invariant, not user input)
    return best


def label_pairs(model: Any, specs: list[Any], cfg: VerifyConfig,
                progress: bool = True) -> tuple[list[Label], list[PseudoPair]]:
    """Match every pair with ``model`` (an ``LLFEModel``), verify, and build pseudo pairs."""
    from lab.bench.datasets import load_pair

    labels, pseudo = [], []
    for spec in tqdm(specs, desc="pseudo-labels", disable=not progress, unit="pair"):
        lp = load_pair(spec)
        v = match_pair(model, lp.frame, lp.frame_valid, lp.reference, cfg)
        h_true = np.linalg.inv(spec.h)  # ground truth: evaluation of the label only
        ps, pd = label_precision(v, h_true, lp.ref_size, lp.frame_size)
        labels.append(Label(spec.pair_id, spec.dataset, v.accepted, v.reason, v.matches,
                            v.inliers, round(v.epipolar_agreement, 4),
                            None if v.h_ref_to_frame is None else v.h_ref_to_frame.tolist(),
                            None if math.isnan(ps) else round(ps, 4),
                            None if math.isnan(pd) else round(pd, 4)))
        if v.accepted and v.h_ref_to_frame is not None:
            pseudo.append(PseudoPair(spec.pair_id, normalize(lp.reference),
                                     normalize(lp.frame, lp.frame_valid),
                                     corner_to_centre(v.h_ref_to_frame), lp.frame_valid))
    return labels, pseudo


def pseudo_from_labels(labels: list[Label], specs: list[Any]) -> list[PseudoPair]:
    """Rebuild pseudo pairs from saved labels (resume without re-matching)."""
    from lab.bench.datasets import load_pair

    by_id = {s.pair_id: s for s in specs}
    out = []
    for lab in labels:
        if lab.accepted and lab.h_ref_to_frame is not None and lab.pair_id in by_id:
            lp = load_pair(by_id[lab.pair_id])
            out.append(PseudoPair(lab.pair_id, normalize(lp.reference),
                                  normalize(lp.frame, lp.frame_valid),
                                  corner_to_centre(np.array(lab.h_ref_to_frame)),
                                  lp.frame_valid))
    return out


def label_summary(labels: list[Label]) -> dict[str, Any]:
    """Per-dataset and overall acceptance and precision of one iteration's pseudo-labels."""
    out: dict[str, Any] = {}
    for name in [*sorted({lab.dataset for lab in labels}), "all"]:
        sel = [lab for lab in labels if name in ("all", lab.dataset)]
        acc = [lab for lab in sel if lab.accepted]
        pm = [lab.precision_matches for lab in acc if lab.precision_matches is not None]
        pd = [lab.precision_dense for lab in acc if lab.precision_dense is not None]
        out[name] = {"pairs": len(sel), "accepted": len(acc),
                     "inliers_median": float(np.median([lab.inliers for lab in acc])) if acc
                     else 0.0,
                     "precision_matches": float(np.mean(pm)) if pm else None,
                     "precision_dense": float(np.mean(pd)) if pd else None,
                     "correct_labels": sum(1 for p in pd if p >= 0.9)}
    return out


def _export(checkpoint: Path, out: Path, net: str) -> Path:
    from lab.training.export import export_onnx, load_checkpoint

    if not out.exists():  # a quick parity check: `irfix-lab export` does the full one to ship
        report = export_onnx(load_checkpoint(checkpoint, net), out, check_shapes=((128, 160),))
        log.info("exported %s (max |Δ| desc %.2e)", out, report.max_abs_diff_descriptors)
    return out


def _read_labels(path: Path) -> list[Label]:
    return [Label(**d) for d in json.loads(path.read_text())["labels"]]


def pseudo_from_label_file(path: Path, data_root: Path) -> list[PseudoPair]:
    """The accepted pairs of a saved labels file (``iterK/labels.json`` or a copy such as
    ``lab/training/checkpoints/llfe-fast-stage2.labels.json``), images from
    ``data_root/cross_modal``."""
    try:
        labels = _read_labels(path)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path} is not a stage-2 labels file: {exc}") from exc
    pairs = pseudo_from_labels(labels, training_pairs(data_root))
    if not pairs:
        raise ValueError(f"{path}: no accepted pair found under {data_root / 'cross_modal'}")
    return pairs


def run(data_root: Path, start: Path, out_dir: Path, cfg: Stage2Config,
        progress: bool = True, images: TrainingImages | None = None) -> Path:
    """Run (or resume) K stage-2 iterations from the stage-1 checkpoint ``start``.

    Writes ``out_dir/iter{k}/`` (checkpoint, labels.json, done.json), ``out_dir/iter{k}.onnx``
    (``iter0.onnx`` = the starting model) and ``out_dir/summary.json``. Returns the last
    iteration's checkpoint. ``images`` replaces the self-supervised sources loaded from
    ``data_root / "train"`` (tests pass a small set).
    """
    import time

    import torch

    from lab.training.stage1 import TrainConfig, pick_device, train
    from models.runtime import load_model

    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    specs = training_pairs(data_root, max_pairs=cfg.max_pairs)
    if not specs:
        raise FileNotFoundError(f"no stage-2 training pairs under {data_root / 'cross_modal'}")
    images = images if images is not None else load_sources(data_root / "train")
    prev = start
    t0 = time.monotonic()
    summary: dict[str, Any] = {"start": str(start), "iterations": []}
    for k in range(1, cfg.iterations + 1):
        it = out_dir / f"iter{k}"
        it.mkdir(exist_ok=True)
        done = it / "done.json"
        if done.exists():
            summary["iterations"].append(json.loads(done.read_text()))
            prev = it / "checkpoint.pt"
            continue
        onnx_prev = _export(prev, out_dir / f"iter{k - 1}.onnx", cfg.net)
        labels_path = it / "labels.json"
        if labels_path.exists():
            labels = _read_labels(labels_path)
            pseudo = pseudo_from_labels(labels, specs)
        else:
            labels, pseudo = label_pairs(load_model(str(onnx_prev)), specs, cfg.verify, progress)
            labels_path.write_text(json.dumps(
                {"model": str(onnx_prev), "labels": [asdict(lab) for lab in labels]}, indent=1))
        stats = label_summary(labels)
        log.info("iteration %d: %d/%d pairs pseudo-labelled (dense precision %s)", k,
                 stats["all"]["accepted"], stats["all"]["pairs"],
                 stats["all"]["precision_dense"])
        sampler = PairSampler(replace(images, pseudo=pseudo),
                              PairConfig(size=cfg.crop_px, weights=dict(STAGE2_WEIGHTS)),
                              seed=cfg.seed * 1000 + k)
        remaining = 0.0
        if cfg.max_minutes:
            remaining = max(0.5, cfg.max_minutes - (time.monotonic() - t0) / 60) / (
                cfg.iterations - k + 1)
        tcfg = TrainConfig(net=cfg.net, steps=cfg.steps_per_iteration,
                           batch_pairs=cfg.batch_pairs, crop_px=cfg.crop_px, lr=cfg.lr,
                           seed=cfg.seed + k, max_minutes=remaining,
                           reproj_weight=cfg.reproj_weight)
        ckpt = train(data_root / "train", it, tcfg, resume=True, device=pick_device(),
                     progress=progress, sampler=sampler, init=prev)
        _export(ckpt, out_dir / f"iter{k}.onnx", cfg.net)
        steps = int(torch.load(ckpt, map_location="cpu", weights_only=False)["step"])
        record = {"iteration": k, "labelled_with": onnx_prev.name, "steps": steps,
                  "minutes": round((time.monotonic() - t0) / 60, 1), "labels": stats,
                  "kinds": dict(zip(sampler.kinds, map(float, sampler.probs), strict=True))}
        done.write_text(json.dumps(record, indent=2))
        summary["iterations"].append(record)
        prev = ckpt
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return prev


def markdown(summary: dict[str, Any]) -> str:
    """Pseudo-label precision per iteration as a markdown table."""
    rows = ["| iteration | labelled with | dataset | accepted | median inliers | "
            "precision (matches ≤3 px) | precision (dense ≤3 px) |",
            "|---|---|---|---|---|---|---|"]
    for rec in summary["iterations"]:
        for name, s in rec["labels"].items():
            pm = "–" if s["precision_matches"] is None else f"{s['precision_matches']:.3f}"
            pd = "–" if s["precision_dense"] is None else f"{s['precision_dense']:.3f}"
            rows.append(f"| {rec['iteration']} | {rec['labelled_with']} | {name} | "
                        f"{s['accepted']}/{s['pairs']} | {s['inliers_median']:.0f} | {pm} | {pd} |")
    return "\n".join(rows)
