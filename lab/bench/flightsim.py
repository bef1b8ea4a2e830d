"""Simulated UAV flights over a georeferenced reference: paths, a camera, telemetry, a gap.

A path is the ground track of the frame centre in a local metric frame (the UTM zone of the
reference's centre, metres east/north of it): straight legs and coordinated turns at a constant
rate (a turn of θ at ω °/s takes θ/ω s; radius v/ω). Frames are sampled every ``interval_s``.

The camera looks down from ``altitude_m`` with a small random tilt (≤ ``max_tilt_deg``, the
gimbal's residual) and its top edge towards the course; it is placed so that its principal ray
hits the path point, so the truth of a frame is its centre's ground position. A frame is the
reference imagery seen through that camera (a homography: frame px → ground → reference px),
with gain/offset, a slight blur and sensor noise.

Telemetry is a drifting INS: the prior position is the truth plus a bias of 30–50 m whose
direction turns slowly; about 20 % of frames carry no telemetry at all.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyproj
import rasterio
from affine import Affine
from numpy.typing import NDArray

from tiles.geodesy import lonlat_to_map, map_to_lonlat, parse_crs, transformer, utm_epsg

Matrix = NDArray[np.float64]
Footprint = tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class Leg:
    """``duration_s`` of flight at a constant turn rate (0: straight; > 0: turning right)."""

    duration_s: float
    turn_rate_dps: float = 0.0


@dataclass(frozen=True)
class Camera:
    """Frame size in px, horizontal field of view and the nominal height above ground."""

    size_px: tuple[int, int] = (640, 512)
    hfov_deg: float = 50.0
    altitude_m: float = 120.0
    altitude_noise: float = 0.03  # 1-σ relative height change, frame to frame
    max_tilt_deg: float = 5.0


@dataclass(frozen=True)
class FlightPlan:
    """A flight over ``reference``: start (metres east/north of the reference's centre), course,
    speed, legs, frame interval; ``gap`` = (first frame, count) inside a nodata hole;
    ``imagery``: what the frames are rendered from when not the reference itself (another
    modality on the reference's grid, e.g. a thermal map)."""

    name: str
    reference: str
    speed_mps: float
    interval_s: float
    start_en_m: tuple[float, float]
    course_deg: float
    legs: tuple[Leg, ...]
    camera: Camera
    gap: tuple[int, int] | None = None
    no_telemetry_share: float = 0.2
    seed: int = 0
    imagery: str | None = None

    @property
    def duration_s(self) -> float:
        return sum(leg.duration_s for leg in self.legs)


@dataclass(frozen=True)
class PathPoint:
    t_s: float
    east_m: float
    north_m: float
    course_deg: float


@dataclass(frozen=True)
class RefImage:
    """A reference raster in memory: (H, W, 3) uint8 pixels, its CRS and affine transform,
    and the local metric frame the paths are laid out in."""

    name: str
    path: Path
    pixels: NDArray[np.uint8]
    crs: str
    transform: Affine
    local_crs: str
    centre_en_m: tuple[float, float]  # the raster's centre in the local frame

    @property
    def size_px(self) -> tuple[int, int]:
        return int(self.pixels.shape[1]), int(self.pixels.shape[0])


@dataclass(frozen=True)
class SimFrame:
    """One rendered frame, its truth and its telemetry (None: the frame has none)."""

    index: int
    t_s: float
    image: NDArray[np.uint8]  # (H, W, 3) RGB
    lat: float
    lon: float
    east_m: float  # local frame, absolute
    north_m: float
    heading_deg: float
    altitude_m: float
    footprint_px: Footprint  # frame corners in reference px
    telemetry: dict[str, float] | None


# ---------------------------------------------------------------------------------------------
# paths


def leg_end(point: PathPoint, leg: Leg, speed_mps: float, dt_s: float) -> PathPoint:
    """Where ``dt_s`` of ``leg`` takes the aircraft from ``point`` (exact arcs for turns)."""
    c0 = math.radians(point.course_deg)
    w = math.radians(leg.turn_rate_dps)
    if abs(w) < 1e-9:
        de, dn = speed_mps * dt_s * math.sin(c0), speed_mps * dt_s * math.cos(c0)
        c1 = c0
    else:
        c1 = c0 + w * dt_s
        r = speed_mps / w
        de, dn = r * (math.cos(c0) - math.cos(c1)), r * (math.sin(c1) - math.sin(c0))
    return PathPoint(point.t_s + dt_s, point.east_m + de, point.north_m + dn,
                     math.degrees(c1) % 360.0)


def sample_path(plan: FlightPlan) -> list[PathPoint]:
    """The frame-centre track at t = 0, interval, 2·interval, … ≤ the plan's duration
    (relative to the reference's centre)."""
    n = math.floor(plan.duration_s / plan.interval_s + 1e-9) + 1
    starts = [PathPoint(0.0, *plan.start_en_m, plan.course_deg)]
    for leg in plan.legs:
        starts.append(leg_end(starts[-1], leg, plan.speed_mps, leg.duration_s))
    out = []
    for k in range(n):
        t = k * plan.interval_s
        i = 0
        while i < len(plan.legs) - 1 and t > starts[i + 1].t_s + 1e-9:
            i += 1
        out.append(leg_end(starts[i], plan.legs[i], plan.speed_mps, t - starts[i].t_s))
    return out


# ---------------------------------------------------------------------------------------------
# the camera


def intrinsics(size_px: tuple[int, int], hfov_deg: float) -> Matrix:
    w, h = size_px
    f = 0.5 * w / math.tan(math.radians(hfov_deg) / 2)
    return np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])


