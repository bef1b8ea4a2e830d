"""Matching benchmark (paper §4.1–4.2): footprint IoU decisions per viewpoint change.

For each pair and each viewpoint angle the frame is tilted (``geometry.Tilt`` about a random
axis drawn from a seeded generator keyed by (seed, pair, angle)), the ground truth becomes
H_true' = H_true · T⁻¹, and every method estimates the tilted-frame → reference homography with
the shared matcher and RANSAC. The frame polygon evaluated is the part of the frame the
reference covers (``geometry.overlap_polygon``), carried through T. Each tilted frame is also
matched against the reference of a pair from another scene (a deterministic partner), which
gives the negatives.
"""

from __future__ import annotations

import logging
import time
import zlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from lab.bench import geometry as geo
from lab.bench.datasets import LoadedPair, PairSpec
from lab.bench.methods import Method
from lab.bench.metrics import (
    Counts,
    ErrorStats,
    Outcome,
    classify_negative,
    classify_positive,
)
from models.homography import HomographyConfig
from models.refine import RefineConfig
from models.register import RegisterConfig, register_frame
from models.types import Features

log = logging.getLogger(__name__)

VIEWPOINTS = (0.0, 30.0, 45.0)
BUDGETS = (2048, 6144)


@dataclass(frozen=True)
class MatchingConfig:
    viewpoints: tuple[float, ...] = VIEWPOINTS
    budgets: tuple[int, ...] = BUDGETS
    seed: int = 0
    fov_deg: float = 60.0
    negatives: bool = True
    homography: HomographyConfig = field(default_factory=HomographyConfig)
    refine_passes: int = 0  # warp-and-rematch passes on each accepted estimate (models.refine)


@dataclass(frozen=True)
class Sample:
    """A (possibly tilted) frame ready to be matched, with its ground truth."""

    pair_id: str
    dataset: str
    viewpoint: float
    axis_deg: float
    image: NDArray[np.generic] = field(repr=False)
    valid: NDArray[np.bool_] | None = field(repr=False)
    polygon: geo.Polygon = field(repr=False)  # evaluated region, tilted-frame coords
    corners: geo.Polygon = field(repr=False)  # the original frame corners, tilted coords
    centre: NDArray[np.float64] = field(repr=False)  # the original frame centre, tilted
    h_true: geo.Matrix = field(repr=False)  # tilted frame → reference
    ref_size: tuple[int, int] = (0, 0)


@dataclass(frozen=True)
class MatchRecord:
    """One method × budget × frame × reference decision."""

    method: str
    budget: int
    pair_id: str
    dataset: str
    viewpoint: float
    axis_deg: float
    kind: str  # "positive" | "negative"
    reference_id: str
    n_frame: int
    n_reference: int
    n_matches: int
    n_inliers: int
    accepted: bool
    reason: str
    iou: float  # positive: IoU with the true footprint; negative: overlap with the reference
    outcome: str
    centre_error_px: float
    corner_error_px: float
    extract_s: float
    match_s: float


def tilt_axis(seed: int, pair_id: str, viewpoint: float) -> float:
    """Deterministic random tilt axis in degrees for (seed, pair, angle)."""
    rng = np.random.default_rng([seed, zlib.crc32(pair_id.encode()), round(viewpoint * 100)])
    return float(rng.uniform(0.0, 360.0))


def make_sample(pair: LoadedPair, viewpoint: float, seed: int, fov_deg: float = 60.0) -> Sample:
    w, h = pair.frame_size
    axis = tilt_axis(seed, pair.spec.pair_id, viewpoint) if viewpoint else 0.0
    t, size = geo.tilt_homography(w, h, geo.Tilt(viewpoint, axis, fov_deg))
    image = pair.frame if viewpoint == 0 else geo.warp(pair.frame, t, size)
    base_valid = pair.frame_valid if pair.frame_valid is not None else np.ones((h, w), bool)
    valid: NDArray[np.bool_] | None = None
    if viewpoint != 0:
        # a pixel is valid only if every bilinear neighbour was: erode the warped mask by 1 px
        warped = np.asarray(geo.warp(base_valid.astype(np.uint8), t, size, nearest=True))
        valid = cv2.erode(warped, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT,
                          borderValue=0) > 0
    elif pair.frame_valid is not None:
        valid = pair.frame_valid
    polygon = geo.project_polygon(t, pair.footprint)
    corners = geo.project_polygon(t, geo.rectangle(w, h))
    if polygon is None or corners is None:
        raise ValueError(f"tilt {viewpoint}° sends {pair.spec.pair_id} behind the camera")
    centre, _ = geo.apply(t, np.array([[w / 2, h / 2]]))
    h_true = geo.normalized(pair.spec.h @ geo.inv(t))
    return Sample(pair.spec.pair_id, pair.spec.dataset, float(viewpoint), axis, image, valid,
                  polygon, corners, centre[0], h_true, pair.ref_size)


