"""Stage-1 training pairs (Algorithm 1) from real imagery, with dense correspondence.

Sources (all real, from ``../shared/data/train``):
  * NAIP aerial tiles (R, G, B, NIR): the same tile under a random homography, the same ground
    in another year (pixel-aligned), RGB against NIR, and RGB against a thermal-like rendering
    (band mixing, inversion, gamma, blur, noise);
  * HIT-UAV thermal frames against themselves under a random homography (IR-side texture);
  * SRIF night-time visible ↔ thermal pairs, whose affine ground truth is composed with the
    random homography (the real thermal appearance gap).
Cities ``HOLDOUT_CITIES`` and SRIF night-time pairs ``SRIF_HOLDOUT`` are never sampled: the
evaluation uses them. ``../shared/data/cross_modal`` is never read here.

Every sample is (img1, img2, corr, valid): two (S, S) float32 images in [0, 1] normalised by
``models.preprocess.normalize`` (the inference function), the (S, S, 2) position in img2 of
every img1 pixel centre, and its validity. Pixel centres are integers (OpenCV convention).
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from models.preprocess import normalize, to_grey

log = logging.getLogger(__name__)
HOLDOUT_CITIES = ("bishop", "eureka")
SRIF_HOLDOUT = range(181, 201)
NAIP_NAME = re.compile(r"(?P<city>[a-z_]+)_(?P<year>\d{4})_(?P<n>\d+)\.tif$")
Array = NDArray[np.float32]


@dataclass(frozen=True)
class PairConfig:
    """Sampling settings for stage-1 pairs."""

    size: int = 160
    max_tilt_deg: float = 45.0
    tilt_power: float = 2.0  # tilt = max_tilt_deg · u^(1/tilt_power), u ~ U(0, 1)
    max_rotation_deg: float = 45.0
    scale_range: tuple[float, float] = (0.75, 1.33)
    weights: dict[str, float] = field(default_factory=lambda: {
        "naip_same": 0.25, "naip_year": 0.2, "naip_nir": 0.15, "naip_thermal": 0.15,
        "hit_thermal": 0.1, "srif_vis_thermal": 0.15})


STAGE2_WEIGHTS = {
    "naip_same": 0.12, "naip_year": 0.1, "naip_nir": 0.1, "naip_thermal": 0.08,
    "hit_thermal": 0.05, "hit_synthetic": 0.1, "srif_vis_thermal": 0.1, "pseudo": 0.35}
"""Stage-2 mix: the pseudo-labelled cross-modal pairs plus the stage-1 sources (so the model
keeps what it learnt), and real thermal frames against a synthetic-modality view of themselves."""


@dataclass(frozen=True)
class PseudoPair:
    """A cross-modal pair whose geometry comes from verified matches, not from ground truth.

    ``a``/``b`` are normalised (H, W) images (reference, frame), ``a_to_b`` the verified
    homography (pixel centres at integers) and ``b_valid`` the frame's data mask.
    """

    pair_id: str
    a: Array
    b: Array
    a_to_b: NDArray[np.float64]
    b_valid: NDArray[np.bool_] | None = None


@dataclass
class TrainingImages:
    """Real imagery held in memory: NAIP groups by ground, thermal frames, SRIF pairs."""

    naip: list[list[NDArray[np.uint8]]]  # per ground: one (H, W, 4) array per year
    thermal: list[NDArray[np.uint8]]
    srif: list[tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.float64]]]
    pseudo: list[PseudoPair] = field(default_factory=list)


def read_naip(path: Path) -> NDArray[np.uint8]:
    import rasterio  # training-only dependency on raster I/O

    with rasterio.open(path) as src:
        data = src.read()
    return np.ascontiguousarray(np.transpose(data, (1, 2, 0)))


def naip_groups(root: Path, holdout: bool = False) -> list[list[Path]]:
    """NAIP tile files below ``root`` grouped by ground (one file per year), in a fixed order;
    only the held-out cities with ``holdout``, else all others."""
    groups: dict[tuple[str, str], list[Path]] = {}
    for path in sorted((root / "naip_ca").glob("*.tif")):
        m = NAIP_NAME.match(path.name)
        if m is None:
            continue
        if (m["city"] in HOLDOUT_CITIES) != holdout:
            continue
        groups.setdefault((m["city"], m["n"]), []).append(path)
    return [paths for _, paths in sorted(groups.items())]


def srif_pairs(root: Path, holdout: bool = False,
               ) -> list[tuple[int, Path, Path, NDArray[np.float64]]]:
    """SRIF night-time pairs below ``root``: (n, visible file, thermal file, 3×3 visible →
    thermal affine); only ``SRIF_HOLDOUT`` with ``holdout``, else all others."""
    out = []
    for gt_path in sorted((root / "srif_nighttime_vis_thermal").glob("gt_*.txt")):
        n = int(gt_path.stem.split("_")[1])
        if (n in SRIF_HOLDOUT) != holdout:
            continue
        vis, ir = gt_path.parent / f"pair{n}_1.jpg", gt_path.parent / f"pair{n}_2.jpg"
        if vis.is_file() and ir.is_file():
            affine = np.loadtxt(gt_path).reshape(2, 3)
            out.append((n, vis, ir, np.vstack([affine, [0.0, 0.0, 1.0]]).astype(np.float64)))
    return out


def load_images(root: Path, holdout: bool = False) -> TrainingImages:
    """Load the training sources below ``root`` (= ``../shared/data/train``); a training pack
    file is read by ``lab.training.pack.load_sources``.

    ``holdout=True`` loads only the held-out NAIP cities and SRIF pairs (for evaluation).
    """
    naip = [[read_naip(p) for p in paths] for paths in naip_groups(root, holdout)]
    thermal: list[NDArray[np.uint8]] = []
    if not holdout:
        for path in sorted((root / "hit_uav_thermal").glob("*.jpg")):
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if img is not None:
                thermal.append(np.asarray(img, np.uint8))
    srif = []
    for _, vis_path, ir_path, affine in srif_pairs(root, holdout):
        vis = cv2.imread(str(vis_path), cv2.IMREAD_COLOR_RGB)
        ir = cv2.imread(str(ir_path), cv2.IMREAD_GRAYSCALE)
        if vis is not None and ir is not None:
            srif.append((np.asarray(vis, np.uint8), np.asarray(ir, np.uint8), affine))
    log.info("loaded %d NAIP grounds, %d thermal frames, %d SRIF pairs",
             len(naip), len(thermal), len(srif))
    return TrainingImages(naip, thermal, srif)


def rotation_about(axis: NDArray[np.float64], angle: float) -> NDArray[np.float64]:
    """Rodrigues rotation matrix."""
    k = axis / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def tilt_homography(size: int, tilt_deg: float, axis_deg: float, rotation_deg: float = 0.0,
                    scale: float = 1.0, shift: tuple[float, float] = (0.0, 0.0),
                    ) -> NDArray[np.float64]:
    """Homography of a square image seen by a camera tilted ``tilt_deg`` about an in-plane
    axis at ``axis_deg``, rotated and scaled about the centre; the centre stays (nearly) fixed.
    Pixel centres at integers; focal length = ``size`` px.
    """
    c = (size - 1) / 2.0
    f = float(size)
    K = np.array([[f, 0, 0], [0, f, 0], [0, 0, 1.0]])
    a = math.radians(axis_deg)
    R = rotation_about(np.array([math.cos(a), math.sin(a), 0.0]), math.radians(tilt_deg))
    H0 = K @ R @ np.linalg.inv(K)
    p = H0 @ np.array([0.0, 0.0, 1.0])
    recentre = np.array([[1, 0, -p[0] / p[2]], [0, 1, -p[1] / p[2]], [0, 0, 1.0]])
    rho = math.radians(rotation_deg)
    rs = scale * np.array([[math.cos(rho), -math.sin(rho), 0],
                           [math.sin(rho), math.cos(rho), 0], [0, 0, 1.0]])
    to_c = np.array([[1, 0, c + shift[0]], [0, 1, c + shift[1]], [0, 0, 1.0]])
    from_c = np.array([[1, 0, -c], [0, 1, -c], [0, 0, 1.0]])
    H = to_c @ rs @ recentre @ H0 @ from_c
    return H / H[2, 2]


def random_homography(rng: np.random.Generator, cfg: PairConfig) -> NDArray[np.float64]:
    """A camera tilt, axis, rotation, scale and shift drawn from ``cfg``. ``tilt_power`` > 1
    puts more mass at large tilts (2, the default: the density grows linearly with the tilt,
    as the solid angle of a cone of view directions does)."""
    u = rng.uniform()
    # sqrt for the default: u ** 0.5 differs from it in the last bit for about 1 draw in 1,000,
    # and the evaluation pairs and every shipped model's training stream use these draws
    tilt = cfg.max_tilt_deg * (math.sqrt(u) if cfg.tilt_power == 2.0
                               else u ** (1.0 / cfg.tilt_power))
    scale = math.exp(rng.uniform(*np.log(cfg.scale_range)))
    shift = tuple(rng.uniform(-cfg.size / 10, cfg.size / 10, 2))
    return tilt_homography(cfg.size, tilt, rng.uniform(0, 360),
                           rng.uniform(-cfg.max_rotation_deg, cfg.max_rotation_deg),
                           scale, (float(shift[0]), float(shift[1])))


def photometric(img: Array, rng: np.random.Generator, strength: float = 1.0) -> Array:
    """Random gamma, contrast, blur and noise on a [0, 1] image."""
    out: NDArray[np.float32] = np.asarray(
        np.clip(img, 0, 1) ** math.exp(rng.normal(0, 0.35 * strength)), np.float32)
    out = np.asarray((out - 0.5) * math.exp(rng.normal(0, 0.2 * strength)) + 0.5
                     + rng.normal(0, 0.05), np.float32)
    if rng.uniform() < 0.4 * strength:
        sigma = rng.uniform(0.3, 1.5)
        out = np.asarray(cv2.GaussianBlur(out, (0, 0), sigma), np.float32)
    if rng.uniform() < 0.5 * strength:
        out = np.asarray(out + rng.normal(0, rng.uniform(0.005, 0.04), out.shape), np.float32)
    return np.clip(out, 0, 1).astype(np.float32)


def thermal_like(bands: NDArray[np.uint8], rng: np.random.Generator) -> Array:
    """A thermal-like rendering of R, G, B, NIR: random band mix, often inverted, smoothed."""
    weights = rng.normal(0, 1, bands.shape[2])
    mixed = bands.astype(np.float32) @ np.asarray(weights, np.float32)
    img = normalize(mixed)
    if rng.uniform() < 0.5:
        img = 1.0 - img
    img = np.asarray(cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 2.0)), np.float32)
    return photometric(img, rng)


def synthetic_view(base: Array, rng: np.random.Generator) -> Array:
    """A synthetic other-modality view of a single-band image: random inversion, local
    contrast equalisation (CLAHE) and a blend with its gradient magnitude, which moves edges
    and flat regions the way a visible↔thermal change does; then photometric noise."""
    img = 1.0 - base if rng.uniform() < 0.5 else base
    u8 = (np.clip(img, 0, 1) * 255).astype(np.uint8)
    clahe = cv2.createCLAHE(clipLimit=float(rng.uniform(1.5, 4.0)), tileGridSize=(8, 8))
    eq = clahe.apply(u8).astype(np.float32) / 255.0
    gx = cv2.Sobel(eq, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(eq, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.sqrt(gx * gx + gy * gy)
    mag = mag / max(float(np.percentile(mag, 99)), 1e-6)
    alpha = float(rng.uniform(0.5, 1.0))
    out = np.asarray(alpha * eq + (1 - alpha) * np.clip(mag, 0, 1), np.float32)
    return photometric(out, rng)


def _valid_crop(shape: tuple[int, ...], size: int, rng: np.random.Generator) -> tuple[int, int]:
    h, w = shape[:2]
    return int(rng.integers(0, w - size + 1)), int(rng.integers(0, h - size + 1))


@dataclass(frozen=True)
class Pair:
    """A training/evaluation pair: images, dense ground truth and the drawn homography.

    ``H`` maps img1 px → img2 px (pixel centres at integers).
    """

    img1: Array
    img2: Array
    corr: Array
    valid: NDArray[np.bool_]
    H: NDArray[np.float64]


def make_pair(a_img: Array, b_img: Array, a_to_b: NDArray[np.float64],
              rng: np.random.Generator, cfg: PairConfig,
              b_valid: NDArray[np.bool_] | None = None) -> Pair:
    """Crop img1 from A, render img2 from B under a random homography, dense ground truth.

    ``b_valid`` (B's shape) marks where B has data; correspondences elsewhere are invalid.
    """
    s = cfg.size
    ox, oy = _valid_crop(a_img.shape, s, rng)
    img1 = a_img[oy:oy + s, ox:ox + s]
    H = random_homography(rng, cfg)  # img1 px → img2 px
    T1 = np.array([[1, 0, ox], [0, 1, oy], [0, 0, 1.0]])
    dst_to_b = a_to_b @ T1 @ np.linalg.inv(H)
    img2 = cv2.warpPerspective(b_img, dst_to_b, (s, s),
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    b_mask = np.ones(b_img.shape[:2], np.uint8) if b_valid is None else b_valid.astype(np.uint8)
    inside_b = cv2.warpPerspective(b_mask, dst_to_b, (s, s),
                                   flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP) > 0
    ys, xs = np.mgrid[0:s, 0:s].astype(np.float64)
    pts = np.stack([xs, ys, np.ones_like(xs)], axis=-1) @ H.T
    corr = (pts[..., :2] / pts[..., 2:3]).astype(np.float32)
    cx = np.clip(np.round(corr[..., 0]), 0, s - 1).astype(int)
    cy = np.clip(np.round(corr[..., 1]), 0, s - 1).astype(int)
    valid = ((corr[..., 0] >= 0) & (corr[..., 0] <= s - 1) & (corr[..., 1] >= 0)
             & (corr[..., 1] <= s - 1) & (pts[..., 2] > 0) & inside_b[cy, cx])
    return Pair(img1.astype(np.float32), img2.astype(np.float32), corr, valid, H)


class PairSampler:
    """Deterministic stream of training pairs: sample ``i`` depends only on (seed, i)."""

    def __init__(self, images: TrainingImages, cfg: PairConfig, seed: int = 0) -> None:
        self.images = images
        self.cfg = cfg
        self.seed = seed
        kinds = [k for k in cfg.weights if cfg.weights[k] > 0 and self._available(k)]
        if not kinds:
            raise ValueError("no training images found (NAIP, thermal or SRIF)")
        w = np.array([cfg.weights[k] for k in kinds])
        self.kinds, self.probs = kinds, w / w.sum()

    def _available(self, kind: str) -> bool:
        if kind.startswith("naip"):
            if kind == "naip_year":
                return any(len(g) > 1 for g in self.images.naip)
            return bool(self.images.naip)
        if kind in ("hit_thermal", "hit_synthetic"):
            return bool(self.images.thermal)
        if kind == "pseudo":
            return bool(self.images.pseudo)
        return bool(self.images.srif)

    def sample(self, index: int) -> tuple[str, Pair]:
        rng = np.random.default_rng([self.seed, index])
        kind = str(rng.choice(self.kinds, p=self.probs))
        if kind == "pseudo":
            p = self.images.pseudo[int(rng.integers(len(self.images.pseudo)))]
            return kind, make_pair(photometric(p.a, rng, 0.5), photometric(p.b, rng, 0.5),
                                   p.a_to_b, rng, self.cfg, p.b_valid)
        a, b, m = self._sources(kind, rng)
        return kind, make_pair(a, b, m, rng, self.cfg)

    def _sources(self, kind: str, rng: np.random.Generator) -> tuple[Array, Array,
                                                                      NDArray[np.float64]]:
        eye = np.eye(3)
        light = 0.5
        if kind.startswith("naip"):
            groups = self.images.naip
            if kind == "naip_year":
                groups = [g for g in groups if len(g) > 1]
            group = groups[int(rng.integers(len(groups)))]
            i = int(rng.integers(len(group)))
            tile = group[i]
            a = photometric(normalize(tile[:, :, :3]), rng, light)
            if kind == "naip_same":
                b = photometric(normalize(tile[:, :, :3]), rng)
            elif kind == "naip_year":
                other = group[(i + 1 + int(rng.integers(len(group) - 1))) % len(group)]
                b = photometric(normalize(other[:, :, :3]), rng)
            elif kind == "naip_nir":
                b = photometric(normalize(tile[:, :, 3]), rng)
            else:
                b = thermal_like(tile, rng)
            return a, b, eye
        if kind in ("hit_thermal", "hit_synthetic"):
            frame = self.images.thermal[int(rng.integers(len(self.images.thermal)))]
            base = normalize(frame)
            first = photometric(base, rng, light)
            second = photometric(base, rng) if kind == "hit_thermal" else synthetic_view(base, rng)
            return first, second, eye
        vis, ir, affine = self.images.srif[int(rng.integers(len(self.images.srif)))]
        return (photometric(normalize(to_grey(vis)), rng, light), photometric(normalize(ir), rng),
                affine)
