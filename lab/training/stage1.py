"""Stage-1 training (Algorithm 1): self-supervised LLFE on real imagery.

Adam, lr 5e-4, ×0.95 every 20 epochs (paper §3.3.3); an epoch is ``epoch_pairs`` pairs.
Deterministic: pair ``i`` depends only on (seed, i), so a resumed run sees the same stream.
Checkpoints (atomic) every ``checkpoint_every`` steps and at the end; ``--resume`` continues.
With ``workers`` > 0 the pairs are made in that many worker processes (a GPU would otherwise
wait on the CPU, ≈10 ms a pair); the batches are the same either way.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from lab.training.data import STAGE2_WEIGHTS, PairConfig, PairSampler
from lab.training.losses import ap_descriptor_loss, detector_loss, reprojection_loss
from lab.training.network import CONFIGS, LLFENet
from lab.training.pack import load_sources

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
    workers: int = 0  # processes making pairs; 0 = in the training process
    mix: str = "stage1"  # "stage1": Algorithm 1's sources; "stage2": plus pseudo-labelled pairs
    reproj_weight: float = 0.0  # weight of lab.training.losses.reprojection_loss (px); 0 = off
    max_tilt_deg: float = 45.0  # the generated homographies' camera tilt (lab.training.data)
    tilt_power: float = 2.0  # > 2 draws large tilts more often (lab.training.data.PairConfig)

    def pairs(self, weights: dict[str, float] | None = None) -> PairConfig:
        """The pair-sampling settings of this run (``weights``: the mix; None = stage 1)."""
        cfg = PairConfig(size=self.crop_px, max_tilt_deg=self.max_tilt_deg,
                         tilt_power=self.tilt_power)
        return cfg if weights is None else replace(cfg, weights=dict(weights))


def pick_device(name: str | None = None) -> torch.device:
    if name:
        return torch.device(name)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


Batch = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def batch_arrays(sampler: PairSampler, start: int, n: int) -> Batch:
    """Pairs ``start`` … ``start + n − 1`` stacked: img1, img2 (n, S, S), corr (n, S, S, 2),
    valid (n, S, S)."""
    pairs = [sampler.sample(start + i)[1] for i in range(n)]
    return tuple(np.stack([getattr(p, k) for p in pairs])  # type: ignore[return-value]
                 for k in ("img1", "img2", "corr", "valid"))


class _Batches(torch.utils.data.Dataset[Batch]):
    """Batch k of a run = the batch of step ``first_step + k`` (for worker processes)."""

    def __init__(self, sampler: PairSampler, first_step: int, steps: int, n: int) -> None:
        self.sampler, self.first_step, self.steps, self.n = sampler, first_step, steps, n

    def __len__(self) -> int:
        return max(0, self.steps - self.first_step)

    def __getitem__(self, k: int) -> Batch:
        return batch_arrays(self.sampler, (self.first_step + k) * self.n, self.n)


def _worker_init(_: int) -> None:
    cv2.setNumThreads(1)  # one process per core already (torch sets its own threads to 1)


def batch_stream(sampler: PairSampler, cfg: TrainConfig, first_step: int,
                 device: torch.device) -> Iterator[tuple[torch.Tensor, ...]]:
    """The batches of steps ``first_step`` … ``cfg.steps − 1`` as tensors on ``device``."""
    if cfg.workers > 0:
        loader = torch.utils.data.DataLoader(
            _Batches(sampler, first_step, cfg.steps, cfg.batch_pairs), batch_size=None,
            num_workers=cfg.workers, prefetch_factor=4, worker_init_fn=_worker_init,
            pin_memory=device.type == "cuda",
            # spawned, not forked: a fork after training steps can deadlock in the child
            # (inherited OpenMP/autograd thread state); each worker gets a copy of the images
            multiprocessing_context="spawn")
        arrays: Iterator[Batch] = iter(loader)
    else:
        arrays = (batch_arrays(sampler, step * cfg.batch_pairs, cfg.batch_pairs)
                  for step in range(first_step, cfg.steps))
    for img1, img2, corr, valid in arrays:
        yield (torch.as_tensor(img1)[:, None].to(device, non_blocking=True),
               torch.as_tensor(img2)[:, None].to(device, non_blocking=True),
               torch.as_tensor(corr).to(device, non_blocking=True),
               torch.as_tensor(valid).to(device, non_blocking=True))


def make_sampler(data_root: Path, cfg: TrainConfig) -> PairSampler:
    """The pair stream of a run: Algorithm 1's sources, or (``mix="stage2"``) the stage-2 mix,
    which needs pseudo-labelled pairs (a training pack that holds them)."""
    images = load_sources(data_root)
    if cfg.mix == "stage1":
        return PairSampler(images, cfg.pairs(), seed=cfg.seed)
    if cfg.mix != "stage2":
        raise ValueError(f"unknown mix {cfg.mix!r}: 'stage1' or 'stage2'")
    if not images.pseudo:
        raise ValueError(f"mix 'stage2' needs pseudo-labelled pairs; {data_root} has none "
                         "(irfix-lab train pack --pseudo-labels LABELS.json)")
    return PairSampler(images, cfg.pairs(STAGE2_WEIGHTS), seed=cfg.seed)


def restore(path: Path, net: torch.nn.Module, opt: torch.optim.Optimizer,
            device: torch.device, sched: torch.optim.lr_scheduler.LRScheduler | None = None,
            ) -> tuple[int, float]:
    """Load a run's checkpoint (model, optimiser, and ``sched`` when given) in place; the
    step and the wall time it had reached."""
    state = torch.load(path, map_location=device, weights_only=False)
    net.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    if sched is not None:
        sched.load_state_dict(state["scheduler"])
    log.info("resumed from %s at step %d", path, int(state["step"]))
    return int(state["step"]), float(state.get("elapsed_s", 0.0))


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
        step, elapsed = restore(ckpt_path, net, opt, device, sched)
    elif init is not None:
        state = torch.load(init, map_location=device, weights_only=False)
        net.load_state_dict(state["model"])
        if "optimizer" in state:
            opt.load_state_dict(state["optimizer"])
            for group in opt.param_groups:
                group["lr"] = group["initial_lr"] = cfg.lr
        log.info("initialised from %s", init)
    if sampler is None:
        sampler = make_sampler(data_root, cfg)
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
    for img1, img2, corr, valid in batch_stream(sampler, cfg, step, device):
        if cfg.max_minutes and time.monotonic() - t0 > 60 * cfg.max_minutes:
            log.info("wall-time limit reached at step %d", step)
            break
        gen.manual_seed(cfg.seed * 100_003 + step)
        d, s = net(torch.cat([img1, img2]))
        n = img1.shape[0]
        l_det = detector_loss(s[:n], s[n:], corr, valid, mu=cfg.mu)
        l_ap = ap_descriptor_loss(d[:n], d[n:], corr, valid, generator=gen)
        loss = l_det + cfg.ap_weight * l_ap
        l_rep = None
        if cfg.reproj_weight:
            l_rep = reprojection_loss(s[:n], s[n:], corr, valid)
            loss = loss + cfg.reproj_weight * l_rep
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        step += 1
        rec = {"step": step, "loss": float(loss.detach()), "det": float(l_det.detach()),
               "ap_loss": float(l_ap.detach()),
               **({"reproj_px": float(l_rep.detach())} if l_rep is not None else {}),
               "lr": sched.get_last_lr()[0], "elapsed_s": round(time.monotonic() - t0, 1)}
        log_file.write(json.dumps(rec) + "\n")
        log_file.flush()
        bar.set_postfix(det=f"{rec['det']:.3f}", ap=f"{1 - rec['ap_loss']:.3f}")
        bar.update(1)
        if step % cfg.checkpoint_every == 0:
            checkpoint()
            if not progress:  # no bar (e.g. a device run's log): a line now and then
                log.info("step %d: ap %.3f det %.3f (%.0f s)", step, 1 - rec["ap_loss"],
                         rec["det"], rec["elapsed_s"])
    checkpoint()
    bar.close()
    log_file.close()
    return ckpt_path
