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
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Literal
from xml.sax.saxutils import escape

import numpy as np
import pyproj
from numpy.typing import NDArray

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
GNSS_GRADE_SIGMA_M = 10.0  # a telemetry position this good always enters the track
DUPLICATE_DT_S = 1.0  # frames sharing a timestamp: the motion between them is that of ≤ 1 s
MAX_ITERATIONS = 60
WEIGHT_TOLERANCE = 0.005  # IRLS stops when no weight moves more than this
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
class Absolute:
    """A position factor on state ``k``: z (local metres) with covariance r."""

    k: int
    kind: Literal["fix", "prior"]
    z: Vec
    r: Mat


@dataclass(frozen=True)
class Relative:
    """An odometry factor: p[k] − p[k−1] = d, covariance r."""

    k: int
    d: Vec
    r: Mat


@dataclass(frozen=True)
class Problem:
    """A flight's factors in a local metric frame centred on ``origin``."""

    n: int
    dts: Vec  # dts[k] = t[k+1] − t[k]
    absolutes: tuple[Absolute, ...]
    relatives: tuple[Relative, ...]
    accel_sigma: float


@dataclass
class Weights:
    """IRLS weights (0 = rejected) of each factor, by list position."""

    absolute: Vec
    relative: Vec
    motion: Vec
    rejected_abs: set[int] = field(default_factory=set)
    rejected_rel: set[int] = field(default_factory=set)


@dataclass(frozen=True)
class Solution:
    """States (n, 4), marginal covariances (n, 4, 4) and cross-covariances (n−1, 4, 4) of
    consecutive states, cross[k] = Cov(x[k], x[k+1])."""

    x: NDArray[np.float64]
    cov: NDArray[np.float64]
    cross: NDArray[np.float64]


def _info(r: Mat, w: float) -> Mat:
    return np.linalg.inv(r) * w


def normal_equations(p: Problem, w: Weights) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                                      NDArray[np.float64]]:
    """(diagonal blocks (n,4,4), upper blocks (n−1,4,4), right-hand side (n,4))."""
    diag = np.zeros((p.n, 4, 4))
    upper = np.zeros((max(p.n - 1, 0), 4, 4))
    rhs = np.zeros((p.n, 4))
    diag[0, 2, 2] = diag[0, 3, 3] = 1.0 / INITIAL_SPEED_SIGMA_MPS ** 2
    for i, a in enumerate(p.absolutes):
        if w.absolute[i] > 0:
            info = _info(a.r, w.absolute[i])
            diag[a.k] += H_POS.T @ info @ H_POS
            rhs[a.k] += H_POS.T @ info @ a.z
    for i, o in enumerate(p.relatives):
        if w.relative[i] > 0:
            info = H_POS.T @ _info(o.r, w.relative[i]) @ H_POS
            d4 = np.concatenate([o.d, np.zeros(2)])
            diag[o.k - 1] += info
            diag[o.k] += info
            upper[o.k - 1] -= info
            rhs[o.k - 1] -= info @ d4
            rhs[o.k] += info @ d4
    for k in range(p.n - 1):
        f, q = transition(float(p.dts[k]), p.accel_sigma)
        info = _info(q, w.motion[k])
        diag[k] += f.T @ info @ f
        diag[k + 1] += info
        upper[k] -= f.T @ info
    return diag, upper, rhs


def solve_tridiagonal(diag: NDArray[np.float64], upper: NDArray[np.float64],
                      rhs: NDArray[np.float64]) -> Solution:
    """Solve the symmetric block-tridiagonal system and return the blocks of its inverse on and
    next to the diagonal (the marginal and consecutive cross covariances)."""
    n = diag.shape[0]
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


def _huber(d2: float, k: float) -> float:
    d = math.sqrt(max(d2, 0.0))
    return 1.0 if d <= k else k / d


def manoeuvre_weight(d2: float) -> float:
    """Information weight of a motion factor whose 4-dof residual is ``d2`` (Mahalanobis²):
    the expectation step of a two-component process noise — nominal Q, or a manoeuvre with
    ``MANOEUVRE_SCALE``² × Q with prior probability ``MANOEUVRE_PRIOR``."""
    s2 = MANOEUVRE_SCALE ** 2
    nominal = (1.0 - MANOEUVRE_PRIOR) * math.exp(-0.5 * d2)
    manoeuvre = MANOEUVRE_PRIOR / s2 ** 2 * math.exp(-0.5 * d2 / s2)
    resp = manoeuvre / (nominal + manoeuvre) if nominal + manoeuvre > 0 else 1.0
    return (1.0 - resp) + resp / s2


def _chi2(res: Vec, cov: Mat) -> float:
    try:
        return float(res @ np.linalg.solve(cov, res))
    except np.linalg.LinAlgError:
        return math.inf


