"""Trajectory assembly: a flight's frames in time order → a robust smoother over the whole
sequence → position, velocity and covariance per frame, in a local metric frame (the UTM zone of
the first position), reported in WGS 84.

The smoother is a linear least-squares problem over one state (east, north, v_east, v_north) per
frame, with four kinds of factors:

- **fixes**: the engine's absolute position and covariance (``low_confidence`` inflated);
- **telemetry positions**: the frame's own prior position and ``prior_sigma_m``, when it is
  GNSS-grade (≤ ``GNSS_GRADE_SIGMA_M``) or the flight has no fix;
- **odometry**: the frame's displacement from the previous frame, measured frame to frame;
- **motion**: a constant-velocity model with white acceleration between consecutive frames.

Robustness (iteratively reweighted least squares): motion factors get Huber weights, so a turn
is an allowed manoeuvre with a locally larger process noise instead of a reason to throw fixes
away; fixes, priors and odometry steps get Huber weights too, and those whose leave-one-out
residual is beyond χ²(0.999) are rejected (one at a time, re-admitted when they agree again).
The information matrix is block tridiagonal, so a solve and the marginal covariances cost
O(frames). Pure functions over frozen dataclasses; ``to_geojson``/``to_gpx``/``to_csv`` render.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, Literal
from xml.sax.saxutils import escape

import numpy as np
import pyproj
from numpy.typing import NDArray

from service.calibration import GNSS_GRADE_SIGMA_M, flight_offset, turned_step
from service.headings import reheaded_step, smoothed_headings
from tiles.geodesy import ground_to_map, lonlat_to_map, map_to_lonlat, utm_epsg

REJECT_CHI2_2DOF = 13.82  # χ²(2 dof) at 0.999: a leave-one-out residual beyond this is rejected
READMIT_CHI2_2DOF = 9.21  # χ²(2 dof) at 0.99: a rejected measurement agreeing this well returns
HUBER_2DOF = math.sqrt(5.991)  # Huber threshold on a 2-dof normalised residual (χ² 0.95)
MANOEUVRE_SCALE = 3.0  # a manoeuvre: process noise 3× the nominal acceleration σ …
MANOEUVRE_PRIOR = 0.2  # … on a fifth of the steps a priori
LOW_CONFIDENCE_INFLATION = 4.0
MIN_POSITION_SIGMA_M = 0.5
INITIAL_SPEED_SIGMA_MPS = 20.0
DEFAULT_PRIOR_SIGMA_M = 60.0
DUPLICATE_DT_S = 1.0  # frames sharing a timestamp: the motion between them is that of ≤ 1 s
MAX_ITERATIONS = 60
PREDICT_WINDOW = 20  # frames of the recent past that predict the next one
WEIGHT_TOLERANCE = 0.005  # IRLS stops when no weight moves more than this
DENSE_MAX_STATES = 32  # up to this many states the smoother solves one dense system
Cov2 = tuple[tuple[float, float], tuple[float, float]]
Source = Literal["fix", "odometry", "prior", "predicted"]
Format = Literal["json", "geojson", "gpx", "csv"]
FORMATS: tuple[Format, ...] = ("json", "geojson", "gpx", "csv")


@dataclass(frozen=True)
class Step:
    """Frame-to-frame odometry: this frame's centre minus ``from_frame``'s, metres east/north."""

    from_frame: str
    d_east_m: float
    d_north_m: float
    cov_m2: Cov2


@dataclass(frozen=True)
class Observation:
    """One frame as the smoother sees it: its fix (``lat``/``lon`` None without one), the
    odometry step from the previous frame, and the telemetry prior ``(lat, lon, sigma_m)``."""

    frame_id: str
    t: float  # seconds since the epoch (UTC)
    status: str
    lat: float | None = None
    lon: float | None = None
    covariance_m: Cov2 | None = None
    heading_deg: float | None = None  # of the frame's top edge, from the fix's homography
    odometry: Step | None = None
    prior: tuple[float, float, float] | None = None

    @property
    def usable(self) -> bool:
        return self.status in ("ok", "low_confidence") and self.lat is not None


@dataclass(frozen=True)
class TrackPoint:
    """Smoothed state at one frame's time: position, velocity (east/north m/s), covariances.

    ``source``: what placed the point — ``fix`` (its own fix was used), ``odometry`` (no fix used;
    placed through the steps to its neighbours), ``prior`` (only its telemetry position),
    ``predicted`` (only the motion model).
    """

    frame_id: str
    t: float
    lat: float
    lon: float
    velocity_mps: tuple[float, float]
    position_cov_m2: Cov2
    velocity_cov: Cov2
    measured: bool  # this frame's fix was used
    gated: bool  # this frame had a fix that was rejected as an outlier
    source: Source = "fix"

    @property
    def speed_mps(self) -> float:
        return math.hypot(*self.velocity_mps)

    @property
    def course_deg(self) -> float:
        return math.degrees(math.atan2(self.velocity_mps[0], self.velocity_mps[1])) % 360.0

    @property
    def sigma_m(self) -> float:
        return math.sqrt(max(float(np.linalg.eigvalsh(np.array(self.position_cov_m2)).max()), 0))


@dataclass(frozen=True)
class Track:
    """Observations (time order) and the smoothed track (one point per observation once the
    flight has a position; empty when it has none)."""

    observations: tuple[Observation, ...]
    points: tuple[TrackPoint, ...]
    crs: str | None


# ---------------------------------------------------------------------------------------------
# factors and the block-tridiagonal solve

Vec = NDArray[np.float64]
Mat = NDArray[np.float64]
H_POS = np.hstack([np.eye(2), np.zeros((2, 2))])


def transition(dt: float, accel_sigma: float) -> tuple[Mat, Mat]:
    """(F, Q) of the constant-velocity model over ``dt`` s with white acceleration. Frames
    with one timestamp (dt 0: a clock coarser than the frame rate) get the process noise of
    ``DUPLICATE_DT_S``."""
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    dt = dt if dt > 0 else DUPLICATE_DT_S
    block = np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]]) * accel_sigma ** 2
    qm = np.zeros((4, 4))
    qm[np.ix_([0, 2], [0, 2])] = block
    qm[np.ix_([1, 3], [1, 3])] = block
    return f, qm


def measurement_cov(obs: Observation) -> Mat:
    """R of a fix: its covariance (floored), inflated for low-confidence fixes."""
    r = (np.array(obs.covariance_m, np.float64) if obs.covariance_m is not None
         else np.eye(2) * 25.0)
    r = 0.5 * (r + r.T) + np.eye(2) * MIN_POSITION_SIGMA_M ** 2
    return r * (LOW_CONFIDENCE_INFLATION if obs.status == "low_confidence" else 1.0)


@dataclass(frozen=True)
class Problem:
    """A flight's factors in a local metric frame, as arrays.

    Absolute factors (m): state index ``abs_k``, kind (``abs_fix``: fix, else telemetry
    position), position ``abs_z`` (m, 2), covariance ``abs_r`` (m, 2, 2). Odometry factors (q):
    p[rel_k] − p[rel_k − 1] = ``rel_d`` with covariance ``rel_r``. Motion between states k and
    k+1: ``f[k]``, ``q[k]`` (n−1, 4, 4).
    """

    n: int
    abs_k: NDArray[np.int64]
    abs_fix: NDArray[np.bool_]
    abs_z: NDArray[np.float64]
    abs_r: NDArray[np.float64]
    rel_k: NDArray[np.int64]
    rel_d: NDArray[np.float64]
    rel_r: NDArray[np.float64]
    f: NDArray[np.float64]
    q: NDArray[np.float64]

    @classmethod
    def build(cls, n: int, dts: Vec, absolutes: Sequence[tuple[int, bool, Vec, Mat]],
              relatives: Sequence[tuple[int, Vec, Mat]], accel_sigma: float) -> Problem:
        fq = [transition(float(dt), accel_sigma) for dt in dts]
        return cls(n, np.array([a[0] for a in absolutes], np.int64),
                   np.array([a[1] for a in absolutes], bool),
                   np.array([a[2] for a in absolutes], np.float64).reshape(-1, 2),
                   np.array([a[3] for a in absolutes], np.float64).reshape(-1, 2, 2),
                   np.array([r[0] for r in relatives], np.int64),
                   np.array([r[1] for r in relatives], np.float64).reshape(-1, 2),
                   np.array([r[2] for r in relatives], np.float64).reshape(-1, 2, 2),
                   np.array([x[0] for x in fq], np.float64).reshape(-1, 4, 4),
                   np.array([x[1] for x in fq], np.float64).reshape(-1, 4, 4))


@dataclass
class Weights:
    """IRLS weights (0 = rejected) of the absolute, odometry and motion factors."""

    absolute: Vec
    relative: Vec
    motion: Vec


@dataclass(frozen=True)
class Solution:
    """States (n, 4), marginal covariances (n, 4, 4) and cross-covariances (n−1, 4, 4) of
    consecutive states, cross[k] = Cov(x[k], x[k+1])."""

    x: NDArray[np.float64]
    cov: NDArray[np.float64]
    cross: NDArray[np.float64]


def _inv(m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Batched inverse (an empty batch stays empty)."""
    return np.asarray(np.linalg.inv(m) if m.size else m.copy(), np.float64)


