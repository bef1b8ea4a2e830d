"""Parsing of uploaded flights: frame files and zip archives, telemetry CSV/JSON, timestamps.

Pure functions over bytes; every problem raises a ``ServiceError`` naming the file or field.
Hostile input is refused before it costs anything: zip members with unsafe paths
(``../x``, ``/etc/x``, ``C:\\x``), members over the size limit or compressed more than
``MAX_ZIP_RATIO`` : 1 (a zip bomb is refused from its directory, nothing inflated), telemetry
over ``MAX_TELEMETRY_ROWS`` rows, times outside 1970–2100, names with control characters.
"""

from __future__ import annotations

import csv
import io
import json
import lzma
import math
import re
import unicodedata
import zipfile
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import PurePosixPath
from typing import Any

from starlette.requests import Request

from models.rotation import tilt_problem
from service.errors import (
    InvalidImageError,
    InvalidParameterError,
    PayloadTooLargeError,
    UnsupportedMediaTypeError,
)
from service.store import FLIGHT_ID
from service.store import check_flight_id as store_check_flight_id

TELEMETRY_SUFFIXES = (".csv", ".json")
FORM_TYPES = ("multipart/form-data", "application/x-www-form-urlencoded")
ALIASES: dict[str, tuple[str, ...]] = {
    "name": ("file", "filename", "frame", "frame_id", "name", "image", "sourcefile"),
    "timestamp": ("timestamp", "time", "datetime", "t", "datetimeoriginal", "utc"),
    "lat": ("lat", "latitude", "gpslatitude", "gps_lat"),
    "lon": ("lon", "lng", "long", "longitude", "gpslongitude", "gps_lon"),
    "prior_sigma_m": ("prior_sigma_m", "sigma_m", "sigma", "hacc", "horizontal_accuracy_m"),
    # the laser range to the surface in view scales a nadir frame (its texture is on that
    # surface: canopy, roofs) better than the height above take-off
    "altitude_m": ("altitude_m", "alt_agl_m", "range_m", "lrftargetdistance", "relativealtitude",
                   "agl", "altitude"),
    "heading_deg": ("heading_deg", "heading", "yaw", "gimbalyawdegree", "camera_yaw"),
    "hfov_deg": ("hfov_deg", "hfov", "fov_deg"),
    "pitch_deg": ("pitch_deg", "camera_pitch_deg"),
    "roll_deg": ("roll_deg", "camera_roll_deg", "gimbalrolldegree"),
}
PRIOR_KEYS = ("lat", "lon", "prior_sigma_m", "altitude_m", "heading_deg", "hfov_deg",
              "pitch_deg", "roll_deg")
DJI_NAME_TIME = re.compile(r"(20\d{12})(?:_|\b)")
#: Accepted times, seconds since the epoch: 1970-01-01 to 2100-01-01 (UTC).
MIN_TIME_S = 0.0
MAX_TIME_S = 4_102_444_800.0
MAX_NAME_CHARS = 255
MAX_TELEMETRY_ROWS = 200_000
#: A zip member inflating more than this many times its compressed size is a zip bomb
#: (images are compressed already; CSV/JSON telemetry compresses ~10:1) …
MAX_ZIP_RATIO = 100.0
#: … unless it is this small anyway.
ZIP_RATIO_FLOOR_BYTES = 1 << 20


@dataclass(frozen=True)
class UploadedFile:
    name: str
    data: bytes


@dataclass(frozen=True)
class TelemetryRow:
    name: str
    timestamp: float | None
    prior: dict[str, float]


