"""Peer adapters: the pure-torch deform_conv2d stand-in (torch needed, peers optional)."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch", reason="torch not installed (train/peers extras)")

from lab.bench.peers import deform_conv2d  # noqa: E402


def test_zero_offsets_equal_a_plain_convolution() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 4, 9, 11, generator=g)
    w = torch.randn(5, 4, 3, 3, generator=g)
    b = torch.randn(5, generator=g)
    off = torch.zeros(1, 18, 9, 11)
    out = deform_conv2d(x, off, w, b, padding=(1, 1))
    ref = torch.nn.functional.conv2d(x, w, b, padding=1)
    assert torch.allclose(out, ref, atol=1e-5)


def test_integer_offsets_shift_and_mask_scales() -> None:
    g = torch.Generator().manual_seed(1)
    x = torch.randn(1, 2, 12, 12, generator=g)
    w = torch.randn(3, 2, 3, 3, generator=g)
    off = torch.zeros(1, 18, 12, 12)
    off[:, 0::2] = 1.0  # every tap samples one row lower (dy = +1)
    out = deform_conv2d(x, off, w, None, padding=(1, 1))
    shifted = torch.nn.functional.conv2d(x, w, None, padding=1)
    # output row r with dy=+1 equals the plain convolution at row r+1 (interior rows)
    assert torch.allclose(out[..., 1:-2, :], shifted[..., 2:-1, :], atol=1e-5)
    mask = torch.full((1, 9, 12, 12), 0.5)
    half = deform_conv2d(x, torch.zeros_like(off), w, None, padding=(1, 1), mask=mask)
    assert torch.allclose(half, 0.5 * torch.nn.functional.conv2d(x, w, None, padding=1),
                          atol=1e-5)


def test_peers_that_are_not_installed_are_skipped_with_a_reason() -> None:
    from lab.bench import peers

    methods, skipped = peers.build(["xfeat"])
    assert len(methods) + len(skipped) == 1
    for s in skipped:
        assert "pip install" in s.reason or "initialise" in s.reason
