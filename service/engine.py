"""Localization engine: one IR frame + a rough prior → a ``Fix`` (usable without HTTP).

Stages, each a pure function with frozen dataclasses between them:

1. ``prepare_frame`` — rescale the frame to the reference GSD when altitude and field of view
   are known (else under scale hypotheses √2 apart within 2× of the reference GSD: the model
   tolerates about 1.5× of scale change), then rotate it north-up for a heading hypothesis
   (``heading_deg`` when given, else every 45°, the 90° ones first: the model tolerates about
   ±30° of rotation, see ``models.rotation``);
2. extraction — any ``tiles.extract.FeatureExtractor`` (LLFE on onnxruntime, or SIFT);
3. ``candidate_tiles`` / ``gather_reference`` — the tiles of a reference cache around the prior
   (radius from ``prior_sigma_m``), merged into one feature set in working-frame pixels, each
   point kept once (by the tile whose centre is nearest), so frames spanning tile borders match;
4. ``estimate`` — mutual-NN matching and USAC MAGSAC++ homography (with
   ``models.homography``'s least-squares refit), plausibility checks;
   then ``refine_estimate`` — the winning hypothesis' frame is warped onto the reference grid
   with that homography and matched again (``refine_passes`` times, ``models.refine``), each
   pass kept when it verifies at least half as many inliers as the estimate before it;
5. ``homography_covariance`` — reprojection RMSE and the 2×2 position covariance of the frame
   centre, propagated from the inlier residuals through the homography's Jacobian;
6. ``make_fix`` — frame centre → map → WGS 84, footprint, heading, status.

A frame that cannot be localized is a normal ``Fix`` with ``status`` ``no_match`` /
``out_of_coverage`` and a ``reason``; only programming or configuration errors raise.

Every frame has a time budget (``EngineConfig.frame_budget_s``): the hypotheses run in order
of likelihood (``hypothesis_order``), and no hypothesis, refinement or dense stage starts once
the budget is spent; a hypothesis already started runs to its end. ``diagnostics["budget"]``
says how much was spent and tried.

Pixel coordinates everywhere have their origin at the top-left pixel *corner*.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from models.dense import DenseConfig, DenseResult, register_dense
from models.errors import ImageInputError
from models.homography import (
    HomographyConfig,
    HomographyResult,
    corner_to_index,
    jacobian,
    similarity_normaliser,
)
from models.match import MatchConfig
from models.refine import RefineConfig
from models.register import RegisterConfig, Staged, refine, verify
from models.rotation import (
    ROTATIONS_45,
    rectify_image,
    resize_image,
    rotate_image,
    scale_hypotheses,
    tilt_problem,
)
from models.types import Features
from service.confirmation import confirmable
from tiles.extract import FeatureExtractor, erode_mask, keep_valid
from tiles.geodesy import (
    haversine_m,
    lonlat_to_map,
    map_to_lonlat,
    metres_to_map_units,
    parse_crs,
)
from tiles.grid import Bounds, TileGrid, TileKey
from tiles.raster import RasterPatch
from tiles.store import TileStore, unit_descriptors

log = logging.getLogger(__name__)

Status = Literal["ok", "low_confidence", "no_match", "out_of_coverage"]
STATUSES: tuple[Status, ...] = ("ok", "low_confidence", "no_match", "out_of_coverage")
DenseMode = Literal["fallback", "only", "off"]
DENSE_MODES: tuple[DenseMode, ...] = ("fallback", "only", "off")
Matrix = NDArray[np.float64]
CHI2_2DOF_95 = 5.991
DENSE_MIN_VALID_FRACTION = 0.8  # a dense placement must lie over reference data


@dataclass(frozen=True)
class Prior:
    """What the caller knows: a rough position and optionally its 1-σ, the height above ground,
    the heading of the frame's top edge (degrees clockwise from north) and the horizontal FOV.

    ``heading_deg`` is trusted: only that rotation is tried. ``heading_hint_deg`` (e.g. the
    heading of the flight's previous fix) is only a first guess: tried first, then the usual
    hypotheses, nearest to it first.

    ``predicted_px`` (with ``predicted_reference``): where the flight's track puts the frame,
    a 3×3 homography from the frame's pixels to that reference's working-frame pixels (the
    previous frame's fix composed with the frame-to-frame motion). The frame is then matched
    once, warped by it, before any hypothesis search (``track_estimate``);
    ``predicted_inliers``, the previous frame's inliers, sizes the part of the frame that is
    matched first.

    ``own_position`` (lat, lon, σ m): the frame's own telemetry position when ``lat``/``lon``
    are the flight's track prediction. Keypoints are searched around the prediction; the dense
    stage searches around ``own_position`` where the flight could confirm its placement
    (``service.confirmation.confirmable``), so that the placement does not depend on the
    track.
    """

    lat: float
    lon: float
    sigma_m: float | None = None
    altitude_m: float | None = None
    heading_deg: float | None = None
    hfov_deg: float | None = None
    heading_hint_deg: float | None = None
    pitch_deg: float | None = None
    roll_deg: float | None = None
    predicted_px: tuple[tuple[float, ...], ...] | None = None
    predicted_reference: str | None = None
    predicted_inliers: int | None = None
    own_position: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class EngineConfig:
    """Knobs of the pipeline (the service fills them from ``Settings``)."""

    default_prior_sigma_m: float = 60.0
    sigma_radius_factor: float = 3.0
    max_search_radius_m: float = 2000.0
    max_candidate_tiles: int = 16
    frame_max_keypoints: int = 2048
    mask_erosion_px: int = 4
    ransac_threshold_px: float = 3.0
    ransac_refit_px: float = 1.5  # models.homography's least-squares refit (0: off)
    min_inliers: int = 12
    confident_inliers: int = 25
    confident_inlier_ratio: float = 0.08
    early_accept_inliers: int = 60
    first_pass_keypoints: int = 1024  # match the strongest first (Staged); 0: all at once
    rotations_deg: tuple[float, ...] = ROTATIONS_45
    scales_without_altitude: tuple[float, ...] = scale_hypotheses(2.0)
    refine_passes: int = 1
    max_prepared_side_px: int = 2048
    max_scale_error: float = 2.0
    covariance_inflation: float = 2.0
    keypoint_sigma_floor_px: float = 0.3
    position_sigma_floor_px: float = 1.0
    match: MatchConfig = field(default_factory=MatchConfig)
    dense: DenseMode = "fallback"  # dense registration: when sparse fails, instead, or never
    dense_config: DenseConfig = field(default_factory=DenseConfig)
    dense_sigma_floor_px: float = 8.0
    frame_budget_s: float = 5.0  # wall clock; no step starts that its last run says ends later

    def __post_init__(self) -> None:
        if not (math.isfinite(self.frame_budget_s) and self.frame_budget_s > 0):
            raise ValueError(f"frame_budget_s must be a finite number of seconds > 0, "
                             f"got {self.frame_budget_s}")


@dataclass(frozen=True)
class Budget:
    """A frame's time budget: ``budget_s`` seconds of ``time.monotonic`` from ``start_s``."""

    budget_s: float
    start_s: float

    @property
    def deadline_s(self) -> float:
        return self.start_s + self.budget_s

    def spent_s(self) -> float:
        return time.monotonic() - self.start_s


@dataclass
class Progress:
    """How far a frame's search got within its budget: hypotheses started and planned, and
    the stages the deadline cut short (the one mutable record, filled as the search runs)."""

    budget: Budget
    tried: int = 0
    total: int = 0
    cut: list[str] = field(default_factory=list)
    last_s: dict[str, float] = field(default_factory=dict)  # the stage's last run, s

    def allows(self, stage: str, like: str | None = None) -> bool:
        """Whether work of ``stage`` may start now: only when it would end before the
        deadline if it took as long as the last run of ``stage`` (or of ``like``, a stage of
        about its cost; nothing known: as long as the deadline has not passed). If not,
        ``stage`` is recorded as cut."""
        expected = self.last_s.get(stage, self.last_s.get(like or stage, 0.0))
        if time.monotonic() + expected < self.budget.deadline_s:
            return True
        if stage not in self.cut:
            self.cut.append(stage)
        return False

    @property
    def exhausted(self) -> bool:
        return bool(self.cut)

    def took(self, stage: str, since_s: float) -> None:
        """Record a run of ``stage`` that started at ``time.monotonic()`` = ``since_s``."""
        self.last_s[stage] = time.monotonic() - since_s

    def reason(self) -> str:
        return (f"time budget of {self.budget.budget_s:g} s spent after {self.tried} of "
                f"{self.total} hypotheses")

    def diagnostics(self) -> dict[str, Any]:
        return {"budget_s": self.budget.budget_s, "spent_s": round(self.budget.spent_s(), 3),
                "exhausted": self.exhausted, "hypotheses_tried": self.tried,
                "hypotheses_total": self.total, "cut": list(self.cut)}


PixelSource = Callable[[Bounds], RasterPatch]


@dataclass(frozen=True)
class Reference:
    """A loaded reference: its name, its open tile cache and, for the dense stage, a reader
    of its pixels at the working GSD (map bounds in the working CRS → patch)."""

    name: str
    store: TileStore
    pixels: PixelSource | None = None

    @property
    def grid(self) -> TileGrid:
        return self.store.grid

    @property
    def gsd_m(self) -> float:
        return self.store.grid.frame.gsd_m


@dataclass(frozen=True)
class PreparedFrame:
    """The frame as the extractor sees it, and ``from_original``: original px → prepared px."""

    image: NDArray[Any]
    valid: NDArray[np.bool_] | None
    from_original: Matrix
    original_size: tuple[int, int]
    rotation_deg: float
    scale: float


@dataclass(frozen=True)
class ReferenceFeatures:
    """Features of the candidate tiles of one reference, in working-frame pixels."""

    reference: str
    tiles: tuple[TileKey, ...]
    features: Features


@dataclass(frozen=True)
class Estimate:
    """Outcome of matching one prepared frame against one reference."""

    reference: str
    rotation_deg: float
    matrix: Matrix | None  # prepared px → working-frame px
    src: NDArray[np.float64]  # inlier points, prepared px
    dst: NDArray[np.float64]  # inlier points, working-frame px
    matches: int
    frame_keypoints: int
    reason: str = ""
    verified: tuple[int, int] | None = None  # (inliers, matches) of the pass that verified it
    features: Features | None = None  # every frame keypoint of the pass, prepared px
    matched_keypoints: int = 0  # how many of them, the strongest first, were matched

    @property
    def inliers(self) -> int:
        return int(self.src.shape[0])

    def support(self) -> tuple[int, float]:
        """The strongest verification behind this estimate: (inliers, inlier ratio) of this
        pass or of the hypothesis pass it refines, whichever has more inliers."""
        ratio = self.inliers / max(self.matches, 1)
        if self.verified is not None and self.verified[0] > self.inliers:
            return self.verified[0], self.verified[0] / max(self.verified[1], 1)
        return self.inliers, ratio


@dataclass(frozen=True)
class Fix:
    """A localization result (JSON-ready through ``fix_to_dict``)."""

    status: Status
    reason: str
    lat: float | None = None
    lon: float | None = None
    x: float | None = None
    y: float | None = None
    crs: str | None = None
    reference: str | None = None
    homography: tuple[tuple[float, ...], ...] | None = None
    homography_px: tuple[tuple[float, ...], ...] | None = None
    footprint: tuple[tuple[float, float], ...] | None = None
    heading_deg: float | None = None
    frame_gsd_m: float | None = None
    inliers: int = 0
    matches: int = 0
    inlier_ratio: float = 0.0
    rmse_px: float | None = None
    rmse_m: float | None = None
    covariance_m: tuple[tuple[float, float], tuple[float, float]] | None = None
    sigma_m: float | None = None
    prior_distance_m: float | None = None
    diagnostics: Mapping[str, Any] = field(default_factory=dict)
    timings_ms: Mapping[str, float] = field(default_factory=dict)
    frame_features: Features | None = field(default=None, repr=False, compare=False)
    """The frame's keypoints in its own (original) px, from the pass behind the homography:
    what a flight's odometry matches the next frame against. Not part of the JSON."""

    @property
    def good(self) -> bool:
        return self.status == "ok"


# ---------------------------------------------------------------------------------------------
# stage 1: frame preparation


def frame_gsd_m(width_px: int, altitude_m: float, hfov_deg: float) -> float:
    """Ground sample distance of a nadir frame: footprint width / pixels."""
    return 2.0 * altitude_m * math.tan(math.radians(hfov_deg) / 2.0) / width_px


def prepare_frame(image: NDArray[Any], prior: Prior, target_gsd_m: float,
                  rotation_deg: float, max_side_px: int = 2048,
                  scale_factor: float = 1.0) -> PreparedFrame:
    """Rectify an oblique frame to a nadir view (when ``prior`` has its camera's pitch or roll
    and the FOV), rescale to ``target_gsd_m`` (when ``prior`` has altitude and FOV) times the
    hypothesis ``scale_factor``, and rotate the image clockwise by ``rotation_deg`` (so a frame
    whose top faces that heading becomes north-up)."""
    h, w = image.shape[:2]
    scale = scale_factor
    if prior.altitude_m is not None and prior.hfov_deg is not None:
        scale *= frame_gsd_m(w, prior.altitude_m, prior.hfov_deg) / target_gsd_m
    out = np.asarray(image)
    m = np.eye(3)
    rectified = False
    if prior.hfov_deg is not None and (prior.pitch_deg or prior.roll_deg):
        nadir = rectify_image(out, prior.hfov_deg, prior.pitch_deg or 0.0, prior.roll_deg or 0.0)
        out, m, rectified = nadir.image, nadir.from_original, True
    scale = min(scale, max_side_px / max(out.shape[:2]))
    if abs(scale - 1.0) > 0.02:
        out, m_scale = resize_image(out, scale, min_side_px=16)
        m = m_scale @ m
    turned = rotate_image(out, rotation_deg)
    full = turned.from_original @ m
    valid = turned.valid
    if rectified:  # the frame's own outline, not the rotated canvas
        th, tw = turned.image.shape[:2]
        valid = cv2.warpPerspective(np.ones((h, w), np.uint8), corner_to_index(full), (tw, th),
                                    flags=cv2.INTER_NEAREST).astype(bool)
    return PreparedFrame(turned.image, valid, full, (w, h), turned.rotation_deg, float(scale))


def extract_frame(extractor: FeatureExtractor, frame: PreparedFrame,
                  config: EngineConfig) -> Features:
    """Features of a prepared frame, none on (or next to) the rotated canvas' empty corners."""
    valid = frame.valid
    if valid is not None:
        valid = erode_mask(valid, config.mask_erosion_px)
    feats = extractor.extract(frame.image, valid=valid, max_keypoints=config.frame_max_keypoints)
    return feats if valid is None else keep_valid(feats, valid)


# ---------------------------------------------------------------------------------------------
# stage 3: candidate tiles


def search_radius_m(prior: Prior, frame_size: tuple[int, int], reference_gsd_m: float,
                    config: EngineConfig) -> float:
    """Radius around the prior whose tiles can hold the frame: k·σ + the frame's half diagonal."""
    sigma = prior.sigma_m if prior.sigma_m is not None else config.default_prior_sigma_m
    half_diag = frame_half_diagonal_m(frame_size, prior, reference_gsd_m)
    return min(config.sigma_radius_factor * sigma + half_diag, config.max_search_radius_m)


def frame_half_diagonal_m(frame_size: tuple[int, int], prior: Prior,
                          reference_gsd_m: float) -> float:
    """Half the frame's diagonal on the ground (m): at the GSD its altitude and field of view
    give, else at the reference's."""
    w, h = frame_size
    gsd = reference_gsd_m
    if prior.altitude_m is not None and prior.hfov_deg is not None:
        gsd = frame_gsd_m(w, prior.altitude_m, prior.hfov_deg)
    return 0.5 * math.hypot(w, h) * gsd


def candidate_tiles(reference: Reference, prior: Prior, radius_m: float,
                    config: EngineConfig) -> list[TileKey]:
    """Tiles with features within ``radius_m`` of the prior, nearest first, at most N."""
    keys = reference.store.tiles_in_circle(prior.lat, prior.lon, radius_m)
    return keys[: config.max_candidate_tiles]


def gather_reference(reference: Reference, keys: Sequence[TileKey],
                     within: tuple[float, float, float] | None = None) -> ReferenceFeatures:
    """Union of the tiles' features in working-frame pixels, each point kept by one tile only
    (the candidate tile whose centre is nearest), so overlaps do not duplicate descriptors;
    ``within`` = (u, v, r): only points within r px of working-frame pixel (u, v)."""
    grid = reference.grid
    step = grid.step_px
    tiles = [t for t in (reference.store.get(k) for k in keys) if t is not None and len(t)]
    dim = reference.store.manifest.model.descriptor_dim
    frame_size = (grid.frame.width, grid.frame.height)
    if not tiles:
        return ReferenceFeatures(reference.name, (), Features.empty(dim, frame_size))
    origins = np.array([[t.key.col * step, t.key.row * step] for t in tiles], np.float64)
    xy = np.concatenate([t.xy.astype(np.float64) + origins[i] for i, t in enumerate(tiles)])
    owner = np.concatenate([np.full(len(t), i) for i, t in enumerate(tiles)])
    idx = np.arange(len(xy))
    if within is not None:  # first: the ownership test below is per point
        u, v, r = within
        idx = np.flatnonzero(np.hypot(xy[:, 0] - u, xy[:, 1] - v) <= r)
    idx = idx[_owned(grid, tiles, origins, xy[idx], owner[idx])]
    scores = np.concatenate([t.scores for t in tiles])[idx]
    desc = unit_descriptors(np.concatenate([t.descriptors for t in tiles])[idx])
    feats = Features(xy[idx].astype(np.float32), scores.astype(np.float32), desc, frame_size)
    return ReferenceFeatures(reference.name, tuple(t.key for t in tiles), feats)


def _owned(grid: TileGrid, tiles: Sequence[Any], origins: NDArray[np.float64],
           xy: NDArray[np.float64], owner: NDArray[np.intp]) -> NDArray[np.bool_]:
    """Which points (xy in working px, from tile ``owner``) their own tile keeps: the tile
    whose centre is nearest (Chebyshev) among the loaded tiles that contain the point.

    On the full grid that tile is the nearest centre along each axis, which contains the
    point since the overlap is at most half a tile; only points whose nearest tile is not
    loaded are compared with every loaded tile."""
    step, size = grid.step_px, grid.tile_px
    col = np.clip(np.floor((xy[:, 0] - size / 2) / step + 0.5), 0, grid.cols - 1).astype(int)
    row = np.clip(np.floor((xy[:, 1] - size / 2) / step + 0.5), 0, grid.rows - 1).astype(int)
    # a table over the loaded tiles' box (not the whole grid: that would cost every request
    # what the grid does), with one extra row and column of -1 for points outside the box
    keys = np.array([[t.key.row, t.key.col] for t in tiles])
    r0, c0 = keys.min(axis=0)
    h, w = keys.max(axis=0) - (r0, c0) + 1
    slot = np.full((h + 1, w + 1), -1, np.intp)
    slot[keys[:, 0] - r0, keys[:, 1] - c0] = np.arange(len(tiles))
    ri, ci = row - r0, col - c0
    outside = (ri < 0) | (ci < 0) | (ri >= h) | (ci >= w)
    ri[outside], ci[outside] = -1, -1
    nearest = slot[ri, ci]
    inside = ((xy >= origins[np.maximum(nearest, 0)])
              & (xy < origins[np.maximum(nearest, 0)] + size)).all(axis=1)
    keep = (nearest == owner) & inside
    rest = np.flatnonzero((nearest < 0) | ~inside)
    if rest.size:  # the nearest tile is not a candidate: the nearest loaded one
        rel = xy[rest, None, :] - origins[None, :, :]
        contains = ((rel >= 0) & (rel < size)).all(axis=2)
        dist = np.abs(rel - size / 2.0).max(axis=2)
        dist[~contains] = np.inf
        keep[rest] = np.argmin(dist, axis=1) == owner[rest]
    return keep


# ---------------------------------------------------------------------------------------------
# stage 4: matching and geometry


def footprint_ok(matrix: Matrix, size: tuple[int, int]) -> bool:
    """The frame's outline maps to a convex, same-orientation quadrilateral (no fold-over)."""
    w, h = size
    pts = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], np.float64) @ matrix.T
    if np.any(pts[:, 2] <= 0):
        return False
    q = pts[:, :2] / pts[:, 2:3]
    cross = [float(np.cross(q[(i + 1) % 4] - q[i], q[(i + 2) % 4] - q[(i + 1) % 4]))
             for i in range(4)]
    return all(c > 0 for c in cross) or all(c < 0 for c in cross)