def loo_chi2(res: Vec, r: Mat, r_eff: Mat, p_model: Mat, used: bool) -> float:
    """Leave-one-out test of a 2-dof measurement: the Mahalanobis² of its residual against the
    solution without it, with its nominal covariance ``r``.

    ``res``: measurement − model; ``r_eff``: the covariance it was solved with (Huber-inflated);
    ``p_model``: the covariance of the modelled quantity in that solution. A measurement that
    was not used is already left out. One that alone determines the quantity cannot be checked
    (0)."""
    if not used:
        return _chi2(res, r + p_model)
    c = r_eff - p_model
    if float(np.linalg.eigvalsh(0.5 * (c + c.T)).min()) <= 1e-6 * float(np.trace(r_eff)):
        return 0.0
    gain = r_eff @ np.linalg.inv(c)
    res_loo = gain @ res  # residual against the solution without the measurement
    p_loo = gain @ p_model  # covariance of that solution's prediction
    return _chi2(res_loo, r + 0.5 * (p_loo + p_loo.T))


def _abs_residual(p: Problem, w: Weights, sol: Solution, i: int) -> tuple[float, float]:
    """(d² against the nominal covariance, leave-one-out d²) of absolute factor i."""
    a = p.absolutes[i]
    res = a.z - sol.x[a.k, :2]
    used = w.absolute[i] > 0
    r_eff = a.r / (w.absolute[i] if used else 1.0)
    return _chi2(res, a.r), loo_chi2(res, a.r, r_eff, sol.cov[a.k, :2, :2], bool(used))


def _rel_residual(p: Problem, w: Weights, sol: Solution, i: int) -> tuple[float, float]:
    o = p.relatives[i]
    res = o.d - (sol.x[o.k, :2] - sol.x[o.k - 1, :2])
    c = sol.cross[o.k - 1, :2, :2]
    p_model = sol.cov[o.k, :2, :2] + sol.cov[o.k - 1, :2, :2] - c - c.T
    used = w.relative[i] > 0
    r_eff = o.r / (w.relative[i] if used else 1.0)
    return _chi2(res, o.r), loo_chi2(res, o.r, r_eff, p_model, bool(used))


def _motion_d2(p: Problem, sol: Solution, k: int) -> float:
    f, q = transition(float(p.dts[k]), p.accel_sigma)
    return _chi2(sol.x[k + 1] - f @ sol.x[k], q)


def _reweight(p: Problem, w: Weights, sol: Solution, hard: bool) -> float:
    """One IRLS update of ``w`` in place: the largest weight change (inf when a measurement was
    rejected)."""
    old = (w.absolute.copy(), w.relative.copy(), w.motion.copy())
    worst: tuple[float, str, int] | None = None
    for kind, n, residual, rejected in (
            ("abs", len(p.absolutes), _abs_residual, w.rejected_abs),
            ("rel", len(p.relatives), _rel_residual, w.rejected_rel)):
        weights = w.absolute if kind == "abs" else w.relative
        for i in range(n):
            d2, loo = residual(p, w, sol, i)
            if i in rejected:
                if hard and loo < READMIT_CHI2_2DOF:
                    rejected.discard(i)
                    weights[i] = _huber(d2, HUBER_2DOF)
                continue
            weights[i] = _huber(d2, HUBER_2DOF)
            if hard and loo > REJECT_CHI2_2DOF and (worst is None or loo > worst[0]):
                worst = (loo, kind, i)
    if worst is not None:
        (w.rejected_abs if worst[1] == "abs" else w.rejected_rel).add(worst[2])
        (w.absolute if worst[1] == "abs" else w.relative)[worst[2]] = 0.0
    for k in range(p.n - 1):
        w.motion[k] = manoeuvre_weight(_motion_d2(p, sol, k))
    if worst is not None:
        return math.inf
    new = (w.absolute, w.relative, w.motion)
    return max((float(np.abs(a - b).max()) for a, b in zip(old, new, strict=True) if a.size),
               default=0.0)


def _solve(p: Problem, w: Weights) -> Solution:
    return solve_tridiagonal(*normal_equations(p, w))