def normal_equations(p: Problem, w: Weights) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                                      NDArray[np.float64]]:
    """(diagonal blocks (n,4,4), upper blocks (n−1,4,4), right-hand side (n,4))."""
    diag = np.zeros((p.n, 4, 4))
    upper = np.zeros((max(p.n - 1, 0), 4, 4))
    rhs = np.zeros((p.n, 4))
    diag[0, 2, 2] = diag[0, 3, 3] = 1.0 / INITIAL_SPEED_SIGMA_MPS ** 2
    info = _inv(p.abs_r) * w.absolute[:, None, None]
    pos_diag, pos_rhs, pos_upper = diag[:, :2, :2], rhs[:, :2], upper[:, :2, :2]  # views
    np.add.at(pos_diag, p.abs_k, info)
    np.add.at(pos_rhs, p.abs_k, np.einsum("kij,kj->ki", info, p.abs_z))
    info = _inv(p.rel_r) * w.relative[:, None, None]
    b = np.einsum("kij,kj->ki", info, p.rel_d)
    for k, sign in ((p.rel_k - 1, -1.0), (p.rel_k, 1.0)):
        np.add.at(pos_diag, k, info)
        np.add.at(pos_rhs, k, sign * b)
    np.add.at(pos_upper, p.rel_k - 1, -info)
    if p.n > 1:
        wq = _inv(p.q) * w.motion[:, None, None]
        ft_w = np.einsum("kji,kjl->kil", p.f, wq)
        diag[:-1] += np.einsum("kij,kjl->kil", ft_w, p.f)
        diag[1:] += wq
        upper -= ft_w
    return diag, upper, rhs