def local_scale(matrix: Matrix, x: float, y: float) -> float:
    """sqrt|det| of the homography's Jacobian at (x, y): map px per frame px."""
    return math.sqrt(abs(float(np.linalg.det(jacobian(matrix, x, y)))))


def plausibility(matrix: Matrix, size: tuple[int, int], config: EngineConfig,
                 expect_unit_scale: bool) -> str:
    """Why the homography (prepared px → working px) of a frame of ``size`` is implausible,
    or "" when it is not."""
    w, h = size
    if not footprint_ok(matrix, (w, h)):
        return "implausible homography (the frame outline folds over)"
    s = local_scale(matrix, w / 2, h / 2)
    limit = config.max_scale_error if expect_unit_scale else 8.0
    if not 1.0 / limit <= s <= limit:
        return f"implausible scale {s:.2f} (reference px per frame px)"
    return ""


def homography_config(config: EngineConfig) -> HomographyConfig:
    return HomographyConfig(threshold_px=config.ransac_threshold_px,
                            refit_px=config.ransac_refit_px, min_inliers=config.min_inliers)


def estimate(frame: PreparedFrame, feats: Features, ref: ReferenceFeatures,
             config: EngineConfig, expect_unit_scale: bool,
             timings: dict[str, float] | None = None) -> Estimate:
    """Match the frame to the reference union, fit a homography and check it is plausible."""
    empty = np.zeros((0, 2))
    if len(feats) == 0 or len(ref.features) == 0:
        return Estimate(ref.reference, frame.rotation_deg, None, empty, empty, 0, len(feats),
                        "no keypoints in the frame" if len(feats) == 0 else
                        "no reference keypoints around the prior")
    h, w = frame.image.shape[:2]
    staged = (Staged(config.first_pass_keypoints, config.early_accept_inliers)
              if config.first_pass_keypoints > 0 else None)
    v = verify(feats, ref.features, config.match, homography_config(config), staged=staged,
               check=lambda m: plausibility(m, (w, h), config, expect_unit_scale))
    m, res = v.matches, v.homography
    src, dst = v.points0, v.points1
    if timings is not None:
        timings["match"] = timings.get("match", 0.0) + round(v.match_ms, 2)
        timings["ransac"] = timings.get("ransac", 0.0) + round(v.ransac_ms, 2)
    if res.matrix is None:
        return Estimate(ref.reference, frame.rotation_deg, None, empty, empty, len(m),
                        len(feats), res.reason)
    matrix = np.asarray(res.matrix, np.float64)
    reason = plausibility(matrix, (w, h), config, expect_unit_scale)
    if reason:
        return Estimate(ref.reference, frame.rotation_deg, None, empty, empty, len(m),
                        len(feats), reason)
    return Estimate(ref.reference, frame.rotation_deg, matrix, src[res.inliers],
                    dst[res.inliers], len(m), len(feats), features=feats,
                    matched_keypoints=v.rows)


