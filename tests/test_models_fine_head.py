"""The full-resolution detector head (``llfe-fast-fr``): network, loss, training, shipped model."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

from tests.test_training_stage1 import write_tree

if TYPE_CHECKING:
    from models.runtime import LLFEModel

torch = pytest.importorskip("torch")
F = torch.nn.functional
CHECKPOINTS = Path(__file__).resolve().parents[1] / "lab" / "training" / "checkpoints"
STAGE2 = CHECKPOINTS / "llfe-fast-stage2.pt"


def _fast_checkpoint(path: Path, seed: int = 0) -> dict[str, object]:
    from lab.training.network import build

    torch.manual_seed(seed)
    net = build("llfe-fast")
    for m in net.modules():  # non-trivial BatchNorm statistics, so eval mode matters
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    state = {"model": net.state_dict(), "net": "llfe-fast"}
    torch.save(state, path)
    return state


def test_untrained_head_is_the_upsampled_paper_detector(tmp_path: Path) -> None:
    """Built on a llfe-fast checkpoint, the head starts at zero: descriptors are the base
    model's, the heatmap is sigmoid of its bilinearly upsampled logit, at every size."""
    from lab.training.fine_head import build_from
    from lab.training.network import build

    state = _fast_checkpoint(tmp_path / "base.pt")
    base = build("llfe-fast")
    base.load_state_dict(state["model"])  # type: ignore[arg-type]
    base.eval()
    fr = build_from(tmp_path / "base.pt", "llfe-fast-fr", torch.device("cpu")).eval()
    for h, w in ((64, 80), (50, 66)):
        x = torch.rand(1, 1, h, w)
        with torch.no_grad():
            d0, _ = base(x)
            d1, s1 = fr(x)
            feat = base.backbone((x - 0.5) / 0.25)
            logit = F.interpolate(base.detector(feat * feat), size=(h, w), mode="bilinear",
                                  align_corners=False)
        assert s1.shape == (1, 1, h, w)
        torch.testing.assert_close(d1, d0)
        torch.testing.assert_close(s1, torch.sigmoid(logit))


def test_build_from_rejects_what_does_not_fit(tmp_path: Path) -> None:
    from lab.training.fine_head import build_from
    from lab.training.network import build

    _fast_checkpoint(tmp_path / "base.pt")
    with pytest.raises(ValueError, match="no fine detector head"):
        build_from(tmp_path / "base.pt", "llfe-fast", torch.device("cpu"))
    torch.save({"model": build("llfe-ref").state_dict(), "net": "llfe-ref"}, tmp_path / "r.pt")
    with pytest.raises(ValueError, match="same backbone"):
        build_from(tmp_path / "r.pt", "llfe-fast-fr", torch.device("cpu"))


def _peaks(points: list[tuple[float, float]], size: int = 48) -> torch.Tensor:
    """(1, 1, S, S) heatmap of Gaussian blobs (σ 1 px) at (x, y) pixel-centre positions."""
    axis = torch.arange(size, dtype=torch.float32)
    ys, xs = torch.meshgrid(axis, axis, indexing="ij")
    s = torch.zeros(size, size)
    for x, y in points:
        s = torch.maximum(s, torch.exp(-((xs - x) ** 2 + (ys - y) ** 2) / 2.0))
    return s[None, None]


def _shift_field(dx: float, size: int = 48) -> tuple[torch.Tensor, torch.Tensor]:
    axis = torch.arange(size, dtype=torch.float32)
    ys, xs = torch.meshgrid(axis, axis, indexing="ij")
    corr = torch.stack([xs + dx, ys], dim=-1)[None]
    return corr, torch.ones(1, size, size, dtype=torch.bool)


def test_peak_reprojection_loss_measures_independent_detections() -> None:
    from lab.training.losses import peak_reprojection_loss

    pts = [(12.0, 12.0), (30.0, 14.0), (20.0, 32.0)]
    corr, valid = _shift_field(0.0)
    loss, miss = peak_reprojection_loss(_peaks(pts), _peaks(pts), corr, valid)
    assert float(loss.detach()) == pytest.approx(0.01, abs=1e-3)  # the Charbonnier floor
    assert miss == 0.0
    moved = [(x + 0.6, y) for x, y in pts]  # detected 0.6 px off where the truth says 0
    s2 = _peaks(moved).requires_grad_(True)
    loss, miss = peak_reprojection_loss(_peaks(pts), s2, corr, valid)
    assert float(loss.detach()) == pytest.approx(0.66, abs=0.05) and miss == 0.0
    loss.backward()
    assert s2.grad is not None and float(s2.grad.abs().sum()) > 0
    corr6, _ = _shift_field(0.6)  # ... and 0 px off when the truth is that shift
    loss, _ = peak_reprojection_loss(_peaks(pts), _peaks(moved), corr6, valid)
    assert float(loss) < 0.1
    far = [(x + 6.0, y) for x, y in pts]  # no detection within the NMS radius: a miss
    loss, miss = peak_reprojection_loss(_peaks(pts), _peaks(far), corr, valid)
    assert miss == 1.0 and float(loss) == 0.0


