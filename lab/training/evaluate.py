"""Feature evidence for the model card: MMA and homography accuracy on held-out real
aerial crops under known random homographies, for the trained model, the same network at
random initialisation and OpenCV SIFT — in one run, through the same matcher and RANSAC —
plus extraction time of a 640×512 frame, torch vs onnxruntime.

Held-out data (never sampled in training, see ``lab.training.data``): NAIP cities
``HOLDOUT_CITIES`` (RGB↔RGB and RGB↔NIR), SRIF night-time pairs ``SRIF_HOLDOUT``
(visible↔thermal), and the real GeoTIFF rasters of ``../shared/data/geotiff`` (RGB↔RGB).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from lab.training.data import (
    PairConfig,
    TrainingImages,
    load_images,
    make_pair,
    naip_groups,
    read_naip,
)
from models.homography import (
    HomographyConfig,
    HomographyResult,
    estimate_homography,
    jacobian,
)
from models.match import MatchConfig, match_features
from models.preprocess import normalize, to_grey
from models.refine import RefineConfig
from models.register import RegisterConfig, register_frame, verify
from models.rotation import ROTATIONS_45, rotate_image
from models.types import Features
from tiles.extract import erode_mask

log = logging.getLogger(__name__)
Extractor = Callable[[NDArray[np.float32]], Features]
MaskedExtractor = Callable[[NDArray[np.generic], NDArray[np.bool_] | None], Features]
THRESHOLDS_PX = (1, 3, 5)
GEOTIFFS = ("rasterio/cogeo.tif", "neon_osbs/OSBS_029.tif", "geowombat/rgbn.tif",
            "rasterio/RGB.byte.tif")
SUITES = ("naip-rgb", "naip-rgb-nir", "srif-vis-thermal", "geotiff-rgb")
"""The suites ``eval_pairs`` yields, in its order (``validation_pairs``: the first two)."""


@dataclass(frozen=True)
class PairResult:
    """Outcome of one evaluation pair for one method."""

    matches: int
    mma: tuple[float, ...]
    corner_error_px: float  # inf when no homography was accepted


@dataclass(frozen=True)
class SearchRow:
    """A hypothesis-search row: the plain method whose second-image features it reuses, a
    masked extractor for the first image, the hypotheses (scales × rotations), and whether
    the winner goes through the warp-and-rematch refinement (``models.refine``)."""

    base: str
    extract: MaskedExtractor
    rotations_deg: tuple[float, ...] = ROTATIONS_45
    scales: tuple[float, ...] = (1.0,)
    refine: bool = False


@dataclass(frozen=True)
class TwoSided:
    """A row whose two images are extracted differently: ``first`` for the first image (the
    frame), ``second`` for the second (the reference, which the service indexes offline, e.g.
    at several scales)."""

    first: Extractor
    second: Extractor


Method = Extractor | TwoSided


def sides(method: Method) -> tuple[Extractor, Extractor]:
    """The extractors of a row's first and second image."""
    if isinstance(method, TwoSided):
        return method.first, method.second
    return method, method


@dataclass(frozen=True)
class EvalPair:
    suite: str
    img1: NDArray[np.float32]
    img2: NDArray[np.float32]
    H: NDArray[np.float64]  # img1 px → img2 px, pixel-corner convention


def _corner_h(H_centre: NDArray[np.float64]) -> NDArray[np.float64]:
    """Homography in pixel-centre convention → pixel-corner convention."""
    t = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    return t @ H_centre @ np.linalg.inv(t)


def validation_pairs(data_root: Path, n_per_suite: int, size: int = 256,
                     seed: int = 4321, draws: int = 1, first_draw: int = 0,
                     ) -> Iterator[EvalPair]:
    """Deterministic pairs from the *training* NAIP cities (RGB↔RGB, RGB↔NIR), for choosing
    settings without looking at the held-out pairs; grounds evenly spread over the cities.
    ``draws`` / ``first_draw`` as in ``eval_pairs``."""
    cfg = PairConfig(size=size)
    groups = naip_groups(data_root / "train", holdout=False)
    picks = np.linspace(0, len(groups) - 1, num=min(n_per_suite, len(groups))).astype(int)
    for draw in _draw_seeds(seed, draws, first_draw):
        for i in picks:
            yield from _naip_pairs(read_naip(groups[int(i)][0]), draw, int(i), cfg)