def solve_tridiagonal(diag: NDArray[np.float64], upper: NDArray[np.float64],
                      rhs: NDArray[np.float64]) -> Solution:
    """Solve the symmetric block-tridiagonal system and return the blocks of its inverse on and
    next to the diagonal (the marginal and consecutive cross covariances).

    Up to ``DENSE_MAX_STATES`` states (a prediction window) as one dense inverse, which costs
    less than the block recursion's Python loop there; beyond it the recursion, linear in n."""
    n = diag.shape[0]
    if n <= DENSE_MAX_STATES:
        return _solve_dense(diag, upper, rhs)
    s_inv = np.zeros_like(diag)
    y = np.zeros_like(rhs)
    s = diag[0]
    y[0] = rhs[0]
    for k in range(n):
        if k > 0:
            b = upper[k - 1]
            g = b.T @ s_inv[k - 1]
            s = diag[k] - g @ b
            y[k] = rhs[k] - g @ y[k - 1]
        s_inv[k] = np.linalg.inv(0.5 * (s + s.T))
    x = np.zeros_like(rhs)
    cov = np.zeros_like(diag)
    cross = np.zeros_like(upper)
    x[-1] = s_inv[-1] @ y[-1]
    cov[-1] = s_inv[-1]
    for k in range(n - 2, -1, -1):
        a = s_inv[k] @ upper[k]
        x[k] = s_inv[k] @ y[k] - a @ x[k + 1]
        cross[k] = -a @ cov[k + 1]
        c = s_inv[k] + a @ cov[k + 1] @ a.T
        cov[k] = 0.5 * (c + c.T)
    return Solution(x, cov, cross)


def _solve_dense(diag: NDArray[np.float64], upper: NDArray[np.float64],
                 rhs: NDArray[np.float64]) -> Solution:
    """``solve_tridiagonal`` through the dense (4n, 4n) inverse."""
    n = diag.shape[0]
    full = np.zeros((n, 4, n, 4))
    k = np.arange(n)
    full[k, :, k, :] = diag
    full[k[:-1], :, k[1:], :] = upper
    full[k[1:], :, k[:-1], :] = np.swapaxes(upper, 1, 2)
    a = full.reshape(4 * n, 4 * n)
    inv = np.linalg.inv(0.5 * (a + a.T))
    x = (inv @ rhs.reshape(-1)).reshape(n, 4)
    blocks = inv.reshape(n, 4, n, 4)
    cov = blocks[k, :, k, :]
    cross = np.asarray(blocks[k[:-1], :, k[1:], :], np.float64)
    return Solution(x, 0.5 * (cov + np.swapaxes(cov, 1, 2)), cross)


