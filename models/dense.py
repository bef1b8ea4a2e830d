"""Dense registration of a frame inside a reference window (no keypoints).

Sparse matching fails on night thermal against satellite imagery: too few descriptor pairs are
right. Structure still agrees *on average* over the whole frame, so the frame's dense map is
correlated over the window the prior gives:

1. Two modality-invariant dense maps of each image, each a second opinion on the other:
   - ``mind_map``: the modality independent neighbourhood descriptor (MIND, Heinrich et al.,
     Medical Image Analysis 16 (2012) 1423–1435): for each of 8 neighbours at
     ``mind_radius_px``, the Gaussian-weighted squared difference between the image and
     itself shifted to that neighbour, divided by its mean over the neighbours and mapped
     through exp(−·). It describes local self-similarity, not intensities, so no affine change
     of intensity alters it, a contrast flip included.
   - ``cfog_map``: channel features of oriented gradients (CFOG, Ye et al., IEEE TGRS 2019):
     absolute oriented gradients in ``cfog_bins`` directions, smoothed in space and across
     orientation, L2-normalised per pixel. Orientations modulo 180° ignore a contrast flip.
   The search runs on each, and the placement whose peak stands out more from its own surface
   (the higher peak-to-sidelobe ratio) is kept: MIND places more night-thermal frames, CFOG
   more optical↔infrared satellite pairs, and the pick keeps most of both
   (docs/BENCHMARKS.md, "Night thermal"). The LLFE network's dense descriptors were less
   accurate than either.
2. ``correlate`` — zero-mean normalised cross-correlation of a masked template over the whole
   window by FFT, all channels summed.
3. ``register_dense`` — the correlation for a small grid of heading and scale errors around the
   given geometry on a coarse grid, the best hypotheses again on the fine grid with a subpixel
   peak, then each of 3×3 sub-windows of the frame correlated near where the global placement
   puts it, and a RANSAC homography through the sub-windows' centres. The result carries the
   peak statistics and the sub-window agreement, which the caller turns into a confidence.

Frames and windows are (H, W) or (H, W, C) arrays of any dtype; the frame must already be
rotated and scaled to the window's pixel grid up to the searched errors.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from models.errors import ImageInputError
from models.preprocess import normalize

Matrix = NDArray[np.float64]
MIN_FRAME_PX = 32
MIN_TEXTURED_FRACTION = 0.05  # of the frame's valid pixels with a visible gradient


@dataclass(frozen=True)
class DenseConfig:
    """Knobs of the dense stage (defaults: MIND and CFOG maps at half resolution)."""

    base_stride: int = 2  # images are reduced by this before the maps are computed
    coarse_stride: int = 2  # the hypothesis grid runs on maps reduced by this again
    maps: tuple[str, ...] = ("mind", "cfog")  # searched on each; the higher PSR wins
    mind_radius_px: int = 2  # neighbours compared, map px (4 image px at the base stride)
    mind_sigma_px: float = 1.2  # Gaussian patch weighting of the squared differences, map px
    cfog_bins: int = 9
    cfog_sigma_px: float = 0.8  # spatial smoothing of the oriented gradients, map px
    heading_span_deg: float = 10.0
    heading_step_deg: float = 5.0
    scale_span: float = 0.10
    scale_step: float = 0.05
    fine_hypotheses: int = 2  # best coarse hypotheses re-run on the fine grid
    subwindow_grid: int = 3
    subwindow_search_px: float = 24.0  # ± around each sub-window's predicted place, image px
    subwindow_inlier_px: float = 3.0
    exclude_px: float = 12.0  # radius around the peak left out of the second peak / PSR


@dataclass(frozen=True)
class DenseResult:
    """Where the frame lies in the window.

    Attributes:
        matrix: (3, 3) frame px → window px (homography through the sub-windows when at least
            6 agree, else the similarity of the global peak).
        rotation_deg, scale: heading and scale error of the best hypothesis (the frame was
            turned clockwise by ``rotation_deg`` and scaled by ``scale``).
        peak: NCC at the best placement, in [-1, 1].
        second: highest NCC outside ``exclude_px`` of the peak (same hypothesis).
        psr: (peak − mean) / std of the surface outside ``exclude_px`` of the peak.
        subwindows_agree: sub-windows whose own peak agrees with the homography.
        subwindows: sub-windows with enough texture to be tried.
        src, dst: (N, 2) sub-window centres that agree, frame px → window px.
        rmse_px: RMS residual of ``src`` → ``dst`` under ``matrix``, window px.
        map: the map the placement was found on (``MAPS``).
    """

    matrix: Matrix
    rotation_deg: float
    scale: float
    peak: float
    second: float
    psr: float
    subwindows_agree: int
    subwindows: int
    src: NDArray[np.float64]
    dst: NDArray[np.float64]
    rmse_px: float
    map: str = "mind"

    @property
    def margin(self) -> float:
        return self.peak - self.second


# ---------------------------------------------------------------------------------------------
# maps


MIND_OFFSETS = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, -1), (1, -1), (-1, 1))


def mind_map(image01: NDArray[np.float32], radius_px: int = 2,
             sigma_px: float = 1.2) -> NDArray[np.float32]:
    """MIND of a normalised (H, W) image → (8, H, W) float32, each pixel's vector unit-length.

    Channel k is exp(−D_k / V): D_k the Gaussian-weighted (``sigma_px``) squared difference
    between the image and itself shifted by ``radius_px`` × ``MIND_OFFSETS[k]`` (less its
    minimum over k), V the mean of D over k, floored at its 10th percentile over the image so
    that flat areas do not turn noise into structure.
    """
    img = np.asarray(image01, np.float32)
    h, w = img.shape
    r = int(radius_px)
    padded = cv2.copyMakeBorder(img, r, r, r, r, cv2.BORDER_REFLECT)
    dist = np.empty((len(MIND_OFFSETS), h, w), np.float32)
    for k, (dx, dy) in enumerate(MIND_OFFSETS):
        shifted = padded[r + dy * r:r + dy * r + h, r + dx * r:r + dx * r + w]
        sq = (img - shifted) ** 2
        dist[k] = cv2.GaussianBlur(sq, (0, 0), sigma_px) if sigma_px > 0 else sq
    dist -= dist.min(axis=0, keepdims=True)
    var = dist.mean(axis=0, keepdims=True)
    var = np.maximum(var, max(float(np.percentile(var, 10)), 1e-6))
    out = np.exp(-dist / var)
    norm = np.sqrt((out ** 2).sum(axis=0, keepdims=True))
    return (out / np.maximum(norm, 1e-6)).astype(np.float32)


def cfog_map(image01: NDArray[np.float32], bins: int = 9,
             sigma_px: float = 0.8) -> NDArray[np.float32]:
    """CFOG of a normalised (H, W) image → (bins, H, W) float32, each pixel's vector unit-length
    (flat pixels shorter: the norm is floored at its 10th percentile over the image)."""
    img = np.asarray(image01, np.float32)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
    out = np.empty((bins, *img.shape), np.float32)
    for k in range(bins):
        theta = math.pi * k / bins
        g = np.abs(gx * math.cos(theta) + gy * math.sin(theta))
        out[k] = cv2.GaussianBlur(g, (0, 0), sigma_px) if sigma_px > 0 else g
    # smoothing across orientation ([1, 2, 1], circular)
    out = ((np.roll(out, 1, axis=0) + 2 * out + np.roll(out, -1, axis=0)) / 4).astype(np.float32)
    norm = np.sqrt((out ** 2).sum(axis=0, keepdims=True))
    floor = max(float(np.percentile(norm, 10)), 1e-6)
    return (out / np.maximum(norm, floor)).astype(np.float32)


MapFunction = Callable[[NDArray[np.float32], "DenseConfig"], NDArray[np.float32]]
MAPS: dict[str, MapFunction] = {
    "mind": lambda img, c: mind_map(img, c.mind_radius_px, c.mind_sigma_px),
    "cfog": lambda img, c: cfog_map(img, c.cfog_bins, c.cfog_sigma_px),
}
"""Map name → (normalised (H, W) image, config) → (C, H, W) map."""


def reduce_map(values: NDArray[np.float32], factor: int) -> NDArray[np.float32]:
    """(C, H, W) → (C, H // factor, W // factor) by area averaging."""
    if factor == 1:
        return values
    c, h, w = values.shape
    h2, w2 = h // factor, w // factor
    v = values[:, :h2 * factor, :w2 * factor].reshape(c, h2, factor, w2, factor)
    return v.mean(axis=(2, 4)).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# correlation


@dataclass(frozen=True)
class WindowSpectrum:
    """A window map prepared for repeated correlation: per-channel spectra and the spectrum of
    its summed energy, at FFT size ``shape`` (OpenCV's packed real spectra, float32)."""

    values: NDArray[np.float32]
    spectra: NDArray[np.float32]
    energy: NDArray[np.float32]
    shape: tuple[int, int]


def _spectrum(values: NDArray[np.float32], shape: tuple[int, int]) -> NDArray[np.float32]:
    """Packed spectrum of an (h, w) array zero-padded to ``shape`` (``cv2.dft``: several times
    faster than numpy's FFT on one core)."""
    padded = np.zeros(shape, np.float32)
    padded[:values.shape[0], :values.shape[1]] = values
    return np.asarray(cv2.dft(padded), np.float32)


def window_spectrum(values: NDArray[np.float32], template_hw: tuple[int, int]) -> WindowSpectrum:
    """Spectra of a (C, H, W) window map for templates up to ``template_hw``. Each channel is
    made zero-mean over a box of the template's size first, so that the NCC denominator can use
    the window's plain energy."""
    _, h, w = values.shape
    th, tw = template_hw
    box = (max(3, tw | 1), max(3, th | 1))
    centred = np.stack([ch - cv2.blur(ch, box, borderType=cv2.BORDER_REFLECT)
                        for ch in values]).astype(np.float32)
    # valid offsets only: a circular correlation of size ≥ the window never wraps into them
    shape = (cv2.getOptimalDFTSize(h), cv2.getOptimalDFTSize(w))
    spectra = np.stack([_spectrum(ch, shape) for ch in centred])
    energy = _spectrum((centred ** 2).sum(axis=0), shape)
    return WindowSpectrum(centred, spectra, energy, shape)


def correlate(template: NDArray[np.float32], mask: NDArray[np.bool_],
              window: WindowSpectrum) -> NDArray[np.float32]:
    """NCC surface of a (C, h, w) template (only ``mask`` pixels count) at every offset where
    it lies inside the window: (H − h + 1, W − w + 1), [-1, 1]."""
    _, h, w = template.shape
    _, big_h, big_w = window.values.shape
    if h > big_h or w > big_w:
        raise ImageInputError(f"template {h}×{w} does not fit in window {big_h}×{big_w}")
    m = mask.astype(np.float32)
    n = max(float(m.sum()), 1.0)
    t = ((template - (template * m).sum(axis=(1, 2), keepdims=True) / n) * m).astype(np.float32)
    t_norm = math.sqrt(max(float((t ** 2).sum()), 1e-12))
    acc = np.zeros(window.shape, np.float32)
    for k in range(t.shape[0]):  # Σ_k W_k · conj(T_k): the cross-correlation's spectrum
        acc += cv2.mulSpectrums(window.spectra[k], _spectrum(t[k], window.shape), 0, conjB=True)
    flags = cv2.DFT_INVERSE | cv2.DFT_REAL_OUTPUT | cv2.DFT_SCALE
    num = cv2.dft(acc, flags=flags)
    den = cv2.dft(cv2.mulSpectrums(window.energy, _spectrum(m, window.shape), 0, conjB=True),
                  flags=flags)
    oh, ow = big_h - h + 1, big_w - w + 1
    num, den = num[:oh, :ow], den[:oh, :ow]
    floor = 0.05 * max(float(np.median(den)), 1e-12)
    return (num / (t_norm * np.sqrt(np.maximum(den, floor)))).astype(np.float32)


def peak_stats(surface: NDArray[np.float32], radius: int,
               ) -> tuple[int, int, float, float, float]:
    """(iy, ix, peak, second peak outside ``radius`` cells, PSR) of a correlation surface.

    The PSR is 0 when fewer cells lie outside the peak's box than inside it: a surface barely
    larger than the peak says nothing about how the peak stands out."""
    iy, ix = np.unravel_index(int(np.argmax(surface)), surface.shape)
    rest = np.ones(surface.shape, bool)
    rest[max(0, iy - radius):iy + radius + 1, max(0, ix - radius):ix + radius + 1] = False
    others = surface[rest]
    peak = float(surface[iy, ix])
    if others.size < 2:
        return int(iy), int(ix), peak, -1.0, 0.0
    if others.size < (2 * radius + 1) ** 2:  # too few sidelobe samples for a ratio
        return int(iy), int(ix), peak, float(others.max()), 0.0
    psr = (peak - float(others.mean())) / max(float(others.std()), 1e-9)
    return int(iy), int(ix), peak, float(others.max()), psr


def subpixel(surface: NDArray[np.float32], iy: int, ix: int) -> tuple[float, float]:
    """Parabolic refinement of an integer peak: (y, x) in cells."""
    def vertex(a: float, b: float, c: float) -> float:
        d = a - 2 * b + c
        return 0.0 if d >= 0 else float(np.clip(0.5 * (a - c) / d, -0.5, 0.5))
    h, w = surface.shape
    dy = vertex(*surface[iy - 1:iy + 2, ix]) if 0 < iy < h - 1 else 0.0
    dx = vertex(*surface[iy, ix - 1:ix + 2]) if 0 < ix < w - 1 else 0.0
    return iy + dy, ix + dx


# ---------------------------------------------------------------------------------------------
# hypotheses


def _grid(span: float, step: float) -> tuple[float, ...]:
    n = round(span / step) if step > 0 else 0
    return tuple(sorted({round(k * step, 6) for k in range(-n, n + 1)}, key=abs))


def hypothesis_warp(size_hw: tuple[int, int], rotation_deg: float, scale: float,
                    ) -> tuple[Matrix, tuple[int, int]]:
    """(3, 3) map px → template px turning by ``rotation_deg`` clockwise and scaling by
    ``scale`` about the centre, and the template's (h, w) that holds the whole result."""
    h, w = size_hw
    a = math.radians(rotation_deg)
    c, s = math.cos(a) * scale, math.sin(a) * scale
    lin = np.array([[c, -s], [s, c]])  # clockwise on screen (y down)
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64) - [w / 2, h / 2]
    turned = corners @ lin.T
    lo, hi = turned.min(axis=0), turned.max(axis=0)
    m = np.eye(3)
    m[:2, :2] = lin
    m[:2, 2] = -lin @ np.array([w / 2, h / 2]) - lo
    return m, (math.ceil(hi[1] - lo[1]), math.ceil(hi[0] - lo[0]))


