"""Export a trained LLFE checkpoint to ONNX (dynamic height and width) and check it."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lab.training.network import CONFIGS, ExportWrapper, LLFENet

log = logging.getLogger(__name__)
OPSET = 17


@dataclass(frozen=True)
class ExportReport:
    """Result of an export: file, sha256 and the worst torch ↔ onnxruntime difference."""

    path: Path
    sha256: str
    max_abs_diff_descriptors: float
    max_abs_diff_heatmap: float
    check_shapes: tuple[tuple[int, int], ...]


def _full_resolution(coarse: np.ndarray, height: int, width: int) -> np.ndarray:
    """ONNX descriptors sampled at every pixel centre, as ``models.keypoints`` samples them."""
    from models.keypoints import sample_descriptors

    ys, xs = np.mgrid[0:height, 0:width]
    xy = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1).astype(np.float32)
    scale = (coarse.shape[3] / width, coarse.shape[2] / height)
    d = sample_descriptors(coarse[0], xy, scale)
    return d.T.reshape(1, -1, height, width)


def load_checkpoint(path: Path, net_name: str | None = None) -> LLFENet:
    """Network in eval mode from a training checkpoint (or a random init if path is None)."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    net = LLFENet(CONFIGS[net_name or state["net"]])
    net.load_state_dict(state["model"])
    return net.eval()


def export_onnx(net: LLFENet, out: Path,
                check_shapes: tuple[tuple[int, int], ...] = ((512, 640), (301, 257))
                ) -> ExportReport:
    """Write ``out`` and compare onnxruntime with torch on random images of ``check_shapes``.

    The comparison is on what inference uses: the heatmap and the descriptors sampled (and
    normalised) at every pixel of the image, i.e. the torch full-resolution output.
    """
    import onnxruntime as ort

    from models.runtime import file_sha256

    net = net.eval()
    out.parent.mkdir(parents=True, exist_ok=True)
    dummy = torch.rand(1, 1, 128, 160)
    tmp = out.with_suffix(".onnx.tmp")
    torch.onnx.export(
        ExportWrapper(net).eval(), (dummy,), str(tmp), input_names=["image"],
        output_names=["descriptors", "heatmap"], opset_version=OPSET, dynamo=False,
        dynamic_axes={"image": {2: "height", 3: "width"},
                      "descriptors": {2: "height", 3: "width"},
                      "heatmap": {2: "height", 3: "width"}})
    tmp.replace(out)
    net.eval()  # the exporter restores the wrapper's mode recursively; be explicit
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    dd = dh = 0.0
    for h, w in check_shapes:
        x = rng.random((1, 1, h, w), dtype=np.float32)
        with torch.no_grad():
            td, th = (t.numpy() for t in net(torch.from_numpy(x)))
        od, oh = session.run(None, {"image": x})
        od = _full_resolution(od, h, w)
        dd = max(dd, float(np.abs(td - od).max()))
        dh = max(dh, float(np.abs(th - oh).max()))
    report = ExportReport(out, file_sha256(out), dd, dh, check_shapes)
    log.info("exported %s sha256=%s max|Δ| desc=%.2e heat=%.2e", out, report.sha256, dd, dh)
    return report
