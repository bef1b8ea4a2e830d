"""`irfix-lab train stage1` on a tiny synthetic data tree: runs, checkpoints, resumes."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("torch")


def write_tree(root: Path) -> None:
    import rasterio
    from rasterio.transform import from_origin

    rng = np.random.default_rng(0)
    (root / "naip_ca").mkdir(parents=True)
    base = cv2.GaussianBlur(rng.random((96, 96, 4), dtype=np.float32), (0, 0), 2)
    for year in (2016, 2020):
        data = (np.clip(base + rng.normal(0, 0.02, base.shape), 0, 1) * 255).astype(np.uint8)
        with rasterio.open(root / "naip_ca" / f"town_{year}_0.tif", "w", driver="GTiff",
                           width=96, height=96, count=4, dtype="uint8", crs="EPSG:26910",
                           transform=from_origin(500000, 4000000, 0.6, 0.6)) as dst:
            dst.write(np.transpose(data, (2, 0, 1)))
    (root / "hit_uav_thermal").mkdir()
    cv2.imwrite(str(root / "hit_uav_thermal" / "0_100_90_0_00001.jpg"),
                (base[:, :, 0] * 255).astype(np.uint8))
    srif = root / "srif_nighttime_vis_thermal"
    srif.mkdir()
    cv2.imwrite(str(srif / "pair1_1.jpg"), (base[:, :, :3] * 255).astype(np.uint8))
    cv2.imwrite(str(srif / "pair1_2.jpg"), (255 - base[:, :, 3] * 255).astype(np.uint8))
    np.savetxt(srif / "gt_1.txt", np.array([[1, 0, 0], [0, 1, 0]], float))


def test_train_checkpoint_resume_export(tmp_path: Path) -> None:
    from lab.cli import main

    data, out = tmp_path / "train", tmp_path / "run"
    write_tree(data)
    common = ["train", "stage1", "--data", str(data), "--out", str(out), "--crop", "48",
              "--batch-pairs", "2"]
    assert main([*common, "--steps", "2"]) == 0
    assert main([*common, "--steps", "3", "--resume", "--reproj-weight", "0.25"]) == 0
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3]
    assert all(np.isfinite(r["loss"]) for r in log)
    assert ["reproj_px" in r for r in log] == [False, False, True]
    onnx = tmp_path / "m.onnx"
    assert main(["export", str(out / "checkpoint.pt"), "--out", str(onnx)]) == 0
    from models.runtime import load_model

    feats = load_model(str(onnx)).extract(np.zeros((64, 64), np.uint8) + 7)
    assert feats.descriptors.shape[1] == 128


def test_train_rejects_missing_data(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from lab.cli import main

    assert main(["train", "stage1", "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "naip_ca" in capsys.readouterr().err


def test_train_rejects_negative_reprojection_weight(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    from lab.cli import main

    data = tmp_path / "train"
    write_tree(data)
    assert main(["train", "stage1", "--data", str(data), "--out", str(tmp_path / "o"),
                 "--reproj-weight", "-1"]) == 2
    assert "--reproj-weight must be >= 0" in capsys.readouterr().err


@pytest.mark.parametrize(("flag", "value", "message"), [
    ("--max-tilt-deg", "85", "--max-tilt-deg must be in 0..80"),
    ("--max-tilt-deg", "-1", "--max-tilt-deg must be in 0..80"),
    ("--tilt-power", "0", "--tilt-power must be > 0"),
])
def test_train_rejects_bad_tilt_options(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                        flag: str, value: str, message: str) -> None:
    from lab.cli import main

    data = tmp_path / "train"
    write_tree(data)
    assert main(["train", "stage1", "--data", str(data), "--out", str(tmp_path / "o"),
                 flag, value]) == 2
    assert message in capsys.readouterr().err


def test_train_config_carries_the_tilt_into_the_pair_stream(tmp_path: Path) -> None:
    from lab.training.stage1 import TrainConfig, make_sampler

    data = tmp_path / "train"
    write_tree(data)
    cfg = TrainConfig(crop_px=48, max_tilt_deg=50.0, tilt_power=3.0)
    pairs = make_sampler(data, cfg).cfg
    assert (pairs.size, pairs.max_tilt_deg, pairs.tilt_power) == (48, 50.0, 3.0)
    assert cfg.pairs({"naip_same": 1.0}).weights == {"naip_same": 1.0}
    assert make_sampler(data, TrainConfig()).cfg.weights == cfg.pairs().weights