def _draw_seeds(seed: int, draws: int, first_draw: int) -> range:
    """The seeds of draws ``first_draw`` … ``first_draw + draws − 1`` (draw 0 is ``seed``
    itself, so one draw from 0 gives the pairs every earlier run scored)."""
    if draws < 1 or first_draw < 0:
        raise ValueError(f"draws must be >= 1 and first_draw >= 0, got {draws}, {first_draw}")
    return range(seed + first_draw, seed + first_draw + draws)


def _naip_pairs(tile: NDArray[np.generic], seed: int, index: int,
                cfg: PairConfig) -> Iterator[EvalPair]:
    """The RGB↔RGB and RGB↔NIR pairs of one NAIP tile (R, G, B, NIR), seeded by
    (``seed``, ``index``)."""
    a = normalize(tile[:, :, :3])
    for k, (suite, b) in enumerate((("naip-rgb", a),
                                    ("naip-rgb-nir", normalize(tile[:, :, 3])))):
        p = make_pair(a, b, np.eye(3), np.random.default_rng([seed, index, k]), cfg)
        yield EvalPair(suite, p.img1, p.img2, _corner_h(p.H))


def eval_pairs(data_root: Path, n_per_suite: int, size: int = 256,
               seed: int = 1234, draws: int = 1, first_draw: int = 0,
               ) -> Iterator[EvalPair]:
    """Deterministic held-out pairs of every suite (``data_root`` = ``../shared/data``).

    Each held-out image gives one pair per draw (its own random crop and homography, seeded
    by ``seed`` + the draw's number): ``draws`` > 1 scores more pairs of the same held-out
    ground, and ``first_draw`` ≥ 1 skips the draw-0 pairs earlier runs already looked at.
    """
    cfg = PairConfig(size=size)
    held: TrainingImages = load_images(data_root / "train", holdout=True)
    small = PairConfig(size=min(size, 256))
    geotiffs = [(name, normalize(read_naip(data_root / "geotiff" / name)[:, :, :3]))
                for name in GEOTIFFS if (data_root / "geotiff" / name).is_file()]
    for draw in _draw_seeds(seed, draws, first_draw):
        for i, group in enumerate(held.naip[:n_per_suite]):
            yield from _naip_pairs(group[0], draw, i, cfg)
        for j, (vis, ir, affine) in enumerate(held.srif[:n_per_suite]):
            p = make_pair(normalize(to_grey(vis)), normalize(ir), affine,
                          np.random.default_rng([draw, 10_000 + j]), small)
            yield EvalPair("srif-vis-thermal", p.img1, p.img2, _corner_h(p.H))
        k = 0
        for _, img in geotiffs:
            for _ in range(max(1, n_per_suite // len(GEOTIFFS))):
                p = make_pair(img, img, np.eye(3), np.random.default_rng([draw, 20_000 + k]),
                              cfg)
                k += 1
                yield EvalPair("geotiff-rgb", p.img1, p.img2, _corner_h(p.H))


def local_stretch(H: NDArray[np.float64], x: float, y: float) -> float:
    """Largest local scale change of ``H`` at (x, y), in any direction: max(σ1, 1/σ2) of its
    Jacobian there (1 = no change; 2 = some direction doubled or halved)."""
    sv = np.linalg.svd(jacobian(H, x, y), compute_uv=False)
    return float(max(sv[0], 1.0 / max(sv[1], 1e-12)))


def stretch_suite(pair: EvalPair, threshold: float) -> str:
    """``pair.suite`` qualified by its centre's ``local_stretch`` against ``threshold``."""
    c = pair.img1.shape[0] / 2.0
    side = "≤" if local_stretch(pair.H, c, c) <= threshold else ">"
    return f"{pair.suite} (stretch {side} {threshold:g})"


def score_matches(p1: NDArray[np.float64], p2: NDArray[np.float64], H: NDArray[np.float64],
                  size: int, hconfig: HomographyConfig,
                  estimated: HomographyResult | None = None) -> PairResult:
    """MMA of matched points p1 → p2 under the true ``H`` and the corner error of the
    homography estimated from them (``estimated`` when already fitted; ``size`` = side of
    the square first image)."""
    if len(p1) == 0:
        return PairResult(0, tuple(0.0 for _ in THRESHOLDS_PX), float("inf"))
    proj = cv2.perspectiveTransform(p1[None], H)[0]
    err = np.linalg.norm(proj - p2, axis=1)
    mma = tuple(float((err <= t).mean()) for t in THRESHOLDS_PX)
    res = estimated if estimated is not None else estimate_homography(p1, p2, hconfig)
    corner = float("inf")
    if res.matrix is not None:
        c = np.array([[0, 0], [size, 0], [size, size], [0, size]], np.float64)[None]
        corner = float(np.linalg.norm(cv2.perspectiveTransform(c, res.matrix)[0]
                                      - cv2.perspectiveTransform(c, H)[0], axis=1).mean())
    return PairResult(len(p1), mma, corner)


def score_pair(f1: Features, f2: Features, H: NDArray[np.float64], size: int,
               hconfig: HomographyConfig, match_config: MatchConfig | None = None) -> PairResult:
    v = verify(f1, f2, match_config, hconfig)
    return score_matches(v.points0, v.points1, H, size, hconfig, v.homography)


def score_rotation_search(extract: MaskedExtractor, img1: NDArray[np.float32], f2: Features,
                          H: NDArray[np.float64], size: int, hconfig: HomographyConfig,
                          rotations_deg: tuple[float, ...] = ROTATIONS_45,
                          scales: tuple[float, ...] = (1.0,), refine: bool = False,
                          match_config: MatchConfig | None = None) -> PairResult:
    """``score_pair`` with the first image registered under every hypothesis (scales ×
    rotations, ``models.register``); the one with the most RANSAC inliers is scored (no
    ground truth used in the choice), after the refinement pass when ``refine`` and it is
    accepted."""
    config = RegisterConfig(match=match_config or MatchConfig(), homography=hconfig,
                            refine=RefineConfig() if refine else None,
                            rotations_deg=tuple(rotations_deg), scales=tuple(scales))
    reg = register_frame(extract, img1, f2, config)
    return score_matches(reg.points0, reg.points1, H, size, hconfig)


def sift_extractor(max_keypoints: int) -> Extractor:
    return unmasked(sift_masked_extractor(max_keypoints))


def sift_masked_extractor(max_keypoints: int) -> MaskedExtractor:
    """OpenCV SIFT; the mask (eroded by 4 px) keeps keypoints off a warped canvas' border."""
    sift = cv2.SIFT_create(nfeatures=max_keypoints)  # type: ignore[attr-defined]

    def run(img01: NDArray[np.generic], valid: NDArray[np.bool_] | None) -> Features:
        u8 = (np.clip(np.asarray(img01, np.float32), 0, 1) * 255).astype(np.uint8)
        mask = None if valid is None else erode_mask(valid, 4).astype(np.uint8) * 255
        kps, desc = sift.detectAndCompute(u8, mask)
        h, w = u8.shape
        if desc is None or not kps:
            return Features.empty(128, (w, h))
        desc = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-8)
        xy = np.array([k.pt for k in kps], np.float32) + 0.5
        return Features(xy, np.array([k.response for k in kps], np.float32),
                        desc.astype(np.float32), (w, h))

    return run


def unmasked(masked: MaskedExtractor) -> Extractor:
    """The extractor on whole images (no nodata mask)."""
    return lambda img01: masked(img01, None)


def onnx_extractor(path: Path, max_keypoints: int) -> Extractor:
    return unmasked(onnx_masked_extractor(path, max_keypoints))


def onnx_masked_extractor(path: Path, max_keypoints: int) -> MaskedExtractor:
    """LLFE on onnxruntime; the mask keeps keypoints off a rotated canvas' empty corners."""
    from models.runtime import load_model

    model = load_model(str(path))

    def run(img: NDArray[np.generic], valid: NDArray[np.bool_] | None) -> Features:
        return model.extract(img, valid=valid, max_keypoints=max_keypoints)

    return run


def summarise(results: list[PairResult]) -> dict[str, float]:
    arr = np.array([r.mma for r in results])
    corner = np.array([r.corner_error_px for r in results])
    out = {f"mma@{t}": float(arr[:, i].mean()) for i, t in enumerate(THRESHOLDS_PX)}
    for t in (3, 5, 10):
        out[f"hacc@{t}"] = float((corner <= t).mean())
    out["corner_median_px"] = float(np.median(corner))  # inf when most pairs failed
    out["matches"] = float(np.mean([r.matches for r in results]))
    out["pairs"] = float(len(results))
    return out


Scored = dict[str, dict[str, list[PairResult]]]
"""{suite: {method: the pairs' results, in pair order}} (``score_all``)."""


def score_all(data_root: Path, methods: dict[str, Method], n_per_suite: int,
              hconfig: HomographyConfig | None = None,
              rotation_methods: dict[str, SearchRow] | None = None,
              stretch_threshold: float | None = None, split: str = "holdout",
              match_config: MatchConfig | None = None, draws: int = 1, first_draw: int = 0,
              suites: Sequence[str] | None = None) -> Scored:
    """Every pair's result for every method: ``evaluate`` before its summaries (the same
    arguments); pairs come in one order, so two methods' lists pair up."""
    hconfig = hconfig or HomographyConfig()
    per: Scored = {}
    base_of: dict[str, str] = {}  # suite → the suite it is a group of (itself for a base)
    if split not in ("holdout", "validation"):
        raise ValueError(f"split must be 'holdout' or 'validation', got {split!r}")
    pairs = eval_pairs if split == "holdout" else validation_pairs
    for pair in pairs(data_root, n_per_suite, draws=draws, first_draw=first_draw):
        if suites is not None and pair.suite not in suites:
            continue
        size = pair.img1.shape[0]
        names = [pair.suite]
        if stretch_threshold is not None and pair.suite.endswith("-rgb"):
            names.append(stretch_suite(pair, stretch_threshold))
        for suite in names:
            base_of.setdefault(suite, pair.suite)
        second: dict[str, Features] = {}
        rows: dict[str, PairResult] = {}
        for name, method in methods.items():
            first, other = sides(method)
            f1, second[name] = first(pair.img1), other(pair.img2)
            rows[name] = score_pair(f1, second[name], pair.H, size, hconfig, match_config)
        for name, row in (rotation_methods or {}).items():
            rows[name] = score_rotation_search(row.extract, pair.img1, second[row.base], pair.H,
                                               size, hconfig, row.rotations_deg, row.scales,
                                               row.refine, match_config)
        for suite in names:
            for name, result in rows.items():
                per.setdefault(suite, {}).setdefault(name, []).append(result)
    bases = list(dict.fromkeys(base_of.values()))
    order = sorted(per, key=lambda s: (bases.index(base_of[s]), s))  # groups after their base
    return {s: per[s] for s in order}


def evaluate(data_root: Path, methods: dict[str, Method], n_per_suite: int,
             hconfig: HomographyConfig | None = None,
             rotation_methods: dict[str, SearchRow] | None = None,
             stretch_threshold: float | None = None, split: str = "holdout",
             match_config: MatchConfig | None = None, draws: int = 1, first_draw: int = 0,
             suites: Sequence[str] | None = None,
             ) -> dict[str, dict[str, dict[str, float]]]:
    """{suite: {method: metrics}} over the held-out pairs (``split`` "holdout"), or over
    ``validation_pairs`` from the training cities (``split`` "validation"). A ``TwoSided``
    method extracts the two images of a pair differently.

    ``rotation_methods`` maps a row name to a ``SearchRow`` (hypothesis search). With
    ``stretch_threshold`` the RGB↔RGB pairs are also scored in two extra suites, split by how
    much their homography stretches the image centre (``local_stretch``). ``match_config``
    is the matcher of every row (default ``MatchConfig()``). ``draws`` / ``first_draw``
    choose the draws of pairs (``eval_pairs``); ``suites`` keeps only the suites named.
    """
    scored = score_all(data_root, methods, n_per_suite, hconfig, rotation_methods,
                       stretch_threshold, split, match_config, draws, first_draw, suites)
    return summarise_all(scored)


def summarise_all(scored: Scored) -> dict[str, dict[str, dict[str, float]]]:
    """``summarise`` of every suite and method of ``score_all``'s results."""
    return {s: {m: summarise(r) for m, r in rows.items()} for s, rows in scored.items()}


def sign_test_p(wins: int, losses: int) -> float:
    """Two-sided exact sign test (McNemar's exact test on the discordant pairs): the chance
    of a split at least this uneven if either side were equally likely to win each pair."""
    n = wins + losses
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(wins, losses) + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def compare(scored: Scored, baseline: str, metric: str = "mma@3", corner_px: float = 3.0,
            resamples: int = 2000, seed: int = 0) -> dict[str, dict[str, dict[str, float]]]:
    """Each method against ``baseline`` on the same pairs, per suite: the mean difference in
    ``metric`` with a 95 % paired-bootstrap interval, and the pairs whose homography only
    one of the two gets within ``corner_px`` (``wins`` / ``losses``, with their sign-test
    p). Suites without ``baseline`` are left out."""
    index = {f"mma@{t}": i for i, t in enumerate(THRESHOLDS_PX)}
    if metric not in index:
        raise ValueError(f"metric must be one of {sorted(index)}, got {metric!r}")
    rng = np.random.default_rng(seed)
    out: dict[str, dict[str, dict[str, float]]] = {}
    for suite, rows in scored.items():
        if baseline not in rows:
            continue
        base = rows[baseline]
        boot = rng.integers(0, len(base), size=(resamples, len(base)))
        ok_base = np.array([b.corner_error_px <= corner_px for b in base])
        for name, results in rows.items():
            if name == baseline:
                continue
            diff = np.array([r.mma[index[metric]] - b.mma[index[metric]]
                             for r, b in zip(results, base, strict=True)])
            ok = np.array([r.corner_error_px <= corner_px for r in results])
            wins, losses = int((ok & ~ok_base).sum()), int((~ok & ok_base).sum())
            means = diff[boot].mean(axis=1)
            out.setdefault(suite, {})[name] = {
                "pairs": float(len(diff)), f"{metric} diff": float(diff.mean()),
                "ci_low": float(np.quantile(means, 0.025)),
                "ci_high": float(np.quantile(means, 0.975)),
                "wins": float(wins), "losses": float(losses),
                "sign_test_p": sign_test_p(wins, losses)}
    return out


def compare_markdown(table: dict[str, dict[str, dict[str, float]]], baseline: str,
                     metric: str = "mma@3", corner_px: float = 3.0) -> str:
    """``compare``'s table as markdown."""
    lines = [f"| suite | method | pairs | {metric.upper()} − {baseline} [95 % CI] | "
             f"H within {corner_px:g} px: only this / only {baseline} | sign-test p |",
             "|---|---|---|---|---|---|"]
    for suite, rows in table.items():
        for name, r in rows.items():
            lines.append(f"| {suite} | {name} | {r['pairs']:.0f} | {r[f'{metric} diff']:+.3f} "
                         f"[{r['ci_low']:+.3f}, {r['ci_high']:+.3f}] | {r['wins']:.0f} / "
                         f"{r['losses']:.0f} | {r['sign_test_p']:.2f} |")
    return "\n".join(lines)


STRETCH_BINS = (1.0, 1.3, 1.7, 2.2, float("inf"))
"""Edges of the ``stretch_breakdown`` bins (``local_stretch`` of the true homography)."""
REPEAT_PX, MATCH_PX = 2.0, 3.0


def _stretch_label(lo: float, hi: float) -> str:
    return f"{lo:g}–{hi:g}" if np.isfinite(hi) else f"≥ {lo:g}"


def _descriptor_neighbours(f1: Features, f2: Features, proj: NDArray[np.float64],
                           ) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.float32]]:
    """For each keypoint of ``f1`` (true positions ``proj`` in the second image): the distance
    to the nearest detection of ``f2`` (inf when there is none), whether its descriptor's
    nearest neighbour in ``f2`` lies within ``MATCH_PX`` of ``proj``, and its cosine
    similarity to the nearest detection's descriptor."""
    n = len(f1)
    if len(f2) == 0:
        return np.full(n, np.inf), np.zeros(n, bool), np.zeros(n, np.float32)
    dist = np.linalg.norm(proj[:, None] - f2.xy[None].astype(np.float64), axis=2)
    sim = np.asarray(f1.descriptors.astype(np.float32, copy=False)
                     @ f2.descriptors.astype(np.float32, copy=False).T, np.float32)
    rows = np.arange(n)
    return (dist.min(axis=1), dist[rows, sim.argmax(axis=1)] <= MATCH_PX,
            sim[rows, dist.argmin(axis=1)])