def camera_rotation(heading_deg: float, tilt_x_deg: float, tilt_y_deg: float) -> Matrix:
    """Camera → local east/north/up: nadir, image top towards ``heading_deg``, then tilted
    about the camera's x (pitch) and y (roll) axes."""
    c, s = math.cos(math.radians(heading_deg)), math.sin(math.radians(heading_deg))
    right, down_img, optical = (c, -s, 0.0), (-s, -c, 0.0), (0.0, 0.0, -1.0)
    nadir = np.array([right, down_img, optical]).T
    tilt, _ = cv2.Rodrigues(np.array([math.radians(tilt_x_deg), math.radians(tilt_y_deg), 0.0]))
    return np.asarray(nadir @ tilt, np.float64)


def frame_to_ground(centre_en_m: tuple[float, float], altitude_m: float, heading_deg: float,
                    tilt_deg: tuple[float, float], size_px: tuple[int, int],
                    hfov_deg: float) -> Matrix:
    """(3, 3) homography frame px → ground (east, north) m of a camera whose principal ray hits
    ``centre_en_m`` from ``altitude_m``."""
    r = camera_rotation(heading_deg, *tilt_deg)
    axis = r[:, 2]
    cam_e = centre_en_m[0] - altitude_m * axis[0] / -axis[2]
    cam_n = centre_en_m[1] - altitude_m * axis[1] / -axis[2]
    m = np.array([[altitude_m, 0, -cam_e], [0, altitude_m, -cam_n], [0, 0, -1.0]])
    h = m @ r @ np.linalg.inv(intrinsics(size_px, hfov_deg))
    return np.asarray(h / h[2, 2], np.float64)


def apply(h: Matrix, pts: NDArray[np.float64]) -> NDArray[np.float64]:
    """Points (N, 2) through a homography."""
    q = np.c_[pts, np.ones(len(pts))] @ h.T
    return np.asarray(q[:, :2] / q[:, 2:], np.float64)


def ground_to_px(ref: RefImage, east_m: NDArray[np.float64], north_m: NDArray[np.float64],
                 ) -> NDArray[np.float64]:
    """Local east/north (absolute) → reference px (x = column, y = row), (N, 2)."""
    x, y = transformer(ref.local_crs, ref.crs).transform(east_m, north_m)
    col, row = (~ref.transform) @ (np.asarray(x), np.asarray(y))
    return np.c_[col, row].astype(np.float64)


def frame_to_reference(ref: RefImage, to_ground: Matrix, size_px: tuple[int, int]) -> Matrix:
    """Frame px → reference px, fitted on a 9 × 9 grid (exact up to the reference CRS's
    curvature over one footprint)."""
    w, h = size_px
    gx, gy = np.meshgrid(np.linspace(0, w, 9), np.linspace(0, h, 9))
    src = np.c_[gx.ravel(), gy.ravel()]
    ground = apply(to_ground, src)
    dst = ground_to_px(ref, ground[:, 0], ground[:, 1])
    m, _ = cv2.findHomography(src, dst, 0)
    return np.asarray(m, np.float64)