def test_train_head_changes_only_the_head_then_exports(tmp_path: Path) -> None:
    from lab.cli import main
    from models.runtime import load_model

    data, out = tmp_path / "train", tmp_path / "run"
    write_tree(data)
    base = _fast_checkpoint(tmp_path / "base.pt")
    common = ["train", "head", "--from", str(tmp_path / "base.pt"), "--data", str(data),
              "--out", str(out), "--crop", "48", "--batch-pairs", "2"]
    import json

    assert main([*common, "--steps", "2", "--max-tilt-deg", "50", "--tilt-power", "3"]) == 0
    config = json.loads((out / "config.json").read_text())  # the run records its tilt
    assert (config["max_tilt_deg"], config["tilt_power"]) == (50.0, 3.0)
    assert main([*common, "--steps", "3", "--resume", "--max-tilt-deg", "50",
                 "--tilt-power", "3"]) == 0

    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3]
    assert all(np.isfinite(r["reproj_px"]) and 0 <= r["miss"] <= 1 for r in log)
    state = torch.load(out / "checkpoint.pt", weights_only=False)
    assert state["net"] == "llfe-fast-fr"
    trained = state["model"]
    for key, value in base["model"].items():  # type: ignore[attr-defined]
        torch.testing.assert_close(trained[key], value, msg=key)
    assert float(trained["fine.c3.weight"].abs().sum()) > 0  # started at zero, moved
    onnx = tmp_path / "fr.onnx"
    assert main(["export", str(out / "checkpoint.pt"), "--out", str(onnx)]) == 0
    feats = load_model(str(onnx)).extract((np.random.default_rng(0).random((64, 80)) * 255
                                           ).astype(np.uint8))
    assert feats.descriptors.shape[1] == 128 and len(feats) > 0


@pytest.mark.parametrize("extra, message", [
    (["--steps", "0"], "--steps and --batch-pairs must be >= 1"),
    (["--crop", "16"], "--crop must be >= 32 px"),
    (["--from", "missing.pt"], "is not a file"),
    (["--max-tilt-deg", "85"], "--max-tilt-deg must be in 0..80"),
    (["--tilt-power", "0"], "--tilt-power must be > 0"),
])
def test_train_head_rejects_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                          extra: list[str], message: str) -> None:
    from lab.cli import main

    data = tmp_path / "train"
    write_tree(data)
    _fast_checkpoint(tmp_path / "base.pt")
    args = ["train", "head", "--from", str(tmp_path / "base.pt"), "--data", str(data),
            "--out", str(tmp_path / "o"), *extra]
    if "--from" in extra:
        args = [a for i, a in enumerate(args) if i not in (2, 3)]
    assert main(args) == 2
    assert message in capsys.readouterr().err


def test_train_head_rejects_a_checkpoint_of_another_backbone(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from lab.cli import main
    from lab.training.network import build

    data = tmp_path / "train"
    write_tree(data)
    torch.save({"model": build("llfe-ref").state_dict(), "net": "llfe-ref"}, tmp_path / "r.pt")
    assert main(["train", "head", "--from", str(tmp_path / "r.pt"), "--data", str(data),
                 "--out", str(tmp_path / "o"), "--steps", "1"]) == 2
    assert "same backbone" in capsys.readouterr().err


def _shipped(name: str) -> LLFEModel:
    from models.registry import MODELS
    from models.runtime import load_model

    if name not in MODELS or not MODELS[name].path.exists():
        pytest.skip(f"{name} weights not shipped")
    return load_model(name)


def test_shipped_head_keeps_the_base_descriptors() -> None:
    """llfe-fast-fr was trained on top of the frozen llfe-fast: same dense descriptors."""
    fr, base = _shipped("llfe-fast-fr"), _shipped("llfe-fast")
    img = np.random.default_rng(1).random((96, 128)).astype(np.float32)
    d_fr, h_fr = fr.dense(img)
    d_base, h_base = base.dense(img)
    np.testing.assert_allclose(d_fr, d_base, atol=1e-5)
    assert h_fr.shape == h_base.shape == img.shape


def test_shipped_head_places_keypoints_better_on_real_held_out_pairs(shared_data: Path) -> None:
    """Held-out NAIP pairs under known homographies, features alone: the head's keypoints
    match within 1 px more often than the base model's (docs/BENCHMARKS.md)."""
    from lab.training.evaluate import eval_pairs, score_pair
    from models.homography import HomographyConfig

    models = {"fr": _shipped("llfe-fast-fr"), "base": _shipped("llfe-fast")}
    mma1: dict[str, list[float]] = {name: [] for name in models}
    pairs = [p for p in eval_pairs(shared_data, 8) if p.suite == "naip-rgb"]
    assert len(pairs) == 8
    for p in pairs:
        for name, m in models.items():
            f1, f2 = m.extract(p.img1, max_keypoints=1024), m.extract(p.img2, max_keypoints=1024)
            mma1[name].append(score_pair(f1, f2, p.H, 256, HomographyConfig()).mma[0])
    assert np.mean(mma1["fr"]) > np.mean(mma1["base"]) + 0.08, mma1
