"""Stage-1 training (Algorithm 1): self-supervised LLFE on real imagery.

Adam, lr 5e-4, ×0.95 every 20 epochs (paper §3.3.3); an epoch is ``epoch_pairs`` pairs.
Deterministic: pair ``i`` depends only on (seed, i), so a resumed run sees the same stream.
Checkpoints (atomic) every ``checkpoint_every`` steps and at the end; ``--resume`` continues.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from models.losses import ap_descriptor_loss, detector_loss
from models.network import CONFIGS, LLFENet
from training.data import PairConfig, PairSampler, load_images

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """Stage-1 hyper-parameters."""

    net: str = "llfe-fast"
    steps: int = 2000
    batch_pairs: int = 8
    crop_px: int = 160
    lr: float = 5e-4
    lr_decay: float = 0.95
    decay_every_epochs: int = 20
    epoch_pairs: int = 1000
    mu: float = 0.5
    ap_weight: float = 1.0
    seed: int = 0
    checkpoint_every: int = 50
    max_minutes: float = 0.0  # 0 = no wall-time limit


def pick_device(name: str | None = None) -> torch.device:
    if name:
        return torch.device(name)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def batch_tensors(sampler: PairSampler, start: int, n: int, device: torch.device,
                  ) -> tuple[torch.Tensor, ...]:
    pairs = [sampler.sample(start + i)[1] for i in range(n)]
    img1, img2, corr, valid = (np.stack([getattr(p, k) for p in pairs])
                               for k in ("img1", "img2", "corr", "valid"))
    return (torch.from_numpy(img1)[:, None].to(device), torch.from_numpy(img2)[:, None].to(device),
            torch.from_numpy(corr).to(device), torch.from_numpy(valid).to(device))


def save_atomic(obj: object, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def train(data_root: Path, out_dir: Path, cfg: TrainConfig, resume: bool = False,
          device: torch.device | None = None, progress: bool = True,
          sampler: PairSampler | None = None, init: Path | None = None) -> Path:
    """Train stage 1; returns the path of the final checkpoint (``out_dir/checkpoint.pt``).

    ``sampler`` replaces the stage-1 pair stream (stage 2 passes its own); ``init`` starts a
    fresh run from another checkpoint's weights and optimiser state (fine-tuning); both are
    ignored for what ``resume`` restores from ``out_dir``.
    """
    device = device or pick_device()
    torch.manual_seed(cfg.seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out_dir / "checkpoint.pt"
    net = LLFENet(CONFIGS[cfg.net]).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    steps_per_epoch = max(1, cfg.epoch_pairs // cfg.batch_pairs)
    sched = torch.optim.lr_scheduler.StepLR(opt, cfg.decay_every_epochs * steps_per_epoch,
                                            gamma=cfg.lr_decay)
    step, elapsed = 0, 0.0
    if resume and ckpt_path.exists():
        state = torch.load(ckpt_path, map_location=device, weights_only=False)
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        step, elapsed = int(state["step"]), float(state.get("elapsed_s", 0.0))
        log.info("resumed from %s at step %d", ckpt_path, step)
    elif init is not None:
        state = torch.load(init, map_location=device, weights_only=False)
        net.load_state_dict(state["model"])
        if "optimizer" in state:
            opt.load_state_dict(state["optimizer"])
            for group in opt.param_groups:
                group["lr"] = group["initial_lr"] = cfg.lr
        log.info("initialised from %s", init)
    if sampler is None:
        sampler = PairSampler(load_images(data_root), PairConfig(size=cfg.crop_px), seed=cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    (out_dir / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    log_file = (out_dir / "train_log.jsonl").open("a")
    bar = tqdm(total=cfg.steps, initial=step, disable=not progress, unit="step", dynamic_ncols=True)
    t0 = time.monotonic() - elapsed

    def checkpoint() -> None:
        save_atomic({"model": net.state_dict(), "optimizer": opt.state_dict(),
                     "scheduler": sched.state_dict(), "step": step, "net": cfg.net,
                     "config": asdict(cfg), "elapsed_s": time.monotonic() - t0}, ckpt_path)

    net.train()
    while step < cfg.steps:
        if cfg.max_minutes and time.monotonic() - t0 > 60 * cfg.max_minutes:
            log.info("wall-time limit reached at step %d", step)
            break
        gen.manual_seed(cfg.seed * 100_003 + step)
        img1, img2, corr, valid = batch_tensors(sampler, step * cfg.batch_pairs,
                                                cfg.batch_pairs, device)
        d, s = net(torch.cat([img1, img2]))
        n = img1.shape[0]
        l_det = detector_loss(s[:n], s[n:], corr, valid, mu=cfg.mu)
        l_ap = ap_descriptor_loss(d[:n], d[n:], corr, valid, generator=gen)
        loss = l_det + cfg.ap_weight * l_ap
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        step += 1
        rec = {"step": step, "loss": float(loss.detach()), "det": float(l_det.detach()),
               "ap_loss": float(l_ap.detach()),
               "lr": sched.get_last_lr()[0], "elapsed_s": round(time.monotonic() - t0, 1)}
        log_file.write(json.dumps(rec) + "\n")
        log_file.flush()
        bar.set_postfix(det=f"{rec['det']:.3f}", ap=f"{1 - rec['ap_loss']:.3f}")
        bar.update(1)
        if step % cfg.checkpoint_every == 0:
            checkpoint()
    checkpoint()
    bar.close()
    log_file.close()
    return ckpt_path