def refine_estimate(extractor: FeatureExtractor, frame: PreparedFrame, first: Estimate,
                    ref: ReferenceFeatures, config: EngineConfig, expect_unit_scale: bool,
                    always: bool = False) -> tuple[Estimate, dict[str, Any]]:
    """``first`` after the warp-and-rematch passes (``models.refine.RefineConfig``) when they
    verify and pass the same plausibility checks; else ``first``. Also a diagnostics entry.
    A ``first`` within ``RefineConfig.min_distortion`` of a translation is kept without a
    pass unless ``always`` (the track's prediction, which has no matches of its own)."""
    assert first.matrix is not None  # only accepted estimates are refined

    def extract(image: NDArray[Any], valid: NDArray[np.bool_] | None) -> Features:
        return extract_frame(extractor, dataclasses.replace(frame, image=image, valid=valid),
                             config)

    h, w = frame.image.shape[:2]
    seed = HomographyResult(first.matrix, np.ones(first.inliers, bool))
    rconfig = RegisterConfig(match=config.match, homography=homography_config(config),
                             refine=RefineConfig(passes=config.refine_passes))
    if always:
        rconfig = dataclasses.replace(rconfig, refine=dataclasses.replace(
            rconfig.refine or RefineConfig(), min_distortion=0.0))
    out = refine(extract, frame.image, ref.features, seed, rconfig, valid=frame.valid,
                 check=lambda m: plausibility(m, (w, h), config, expect_unit_scale))
    diag: dict[str, Any] = {"inliers_before": first.inliers,
                            "inliers_after": out.refinement.homography.n_inliers,
                            "passes": out.refinement.passes, "accepted": out.accepted}
    if not out.accepted:
        diag["reason"] = out.reason
        return first, diag
    assert out.points0 is not None and out.points1 is not None and out.homography.matrix is not None
    inl = out.homography.inliers
    matrix = np.asarray(out.homography.matrix, np.float64)
    return Estimate(first.reference, first.rotation_deg, matrix, out.points0[inl],
                    out.points1[inl], len(out.points0), first.frame_keypoints,
                    verified=(first.inliers, first.matches),
                    features=first.features if out.refinement.features is None
                    else out.refinement.features), diag