def pixel_index_warp(to_ref: Matrix) -> Matrix:
    """``to_ref`` (pixel-corner coordinates, as the affine transform has them) between pixel
    indices, as OpenCV samples (a pixel's centre is at its index)."""
    half = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    return np.asarray(np.linalg.inv(half) @ to_ref @ half, np.float64)


def sensor(image: NDArray[np.uint8], rng: np.random.Generator) -> NDArray[np.uint8]:
    """Gain/offset, a slight blur and noise: what the camera adds."""
    gain, offset = float(rng.uniform(0.85, 1.15)), float(rng.uniform(-12, 12))
    blurred = np.asarray(cv2.GaussianBlur(image.astype(np.float32), (0, 0), 0.7), np.float32)
    img = blurred * gain + offset + rng.normal(0.0, 3.0, blurred.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def render(ref: RefImage, to_ref: Matrix, size_px: tuple[int, int],
           rng: np.random.Generator) -> NDArray[np.uint8]:
    """The frame the camera sees (reference imagery through ``to_ref``, then the sensor)."""
    img = cv2.warpPerspective(ref.pixels, pixel_index_warp(to_ref), size_px,
                              flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT)
    return sensor(np.asarray(img, np.uint8), rng)


# ---------------------------------------------------------------------------------------------
# telemetry


@dataclass(frozen=True)
class Drift:
    """A slowly varying INS bias: magnitude 40 ± 10 m, direction turning at ``rate_dps``."""

    phase: float
    angle0_deg: float
    rate_dps: float
    period_s: float = 60.0

    def offset_en_m(self, t_s: float) -> tuple[float, float]:
        r = 40.0 + 10.0 * math.sin(2 * math.pi * t_s / self.period_s + self.phase)
        a = math.radians(self.angle0_deg + self.rate_dps * t_s)
        return r * math.sin(a), r * math.cos(a)


def random_drift(rng: np.random.Generator) -> Drift:
    sign = 1.0 if rng.uniform() < 0.5 else -1.0
    return Drift(float(rng.uniform(0, 2 * math.pi)), float(rng.uniform(0, 360)),
                 sign * float(rng.uniform(1.0, 3.0)))


def without_telemetry(n: int, share: float, rng: np.random.Generator) -> frozenset[int]:
    """``share`` of the frames, never the first two (the flight has to start somewhere)."""
    k = round(share * n)
    pool = np.arange(2, n)
    return frozenset(int(i) for i in rng.choice(pool, size=min(k, len(pool)), replace=False))


def telemetry(ref: RefImage, point: tuple[float, float], t_s: float, drift: Drift,
              altitude_m: float, heading_deg: float, hfov_deg: float,
              rng: np.random.Generator) -> dict[str, float]:
    """The telemetry of one frame: biased position (σ 50 m), altitude (±2 %), heading (±2°)."""
    de, dn = drift.offset_en_m(t_s)
    lon, lat = map_to_lonlat(parse_crs(ref.local_crs), point[0] + de, point[1] + dn)
    return {"lat": float(lat), "lon": float(lon), "prior_sigma_m": 50.0,
            "altitude_m": round(altitude_m * float(1 + rng.normal(0, 0.02)), 2),
            "heading_deg": round((heading_deg + float(rng.normal(0, 2.0))) % 360, 2),
            "hfov_deg": hfov_deg}


# ---------------------------------------------------------------------------------------------
# a flight


def fly(ref: RefImage, plan: FlightPlan) -> list[SimFrame]:
    """Render every frame of ``plan`` over ``ref`` with its truth and telemetry."""
    rng = np.random.default_rng(plan.seed)
    path = sample_path(plan)
    drift = random_drift(rng)
    silent = without_telemetry(len(path), plan.no_telemetry_share, rng)
    cam = plan.camera
    local = parse_crs(ref.local_crs)
    frames = []
    for k, p in enumerate(path):
        e, n = p.east_m + ref.centre_en_m[0], p.north_m + ref.centre_en_m[1]
        alt = cam.altitude_m * float(1 + rng.normal(0, cam.altitude_noise))
        tilt = rng.uniform(-1, 1, 2) * cam.max_tilt_deg / math.sqrt(2)
        to_ground = frame_to_ground((e, n), alt, p.course_deg, (float(tilt[0]), float(tilt[1])),
                                    cam.size_px, cam.hfov_deg)
        to_ref = frame_to_reference(ref, to_ground, cam.size_px)
        w, h = cam.size_px
        corners = apply(to_ref, np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64))
        lon, lat = map_to_lonlat(local, e, n)
        tel = None if k in silent else telemetry(ref, (e, n), p.t_s, drift, alt, p.course_deg,
                                                 cam.hfov_deg, rng)
        frames.append(SimFrame(k, p.t_s, render(ref, to_ref, cam.size_px, rng), float(lat),
                               float(lon), e, n, p.course_deg, alt,
                               tuple((float(x), float(y)) for x, y in corners), tel))
    return frames