def huber(d2: NDArray[np.float64], k: float) -> NDArray[np.float64]:
    """Huber weights of residuals with Mahalanobis² ``d2``."""
    d = np.sqrt(np.maximum(d2, 0.0))
    return np.where(d <= k, 1.0, k / np.maximum(d, 1e-12))


def manoeuvre_weight(d2: NDArray[np.float64]) -> NDArray[np.float64]:
    """Information weights of motion factors whose 4-dof residuals are ``d2`` (Mahalanobis²):
    the expectation step of a two-component process noise — nominal Q, or a manoeuvre with
    ``MANOEUVRE_SCALE``² × Q with prior probability ``MANOEUVRE_PRIOR``."""
    s2 = MANOEUVRE_SCALE ** 2
    # log-odds of the manoeuvre component (4 dof: the density scales as s2⁻²)
    log_odds = (math.log(MANOEUVRE_PRIOR / (1.0 - MANOEUVRE_PRIOR)) - 2.0 * math.log(s2)
                + 0.5 * d2 * (1.0 - 1.0 / s2))
    resp = 1.0 / (1.0 + np.exp(-np.clip(log_odds, -50.0, 50.0)))
    out: NDArray[np.float64] = (1.0 - resp) + resp / s2
    return out


def _chi2(res: NDArray[np.float64], cov: NDArray[np.float64]) -> NDArray[np.float64]:
    """Batched Mahalanobis² of residuals (m, 2) under covariances (m, 2, 2)."""
    if not len(res):
        return np.zeros(0)
    out: NDArray[np.float64] = np.einsum("ki,ki->k", res, np.linalg.solve(cov, res[..., None])[
        ..., 0])
    return out


def loo_chi2(res: NDArray[np.float64], r: NDArray[np.float64], weight: NDArray[np.float64],
             p_model: NDArray[np.float64]) -> NDArray[np.float64]:
    """Leave-one-out test of 2-dof measurements: the Mahalanobis² of each residual against the
    solution without it, with its nominal covariance ``r``.

    ``res``: measurement − model (m, 2); ``weight``: the IRLS weight it was solved with (0: not
    used, so already left out); ``p_model``: the covariance of the modelled quantity in that
    solution. A measurement that alone determines the quantity cannot be checked (0)."""
    out = np.zeros(len(res))
    if not len(res):
        return out
    unused = weight <= 0
    out[unused] = _chi2(res[unused], r[unused] + p_model[unused])
    used = ~unused
    if used.any():
        r_eff = r[used] / weight[used, None, None]
        c = r_eff - p_model[used]
        c = 0.5 * (c + np.swapaxes(c, 1, 2))
        checkable = np.linalg.eigvalsh(c)[:, 0] > 1e-6 * np.trace(r_eff, axis1=1, axis2=2)
        gain = np.einsum("kij,kjl->kil", r_eff, _inv(np.where(checkable[:, None, None], c,
                                                              np.eye(2))))
        res_loo = np.einsum("kij,kj->ki", gain, res[used])  # against the solution without it
        p_loo = np.einsum("kij,kjl->kil", gain, p_model[used])
        p_loo = 0.5 * (p_loo + np.swapaxes(p_loo, 1, 2))
        out[used] = np.where(checkable, _chi2(res_loo, r[used] + p_loo), 0.0)
    return out


def _residuals(p: Problem, w: Weights, sol: Solution,
               ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
                          NDArray[np.float64]]:
    """(d², leave-one-out d²) of the absolute factors, then of the odometry factors."""
    res_a = p.abs_z - sol.x[p.abs_k, :2]
    loo_a = loo_chi2(res_a, p.abs_r, w.absolute, sol.cov[p.abs_k, :2, :2])
    k = p.rel_k
    res_r = p.rel_d - (sol.x[k, :2] - sol.x[k - 1, :2])
    c = sol.cross[k - 1, :2, :2]
    p_rel = sol.cov[k, :2, :2] + sol.cov[k - 1, :2, :2] - c - np.swapaxes(c, 1, 2)
    loo_r = loo_chi2(res_r, p.rel_r, w.relative, p_rel)
    return _chi2(res_a, p.abs_r), loo_a, _chi2(res_r, p.rel_r), loo_r