# ---------------------------------------------------------------------------------------------
# stage 5: uncertainty


def _project(h: Matrix, pts: NDArray[np.float64]) -> tuple[NDArray[np.float64],
                                                         NDArray[np.float64]]:
    """Projected points (N, 2) and the Jacobian (N, 2, 8) w.r.t. h's first 8 entries."""
    x, y = pts[:, 0], pts[:, 1]
    num_u = h[0, 0] * x + h[0, 1] * y + h[0, 2]
    num_v = h[1, 0] * x + h[1, 1] * y + h[1, 2]
    den = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    u, v = num_u / den, num_v / den
    one, zero = np.ones_like(x), np.zeros_like(x)
    ju = np.stack([x, y, one, zero, zero, zero, -u * x, -u * y], axis=1) / den[:, None]
    jv = np.stack([zero, zero, zero, x, y, one, -v * x, -v * y], axis=1) / den[:, None]
    return np.stack([u, v], axis=1), np.stack([ju, jv], axis=1)


def homography_covariance(matrix: Matrix, src: NDArray[np.float64], dst: NDArray[np.float64],
                          point: tuple[float, float], *, sigma_floor_px: float = 0.3,
                          inflation: float = 1.0) -> tuple[Matrix, float]:
    """(2×2 covariance in destination px of ``point`` mapped through ``matrix``, RMSE px).

    Least-squares propagation: residual variance σ² = RSS / (2n − 8) (floored), parameter
    covariance σ²(JᵀJ)⁻¹ on Hartley-normalised points, pushed through the Jacobian of the
    mapped point; ``inflation`` scales the result (calibrated for correlated keypoint errors).
    """
    n = src.shape[0]
    ts, td = similarity_normaliser(src), similarity_normaliser(dst)
    hn = td @ matrix @ np.linalg.inv(ts)
    hn = hn / hn[2, 2]
    src_n = src @ ts[:2, :2].T + ts[:2, 2]
    dst_n = dst @ td[:2, :2].T + td[:2, 2]
    proj, jac = _project(hn, src_n)
    resid = dst_n - proj
    sd = td[0, 0]
    rss = float((resid ** 2).sum())
    rmse_px = math.sqrt(rss / max(n, 1)) / sd
    dof = max(2 * n - 8, 1)
    sigma2 = max(rss / dof, (sigma_floor_px * sd) ** 2)
    j = jac.reshape(-1, 8)
    cov_p = sigma2 * np.linalg.pinv(j.T @ j)
    q = np.array([point], np.float64) @ ts[:2, :2].T + ts[:2, 2]
    _, jq = _project(hn, q)
    cov_n = jq[0] @ cov_p @ jq[0].T
    return inflation * cov_n / sd ** 2, rmse_px


# ---------------------------------------------------------------------------------------------
# stage 6: the fix


def _tuple2(m: NDArray[np.float64]) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) for v in row) for row in m)


def top_edge_heading(h_px: Matrix, size: tuple[int, int]) -> float:
    """The heading (deg clockwise from the working frame's up) that the top edge of a frame of
    ``size`` faces under ``h_px`` (frame px → working px), at the frame's centre."""
    w, h = size
    centre = h_px @ np.array([w / 2, h / 2, 1.0])
    up = h_px @ np.array([w / 2, h / 2 - 1.0, 1.0])
    du = up[0] / up[2] - centre[0] / centre[2]
    dv = up[1] / up[2] - centre[1] / centre[2]
    return float(math.degrees(math.atan2(du, -dv)) % 360.0)


def make_fix(best: Estimate, frame: PreparedFrame, reference: Reference, prior: Prior,
             config: EngineConfig, diagnostics: dict[str, Any]) -> Fix:
    """Everything the user gets from an accepted homography."""
    assert best.matrix is not None
    f = reference.grid.frame
    crs = parse_crs(f.crs)
    to_map = np.array([[f.gsd_m, 0, f.west], [0, -f.gsd_m, f.north], [0, 0, 1]], np.float64)
    h_px = best.matrix @ frame.from_original
    h_px = h_px / h_px[2, 2]
    h_map = to_map @ h_px
    w, h = frame.original_size
    centre = h_px @ np.array([w / 2, h / 2, 1.0])
    cu, cv = centre[0] / centre[2], centre[1] / centre[2]
    x, y = f.west + cu * f.gsd_m, f.north - cv * f.gsd_m
    lon, lat = map_to_lonlat(crs, float(x), float(y))
    corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1], [0, 0, 1]],
                       np.float64) @ h_map.T
    cx, cy = corners[:, 0] / corners[:, 2], corners[:, 1] / corners[:, 2]
    flon, flat = map_to_lonlat(crs, cx, cy)
    heading = top_edge_heading(h_px, (w, h))
    scale_px = local_scale(h_px, w / 2, h / 2)  # working px per original frame px
    pc = frame.from_original @ np.array([w / 2, h / 2, 1.0])
    cov_px, rmse_px = homography_covariance(
        best.matrix, best.src, best.dst, (float(pc[0] / pc[2]), float(pc[1] / pc[2])),
        sigma_floor_px=config.keypoint_sigma_floor_px, inflation=config.covariance_inflation)
    cov_px = cov_px + np.eye(2) * config.position_sigma_floor_px ** 2  # registration floor
    g2 = f.gsd_m ** 2
    cov_en = np.array([[cov_px[0, 0], -cov_px[0, 1]], [-cov_px[1, 0], cov_px[1, 1]]]) * g2
    sigma = math.sqrt(max(float(np.linalg.eigvalsh(cov_en).max()), 0.0))
    support, ratio = best.support()  # a refinement keeps the hypothesis pass' evidence
    distance = haversine_m(prior.lat, prior.lon, lat, lon)
    radius = diagnostics.get("search_radius_m", float("inf"))
    reasons = []
    if support < config.confident_inliers:
        reasons.append(f"{support} inliers (< {config.confident_inliers})")
    if ratio < config.confident_inlier_ratio:
        reasons.append(f"inlier ratio {ratio:.2f} (< {config.confident_inlier_ratio})")
    if distance > radius:
        reasons.append(f"fix {distance:.0f} m from the prior, outside the search radius")
    status: Status = "low_confidence" if reasons else "ok"
    return Fix(
        status=status, reason="; ".join(reasons), lat=float(lat), lon=float(lon), x=float(x),
        y=float(y), crs=f.crs, reference=reference.name, homography=_tuple2(h_map / h_map[2, 2]),
        homography_px=_tuple2(h_px), footprint=tuple(zip(map(float, flon), map(float, flat),
                                                         strict=True)),
        heading_deg=round(heading, 3), frame_gsd_m=scale_px * f.gsd_m, inliers=best.inliers,
        matches=best.matches, inlier_ratio=round(best.inliers / max(best.matches, 1), 4),
        rmse_px=round(rmse_px, 3),
        rmse_m=round(rmse_px * f.gsd_m, 3),
        covariance_m=((float(cov_en[0, 0]), float(cov_en[0, 1])),
                      (float(cov_en[1, 0]), float(cov_en[1, 1]))),
        sigma_m=round(sigma, 3), prior_distance_m=round(distance, 2), diagnostics=diagnostics,
        frame_features=_in_original_px(best.features, frame))


