"""Frame-to-frame odometry on the real DJI H20T thermal sequence, against its GNSS track.

    irfix-lab bench odometry [--data ../shared/data] [--features sift llfe] [--out DIR]

24 nadir R-JPEG frames (``uav_thermal/h20t_leipzig``), ~95 m above a floodplain forest, ~6 m
apart. Both methods start at frame 0's GNSS fix and see no other position.

* ours: ``models.odometry.frame_motion`` on the raw 16-bit frames (joint stretch per pair),
  ``ground_displacement`` with frame a's own heading and GSD (its range to ground and the
  thermal HFOV), steps summed from frame 0; covariances summed the same way.
* plain SIFT: the JPEG as shown (8-bit palette rendering, grey), OpenCV SIFT, Lowe ratio 0.75,
  RANSAC homographies chained frame to frame into frame 0's pixels, metres with frame 0's GSD
  and heading only.

Telemetry conventions (physical, not fitted): heading = ``GimbalYawDegree`` (the camera's
yaw; for a nadir gimbal the image's top edge faces it); range to ground =
``LRFTargetDistance`` (the laser range to the surface in view: the canopy whose texture is
matched); HFOV = 2·atan(640 · 12 µm / 2 / 13.5 mm) = 31.76°. Variant rows swap in
``FlightYawDegree`` or ``RelativeAltitude`` (height above take-off, i.e. to the forest floor).

* boresight, cross-validated: each half of the flight uploaded with every frame's GNSS fix
  gives ``GET /trajectory``'s ``heading_offset`` (``service.calibration``); the other half,
  denied after its first frame, is uploaded without and with it as ``heading_offset_deg``.
* GNSS lost mid-flight: the whole flight with the GNSS fixes of frames 0–11 only, the
  flight's own heading offset applied after the loss; errors from frame 11 on.

Per frame: distance flown (GNSS path length), error vs GNSS (m), drift = error / distance
flown, per-step error |estimated step − GNSS step|. Summary: max and final drift, median/p95
step error, NEES of the chained positions (mean eᵀP⁻¹e over frames 1…; 2 when honest), ms per
pair.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import itertools
import json
import logging
import math
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from models.odometry import (
    FrameMotion,
    OdometryConfig,
    frame_motion,
    ground_displacement,
    gsd_from_range,
)
from service.rjpeg import decode_rjpeg

log = logging.getLogger(__name__)

SEQUENCE = Path("uav_thermal") / "h20t_leipzig"
LENS_MM, PITCH_UM, WIDTH_PX = 13.5, 12.0, 640
HFOV_DEG = math.degrees(2 * math.atan(WIDTH_PX * PITCH_UM * 1e-3 / 2 / LENS_MM))  # 31.76°
EARTH_M = 6_371_008.8
HEADLINE = ("GimbalYawDegree", "LRFTargetDistance")
BODY_RELATIVE = "GimbalYawDegree+FlightYawDegree"  # the gimbal yaw read as body-relative
VARIANTS = (HEADLINE, ("FlightYawDegree", "LRFTargetDistance"),
            ("GimbalYawDegree", "RelativeAltitude"), (BODY_RELATIVE, "LRFTargetDistance"))


PLAIN_JPEG = "plain SIFT (JPEG as shown)"


@dataclass(frozen=True)
class Sequence_:
    """The flight: raw frames, JPEG renderings (grey), telemetry rows, GNSS east/north (m)."""

    raw: list[NDArray[np.uint16]]
    shown: list[NDArray[np.uint8]]
    telemetry: list[dict[str, str]]
    gnss_en_m: NDArray[np.float64]  # (N, 2) relative to frame 0


@dataclass(frozen=True)
class Track:
    """One method's chained estimate."""

    name: str
    en_m: NDArray[np.float64]  # (N, 2)
    cov_m2: NDArray[np.float64] | None  # (N, 2, 2) chained, or None
    ms_per_pair: float
    failures: int


