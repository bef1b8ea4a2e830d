"""Benchmark datasets: the bring-your-own format and the real ground-truth conventions."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from lab.bench import geometry as geo
from lab.bench.datasets import (
    BenchDataError,
    custom_pairs,
    dataset_pairs,
    load_pair,
    load_split,
    split_pairs,
)
from tests.test_bench_helpers import SHARED_DATA, write_pairs


def test_custom_folder_roundtrip(tmp_path: Path) -> None:
    folder = write_pairs(tmp_path / "mine")
    pairset = custom_pairs(folder)
    assert [p.pair_id for p in pairset.pairs] == ["custom/s0", "custom/s1"]
    pair = load_pair(pairset.pairs[0])
    assert pair.frame_size == (200, 200) and pair.ref_size == (320, 320)
    np.testing.assert_allclose(pair.spec.h, geo.translation(40, 60))


def test_custom_opencv_convention_is_converted(tmp_path: Path) -> None:
    folder = write_pairs(tmp_path / "mine", n_scenes=1)
    doc = json.loads((folder / "pairs.json").read_text())
    doc["convention"] = "opencv"
    doc["pairs"][0]["H_frame_to_reference"] = [[2, 0, 0], [0, 2, 0], [0, 0, 1]]
    (folder / "pairs.json").write_text(json.dumps(doc))
    h = custom_pairs(folder).pairs[0].h
    # pixel centres: index 0 ↔ corner 0.5 is a fixed point of the ×2 map: x_c′ = 2·x_c − 0.5
    np.testing.assert_allclose(h, [[2, 0, -0.5], [0, 2, -0.5], [0, 0, 1]])


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.pop("format"), "format"),
    (lambda d: d["pairs"][0].pop("reference"), "missing 'reference'"),
    (lambda d: d["pairs"][0].update(H_frame_to_reference=[[1, 0], [0, 1]]), "3×3"),
    (lambda d: d["pairs"][0].update(H_frame_to_reference=[[0] * 3] * 3), "invertible"),
    (lambda d: d["pairs"][0].update(frame="nope.png"), "not found"),
    (lambda d: d.update(pairs=[]), "non-empty"),
    (lambda d: d.update(convention="centre"), "convention"),
])
def test_custom_bad_ground_truth_is_a_clear_error(tmp_path: Path, mutate, message) -> None:
    folder = write_pairs(tmp_path / "mine", n_scenes=1)
    doc = json.loads((folder / "pairs.json").read_text())
    mutate(doc)
    (folder / "pairs.json").write_text(json.dumps(doc))
    with pytest.raises(BenchDataError, match=message):
        custom_pairs(folder)


def test_custom_missing_folder_or_file(tmp_path: Path) -> None:
    with pytest.raises(BenchDataError, match="not found"):
        custom_pairs(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BenchDataError, match=r"pairs\.json"):
        custom_pairs(tmp_path / "empty")
    (tmp_path / "empty" / "pairs.json").write_text("{not json")
    with pytest.raises(BenchDataError, match="invalid JSON"):
        custom_pairs(tmp_path / "empty")


def test_split_is_declared_and_disjoint() -> None:
    split = load_split()
    assert split["train"]["srif_optical_infrared"]["pairs"] == [1, 60]
    assert split["test"]["srif_optical_infrared"]["pairs"] == [61, 100]
    assert set(split["train"]["nirvis_rs"]["scenes"]).isdisjoint(
        split["test"]["nirvis_rs"]["scenes"])


def test_missing_datasets_are_reported_not_fatal(tmp_path: Path) -> None:
    (tmp_path / "cross_modal").mkdir()
    pairset = split_pairs(tmp_path, "test")
    assert pairset.pairs == ()
    assert any("stgl_boson" in m for m in pairset.missing)
    with pytest.raises(BenchDataError, match="unknown dataset"):
        split_pairs(tmp_path, "test", ["stgl"])


def _real() -> Path:
    if not (SHARED_DATA / "cross_modal").is_dir():
        pytest.skip(f"real data not present: {SHARED_DATA}")
    return SHARED_DATA


def _gradient_ncc(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    def grad(x: np.ndarray) -> np.ndarray:
        x = cv2.GaussianBlur(x.astype(np.float32), (0, 0), 1.5)
        return np.hypot(cv2.Sobel(x, cv2.CV_32F, 1, 0), cv2.Sobel(x, cv2.CV_32F, 0, 1))

    ga, gb = grad(a)[mask], grad(b)[mask]
    ga, gb = ga - ga.mean(), gb - gb.mean()
    return float((ga * gb).sum() / np.sqrt((ga * ga).sum() * (gb * gb).sum()))


@pytest.mark.parametrize("pair", [61, 62, 99])
def test_srif_ground_truth_matches_the_black_borders(pair: int) -> None:
    """SRIF infrared frames are warped optical-grid images with black borders: the footprint
    the ground truth predicts (frame ∩ H⁻¹(reference)) must be the non-black region — a
    modality-independent check of direction and pixel convention."""
    spec = dataset_pairs(_real(), "srif_optical_infrared", {"pairs": [pair, pair]})[0]
    loaded = load_pair(spec)
    data = cv2.cvtColor(loaded.frame, cv2.COLOR_RGB2GRAY) > 12
    data = cv2.morphologyEx(data.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3))) > 0

    def mask_iou(h: np.ndarray) -> float:
        poly = geo.overlap_polygon(loaded.frame_size, loaded.ref_size, h)
        m = geo.rasterize(poly, loaded.frame_size)
        return float((m & data).sum() / (m | data).sum())

    right = mask_iou(spec.h)
    assert right > 0.95
    assert right > mask_iou(geo.inv(spec.h)) + 0.04  # the other direction
    assert right > mask_iou(geo.translation(2, 0) @ spec.h)  # 2 px off


@pytest.mark.parametrize("dataset, selection", [
    ("nirvis_rs", {"scenes": ["Coast"]}),
    ("stgl_boson", {}),
    ("landsat8_tir", {}),
])
def test_real_ground_truth_direction(dataset: str, selection: dict) -> None:
    """The reference warped by H⁻¹ onto the frame must align better than by the
    (wrong-direction) H: a check of each source's convention."""
    pair = load_pair(dataset_pairs(_real(), dataset, selection)[0])
    grey = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) if im.ndim == 3 else im
            for im in (pair.frame, pair.reference)]
    frame = grey[0].astype(np.float32)
    ref = grey[1].astype(np.float32)
    size = pair.frame_size
    right = geo.warp(ref, geo.inv(pair.spec.h), size)
    mask = geo.rasterize(pair.footprint, size, erode_px=3)
    if dataset in ("stgl_boson", "landsat8_tir"):  # translations: compare with a 10 px offset
        wrong = geo.warp(ref, geo.inv(geo.translation(-10, -10) @ pair.spec.h), size)
    else:
        wrong = geo.warp(ref, pair.spec.h, size)
    assert _gradient_ncc(right, frame, mask) > _gradient_ncc(wrong, frame, mask)