def warp_map(values: NDArray[np.float32], mask: NDArray[np.bool_], warp: Matrix,
             size_hw: tuple[int, int]) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """A (C, H, W) map and its mask under an affine ``warp`` (map px → template px)."""
    h, w = size_hw
    m = warp[:2].astype(np.float32)
    out = np.stack([cv2.warpAffine(ch, m, (w, h), flags=cv2.INTER_LINEAR) for ch in values])
    valid = cv2.warpAffine(mask.astype(np.uint8), m, (w, h), flags=cv2.INTER_NEAREST) > 0
    valid = cv2.erode(valid.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    return out.astype(np.float32), valid


def _scaling(factor: float) -> Matrix:
    return np.diag([factor, factor, 1.0])


def _translation(dx: float, dy: float) -> Matrix:
    m = np.eye(3)
    m[0, 2], m[1, 2] = dx, dy
    return m


@dataclass(frozen=True)
class _Placement:
    rotation_deg: float
    scale: float
    warp: Matrix  # full-res frame px → template px at the stride it was found on
    offset: tuple[float, float]  # template top-left in window cells (y, x)
    stride: int
    peak: float
    second: float
    psr: float

    def matrix(self) -> Matrix:
        """Full-res frame px → full-res window px."""
        oy, ox = self.offset
        return _scaling(self.stride) @ _translation(ox, oy) @ self.warp


def _place(f_map: NDArray[np.float32], f_mask: NDArray[np.bool_], window: WindowSpectrum,
           stride: int, rotation_deg: float, scale: float, exclude_px: float,
           ) -> _Placement | None:
    """Best placement of the (full-res, base-stride) frame map for one hypothesis."""
    warp, size = hypothesis_warp(f_map.shape[1:], rotation_deg, scale)
    warp = _scaling(1.0 / stride) @ warp
    size = (max(1, size[0] // stride), max(1, size[1] // stride))
    template, mask = warp_map(f_map, f_mask, warp, size)
    if mask.sum() < 16:
        return None
    # the template is the box round the frame's pixels, not the turned canvas with its empty
    # corners: every offset where the frame itself lies inside the window is searched
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    template, mask = template[:, y0:y1, x0:x1], mask[y0:y1, x0:x1]
    warp = _translation(-float(x0), -float(y0)) @ warp
    if y1 - y0 > window.values.shape[1] or x1 - x0 > window.values.shape[2]:
        return None
    surface = correlate(template, mask, window)
    iy, ix, peak, second, psr = peak_stats(surface, max(1, round(exclude_px / stride)))
    y, x = subpixel(surface, iy, ix)
    return _Placement(rotation_deg, scale, warp, (y, x), stride, peak, second, psr)


# ---------------------------------------------------------------------------------------------
# the stage


def register_dense(frame: NDArray[np.generic], window: NDArray[np.generic], *,
                   frame_valid: NDArray[np.bool_] | None = None,
                   window_valid: NDArray[np.bool_] | None = None,
                   config: DenseConfig = DenseConfig()) -> DenseResult | None:
    """Place ``frame`` inside ``window`` (see the module docstring); ``None`` when the frame has
    no structure to correlate (uniform, featureless) or does not fit in the window.

    Args:
        frame: (h, w[, C]) frame on the window's pixel grid up to the searched errors.
        window: (H, W[, C]) reference window, larger than the frame.
        frame_valid, window_valid: masks of pixels with data (e.g. a rotated frame's corners).
        config: the search; ``config.maps`` names the maps searched (``MAPS``).
    """
    if min(frame.shape[:2]) < MIN_FRAME_PX:
        raise ImageInputError(f"frame {frame.shape[1]}×{frame.shape[0]} px is smaller than "
                              f"{MIN_FRAME_PX} px")
    unknown = [m for m in config.maps if m not in MAPS]
    if unknown or not config.maps:
        raise ValueError(f"unknown dense maps {unknown or config.maps}; known: {sorted(MAPS)}")
    s = config.base_stride
    f01, fv = _reduced(frame, frame_valid, s)
    w01, wv = _reduced(window, window_valid, s)
    if textured_fraction(f01, fv) < MIN_TEXTURED_FRACTION:
        return None  # uniform or featureless
    best: DenseResult | None = None
    for name in config.maps:
        res = register_maps(MAPS[name](f01, config), fv, MAPS[name](w01, config), wv, config)
        if res is not None and (best is None or res.psr > best.psr):
            best = dataclasses.replace(res, map=name)
    return best


def register_maps(f_map: NDArray[np.float32], fv: NDArray[np.bool_],
                  w_map: NDArray[np.float32], wv: NDArray[np.bool_],
                  config: DenseConfig = DenseConfig()) -> DenseResult | None:
    """The hypothesis search and homography on maps at the base stride: frame (C, h, w) with
    mask ``fv`` inside window (C, H, W) with mask ``wv``; the matrix is in full-res px."""
    w_map = w_map * wv[None]
    coarse = config.coarse_stride
    th, tw = _max_template(f_map.shape[1:], config)
    fine_spec = window_spectrum(w_map, (th, tw))
    coarse_spec = window_spectrum(reduce_map(w_map, coarse), (th // coarse + 1, tw // coarse + 1))
    s = config.base_stride
    found = [p for rot in _grid(config.heading_span_deg, config.heading_step_deg)
             for sc in _grid(config.scale_span, config.scale_step)
             if (p := _place(f_map, fv, coarse_spec, coarse, rot, 1.0 + sc,
                             config.exclude_px / s)) is not None]
    if not found:
        return None
    found.sort(key=lambda p: -p.psr)
    fine = [q for p in found[:config.fine_hypotheses]
            for q in _fine_candidates(f_map, fv, fine_spec, p, config)]
    if not fine:
        return None
    best = max(fine, key=lambda p: p.psr)
    return _with_homography(best, f_map, fv, fine_spec, config)


def textured_fraction(image01: NDArray[np.float32], valid: NDArray[np.bool_]) -> float:
    """Share of valid pixels whose gradient is at least 2 % of the stretched range (a uniform
    frame, or one with a few flat steps, has almost none)."""
    if not valid.any():
        return 0.0
    gx = cv2.Sobel(image01, cv2.CV_32F, 1, 0, ksize=3) / 8
    gy = cv2.Sobel(image01, cv2.CV_32F, 0, 1, ksize=3) / 8
    return float((np.hypot(gx, gy)[valid] >= 0.02).mean())


def _reduced(image: NDArray[np.generic], valid: NDArray[np.bool_] | None,
             stride: int) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Normalised image and mask at 1/stride."""
    img01 = normalize(image, valid)
    mask = np.ones(img01.shape, bool) if valid is None else valid.astype(bool)
    if stride > 1:
        h, w = img01.shape[0] // stride, img01.shape[1] // stride
        img01 = np.asarray(cv2.resize(img01, (w, h), interpolation=cv2.INTER_AREA), np.float32)
        mask = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
    return img01.astype(np.float32), mask


def _max_template(size_hw: tuple[int, ...], config: DenseConfig) -> tuple[int, int]:
    h, w = size_hw[0], size_hw[1]
    grow = (1 + config.scale_span) * 1.2
    side = math.ceil(math.hypot(h, w) * grow)
    return side, side


def _fine_candidates(f_map: NDArray[np.float32], fv: NDArray[np.bool_],
                     spec: WindowSpectrum, coarse: _Placement,
                     config: DenseConfig) -> list[_Placement]:
    """The coarse hypothesis and its half-step neighbours on the fine grid, each kept only
    when its peak lies near the coarse one."""
    out = []
    h, w = f_map.shape[1:]
    centre = np.array([w / 2, h / 2, 1.0])
    expected = coarse.matrix() @ centre
    for dr in (0.0, -config.heading_step_deg / 2, config.heading_step_deg / 2):
        for ds in (0.0, -config.scale_step / 2, config.scale_step / 2):
            p = _place(f_map, fv, spec, 1, coarse.rotation_deg + dr, coarse.scale + ds,
                       config.exclude_px / config.base_stride)
            if p is None:
                continue
            got = p.matrix() @ centre
            if np.abs(got[:2] - expected[:2]).max() <= 2 * coarse.stride + 1:
                out.append(p)
    return out


def _with_homography(best: _Placement, f_map: NDArray[np.float32], fv: NDArray[np.bool_],
                     spec: WindowSpectrum, config: DenseConfig) -> DenseResult:
    """Sub-window correlation near the global placement, then a RANSAC homography (all in
    base-stride map px, returned in full-resolution image px)."""
    s = config.base_stride
    sim = best.matrix()  # frame map px → window map px
    h, w = f_map.shape[1:]
    g = config.subwindow_grid
    sub_h, sub_w = max(8, 2 * h // (g + 1)), max(8, 2 * w // (g + 1))
    r = max(2, round(config.subwindow_search_px / s))
    src, dst = [], []
    tried = 0
    wh, ww = spec.values.shape[1:]
    for j in range(g):
        for i in range(g):
            y0, x0 = j * (h - sub_h) // max(g - 1, 1), i * (w - sub_w) // max(g - 1, 1)
            centre = np.array([x0 + sub_w / 2, y0 + sub_h / 2, 1.0])
            sub_mask = fv[y0:y0 + sub_h, x0:x0 + sub_w]
            if sub_mask.mean() < 0.6:
                continue
            # the sub-window turned as the global hypothesis, placed by the similarity
            warp, size = hypothesis_warp((sub_h, sub_w), best.rotation_deg, best.scale)
            to_sub = _translation(-x0, -y0)
            predicted = sim @ centre
            tc = warp @ np.array([sub_w / 2, sub_h / 2, 1.0])
            tl = (predicted[0] - tc[0] - r, predicted[1] - tc[1] - r)
            ix0, iy0 = math.floor(tl[0]), math.floor(tl[1])
            bw, bh = size[1] + 2 * r + 1, size[0] + 2 * r + 1
            if ix0 < 0 or iy0 < 0 or ix0 + bw > ww or iy0 + bh > wh:
                continue
            template, mask = warp_map(f_map[:, y0:y0 + sub_h, x0:x0 + sub_w], sub_mask, warp,
                                      size)
            if not mask.any() or float(template[:, mask].std()) < 1e-4:
                continue
            tried += 1
            local = window_spectrum(spec.values[:, iy0:iy0 + bh, ix0:ix0 + bw], size)
            surface = correlate(template, mask, local)
            iy, ix, _, _, _ = peak_stats(surface, 2)
            y, x = subpixel(surface, iy, ix)
            place = _translation(ix0 + x, iy0 + y) @ warp @ to_sub  # frame map px → window px
            got = place @ centre
            src.append(centre[:2])
            dst.append(got[:2] / got[2])
    return _fit(best, sim, np.array(src, np.float64).reshape(-1, 2),
                np.array(dst, np.float64).reshape(-1, 2), tried, config)


def _fit(best: _Placement, sim: Matrix, src: NDArray[np.float64], dst: NDArray[np.float64],
         tried: int, config: DenseConfig) -> DenseResult:
    s = config.base_stride
    thr = config.subwindow_inlier_px / s
    matrix = sim
    inl = np.zeros(len(src), bool)
    if len(src) >= 4:
        hom, mask = cv2.findHomography(src, dst, cv2.RANSAC, thr)
        if hom is not None and mask is not None:
            inl = mask.ravel().astype(bool)
            if inl.sum() >= 6:
                matrix = np.asarray(hom, np.float64)
    if not inl.any():  # agreement with the similarity instead
        pred = _apply(sim, src) if len(src) else src
        inl = np.linalg.norm(pred - dst, axis=1) <= thr if len(src) else inl
    res = np.linalg.norm(_apply(matrix, src[inl]) - dst[inl], axis=1) if inl.any() else \
        np.zeros(0)
    full = _scaling(s) @ matrix @ _scaling(1.0 / s)
    return DenseResult(
        matrix=full / full[2, 2], rotation_deg=best.rotation_deg,
        scale=best.scale, peak=best.peak, second=best.second, psr=best.psr,
        subwindows_agree=int(inl.sum()), subwindows=tried, src=src[inl] * s, dst=dst[inl] * s,
        rmse_px=float(np.sqrt((res ** 2).mean()) * s) if res.size else float("nan"))


def _apply(m: Matrix, pts: NDArray[np.float64]) -> NDArray[np.float64]:
    p = np.c_[pts, np.ones(len(pts))] @ m.T
    return p[:, :2] / p[:, 2:3]