def _in_original_px(features: Features | None, frame: PreparedFrame) -> Features | None:
    """Prepared-frame features mapped back to the original frame's pixels."""
    if features is None:
        return None
    back = np.asarray(np.linalg.inv(frame.from_original), np.float64)
    return Features(features.transformed(back).astype(np.float32), features.scores,
                    features.descriptors, frame.original_size)


# ---------------------------------------------------------------------------------------------
# the dense stage (``models.dense``): when keypoints do not verify, e.g. night thermal


@dataclass(frozen=True)
class DenseEstimate:
    """A dense placement in working-frame pixels and the frame it was found for."""

    estimate: Estimate
    prepared: PreparedFrame
    result: DenseResult
    window_px: tuple[int, int]
    rival: tuple[float, tuple[float, float]] | None = None
    """(peak, frame centre in the window's px) of the best placement under another rotation
    hypothesis (searched when the prior has no heading), or None."""


def dense_rotations(prior: Prior, config: EngineConfig) -> tuple[tuple[float, DenseConfig], ...]:
    """(rotation, dense config) pairs to try: the heading with the configured ±span; without
    one, every configured rotation hypothesis with a span of half the gap between them, on the
    first configured map only."""
    dc = config.dense_config
    if prior.heading_deg is not None:
        return ((prior.heading_deg % 360.0, dc),)
    rotations = rotation_order(prior, config.rotations_deg)
    gap = 360.0 / max(len(rotations), 1)
    # 8 rotations × the wider span: one map only (the first), to stay within the frame budget
    wide = dataclasses.replace(dc, heading_span_deg=gap / 2, heading_step_deg=gap / 4,
                               maps=dc.maps[:1])
    return tuple((r, wide) for r in rotations)


def dense_window(reference: Reference, prior: Prior, radius_m: float) -> RasterPatch:
    """Reference pixels of the square of half-side ``radius_m`` around the prior."""
    assert reference.pixels is not None
    f = reference.grid.frame
    px, py = prior_xy(reference, prior)
    r = metres_to_map_units(f.pyproj_crs, prior.lon, prior.lat, radius_m)
    return reference.pixels(Bounds(px - r, py - r, px + r, py + r))


def dense_hypotheses(prior: Prior, reference: Reference, config: EngineConfig) -> int:
    """How many rotation hypotheses the dense stage would try for ``prior`` on ``reference``
    (0 when it cannot run: no reference pixels, or no altitude and FOV)."""
    if reference.pixels is None or prior.altitude_m is None or prior.hfov_deg is None:
        return 0
    return len(dense_rotations(prior, config))


def valid_fraction(valid: NDArray[np.bool_], matrix: Matrix, size: tuple[int, int]) -> float:
    """Share of the reference pixels under a frame's footprint (``matrix``: frame px → the
    mask's px) that hold data."""
    w, h = size
    corners = _project(matrix, np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64))[0]
    under = np.zeros(valid.shape, np.uint8)
    cv2.fillConvexPoly(under, np.round(corners).astype(np.int32), 1)
    total = int(under.sum())
    return float((valid & (under > 0)).sum()) / total if total else 0.0


def coverable(valid: NDArray[np.bool_], frame: PreparedFrame, slack: float = 1.1) -> bool:
    """Whether some placement of ``frame`` in a window with data mask ``valid`` could have
    ``DENSE_MIN_VALID_FRACTION`` of its footprint over data: a square round the footprint (any
    rotation, up to ``slack`` times its scale) must hold that many valid pixels somewhere.
    A necessary condition, so it only rules out windows that are (nearly) all nodata."""
    if valid.all():
        return True
    h, w = frame.image.shape[:2]
    area = float(frame.valid.sum()) if frame.valid is not None else float(h * w)
    side = math.ceil(slack * math.hypot(h, w))
    if side >= min(valid.shape):
        return bool(valid.sum() >= DENSE_MIN_VALID_FRACTION * area / slack ** 2)
    counts = cv2.boxFilter(valid.astype(np.float32), -1, (side, side), normalize=False,
                           borderType=cv2.BORDER_CONSTANT)
    return bool(counts.max() >= DENSE_MIN_VALID_FRACTION * area / slack ** 2)


def dense_estimate(image: NDArray[Any], prior: Prior, reference: Reference, radius_m: float,
                   config: EngineConfig, progress: Progress | None = None,
                   ) -> DenseEstimate | str:
    """The best dense placement of the frame in the window around the prior, or why none.

    With ``progress``, no rotation hypothesis starts once its budget is spent, and each one
    started is counted there."""
    if reference.pixels is None:
        return "dense stage: no reference pixels (the indexed GeoTIFF is not readable)"
    if prior.altitude_m is None or prior.hfov_deg is None:
        return "dense stage: needs altitude_m and hfov_deg (the frame's scale)"
    patch = dense_window(reference, prior, radius_m)
    if not patch.valid.any():
        return "dense stage: no reference pixels around the prior"
    best: tuple[DenseResult, PreparedFrame] | None = None
    rival: tuple[DenseResult, PreparedFrame] | None = None
    started = 0
    for rotation, dc in dense_rotations(prior, config):
        if progress is not None:
            if not progress.allows("dense"):
                break
            progress.tried += 1
        started += 1
        prepared = prepare_frame(image, prior, reference.gsd_m, rotation,
                                 config.max_prepared_side_px)
        if prepared.image.shape[0] > patch.height or prepared.image.shape[1] > patch.width:
            capped = (f" (the search radius is capped at {config.max_search_radius_m:g} m: "
                      "IRFIX_MAX_SEARCH_RADIUS_M)" if radius_m >= config.max_search_radius_m
                      else "")
            return f"dense stage: the frame is larger than the searched window{capped}"
        if started == 1 and not coverable(patch.valid, prepared):
            return ("dense stage: no placement in the searched window lies over reference data "
                    f"({patch.valid.mean():.0%} of the window has data)")
        began = time.monotonic()
        try:
            res = register_dense(prepared.image, patch.pixels, frame_valid=prepared.valid,
                                 window_valid=patch.valid, config=dc)
        except ImageInputError as exc:
            return f"dense stage: {exc}"
        if progress is not None:
            progress.took("dense", began)
        if res is not None and (best is None or res.peak > best[0].peak):
            rival = best if best is not None else rival
            best = (res, prepared)
        elif res is not None and (rival is None or res.peak > rival[0].peak):
            rival = (res, prepared)
    if best is None and started < len(dense_rotations(prior, config)):
        return f"dense stage: time budget spent after {started} rotation hypotheses"
    if best is None:
        return "dense stage: the frame has no structure to correlate"
    res, prepared = best
    h, w = prepared.image.shape[:2]
    covered = valid_fraction(patch.valid, res.matrix, (w, h))
    if covered < DENSE_MIN_VALID_FRACTION:
        return (f"dense stage: the best placement lies over reference nodata ({covered:.0%} "
                "of its footprint has data)")
    f = reference.grid.frame
    ox = round((patch.transform.c - f.west) / f.gsd_m, 6)
    oy = round((f.north - patch.transform.f) / f.gsd_m, 6)
    to_working = np.array([[1.0, 0, ox], [0, 1.0, oy], [0, 0, 1.0]])
    matrix = to_working @ res.matrix
    reason = plausibility(matrix, (w, h), config, True)
    if reason:
        return f"dense stage: {reason}"
    src, dst = res.src, res.dst + np.array([ox, oy])
    if len(src) < 4:  # too few agreeing sub-windows: the corners under the placement
        src = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
        dst = _project(matrix, src)[0]
    est = Estimate(reference.name, prepared.rotation_deg + res.rotation_deg, matrix, src, dst,
                   res.subwindows, 0)
    return DenseEstimate(est, prepared, res, (patch.width, patch.height),
                         None if rival is None else (rival[0].peak, _centre(
                             rival[0].matrix, rival[1].image.shape[1::-1])))