def _reweight(p: Problem, w: Weights, sol: Solution, hard: bool) -> float:
    """One IRLS update of ``w`` in place: the largest weight change (inf when a measurement was
    rejected or re-admitted)."""
    old = np.concatenate([w.absolute, w.relative, w.motion])
    d2_a, loo_a, d2_r, loo_r = _residuals(p, w, sol)
    decided = False
    for weights, d2, loo in ((w.absolute, d2_a, loo_a), (w.relative, d2_r, loo_r)):
        rejected = weights <= 0
        back = rejected & (loo < READMIT_CHI2_2DOF) if hard else np.zeros_like(rejected)
        weights[~rejected | back] = huber(d2[~rejected | back], HUBER_2DOF)
        decided |= bool(back.any())
    if hard:  # reject the single worst measurement beyond the gate
        cand = np.concatenate([np.where(w.absolute > 0, loo_a, 0.0),
                               np.where(w.relative > 0, loo_r, 0.0)])
        if cand.size and cand.max() > REJECT_CHI2_2DOF:
            i = int(cand.argmax())
            if i < len(w.absolute):
                w.absolute[i] = 0.0
            else:
                w.relative[i - len(w.absolute)] = 0.0
            decided = True
    if p.n > 1:
        res_m = sol.x[1:] - np.einsum("kij,kj->ki", p.f, sol.x[:-1])
        d2_m = np.einsum("ki,ki->k", res_m, np.linalg.solve(p.q, res_m[..., None])[..., 0])
        w.motion[:] = manoeuvre_weight(d2_m)
    if decided:
        return math.inf
    new = np.concatenate([w.absolute, w.relative, w.motion])
    return float(np.abs(new - old).max()) if new.size else 0.0


def _solve(p: Problem, w: Weights) -> Solution:
    return solve_tridiagonal(*normal_equations(p, w))


def robust_solve(p: Problem) -> tuple[Solution, Weights]:
    """IRLS: Huber and manoeuvre weights to convergence, then hard rejection of the worst
    inconsistent measurement at a time, with re-admission, to a fixed point."""
    w = Weights(np.ones(len(p.abs_k)), np.ones(len(p.rel_k)), np.ones(max(p.n - 1, 0)))
    sol = _solve(p, w)
    hard = False
    for _ in range(MAX_ITERATIONS):
        change = _reweight(p, w, sol, hard)
        sol = _solve(p, w)
        if change < WEIGHT_TOLERANCE:
            if hard:
                break
            hard = True
    return sol, w


# ---------------------------------------------------------------------------------------------
# observations → problem → track


def local_crs(observations: Sequence[Observation]) -> pyproj.CRS | None:
    """The UTM zone of the first position (fix or telemetry prior); None without one."""
    for o in observations:
        if o.usable and o.lat is not None and o.lon is not None:
            return pyproj.CRS.from_epsg(utm_epsg(o.lon, o.lat))
        if o.prior is not None:
            return pyproj.CRS.from_epsg(utm_epsg(o.prior[1], o.prior[0]))
    return None


def order(observations: Sequence[Observation]) -> list[Observation]:
    """Time order (ties by frame id), whatever the arrival order."""
    return sorted(observations, key=lambda o: (o.t, o.frame_id))


def build_problem(obs: Sequence[Observation], crs: pyproj.CRS, accel_sigma: float,
                  ) -> tuple[Problem, Vec, Mat]:
    """Factors of time-ordered observations in the local map frame (UTM metres, centred on the
    first position, which is also returned); measurements in true east/north metres (fix and
    odometry covariances, steps) are turned into the map's grid (``ground_to_map``)."""
    absolutes: list[tuple[int, bool, Vec, Mat]] = []
    relatives: list[tuple[int, Vec, Mat]] = []
    origin: Vec | None = None
    any_fix = any(o.usable for o in obs)
    jac = np.eye(2)
    for k, o in enumerate(obs):
        for kind, lonlat, r in _positions(o, any_fix):
            xy = np.array(lonlat_to_map(crs, lonlat[0], lonlat[1]), np.float64)
            if origin is None:
                origin = xy
                jac = ground_to_map(crs, lonlat[0], lonlat[1])
            absolutes.append((k, kind == "fix", xy - origin, jac @ r @ jac.T))
    for k, o in enumerate(obs):
        step = o.odometry
        if step is not None and k > 0 and step.from_frame == obs[k - 1].frame_id:
            cov = np.array(step.cov_m2, np.float64)
            cov = jac @ (0.5 * (cov + cov.T) + np.eye(2) * 1e-4) @ jac.T
            relatives.append((k, jac @ np.array([step.d_east_m, step.d_north_m]), cov))
    dts = np.diff(np.array([o.t for o in obs], np.float64))
    return (Problem.build(len(obs), dts, absolutes, relatives, accel_sigma),
            np.zeros(2) if origin is None else origin, jac)


