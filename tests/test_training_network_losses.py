"""Network shapes and loss behaviour (torch: the 'train' extra)."""

import pytest

torch = pytest.importorskip("torch")

from lab.training import losses  # noqa: E402
from lab.training.network import CONFIGS, build, parameter_count  # noqa: E402


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("shape", [(64, 80), (67, 53)])
def test_full_resolution_outputs(name: str, shape: tuple[int, int]) -> None:
    net = build(name).eval()
    with torch.no_grad():
        d, s = net(torch.rand(2, 1, *shape))
    assert d.shape == (2, 128, *shape) and s.shape == (2, 1, *shape)
    assert torch.allclose(d.norm(dim=1), torch.ones(2, *shape), atol=1e-4)
    assert float(s.min()) >= 0.0 and float(s.max()) <= 1.0


def test_reference_size_matches_paper() -> None:
    assert 0.4e6 < parameter_count(build("llfe-ref")) < 0.6e6


def identity(b: int, h: int, w: int) -> torch.Tensor:
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32),
                            torch.arange(w, dtype=torch.float32), indexing="ij")
    return torch.stack([xs, ys], -1)[None].expand(b, -1, -1, -1).contiguous()


def test_detector_cosine_zero_for_identical_maps_and_positive_otherwise() -> None:
    s = torch.rand(2, 1, 48, 48)
    corr, valid = identity(2, 48, 48), torch.ones(2, 48, 48, dtype=torch.bool)
    assert float(losses.detector_cosine_loss(s, s, corr, valid)) < 1e-5
    shifted = torch.roll(s, 5, dims=3)
    assert float(losses.detector_cosine_loss(s, shifted, corr, valid)) > 0.05


def test_warp_follows_correspondence() -> None:
    s2 = torch.rand(1, 1, 32, 32)
    corr = identity(1, 32, 32) + torch.tensor([3.0, 0.0])
    warped = losses.warp_to_first(s2, corr)
    assert torch.allclose(warped[..., :20], s2[..., 3:23], atol=1e-5)


def test_local_max_loss_prefers_peaks() -> None:
    flat = torch.full((1, 1, 32, 32), 0.5)
    peaky = torch.zeros(1, 1, 32, 32)
    peaky[..., ::4, ::4] = 1.0
    assert float(losses.local_max_loss(peaky)) < float(losses.local_max_loss(flat))


def test_ap_loss_rewards_matching_descriptors() -> None:
    g = torch.Generator().manual_seed(0)
    smooth = torch.nn.functional.avg_pool2d(torch.randn(1, 16, 70, 70, generator=g), 7, 1)
    d = torch.nn.functional.normalize(smooth, dim=1)  # (1, 16, 64, 64), spatially smooth
    corr, valid = identity(1, 64, 64), torch.ones(1, 64, 64, dtype=torch.bool)
    good = float(losses.ap_descriptor_loss(d, d, corr, valid, generator=g))
    other = torch.nn.functional.normalize(torch.randn(1, 16, 64, 64, generator=g), dim=1)
    bad = float(losses.ap_descriptor_loss(d, other, corr, valid, generator=g))
    assert good < 0.5 < bad


def test_quantized_ap_orders() -> None:
    labels = torch.tensor([[1.0, 0.0, 0.0]])
    w = torch.ones(1, 3)
    top = losses.quantized_ap(torch.tensor([[0.9, 0.1, -0.5]]), labels, w)
    bottom = losses.quantized_ap(torch.tensor([[-0.5, 0.1, 0.9]]), labels, w)
    assert float(top) > 0.95 and float(bottom) < 0.4


def test_losses_backpropagate_through_network() -> None:
    net = build("llfe-fast")
    x = torch.rand(4, 1, 48, 48)
    d, s = net(x)
    corr, valid = identity(2, 48, 48), torch.ones(2, 48, 48, dtype=torch.bool)
    loss = (losses.detector_loss(s[:2], s[2:], corr, valid)
            + losses.ap_descriptor_loss(d[:2], d[2:], corr, valid)
            + losses.reprojection_loss(s[:2], s[2:], corr, valid))
    loss.backward()
    grads = [p.grad for p in net.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def _blobs(shift_x: float, size: int = 48) -> torch.Tensor:
    """(1, 1, size, size) heatmap: four Gaussian peaks (σ 1 px) moved ``shift_x`` px."""
    yy, xx = torch.meshgrid(torch.arange(size).float(), torch.arange(size).float(),
                            indexing="ij")
    s = sum(torch.exp(-((yy - cy) ** 2 + (xx - cx - shift_x) ** 2) / 2)
            for cy, cx in [(10, 10), (20, 30), (35, 15), (30, 40)])
    return s[None, None]


@pytest.mark.parametrize("shift", [0.0, 0.5, 1.0])
def test_reprojection_loss_measures_peak_offset_in_px(shift: float) -> None:
    corr, valid = identity(1, 48, 48), torch.ones(1, 48, 48, dtype=torch.bool)
    s2 = _blobs(shift).requires_grad_()
    loss = losses.reprojection_loss(_blobs(0.0), s2, corr, valid, max_points=4)
    assert float(loss) == pytest.approx(shift, abs=0.05)
    loss.backward()
    assert s2.grad is not None and bool(torch.isfinite(s2.grad).all())
    assert (float(s2.grad.abs().sum()) > 0) == (shift > 0)


def test_reprojection_loss_follows_the_correspondence() -> None:
    """Peaks of I' moved by 3 px with a field that says so: no error."""
    corr, valid = identity(1, 48, 48) + torch.tensor([3.0, 0.0]), torch.ones(1, 48, 48,
                                                                             dtype=torch.bool)
    loss = losses.reprojection_loss(_blobs(0.0), _blobs(3.0), corr, valid, max_points=4)
    assert float(loss) < 0.05
    invalid = torch.zeros(1, 48, 48, dtype=torch.bool)
    assert float(losses.reprojection_loss(_blobs(0.0), _blobs(3.0), corr, invalid)) == 0.0