def load_sequence(data: Path) -> Sequence_:
    """Frames and telemetry of the H20T sequence (FileNotFoundError when absent)."""
    base = data / SEQUENCE
    table = base / "trajectory_from_xmp.csv"
    if not table.is_file():
        raise FileNotFoundError(f"H20T sequence not found: {table}")
    with table.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    raw, shown = [], []
    for r in rows:
        frame = decode_rjpeg((base / r["file"]).read_bytes())
        grey = cv2.imread(str(base / r["file"]), cv2.IMREAD_GRAYSCALE)
        if frame is None or grey is None:
            raise FileNotFoundError(f"{r['file']}: not a readable DJI R-JPEG")
        raw.append(frame)
        shown.append(np.asarray(grey, np.uint8))
    lat = np.array([float(r["GpsLatitude"]) for r in rows])
    lon = np.array([float(r["GpsLongitude"]) for r in rows])
    k = math.pi / 180 * EARTH_M
    en = np.stack([(lon - lon[0]) * k * math.cos(math.radians(lat[0])), (lat - lat[0]) * k], 1)
    return Sequence_(raw, shown, rows, en)


def field(row: dict[str, str], name: str) -> float:
    """A telemetry value; ``a+b`` sums two fields."""
    return sum(float(row[part]) for part in name.split("+"))


def timed_motions(frames: Sequence[NDArray[Any]], config: OdometryConfig,
                  model: Any = None) -> tuple[list[FrameMotion | str], float]:
    """``frame_motion`` of every consecutive pair, and the median ms per pair."""
    out: list[FrameMotion | str] = []
    ms = []
    for a, b in itertools.pairwise(frames):
        t = time.perf_counter()
        out.append(frame_motion(a, b, config, model=model))
        ms.append((time.perf_counter() - t) * 1000)
    return out, statistics.median(ms)


def chain_ours(name: str, motions: Sequence[FrameMotion | str], telemetry: Sequence[dict[str, str]],
               fields: tuple[str, str], sigmas: tuple[float, float], ms: float) -> Track:
    """Steps from each frame's own heading and range, summed from frame 0 (a failed pair
    contributes no step and is counted)."""
    heading_field, range_field = fields
    en, cov = [np.zeros(2)], [np.zeros((2, 2))]
    failures = 0
    for motion, row in zip(motions, telemetry, strict=False):
        step, step_cov = np.zeros(2), np.zeros((2, 2))
        if isinstance(motion, str):
            failures += 1
            log.warning("%s: pair failed: %s", name, motion)
        else:
            gsd = gsd_from_range(WIDTH_PX, float(row[range_field]), HFOV_DEG)
            g = ground_displacement(motion, field(row, heading_field), gsd,
                                    heading_sigma_deg=sigmas[0], gsd_rel_sigma=sigmas[1])
            step, step_cov = np.array([g.d_east_m, g.d_north_m]), g.cov_m2
        en.append(en[-1] + step)
        cov.append(cov[-1] + step_cov)
    return Track(name, np.array(en), np.array(cov), ms, failures)


def plain_sift_pair(a: NDArray[np.uint8], b: NDArray[np.uint8]) -> NDArray[np.float64] | None:
    """Textbook SIFT: all keypoints, Lowe 0.75, RANSAC 3 px; homography b → a (OpenCV px)."""
    sift = cv2.SIFT_create()  # type: ignore[attr-defined]
    ka, da = sift.detectAndCompute(a, None)
    kb, db = sift.detectAndCompute(b, None)
    if da is None or db is None or len(ka) < 4 or len(kb) < 4:
        return None
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(db, da, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.75 * p[1].distance]
    if len(good) < 4:
        return None
    pb = np.array([kb[g.queryIdx].pt for g in good], np.float32)
    pa = np.array([ka[g.trainIdx].pt for g in good], np.float32)
    found, _ = cv2.findHomography(pb, pa, cv2.RANSAC, 3.0)
    return None if found is None else np.asarray(found, np.float64)