def negative_partners(pairs: Sequence[PairSpec]) -> dict[str, str]:
    """pair_id → pair_id of another scene, half-way round the list (deterministic)."""
    n = len(pairs)
    out: dict[str, str] = {}
    for i, p in enumerate(pairs):
        for step in range(n):
            q = pairs[(i + n // 2 + step) % n]
            if q.scene != p.scene:
                out[p.pair_id] = q.pair_id
                break
    return out


def _estimate(method: Method, frame: Features, ref: Features, config: MatchingConfig,
              sample: Sample, budget: int) -> tuple[int, int, geo.Matrix | None, str, float]:
    """(matches, inliers, homography or None, reason, seconds); with ``refine_passes`` an
    accepted homography goes through ``models.refine`` (its second-pass matching is the
    shared mutual-NN matcher, whatever the method's own matcher)."""
    t0 = time.perf_counter()
    cv2.setRNGSeed(config.seed)
    reg = register_frame(
        lambda img, valid: method.extract(img, valid, budget), sample.image, ref,
        RegisterConfig(homography=config.homography,
                       refine=RefineConfig(passes=config.refine_passes)
                       if config.refine_passes > 0 else None),
        valid=sample.valid, features=frame, matcher=method.match)
    return reg.first_matches, reg.homography.n_inliers, reg.homography.matrix, \
        reg.homography.reason, time.perf_counter() - t0


def evaluate_positive(sample: Sample, h_est: geo.Matrix | None,
                      ) -> tuple[float, Outcome, float, float]:
    """(IoU, outcome, centre error px, corner error px) of an estimate (None: rejected)."""
    if h_est is None:
        return 0.0, Outcome.FN, float("inf"), float("inf")
    est = geo.project_polygon(h_est, sample.polygon)
    true = geo.project_polygon(sample.h_true, sample.polygon)
    value = geo.iou(est, true)
    centre = float(geo.point_errors(h_est, sample.h_true, sample.centre[None])[0])
    corner = float(np.mean(geo.point_errors(h_est, sample.h_true, sample.corners)))
    outcome = classify_positive(est is not None, value)
    return value, outcome, centre, corner


def evaluate_negative(sample: Sample, h_est: geo.Matrix | None, ref_size: tuple[int, int],
                      ) -> tuple[float, Outcome]:
    """(overlap of the estimated footprint with the reference, outcome)."""
    if h_est is None:
        return 0.0, Outcome.TN
    est = geo.project_polygon(h_est, sample.polygon)
    if est is None or geo.polygon_area(est) <= 0:
        return 0.0, Outcome.TN
    inside = geo.polygon_area(geo.intersect(est, geo.rectangle(*ref_size)))
    overlap = inside / geo.polygon_area(est)
    return overlap, classify_negative(True, overlap)


def _groups(methods: Sequence[Method]) -> list[list[Method]]:
    """Methods sharing an extractor (e.g. ALIKED with and without LightGlue), in order."""
    groups: dict[str, list[Method]] = {}
    for m in methods:
        groups.setdefault(getattr(m, "extractor", m.name), []).append(m)
    return list(groups.values())


def run_matching(pairs: Sequence[LoadedPair], methods: Sequence[Method],
                 config: MatchingConfig,
                 on_step: Callable[[str], None] | None = None) -> list[MatchRecord]:
    """All records of the benchmark (methods × budgets × pairs × viewpoints × {+, −}).

    Methods with the same ``extractor`` share one feature extraction per image."""
    by_id = {p.spec.pair_id: p for p in pairs}
    partners = negative_partners([p.spec for p in pairs]) if config.negatives else {}
    samples = [make_sample(p, v, config.seed, config.fov_deg)
               for p in pairs for v in config.viewpoints]
    records: list[MatchRecord] = []
    for group in _groups(methods):
        extractor = group[0]
        for budget in config.budgets:
            refs: dict[str, Features] = {}

            def ref_features(pid: str, m: Method = extractor, k: int = budget,
                             cache: dict[str, Features] = refs) -> Features:
                if pid not in cache:
                    cache[pid] = m.extract(by_id[pid].reference, None, k)
                return cache[pid]

            for s in samples:
                t0 = time.perf_counter()
                frame = extractor.extract(s.image, s.valid, budget)
                t_ext = time.perf_counter() - t0
                ref = ref_features(s.pair_id)
                partner = partners.get(s.pair_id)
                for method in group:
                    nm, ni, h_est, reason, t_m = _estimate(method, frame, ref, config, s,
                                                           budget)
                    value, outcome, ce, co = evaluate_positive(s, h_est)
                    records.append(MatchRecord(
                        method.name, budget, s.pair_id, s.dataset, s.viewpoint, s.axis_deg,
                        "positive", s.pair_id, len(frame), len(ref), nm, ni,
                        h_est is not None, reason, value, outcome.value, ce, co, t_ext, t_m))
                    if partner is not None:
                        nref = ref_features(partner)
                        nm, ni, h_est, reason, t_m = _estimate(method, frame, nref, config,
                                                               s, budget)
                        value, outcome = evaluate_negative(s, h_est, by_id[partner].ref_size)
                        records.append(MatchRecord(
                            method.name, budget, s.pair_id, s.dataset, s.viewpoint,
                            s.axis_deg, "negative", partner, len(frame), len(nref), nm, ni,
                            h_est is not None, reason, value, outcome.value, float("nan"),
                            float("nan"), t_ext, t_m))
                    if on_step is not None:
                        on_step(f"{method.name}@{budget}")
    order = {m.name: i for i, m in enumerate(methods)}
    records.sort(key=lambda r: (order[r.method], -r.budget))
    return records


@dataclass(frozen=True)
class MatchingRow:
    """Aggregate of one method × budget × dataset group × viewpoint."""

    method: str
    budget: int
    dataset: str  # a dataset name or "all"
    viewpoint: float
    counts: Counts
    centre_error: ErrorStats  # over TPs
    corner_error: ErrorStats  # over TPs
    mean_frame_keypoints: float
    mean_inliers_positive: float
    median_extract_ms: float

    @property
    def precision(self) -> float:
        return self.counts.precision

    @property
    def recall(self) -> float:
        return self.counts.recall

    @property
    def f1(self) -> float:
        return self.counts.f1


def summarize(records: Iterable[MatchRecord], by_dataset: bool = True) -> list[MatchingRow]:
    groups: dict[tuple[str, int, str, float], list[MatchRecord]] = {}
    for r in records:
        keys = [(r.method, r.budget, "all", r.viewpoint)]
        if by_dataset:
            keys.append((r.method, r.budget, r.dataset, r.viewpoint))
        for k in keys:
            groups.setdefault(k, []).append(r)
    rows = []
    for (method, budget, dataset, vp), rs in groups.items():
        pos = [r for r in rs if r.kind == "positive"]
        tps = [r for r in pos if r.outcome == Outcome.TP.value]
        rows.append(MatchingRow(
            method, budget, dataset, vp, Counts.of([Outcome(r.outcome) for r in rs]),
            ErrorStats.of([r.centre_error_px for r in tps]),
            ErrorStats.of([r.corner_error_px for r in tps]),
            float(np.mean([r.n_frame for r in pos])) if pos else 0.0,
            float(np.mean([r.n_inliers for r in pos])) if pos else 0.0,
            float(np.median([r.extract_s for r in pos]) * 1000) if pos else float("nan")))
    return rows
