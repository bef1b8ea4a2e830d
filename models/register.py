"""Register an image against reference features: the one entry point for match → RANSAC →
warp-and-rematch refinement that every caller uses (the engine, ``irfix match``, the
benchmarks and evaluation).

- ``verify``: one hypothesis — match precomputed features, fit a homography.
- ``refine``: the refinement passes (``models.refine``) under a plausibility check, falling
  back to the first estimate when they do not verify.
- ``register_frame``: the whole stage for an image — every rotation × scale hypothesis
  (``models.rotation``), the best-verified one kept, then refined.

Coordinates: image px → reference px, origin at the top-left pixel corner.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from models.homography import HomographyConfig, HomographyResult, estimate_homography
from models.match import MatchConfig, Matches, MatchScan, match_features
from models.refine import MaskedExtract, RefineConfig, Refinement, refine_homography
from models.rotation import Hypothesis, rotate_image
from models.types import Features

Matrix = NDArray[np.float64]
Matcher = Callable[[Features, Features], Matches]
Check = Callable[[Matrix], str]
"""Why a homography (image px → reference px) is implausible, or "" when it is not."""


@dataclass(frozen=True)
class RegisterConfig:
    """Settings of the registration stage.

    Attributes:
        match: descriptor matching (mutual NN + ratio test).
        homography: RANSAC and the least-squares refit.
        refine: the warp-and-rematch passes; None skips them.
        rotations_deg: clockwise turns of the image to try (its heading unknown).
        scales: resize factors to try (its scale unknown); scales outer, rotations inner.
        early_accept_inliers: stop the hypothesis search once one has this many inliers.
    """

    match: MatchConfig = field(default_factory=MatchConfig)
    homography: HomographyConfig = field(default_factory=HomographyConfig)
    refine: RefineConfig | None = field(default_factory=RefineConfig)
    rotations_deg: tuple[float, ...] = (0.0,)
    scales: tuple[float, ...] = (1.0,)
    early_accept_inliers: int | None = None


@dataclass(frozen=True)
class Verification:
    """One matching pass and its homography.

    Attributes:
        matches: index pairs (image features, reference features).
        points0: (M, 2) matched image points, px.
        points1: (M, 2) matched reference points, px.
        homography: the RANSAC estimate from them (image px → reference px).
        match_ms, ransac_ms: time spent in each step.
        rows: how many of ``features`` (the strongest first) were matched.
    """

    matches: Matches
    points0: NDArray[np.float64]
    points1: NDArray[np.float64]
    homography: HomographyResult
    match_ms: float = 0.0
    ransac_ms: float = 0.0
    rows: int = 0


@dataclass(frozen=True)
class Staged:
    """Match the strongest ``keypoints`` first and keep that estimate when it has at least
    ``accept_inliers`` inliers and passes the check; else every keypoint (one pass over the
    similarities in all: the rows already compared are not compared again)."""

    keypoints: int = 1024
    accept_inliers: int = 60


def verify(features: Features, reference: Features, match_config: MatchConfig | None = None,
           homography_config: HomographyConfig | None = None,
           matcher: Matcher | None = None, staged: Staged | None = None,
           check: Check | None = None) -> Verification:
    """Match ``features`` to ``reference`` (``matcher``, default ``match_features``) and fit
    a homography to the matches. With ``staged`` (and no ``matcher``) the strongest
    keypoints go first (``Staged``); ``check`` then decides whether that estimate stands."""
    if staged is None or matcher is not None or staged.keypoints >= len(features):
        t0 = time.perf_counter()
        m = matcher(features, reference) if matcher else match_features(features, reference,
                                                                         match_config)
        return _fit(features, reference, m, homography_config, (time.perf_counter() - t0) * 1000,
                    len(features))
    scan = MatchScan(features, reference, match_config)
    t0 = time.perf_counter()
    first = _fit(features, reference, scan.matches(staged.keypoints), homography_config,
                 (time.perf_counter() - t0) * 1000, staged.keypoints)
    h = first.homography
    if (h.matrix is not None and h.n_inliers >= staged.accept_inliers
            and not (check and check(np.asarray(h.matrix, np.float64)))):
        return first
    t0 = time.perf_counter()
    out = _fit(features, reference, scan.matches(len(features)), homography_config,
               (time.perf_counter() - t0) * 1000, len(features))
    return dataclasses.replace(out, match_ms=out.match_ms + first.match_ms,
                               ransac_ms=out.ransac_ms + first.ransac_ms)


def _fit(features: Features, reference: Features, m: Matches,
         homography_config: HomographyConfig | None, match_ms: float,
         rows: int) -> Verification:
    """The homography of matches ``m`` (of the first ``rows`` features) as a
    ``Verification``."""
    t1 = time.perf_counter()
    p0 = features.xy[m.index0].astype(np.float64)
    p1 = reference.xy[m.index1].astype(np.float64)
    res = estimate_homography(p0, p1, homography_config)
    return Verification(m, p0, p1, res, match_ms, (time.perf_counter() - t1) * 1000, rows)


@dataclass(frozen=True)
class Refined:
    """Outcome of ``refine``: the estimate to use and what the passes did.

    Attributes:
        homography: the refined estimate when accepted, else the first.
        points0, points1: (M, 2) the matches behind ``homography`` (the refinement's when
            accepted; None when the first estimate stands).
        refinement: what ``models.refine.refine_homography`` returned.
        accepted: True when the refinement verified and passed ``check``.
        reason: why it was not accepted ("" when it was).
    """

    homography: HomographyResult
    points0: NDArray[np.float64] | None
    points1: NDArray[np.float64] | None
    refinement: Refinement
    accepted: bool
    reason: str = ""


def refine(extract: MaskedExtract, image: NDArray[np.generic], reference: Features,
           first: HomographyResult, config: RegisterConfig, *,
           valid: NDArray[np.bool_] | None = None, check: Check | None = None) -> Refined:
    """``config.refine``'s passes from the verified ``first``; the result replaces ``first``
    only when it verifies and ``check`` finds it plausible."""
    out = refine_homography(extract, image, reference, first, config.match, config.homography,
                            config.refine or RefineConfig(), valid=valid)
    reason = out.reason
    if out.accepted and out.homography.matrix is not None and check is not None:
        reason = check(out.homography.matrix)
    if not out.accepted or reason:
        return Refined(first, None, None, out, False, reason)
    return Refined(out.homography, out.points0, out.points1, out, True)


@dataclass(frozen=True)
class Registration:
    """Outcome of ``register_frame``.

    Attributes:
        homography: the final estimate (image px → reference px); ``matrix`` None when no
            hypothesis verified.
        points0, points1: (M, 2) the matches of the pass that gave ``homography``.
        first: the best hypothesis' estimate before refinement.
        first_matches: how many matches that hypothesis had.
        refined: what the refinement did (None when it did not run).
        rotation_deg: the winning rotation (None when none verified).
        scale: the winning scale (1 when none verified).
        tried: every hypothesis, in the order tried.
        reason: why nothing verified ("" when ``ok``).
    """

    homography: HomographyResult
    points0: NDArray[np.float64]
    points1: NDArray[np.float64]
    first: HomographyResult
    first_matches: int
    refined: Refined | None
    rotation_deg: float | None
    scale: float
    tried: tuple[Hypothesis, ...]
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.homography.matrix is not None and not self.reason

    @property
    def matches(self) -> int:
        return int(self.points0.shape[0])


def _hypotheses(config: RegisterConfig) -> list[tuple[float, float]]:
    if not config.rotations_deg or not config.scales:
        raise ValueError("registration needs at least one rotation and one scale")
    return [(s, r) for s in config.scales for r in config.rotations_deg]


def _turned_features(extract: MaskedExtract, image: NDArray[np.generic], rotation_deg: float,
                     scale: float) -> tuple[Features, float]:
    """Features of ``image`` turned and resized, keypoints mapped back to the original."""
    h, w = image.shape[:2]
    turned = rotate_image(image, rotation_deg, scale)
    feats = extract(turned.image, turned.valid)
    back = np.asarray(np.linalg.inv(turned.from_original), np.float64)
    xy = feats.transformed(back).astype(np.float32)
    return Features(xy, feats.scores, feats.descriptors, (w, h)), turned.rotation_deg


def search(extract: MaskedExtract, image: NDArray[np.generic], reference: Features,
           config: RegisterConfig, *, valid: NDArray[np.bool_] | None = None,
           features: Features | None = None, matcher: Matcher | None = None,
           ) -> tuple[Verification, float, float, tuple[Hypothesis, ...]]:
    """The hypothesis with the most RANSAC inliers: (its verification, rotation, scale,
    every hypothesis tried). ``features`` (of ``image`` as given) stand in for extraction
    when the only hypothesis is the identity; ``valid`` is the image's mask then."""
    hyps = _hypotheses(config)
    tried: list[Hypothesis] = []
    best: tuple[Verification, float, float] | None = None
    for scale, rotation in hyps:
        if hyps == [(1.0, 0.0)]:
            feats = features if features is not None else extract(image, valid)
            angle = 0.0
        else:
            feats, angle = _turned_features(extract, image, rotation, scale)
        v = verify(feats, reference, config.match, config.homography, matcher)
        tried.append(Hypothesis(angle, len(v.matches), v.homography.n_inliers, scale))
        if best is None or v.homography.n_inliers > best[0].homography.n_inliers:
            best = (v, angle, scale)
        if (config.early_accept_inliers is not None
                and v.homography.n_inliers >= config.early_accept_inliers):
            break
    assert best is not None  # at least one hypothesis ran
    return best[0], best[1], best[2], tuple(tried)