def per_frame_8bit(raw: NDArray[np.uint16]) -> NDArray[np.uint8]:
    """A raw frame stretched on its own 1–99 % percentiles to 8 bits."""
    low, high = np.percentile(raw, (1.0, 99.0))
    return (np.clip((raw - low) / max(high - low, 1.0), 0, 1) * 255).astype(np.uint8)


def chain_plain_sift(name: str, frames: Sequence[NDArray[np.uint8]],
                     telemetry: Sequence[dict[str, str]], fields: tuple[str, str]) -> Track:
    """Homographies chained into frame 0's pixels; frame 0's GSD and heading only."""
    first = telemetry[0]
    gsd = gsd_from_range(WIDTH_PX, float(first[fields[1]]), HFOV_DEG)
    h = math.radians(field(first, fields[0]))
    lin = gsd * np.array([[math.cos(h), -math.sin(h)], [-math.sin(h), -math.cos(h)]])
    centre = np.array([(WIDTH_PX - 1) / 2, (frames[0].shape[0] - 1) / 2, 1.0])
    total, en, ms, failures = np.eye(3), [np.zeros(2)], [], 0
    for a, b in itertools.pairwise(frames):
        t = time.perf_counter()
        found = plain_sift_pair(a, b)
        ms.append((time.perf_counter() - t) * 1000)
        if found is None:
            failures += 1
            found = np.eye(3)
        total = total @ found
        p = total @ centre
        en.append(lin @ (p[:2] / p[2] - centre[:2]))
    return Track(name, np.array(en), None, statistics.median(ms), failures)


def implied_heading_deg(motions: Sequence[FrameMotion | str],
                        gnss_en_m: NDArray[np.float64]) -> float:
    """Diagnostic (uses the truth, feeds nothing): the top-edge heading that makes the image
    motion direction agree with the GNSS track, median over pairs."""
    out = []
    for k, m in enumerate(motions):
        if isinstance(m, str):
            continue
        step = gnss_en_m[k + 1] - gnss_en_m[k]
        track = math.degrees(math.atan2(step[0], step[1]))
        in_image = math.degrees(math.atan2(m.shift_px[0], -m.shift_px[1]))
        out.append(track - in_image)
    return statistics.median(out)


def per_frame(track: Track, gnss_en_m: NDArray[np.float64]) -> list[dict[str, float | None]]:
    """Distance flown, error, drift, per-step error and NEES term of every frame."""
    flown = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gnss_en_m, axis=0), axis=1))])
    out = []
    for k in range(1, len(gnss_en_m)):
        e = track.en_m[k] - gnss_en_m[k]
        step = (track.en_m[k] - track.en_m[k - 1]) - (gnss_en_m[k] - gnss_en_m[k - 1])
        nees = None
        if track.cov_m2 is not None:
            nees = float(e @ np.linalg.solve(track.cov_m2[k], e))
        out.append({"frame": k, "flown_m": float(flown[k]), "error_m": float(np.hypot(*e)),
                    "drift_pct": float(100 * np.hypot(*e) / flown[k]),
                    "step_error_m": float(np.hypot(*step)), "nees": nees})
    return out


def summarize(track: Track, frames: Sequence[dict[str, float | None]]) -> dict[str, Any]:
    drift = [float(f["drift_pct"] or 0) for f in frames]
    steps = [float(f["step_error_m"] or 0) for f in frames]
    nees = [float(f["nees"]) for f in frames if f["nees"] is not None]
    return {"method": track.name, "max_drift_pct": max(drift), "final_drift_pct": drift[-1],
            "final_error_m": float(frames[-1]["error_m"] or 0),
            "step_error_median_m": statistics.median(steps),
            "step_error_p95_m": float(np.percentile(steps, 95)),
            "nees": statistics.mean(nees) if nees else None, "ms_per_pair": track.ms_per_pair,
            "failed_pairs": track.failures}


def _num(v: float | None, fmt: str = ".2f") -> str:
    return "—" if v is None else format(v, fmt)