def _positions(o: Observation, any_fix: bool,
               ) -> list[tuple[Literal["fix", "prior"], tuple[float, float], Mat]]:
    """The frame's absolute positions: its fix, and its telemetry position when that is
    GNSS-grade or the flight has no fix at all (a looser one is usually a drifting INS whose
    error is shared by consecutive frames: as independent measurements they would average into
    a false certainty, so they only seed the search)."""
    out: list[tuple[Literal["fix", "prior"], tuple[float, float], Mat]] = []
    if o.usable and o.lat is not None and o.lon is not None:
        out.append(("fix", (o.lon, o.lat), measurement_cov(o)))
    if o.prior is not None and (not any_fix or o.prior[2] <= GNSS_GRADE_SIGMA_M):
        lat, lon, sigma = o.prior
        out.append(("prior", (lon, lat), np.eye(2) * max(sigma, MIN_POSITION_SIGMA_M) ** 2))
    return out


def _pair(m: NDArray[np.float64]) -> Cov2:
    return ((float(m[0, 0]), float(m[0, 1])), (float(m[1, 0]), float(m[1, 1])))


def _sources(p: Problem, w: Weights) -> list[tuple[Source, bool, bool]]:
    """(source, measured, gated) per state."""
    used_a = w.absolute > 0
    fix_used = np.zeros(p.n, bool)
    fix_gated = np.zeros(p.n, bool)
    prior_used = np.zeros(p.n, bool)
    odo_used = np.zeros(p.n, bool)
    fix_used[p.abs_k[p.abs_fix & used_a]] = True
    fix_gated[p.abs_k[p.abs_fix & ~used_a]] = True
    prior_used[p.abs_k[~p.abs_fix & used_a]] = True
    used_r = p.rel_k[w.relative > 0]
    odo_used[used_r] = odo_used[used_r - 1] = True
    out: list[tuple[Source, bool, bool]] = []
    for k in range(p.n):
        src: Source = ("fix" if fix_used[k] else "odometry" if odo_used[k]
                       else "prior" if prior_used[k] else "predicted")
        out.append((src, bool(fix_used[k]), bool(fix_gated[k] and not fix_used[k])))
    return out


def assemble(observations: Sequence[Observation], accel_sigma: float = 1.5) -> Track:
    """Observations in time order and the smoothed track (empty without any position)."""
    obs = order(observations)
    crs = local_crs(obs)
    if crs is None:
        return Track(tuple(obs), (), None)
    problem, origin, jac = build_problem(obs, crs, accel_sigma)
    sol, w = robust_solve(problem)
    back = np.linalg.inv(jac)  # map grid → true east/north metres
    points = []
    for o, x, p, (src, measured, gated) in zip(obs, sol.x, sol.cov, _sources(problem, w),
                                               strict=True):
        lon, lat = map_to_lonlat(crs, float(origin[0] + x[0]), float(origin[1] + x[1]))
        v = back @ x[2:]
        points.append(TrackPoint(o.frame_id, o.t, float(lat), float(lon),
                                 (float(v[0]), float(v[1])), _pair(back @ p[:2, :2] @ back.T),
                                 _pair(back @ p[2:, 2:] @ back.T), measured, gated, src))
    return Track(tuple(obs), tuple(points), f"EPSG:{crs.to_epsg()}")


def _cov(v: Any) -> Cov2 | None:
    return None if v is None else ((float(v[0][0]), float(v[0][1])),
                                   (float(v[1][0]), float(v[1][1])))


