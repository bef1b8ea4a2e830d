"""Trajectory assembly: fixes ordered by timestamp → a constant-velocity Kalman filter with
motion-model gating → a Rauch–Tung–Striebel smoother; position, velocity and covariance per
frame, in a local metric frame (the UTM zone of the first fix), reported in WGS 84.

Pure functions over frozen dataclasses; ``render`` turns a ``Track`` into JSON, GeoJSON, GPX
or CSV.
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

from tiles.geodesy import lonlat_to_map, map_to_lonlat, utm_epsg

GATE_CHI2 = 13.82  # χ²(2 dof) at 0.999: an innovation beyond this is an outlier
LOW_CONFIDENCE_INFLATION = 4.0
MIN_POSITION_SIGMA_M = 0.5
INITIAL_SPEED_SIGMA_MPS = 20.0
Format = Literal["json", "geojson", "gpx", "csv"]
FORMATS: tuple[Format, ...] = ("json", "geojson", "gpx", "csv")


@dataclass(frozen=True)
class Observation:
    """One frame's fix as the filter sees it (``lat``/``lon`` None when there is no fix)."""

    frame_id: str
    t: float  # seconds since the epoch (UTC)
    status: str
    lat: float | None = None
    lon: float | None = None
    covariance_m: tuple[tuple[float, float], tuple[float, float]] | None = None
    heading_deg: float | None = None  # of the frame's top edge, from the fix's homography

    @property
    def usable(self) -> bool:
        return self.status in ("ok", "low_confidence") and self.lat is not None


@dataclass(frozen=True)
class TrackPoint:
    """Smoothed state at one frame's time: position, velocity (east/north m/s), covariances."""

    frame_id: str
    t: float
    lat: float
    lon: float
    velocity_mps: tuple[float, float]
    position_cov_m2: tuple[tuple[float, float], tuple[float, float]]
    velocity_cov: tuple[tuple[float, float], tuple[float, float]]
    measured: bool  # this frame's fix updated the filter
    gated: bool  # this frame had a fix that the motion model rejected as an outlier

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
    """Raw observations (time order) and the smoothed track (one point per observation from the
    first usable fix on)."""

    observations: tuple[Observation, ...]
    points: tuple[TrackPoint, ...]
    crs: str | None


# ---------------------------------------------------------------------------------------------
# the filter