def placement_covariance(sigma_m: float, gsd_m: float, best: tuple[float, tuple[float, float]],
                         rival: tuple[float, tuple[float, float]] | None,
                         ) -> NDArray[np.float64]:
    """(2, 2) east/north covariance (m²) of a dense placement with isotropic ``sigma_m``;
    with a ``rival`` (peak, centre px) under another rotation, the covariance of the two as a
    mixture weighted by their peaks: σ²I + w(1 − w)·ddᵀ, d the rival's offset in metres
    (image y is south). ``best``: (peak, centre px) of the placement itself."""
    cov = np.eye(2) * sigma_m ** 2
    if rival is None or rival[0] <= 0 or best[0] <= 0:
        return cov
    (bx, by), (rx, ry) = best[1], rival[1]
    d = np.array([rx - bx, -(ry - by)]) * gsd_m
    w = rival[0] / (rival[0] + best[0])
    out: NDArray[np.float64] = cov + w * (1 - w) * np.outer(d, d)
    return out


def _centre(matrix: Matrix, size: tuple[int, int]) -> tuple[float, float]:
    """Where ``matrix`` puts the centre of a frame of ``size`` (w, h)."""
    p = np.asarray(matrix, np.float64) @ np.array([size[0] / 2, size[1] / 2, 1.0])
    return float(p[0] / p[2]), float(p[1] / p[2])


def dense_fix(found: DenseEstimate, reference: Reference, prior: Prior, config: EngineConfig,
              diagnostics: dict[str, Any]) -> Fix:
    """The fix of a dense placement: ``low_confidence`` (no single-frame test separates a
    right placement from a wrong one on real night thermal, docs/BENCHMARKS.md; a flight can
    confirm it, ``service.confirmation``), with an
    isotropic σ from the sub-windows' residuals and a registration floor. When another
    rotation hypothesis placed the frame elsewhere, the covariance is that of the two
    placements as a mixture weighted by their correlation peaks (w₁Σ + w₂Σ + w₁w₂·ddᵀ)."""
    res = found.result
    diagnostics["dense"] = {
        "map": res.map, "peak": round(res.peak, 4), "second": round(res.second, 4),
        "psr": round(res.psr, 2),
        "subwindows_agree": res.subwindows_agree, "subwindows": res.subwindows,
        "rotation_error_deg": res.rotation_deg, "scale_error": round(res.scale, 4),
        "window_px": list(found.window_px), "reference_gsd_m": reference.gsd_m,
        "prior_lat": prior.lat, "prior_lon": prior.lon,
        "prior_sigma_m": prior.sigma_m if prior.sigma_m is not None
        else config.default_prior_sigma_m,
        "frame_half_diagonal_m": round(frame_half_diagonal_m(
            found.prepared.original_size, prior, reference.gsd_m), 2)}
    fix = make_fix(found.estimate, found.prepared, reference, prior, config, diagnostics)
    rmse = res.rmse_px if math.isfinite(res.rmse_px) else 0.0
    sigma_m = max(rmse, config.dense_sigma_floor_px) * reference.gsd_m
    best = (res.peak, _centre(res.matrix, found.prepared.image.shape[1::-1]))
    cov_en = placement_covariance(sigma_m, reference.gsd_m, best, found.rival)
    if found.rival is not None:
        sigma_m = math.sqrt(float(np.linalg.eigvalsh(cov_en).max()))
        diagnostics["dense"]["rival"] = {
            "peak": round(found.rival[0], 4),
            "distance_m": round(math.dist(best[1], found.rival[1]) * reference.gsd_m, 1)}
    cov = ((float(cov_en[0, 0]), float(cov_en[0, 1])), (float(cov_en[1, 0]), float(cov_en[1, 1])))
    return dataclasses.replace(
        fix, status="low_confidence",
        reason="dense registration, not verified by keypoints "
               f"(peak {res.peak:.3f}, {res.subwindows_agree}/{res.subwindows} sub-windows agree)",
        inliers=res.subwindows_agree, matches=res.subwindows,
        inlier_ratio=round(res.subwindows_agree / max(res.subwindows, 1), 4),
        covariance_m=cov, sigma_m=round(sigma_m, 3))


# ---------------------------------------------------------------------------------------------
# the pipeline


def _angle_between(a: float, b: float) -> float:
    d = abs(a - b) % 360.0
    return min(d, 360.0 - d)


def rotation_order(prior: Prior, hypotheses: Sequence[float]) -> tuple[float, ...]:
    """The rotations to try for ``prior``: its heading alone; else its heading hint, then the
    hypotheses by distance from the hint; else the hypotheses as configured."""
    if prior.heading_deg is not None:
        return (prior.heading_deg % 360.0,)
    if prior.heading_hint_deg is None:
        return tuple(hypotheses)
    hint = prior.heading_hint_deg % 360.0
    rest = sorted((h for h in hypotheses if _angle_between(h, hint) > 1e-6),
                  key=lambda h: _angle_between(h, hint))
    return (hint, *rest)


def hypothesis_order(prior: Prior, config: EngineConfig,
                     expect_unit_scale: bool) -> tuple[tuple[float, float], ...]:
    """(scale, rotation) hypotheses in order of likelihood: scale 1 first and the others by
    their distance from it, each under every rotation of ``rotation_order`` (a heading hint
    first). Scale-major also keeps the costly ×2 frames (4× the pixels) last."""
    rotations = rotation_order(prior, config.rotations_deg)
    scales = (1.0,) if expect_unit_scale else (config.scales_without_altitude or (1.0,))
    nearest = sorted(scales, key=lambda s: round(abs(math.log(s)), 6))  # ties: as configured
    return tuple((sc, rot) for sc in nearest for rot in rotations)


def validate_prior(prior: Prior) -> list[str]:
    """Problems with a prior (empty when it is usable)."""
    problems = []
    if not (math.isfinite(prior.lat) and -90.0 <= prior.lat <= 90.0):
        problems.append(f"lat {prior.lat} is not a latitude in [-90, 90]")
    if not (math.isfinite(prior.lon) and -180.0 <= prior.lon <= 180.0):
        problems.append(f"lon {prior.lon} is not a longitude in [-180, 180]")
    if prior.sigma_m is not None and not (math.isfinite(prior.sigma_m) and prior.sigma_m > 0):
        problems.append(f"prior_sigma_m {prior.sigma_m} must be > 0")
    if prior.altitude_m is not None and not (math.isfinite(prior.altitude_m)
                                             and 0 < prior.altitude_m < 50_000):
        problems.append(f"altitude_m {prior.altitude_m} must be in (0, 50000)")
    if prior.hfov_deg is not None and not (math.isfinite(prior.hfov_deg)
                                           and 0 < prior.hfov_deg < 180):
        problems.append(f"hfov_deg {prior.hfov_deg} must be in (0, 180)")
    if prior.heading_deg is not None and not math.isfinite(prior.heading_deg):
        problems.append(f"heading_deg {prior.heading_deg} is not finite")
    if prior.heading_hint_deg is not None and not math.isfinite(prior.heading_hint_deg):
        problems.append(f"heading_hint_deg {prior.heading_hint_deg} is not finite")
    tilt = tilt_problem(prior.pitch_deg, prior.roll_deg)
    if tilt:
        problems.append(tilt)
    return problems