def stretch_breakdown(data_root: Path, methods: dict[str, Extractor], n_per_suite: int,
                      split: str = "validation", edges: Sequence[float] = STRETCH_BINS,
                      match_config: MatchConfig | None = None,
                      ) -> dict[str, dict[str, dict[str, float]]]:
    """{method: {stretch bin: counts and shares}} over the RGB↔RGB pairs: which of the first
    image's keypoints that land inside the second (4 px from its border) are *repeatable* (a
    detection of the second image within ``REPEAT_PX`` of where the true homography puts them)
    and which are *correctly matched* (matched within ``MATCH_PX``), binned by the true
    homography's ``local_stretch`` at the keypoint. It separates the detector's share of a
    loss under tilt from the descriptor's (``matched | repeatable``). For the repeatable
    keypoints it also gives the share whose descriptor's nearest neighbour among all the
    second image's keypoints lies within ``MATCH_PX`` of the true position (``nn_correct``:
    the descriptor alone, before the mutual and ratio tests), and the median cosine
    similarity between a keypoint's descriptor and that of the detection at its true position
    (``true_similarity``: how much the description changes under the stretch)."""
    pairs = eval_pairs if split == "holdout" else validation_pairs
    counts: dict[str, np.ndarray] = {m: np.zeros((len(edges) - 1, 4)) for m in methods}
    sims: dict[str, list[list[NDArray[np.float32]]]] = {
        m: [[] for _ in range(len(edges) - 1)] for m in methods}
    for pair in pairs(data_root, n_per_suite):
        if not pair.suite.endswith("-rgb"):
            continue
        h, w = pair.img2.shape[:2]
        for name, extract in methods.items():
            f1, f2 = extract(pair.img1), extract(pair.img2)
            if len(f1) == 0:
                continue
            proj = cv2.perspectiveTransform(f1.xy[None].astype(np.float64), pair.H)[0]
            inside = ((proj >= 4) & (proj < np.array([w - 4, h - 4]))).all(axis=1)
            nearest, nn_ok, true_sim = _descriptor_neighbours(f1, f2, proj)
            m = match_features(f1, f2, match_config)
            good = np.zeros(len(f1), bool)
            err = np.linalg.norm(proj[m.index0] - f2.xy[m.index1], axis=1)
            good[m.index0[err <= MATCH_PX]] = True
            stretch = np.array([local_stretch(pair.H, float(x), float(y)) for x, y in f1.xy])
            for b in range(len(edges) - 1):
                k = inside & (stretch >= edges[b]) & (stretch < edges[b + 1])
                rep = k & (nearest <= REPEAT_PX)
                counts[name][b] += (k.sum(), rep.sum(), (k & good).sum(), (rep & nn_ok).sum())
                sims[name][b].append(true_sim[rep])
    out: dict[str, dict[str, dict[str, float]]] = {}
    for name, c in counts.items():
        out[name] = {}
        for b, (visible, repeat, matched, nn) in enumerate(c):
            rep_sims = np.concatenate(sims[name][b]) if sims[name][b] else np.zeros(0)
            out[name][_stretch_label(edges[b], edges[b + 1])] = {
                "visible": float(visible), "repeatable": float(repeat / max(visible, 1)),
                "matched": float(matched / max(visible, 1)),
                "matched_given_repeatable": float(matched / max(repeat, 1)),
                "nn_correct_given_repeatable": float(nn / max(repeat, 1)),
                "true_similarity": float(np.median(rep_sims)) if len(rep_sims) else float("nan")}
    return out