def robust_solve(p: Problem) -> tuple[Solution, Weights]:
    """IRLS: Huber weights to convergence (convex), then hard rejection of the worst
    inconsistent measurement at a time, with re-admission, to a fixed point."""
    w = Weights(np.ones(len(p.absolutes)), np.ones(len(p.relatives)), np.ones(max(p.n - 1, 0)))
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
    absolutes: list[Absolute] = []
    relatives: list[Relative] = []
    origin: Vec | None = None
    any_fix = any(o.usable for o in obs)
    jac = np.eye(2)
    for k, o in enumerate(obs):
        for kind, lonlat, r in _positions(o, any_fix):
            xy = np.array(lonlat_to_map(crs, lonlat[0], lonlat[1]), np.float64)
            if origin is None:
                origin = xy
                jac = ground_to_map(crs, lonlat[0], lonlat[1])
            absolutes.append(Absolute(k, kind, xy - origin, jac @ r @ jac.T))
    for k, o in enumerate(obs):
        step = o.odometry
        if step is not None and k > 0 and step.from_frame == obs[k - 1].frame_id:
            cov = np.array(step.cov_m2, np.float64)
            cov = jac @ (0.5 * (cov + cov.T) + np.eye(2) * 1e-4) @ jac.T
            relatives.append(Relative(k, jac @ np.array([step.d_east_m, step.d_north_m]), cov))
    dts = np.diff(np.array([o.t for o in obs], np.float64))
    return (Problem(len(obs), dts, tuple(absolutes), tuple(relatives), accel_sigma),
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
    fix_used = [False] * p.n
    fix_gated = [False] * p.n
    prior_used = [False] * p.n
    odo_used = [False] * p.n
    for i, a in enumerate(p.absolutes):
        used = bool(w.absolute[i] > 0)
        if a.kind == "fix":
            fix_used[a.k] |= used
            fix_gated[a.k] |= not used
        else:
            prior_used[a.k] |= used
    for i, o in enumerate(p.relatives):
        if w.relative[i] > 0:
            odo_used[o.k] = odo_used[o.k - 1] = True
    out: list[tuple[Source, bool, bool]] = []
    for k in range(p.n):
        src: Source = ("fix" if fix_used[k] else "odometry" if odo_used[k]
                       else "prior" if prior_used[k] else "predicted")
        out.append((src, fix_used[k], fix_gated[k] and not fix_used[k]))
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


def _step(v: Any) -> Step | None:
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
    """Stored fix dictionaries (``Store.fixes``) → smoother observations."""
    out = []
    for f in fixes:
        heading = f.get("heading_deg")
        out.append(Observation(str(f["frame_id"]), float(f["t"]), str(f["status"]), f.get("lat"),
                               f.get("lon"), _cov(f.get("covariance_m")),
                               None if heading is None else float(heading),
                               _step(f.get("odometry")), _prior(f)))
    return out


def flight_track(fixes: Sequence[dict[str, Any]], accel_sigma: float = 1.5) -> Track:
    """A flight's track from its stored fix dictionaries (what ``GET /trajectory`` serves)."""
    return assemble(observations(fixes), accel_sigma)


def predict_prior(observations: Sequence[Observation], t: float, accel_sigma: float = 1.5,
                  ) -> tuple[float, float, float] | None:
    """(lat, lon, 1-σ m) at time ``t`` from the smoothed past, carried forward by the motion
    model; None when nothing before ``t`` has a position."""
    past = [o for o in order(observations) if o.t <= t]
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


def to_geojson(track: Track, fixes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """FeatureCollection: the smoothed track as a LineString plus one Point per raw fix."""
    features: list[dict[str, Any]] = []
    if track.points:
        features.append({
            "type": "Feature", "id": "smoothed",
            "geometry": {"type": "LineString",
                         "coordinates": [[p.lon, p.lat] for p in track.points]},
            "properties": {"kind": "smoothed", "times": [iso(p.t) for p in track.points]}})
    for fx in fixes:
        if fx.get("lat") is None:
            continue
        props = {k: fx[k] for k in ("frame_id", "time", "status", "sigma_m", "inliers")
                 if k in fx}
        features.append({"type": "Feature", "id": fx.get("frame_id"),
                         "geometry": {"type": "Point", "coordinates": [fx["lon"], fx["lat"]]},
                         "properties": {"kind": "fix", **props}})
    return {"type": "FeatureCollection", "features": features}


def to_gpx(track: Track, name: str) -> str:
    """GPX 1.1 with the smoothed track (trk) and the raw fixes (wpt)."""
    lines = ['<?xml version="1.0" encoding="UTF-8"?>',
             '<gpx version="1.1" creator="irfix" xmlns="http://www.topografix.com/GPX/1/1">']
    for o in track.observations:
        if o.usable:
            lines.append(f'  <wpt lat="{o.lat:.8f}" lon="{o.lon:.8f}"><time>{iso(o.t)}</time>'
                         f'<name>{escape(o.frame_id)}</name><type>{o.status}</type></wpt>')
    lines.append(f"  <trk><name>{escape(name)}</name><trkseg>")
    for p in track.points:
        lines.append(f'    <trkpt lat="{p.lat:.8f}" lon="{p.lon:.8f}"><time>{iso(p.t)}</time>'
                     f"<hdop>{p.sigma_m:.2f}</hdop></trkpt>")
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