def step_of(v: Any) -> Step | None:
    """An odometry record (a fix's ``odometry`` field) as a ``Step``; None without a step."""
    if not isinstance(v, dict) or v.get("d_east_m") is None or v.get("from_frame") is None:
        return None
    cov = _cov(v.get("cov_m2"))
    if cov is None:
        return None
    return Step(str(v["from_frame"]), float(v["d_east_m"]), float(v["d_north_m"]), cov)


def _prior(fix: dict[str, Any]) -> tuple[float, float, float] | None:
    """The frame's own telemetry position (not one the service derived from the track)."""
    prior = fix.get("telemetry")
    if not isinstance(prior, dict) and fix.get("prior_source") == "telemetry":
        prior = fix.get("prior")
    if not isinstance(prior, dict):
        return None
    if prior.get("lat") is None or prior.get("lon") is None:
        return None
    sigma = prior.get("sigma_m")
    return (float(prior["lat"]), float(prior["lon"]),
            DEFAULT_PRIOR_SIGMA_M if sigma is None else float(sigma))


def observations(fixes: Sequence[dict[str, Any]]) -> list[Observation]:
    """Stored fix dictionaries (``Store.fixes``) → smoother observations. The odometry steps
    measured with a telemetry heading are turned by the flight's own heading offset once its
    GNSS shows it (``service.calibration.flight_offset``), unless the upload gave one, and
    then by their heading smoothed along the flight (``service.headings``)."""
    given = any((f.get("heading_offset") or {}).get("source") == "upload" for f in fixes)
    offset = None if given else flight_offset(fixes)
    if offset is not None:
        fixes = [{**f, "odometry": turned_step(f["odometry"], float(offset["deg"]))}
                 if isinstance(f.get("odometry"), dict) else f for f in fixes]
    smoothed = smoothed_headings(fixes)
    out = []
    for f in fixes:
        heading = f.get("heading_deg")
        step = f.get("odometry")
        found = smoothed.get(str(f.get("frame_id")))
        if found is not None and isinstance(step, dict):
            step = reheaded_step(step, found)
        out.append(Observation(str(f["frame_id"]), float(f["t"]), str(f["status"]), f.get("lat"),
                               f.get("lon"), _cov(f.get("covariance_m")),
                               None if heading is None else float(heading),
                               step_of(step), _prior(f)))
    return out


def flight_track(fixes: Sequence[dict[str, Any]], accel_sigma: float = 1.5) -> Track:
    """A flight's track from its stored fix dictionaries (what ``GET /trajectory`` serves)."""
    return assemble(observations(fixes), accel_sigma)


def predict_prior(observations: Sequence[Observation], t: float, accel_sigma: float = 1.5,
                  ) -> tuple[float, float, float] | None:
    """(lat, lon, 1-σ m) at time ``t`` from the smoothed past, carried forward by the motion
    model; None when nothing before ``t`` has a position."""
    past = [o for o in order(observations) if o.t <= t][-PREDICT_WINDOW:]
    crs = local_crs(past)
    if crs is None:
        return None
    problem, origin, _ = build_problem(past, crs, accel_sigma)
    sol, _ = robust_solve(problem)
    f, q = transition(max(t - past[-1].t, 0.0), accel_sigma)
    x = f @ sol.x[-1]
    p = f @ sol.cov[-1] @ f.T + q
    lon, lat = map_to_lonlat(crs, float(origin[0] + x[0]), float(origin[1] + x[1]))
    sigma = math.sqrt(max(float(np.linalg.eigvalsh(p[:2, :2]).max()), 0.0))
    return float(lat), float(lon), sigma


# ---------------------------------------------------------------------------------------------
# rendering


def iso(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="milliseconds").replace("+00:00",
                                                                                      "Z")


def point_dict(p: TrackPoint) -> dict[str, Any]:
    return {"frame_id": p.frame_id, "t": p.t, "time": iso(p.t), "lat": p.lat, "lon": p.lon,
            "velocity_mps": list(p.velocity_mps), "speed_mps": round(p.speed_mps, 3),
            "course_deg": round(p.course_deg, 2), "sigma_m": round(p.sigma_m, 3),
            "position_cov_m2": [list(r) for r in p.position_cov_m2],
            "velocity_cov": [list(r) for r in p.velocity_cov], "measured": p.measured,
            "gated": p.gated, "source": p.source}


Layer = Literal["track", "points", "fixes"]
LAYERS: tuple[Layer, ...] = ("track", "points", "fixes")


