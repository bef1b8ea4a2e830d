"""``irfix localize``: localize frames against a reference GeoTIFF in one command.

    irfix localize REFERENCE.tif FRAME|FOLDER... --lat LAT --lon LON [--prior-sigma-m S]
                   [--heading-deg H] [--altitude-m A --hfov-deg F] [--pitch-deg P]
                   [--roll-deg R] [--cache DIR] [--json]
                   [--flight ID --db FILE] [--model NAME]

Same engine, same answer as ``POST /localize``. The reference is indexed on first use (as
``irfix index`` does) into ``<cache root>/<reference name>-<key>``, the key being a sha256 of
the reference's size, mtime and first and last MiB (not its whole content: fast on big files)
with the model's sha256 and preprocessing; the root is ``--cache DIR``, else the user cache
directory. The index is built in a temporary directory and renamed into place when complete,
so an interrupted run leaves nothing a later run would trust.

Output: one line per frame (``--json``: one JSON object per line, the ``POST /localize``
response). Exit status 0 when every frame is ``ok``, 1 when some frame could not be localized,
2 on bad input (nothing is indexed, stored or printed to stdout then).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import logging
import math
import os
import re
import shutil
import sys
import time
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.errors import ModelError
from service.commands.index import build_with_progress
from service.compose import engine_config, indexing_extractor, open_references, query_extractor
from service.engine import EngineConfig, Prior, Reference, fix_to_dict, localize, validate_prior
from service.errors import ServiceError
from service.imageio import decode_image
from service.rjpeg import jpeg_segments
from service.settings import Settings
from service.store import Store, check_flight_id
from service.trajectory import iso
from tiles.errors import TilesError
from tiles.extract import FeatureExtractor
from tiles.index import IndexSettings
from tiles.raster import open_reference
from tiles.store import open_store

log = logging.getLogger(__name__)

PROG = "irfix localize"
IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp",
                            ".pgm", ".ppm", ".pnm", ".jp2"})
HASHED_BYTES = 1 << 20  # the reference's first and last MiB go into the cache key
PARTIAL_PREFIX = ".partial-"
_XMP_TIME = re.compile(rb'(?:xmp:CreateDate|exif:DateTimeOriginal|photoshop:DateCreated)'
                       rb'(?:="|>)([0-9][0-9T:.+\- Z]{9,40})')
_EXIF_TIME = re.compile(rb"(\d{4}:\d\d:\d\d \d\d:\d\d:\d\d)")


class InputError(ValueError):
    """Bad input: reported as ``irfix localize: error: ...`` with exit status 2."""


@dataclass(frozen=True)
class Frame:
    """A decoded frame and when it was taken (``time_source``: xmp, exif, tiff or mtime)."""

    path: Path
    frame_id: str
    image: NDArray[Any]
    decoder: str
    decode_ms: float
    t: float
    time_source: str


def register(subparsers: Any) -> None:
    """Add the ``localize`` sub-command."""
    p = subparsers.add_parser(
        "localize", help="localize frames against a reference GeoTIFF (indexed on first use)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("reference", metavar="REFERENCE", help="georeferenced reference raster")
    p.add_argument("frames", nargs="+", metavar="FRAME",
                   help="frame image(s) or folder(s) of images (PNG/TIFF 8/16-bit, JPEG, "
                        "DJI R-JPEG)")
    p.add_argument("--lat", type=float, required=True, help="prior latitude (deg, WGS 84)")
    p.add_argument("--lon", type=float, required=True, help="prior longitude (deg, WGS 84)")
    p.add_argument("--prior-sigma-m", type=float, metavar="S", help="1-σ of the prior (m)")
    p.add_argument("--heading-deg", type=float, metavar="H",
                   help="frame top edge heading, deg clockwise from north (trusted)")
    p.add_argument("--altitude-m", type=float, metavar="A", help="height above ground (m)")
    p.add_argument("--hfov-deg", type=float, metavar="F", help="horizontal field of view (deg)")
    p.add_argument("--pitch-deg", type=float, metavar="P",
                   help="camera tilt off nadir toward the frame's top edge (deg); with "
                        "--hfov-deg the frame is rectified to a nadir view")
    p.add_argument("--roll-deg", type=float, metavar="R",
                   help="camera tilt off nadir toward the frame's right edge (deg)")
    p.add_argument("--cache", metavar="DIR", type=Path,
                   help="root of the reference indexes (default: the user cache directory)")
    p.add_argument("--json", action="store_true", help="one JSON object per frame and line")
    p.add_argument("--flight", metavar="ID", help="store the fixes in this flight (needs --db)")
    p.add_argument("--db", metavar="FILE", type=Path,
                   help="service database (as `irfix serve --db FILE`)")
    p.add_argument("--model", help="LLFE model name or .onnx path (default: the service's)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Handler: 0 all frames ok, 1 some frame not localized, 2 bad input."""
    try:
        prior = check_arguments(args)
        settings = make_settings(args.model)
        check_coverage(Path(args.reference), prior)
        frames = read_frames(frame_paths(args.frames), settings.max_frame_pixels)
        indexed = indexing_extractor(settings)
        cache = ensure_index(Path(args.reference), cache_root(args.cache), indexed)
        return localize_all(args, prior, frames, settings, indexed, cache)
    except (InputError, TilesError, ServiceError, OSError) as exc:
        return _fail(str(exc))
    except ModelError as exc:
        return _fail(f"model: {exc}")


