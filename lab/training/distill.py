"""Distillation of a shipped LLFE model into a narrower network (``llfe-lite``).

The teacher (an ONNX model of the registry, on onnxruntime) labels every training image; the
student (``lab.training.network.LITE``: the same receptive field and 128-d descriptors with
36 % of the multiply-adds) learns to give the same outputs:

    loss = Σ w · (1 − cos(d_student, d_teacher)) / Σ w  +  heat_weight · BCE(s_student, s_teacher)

on the half-resolution descriptor maps (both L2-normalised) and the full-resolution heatmaps,
with w = 1 + 4 · maxpool₂(s_teacher): the places the detector would pick count five times.
The images are both sides of Algorithm 1's pairs (``lab.training.data``: NAIP RGB, NIR and
thermal-like renderings, HIT-UAV thermal, SRIF night visible and thermal), so the student sees
the modalities the teacher was trained on, under the same homographies. Nothing held out is
read. AdamW at ``lr`` on a cosine schedule to 5 % of it over ``minutes`` of wall time (or
``steps``); the shipped model: 55 minutes, 1,358 steps of 8 crops of 192 px, on 2 CPU cores.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from lab.training.data import PairConfig, PairSampler
from lab.training.network import CONFIGS, LLFENet
from lab.training.pack import load_sources
from lab.training.stage1 import save_atomic

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistillConfig:
    """Hyper-parameters (the defaults trained the shipped ``llfe-lite``)."""

    teacher: str = "llfe-fast-fr"
    student: str = "llfe-lite"
    minutes: float = 55.0
    steps: int = 0  # 0 = until ``minutes``
    pairs_per_step: int = 4  # both images of each pair: 8 crops a step
    crop_px: int = 192
    lr: float = 2e-3
    weight_decay: float = 1e-5
    keypoint_weight: float = 4.0
    heat_weight: float = 2.0
    seed: int = 7  # the pair stream
    init_seed: int = 0  # the student's initial weights
    threads: int = 2


class Teacher:
    """The teacher's ONNX model: coarse descriptors and heatmap for a batch of crops."""

    def __init__(self, name: str) -> None:
        import onnxruntime as ort

        from models.registry import MODELS

        options = ort.SessionOptions()
        options.intra_op_num_threads = 1  # the student's backward pass takes the cores
        self.session = ort.InferenceSession(str(MODELS[name].path), options,
                                            providers=["CPUExecutionProvider"])

    def __call__(self, batch: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 1, H, W) → descriptors (B, D, H/2, W/2), heatmap (B, 1, H, W)."""
        outs = [self.session.run(None, {"image": batch[i:i + 1]}) for i in range(len(batch))]
        desc = np.concatenate([o[0] for o in outs])
        heat = np.concatenate([o[1] for o in outs])
        return torch.from_numpy(desc), torch.from_numpy(heat)


def distill_loss(student: tuple[torch.Tensor, torch.Tensor],
                 teacher: tuple[torch.Tensor, torch.Tensor], cfg: DistillConfig,
                 ) -> tuple[torch.Tensor, dict[str, float]]:
    """The module docstring's loss of one batch, and its parts for the log."""
    sd, sh = student
    td, th = teacher
    cos = (F.normalize(td, dim=1) * F.normalize(sd, dim=1)).sum(1)
    weight = 1.0 + cfg.keypoint_weight * F.max_pool2d(th, 2)[:, 0]
    l_desc = ((1.0 - cos) * weight).sum() / weight.sum()
    l_heat = F.binary_cross_entropy(sh.clamp(1e-6, 1 - 1e-6), th)
    loss = l_desc + cfg.heat_weight * l_heat
    return loss, {"desc": float(l_desc.detach()), "heat": float(l_heat.detach()),
                  "cos": float(cos.detach().mean())}


def _batch(sampler: PairSampler, step: int, n_pairs: int) -> np.ndarray:
    images = []
    for i in range(n_pairs):
        _, pair = sampler.sample(step * n_pairs + i)
        images += [pair.img1, pair.img2]
    return np.stack(images)[:, None].astype(np.float32)


def _lr(cfg: DistillConfig, progress: float) -> float:
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))


def distill(data_root: Path, out_dir: Path, cfg: DistillConfig, progress: bool = True,
            ) -> Path:
    """Train the student; returns ``out_dir/checkpoint.pt`` (read by ``irfix-lab export``)."""
    torch.manual_seed(cfg.init_seed)
    torch.set_num_threads(cfg.threads)
    out_dir.mkdir(parents=True, exist_ok=True)
    net = LLFENet(CONFIGS[cfg.student]).train()
    teacher = Teacher(cfg.teacher)
    sampler = PairSampler(load_sources(data_root), PairConfig(size=cfg.crop_px), seed=cfg.seed)
    opt = torch.optim.AdamW(net.parameters(), cfg.lr, weight_decay=cfg.weight_decay)
    (out_dir / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    ckpt = out_dir / "checkpoint.pt"
    t0, step = time.monotonic(), 0
    bar = tqdm(total=cfg.steps or None, disable=not progress, unit="step", dynamic_ncols=True)
    with (out_dir / "train_log.jsonl").open("a") as log_file:
        while True:
            elapsed_min = (time.monotonic() - t0) / 60
            done = step / cfg.steps if cfg.steps else elapsed_min / cfg.minutes
            if done >= 1.0:
                break
            for group in opt.param_groups:
                group["lr"] = _lr(cfg, done)
            x = _batch(sampler, step, cfg.pairs_per_step)
            with torch.no_grad():
                target = teacher(x)
            loss, rec = distill_loss(net(torch.from_numpy(x), coarse_descriptors=True), target,
                                     cfg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            log_file.write(json.dumps({**rec, "step": step, "minutes": round(elapsed_min, 2)})
                           + "\n")
            bar.set_postfix(cos=f"{rec['cos']:.3f}")
            bar.update(1)
    bar.close()
    state: dict[str, Any] = {"model": net.state_dict(), "net": cfg.student, "step": step,
                             "config": asdict(cfg)}
    save_atomic(state, ckpt)
    log.info("distilled %s into %s: %d steps", cfg.teacher, cfg.student, step)
    return ckpt