def parse_timestamp(value: Any, where: str = "timestamp") -> float:
    """Seconds since the epoch from epoch seconds (or ms), ISO 8601, or DJI ``YYYYMMDDhhmmss``;
    a time without a zone is UTC. Refuses a time that is not finite or not in 1970–2100."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        v = _epoch(value, where)
    else:
        text = str(value).strip()
        if re.fullmatch(r"\d{14}(\.\d{1,9})?", text):
            try:
                dt = datetime.strptime(text[:14], "%Y%m%d%H%M%S").replace(tzinfo=UTC)
            except ValueError as exc:
                raise InvalidParameterError(f"{where}: {text[:40]!r} is not a valid "
                                            "YYYYMMDDhhmmss time") from exc
            v = dt.timestamp() + (float("0" + text[14:]) if len(text) > 14 else 0.0)
        else:
            v = _parse_text_time(text, where)
    if not MIN_TIME_S <= v < MAX_TIME_S:
        raise InvalidParameterError(f"{where}: {str(value)[:40]!r} is outside 1970-01-01 to "
                                    "2100-01-01 (UTC)")
    return v


def _epoch(value: float, where: str) -> float:
    """Epoch seconds from a number (milliseconds when over 1e11)."""
    try:
        v = float(value)
    except OverflowError as exc:
        raise InvalidParameterError(f"{where}: {str(value)[:40]!r} is not a finite time") from exc
    if not math.isfinite(v):
        raise InvalidParameterError(f"{where}: {value!r} is not a finite time")
    return v / 1000.0 if v > 1e11 else v


def _parse_text_time(text: str, where: str) -> float:
    """Epoch seconds of a number, ISO 8601 or EXIF ``YYYY:MM:DD hh:mm:ss`` string."""
    try:
        return _epoch(float(text), where)
    except ValueError:
        pass
    try:
        dt = datetime.fromisoformat(text.replace("Z", "+00:00").replace(" ", "T"))
    except ValueError:
        try:
            dt = datetime.strptime(text, "%Y:%m:%d %H:%M:%S")  # EXIF
        except ValueError as exc:
            raise InvalidParameterError(
                f"{where}: cannot parse {text[:40]!r} as a time (ISO 8601, epoch "
                "seconds or YYYYMMDDhhmmss)") from exc
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    try:
        return dt.timestamp()
    except (OverflowError, ValueError, OSError) as exc:
        raise InvalidParameterError(f"{where}: {text[:40]!r} is not a representable "
                                    "time") from exc


def check_name(name: str, where: str) -> str:
    """A frame name or id: 1–255 characters, no control characters, no path separator,
    not ``.`` or ``..``."""
    bad = next((c for c in name if unicodedata.category(c) in ("Cc", "Cf", "Cs", "Zl", "Zp")),
               None)
    if not name or len(name) > MAX_NAME_CHARS or bad is not None or "/" in name \
            or "\\" in name or name in (".", ".."):
        why = (f"control character {bad!r}" if bad is not None else
               f"{len(name)} characters" if len(name) > MAX_NAME_CHARS or not name else
               "a path separator or '.'/'..'")
        raise InvalidParameterError(f"{where} {name[:80]!r}: {why}; a name is 1–"
                                    f"{MAX_NAME_CHARS} characters without '/', '\\' or "
                                    "control characters")
    return name


def check_flight_id(flight_id: str) -> str:
    """``store.check_flight_id`` matched in full: its pattern ends in ``$``, which in Python
    also accepts a trailing newline (``"f1\\n"``)."""
    if not FLIGHT_ID.fullmatch(flight_id):
        raise InvalidParameterError(
            f"flight id {flight_id[:80]!r} must be 1–64 letters, digits, '.', '_' or '-' "
            "(starting with a letter or digit)")
    return store_check_flight_id(flight_id)


def member_name(path: str, archive: str) -> str:
    """The frame name of a zip member: its base name, after refusing absolute paths, drive
    letters, backslashes and ``..`` components (zip slip)."""
    parts = path.split("/")
    if path.startswith("/") or "\\" in path or ".." in parts or re.match(r"[A-Za-z]:", path):
        raise InvalidParameterError(f"{archive}: member {path[:80]!r} has an unsafe path "
                                    "(absolute, drive letter, backslash or '..')")
    return check_name(parts[-1], f"{archive}: member")


def require_form(request: Request) -> None:
    """Route dependency: a request with a body must send it as a form, ``multipart/form-data``
    (or ``application/x-www-form-urlencoded`` for fields only); 415 otherwise."""
    ctype = request.headers.get("content-type", "")
    if not ctype and request.headers.get("content-length", "0") == "0":
        return  # no body at all: the missing fields are reported (422)
    if ctype.split(";", 1)[0].strip().lower() not in FORM_TYPES:
        raise UnsupportedMediaTypeError(
            f"Content-Type {ctype[:60]!r} is not multipart/form-data (send the files and the "
            "fields as a form, e.g. curl -F frame=@f.png -F lat=… -F lon=…)")


def name_timestamp(name: str) -> float | None:
    """Capture time encoded in a DJI-style file name (``DJI_20220602143532_0191_T.JPG``)."""
    m = DJI_NAME_TIME.search(PurePosixPath(name).name)
    if not m:
        return None
    try:
        return parse_timestamp(m.group(1))
    except InvalidParameterError:
        return None


def _float(row: Mapping[str, Any], key: str, where: str) -> float | None:
    value = row.get(key)
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    try:
        v = float(str(value).strip().lstrip("+")) if isinstance(value, str) else float(value)
    except (TypeError, ValueError, OverflowError) as exc:
        raise InvalidParameterError(f"{where}: {key} {str(value)[:40]!r} is not a "
                                    "number") from exc
    if not math.isfinite(v):
        raise InvalidParameterError(f"{where}: {key} {str(value)[:40]!r} is not finite")
    return v


def normalise_row(raw: Mapping[str, Any], where: str) -> TelemetryRow:
    """Map aliased column names to ours and validate the values."""
    low = {str(k).strip().lower(): v for k, v in raw.items() if k is not None}
    row: dict[str, Any] = {}
    for ours, names in ALIASES.items():
        for n in names:
            if n in low and low[n] not in (None, ""):
                row[ours] = low[n]
                break
    if "name" not in row:
        raise InvalidParameterError(f"{where}: no file name column "
                                    f"(one of {', '.join(ALIASES['name'])})")
    name = check_name(PurePosixPath(str(row["name"]).strip()).name, f"{where}: file name")
    ts = parse_timestamp(row["timestamp"], f"{where} timestamp") if "timestamp" in row else None
    prior: dict[str, float] = {}
    for key in PRIOR_KEYS:
        v = _float(row, key, where)
        if v is not None:
            prior[key] = v
    if "pitch_deg" not in prior and low.get("gimbalpitchdegree") not in (None, ""):
        # DJI's gimbal pitch is -90° straight down; ours is the tilt off nadir
        pitch = _float({"pitch_deg": low["gimbalpitchdegree"]}, "pitch_deg", where)
        if pitch is not None:
            prior["pitch_deg"] = pitch + 90.0
    if ("lat" in prior) != ("lon" in prior):
        raise InvalidParameterError(f"{where}: give both lat and lon, or neither")
    check_prior_fields(prior, where)
    return TelemetryRow(name, ts, prior)


def check_prior_fields(prior: Mapping[str, float | None], where: str) -> None:
    """Range checks shared by form fields and telemetry rows."""
    lat, lon = prior.get("lat"), prior.get("lon")
    if lat is not None and not -90.0 <= lat <= 90.0:
        raise InvalidParameterError(f"{where}: lat {lat} is out of range [-90, 90]")
    if lon is not None and not -180.0 <= lon <= 180.0:
        raise InvalidParameterError(f"{where}: lon {lon} is out of range [-180, 180]")
    sigma = prior.get("prior_sigma_m")
    if sigma is not None and not sigma > 0:
        raise InvalidParameterError(f"{where}: prior_sigma_m {sigma} must be > 0")
    alt = prior.get("altitude_m")
    if alt is not None and not 0 < alt < 50_000:
        raise InvalidParameterError(f"{where}: altitude_m {alt} must be in (0, 50000)")
    fov = prior.get("hfov_deg")
    if fov is not None and not 0 < fov < 180:
        raise InvalidParameterError(f"{where}: hfov_deg {fov} must be in (0, 180)")
    for key in ("heading_deg",):
        v = prior.get(key)
        if v is not None and not math.isfinite(v):
            raise InvalidParameterError(f"{where}: {key} must be finite")
    offset = prior.get("heading_offset_deg")
    if offset is not None and not -180.0 <= offset <= 180.0:
        raise InvalidParameterError(f"{where}: heading_offset_deg {offset} must be in "
                                    f"[-180, 180]")
    tilt = tilt_problem(prior.get("pitch_deg"), prior.get("roll_deg"))
    if tilt:
        raise InvalidParameterError(f"{where}: {tilt}")


def parse_telemetry(name: str, data: bytes,
                    max_rows: int = MAX_TELEMETRY_ROWS) -> dict[str, TelemetryRow]:
    """Telemetry rows by frame file name, from CSV (header row) or JSON (a list of objects, or
    an object with a ``frames`` list); at most ``max_rows`` rows."""
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InvalidParameterError(f"{name}: telemetry is not UTF-8 text") from exc
    if "\x00" in text:
        raise InvalidParameterError(f"{name}: telemetry contains NUL bytes (not a text file)")
    if name.lower().endswith(".json") or text.lstrip().startswith(("[", "{")):
        rows = _json_rows(name, text)
    else:
        rows = _csv_rows(name, text, max_rows)
    if len(rows) > max_rows:
        raise PayloadTooLargeError(f"{name}: more than {max_rows} telemetry rows")
    out: dict[str, TelemetryRow] = {}
    for i, raw in enumerate(rows, 1):
        row = normalise_row(raw, f"{name} row {i}")
        if row.name in out:
            raise InvalidParameterError(f"{name} row {i}: frame {row.name[:80]!r} appears twice")
        out[row.name] = row
    return out


def _json_rows(name: str, text: str) -> list[Mapping[str, Any]]:
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidParameterError(f"{name}: invalid JSON telemetry: {exc}") from exc
    except RecursionError as exc:
        raise InvalidParameterError(f"{name}: JSON telemetry is nested too deeply") from exc
    if isinstance(obj, dict):
        obj = obj.get("frames")
    if not isinstance(obj, list) or not all(isinstance(r, dict) for r in obj):
        raise InvalidParameterError(f"{name}: JSON telemetry must be a list of objects "
                                    "(or {\"frames\": [...]})")
    return obj


def _csv_rows(name: str, text: str, max_rows: int) -> list[Mapping[str, Any]]:
    reader = csv.DictReader(io.StringIO(text))
    rows: list[Mapping[str, Any]] = []
    try:
        if not reader.fieldnames:
            raise InvalidParameterError(f"{name}: empty telemetry CSV")
        for row in reader:
            rows.append(row)
            if len(rows) > max_rows:
                break
    except csv.Error as exc:
        raise InvalidParameterError(f"{name} line {reader.line_num}: malformed CSV: "
                                    f"{exc}") from exc
    return rows


def _unsafe_zip(data: bytes, name: str, max_members: int) -> None:
    """Refuse, before parsing its directory, an archive with far too many entries (a
    central-directory header per entry; their count bounds what ``zipfile`` builds)."""
    entries = data.count(b"PK\x01\x02")
    if entries > 4 * max_members + 64:
        raise PayloadTooLargeError(f"{name}: about {entries} zip entries, more than "
                                   f"{max_members} files")


def _check_member(info: zipfile.ZipInfo, archive: str, max_member_bytes: int | None) -> None:
    """Refuse an encrypted, oversized or bomb-like member from its directory entry."""
    if info.flag_bits & 0x1:
        raise InvalidImageError(f"{archive}: member {info.filename[:80]!r} is encrypted")
    if (info.file_size > ZIP_RATIO_FLOOR_BYTES
            and info.file_size > MAX_ZIP_RATIO * max(info.compress_size, 1)):
        raise PayloadTooLargeError(
            f"{archive}: member {info.filename[:80]!r} inflates {info.compress_size} bytes "
            f"to {info.file_size} bytes (more than {MAX_ZIP_RATIO:.0f}:1, a zip bomb?)")
    if max_member_bytes is not None and info.file_size > max_member_bytes:
        raise PayloadTooLargeError(f"{archive}: member {info.filename[:80]!r} inflates to "
                                   f"{info.file_size} bytes, over the limit of "
                                   f"{max_member_bytes} bytes per file")


def expand_archives(files: Iterable[UploadedFile], max_bytes: int, max_members: int, *,
                    max_member_bytes: int | None = None) -> list[UploadedFile]:
    """Replace every zip upload by its members (directories and hidden files skipped),
    refusing unsafe member paths, archives whose uncompressed size is over ``max_bytes``,
    members over ``max_member_bytes`` or compressed suspiciously well — all from the zip
    directory, before anything is inflated."""
    out: list[UploadedFile] = []
    total = 0
    for f in files:
        if not f.data.startswith(b"PK\x03\x04") and not f.name.lower().endswith(".zip"):
            check_name(f.name, "file")
            out.append(f)
            total += len(f.data)
            continue
        _unsafe_zip(f.data, f.name, max_members)
        try:
            with zipfile.ZipFile(io.BytesIO(f.data)) as zf:
                entries = [i for i in zf.infolist() if not i.is_dir()]
                if len(entries) > max_members:
                    raise PayloadTooLargeError(f"{f.name}: {len(entries)} files, more than "
                                               f"{max_members}")
                named = [(member_name(i.filename, f.name), i) for i in entries]  # all of them
                named = [(n, i) for n, i in named if not n.startswith((".", "__MACOSX"))
                         and "__MACOSX" not in i.filename]  # hidden files, macOS metadata
                for _, info in named:
                    _check_member(info, f.name, max_member_bytes)
                    total += info.file_size
                    if total > max_bytes:
                        raise PayloadTooLargeError(
                            f"{f.name}: uncompressed content is over {max_bytes} bytes")
                out.extend(UploadedFile(n, zf.read(i)) for n, i in named)
        except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, ValueError, OSError,
                RuntimeError, NotImplementedError, zlib.error, lzma.LZMAError) as exc:
            raise InvalidImageError(f"{f.name}: not a valid zip archive: {exc}") from exc
    return out


def split_telemetry(files: list[UploadedFile]) -> tuple[list[UploadedFile], list[UploadedFile]]:
    """(frames, telemetry files) by file name suffix."""
    frames = [f for f in files if not f.name.lower().endswith(TELEMETRY_SUFFIXES)]
    telemetry = [f for f in files if f.name.lower().endswith(TELEMETRY_SUFFIXES)]
    return frames, telemetry
