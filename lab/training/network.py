"""LLFE network (paper §3.1): modified L2-Net backbone, descriptor and detector heads.

Backbone = L2-Net with (a) zero padding so every convolution keeps the spatial size and
(b) dilated convolutions instead of subsampling, so the output keeps the input resolution.
As in L2-Net every convolution but the last is followed by BatchNorm + ReLU; the last one is
linear. L2-Net's final 8×8 convolution is factorised into three dilated 2×2 convolutions
(same receptive field, fewer weights), which gives ≈0.5 M parameters.

Heads:
  descriptor  D = L2-normalise(backbone(I))                     (B, 128, H, W)
  detector    S = sigmoid(conv1×1(backbone(I) ** 2))            (B, 1, H, W)
The sigmoid bounds S to [0, 1] so that the local-max loss (eq. 4) has a fixed scale; the
softargmax refinement and NMS of eq. 1–2 run at inference time (``models.keypoints``).

The ``fast`` configuration uses half the channels and a stride-2 stem: the backbone runs at
half resolution and both heads are bilinearly upsampled to the input size (D renormalised).

``llfe-fast-fr`` adds a full-resolution detector head (not in the paper; ``FineDetector``):
a stride-2 heatmap can only place its peaks as well as the bilinear interpolation of a
half-resolution map lets it, so three small convolutions over the full-resolution image and
the upsampled detector logit predict a correction of that logit, pixel by pixel:
``S = sigmoid(up(conv1×1(x²)) + fine(I, up(conv1×1(x²))))``. The backbone and both paper heads
are unchanged (``lab.training.fine_head`` trains the new head alone, on top of frozen weights),
so its descriptors are those of the model it was built on.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class NetConfig:
    """Architecture of one LLFE variant.

    ``layers`` lists (out_channels, kernel, dilation) for every backbone convolution.
    """

    name: str
    layers: tuple[tuple[int, int, int], ...]
    stem_stride: int = 1
    fine_head: int = 0  # channels of the full-resolution detector head; 0 = none (the paper)

    @property
    def descriptor_dim(self) -> int:
        return self.layers[-1][0]


REFERENCE = NetConfig(
    name="llfe-ref",
    layers=((32, 3, 1), (32, 3, 1), (64, 3, 1), (64, 3, 2), (128, 3, 2), (128, 3, 4),
            (128, 2, 4), (128, 2, 8), (128, 2, 16)),
)
FAST = NetConfig(
    name="llfe-fast",
    layers=((16, 3, 1), (32, 3, 1), (32, 3, 1), (64, 3, 2), (64, 3, 2), (128, 3, 4),
            (128, 2, 4), (128, 2, 8), (128, 2, 8)),
    stem_stride=2,
)
FAST_FR = NetConfig(name="llfe-fast-fr", layers=FAST.layers, stem_stride=2, fine_head=16)
LITE = NetConfig(
    name="llfe-lite",
    layers=((16, 3, 1), (16, 3, 1), (32, 3, 1), (32, 3, 2), (48, 3, 2), (64, 3, 4),
            (64, 2, 4), (64, 2, 8), (128, 2, 8)),
    stem_stride=2, fine_head=16,
)
"""``llfe-fast-fr`` distilled into 36 % of its multiply-adds (``lab.training.distill``): the
same receptive field and 128-d descriptors, narrower layers."""
CONFIGS: dict[str, NetConfig] = {c.name: c for c in (REFERENCE, FAST, FAST_FR, LITE)}


class FineDetector(nn.Module):
    """Full-resolution correction of the upsampled detector logit (``llfe-fast-fr``).

    Input: the standardised image (B, 1, H, W) and the upsampled logit (B, 1, H, W); output:
    the logit's correction (B, 1, H, W). Three 3×3 convolutions (the middle one dilated by 2:
    a 9×9 receptive field), ReLU between them; the last one starts at zero, so an untrained
    head leaves the model's heatmap as it was (up to upsampling before the sigmoid).
    """

    LOGIT_SCALE = 4.0  # the logits span about ±10: brought near the image's unit range

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.c1 = nn.Conv2d(2, channels, 3, padding=1)
        self.c2 = nn.Conv2d(channels, channels, 3, padding=2, dilation=2)
        self.c3 = nn.Conv2d(channels, 1, 3, padding=1)
        nn.init.zeros_(self.c3.weight)
        nn.init.zeros_(self.c3.bias)  # type: ignore[arg-type]  # Conv2d has a bias here

    def forward(self, image: torch.Tensor, logit: torch.Tensor) -> torch.Tensor:
        z = torch.cat([image, logit / self.LOGIT_SCALE], dim=1)
        return self.c3(F.relu(self.c2(F.relu(self.c1(z)))))


class LLFENet(nn.Module):
    """LLFE detector + descriptor network.

    Input: (B, 1, H, W) float in [0, 1] (see ``models.preprocess.normalize``).
    Output: descriptors (B, D, H, W), L2-normalised; heatmap (B, 1, H, W) in [0, 1].
    """

    def __init__(self, config: NetConfig = REFERENCE) -> None:
        super().__init__()
        self.config = config
        blocks: list[nn.Module] = []
        in_ch = 1
        n = len(config.layers)
        for i, (out_ch, k, dil) in enumerate(config.layers):
            stride = config.stem_stride if i == 0 else 1
            pad = ((k - 1) * dil) // 2
            blocks.append(nn.Conv2d(in_ch, out_ch, k, stride=stride, padding=pad, dilation=dil))
            if i < n - 1:
                blocks.append(nn.BatchNorm2d(out_ch, affine=False))
                blocks.append(nn.ReLU(inplace=True))
            in_ch = out_ch
        self.backbone = nn.Sequential(*blocks)
        self.detector = nn.Conv2d(in_ch, 1, kernel_size=1)
        self.fine = FineDetector(config.fine_head) if config.fine_head else None

    def forward(self, image: torch.Tensor, coarse_descriptors: bool = False,
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """Descriptors and heatmap; see the class docstring.

        With ``coarse_descriptors`` (used for export) a strided configuration returns the raw,
        not upsampled, not normalised descriptor map (B, D, H/s, W/s): bilinear sampling of it
        followed by normalisation equals sampling the full-resolution output, at a fraction of
        the memory.
        """
        height, width = image.shape[-2], image.shape[-1]
        z = (image - 0.5) / 0.25
        x = self.backbone(z)
        heat = self._heatmap(z, x)
        if self.config.stem_stride > 1:
            if coarse_descriptors:
                return x, heat
            x = F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False)
        desc = F.normalize(x, p=2.0, dim=1, eps=1e-8)
        return desc, heat


    def _heatmap(self, z: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) heatmap from the standardised image ``z`` and the backbone output."""
        size = (z.shape[-2], z.shape[-1])
        logit = self.detector(x * x)
        if self.fine is not None:
            logit = F.interpolate(logit, size=size, mode="bilinear", align_corners=False)
            return torch.sigmoid(logit + self.fine(z, logit))
        heat = torch.sigmoid(logit)
        if self.config.stem_stride > 1:
            heat = F.interpolate(heat, size=size, mode="bilinear", align_corners=False)
        return heat


class ExportWrapper(nn.Module):
    """The network as exported to ONNX: coarse descriptors for strided configurations."""

    def __init__(self, net: LLFENet) -> None:
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.net(image, coarse_descriptors=True)


def build(name: str) -> LLFENet:
    """Network for a configuration name in ``CONFIGS`` (random initialisation)."""
    if name not in CONFIGS:
        raise KeyError(f"unknown LLFE configuration {name!r}; known: {sorted(CONFIGS)}")
    return LLFENet(CONFIGS[name])


def parameter_count(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())
