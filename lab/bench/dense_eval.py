"""Thermal localization through the engine: sparse SIFT, sparse LLFE and the dense stage.

    irfix-lab bench dense [--scene stgl|landsat8] [--data ../shared/data] [--offsets …] [--out DIR]

Scenes (``SCENES``):
- ``stgl``: flights cut from the real STGL FLIR Boson night-thermal map (``GT.json``: thermal ==
  satellite[512:1024, 512:1024], ±8 px), localized in the Bing satellite image, written as a
  GeoTIFF (UTM 40N, 1 m/px) and indexed like any reference. Tilts up to 20°.
- ``stgl-640``: the same map with 640×512 frames at 0.6 m (384 × 307 m, two paths, north and
  east, tilts up to 10°): the frame size of a radiometric UAV camera, for the latency.
- ``landsat8``: frames cut from Landsat-8 TIRS B10 (thermal infrared, 100 m resampled to 30 m),
  localized in the B4/B3/B2 composite of the same scene (one pixel grid, EPSG:32616, 30 m).
  Nadir; 128–160 px frames (3.8–4.8 km).
- ``srif``: the SRIF optical–infrared test pairs (61–100): the central 128² of each infrared
  image is a frame, its optical image (256², a synthetic 1 m/px georeference) the reference;
  ``gt_N.txt`` gives the truth. One frame per pair, so no batch-flight rows.

Each path is 8 frames along a line with its own heading; every frame gets its own heading error
(uniform ±10°), scale error (the altitude off by up to ±10 %), tilt (about a random axis) and
sensor noise. The prior is off by the given offset in a random direction with
``prior_sigma_m`` = the offset.

Negatives: the same frames and priors against a reference where the frame is nowhere: the
reference image transposed (the same ground statistics, mirrored, so no rotation of the frame
matches it; the searched windows are "elsewhere"). A wrong ``ok`` is ``status: ok`` farther
than the scene's ``wrong_ok_m`` from the truth; any ``ok`` or placement on a negative is wrong.

Per method and prior offset: share of frames within the scene's two distances of the truth
(any placed status), median error, wrong-``ok`` rate on positives and negatives, NEES of the
placed fixes (mean of eᵀΣ⁻¹e; 2 when σ is honest), p50 latency.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from affine import Affine
from numpy.typing import NDArray

from service.compose import open_references
from service.engine import EngineConfig, Fix, Prior, Reference, fix_to_dict, localize
from service.imageio import decode_image
from service.jobs import JobRunner
from service.settings import Settings
from service.store import NewFrame, Store
from service.trajectory import flight_track
from tiles.extract import FeatureExtractor, load_extractor
from tiles.geodesy import haversine_m, map_to_lonlat, parse_crs
from tiles.index import IndexSettings, build_index

log = logging.getLogger(__name__)

ACCEL_SIGMA_MPS2 = float(Settings.model_fields["accel_sigma_mps2"].default)  # service default

HFOV_DEG = 50.0
FRAMES_PER_PATH = 8
ATTITUDE_ERROR_DEG = 2.0  # the pitch and roll the prior gives are off by up to this
Path_ = tuple[str, float, tuple[int, int], tuple[float, float], tuple[float, float]]
"""(name, heading of the frames' top edge, frame w×h, first centre and step in thermal px)."""


@dataclass(frozen=True)
class Scene:
    """A thermal image and the RGB reference it lies in, with the reference's georeference.

    Attributes:
        offset_px: thermal px + this = reference px (both on one pixel grid otherwise).
        near_m: the two distances a placement is counted within.
        wrong_ok_m: an ``ok`` farther than this from the truth is wrong.
        gt_shift_px: where the data's README puts the best alignment relative to its ground
            truth (east, south px), or None.
        offsets_m: the default prior offsets.
        max_search_radius_m: the engine's cap on the searched radius (``EngineConfig``,
            ``IRFIX_MAX_SEARCH_RADIUS_M``): kilometre-wide satellite frames need more than
            the default.
        frame_gsd_ratio: thermal pixels per frame pixel (a camera finer than the map).
    """

    name: str
    crs: str
    west: float
    north: float
    gsd_m: float
    offset_px: float
    paths: tuple[Path_, ...]
    max_tilt_deg: float
    near_m: tuple[float, float]
    wrong_ok_m: float
    gt_shift_px: tuple[float, float] | None
    offsets_m: tuple[float, ...]
    max_search_radius_m: float = EngineConfig().max_search_radius_m
    frame_gsd_ratio: float = 1.0  # thermal px per frame px (before each frame's ±10 %)


STGL = Scene(  # thermal == satellite[512:1024, 512:1024] (GT.json, ±8 px); synthetic UTM 40N
    "stgl", "EPSG:32640", 300_000.0, 2_700_000.0, 1.0, 512.0, (
        ("north", 0.0, (384, 288), (215.0, 170.0), (12.0, 24.0)),
        ("east", 90.0, (320, 256), (160.0, 190.0), (28.0, 20.0)),
        ("south-west", 225.0, (256, 256), (205.0, 305.0), (14.0, -14.0)),
        ("north-west", 320.0, (256, 256), (305.0, 305.0), (-14.0, -13.0)),
    ), 20.0, (10.0, 20.0), 20.0, (6.0, 1.0), (25.0, 50.0, 100.0))
# 640×512 frames at 0.6 m (384 × 307 m), north and east so that they stay inside the 512 m map
STGL_640 = dataclasses.replace(
    STGL, name="stgl-640", paths=(
        ("north", 0.0, (640, 512), (230.0, 220.0), (8.0, 10.0)),
        ("east", 90.0, (640, 512), (200.0, 230.0), (10.0, 6.0)),
    ), max_tilt_deg=10.0, offsets_m=(50.0,), frame_gsd_ratio=0.6)
# B10 and B4/B3/B2 on one grid (identity, the data's README), the GeoTIFFs' own georeference.
# Whole-scene phase correlation of the gradient magnitudes (σ 2 px) puts B10's structure at
# (-4.81, +10.94) px from B4's (response 0.62; B11 at (-2.7, +6.1), B2 at (0.3, -1.4), 0.90):
# the thermal band is misregistered by ~350 m in this clip, reported as the GT shift.
LANDSAT8_SHIFT_PX = (-4.81, 10.94)
LANDSAT8 = Scene(
    "landsat8", "EPSG:32616", 452_475.0, 3_408_645.0, 30.0, 0.0, (
        ("north", 0.0, (160, 128), (140.0, 150.0), (0.0, 6.0)),
        ("east", 90.0, (160, 128), (150.0, 470.0), (6.0, 0.0)),
        ("south-west", 225.0, (128, 128), (500.0, 150.0), (-4.0, 4.0)),
        ("north-west", 320.0, (128, 128), (480.0, 480.0), (-4.0, -4.0)),
    ), 0.0, (30.0, 60.0), 60.0, LANDSAT8_SHIFT_PX, (300.0, 600.0, 1200.0), 12_000.0)
SRIF = Scene(  # each test pair its own reference, one synthetic georeference for all (1 m/px)
    "srif", "EPSG:32640", 300_000.0, 2_700_000.0, 1.0, 0.0, (), 0.0, (3.0, 6.0), 6.0, None,
    (5.0, 10.0, 20.0))
SCENES = {s.name: s for s in (STGL, STGL_640, LANDSAT8, SRIF)}


@dataclass(frozen=True)
class Frame:
    path: str
    index: int
    image: NDArray[np.uint8]
    centre_px: tuple[float, float]  # truth: the frame centre in satellite px
    heading_deg: float  # truth
    gsd_m: float  # truth
    pitch_deg: float = 0.0  # truth: the camera's tilt (service convention, models.rotation)
    roll_deg: float = 0.0


@dataclass(frozen=True)
class Row:
    method: str
    offset_m: float
    negative: bool
    path: str
    index: int
    status: str
    error_m: float | None
    error_en_m: tuple[float, float] | None  # east, north
    nees: float | None
    latency_ms: float
    reason: str
    dense: dict[str, Any] | None = None  # diagnostics.dense (and .confirmation) of the fix
    track_error_m: float | None = None  # flights: the smoothed track's point (GET /trajectory)
    track_error_en_m: tuple[float, float] | None = None  # its east, north parts
    track_cov_m2: tuple[tuple[float, float], tuple[float, float]] | None = None  # its covariance


def _dense_diagnostics(diagnostics: Any) -> dict[str, Any] | None:
    d = dict(diagnostics or {})
    if "dense" not in d:
        return None
    return {**d["dense"], **({"confirmation": d["confirmation"]} if "confirmation" in d else {})}


def scene_images(scene: Scene, data: Path, control: bool = False,
                 ) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """(the RGB reference, the thermal image), 8-bit. ``control``: the "thermal" image is the
    reference's own grey over the same ground (no change of modality, an exact truth)."""
    satellite, thermal = _scene_images(scene, data)
    if control:
        grey = cv2.cvtColor(satellite, cv2.COLOR_RGB2GRAY)
        o = int(scene.offset_px)
        thermal = np.ascontiguousarray(grey[o:o + thermal.shape[0], o:o + thermal.shape[1]])
    return satellite, thermal


def _scene_images(scene: Scene, data: Path) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    if scene.name == "landsat8":
        return landsat8_images(data)
    base = data / "cross_modal" / "stgl_boson"
    sat = cv2.imread(str(base / "satellite_1536.png"))
    thermal = cv2.imread(str(base / "thermal_512.png"), cv2.IMREAD_GRAYSCALE)
    if sat is None or thermal is None:
        raise FileNotFoundError(f"STGL pair not found under {base}")
    return np.asarray(cv2.cvtColor(sat, cv2.COLOR_BGR2RGB), np.uint8), np.asarray(thermal)


def landsat8_images(data: Path) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """B4/B3/B2 and B10, each stretched between its 1st and 99th percentile."""
    import rasterio

    base = data / "cross_modal" / "landsat8_tir"
    bands = []
    for b in ("B4", "B3", "B2", "B10"):
        path = base / f"l8_{b}.tif"
        if not path.is_file():
            raise FileNotFoundError(f"Landsat-8 band not found: {path}")
        with rasterio.open(path) as ds:
            x = ds.read(1).astype(np.float32)
        lo, hi = np.percentile(x, (1, 99))
        bands.append(np.clip((x - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8))
    return np.dstack(bands[:3]), bands[3]


def frame_warp(centre: tuple[float, float], size: tuple[int, int], heading_deg: float,
               gsd_ratio: float, tilt_deg: float, tilt_axis_deg: float) -> NDArray[np.float64]:
    """(3, 3) frame px → thermal px of a camera over ``centre`` whose top edge faces
    ``heading_deg``, ``gsd_ratio`` thermal px per frame px at the centre, tilted."""
    w, h = size
    f = 0.5 * w / math.tan(math.radians(HFOV_DEG) / 2)
    t, a = math.radians(tilt_deg), math.radians(tilt_axis_deg)
    axis = np.array([math.cos(a), math.sin(a), 0.0])
    rot, _ = cv2.Rodrigues(axis * t)
    k = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    tilt = k @ rot @ np.linalg.inv(k)  # frame px of the nadir camera → tilted camera
    c, s = math.cos(math.radians(heading_deg)), math.sin(math.radians(heading_deg))
    turn = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])  # frame up → heading (clockwise)
    to_ground = np.array([[gsd_ratio, 0, 0], [0, gsd_ratio, 0], [0, 0, 1]]) @ \
        np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1]])
    m = np.array([[1, 0, centre[0]], [0, 1, centre[1]], [0, 0, 1]]) @ turn @ to_ground @ \
        np.linalg.inv(tilt)
    centre_back = m @ np.array([w / 2, h / 2, 1.0])
    shift = np.array([[1, 0, centre[0] - centre_back[0] / centre_back[2]],
                      [0, 1, centre[1] - centre_back[1] / centre_back[2]], [0, 0, 1]])
    return shift @ m


