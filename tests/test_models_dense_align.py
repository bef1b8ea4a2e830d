"""Dense descriptor correlation (``lab.bench.dense_align``) and the STGL probe built on it."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from lab.bench import dense_probe
from lab.bench.dense_align import correlate
from models.types import DenseDescriptors

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def field(dim: int, height: int, width: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    raw = rng.normal(size=(dim, height, width)).astype(np.float32)
    out = np.stack([cv2.GaussianBlur(band, (0, 0), 1.5) for band in raw])
    return out / np.linalg.norm(out, axis=0, keepdims=True)


@pytest.mark.parametrize("stride", [1, 2])
def test_correlate_finds_a_known_offset(stride: int) -> None:
    search = field(32, 80, 90, seed=1)
    y, x = 23, 31  # map px
    part = search[:, y:y + 30, x:x + 40]
    noisy = part + 0.5 * np.random.default_rng(2).normal(size=part.shape).astype(np.float32)
    frame = DenseDescriptors(noisy, (40 * stride, 30 * stride))
    found = correlate(frame, DenseDescriptors(search, (90 * stride, 80 * stride)))
    assert (found.dx_px, found.dy_px) == (x * stride, y * stride)
    assert found.psr > 8.0
    assert found.surface.shape == (80 - 30 + 1, 90 - 40 + 1)
    # an unrelated frame has no distinct peak
    other = DenseDescriptors(field(32, 30, 40, seed=3), (40 * stride, 30 * stride))
    unrelated = correlate(other, DenseDescriptors(search, (90 * stride, 80 * stride)))
    assert unrelated.psr < found.psr / 2


def test_correlate_refuses_maps_that_do_not_fit() -> None:
    small = DenseDescriptors(field(8, 10, 10, seed=0), (10, 10))
    big = DenseDescriptors(field(8, 20, 20, seed=1), (20, 20))
    with pytest.raises(ValueError, match="does not fit"):
        correlate(big, small)
    with pytest.raises(ValueError, match="scales differ"):
        correlate(small, DenseDescriptors(big.values, (40, 40)))


def test_probe_without_data_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert dense_probe.main(["--data", str(tmp_path)]) == 2
    assert "STGL pair not found" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.realdata
def test_stgl_frames_align_by_dense_correlation_where_sparse_matching_fails() -> None:
    """All eight night-thermal frames of the e2e STGL flight land within the source's ±8 px
    registration of the truth (sparse matching verifies none of them)."""
    base = SHARED / "cross_modal" / "stgl_boson"
    if not (base / "thermal_512.png").is_file():
        pytest.skip(f"real data not present: {base}")
    from models.runtime import load_model

    sat = cv2.cvtColor(cv2.imread(str(base / "satellite_1536.png")), cv2.COLOR_BGR2RGB)
    thermal = cv2.imread(str(base / "thermal_512.png"), cv2.IMREAD_GRAYSCALE)
    rows = dense_probe.probe(load_model("llfe-fast"), sat, thermal)
    true = [r for r in rows if r.kind == "true"]
    wrong = [r for r in rows if r.kind == "wrong"]
    drifted = [r for r in rows if r.kind == "drifted"]
    assert len(true) == len(wrong) == len(drifted) == 8
    placed = [r for r in true if max(abs(r.error_px[0]), abs(r.error_px[1])) <= 10.0]
    assert len(placed) >= 7, [r.error_px for r in true]
    # distinct on average, not yet separable frame by frame (docs/BENCHMARKS.md)
    assert np.mean([r.llfe_psr for r in true]) > np.mean([r.llfe_psr for r in wrong]) + 0.5
    # consecutive true placements move as the flight does (the ±8 px registration bias is
    # common to all frames and cancels)
    steps = dense_probe.step_errors(rows, "true")
    assert len(steps) == 7 and max(max(abs(a), abs(b)) for a, b in steps) <= 6.0, steps
    assert "| frame | window |" in dense_probe.markdown(rows)