def stretch_markdown(table: dict[str, dict[str, dict[str, float]]]) -> str:
    lines = ["| method | local stretch | visible keypoints | repeatable (≤ 2 px) | "
             "correctly matched (≤ 3 px) | matched ∣ repeatable | descriptor NN correct ∣ "
             "repeatable | true-partner similarity (median) |",
             "|---|---|---|---|---|---|---|---|"]
    for name, bins in table.items():
        for label, v in bins.items():
            lines.append(f"| {name} | {label} | {v['visible']:.0f} | {v['repeatable']:.2f} | "
                         f"{v['matched']:.2f} | {v['matched_given_repeatable']:.2f} | "
                         f"{v['nn_correct_given_repeatable']:.2f} | "
                         f"{v['true_similarity']:.3f} |")
    return "\n".join(lines)


def rotation_pairs(data_root: Path, n_tiles: int, angles_deg: Sequence[float],
                   side: int = 180) -> Iterator[tuple[float, EvalPair]]:
    """Held-out NAIP RGB tiles against themselves turned in-plane by each angle (no tilt, no
    scale): the central ``side``² of the tile vs the central ``side``² of the turned tile, so
    neither image has empty pixels (``side`` ≤ 256/√2)."""
    held = load_images(data_root / "train", holdout=True)
    for group in held.naip[:n_tiles]:
        img = normalize(group[0][:, :, :3])
        h, w = img.shape
        ox, oy = (w - side) // 2, (h - side) // 2
        crop1 = np.array([[1, 0, -ox], [0, 1, -oy], [0, 0, 1.0]])
        img1 = np.ascontiguousarray(img[oy:oy + side, ox:ox + side])
        for angle in angles_deg:
            turned = rotate_image(img, angle)
            th, tw = turned.image.shape[:2]
            x0, y0 = (tw - side) // 2, (th - side) // 2
            crop2 = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
            img2 = np.asarray(turned.image, np.float32)[y0:y0 + side, x0:x0 + side]
            H = crop2 @ turned.from_original @ np.linalg.inv(crop1)
            yield float(angle), EvalPair("naip-rgb-rotation", img1,
                                         np.ascontiguousarray(img2), H)