def attitude(tilt_deg: float, axis_deg: float) -> tuple[float, float]:
    """(pitch, roll) in the service's convention of ``frame_warp``'s tilt: the direction of
    the nadir in the tilted camera, R·(0, 0, 1) = (−sin r, sin p·cos r, cos p·cos r)."""
    a = math.radians(axis_deg)
    rot, _ = cv2.Rodrigues(np.array([math.cos(a), math.sin(a), 0.0]) * math.radians(tilt_deg))
    d = rot @ np.array([0.0, 0.0, 1.0])
    return math.degrees(math.atan2(d[1], d[2])), -math.degrees(math.asin(float(d[0])))


def cut_flights(scene: Scene, thermal: NDArray[np.uint8], seed: int = 0) -> list[Frame]:
    """The frames of the scene's paths with their truth (see the module docstring)."""
    rng = np.random.default_rng(seed)
    out = []
    for name, heading, size, start, step in scene.paths:
        for i in range(FRAMES_PER_PATH):
            centre = (start[0] + i * step[0], start[1] + i * step[1])
            gsd = scene.frame_gsd_ratio * float(rng.uniform(0.9, 1.1))
            tilt = float(rng.uniform(0, scene.max_tilt_deg))
            axis = float(rng.uniform(0, 360))
            m = frame_warp(centre, size, heading, gsd, tilt, axis)
            img = cv2.warpPerspective(thermal, m, size, flags=cv2.WARP_INVERSE_MAP |
                                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            noisy = img.astype(np.float32) + rng.normal(0, 2.0, img.shape)
            image = np.clip(cv2.GaussianBlur(noisy, (0, 0), 0.7), 0, 255).astype(np.uint8)
            out.append(Frame(name, i, image, (centre[0] + scene.offset_px,
                                              centre[1] + scene.offset_px), heading,
                             gsd * scene.gsd_m, *attitude(tilt, axis)))
    return out


def to_lonlat(scene: Scene, col: float, row: float) -> tuple[float, float]:
    """(lon, lat) of a reference pixel position."""
    lon, lat = map_to_lonlat(parse_crs(scene.crs), scene.west + col * scene.gsd_m,
                             scene.north - row * scene.gsd_m)
    return float(lon), float(lat)


def prior_for(scene: Scene, frame: Frame, offset_m: float, rng: np.random.Generator,
              omit: frozenset[str] = frozenset()) -> Prior:
    """The prior of a frame: heading and altitude with their errors, the camera's pitch and
    roll within ±``ATTITUDE_ERROR_DEG``, position off by ``offset_m`` in a random direction.
    ``omit`` may hold "attitude" and "heading": the prior leaves them out (the same random
    draws are made, so the other fields do not change)."""
    a = rng.uniform(0, 2 * math.pi)
    offset_px = offset_m / scene.gsd_m
    lon, lat = to_lonlat(scene, frame.centre_px[0] + offset_px * math.cos(a),
                         frame.centre_px[1] + offset_px * math.sin(a))
    scale_error = float(rng.uniform(0.9, 1.1))
    width = frame.image.shape[1]
    altitude = frame.gsd_m * scale_error * width / (2 * math.tan(math.radians(HFOV_DEG) / 2))
    heading = (frame.heading_deg + float(rng.uniform(-10, 10))) % 360
    pitch, roll = (frame.pitch_deg + float(rng.uniform(-1, 1)) * ATTITUDE_ERROR_DEG,
                   frame.roll_deg + float(rng.uniform(-1, 1)) * ATTITUDE_ERROR_DEG)
    tilted = "attitude" not in omit
    return Prior(lat=lat, lon=lon, sigma_m=offset_m, altitude_m=altitude, hfov_deg=HFOV_DEG,
                 heading_deg=None if "heading" in omit else heading,
                 pitch_deg=pitch if tilted else None, roll_deg=roll if tilted else None)


def error_and_nees(scene: Scene, fix: Fix, frame: Frame,
                   ) -> tuple[float | None, tuple[float, float] | None, float | None]:
    """Error to the truth (m), its east/north parts, NEES (None where not placed)."""
    if fix.lat is None or fix.lon is None:
        return None, None, None
    lon, lat = to_lonlat(scene, *frame.centre_px)
    err = haversine_m(lat, lon, fix.lat, fix.lon)
    k = math.pi / 180 * 6_371_008.8
    e = np.array([(fix.lon - lon) * k * math.cos(math.radians(lat)), (fix.lat - lat) * k])
    en = (float(e[0]), float(e[1]))
    if fix.covariance_m is None:
        return err, en, None
    return err, en, float(e @ np.linalg.solve(np.array(fix.covariance_m), e))


def index_reference(scene: Scene, tmp: Path, name: str, satellite: NDArray[np.uint8],
                    extractor: FeatureExtractor) -> Path:
    import rasterio

    tif = tmp / f"{scene.name}-{name}.tif"
    g = scene.gsd_m
    if not tif.exists():
        with rasterio.open(tif, "w", driver="GTiff", width=satellite.shape[1],
                           height=satellite.shape[0], count=3, dtype="uint8", crs=scene.crs,
                           transform=Affine(g, 0, scene.west, 0, -g, scene.north), tiled=True,
                           blockxsize=256, blockysize=256) as dst:
            dst.write(np.moveaxis(satellite, -1, 0))
    cache = tmp / f"cache-{scene.name}-{name}-{extractor.name}"
    build_index(tif, cache, extractor, IndexSettings(tile_px=512, overlap_px=64))
    return cache


NO_ATTITUDE, NO_HEADING = frozenset({"attitude"}), frozenset({"heading"})
METHODS: dict[str, tuple[str, str, frozenset[str]]] = {  # → (extractor, dense, omitted)
    "sift": ("sift", "off", frozenset()),
    "llfe-sparse": ("llfe-fast-fr", "off", frozenset()),
    "dense": ("llfe-fast-fr", "only", frozenset()),
    "dense-no-attitude": ("llfe-fast-fr", "only", NO_ATTITUDE),
    "dense-no-heading": ("llfe-fast-fr", "only", NO_HEADING),
}
DEFAULT_METHODS = tuple(m for m in METHODS if m != "dense-no-heading")  # 8× the work


Group = tuple[str, NDArray[np.uint8], list[Frame]]
"""(name, the RGB reference, the frames that lie in it)."""


def scene_groups(scene: Scene, data: Path, seed: int = 0, control: bool = False,
                 ) -> list[Group]:
    """The scene's references, each with its frames: one for a map cut into flights, one per
    pair for SRIF."""
    if scene.name == "srif":
        return srif_groups(data)
    satellite, thermal = scene_images(scene, data, control)
    return [("map", satellite, cut_flights(scene, thermal, seed))]


def run(scene: Scene, data: Path, offsets: Sequence[float], methods: Sequence[str], tmp: Path,
        seed: int = 0, control: bool = False) -> list[Row]:
    groups = scene_groups(scene, data, seed, control)
    rows: list[Row] = []
    extractors: dict[str, FeatureExtractor] = {}
    for method in methods:
        ext_name, dense, omit = METHODS[method]
        if ext_name not in extractors:
            extractors[ext_name] = load_extractor(ext_name, threads=0)
        extractor = extractors[ext_name]
        config = dataclasses.replace(EngineConfig(), dense=dense,  # type: ignore[arg-type]
                                     max_search_radius_m=scene.max_search_radius_m)
        for name, reference, frames in groups:
            caches = reference_caches(scene, tmp, name, reference, extractor)
            with contextlib.ExitStack() as stack:
                true_ref, elsewhere = open_references(stack, caches, extractor)
                for offset in offsets:
                    rng = np.random.default_rng(seed + int(offset))
                    for frame in frames:
                        prior = prior_for(scene, frame, offset, rng, omit)
                        for negative, ref in ((False, true_ref), (True, elsewhere)):
                            rows.append(_one(scene, method, frame, prior, [ref], extractor,
                                             config, offset, negative))
        log.info("%s: done", method)
    return rows


def reference_caches(scene: Scene, tmp: Path, name: str, satellite: NDArray[np.uint8],
                     extractor: FeatureExtractor) -> list[Path]:
    """The indexed reference and its negative: the same image transposed (elsewhere)."""
    return [index_reference(scene, tmp, f"{name}-true", satellite, extractor),
            index_reference(scene, tmp, f"{name}-elsewhere", np.ascontiguousarray(
                satellite.transpose(1, 0, 2)), extractor)]


SRIF_TEST_PAIRS = range(61, 101)  # lab/bench/splits.json: 1-60 may train, 61-100 test
SRIF_FRAME_PX = 128


def srif_groups(data: Path) -> list[Group]:
    """SRIF test pairs: the central 128² of each infrared image is a frame, its optical image
    the reference. ``gt_N.txt`` (2×3 affine, optical px → infrared px, pixel-centre indices)
    gives the frame's centre, heading and scale in the optical image."""
    base = data / "cross_modal" / "srif_optical_infrared"
    out: list[Group] = []
    for n in SRIF_TEST_PAIRS:
        optical = cv2.imread(str(base / f"pair{n}_1.jpg"))
        infrared = cv2.imread(str(base / f"pair{n}_2.jpg"), cv2.IMREAD_GRAYSCALE)
        gt = base / f"gt_{n}.txt"
        if optical is None or infrared is None or not gt.is_file():
            raise FileNotFoundError(f"SRIF pair {n} not found under {base}")
        to_optical = np.linalg.inv(np.vstack([np.loadtxt(gt), [0.0, 0.0, 1.0]]))
        h, w = infrared.shape
        half = SRIF_FRAME_PX // 2
        cx, cy = w // 2, h // 2
        frame = np.ascontiguousarray(infrared[cy - half:cy + half, cx - half:cx + half],
                                     dtype=np.uint8)
        centre = to_optical @ np.array([cx - 0.5, cy - 0.5, 1.0])  # corner → index coords
        up = to_optical[:2, :2] @ np.array([0.0, -1.0])
        heading = math.degrees(math.atan2(up[0], -up[1])) % 360
        ratio = math.sqrt(abs(float(np.linalg.det(to_optical[:2, :2]))))
        out.append((f"pair{n}", np.asarray(cv2.cvtColor(optical, cv2.COLOR_BGR2RGB), np.uint8),
                    [Frame(f"pair{n}", 0, frame, (float(centre[0] + 0.5),
                                                  float(centre[1] + 0.5)), heading,
                           ratio * SRIF.gsd_m)]))
    return out


FLIGHT_METHODS = ("flight: dense",)
FRAME_INTERVAL_S = 1.0


@dataclass
class _FlightEngine:
    """The job runner's localize function for one reference, timing each frame."""

    reference: Reference
    extractor: FeatureExtractor
    config: EngineConfig
    latency_ms: dict[str, float]

    def __call__(self, blob: bytes, name: str, prior: Prior, extra: dict[str, Any],
                 ) -> dict[str, Any]:
        image = decode_image(blob, name)[0]
        t = time.perf_counter()
        fix = localize(image, prior, [self.reference], self.extractor, self.config)
        self.latency_ms[name] = (time.perf_counter() - t) * 1000
        return {**fix_to_dict(fix), **extra}


def run_flights(scene: Scene, data: Path, offsets: Sequence[float], methods: Sequence[str],
                tmp: Path, seed: int = 0, control: bool = False) -> list[Row]:
    """Each path as one batch job through ``service.jobs.JobRunner`` (the service's path:
    frame-to-frame odometry, the track narrowing each frame's search), every frame with its
    own prior as telemetry; negatives against the elsewhere reference. None for a scene
    without paths (SRIF)."""
    if not scene.paths:
        return []
    satellite, thermal = scene_images(scene, data, control)
    frames = cut_flights(scene, thermal, seed)
    extractor = load_extractor("llfe-fast-fr", threads=0)
    caches = reference_caches(scene, tmp, "map", satellite, extractor)
    rows: list[Row] = []
    with contextlib.ExitStack() as stack:
        refs = open_references(stack, caches, extractor)
        for method in methods:
            config = dataclasses.replace(EngineConfig(), dense="only",
                                         max_search_radius_m=scene.max_search_radius_m)
            for offset in offsets:
                rng = np.random.default_rng(seed + int(offset))
                priors = [prior_for(scene, f, offset, rng) for f in frames]
                for negative, ref in ((False, refs[0]), (True, refs[1])):
                    engine = _FlightEngine(ref, extractor, config, {})
                    for path in dict.fromkeys(f.path for f in frames):
                        picked = [(f, p) for f, p in zip(frames, priors, strict=True)
                                  if f.path == path]
                        rows += _flight(scene, method, picked, engine, offset, negative,
                                        tmp)
                log.info("%s, prior %g m: done", method, offset)
    return rows


def _flight(scene: Scene, method: str, picked: Sequence[tuple[Frame, Prior]],
            engine: _FlightEngine, offset: float, negative: bool, tmp: Path) -> list[Row]:
    """One path uploaded as one job: its rows."""
    upload = []
    for f, p in picked:
        ok, png = cv2.imencode(".png", f.image)
        assert ok
        upload.append(NewFrame(f"{f.path}-{f.index:02d}.png", FRAME_INTERVAL_S * f.index, {
            "lat": p.lat, "lon": p.lon, "prior_sigma_m": p.sigma_m, "altitude_m": p.altitude_m,
            "heading_deg": p.heading_deg, "hfov_deg": p.hfov_deg, "pitch_deg": p.pitch_deg,
            "roll_deg": p.roll_deg}, png.tobytes()))
    db = tmp / f"flight-{len(list(tmp.glob('flight-*.sqlite')))}.sqlite"
    with Store(db) as store:
        store.create_job("j", "f", upload, {})
        JobRunner(store, engine, accel_sigma=ACCEL_SIGMA_MPS2,
                  decode=lambda b, n: decode_image(b, n)[0]).run_job("j")
        stored = store.fixes("f")
    fixes = {fx["frame_id"]: fx for fx in stored}
    points = {p.frame_id: p for p in flight_track(stored, ACCEL_SIGMA_MPS2).points}
    out = []
    for f, _ in picked:
        name = f"{f.path}-{f.index:02d}.png"
        fx = fixes[name]
        fix = Fix(fx["status"], fx.get("reason", ""), lat=fx.get("lat"), lon=fx.get("lon"),
                  covariance_m=fx.get("covariance_m"))
        err, en, nees = error_and_nees(scene, fix, f)
        point = points.get(name)
        track_err, track_en, track_cov = None, None, None
        if point is not None:
            track_cov = point.position_cov_m2
            track_err, track_en, _ = error_and_nees(
                scene, Fix("ok", "", lat=point.lat, lon=point.lon), f)
        out.append(Row(method, offset, negative, f.path, f.index, fx["status"], err, en, nees,
                       engine.latency_ms.get(name, float("nan")), fx.get("reason", ""),
                       _dense_diagnostics(fx.get("diagnostics")), track_err, track_en,
                       track_cov))
    return out


def _one(scene: Scene, method: str, frame: Frame, prior: Prior, refs: list[Reference],
         extractor: FeatureExtractor, config: EngineConfig, offset: float,
         negative: bool) -> Row:
    t = time.perf_counter()
    fix = localize(frame.image, prior, refs, extractor, config)
    ms = (time.perf_counter() - t) * 1000
    err, en, nees = error_and_nees(scene, fix, frame)
    return Row(method, offset, negative, frame.path, frame.index, fix.status, err, en, nees, ms,
               fix.reason, _dense_diagnostics(fix.diagnostics))


def summarize(scene: Scene, rows: Sequence[Row]) -> list[dict[str, Any]]:
    near, far = scene.near_m
    shift = scene.gt_shift_px
    out = []
    keys = sorted({(r.method, r.offset_m) for r in rows}, key=lambda k: (k[1], k[0]))
    for method, offset in keys:
        pos = [r for r in rows if (r.method, r.offset_m) == (method, offset) and not r.negative]
        neg = [r for r in rows if (r.method, r.offset_m) == (method, offset) and r.negative]
        errs = [r.error_m for r in pos if r.error_m is not None]
        shifted = _shifted(scene, [r.error_en_m for r in pos])
        track_shifted = _shifted(scene, [r.track_error_en_m for r in pos])
        nees = [r.nees for r in pos if r.nees is not None]
        wrong_pos = sum(r.status == "ok" and (r.error_m or 0) > scene.wrong_ok_m for r in pos)
        wrong_neg = sum(r.status == "ok" for r in neg)
        out.append({
            "method": method, "prior_offset_m": offset, "frames": len(pos),
            "within_near": sum(e <= near for e in errs) / max(len(pos), 1),
            "within_far": sum(e <= far for e in errs) / max(len(pos), 1),
            "within_near_shifted_gt": (sum(e <= near for e in shifted) / max(len(pos), 1)
                                       if shift is not None else None),
            "median_error_m": statistics.median(errs) if errs else None,
            "track_within_near": _share(r.track_error_m <= near for r in pos
                                        if r.track_error_m is not None),
            "track_within_far": _share(r.track_error_m <= far for r in pos
                                       if r.track_error_m is not None),
            "track_within_near_shifted_gt": (_share(e <= near for e in track_shifted)
                                             if shift is not None else None),
            "track_nees": _mean_nees([(r.track_error_en_m, r.track_cov_m2) for r in pos]),
            "track_nees_shifted_gt": _mean_nees(
                [(_shift_en(scene, r.track_error_en_m), r.track_cov_m2) for r in pos]),
            "ok": sum(r.status == "ok" for r in pos),
            "ok_within_near": sum(r.status == "ok" and r.error_m is not None
                                  and r.error_m <= near for r in pos),
            "ok_max_error_m": max((r.error_m for r in pos
                                   if r.status == "ok" and r.error_m is not None), default=None),
            "low_confidence": sum(r.status == "low_confidence" for r in pos),
            "wrong_ok": wrong_pos, "negatives": len(neg), "wrong_ok_negatives": wrong_neg,
            "placed_negatives": sum(r.error_m is not None for r in neg),
            "nees": statistics.mean(nees) if nees else None,
            "p50_ms": statistics.median(r.latency_ms for r in pos) if pos else None,
        })
    return out


def _shift_en(scene: Scene, error_en_m: tuple[float, float] | None,
              ) -> tuple[float, float] | None:
    """An error (east, north, m) against the truth moved by ``scene.gt_shift_px`` (image y
    is south); None without one."""
    shift = scene.gt_shift_px
    if shift is None or error_en_m is None:
        return None
    return error_en_m[0] - shift[0] * scene.gsd_m, error_en_m[1] + shift[1] * scene.gsd_m


def _shifted(scene: Scene, errors_en_m: Sequence[tuple[float, float] | None]) -> list[float]:
    """The error lengths against the shifted truth (``_shift_en``)."""
    return [math.hypot(*e) for e in (_shift_en(scene, x) for x in errors_en_m) if e is not None]


def _mean_nees(pairs: Sequence[tuple[tuple[float, float] | None, Any]]) -> float | None:
    """The mean NEES of (error east/north, its 2×2 covariance) pairs with both."""
    values = [float(np.asarray(e) @ np.linalg.solve(np.asarray(c, np.float64), np.asarray(e)))
              for e, c in pairs if e is not None and c is not None]
    return statistics.mean(values) if values else None


def _share(flags: Any) -> float | None:
    """The share of true values, None when there are none."""
    values = list(flags)
    return sum(values) / len(values) if values else None


def markdown(scene: Scene, summary: Sequence[dict[str, Any]]) -> str:
    def pct(v: float | None) -> str:
        return "—" if v is None else f"{100 * v:.0f} %"

    def num(v: float | None, fmt: str = ".1f") -> str:
        return "—" if v is None else format(v, fmt)

    near, far = scene.near_m
    shift = ("" if scene.gt_shift_px is None else
             f"within {near:g} m of GT + ({scene.gt_shift_px[0]:g}, {scene.gt_shift_px[1]:g}) px")
    lines = [f"| prior off | method | within {near:g} m | within {far:g} m | {shift} "
             f"| median error | track within {near:g} / {far:g} m "
             f"| track {shift or '(no shifted truth)'} | track NEES (shifted) | ok / low_conf "
             f"| ok within {near:g} m, max | wrong ok (pos; neg) | NEES | p50 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(
            f"| {s['prior_offset_m']:g} m | {s['method']} | {pct(s['within_near'])} | "
            f"{pct(s['within_far'])} | {pct(s['within_near_shifted_gt'])} | "
            f"{num(s['median_error_m'])} m | {pct(s['track_within_near'])} / "
            f"{pct(s['track_within_far'])} | {pct(s['track_within_near_shifted_gt'])} | "
            f"{num(s['track_nees'])} ({num(s['track_nees_shifted_gt'])}) | {s['ok']} / "
            f"{s['low_confidence']} of {s['frames']} | {s['ok_within_near']} of {s['ok']}, "
            f"{num(s['ok_max_error_m'])} m | {s['wrong_ok']}; "
            f"{s['wrong_ok_negatives']} of {s['negatives']} | {num(s['nees'])} | "
            f"{num(s['p50_ms'], '.0f')} ms |")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's options (shared with ``irfix-lab bench dense``)."""
    parser.add_argument("--data", type=Path, default=Path("../shared/data"),
                        help="data root holding cross_modal/stgl_boson and landsat8_tir")
    parser.add_argument("--scene", choices=list(SCENES), default="stgl",
                        help="stgl: FLIR Boson night thermal in a Bing satellite image (1 m); "
                             "stgl-640: the same with 640x512 frames at 0.6 m (two paths, "
                             "tilt up to 10 deg); "
                             "landsat8: Landsat-8 TIRS B10 in its B4/B3/B2 composite (30 m); "
                             "srif: SRIF optical-infrared test pairs 61-100")
    parser.add_argument("--offsets", type=float, nargs="+", default=None,
                        help="prior offsets in metres, also the prior's σ (default: stgl 25 "
                             "50 100, landsat8 300 600 1200, srif 5 10 20)")
    parser.add_argument("--methods", nargs="*", default=list(DEFAULT_METHODS),
                        choices=list(METHODS),
                        help="methods to run frame by frame (default: all but "
                             "dense-no-heading, the rotation search without a heading)")
    parser.add_argument("--flight-methods", nargs="*", default=list(FLIGHT_METHODS),
                        choices=list(FLIGHT_METHODS),
                        help="methods to run with each path uploaded as one batch")
    parser.add_argument("--seed", type=int, nargs="+", default=[0],
                        help="seeds of the frame and prior errors: one draw of the paths per "
                             "seed, pooled in one table")
    parser.add_argument("--control", action="store_true",
                        help="cut the frames from the reference's own grey instead of the "
                             "thermal image (same geometry and errors, no change of modality, "
                             "exact truth): what the geometry alone costs; stgl and landsat8")
    parser.add_argument("--out", type=Path, default=Path("runs/bench/dense"),
                        help="write dense-SCENE.md and dense-SCENE.json here")


def run_command(args: argparse.Namespace) -> int:
    """Run with parsed options: the table to stdout, markdown and JSON to ``--out``."""
    scene = SCENES[args.scene]
    offsets = args.offsets or list(scene.offsets_m)
    if args.control:  # the truth is exact: no shifted-truth column
        scene = dataclasses.replace(scene, gt_shift_px=None)
    if args.control and scene.name == "srif":
        print("irfix-lab bench dense: error: --control needs a scene cut from one map "
              "(stgl, landsat8)", file=sys.stderr)
        return 2
    try:
        with tempfile.TemporaryDirectory() as tmp:
            rows = []
            for seed in args.seed:
                rows += run(scene, args.data, offsets, args.methods, Path(tmp), seed,
                            args.control)
                rows += run_flights(scene, args.data, offsets, args.flight_methods, Path(tmp),
                                    seed, args.control)
    except FileNotFoundError as exc:
        print(f"irfix-lab bench dense: error: {exc}", file=sys.stderr)
        return 2
    summary = summarize(scene, rows)
    table = markdown(scene, summary)
    args.out.mkdir(parents=True, exist_ok=True)
    stem = f"dense-{scene.name}" + ("-control" if args.control else "")
    (args.out / f"{stem}.md").write_text(table + "\n", encoding="utf-8")
    (args.out / f"{stem}.json").write_text(json.dumps(
        {"summary": summary, "rows": [dataclasses.asdict(r) for r in rows]}, indent=1),
        encoding="utf-8")
    sys.stdout.write(table + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="irfix-lab bench dense",
                                     description=__doc__.split("\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    return run_command(args)


if __name__ == "__main__":
    raise SystemExit(main())