def _fail(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 2


def _note(message: str) -> None:
    """A status line for the user on stderr (results go to stdout)."""
    print(message, file=sys.stderr)


# ---------------------------------------------------------------------------------------------
# input checks (all before anything is indexed or stored)


def check_arguments(args: argparse.Namespace) -> Prior:
    """The prior of the command line; ``InputError`` naming what is wrong."""
    prior = Prior(args.lat, args.lon, args.prior_sigma_m, args.altitude_m, args.heading_deg,
                  args.hfov_deg, pitch_deg=args.pitch_deg, roll_deg=args.roll_deg)
    problems = validate_prior(prior)
    if (args.altitude_m is None) != (args.hfov_deg is None):
        problems.append("give --altitude-m and --hfov-deg together")
    if (args.flight is None) != (args.db is None):
        problems.append("give --flight ID and --db FILE together")
    if problems:
        raise InputError("; ".join(p.replace("prior_sigma_m", "prior-sigma-m")
                                   for p in problems))
    if args.flight is not None:
        try:
            check_flight_id(args.flight)
        except ServiceError as exc:
            raise InputError(str(exc)) from exc
    if not Path(args.reference).is_file():
        raise InputError(f"{args.reference}: no such reference file")
    return prior


def check_coverage(reference: Path, prior: Prior) -> None:
    """Refuse a reference without georeferencing, or a prior outside its WGS 84 bounds."""
    with open_reference(reference) as reader:  # NotGeoreferencedError etc. name the file
        b = reader.info.lonlat_bounds
    if not (b.west <= prior.lon <= b.east and b.south <= prior.lat <= b.north):
        raise InputError(f"prior ({prior.lat:.6f}, {prior.lon:.6f}) is outside the reference "
                         f"{reference} (lon {b.west:.6f}…{b.east:.6f}, "
                         f"lat {b.south:.6f}…{b.north:.6f})")


def frame_paths(given: Sequence[str]) -> list[Path]:
    """The frame files: each FRAME, or the images of a FRAME folder in name order."""
    out: list[Path] = []
    for name in given:
        path = Path(name)
        if path.is_dir():
            found = sorted(p for p in path.iterdir()
                           if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                raise InputError(f"{path}: folder holds no image file")
            out.extend(found)
        elif path.is_file():
            out.append(path)
        else:
            raise InputError(f"{path}: no such frame file")
    return out


def read_frames(paths: Sequence[Path], max_pixels: int) -> list[Frame]:
    """Decode every frame now (all are held in memory), so an unreadable one fails the run
    before any work."""
    frames: list[Frame] = []
    ids: set[str] = set()
    for path in paths:
        data = path.read_bytes()
        t0 = time.perf_counter()
        try:
            image, how = decode_image(data, str(path), max_pixels=max_pixels)
        except ValueError as exc:  # ImageReadError names the file
            raise InputError(str(exc)) from exc
        decode_ms = round((time.perf_counter() - t0) * 1000, 2)
        t, source = frame_time(path, data)
        frames.append(Frame(path, _unique(path.name, ids), image, how, decode_ms, t, source))
    return frames


def _unique(name: str, taken: set[str]) -> str:
    fid, n = name, 1
    while fid in taken:
        n += 1
        fid = f"{name}-{n}"
    taken.add(fid)
    return fid


# ---------------------------------------------------------------------------------------------
# frame timestamps


def frame_time(path: Path, data: bytes) -> tuple[float, str]:
    """(epoch seconds, source) of a frame: its XMP or EXIF time (JPEG), its TIFF DateTime
    tag, else the file's mtime. EXIF and TIFF times carry no zone and are read as UTC."""
    found = _jpeg_time(data) if data.startswith(b"\xff\xd8") else _tiff_time(path, data)
    if found is not None:
        return found
    return path.stat().st_mtime, "mtime"


def _parse_time(text: str) -> float | None:
    from service.api.uploads import parse_timestamp

    try:
        t = parse_timestamp(text, "frame time")
    except ServiceError:
        return None
    return t if math.isfinite(t) else None


def _jpeg_time(data: bytes) -> tuple[float, str] | None:
    app1 = [p for m, p in jpeg_segments(data) if m == 0xE1]
    for payload in app1:
        m = _XMP_TIME.search(payload) if payload.startswith(b"http://ns.adobe.com") else None
        t = _parse_time(m.group(1).decode()) if m else None
        if t is not None:
            return t, "xmp"
    for payload in app1:
        m = _EXIF_TIME.search(payload) if payload.startswith(b"Exif") else None
        t = _parse_time(m.group(1).decode()) if m else None
        if t is not None:
            return t, "exif"
    return None


def _tiff_time(path: Path, data: bytes) -> tuple[float, str] | None:
    if data[:4] not in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return None
    import rasterio
    from rasterio.errors import RasterioError

    try:
        with rasterio.open(path) as src:
            text = src.tags().get("TIFFTAG_DATETIME")
    except RasterioError:
        return None
    t = _parse_time(text) if text else None
    return None if t is None else (t, "tiff")


# ---------------------------------------------------------------------------------------------
# the reference index


def make_settings(model: str | None) -> Settings:
    """The service's settings (``IRFIX_*`` apply, as for ``irfix serve``), with ``model``."""
    try:
        return Settings() if model is None else Settings(model=model)
    except ValueError as exc:  # pydantic's ValidationError
        raise InputError(f"settings: {exc}") from exc


def cache_root(given: Path | None) -> Path:
    """``--cache DIR``, else the user cache directory of irfix."""
    if given is not None:
        return given.expanduser()
    import platformdirs

    return Path(platformdirs.user_cache_dir("irfix")) / "references"


def reference_key(reference: Path, extractor: FeatureExtractor) -> str:
    """sha256 of the reference's size, mtime and first and last MiB, and of the model's sha256
    and preprocessing: what one index directory is for."""
    st = reference.stat()
    h = hashlib.sha256()
    h.update(f"{st.st_size}:{st.st_mtime_ns}:".encode())
    with reference.open("rb") as f:
        h.update(f.read(HASHED_BYTES))
        f.seek(max(st.st_size - HASHED_BYTES, 0))
        h.update(f.read(HASHED_BYTES))
    settings = {"model": extractor.sha256, "preprocessing": dict(extractor.preprocessing),
                "index": repr(IndexSettings())}
    h.update(json.dumps(settings, sort_keys=True, default=str).encode())
    return h.hexdigest()


def index_dir(reference: Path, root: Path, extractor: FeatureExtractor) -> Path:
    """Where the index of ``reference`` for ``extractor`` lives under ``root``."""
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", reference.stem)[:60] or "reference"
    return root / f"{stem}-{reference_key(reference, extractor)[:16]}"


def ensure_index(reference: Path, root: Path, extractor: FeatureExtractor) -> Path:
    """The index directory of ``reference``: reused when complete and fresh, else built."""
    final = index_dir(reference, root, extractor)
    if _usable(final, extractor):
        _note(f"using cached index {final}")
        return final
    root.mkdir(parents=True, exist_ok=True)
    _sweep_partials(root)
    _note(f"indexing {reference} into {final} (first use)")
    with _partial_dir(root, final.name) as partial:
        build_with_progress(reference, partial, extractor, IndexSettings())
        _install(partial, final, extractor)
    return final


def _usable(cache: Path, extractor: FeatureExtractor) -> bool:
    if not cache.is_dir():
        return False
    try:
        with open_store(cache, model_sha256=extractor.sha256,
                        preprocessing=extractor.preprocessing):
            return True
    except TilesError as exc:
        log.warning("%s: %s; rebuilding it", cache, exc)
        return False


@contextlib.contextmanager
def _partial_dir(root: Path, name: str) -> Iterator[Path]:
    """A fresh path to build in (not created: ``build_index`` creates it), removed unless it
    was installed, whatever happens, Ctrl-C included."""
    partial = root / f"{PARTIAL_PREFIX}{name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        yield partial
    finally:
        shutil.rmtree(partial, ignore_errors=True)


def _install(partial: Path, final: Path, extractor: FeatureExtractor) -> None:
    """Rename the finished index into place (atomic); an unusable old one is moved aside
    first; when another run installed a good one meanwhile, that one is kept."""
    if final.exists() and not _usable(final, extractor):
        aside = final.with_name(f"{PARTIAL_PREFIX}old-{final.name}-{uuid.uuid4().hex[:8]}")
        os.rename(final, aside)
        shutil.rmtree(aside, ignore_errors=True)
    try:
        os.rename(partial, final)
    except OSError:
        if not final.is_dir():
            raise
        log.info("%s was installed by another run; keeping it", final)


def _sweep_partials(root: Path) -> None:
    """Remove the build directories of runs that died (their process is gone)."""
    for path in root.glob(f"{PARTIAL_PREFIX}*"):
        m = re.search(r"-(\d+)-[0-9a-f]{8}$", path.name)
        if m is None or not _alive(int(m.group(1))):
            shutil.rmtree(path, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# ---------------------------------------------------------------------------------------------
# localization and output


def localize_all(args: argparse.Namespace, prior: Prior, frames: Sequence[Frame],
                 settings: Settings, indexed: FeatureExtractor, cache: Path) -> int:
    """Localize every frame, print and (with ``--flight``) store each fix; the exit status."""
    config = engine_config(settings)
    extractor = query_extractor(settings, indexed)
    failed = 0
    with contextlib.ExitStack() as stack:
        references = open_references(stack, [cache], indexed)
        store = stack.enter_context(Store(args.db)) if args.flight else None
        for frame in frames:
            out = localize_frame(frame, prior, references, extractor, config, args.flight)
            if store is not None:
                store.put_fix(args.flight, frame.frame_id, frame.t, out)
            print(json.dumps(out, allow_nan=False) if args.json else format_fix(out),
                  flush=True)
            failed += out["status"] != "ok"
    _summary(len(frames), failed, args.flight, args.db)
    return 1 if failed else 0


def localize_frame(frame: Frame, prior: Prior, references: Sequence[Reference],
                   extractor: FeatureExtractor, config: EngineConfig,
                   flight_id: str | None) -> dict[str, Any]:
    """The fix of one frame as ``POST /localize`` returns it (``ServiceContext.localize_bytes``),
    with the frame's file and time source in the diagnostics."""
    fix = localize(frame.image, prior, references, extractor, config,
                   timings_ms={"decode": frame.decode_ms})
    out = fix_to_dict(fix)
    out["diagnostics"] = {**out["diagnostics"], "decoder": frame.decoder,
                          "frame_dtype": str(frame.image.dtype), "model": extractor.name,
                          "file": str(frame.path), "time_source": frame.time_source}
    out.update({"frame_id": frame.frame_id, "t": frame.t, "flight_id": flight_id})
    out["time"] = iso(float(out["t"]))
    return out


def error_ellipse(cov: Sequence[Sequence[float]]) -> tuple[float, float, float]:
    """(semi-major m, semi-minor m, azimuth of the major axis in degrees clockwise from north,
    0–180) of the 1-σ ellipse of an east/north covariance."""
    values, vectors = np.linalg.eigh(np.asarray(cov, dtype=np.float64))
    east, north = vectors[:, 1]
    azimuth = math.degrees(math.atan2(east, north)) % 180.0
    major, minor = (math.sqrt(max(float(v), 0.0)) for v in values[::-1])
    return major, minor, azimuth


def format_fix(out: dict[str, Any]) -> str:
    """One human-readable line of a fix."""
    parts = [str(out["frame_id"]), str(out["status"])]
    if out.get("lat") is not None and out.get("lon") is not None:
        parts.append(f"lat {out['lat']:.7f} lon {out['lon']:.7f}")
    if out.get("sigma_m") is not None:
        parts.append(f"σ {out['sigma_m']:.2f} m")
    if out.get("covariance_m") is not None:
        major, minor, azimuth = error_ellipse(out["covariance_m"])
        parts.append(f"ellipse {major:.2f}×{minor:.2f} m @ {azimuth:.0f}°")
    parts.append(f"inliers {out.get('inliers', 0)}")
    parts.append(f"{out.get('timings_ms', {}).get('total', 0.0):.0f} ms")
    if out["status"] != "ok":
        parts.append(f"reason: {out.get('reason') or 'unknown'}")
    return "  ".join(parts)


def _summary(total: int, failed: int, flight: str | None, db: Path | None) -> None:
    _note(f"{total} frame(s): {total - failed} ok, {failed} not localized")
    if flight is not None:
        _note(f"stored in flight {flight!r} of {db} (irfix serve --db {db}: "
              f"GET /trajectory/{flight})")
