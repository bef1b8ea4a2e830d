"""Training packs (``irfix-lab train pack``), stage-1 worker processes and the device entry point,
on the tiny synthetic data tree of ``test_training_stage1``."""

import json
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("torch")

from lab.training.data import PseudoPair, load_images
from lab.training.pack import PackError, load_pack, load_sources, read_manifest, write_pack
from models.preprocess import to_grey
from tests.test_training_stage1 import write_tree


def pseudo_pair() -> PseudoPair:
    rng = np.random.default_rng(1)
    a = cv2.GaussianBlur(rng.random((64, 80), dtype=np.float32), (0, 0), 2)
    a = (a - a.min()) / (a.max() - a.min())
    valid = np.zeros((64, 80), bool)
    valid[5:60, 3:70] = True
    h = np.array([[1.0, 0.02, 3.0], [-0.01, 1.0, -2.0], [0.0, 0.0, 1.0]])
    return PseudoPair("nirvis_rs/City 1", a, 1 - a, h, valid)


def test_pack_round_trip(tmp_path: Path) -> None:
    root = tmp_path / "train"
    write_tree(root)
    report = write_pack(root, tmp_path / "p.zip", pseudo=[pseudo_pair()])
    assert (report.naip_grounds, report.naip_tiles, report.thermal_frames,
            report.srif_pairs, report.pseudo_pairs) == (1, 2, 1, 1, 1)
    assert report.dropped == {"naip_grounds": 0, "thermal_frames": 0}
    packed, direct = load_pack(report.path), load_images(root)
    assert load_sources(report.path).naip[0][0].shape == (96, 96, 4)  # packs and folders
    for got, want in zip(packed.naip[0], direct.naip[0], strict=True):
        assert got.shape == want.shape == (96, 96, 4)
        # JPEG quality 90 (chroma subsampled): close in what training uses, grey and NIR
        # (≈1 grey level on real NAIP tiles; this synthetic tile is mostly noise)
        assert np.abs(to_grey(got) - to_grey(want)).mean() < 3.0
        assert np.abs(got[..., 3].astype(int) - want[..., 3]).mean() < 4.0
    np.testing.assert_array_equal(packed.thermal[0], direct.thermal[0])  # stored as is
    np.testing.assert_array_equal(packed.srif[0][0], direct.srif[0][0])
    np.testing.assert_array_equal(packed.srif[0][2], direct.srif[0][2])
    (p,) = packed.pseudo
    want = pseudo_pair()
    assert p.pair_id == want.pair_id and p.b_valid is not None
    np.testing.assert_array_equal(p.b_valid, want.b_valid)
    np.testing.assert_allclose(p.a_to_b, want.a_to_b)
    assert np.abs(p.a - want.a).mean() < 0.02 and np.abs(p.b - want.b).mean() < 0.02
    with zipfile.ZipFile(report.path) as zf:  # ordinary image files inside
        assert {"naip", "thermal", "srif", "pseudo"} <= {n.split("/")[0] for n in zf.namelist()}


def test_pack_budget_and_errors(tmp_path: Path) -> None:
    root = tmp_path / "train"
    write_tree(root)
    srif_mib = sum(f.stat().st_size for f in (root / "srif_nighttime_vis_thermal").glob("*.jpg"))
    small = write_pack(root, tmp_path / "s.zip", max_mib=(srif_mib + 2000) / 2**20)
    assert small.naip_grounds == 0 and small.dropped["naip_grounds"] == 1
    assert read_manifest(small.path)["dropped"] == small.dropped
    with pytest.raises(PackError, match="SRIF"):
        write_pack(root, tmp_path / "none.zip", max_mib=1e-4)
    assert not (tmp_path / "none.zip").exists() and not list(tmp_path.glob("*.part"))
    with pytest.raises(PackError, match="max_mib"):
        write_pack(root, tmp_path / "x.zip", max_mib=float("nan"))
    with pytest.raises(PackError, match="no training sources"):
        write_pack(tmp_path / "empty", tmp_path / "x.zip")
    bogus = tmp_path / "bogus.zip"
    with zipfile.ZipFile(bogus, "w") as zf:
        zf.writestr("manifest.json", json.dumps({"format": "other/9"}))
    with pytest.raises(PackError, match="other/9"):
        load_pack(bogus)
    (tmp_path / "text.zip").write_text("not a zip")
    with pytest.raises(PackError, match=r"text\.zip"):
        read_manifest(tmp_path / "text.zip")
    with pytest.raises(ValueError, match="held-out"):
        load_sources(small.path, holdout=True)


def test_workers_give_the_same_batches(tmp_path: Path) -> None:
    from lab.training.stage1 import TrainConfig, train

    root = tmp_path / "train"
    write_tree(root)
    losses = []
    for workers in (0, 1):
        out = tmp_path / f"run{workers}"
        cfg = TrainConfig(steps=3, batch_pairs=2, crop_px=48, workers=workers)
        train(root, out, cfg, progress=False)
        losses.append([json.loads(r)["loss"] for r in
                       (out / "train_log.jsonl").read_text().splitlines()])
    assert len(losses[0]) == 3
    np.testing.assert_allclose(losses[0], losses[1], rtol=1e-5)


def test_cli_pack_and_train_from_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from lab.cli import main

    root = tmp_path / "train"
    write_tree(root)
    pack = tmp_path / "pack.zip"
    assert main(["train", "pack", "--data", str(root), "--out", str(pack)]) == 0
    assert "1 NAIP grounds" in capsys.readouterr().out
    common = ["train", "stage1", "--data", str(pack), "--crop", "48", "--batch-pairs", "2",
              "--steps", "2"]
    assert main([*common, "--out", str(tmp_path / "r1")]) == 0
    capsys.readouterr()
    assert main([*common, "--out", str(tmp_path / "r2"), "--mix", "stage2"]) == 2
    assert "pseudo-labelled" in capsys.readouterr().err
    assert main([*common, "--out", str(tmp_path / "r3"), "--init", str(tmp_path / "no.pt")]) == 2
    assert "--init" in capsys.readouterr().err
    assert main([*common, "--out", str(tmp_path / "r4"), "--init",
                 str(tmp_path / "r1" / "checkpoint.pt"), "--workers", "1"]) == 0
    assert main(["train", "pack", "--data", str(root), "--out", str(tmp_path / "q.zip"),
                 "--pseudo-labels", str(tmp_path / "none.json")]) == 2
    assert "--pseudo-labels" in capsys.readouterr().err


def test_device_entry_point(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from lab.training.device import main

    root = tmp_path / "train"
    write_tree(root)
    pack = write_pack(root, tmp_path / "pack.zip", pseudo=[pseudo_pair()]).path
    out = tmp_path / "run"
    assert main(["--pack", str(pack), "--out", str(out), "--steps", "2", "--batch-pairs", "2",
                 "--crop", "48", "--workers", "0", "--device", "cpu"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 2 and summary["config"]["mix"] == "stage2"
    assert summary["onnx"]["max_abs_diff_descriptors"] < 1e-2
    assert {p.name for p in out.iterdir()} == {"checkpoint.pt", "config.json", "llfe.onnx",
                                               "summary.json", "train_log.jsonl"}
    assert main(["--pack", str(root), "--out", str(out)]) == 2
    assert "not a training pack" in capsys.readouterr().err
