"""ONNX export parity, the sha256-checking loader and shipped weights."""

from pathlib import Path

import numpy as np
import pytest

from models.errors import ModelIntegrityError, ModelNotFoundError
from models.registry import MODELS
from models.runtime import file_sha256, load_model


@pytest.fixture(scope="module")
def random_onnx(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch = pytest.importorskip("torch")
    from lab.training.export import export_onnx
    from lab.training.network import build

    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("onnx") / "rand.onnx"
    report = export_onnx(build("llfe-fast").eval(), out, check_shapes=((64, 96), (53, 71)))
    assert report.max_abs_diff_descriptors < 1e-4
    assert report.max_abs_diff_heatmap < 1e-4
    return out


def test_export_has_dynamic_size(random_onnx: Path) -> None:
    model = load_model(str(random_onnx))
    for shape in [(40, 40), (97, 131)]:
        d, h = model.dense(np.random.default_rng(0).random(shape, dtype=np.float32))
        assert h.shape == shape and d.shape[0] == 128


def test_sha256_is_checked(random_onnx: Path, tmp_path: Path) -> None:
    good = file_sha256(random_onnx)
    assert load_model(str(random_onnx), expected_sha256=good).sha256 == good
    with pytest.raises(ModelIntegrityError):
        load_model(str(random_onnx), expected_sha256="0" * 64)
    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(random_onnx.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(ModelIntegrityError):
        load_model(str(bad), expected_sha256=good)


def test_unknown_model() -> None:
    with pytest.raises(ModelNotFoundError):
        load_model("no-such-model")
    with pytest.raises(ModelNotFoundError):
        load_model("/nonexistent/model.onnx")


def test_windowed_extraction_bounds_and_consistency(random_onnx: Path) -> None:
    import cv2

    model = load_model(str(random_onnx))
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.random((900, 1000), dtype=np.float32), (0, 0), 2)
    f = model.extract(img, max_keypoints=500)
    assert len(f) == 500 and f.image_size == (1000, 900)
    assert f.xy[:, 0].max() < 1000 and f.xy[:, 1].max() < 900


@pytest.mark.parametrize("name", sorted(MODELS))
def test_shipped_weights_match_registry(name: str) -> None:
    spec = MODELS[name]
    if not spec.path.exists():
        pytest.skip(f"{name}: no weights shipped ({spec.path.name})")
    model = load_model(name)
    assert model.sha256 == spec.sha256
    img = (np.random.default_rng(0).random((64, 64)) * 255).astype(np.uint8)
    valid = np.zeros((64, 64), bool)
    valid[:, :32] = True
    f = model.extract(img, valid=valid)
    assert len(f) > 0 and f.xy[:, 0].max() < 32


@pytest.mark.parametrize("crop", [(0, 1), (1, 0), (1, 1)])
def test_odd_sides_do_not_shift_keypoints(crop: tuple[int, int]) -> None:
    """The stride-2 model on an odd-sided image: the same keypoints, at the same places, as on
    the even-sided image it was cut from (the padding keeps the 2× upsampling exact)."""
    from lab.bench.synthetic import texture

    model = load_model("llfe-fast")
    img = texture(160, 224, bands=1, seed=4)[0]
    dy, dx = crop
    cut = img[: 160 - dy, : 224 - dx]
    a = model.extract(img, max_keypoints=400)
    b = model.extract(cut, max_keypoints=400)
    assert b.image_size == (224 - dx, 160 - dy)
    inner = (a.xy[:, 0] < 180) & (a.xy[:, 1] < 130)  # away from the cut edge
    d = np.linalg.norm(a.xy[inner][:, None] - b.xy[None], axis=2)
    nearest = d.min(axis=1)
    assert (nearest < 0.02).mean() > 0.95, np.percentile(nearest, [50, 90])


def test_loading_a_model_leaves_numpy_one_blas_thread() -> None:
    """OpenBLAS threads that spin after a product would take onnxruntime's cores."""
    from threadpoolctl import threadpool_info, threadpool_limits

    with threadpool_limits(2, user_api="blas"):  # as a fresh process on 2 cores has it
        load_model("llfe-fast")
        blas = [p for p in threadpool_info() if p["user_api"] == "blas"]
        assert blas and all(p["num_threads"] == 1 for p in blas)
