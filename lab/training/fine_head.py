"""Training of the full-resolution detector head (``llfe-fast-fr``) on a frozen model.

A trained ``llfe-fast`` checkpoint supplies the backbone and both paper heads; they stay
frozen (BatchNorm in eval mode), so the descriptors, and what stage 2 taught them about
infrared, are unchanged. Only ``lab.training.network.FineDetector`` learns, on Algorithm 1's
self-supervised pairs (``lab.training.data``), with

    loss = peak_reprojection_loss (px) + det_weight · detector_loss (eq. 5)

``lab.training.losses.peak_reprojection_loss`` asks that a keypoint carried into the other view
by the true homography lands on a keypoint detected there, to the subpixel; eq. 5 keeps the
heatmap's patches covariant and peaky. Adam at ``lr``, then ``lr · lr_drop`` for the last
``1 − drop_at`` of the steps. Deterministic (pair ``i`` depends on (seed, i) only);
checkpoints every ``checkpoint_every`` steps and ``resume`` as in stage 1.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from lab.training.losses import detector_loss, peak_reprojection_loss
from lab.training.network import CONFIGS, FAST, LLFENet
from lab.training.stage1 import (
    TrainConfig,
    batch_stream,
    make_sampler,
    pick_device,
    restore,
    save_atomic,
)

log = logging.getLogger(__name__)
HEAD_PREFIX = "fine."


@dataclass(frozen=True)
class HeadConfig:
    """Hyper-parameters of the head's training (the defaults trained the shipped head)."""

    net: str = "llfe-fast-fr"
    steps: int = 1200
    batch_pairs: int = 8
    crop_px: int = 160
    lr: float = 1e-3
    lr_drop: float = 0.25
    drop_at: float = 0.7
    det_weight: float = 0.2
    seed: int = 0
    checkpoint_every: int = 50
    max_minutes: float = 0.0  # 0 = no wall-time limit
    max_tilt_deg: float = 45.0  # the generated homographies' tilt (lab.training.data.PairConfig)
    tilt_power: float = 2.0


def build_from(base: Path, net_name: str, device: torch.device) -> LLFENet:
    """``net_name`` (a configuration with a fine head) with every other weight from ``base``,
    a checkpoint of the same backbone; the head starts at zero output."""
    config = CONFIGS[net_name]
    if not config.fine_head:
        raise ValueError(f"configuration {net_name!r} has no fine detector head")
    state = torch.load(base, map_location=device, weights_only=False)
    source = CONFIGS[str(state.get("net", FAST.name))]
    if (source.layers, source.stem_stride) != (config.layers, config.stem_stride):
        raise ValueError(f"{base} is a {source.name!r} checkpoint; {net_name!r} needs the "
                         "same backbone")
    net = LLFENet(config).to(device)
    weights = {k: v for k, v in state["model"].items() if not k.startswith(HEAD_PREFIX)}
    missing, unexpected = net.load_state_dict(weights, strict=False)
    if unexpected or any(not k.startswith(HEAD_PREFIX) for k in missing):
        raise ValueError(f"{base} does not fit {net_name!r}: missing {missing}, "
                         f"unexpected {unexpected}")
    return net


def freeze_all_but_head(net: LLFENet) -> list[torch.nn.Parameter]:
    """Freeze the network (eval mode: BatchNorm keeps its statistics); the head's
    parameters, which stay trainable."""
    net.eval()
    for p in net.parameters():
        p.requires_grad_(False)
    assert net.fine is not None  # build_from guarantees it; not user input
    head = list(net.fine.parameters())
    for p in head:
        p.requires_grad_(True)
    return head


def train_head(data_root: Path, base: Path, out_dir: Path, cfg: HeadConfig,
               resume: bool = False, device: torch.device | None = None,
               progress: bool = True) -> Path:
    """Train the head; returns the final checkpoint ``out_dir/checkpoint.pt`` (a full
    ``cfg.net`` checkpoint that ``irfix-lab export`` reads)."""
    device = device or pick_device()
    torch.manual_seed(cfg.seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out_dir / "checkpoint.pt"
    net = build_from(base, cfg.net, device)
    opt = torch.optim.Adam(freeze_all_but_head(net), lr=cfg.lr)
    step, elapsed = 0, 0.0
    if resume and ckpt_path.exists():
        step, elapsed = restore(ckpt_path, net, opt, device)
    stream_cfg = TrainConfig(steps=cfg.steps, batch_pairs=cfg.batch_pairs, crop_px=cfg.crop_px,
                             seed=cfg.seed, max_tilt_deg=cfg.max_tilt_deg,
                             tilt_power=cfg.tilt_power)
    sampler = make_sampler(data_root, stream_cfg)  # Algorithm 1's pair stream
    (out_dir / "config.json").write_text(json.dumps({**asdict(cfg), "base": str(base)},
                                                    indent=2))
    t0 = time.monotonic() - elapsed

    def checkpoint() -> None:
        save_atomic({"model": net.state_dict(), "optimizer": opt.state_dict(), "step": step,
                     "net": cfg.net, "config": asdict(cfg), "base": str(base),
                     "elapsed_s": time.monotonic() - t0}, ckpt_path)

    bar = tqdm(total=cfg.steps, initial=step, disable=not progress, unit="step",
               dynamic_ncols=True)
    with (out_dir / "train_log.jsonl").open("a") as log_file:
        for img1, img2, corr, valid in batch_stream(sampler, stream_cfg, step, device):
            if cfg.max_minutes and time.monotonic() - t0 > 60 * cfg.max_minutes:
                log.info("wall-time limit reached at step %d", step)
                break
            rec = _step(net, opt, cfg, step, img1, img2, corr, valid)
            step += 1
            rec.update(step=step, elapsed_s=round(time.monotonic() - t0, 1))
            log_file.write(json.dumps(rec) + "\n")
            log_file.flush()
            bar.set_postfix(px=f"{rec['reproj_px']:.3f}", miss=f"{rec['miss']:.3f}")
            bar.update(1)
            if step % cfg.checkpoint_every == 0:
                checkpoint()
    checkpoint()
    bar.close()
    return ckpt_path


def _step(net: LLFENet, opt: torch.optim.Optimizer, cfg: HeadConfig, step: int,
          img1: torch.Tensor, img2: torch.Tensor, corr: torch.Tensor,
          valid: torch.Tensor) -> dict[str, float]:
    """One optimiser step; the log record of its losses."""
    lr = cfg.lr * (cfg.lr_drop if step >= cfg.drop_at * cfg.steps else 1.0)
    for group in opt.param_groups:
        group["lr"] = lr
    _, s = net(torch.cat([img1, img2]))
    n = img1.shape[0]
    l_rep, miss = peak_reprojection_loss(s[:n], s[n:], corr, valid)
    l_det = detector_loss(s[:n], s[n:], corr, valid)
    loss = l_rep + cfg.det_weight * l_det
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return {"loss": float(loss.detach()), "reproj_px": float(l_rep.detach()), "miss": miss,
            "det": float(l_det.detach()), "lr": lr}
