"""Probe: can dense descriptor correlation place real night thermal frames on satellite imagery?

    python -m lab.bench.dense_probe [--data ../shared/data] [--model llfe-fast]

The frames are the STGL flight of ``tests/test_service_e2e.py`` (eight 256×208 crops of the
FLIR Boson night-thermal map, heading and scale known, prior 20 px off): each is correlated
(``lab.bench.dense_align.correlate``) over a ±140 px window around its prior ("true" rows),
over a window of the same size that does not contain it ("wrong" rows: a different place per
frame), and around a prior that is off by the same ``DRIFT_PX`` for the whole flight ("drifted"
rows: a drifted INS), with gradient-magnitude NCC as a model-free baseline. The numbers are
the offset error against the source's own registration (``GT.json``, itself ±8 px), the
peak-to-sidelobe ratio, and how far each placement's step from the previous frame's is from
the flight's true step (a check a trajectory filter could make). A usable method needs right
offsets on the true rows *and* something that separates them from the others.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from lab.bench.dense_align import correlate, peak_to_sidelobe
from models.errors import ModelError
from models.preprocess import normalize, to_grey
from models.registry import DEFAULT_MODEL
from models.runtime import LLFEModel, load_model
from models.types import DenseDescriptors

log = logging.getLogger(__name__)
FRAME_W, FRAME_H = 256, 208
SEARCH_PX = 140  # ± around the prior (σ 40 m at 1 m/px → 3.5σ)
CONTEXT_PX = 48  # extra reference pixels around the window, cropped from its dense map
PRIOR_OFFSET = (-20, 20)  # prior − truth, px (as in the e2e flight)
DRIFT_PX = (300, -250)  # the "drifted" rows' prior error, the same for every frame
KINDS = ("true", "wrong", "drifted")


@dataclass(frozen=True)
class ProbeRow:
    frame: int
    kind: str  # one of KINDS
    error_px: tuple[float, float]  # LLFE offset − truth (true rows only, else NaN)
    llfe_psr: float
    gradient_error_px: tuple[float, float]
    gradient_psr: float
    placed_px: tuple[float, float]  # LLFE: the frame's top-left in satellite px
    truth_px: tuple[float, float]


def stgl_frames(thermal: NDArray[np.uint8]) -> list[tuple[NDArray[np.uint8], int, int]]:
    """(frame, x, y of its top-left corner in satellite px) of the e2e STGL flight."""
    out = []
    for i in range(8):
        tx, ty = 130 + 36 * i, 110 + 40 * i
        x0, y0 = tx - FRAME_W // 2, ty - FRAME_H // 2
        out.append((thermal[y0:y0 + FRAME_H, x0:x0 + FRAME_W], x0 + 512, y0 + 512))
    return out


def dense_map(model: LLFEModel, image: NDArray[np.generic], crop_px: int = 0) -> DenseDescriptors:
    """The model's dense map of ``image`` (cut to even sides, for the stride-2 stem), with
    ``crop_px`` image px cut off every side."""
    image01 = normalize(image)
    image01 = image01[: image01.shape[0] // 2 * 2, : image01.shape[1] // 2 * 2]
    desc, _ = model.dense(image01)
    stride = round(image01.shape[1] / desc.shape[2])
    c = crop_px // stride
    values = desc[:, c:desc.shape[1] - c, c:desc.shape[2] - c] if c else desc
    return DenseDescriptors(values, (values.shape[2] * stride, values.shape[1] * stride))


def gradient_ncc(frame: NDArray[np.generic], window: NDArray[np.generic],
                 ) -> tuple[float, float, float]:
    """(x, y, psr) of the best gradient-magnitude NCC of ``frame`` in ``window``."""
    def grad(img: NDArray[np.generic]) -> NDArray[np.float32]:
        g = normalize(img)
        mag = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))
        return ((mag - mag.mean()) / max(float(mag.std()), 1e-6)).astype(np.float32)

    res = np.asarray(cv2.matchTemplate(grad(window), grad(frame), cv2.TM_CCOEFF_NORMED),
                     np.float32)
    iy, ix = np.unravel_index(int(np.argmax(res)), res.shape)
    return float(ix), float(iy), peak_to_sidelobe(res, int(iy), int(ix), 10)


def search_prior(kind: str, gx: int, gy: int, side: int) -> tuple[int, int]:
    """The prior (frame top-left, satellite px) a row of ``kind`` searches around."""
    px, py = gx + PRIOR_OFFSET[0], gy + PRIOR_OFFSET[1]
    pad = SEARCH_PX + CONTEXT_PX
    if kind == "drifted":
        return px + DRIFT_PX[0], py + DRIFT_PX[1]
    if kind == "wrong":  # a window of the same size, far from the frame
        px = (px + 420) % (side - 2 * pad - FRAME_W) + pad
        py = (py + 620) % (side - 2 * pad - FRAME_H) + pad
        if abs(px - gx) < 2 * SEARCH_PX + FRAME_W or abs(py - gy) < SEARCH_PX:
            px = (px + side // 2) % (side - 2 * pad - FRAME_W) + pad
    return px, py


def probe(model: LLFEModel, satellite: NDArray[np.uint8], thermal: NDArray[np.uint8],
          ) -> list[ProbeRow]:
    rows = []
    nan = (float("nan"), float("nan"))
    for i, (frame, gx, gy) in enumerate(stgl_frames(thermal)):
        f_map = dense_map(model, frame)
        for kind in KINDS:
            px, py = search_prior(kind, gx, gy, satellite.shape[0])
            x0, y0 = px - SEARCH_PX, py - SEARCH_PX
            if min(x0, y0) < CONTEXT_PX or \
                    max(x0 + FRAME_W, y0 + FRAME_H) + 2 * SEARCH_PX + CONTEXT_PX > \
                    min(satellite.shape[:2]):
                raise ValueError(f"{kind} window of frame {i} leaves the satellite image")
            window = satellite[y0 - CONTEXT_PX:y0 + FRAME_H + 2 * SEARCH_PX + CONTEXT_PX,
                               x0 - CONTEXT_PX:x0 + FRAME_W + 2 * SEARCH_PX + CONTEXT_PX]
            found = correlate(f_map, dense_map(model, window, CONTEXT_PX))
            core = window[CONTEXT_PX:-CONTEXT_PX, CONTEXT_PX:-CONTEXT_PX]
            gx_ncc, gy_ncc, g_psr = gradient_ncc(to_grey(frame), to_grey(core))
            truth = (gx - x0, gy - y0)
            true = kind == "true"
            err = (found.dx_px - truth[0], found.dy_px - truth[1]) if true else nan
            g_err = (gx_ncc - truth[0], gy_ncc - truth[1]) if true else nan
            rows.append(ProbeRow(i, kind, err, found.psr, g_err, g_psr,
                                 (x0 + found.dx_px, y0 + found.dy_px), (float(gx), float(gy))))
    return rows


def step_errors(rows: list[ProbeRow], kind: str) -> list[tuple[float, float]]:
    """Per consecutive pair of frames: (placement step) − (true step), px."""
    mine = sorted((r for r in rows if r.kind == kind), key=lambda r: r.frame)
    return [(b.placed_px[0] - a.placed_px[0] - (b.truth_px[0] - a.truth_px[0]),
             b.placed_px[1] - a.placed_px[1] - (b.truth_px[1] - a.truth_px[1]))
            for a, b in itertools.pairwise(mine)]


def markdown(rows: list[ProbeRow]) -> str:
    def fmt(e: tuple[float, float]) -> str:
        return "—" if np.isnan(e[0]) else f"{e[0]:+.0f}, {e[1]:+.0f}"

    out = ["| frame | window | LLFE offset error px | LLFE PSR | gradient NCC error px | "
           "gradient PSR |", "|---|---|---|---|---|---|"]
    out += [f"| {r.frame} | {r.kind} | {fmt(r.error_px)} | {r.llfe_psr:.1f} | "
            f"{fmt(r.gradient_error_px)} | {r.gradient_psr:.1f} |" for r in rows]
    out += ["", "| window | LLFE PSR range | step errors px (placement step − true step) |",
            "|---|---|---|"]
    for kind in KINDS:
        psr = [r.llfe_psr for r in rows if r.kind == kind]
        steps = "; ".join(fmt(e) for e in step_errors(rows, kind))
        out.append(f"| {kind} | {min(psr):.1f}–{max(psr):.1f} | {steps} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=Path("../shared/data"))
    parser.add_argument("--model", default=DEFAULT_MODEL)
    args = parser.parse_args(argv)
    base = args.data / "cross_modal" / "stgl_boson"
    sat_img = cv2.imread(str(base / "satellite_1536.png"))
    th_img = cv2.imread(str(base / "thermal_512.png"), cv2.IMREAD_GRAYSCALE)
    if sat_img is None or th_img is None:
        print(f"dense_probe: error: STGL pair not found under {base}", file=sys.stderr)
        return 2
    try:
        model = load_model(args.model)
    except ModelError as exc:
        print(f"dense_probe: error: {exc}", file=sys.stderr)
        return 2
    rows = probe(model, np.asarray(cv2.cvtColor(sat_img, cv2.COLOR_BGR2RGB), np.uint8),
                 np.asarray(th_img, np.uint8))
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
