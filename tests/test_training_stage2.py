"""Stage 2 (Algorithm 2): geometric verification, pseudo-labels, split, and a tiny real run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("pycolmap")

from lab.training import stage2
from lab.training.data import (
    HOLDOUT_CITIES,
    SRIF_HOLDOUT,
    STAGE2_WEIGHTS,
    PairConfig,
    PairSampler,
    PseudoPair,
    TrainingImages,
    make_pair,
    synthetic_view,
)

REPO = Path(__file__).resolve().parents[1]
H_TRUE = np.array([[0.9, -0.2, 30.0], [0.25, 0.95, -12.0], [2e-4, -1e-4, 1.0]])


def project(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    q = np.c_[pts, np.ones(len(pts))] @ h.T
    return q[:, :2] / q[:, 2:]


def correspondences(n: int, outliers: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    ref = rng.uniform(0, 400, (n, 2))
    frame = project(H_TRUE, ref) + rng.normal(0, 0.5, (n, 2))
    frame[:outliers] = rng.uniform(0, 400, (outliers, 2))
    return ref, frame


def test_verify_accepts_a_true_homography_among_outliers() -> None:
    ref, frame = correspondences(200, 80)
    v = stage2.verify(ref, frame, stage2.VerifyConfig())
    assert v.accepted, v.reason
    assert v.inliers >= 110
    assert v.epipolar_agreement >= 0.8
    grid = np.array([[0, 0], [400, 0], [400, 400], [0, 400.0]])
    assert v.h_ref_to_frame is not None
    assert np.abs(project(v.h_ref_to_frame, grid) - project(H_TRUE, grid)).max() < 2.0


def test_verify_rejects_random_matches() -> None:
    rng = np.random.default_rng(1)
    v = stage2.verify(rng.uniform(0, 400, (300, 2)), rng.uniform(0, 400, (300, 2)),
                      stage2.VerifyConfig())
    assert not v.accepted
    assert v.h_ref_to_frame is None and v.reason


def test_verify_rejects_too_few_matches() -> None:
    ref, frame = correspondences(10, 0)
    v = stage2.verify(ref, frame, stage2.VerifyConfig(min_inliers=20))
    assert not v.accepted and "matches" in v.reason


@pytest.mark.parametrize(("h", "word"), [
    (np.diag([1.0, -1.0, 1.0]), "flips"),
    (np.diag([8.0, 8.0, 1.0]), "scale"),
    (np.diag([3.0, 1.0, 1.0]), "anisotropy"),
    (np.full((3, 3), np.nan), "non-finite"),
])
def test_homography_sanity_bounds(h: np.ndarray, word: str) -> None:
    assert word in stage2.homography_sane(h, stage2.VerifyConfig())
    assert stage2.homography_sane(H_TRUE, stage2.VerifyConfig()) == ""


def test_rotate_maps_points_with_its_homography() -> None:
    img = np.zeros((60, 100), np.float32)
    img[10, 70] = 1.0  # pixel centre (70.5, 10.5) in the corner convention
    for deg in (90.0, 37.0, 180.0):
        out, mask, m = stage2.rotate(img, None, deg)
        peak = np.unravel_index(np.argmax(out), out.shape)
        expected = project(m, np.array([[70.5, 10.5]]))[0]
        assert abs(peak[1] + 0.5 - expected[0]) <= 1.0 and abs(peak[0] + 0.5 - expected[1]) <= 1.0
        assert mask.sum() == pytest.approx(60 * 100, rel=0.05)


def test_label_precision_is_one_for_the_true_homography_and_zero_far_off() -> None:
    ref, frame = correspondences(100, 0)
    v = stage2.verify(ref, frame, stage2.VerifyConfig())
    ps, pd = stage2.label_precision(v, H_TRUE, (400, 400), (400, 400))
    assert ps > 0.95 and pd > 0.95
    shifted = np.array([[1, 0, 20.0], [0, 1, 0], [0, 0, 1]]) @ H_TRUE
    ps, pd = stage2.label_precision(v, shifted, (400, 400), (400, 400))
    assert ps < 0.05 and pd < 0.05


def test_corner_to_centre_shifts_by_half_a_pixel() -> None:
    t = np.array([[1, 0, 5.0], [0, 1, 7.0], [0, 0, 1]])
    assert np.allclose(stage2.corner_to_centre(t), t)  # translations commute
    s = np.diag([2.0, 2.0, 1.0])
    c = stage2.corner_to_centre(s)  # x_c = x_i + 0.5 → x_i' = 2 x_i + 0.5
    assert np.allclose(project(c, np.array([[0.0, 0.0]])), [[0.5, 0.5]])


def test_split_file_agrees_with_the_benchmark_split_and_the_holdouts() -> None:
    split = stage2.load_split()
    bench = json.loads((REPO / "lab" / "bench" / "splits.json").read_text())
    assert split["pseudo_labelled"] == bench["train"]
    test = bench["test"]
    srif_train, srif_test = split["pseudo_labelled"]["srif_optical_infrared"]["pairs"], \
        test["srif_optical_infrared"]["pairs"]
    assert srif_train[1] < srif_test[0]
    assert not set(split["pseudo_labelled"]["nirvis_rs"]["scenes"]) & set(
        test["nirvis_rs"]["scenes"])
    ss = split["self_supervised"]
    assert tuple(ss["naip_ca"]["exclude_cities"]) == HOLDOUT_CITIES
    first, last = ss["srif_nighttime_vis_thermal"]["exclude_pairs"]
    assert range(first, last + 1) == SRIF_HOLDOUT


def _images(pseudo: list[PseudoPair]) -> TrainingImages:
    rng = np.random.default_rng(0)
    naip = [[rng.integers(0, 255, (200, 200, 4), dtype=np.uint8)]]
    thermal = [rng.integers(0, 255, (180, 220), dtype=np.uint8)]
    return TrainingImages(naip, thermal, [], pseudo)


def test_pseudo_pairs_respect_the_frame_data_mask() -> None:
    # A's value encodes its column, so img1 (a crop of A) tells each pixel's column in A = B
    a = np.tile(np.arange(128) / 127, (128, 1)).astype(np.float32)
    valid = np.ones((128, 128), bool)
    valid[:, 64:] = False  # B has no data right of column 64
    cfg = PairConfig(size=64, max_tilt_deg=0, max_rotation_deg=0, scale_range=(1.0, 1.0))
    hits = 0
    for seed in range(8):
        pair = make_pair(a, a, np.eye(3), np.random.default_rng(seed), cfg, valid)
        column_in_b = pair.img1 * 127
        assert not np.any(pair.valid & (column_in_b >= 65.0))
        hits += int(np.any(pair.valid & (column_in_b < 63.0)))
    assert hits > 0


def test_stage2_sampler_draws_pseudo_and_synthetic_pairs() -> None:
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (200, 200)).astype(np.float32)
    images = _images([PseudoPair("p1", a, a, np.eye(3), None)])
    sampler = PairSampler(images, PairConfig(size=64, weights=dict(STAGE2_WEIGHTS)), seed=0)
    assert "pseudo" in sampler.kinds and "hit_synthetic" in sampler.kinds
    kinds = {sampler.sample(i)[0] for i in range(60)}
    assert {"pseudo", "hit_synthetic"} <= kinds
    view = synthetic_view(a, rng)
    assert view.shape == a.shape and view.dtype == np.float32
    assert float(view.min()) >= 0.0 and float(view.max()) <= 1.0


def test_stage1_stream_has_no_stage2_kinds() -> None:
    sampler = PairSampler(_images([]), PairConfig(size=64), seed=0)
    assert "pseudo" not in sampler.kinds and "hit_synthetic" not in sampler.kinds


def test_markdown_lists_every_iteration() -> None:
    rec = {"pairs": 3, "accepted": 1, "inliers_median": 40.0, "precision_matches": 0.9,
           "precision_dense": 1.0, "correct_labels": 1}
    md = stage2.markdown({"iterations": [
        {"iteration": 1, "labelled_with": "iter0.onnx", "labels": {"all": rec}},
        {"iteration": 2, "labelled_with": "iter1.onnx", "labels": {"all": rec}}]})
    assert "| 1 | iter0.onnx | all | 1/3 |" in md and "| 2 | iter1.onnx |" in md


@pytest.mark.slow
def test_tiny_real_stage2_run_and_resume(shared_data: Path, tmp_path: Path) -> None:
    start = REPO / "lab" / "training" / "checkpoints" / "llfe-fast-stage1.pt"
    if not (shared_data / "cross_modal").is_dir() or not (shared_data / "train").is_dir():
        pytest.skip(f"real data absent under {shared_data}")
    cfg = stage2.Stage2Config(iterations=1, steps_per_iteration=2, batch_pairs=1, crop_px=64,
                              max_pairs=2,
                              verify=stage2.VerifyConfig(rotations_deg=(0.0,)))
    out = tmp_path / "s2"
    small = _images([])  # the self-supervised sources: a small synthetic set, not all NAIP
    last = stage2.run(shared_data, start, out, cfg, progress=False, images=small)
    assert last == out / "iter1" / "checkpoint.pt" and last.is_file()
    assert (out / "iter0.onnx").is_file() and (out / "iter1.onnx").is_file()
    summary = json.loads((out / "summary.json").read_text())
    labels = summary["iterations"][0]["labels"]
    assert labels["all"]["pairs"] == 4  # 2 SRIF + 2 NIR-VIS City
    assert labels["nirvis_rs"]["accepted"] >= 1  # the stage-1 model matches VIS↔NIR
    assert labels["nirvis_rs"]["precision_dense"] > 0.8
    mtime = last.stat().st_mtime
    stage2.run(shared_data, start, out, cfg, progress=False, images=small)  # done: not redone
    assert last.stat().st_mtime == mtime


def _bench_json(path: Path, f1s: dict[str, float]) -> Path:
    rows = [{"method": m, "budget": b, "dataset": d, "viewpoint": v, "f1": f}
            for m, f in f1s.items() for b in (2048, 6144) for v in (0.0, 30.0, 45.0)
            for d in ("all", "nirvis_rs")]
    path.write_text(json.dumps({"benchmark": "matching", "split": "test", "rows": rows}))
    return path


def test_report_table_and_best_iteration(tmp_path: Path) -> None:
    from lab.training import report

    a = _bench_json(tmp_path / "a.json", {"llfe:iter0": 0.30, "llfe:iter1": 0.40, "sift": 0.9})
    b = _bench_json(tmp_path / "b.json", {"llfe:iter2": 0.35, "llfe:iter1": 0.0})
    rows = report.load_rows([a, b])
    assert report.best_iteration(rows) == ("llfe:iter1", pytest.approx(0.40))  # first file wins
    md = report.table(rows)
    lines = md.splitlines()
    assert [ln.split(" | ")[0] for ln in lines[2:]] == ["| llfe:iter0", "| llfe:iter1",
                                                       "| llfe:iter2", "| sift"]
    assert "0.40/0.40/0.40" in lines[3]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"benchmark": "localization", "split": "test", "rows": []}))
    assert report.main([str(bad)]) == 2
    assert report.main([str(a)]) == 0
