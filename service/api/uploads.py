"""Parsing of uploaded flights: frame files and zip archives, telemetry CSV/JSON, timestamps.

Pure functions over bytes; every problem raises a ``ServiceError`` naming the file or field.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import zipfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import PurePosixPath
from typing import Any

from service.errors import InvalidImageError, InvalidParameterError, PayloadTooLargeError

TELEMETRY_SUFFIXES = (".csv", ".json")
ALIASES: dict[str, tuple[str, ...]] = {
    "name": ("file", "filename", "frame", "frame_id", "name", "image", "sourcefile"),
    "timestamp": ("timestamp", "time", "datetime", "t", "datetimeoriginal", "utc"),
    "lat": ("lat", "latitude", "gpslatitude", "gps_lat"),
    "lon": ("lon", "lng", "long", "longitude", "gpslongitude", "gps_lon"),
    "prior_sigma_m": ("prior_sigma_m", "sigma_m", "sigma", "hacc", "horizontal_accuracy_m"),
    "altitude_m": ("altitude_m", "alt_agl_m", "relativealtitude", "agl", "altitude"),
    "heading_deg": ("heading_deg", "heading", "yaw", "gimbalyawdegree", "camera_yaw"),
    "hfov_deg": ("hfov_deg", "hfov", "fov_deg"),
}
DJI_NAME_TIME = re.compile(r"(20\d{12})(?:_|\b)")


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
    a time without a zone is UTC."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        v = float(value)
    else:
        text = str(value).strip()
        if re.fullmatch(r"\d{14}(\.\d+)?", text):
            dt = datetime.strptime(text[:14], "%Y%m%d%H%M%S").replace(tzinfo=UTC)
            return dt.timestamp() + (float("0" + text[14:]) if len(text) > 14 else 0.0)
        try:
            v = float(text)
        except ValueError:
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
            return dt.timestamp()
    if not math.isfinite(v):
        raise InvalidParameterError(f"{where}: {value!r} is not a finite time")
    if v > 1e11:  # milliseconds
        v /= 1000.0
    return v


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
    except (TypeError, ValueError) as exc:
        raise InvalidParameterError(f"{where}: {key} {value!r} is not a number") from exc
    if not math.isfinite(v):
        raise InvalidParameterError(f"{where}: {key} {value!r} is not finite")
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
    name = PurePosixPath(str(row["name"]).strip()).name
    ts = parse_timestamp(row["timestamp"], f"{where} timestamp") if "timestamp" in row else None
    prior: dict[str, float] = {}
    for key in ("lat", "lon", "prior_sigma_m", "altitude_m", "heading_deg", "hfov_deg"):
        v = _float(row, key, where)
        if v is not None:
            prior[key] = v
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


def parse_telemetry(name: str, data: bytes) -> dict[str, TelemetryRow]:
    """Telemetry rows by frame file name, from CSV (header row) or JSON (a list of objects, or
    an object with a ``frames`` list)."""
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InvalidParameterError(f"{name}: telemetry is not UTF-8 text") from exc
    rows: list[Mapping[str, Any]]
    if name.lower().endswith(".json") or text.lstrip().startswith(("[", "{")):
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InvalidParameterError(f"{name}: invalid JSON telemetry: {exc}") from exc
        if isinstance(obj, dict):
            obj = obj.get("frames")
        if not isinstance(obj, list) or not all(isinstance(r, dict) for r in obj):
            raise InvalidParameterError(f"{name}: JSON telemetry must be a list of objects "
                                        "(or {\"frames\": [...]})")
        rows = obj
    else:
        reader = csv.DictReader(io.StringIO(text))
        if not reader.fieldnames:
            raise InvalidParameterError(f"{name}: empty telemetry CSV")
        rows = list(reader)
    out: dict[str, TelemetryRow] = {}
    for i, raw in enumerate(rows, 1):
        row = normalise_row(raw, f"{name} row {i}")
        if row.name in out:
            raise InvalidParameterError(f"{name} row {i}: frame {row.name!r} appears twice")
        out[row.name] = row
    return out


def expand_archives(files: Iterable[UploadedFile], max_bytes: int,
                    max_members: int) -> list[UploadedFile]:
    """Replace every zip upload by its members (directories and hidden files skipped),
    refusing archives whose uncompressed size is over ``max_bytes``."""
    out: list[UploadedFile] = []
    total = 0
    for f in files:
        if not f.data.startswith(b"PK\x03\x04") and not f.name.lower().endswith(".zip"):
            out.append(f)
            total += len(f.data)
            continue
        try:
            with zipfile.ZipFile(io.BytesIO(f.data)) as zf:
                infos = [i for i in zf.infolist() if not i.is_dir()
                         and not PurePosixPath(i.filename).name.startswith((".", "__MACOSX"))
                         and "__MACOSX" not in i.filename]
                if len(infos) > max_members:
                    raise PayloadTooLargeError(f"{f.name}: {len(infos)} files, more than "
                                               f"{max_members}")
                for info in infos:
                    total += info.file_size
                    if total > max_bytes:
                        raise PayloadTooLargeError(
                            f"{f.name}: uncompressed content is over {max_bytes} bytes")
                    out.append(UploadedFile(PurePosixPath(info.filename).name,
                                            zf.read(info)))
        except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, ValueError) as exc:
            raise InvalidImageError(f"{f.name}: not a valid zip archive: {exc}") from exc
    return out


def split_telemetry(files: list[UploadedFile]) -> tuple[list[UploadedFile], list[UploadedFile]]:
    """(frames, telemetry files) by file name suffix."""
    frames = [f for f in files if not f.name.lower().endswith(TELEMETRY_SUFFIXES)]
    telemetry = [f for f in files if f.name.lower().endswith(TELEMETRY_SUFFIXES)]
    return frames, telemetry