def rotation_sweep(data_root: Path, methods: dict[str, Extractor], n_tiles: int,
                   angles_deg: Sequence[float] = (0, 15, 30, 45, 60, 90, 135, 180),
                   hconfig: HomographyConfig | None = None,
                   ) -> dict[str, dict[str, dict[str, float]]]:
    """{method: {angle: metrics}}: the in-plane rotation a method tolerates."""
    hconfig = hconfig or HomographyConfig()
    per: dict[str, dict[str, list[PairResult]]] = {}
    for angle, pair in rotation_pairs(data_root, n_tiles, angles_deg):
        for name, extract in methods.items():
            per.setdefault(name, {}).setdefault(f"{angle:g}", []).append(
                score_pair(extract(pair.img1), extract(pair.img2), pair.H,
                           pair.img1.shape[0], hconfig))
    return {m: {a: summarise(r) for a, r in d.items()} for m, d in per.items()}


def sweep_markdown(sweep: dict[str, dict[str, dict[str, float]]], metric: str = "mma@3") -> str:
    angles = list(next(iter(sweep.values())))
    lines = [f"| {metric} vs in-plane rotation | " + " | ".join(f"{a}°" for a in angles) + " |",
             "|---|" + "---|" * len(angles)]
    for m, d in sweep.items():
        lines.append(f"| {m} | " + " | ".join(f"{d[a][metric]:.2f}" for a in angles) + " |")
    return "\n".join(lines)