def summary_markdown(summary: Sequence[dict[str, Any]]) -> str:
    lines = ["| method | max drift | final drift (error) | step error median / p95 | NEES "
             "| ms per pair | failed pairs |", "|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(
            f"| {s['method']} | {s['max_drift_pct']:.1f} % | {s['final_drift_pct']:.1f} % "
            f"({s['final_error_m']:.1f} m) | {s['step_error_median_m']:.2f} / "
            f"{s['step_error_p95_m']:.2f} m | {_num(s['nees'], '.1f')} | "
            f"{s['ms_per_pair']:.0f} | {s['failed_pairs']} |")
    return "\n".join(lines)


def frames_markdown(names: Sequence[str], tables: Sequence[Sequence[dict[str, Any]]]) -> str:
    head = "| frame | flown m | " + " | ".join(
        f"{n}: error m / drift % / step err m" for n in names) + " |"
    lines = [head, "|" + "---|" * (2 + len(names))]
    for i, first in enumerate(tables[0]):
        cells = [f"{t[i]['error_m']:.2f} / {t[i]['drift_pct']:.1f} / {t[i]['step_error_m']:.2f}"
                 for t in tables]
        lines.append(f"| {first['frame']} | {first['flown_m']:.1f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _label(feature: str, fields: tuple[str, str]) -> str:
    return f"ours {feature} ({fields[0]}, {fields[1]})"


def run(data: Path, features: Sequence[str], sigmas: tuple[float, float],
        config: OdometryConfig) -> tuple[list[Track], Sequence_, float]:
    """Our odometry (each feature type × the telemetry variants), the plain baselines and the
    image heading the data implies (diagnostic)."""
    seq = load_sequence(data)
    tracks = [service_track(data, seq),
              chain_plain_sift(PLAIN_JPEG, seq.shown, seq.telemetry, HEADLINE),
              chain_plain_sift("plain SIFT (raw, per-frame 8-bit)",
                               [per_frame_8bit(r) for r in seq.raw], seq.telemetry, HEADLINE)]
    implied = math.nan
    for feature in features:
        model = None
        if feature == "llfe":
            from models.runtime import load_model

            model = load_model("llfe-fast-fr")
        motions, ms = timed_motions(seq.raw, config, model)
        variants = VARIANTS if feature == features[0] else (HEADLINE,)
        if feature == features[0]:
            implied = implied_heading_deg(motions, seq.gnss_en_m)
        for fields in variants:
            tracks.append(chain_ours(_label(feature, fields), motions, seq.telemetry, fields,
                                     sigmas, ms))
    return tracks, seq, implied


SERVICE = "service: one batch upload (GimbalYawDegree, LRFTargetDistance)"
GNSS_SIGMA_M = 3.0  # the last GNSS fix before denial, as the first frame's prior


def service_fixes(data: Path, seq: Sequence_, frames: Sequence[int],
                  gnss: Sequence[int] | None = None,
                  defaults: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """The product's path: ``frames`` as one batch job (``service.jobs.JobRunner``, the
    R-JPEG bytes, every frame its heading, range and FOV, the GNSS fix of the frames in
    ``gnss`` as their prior (default the first frame's); ``defaults``: the upload's fields),
    no reference (every frame out of coverage): the stored fixes."""
    import tempfile

    from service.engine import fix_to_dict as to_dict
    from service.engine import localize
    from service.imageio import decode_image
    from service.jobs import JobRunner
    from service.store import NewFrame, Store
    from tiles.extract import SiftExtractor

    base = data / SEQUENCE
    with_gnss = set(gnss if gnss is not None else frames[:1])
    jobs = []
    for k in frames:
        row = seq.telemetry[k]
        prior: dict[str, Any] = {"heading_deg": field(row, HEADLINE[0]),
                                 "altitude_m": field(row, HEADLINE[1]), "hfov_deg": HFOV_DEG}
        if k in with_gnss:
            prior |= {"lat": float(row["GpsLatitude"]), "lon": float(row["GpsLongitude"]),
                      "prior_sigma_m": GNSS_SIGMA_M}
        jobs.append(NewFrame(row["file"], 1.6 * k, prior, (base / row["file"]).read_bytes()))
    extractor = SiftExtractor()

    def engine(blob: bytes, name: str, prior: Any, extra: dict[str, Any]) -> dict[str, Any]:
        image = decode_image(blob, name)[0]
        return {**to_dict(localize(image, prior, [], extractor)), **extra}

    with tempfile.TemporaryDirectory() as tmp, Store(Path(tmp) / "s.sqlite") as store:
        store.create_job("h20t", "h20t", jobs, defaults or {})
        JobRunner(store, engine, decode=lambda b, n: decode_image(b, n)[0]).run_job("h20t")
        return store.fixes("h20t")


def service_track(data: Path, seq: Sequence_, frames: Sequence[int] | None = None,
                  name: str = "", defaults: dict[str, Any] | None = None,
                  gnss: Sequence[int] | None = None) -> Track:
    """``service_fixes`` of ``frames`` (default all), denied after the first (or after
    ``gnss``), through ``flight_track``: the positions the service serves, east/north of the
    first frame's GNSS fix."""
    from service.trajectory import flight_track

    frames = list(frames if frames is not None else range(len(seq.telemetry)))
    fixes = service_fixes(data, seq, frames, gnss, defaults)
    ms = [float(f["odometry"]["ms"]) for f in fixes if f.get("odometry")]
    track = flight_track(fixes)
    first = seq.telemetry[frames[0]]
    lat0, lon0 = float(first["GpsLatitude"]), float(first["GpsLongitude"])
    m_per_deg = math.pi / 180 * EARTH_M
    en = np.array([[(p.lon - lon0) * m_per_deg * math.cos(math.radians(lat0)),
                    (p.lat - lat0) * m_per_deg] for p in track.points])
    cov = np.array([p.position_cov_m2 for p in track.points])
    failures = sum(1 for f in fixes[1:] if "d_east_m" not in (f.get("odometry") or {}))
    return Track(name or SERVICE, en, cov, statistics.median(ms) if ms else math.nan, failures)


def calibrated_halves(data: Path, seq: Sequence_) -> list[tuple[Track, NDArray[np.float64]]]:
    """The boresight cross-validated: each half of the flight uploaded with every frame's GNSS
    fix gives ``GET /trajectory``'s ``heading_offset``; the other half, denied after its first
    frame, is uploaded without it and with it as ``heading_offset_deg``. Each track with its
    half's GNSS east/north (m, from the half's first frame)."""
    from service.calibration import heading_offset

    n = len(seq.telemetry)
    halves = (list(range(n // 2)), list(range(n // 2, n)))
    out = []
    for calib, denied in ((halves[0], halves[1]), (halves[1], halves[0])):
        found = heading_offset(service_fixes(data, seq, calib, calib))
        span = f"frames {denied[0]}–{denied[-1]}"
        gnss = seq.gnss_en_m[denied] - seq.gnss_en_m[denied[0]]
        out.append((service_track(data, seq, denied, f"service, {span}: telemetry heading"),
                    gnss))
        if found is None:
            log.warning("frames %d–%d: no heading offset", calib[0], calib[-1])
            continue
        label = (f"service, {span}: heading_offset_deg {found['deg']:+.2f} (σ "
                 f"{found['sigma_deg']:.2f}) from frames {calib[0]}–{calib[-1]}' GNSS")
        out.append((service_track(data, seq, denied, label,
                                  {"heading_offset_deg": found["deg"]}), gnss))
    return out


def lost_mid_flight(data: Path, seq: Sequence_) -> list[tuple[Track, NDArray[np.float64]]]:
    """GNSS lost mid-flight: one upload of the whole flight with the GNSS fixes of frames
    0–11 only: the flight's own heading offset (``service.calibration.flight_offset``) or,
    for comparison, an upload's ``heading_offset_deg`` of 0, which turns nothing. Each track
    from frame 11 on, with the GNSS east/north of the same frames."""
    n = len(seq.telemetry)
    lost = n // 2 - 1
    out = []
    for label, defaults in (("the flight's own heading offset", {}),
                            ("heading_offset_deg 0 (no calibration)", {"heading_offset_deg": 0.0})):
        track = service_track(data, seq, None, f"service, GNSS until frame {lost}: {label}",
                              defaults, gnss=range(lost + 1))
        out.append((dataclasses.replace(track, en_m=track.en_m[lost:],
                                        cov_m2=None if track.cov_m2 is None
                                        else track.cov_m2[lost:]),
                    seq.gnss_en_m[lost:]))
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This benchmark's options (shared with ``irfix-lab bench odometry``)."""
    parser.add_argument("--data", type=Path, default=Path("../shared/data"),
                        help="data root holding uav_thermal/h20t_leipzig")
    parser.add_argument("--features", nargs="+", default=["sift", "llfe"],
                        choices=["sift", "llfe"], help="features of ours (first = headline)")
    parser.add_argument("--scale", type=float, default=OdometryConfig().scale,
                        help="resize factor before feature extraction")
    parser.add_argument("--heading-sigma", type=float, default=2.0, metavar="DEG",
                        help="1σ of the telemetry heading (default 2°)")
    parser.add_argument("--gsd-sigma", type=float, default=0.10, metavar="REL",
                        help="relative 1σ of the GSD from the range (default 0.10)")
    parser.add_argument("--out", type=Path, default=Path("runs/bench/odometry"),
                        help="write odometry.md and odometry.json here")


def run_command(args: argparse.Namespace) -> int:
    """Run with parsed options: tables to stdout, markdown and JSON to ``--out``."""
    config = dataclasses.replace(OdometryConfig(), scale=args.scale)
    try:
        tracks, seq, implied = run(args.data, args.features, (args.heading_sigma, args.gsd_sigma),
                          config)
    except FileNotFoundError as exc:
        print(f"irfix-lab bench odometry: error: {exc}", file=sys.stderr)
        return 2
    tables = [per_frame(t, seq.gnss_en_m) for t in tracks]
    summary = [summarize(t, f) for t, f in zip(tracks, tables, strict=True)]
    halves = calibrated_halves(args.data, seq) + lost_mid_flight(args.data, seq)
    half_tables = [per_frame(t, gnss) for t, gnss in halves]
    half_summary = [summarize(t, f) for (t, _), f in zip(halves, half_tables, strict=True)]
    headline = _label(args.features[0], HEADLINE)
    shown = [i for i, t in enumerate(tracks) if t.name in (SERVICE, PLAIN_JPEG, headline)]
    text = (f"HFOV {HFOV_DEG:.2f}°; σ heading {args.heading_sigma:g}°, σ GSD "
            f"{100 * args.gsd_sigma:g} %; features at scale {args.scale:g}. Diagnostic: the "
            f"image motion agrees with the GNSS track for a top-edge heading of {implied:.1f}° "
            f"(median over pairs)\n\n"
            + summary_markdown(summary) + "\n\n"
            + frames_markdown([tracks[i].name for i in shown], [tables[i] for i in shown])
            + "\n\nBoresight cross-validated (each half's heading offset from the other half's "
              "GNSS):\n\n" + summary_markdown(half_summary) + "\n\n"
            + frames_markdown([t.name for t, _ in halves[:2]], half_tables[:2]) + "\n\n"
            + frames_markdown([t.name for t, _ in halves[2:4]], half_tables[2:4]) + "\n\n"
            + frames_markdown([t.name for t, _ in halves[4:]], half_tables[4:]))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "odometry.md").write_text(text + "\n", encoding="utf-8")
    (args.out / "odometry.json").write_text(json.dumps(
        {"summary": summary, "frames": dict(zip([t.name for t in tracks], tables, strict=True)),
         "calibrated_halves": half_summary,
         "hfov_deg": HFOV_DEG, "config": dataclasses.asdict(config)}, indent=1, default=str),
        encoding="utf-8")
    sys.stdout.write(text + "\n")
    return 0