def register_frame(extract: MaskedExtract, image: NDArray[np.generic], reference: Features,
                   config: RegisterConfig | None = None, *,
                   valid: NDArray[np.bool_] | None = None, features: Features | None = None,
                   matcher: Matcher | None = None, check: Check | None = None) -> Registration:
    """Register ``image`` (its mask ``valid``) against ``reference``: search the hypotheses,
    check the winner, refine it.

    Args:
        extract: ``extract(image, valid) -> Features`` (``valid`` None or a canvas mask).
        features: precomputed features of ``image`` (used for the identity hypothesis).
        matcher: the first pass' matcher (default ``match_features``; the refinement always
            uses ``match_features``).
        check: a plausibility test of a homography; an implausible winner is a rejection,
            an implausible refinement falls back to the first estimate.
    """
    config = config or RegisterConfig()
    v, rotation, scale, tried = search(extract, image, reference, config, valid=valid,
                                       features=features, matcher=matcher)
    res = v.homography
    reason = res.reason
    if res.matrix is not None and check is not None:
        reason = check(res.matrix) or reason
    if res.matrix is None or reason:
        return Registration(res, v.points0, v.points1, res, len(v.matches), None, None, 1.0,
                            tried, reason or "no hypothesis verified")
    if config.refine is None:
        return Registration(res, v.points0, v.points1, res, len(v.matches), None, rotation,
                            scale, tried)
    r = refine(extract, image, reference, res, config, valid=valid, check=check)
    p0 = r.points0 if r.points0 is not None else v.points0
    p1 = r.points1 if r.points1 is not None else v.points1
    return Registration(r.homography, p0, p1, res, len(v.matches), r, rotation, scale, tried)