def time_extraction(methods: dict[str, Extractor], repeats: int = 5,
                    shape: tuple[int, int] = (512, 640)) -> dict[str, float]:
    """Median ms per extraction of one real-looking 640×512 image."""
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.random(shape, dtype=np.float32), (0, 0), 2.0)
    img = normalize(img)
    out = {}
    for name, fn in methods.items():
        fn(img)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn(img)
            times.append((time.perf_counter() - t0) * 1000)
        out[name] = float(np.median(times))
    return out


def torch_extractor(checkpoint: Path | None, net_name: str, max_keypoints: int) -> Extractor:
    """The same pipeline with the network on torch (for the timing comparison)."""
    import torch

    from lab.training.export import load_checkpoint
    from lab.training.network import CONFIGS, ExportWrapper, LLFENet
    from models.keypoints import DetectorConfig, detect

    net = load_checkpoint(checkpoint) if checkpoint else LLFENet(CONFIGS[net_name]).eval()
    wrapper = ExportWrapper(net).eval()
    cfg = DetectorConfig(max_keypoints=max_keypoints)

    def run(img01: NDArray[np.float32]) -> Features:
        with torch.no_grad():
            d, h = wrapper(torch.from_numpy(img01)[None, None])
        return detect(d[0].numpy(), h[0, 0].numpy(), cfg)

    return run


def markdown(results: dict[str, dict[str, dict[str, float]]]) -> str:
    lines = ["| suite | method | pairs | matches | MMA@1 | MMA@3 | MMA@5 | H acc@3 | H acc@5 |"
             " H acc@10 | corner err median px |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for suite, d in results.items():
        for m, r in d.items():
            lines.append(
                f"| {suite} | {m} | {r['pairs']:.0f} | {r['matches']:.0f} | {r['mma@1']:.3f} | "
                f"{r['mma@3']:.3f} | {r['mma@5']:.3f} | {r['hacc@3']:.2f} | {r['hacc@5']:.2f} | "
                f"{r['hacc@10']:.2f} | {r.get('corner_median_px', float('nan')):.3f} |")
    return "\n".join(lines)