def transition(dt: float, accel_sigma: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(F, Q) of the constant-velocity model over ``dt`` s with white acceleration."""
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    q = accel_sigma ** 2
    block = np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]]) * q
    qm = np.zeros((4, 4))
    qm[np.ix_([0, 2], [0, 2])] = block
    qm[np.ix_([1, 3], [1, 3])] = block
    return f, qm


def measurement_cov(obs: Observation) -> NDArray[np.float64]:
    """R of a fix: its covariance (floored), inflated for low-confidence fixes."""
    r = (np.array(obs.covariance_m, np.float64) if obs.covariance_m is not None
         else np.eye(2) * 25.0)
    r = 0.5 * (r + r.T) + np.eye(2) * MIN_POSITION_SIGMA_M ** 2
    return r * (LOW_CONFIDENCE_INFLATION if obs.status == "low_confidence" else 1.0)


@dataclass(frozen=True)
class FilterStep:
    """Forward-filter bookkeeping for one observation."""

    t: float
    x_pred: NDArray[np.float64]
    p_pred: NDArray[np.float64]
    x: NDArray[np.float64]
    p: NDArray[np.float64]
    f: NDArray[np.float64]
    measured: bool
    gated: bool
    segment: int


def local_crs(observations: Sequence[Observation]) -> pyproj.CRS | None:
    first = next((o for o in observations if o.usable), None)
    if first is None or first.lat is None or first.lon is None:
        return None
    return pyproj.CRS.from_epsg(utm_epsg(first.lon, first.lat))


def forward_filter(observations: Sequence[Observation], crs: pyproj.CRS, accel_sigma: float,
                   gate_chi2: float = GATE_CHI2, reinit_after: int = 3) -> list[FilterStep]:
    """Kalman filter over time-ordered observations, from the first usable fix on.

    A fix whose innovation's Mahalanobis distance² exceeds ``gate_chi2`` is gated (not used);
    after ``reinit_after`` consecutive gated fixes the filter restarts on the latest one (a new
    segment: the motion model, not the first fix, was wrong).
    """
    steps: list[FilterStep] = []
    x: NDArray[np.float64] | None = None
    p = np.eye(4)
    t_prev = 0.0
    gated_run = 0
    segment = 0
    hm = np.zeros((2, 4))
    hm[0, 0] = hm[1, 1] = 1.0
    for obs in observations:
        z = None
        if obs.usable and obs.lat is not None and obs.lon is not None:
            e, n = lonlat_to_map(crs, obs.lon, obs.lat)
            z = np.array([e, n], np.float64)
        if x is None:
            if z is None:
                continue
            r = measurement_cov(obs)
            x = np.array([z[0], z[1], 0.0, 0.0])
            p = np.zeros((4, 4))
            p[:2, :2] = r
            p[2, 2] = p[3, 3] = INITIAL_SPEED_SIGMA_MPS ** 2
            steps.append(FilterStep(obs.t, x.copy(), p.copy(), x.copy(), p.copy(), np.eye(4),
                                    True, False, segment))
            t_prev = obs.t
            continue
        dt = max(obs.t - t_prev, 0.0)
        f, q = transition(dt, accel_sigma)
        x_pred = f @ x
        p_pred = f @ p @ f.T + q
        x_new, p_new, measured, gated = x_pred, p_pred, False, False
        if z is not None:
            r = measurement_cov(obs)
            innov = z - hm @ x_pred
            s = hm @ p_pred @ hm.T + r
            d2 = float(innov @ np.linalg.solve(s, innov))
            if d2 <= gate_chi2:
                k = p_pred @ hm.T @ np.linalg.inv(s)
                x_new = x_pred + k @ innov
                ikh = np.eye(4) - k @ hm
                p_new = ikh @ p_pred @ ikh.T + k @ r @ k.T  # Joseph form
                measured, gated_run = True, 0
            else:
                gated, gated_run = True, gated_run + 1
                if gated_run >= reinit_after:
                    segment += 1
                    gated_run = 0
                    x_new = np.array([z[0], z[1], 0.0, 0.0])
                    p_new = np.zeros((4, 4))
                    p_new[:2, :2] = r
                    p_new[2, 2] = p_new[3, 3] = INITIAL_SPEED_SIGMA_MPS ** 2
                    x_pred, p_pred, f = x_new.copy(), p_new.copy(), np.eye(4)
                    measured, gated = True, False
        steps.append(FilterStep(obs.t, x_pred, p_pred, x_new, p_new, f, measured, gated,
                                segment))
        x, p, t_prev = x_new, p_new, obs.t
    return steps


def rts_smooth(steps: Sequence[FilterStep]) -> list[tuple[NDArray[np.float64],
                                                          NDArray[np.float64]]]:
    """Rauch–Tung–Striebel smoother over each segment of a forward pass: (x, P) per step."""
    out: list[tuple[NDArray[np.float64], NDArray[np.float64]]] = [(s.x, s.p) for s in steps]
    for k in range(len(steps) - 2, -1, -1):
        nxt = steps[k + 1]
        if nxt.segment != steps[k].segment:
            continue
        c = steps[k].p @ nxt.f.T @ np.linalg.pinv(nxt.p_pred)
        xs_next, ps_next = out[k + 1]
        x = steps[k].x + c @ (xs_next - nxt.x_pred)
        p = steps[k].p + c @ (ps_next - nxt.p_pred) @ c.T
        out[k] = (x, 0.5 * (p + p.T))
    return out


def _pair(m: NDArray[np.float64]) -> tuple[tuple[float, float], tuple[float, float]]:
    return ((float(m[0, 0]), float(m[0, 1])), (float(m[1, 0]), float(m[1, 1])))


def order(observations: Sequence[Observation]) -> list[Observation]:
    """Time order (ties by frame id), whatever the arrival order."""
    return sorted(observations, key=lambda o: (o.t, o.frame_id))


def assemble(observations: Sequence[Observation], accel_sigma: float = 1.5,
             gate_chi2: float = GATE_CHI2) -> Track:
    """Raw fixes in time order and the smoothed track."""
    obs = order(observations)
    crs = local_crs(obs)
    if crs is None:
        return Track(tuple(obs), (), None)
    steps = forward_filter(obs, crs, accel_sigma, gate_chi2)
    smoothed = rts_smooth(steps)
    first = next(i for i, o in enumerate(obs) if o.usable)
    points = []
    for o, s, (x, p) in zip(obs[first:], steps, smoothed, strict=True):
        lon, lat = map_to_lonlat(crs, float(x[0]), float(x[1]))
        points.append(TrackPoint(o.frame_id, o.t, float(lat), float(lon),
                                 (float(x[2]), float(x[3])), _pair(p[:2, :2]),
                                 _pair(p[2:, 2:]), s.measured, s.gated))
    return Track(tuple(obs), tuple(points), f"EPSG:{crs.to_epsg()}")


def observations(fixes: Sequence[dict[str, Any]]) -> list[Observation]:
    """Stored fix dictionaries (``Store.fixes``) → filter observations."""
    out = []
    for f in fixes:
        cov = f.get("covariance_m")
        heading = f.get("heading_deg")
        out.append(Observation(str(f["frame_id"]), float(f["t"]), str(f["status"]), f.get("lat"),
                               f.get("lon"), None if cov is None else
                               ((cov[0][0], cov[0][1]), (cov[1][0], cov[1][1])),
                               None if heading is None else float(heading)))
    return out


def flight_track(fixes: Sequence[dict[str, Any]], accel_sigma: float = 1.5) -> Track:
    """A flight's track from its stored fix dictionaries (what ``GET /trajectory`` serves)."""
    return assemble(observations(fixes), accel_sigma)


def predict_prior(observations: Sequence[Observation], t: float, accel_sigma: float = 1.5,
                  ) -> tuple[float, float, float] | None:
    """(lat, lon, 1-σ m) at time ``t`` from the filtered past (the last good fix carried forward
    by the motion model); None when there is no usable fix before ``t``."""
    past = [o for o in order(observations) if o.t <= t]
    crs = local_crs(past)
    if crs is None:
        return None
    steps = forward_filter(past, crs, accel_sigma)
    if not steps:
        return None
    last = steps[-1]
    f, q = transition(max(t - last.t, 0.0), accel_sigma)
    x = f @ last.x
    p = f @ last.p @ f.T + q
    lon, lat = map_to_lonlat(crs, float(x[0]), float(x[1]))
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
            "gated": p.gated}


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
               "lon", "sigma_m", "ve_mps", "vn_mps", "speed_mps", "measured", "gated")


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
            "" if p is None else int(p.measured), "" if p is None else int(p.gated)])
    return buf.getvalue()