def covering(references: Sequence[Reference], prior: Prior, frame_size: tuple[int, int],
             config: EngineConfig) -> list[tuple[Reference, float, list[TileKey]]]:
    """(reference, search radius, candidate tiles) for each reference near the prior."""
    out = []
    for ref in references:
        radius = search_radius_m(prior, frame_size, ref.gsd_m, config)
        keys = candidate_tiles(ref, prior, radius, config)
        if keys:
            out.append((ref, radius, keys))
    return out


Best = tuple[Estimate, PreparedFrame, Reference, ReferenceFeatures]
Near = Sequence[tuple[Reference, float, list[TileKey]]]


@dataclass(frozen=True)
class Search:
    """What the keypoint hypotheses gave: the best accepted estimate (if any), one diagnostics
    row per hypothesis tried, and the last rejection's reason."""

    best: Best | None
    tried: tuple[dict[str, Any], ...]
    last_reason: str


def _lap(timings: dict[str, float], name: str, t0: float) -> float:
    """Add the time since ``t0`` to ``timings[name]`` (ms); the time now."""
    now = time.perf_counter()
    timings[name] = round(timings.get(name, 0.0) + (now - t0) * 1000, 2)
    return now


def _reference_union(ref: Reference, prior: Prior, radius_m: float, keys: list[TileKey],
                     diag: dict[str, Any]) -> ReferenceFeatures:
    """The candidate tiles' features within the search circle (first reference's in ``diag``)."""
    f = ref.grid.frame
    px, py = prior_xy(ref, prior)
    r_px = metres_to_map_units(f.pyproj_crs, prior.lon, prior.lat, radius_m) / f.gsd_m
    feats = gather_reference(ref, keys, ((px - f.west) / f.gsd_m, (f.north - py) / f.gsd_m, r_px))
    diag.setdefault("search_radius_m", round(radius_m, 1))
    diag.setdefault("candidate_tiles", [str(k) for k in feats.tiles])
    diag.setdefault("reference_keypoints", len(feats.features))
    return feats


TRACK_WINDOW_MIN_SHARE = 0.35  # the tracked window's least share of the frame's area


def tracked_window(frame: PreparedFrame, inliers: int | None,
                   config: EngineConfig) -> PreparedFrame | None:
    """The middle of a tracked ``frame`` that is matched first: at the previous frame's
    inlier density (``inliers`` over a whole frame) a window of this area holds twice the
    ``early_accept_inliers``, and it is at least ``TRACK_WINDOW_MIN_SHARE`` of the frame.
    None without a count, or when the window would be (nearly) the whole frame."""
    if inliers is None or inliers <= 0:
        return None
    share = max(2.0 * config.early_accept_inliers / inliers, TRACK_WINDOW_MIN_SHARE)
    if share >= 0.9:
        return None
    side = math.sqrt(share)
    h, w = frame.image.shape[:2]
    ow, oh = frame.original_size
    c = frame.from_original @ np.array([ow / 2, oh / 2, 1.0])
    cw, ch = max(round(w * side), 32), max(round(h * side), 32)
    x0 = int(min(max(round(c[0] / c[2] - cw / 2), 0), max(w - cw, 0)))
    y0 = int(min(max(round(c[1] / c[2] - ch / 2), 0), max(h - ch, 0)))
    shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
    return dataclasses.replace(
        frame, image=frame.image[y0:y0 + ch, x0:x0 + cw],
        valid=None if frame.valid is None else frame.valid[y0:y0 + ch, x0:x0 + cw],
        from_original=shift @ frame.from_original)


def _tracked_match(extractor: FeatureExtractor, frame: PreparedFrame, h_px: Matrix,
                   ref_feats: ReferenceFeatures, config: EngineConfig,
                   ) -> tuple[Estimate, dict[str, Any]]:
    """``frame`` warped onto the reference by the prediction ``h_px`` (original px →
    working px), extracted and matched once."""
    first = Estimate(ref_feats.reference, frame.rotation_deg,
                     h_px @ np.linalg.inv(frame.from_original), np.zeros((0, 2)),
                     np.zeros((0, 2)), 0, 0)
    return refine_estimate(extractor, frame, first, ref_feats, config, True, always=True)


def track_estimate(image: NDArray[Any], prior: Prior, near: Near, extractor: FeatureExtractor,
                   config: EngineConfig, progress: Progress, diag: dict[str, Any],
                   timings: dict[str, float]) -> Best | None:
    """The frame matched once, warped onto the reference by the track's prediction
    (``prior.predicted_px``); the estimate when it verifies, else None (the search runs).

    Where the previous frame's inliers (``prior.predicted_inliers``) say a part of the frame
    is enough, only its middle (``tracked_window``) is extracted; the whole frame follows
    when that part gives fewer than ``early_accept_inliers``."""
    found = next(((ref, radius, keys) for ref, radius, keys in near
                  if ref.name == prior.predicted_reference), None)
    if prior.predicted_px is None or found is None or not progress.allows("hypotheses"):
        return None
    ref, radius, keys = found
    progress.total += 1
    progress.tried += 1
    h_px = np.array(prior.predicted_px, np.float64)
    w, h = image.shape[1], image.shape[0]
    scale = local_scale(h_px, w / 2, h / 2)
    heading = top_edge_heading(h_px, (w, h))
    t = time.perf_counter()
    ref_feats = _reference_union(ref, prior, radius, keys, diag)
    t = _lap(timings, "load_tiles", t)
    if len(ref_feats.features) < config.min_inliers:  # over nodata: nothing to match
        diag["tracked"] = {"accepted": False, "reason": _too_few(ref_feats, config)}
        return None
    unscaled = dataclasses.replace(prior, altitude_m=None, hfov_deg=None)
    prepared = prepare_frame(image, unscaled, ref.gsd_m, heading, config.max_prepared_side_px,
                             scale)
    tracked: dict[str, Any] = {"heading_deg": round(heading, 2), "scale": round(scale, 4)}
    window = tracked_window(prepared, prior.predicted_inliers, config)
    found_est: tuple[Estimate, dict[str, Any]] | None = None
    if window is not None:
        est, refined = _tracked_match(extractor, window, h_px, ref_feats, config)
        area = window.image.shape[0] * window.image.shape[1]
        used = ((refined["accepted"] and est.inliers >= config.early_accept_inliers)
                or not progress.allows("hypotheses"))
        tracked["window"] = {
            "share": round(area / (prepared.image.shape[0] * prepared.image.shape[1]), 3),
            "inliers": est.inliers if refined["accepted"] else 0, "used": used}
        if used:
            found_est, prepared = (est, refined), window
    est, refined = found_est or _tracked_match(extractor, prepared, h_px, ref_feats, config)
    _lap(timings, "track", t)
    diag["tracked"] = {"accepted": refined["accepted"], "inliers": est.inliers, **tracked,
                       **({"reason": refined["reason"]} if "reason" in refined else {})}
    if not refined["accepted"] or est.inliers < config.min_inliers:
        return None
    return est, prepared, ref, ref_feats


def _too_few(ref_feats: ReferenceFeatures, config: EngineConfig) -> str:
    return (f"{len(ref_feats.features)} reference keypoints within the search radius of "
            f"{ref_feats.reference} (fewer than the {config.min_inliers} inliers a fix needs)")