def to_geojson(track: Track, fixes: Sequence[dict[str, Any]],
               layer: Layer = "track") -> dict[str, Any]:
    """A FeatureCollection of one geometry type, so GIS tools convert it as one layer:
    ``track`` the smoothed track as a LineString; ``points`` one Point per smoothed track point
    (σ, velocity, what placed it); ``fixes`` one Point per raw fix."""
    features: list[dict[str, Any]] = []
    if layer == "track" and track.points:
        features.append({
            "type": "Feature", "id": "smoothed",
            "geometry": {"type": "LineString",
                         "coordinates": [[p.lon, p.lat] for p in track.points]},
            "properties": {"kind": "smoothed", "start": iso(track.points[0].t),
                           "end": iso(track.points[-1].t), "points": len(track.points)}})
    elif layer == "points":
        for p in track.points:
            props = {k: v for k, v in point_dict(p).items()
                     if k in ("frame_id", "time", "t", "sigma_m", "speed_mps", "course_deg",
                              "measured", "gated", "source")}
            features.append({"type": "Feature", "id": p.frame_id,
                             "geometry": {"type": "Point", "coordinates": [p.lon, p.lat]},
                             "properties": {"kind": "smoothed", **props}})
    elif layer == "fixes":
        for fx in fixes:
            if fx.get("lat") is None:
                continue
            props = {k: fx[k] for k in ("frame_id", "time", "status", "sigma_m", "inliers")
                     if k in fx}
            features.append({"type": "Feature", "id": fx.get("frame_id"),
                             "geometry": {"type": "Point",
                                          "coordinates": [fx["lon"], fx["lat"]]},
                             "properties": {"kind": "fix", **props}})
    return {"type": "FeatureCollection", "features": features}


GPX_NS = "urn:irfix:gpx:1"


def to_gpx(track: Track, name: str) -> str:
    """GPX 1.1 with the smoothed track (trk) and the raw fixes (wpt). GPX has no field for an
    accuracy in metres (``hdop`` is a dilution of precision, which a fix does not have): each
    track point's 1-σ goes in ``<extensions><irfix:sigma_m>``."""
    lines = ['<?xml version="1.0" encoding="UTF-8"?>',
             '<gpx version="1.1" creator="irfix" xmlns="http://www.topografix.com/GPX/1/1" '
             f'xmlns:irfix="{GPX_NS}">']
    for o in track.observations:
        if o.usable:
            lines.append(f'  <wpt lat="{o.lat:.8f}" lon="{o.lon:.8f}"><time>{iso(o.t)}</time>'
                         f'<name>{escape(o.frame_id)}</name><type>{o.status}</type></wpt>')
    lines.append(f"  <trk><name>{escape(name)}</name><trkseg>")
    for p in track.points:
        lines.append(f'    <trkpt lat="{p.lat:.8f}" lon="{p.lon:.8f}"><time>{iso(p.t)}</time>'
                     f"<extensions><irfix:sigma_m>{p.sigma_m:.2f}</irfix:sigma_m>"
                     f"<irfix:source>{p.source}</irfix:source></extensions></trkpt>")
    lines += ["  </trkseg></trk>", "</gpx>", ""]
    return "\n".join(lines)


CSV_COLUMNS = ("frame_id", "time", "t", "status", "fix_lat", "fix_lon", "fix_sigma_m", "lat",
               "lon", "sigma_m", "ve_mps", "vn_mps", "speed_mps", "measured", "gated", "source")


def to_csv(track: Track, fixes: Sequence[dict[str, Any]]) -> str:
    """One row per frame: the raw fix and the smoothed state."""
    by_id = {p.frame_id: p for p in track.points}
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for fx in fixes:
        p = by_id.get(str(fx["frame_id"]))
        writer.writerow([
            fx["frame_id"], fx.get("time", ""), fx.get("t", ""), fx.get("status", ""),
            fx.get("lat", ""), fx.get("lon", ""), fx.get("sigma_m", ""),
            "" if p is None else f"{p.lat:.8f}", "" if p is None else f"{p.lon:.8f}",
            "" if p is None else f"{p.sigma_m:.3f}",
            "" if p is None else f"{p.velocity_mps[0]:.3f}",
            "" if p is None else f"{p.velocity_mps[1]:.3f}",
            "" if p is None else f"{p.speed_mps:.3f}",
            "" if p is None else int(p.measured), "" if p is None else int(p.gated),
            "" if p is None else p.source])
    return buf.getvalue()