def inside(footprint: Footprint, box: tuple[float, float, float, float]) -> bool:
    """Whether every corner lies within (x0, y0, x1, y1)."""
    x0, y0, x1, y1 = box
    return all(x0 <= x <= x1 and y0 <= y <= y1 for x, y in footprint)


def fits(ref: RefImage, frames: Sequence[SimFrame], margin_px: float = 2.0) -> bool:
    """Whether every frame's footprint lies on the reference."""
    w, h = ref.size_px
    return all(inside(f.footprint_px, (margin_px, margin_px, w - margin_px, h - margin_px))
               for f in frames)


def hole_px(frames: Sequence[SimFrame], margin_px: float = 4.0,
            ) -> tuple[int, int, int, int]:
    """The box (x0, y0, x1, y1) covering these frames' footprints: the reference's gap."""
    xy = np.array([c for f in frames for c in f.footprint_px])
    x0, y0 = np.floor(xy.min(axis=0) - margin_px)
    x1, y1 = np.ceil(xy.max(axis=0) + margin_px)
    return int(x0), int(y0), int(x1), int(y1)


def in_hole(frames: Sequence[SimFrame], box: tuple[int, int, int, int]) -> list[int]:
    """Indices of the frames whose whole footprint falls inside the hole."""
    x0, y0, x1, y1 = box
    return [f.index for f in frames if inside(f.footprint_px, (x0, y0, x1, y1))]


# ---------------------------------------------------------------------------------------------
# references


def load_reference(name: str, path: Path) -> RefImage:
    """Read a GeoTIFF's first three bands and choose the local frame (UTM at its centre)."""
    with rasterio.open(path) as ds:
        bands = [1, 2, 3] if ds.count >= 3 else [1, 1, 1]
        pixels = np.moveaxis(ds.read(bands), 0, -1)
        crs, transform = ds.crs.to_string(), ds.transform
        cx, cy = transform @ (ds.width / 2, ds.height / 2)
    if pixels.dtype != np.uint8:
        raise ValueError(f"{path}: flights need an 8-bit reference, got {pixels.dtype}")
    lon, lat = map_to_lonlat(parse_crs(crs), float(cx), float(cy))
    local = f"EPSG:{utm_epsg(float(lon), float(lat))}"
    e, n = lonlat_to_map(pyproj.CRS.from_user_input(local), float(lon), float(lat))
    return RefImage(name, path, np.ascontiguousarray(pixels), crs, transform, local,
                    (float(e), float(n)))


def write_png_reference(png_rgb: NDArray[np.uint8], path: Path, crs: str, west: float,
                        north: float, gsd_m: float) -> Path:
    """An image without a georeference written as a GeoTIFF with one (once)."""
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        with rasterio.open(path, "w", driver="GTiff", width=png_rgb.shape[1],
                           height=png_rgb.shape[0], count=3, dtype="uint8", crs=crs,
                           transform=Affine(gsd_m, 0, west, 0, -gsd_m, north), tiled=True,
                           blockxsize=256, blockysize=256) as dst:
            dst.write(np.moveaxis(png_rgb, -1, 0))
    return path


def write_with_hole(src: Path, dst: Path, box: tuple[int, int, int, int]) -> Path:
    """A copy of the GeoTIFF ``src`` with nodata (0) in ``box``; valid zeros become 1."""
    with rasterio.open(src) as ds:
        data = ds.read()
        profile: dict[str, Any] = dict(ds.profile)
    nodata = profile.get("nodata")
    fill = 0 if nodata is None else nodata
    if nodata is None:
        data[data == 0] = 1
    x0, y0, x1, y1 = box
    data[:, max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = fill
    profile.update(driver="GTiff", nodata=fill, tiled=True, blockxsize=256, blockysize=256)
    profile.pop("compress", None)
    dst.parent.mkdir(parents=True, exist_ok=True)
    with rasterio.open(dst, "w", **profile) as out:
        out.write(data)
    return dst