def keypoint_search(image: NDArray[Any], prior: Prior, near: Near, extractor: FeatureExtractor,
                    config: EngineConfig, progress: Progress, diag: dict[str, Any],
                    timings: dict[str, float]) -> Search:
    """The (scale, rotation) hypotheses over the covering references in order of likelihood,
    until one has ``early_accept_inliers`` or the budget is spent."""
    expect_unit = prior.altitude_m is not None and prior.hfov_deg is not None
    hypotheses = hypothesis_order(prior, config, expect_unit)
    progress.total += len(hypotheses) * len(near)
    tried: list[dict[str, Any]] = []
    best: Best | None = None
    last_reason = ""
    for ref, radius, keys in near:
        if not progress.allows("hypotheses"):
            break
        t = time.perf_counter()
        ref_feats = _reference_union(ref, prior, radius, keys, diag)
        _lap(timings, "load_tiles", t)
        if len(ref_feats.features) < config.min_inliers:  # no hypothesis could verify
            progress.total -= len(hypotheses)
            last_reason = _too_few(ref_feats, config)
            continue
        for scale, rotation in hypotheses:
            if not progress.allows("hypotheses"):
                break
            progress.tried += 1
            began = time.monotonic()
            t = time.perf_counter()
            prepared = prepare_frame(image, prior, ref.gsd_m, rotation,
                                     config.max_prepared_side_px, scale)
            t = _lap(timings, "prepare", t)
            feats = extract_frame(extractor, prepared, config)
            _lap(timings, "extract", t)
            est = estimate(prepared, feats, ref_feats, config, expect_unit, timings)
            progress.took("hypotheses", began)
            tried.append({"reference": ref.name, "rotation_deg": rotation,
                          "scale": round(prepared.scale, 4),
                          "frame_keypoints": est.frame_keypoints,
                          "matched_keypoints": est.matched_keypoints or est.frame_keypoints,
                          "matches": est.matches, "inliers": est.inliers,
                          "reason": est.reason})
            if est.matrix is None:
                last_reason = est.reason
            elif best is None or est.inliers > best[0].inliers:
                best = (est, prepared, ref, ref_feats)
            if best is not None and best[0].inliers >= config.early_accept_inliers:
                return Search(best, tuple(tried), last_reason)
    return Search(best, tuple(tried), last_reason)


def localize(image: NDArray[Any], prior: Prior, references: Sequence[Reference],
             extractor: FeatureExtractor, config: EngineConfig = EngineConfig(), *,
             timings_ms: Mapping[str, float] | None = None) -> Fix:
    """Localize one frame (H, W[, C], any dtype) near ``prior`` within the frame's time
    budget; see the module docstring."""
    progress = Progress(Budget(config.frame_budget_s, time.monotonic()))
    t_all = time.perf_counter()
    timings: dict[str, float] = dict(timings_ms or {})
    h, w = image.shape[:2]

    def done(fix: Fix) -> Fix:
        timings["total"] = round((time.perf_counter() - t_all) * 1000, 2)
        diagnostics = {**fix.diagnostics, "budget": progress.diagnostics()}
        return dataclasses.replace(fix, diagnostics=diagnostics, timings_ms=timings)

    t = time.perf_counter()
    near = covering(references, prior, (w, h), config)
    _lap(timings, "candidates", t)
    if not near:
        return done(Fix("out_of_coverage",
                        "no reference tile within the search radius of the prior",
                        diagnostics={"references": [r.name for r in references]}))
    diag: dict[str, Any] = {}
    search = Search(None, (), "")
    tracked = None
    if config.dense != "only" and config.refine_passes > 0:
        tracked = track_estimate(image, prior, near, extractor, config, progress, diag,
                                 timings)
    if tracked is not None:
        search = Search(tracked, (), "")
    elif config.dense != "only":
        search = keypoint_search(image, prior, near, extractor, config, progress, diag,
                                 timings)
    diag["hypotheses"] = list(search.tried)
    diag["frame_size"] = [w, h]
    if search.best is None:
        dense_prior, dense_near = _dense_prior(prior, (w, h)), near
        if dense_prior is not prior:
            dense_near = covering(references, dense_prior, (w, h), config)
            if dense_near:
                diag["dense_window"] = "own_position"
            else:  # the frame's own position is off every reference: the track's window
                dense_prior, dense_near = prior, near
        return done(_without_keypoints(image, dense_prior, dense_near, config, progress,
                                       search, diag, timings))
    est, prepared, ref, ref_feats = search.best
    if (tracked is None and config.refine_passes > 0
            and progress.allows("refinement", like="hypotheses")):
        t = time.perf_counter()
        expect_unit = prior.altitude_m is not None and prior.hfov_deg is not None
        est, diag["refinement"] = refine_estimate(extractor, prepared, est, ref_feats, config,
                                                  expect_unit)
        _lap(timings, "refine", t)
    t = time.perf_counter()
    diag["rotation_deg"] = prepared.rotation_deg
    diag["rescale"] = round(prepared.scale, 4)
    fix = make_fix(est, prepared, ref, prior, config, diag)
    _lap(timings, "geometry", t)
    log.debug("fix %s %.6f %.6f inliers=%d", fix.status, fix.lat, fix.lon, fix.inliers)
    return done(fix)


def _dense_prior(prior: Prior, frame_size: tuple[int, int]) -> Prior:
    """The prior the dense stage searches around: the frame's ``own_position`` where a
    placement there could be confirmed by the flight (``service.confirmation.confirmable``),
    else the prior (the track's narrower window)."""
    if prior.own_position is None:
        return prior
    lat, lon, sigma = prior.own_position
    half_diag = frame_half_diagonal_m(frame_size, prior, 0.0)  # 0 without altitude and FOV
    if not confirmable(sigma, half_diag):
        return prior
    return dataclasses.replace(prior, lat=lat, lon=lon, sigma_m=sigma, own_position=None,
                               predicted_px=None, predicted_reference=None)


def _without_keypoints(image: NDArray[Any], prior: Prior, near: Near, config: EngineConfig,
                       progress: Progress, search: Search, diag: dict[str, Any],
                       timings: dict[str, float]) -> Fix:
    """No keypoint hypothesis verified: the dense stage's fix when it finds one, else
    ``no_match`` saying why (the budget first when it cut the search short)."""
    fix, why = None, ""
    if config.dense != "off":
        progress.total += sum(dense_hypotheses(prior, ref, config) for ref, _, _ in near)
        t = time.perf_counter()
        fix, why = _dense_fallback(image, prior, near, config, diag, progress)
        _lap(timings, "dense", t)
    if fix is not None:
        return fix
    reasons = (progress.reason() if progress.exhausted else "", search.last_reason, why)
    return Fix("no_match", "; ".join(r for r in reasons if r) or "no hypothesis verified",
               diagnostics=diag, matches=max((d["matches"] for d in search.tried), default=0))


def _dense_fallback(image: NDArray[Any], prior: Prior, near: Near, config: EngineConfig,
                    diag: dict[str, Any], progress: Progress | None = None,
                    ) -> tuple[Fix | None, str]:
    """The dense stage over the covering references: the fix of the placement that stands out
    most from its own surface (PSR: peaks of different maps are not on one scale), or why
    none."""
    best: tuple[DenseEstimate, Reference] | None = None
    reasons = []
    for ref, radius, _ in near:
        diag.setdefault("search_radius_m", round(radius, 1))
        if progress is not None and not progress.allows("dense"):
            reasons.append("dense stage: not started (time budget spent)")
            break
        found = dense_estimate(image, prior, ref, radius, config, progress)
        if isinstance(found, str):
            reasons.append(found)
        elif best is None or found.result.psr > best[0].result.psr:  # as register_dense ranks
            best = (found, ref)
    diag["frame_size"] = list(image.shape[:2][::-1])
    if best is None:
        return None, "; ".join(dict.fromkeys(reasons))
    return dense_fix(best[0], best[1], prior, config, diag), ""


def prior_xy(reference: Reference, prior: Prior) -> tuple[float, float]:
    """The prior in the reference's working CRS (used by tests and tools)."""
    x, y = lonlat_to_map(parse_crs(reference.grid.frame.crs), prior.lon, prior.lat)
    return float(x), float(y)


def fix_to_dict(fix: Fix) -> dict[str, Any]:
    """JSON-ready dictionary of a fix (lists, not tuples)."""
    def conv(v: Any) -> Any:
        if isinstance(v, tuple | list):
            return [conv(x) for x in v]
        if isinstance(v, Mapping):
            return {str(k): conv(x) for k, x in v.items()}
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, np.generic):
            return v.item()
        return v
    return {k: conv(v) for k, v in fix.__dict__.items() if k != "frame_features"}
