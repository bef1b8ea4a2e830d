"""NMEA 0183 sentences of a position: GGA, RMC, VTG and GST (pure functions).

Fix quality (docs/AUTOPILOT.md): a position placed by the frame's own fix is GGA quality 1
(a valid autonomous fix; RMC status ``A``, mode ``A``); one placed without a fix (odometry,
the motion model, the telemetry prior) is quality 6, estimated / dead reckoning (RMC ``V``,
mode ``E``); no position is quality 0 (RMC ``V``, mode ``N``, empty coordinates). Latitude and
longitude carry 5 decimals of minutes (≈ 2 cm); altitude, DOP and satellite fields are empty
(irfix has no altitude above sea level and no satellites); GST carries the 1-σ error ellipse
and the σ of latitude and longitude in metres.
"""

from __future__ import annotations

import math
from datetime import UTC, datetime

from service.stream.position import Position, Quality

TALKER = "GP"
"""The talker id: ``GP`` is the one every consumer accepts (gpsd, ArduPilot, chart plotters)."""
MINUTE_DECIMALS = 5
KNOTS_PER_MPS = 3600.0 / 1852.0
KMH_PER_MPS = 3.6
MIN_COURSE_SPEED_MPS = 0.5
"""Below this speed (or below twice its σ) the course is left empty: it is noise."""
GGA_QUALITY: dict[Quality, int] = {"fix": 1, "estimated": 6, "none": 0}
RMC_STATUS: dict[Quality, str] = {"fix": "A", "estimated": "V", "none": "V"}
MODE: dict[Quality, str] = {"fix": "A", "estimated": "E", "none": "N"}


def checksum(body: str) -> str:
    """The XOR of the characters between ``$`` and ``*``, two upper-case hex digits."""
    x = 0
    for ch in body.encode("ascii"):
        x ^= ch
    return f"{x:02X}"


def sentence(body: str) -> str:
    """``$BODY*CS`` with CR LF."""
    return f"${body}*{checksum(body)}\r\n"


def _angle(value: float, degree_digits: int, hemispheres: str) -> tuple[str, str]:
    scale = 10 ** MINUTE_DECIMALS
    total = round(abs(value) * 60.0 * scale)  # in units of the last minute digit: no 60.0 minutes
    degrees, minutes = divmod(total, 60 * scale)
    whole, frac = divmod(minutes, scale)
    text = f"{degrees:0{degree_digits}d}{whole:02d}.{frac:0{MINUTE_DECIMALS}d}"
    return text, hemispheres[0] if value >= 0 or total == 0 else hemispheres[1]


def latitude(lat: float) -> tuple[str, str]:
    """``ddmm.mmmmm`` and ``N``/``S``."""
    if not -90.0 <= lat <= 90.0:
        raise ValueError(f"latitude {lat} is outside [-90, 90]")
    return _angle(lat, 2, "NS")


def longitude(lon: float) -> tuple[str, str]:
    """``dddmm.mmmmm`` and ``E``/``W`` (of the longitude wrapped to [-180, 180])."""
    if not math.isfinite(lon):
        raise ValueError(f"longitude {lon} is not finite")
    wrapped = (lon + 180.0) % 360.0 - 180.0
    if wrapped == -180.0 and lon > 0:
        wrapped = 180.0
    return _angle(wrapped, 3, "EW")


def _utc(t: float) -> datetime:
    """The time rounded to centiseconds (as the sentences give it), so that time and date
    agree when rounding carries over midnight."""
    return datetime.fromtimestamp(round(t * 100) / 100, UTC)


def utc_time(t: float) -> str:
    """``hhmmss.ss`` of epoch seconds ``t``."""
    d = _utc(t)
    return f"{d:%H%M%S}.{d.microsecond // 10000:02d}"


def utc_date(t: float) -> str:
    """``ddmmyy`` of epoch seconds ``t``."""
    return f"{_utc(t):%d%m%y}"


def _num(value: float | None, decimals: int) -> str:
    return "" if value is None or not math.isfinite(value) else f"{value:.{decimals}f}"


def _coordinates(p: Position) -> list[str]:
    if p.lat is None or p.lon is None:
        return ["", "", "", ""]
    return [*latitude(p.lat), *longitude(p.lon)]


def course_of(p: Position) -> float | None:
    """The course over ground to send: None without velocity or when the speed does not stand
    out from its noise."""
    speed, course, sigma = p.speed_mps, p.course_deg, p.speed_sigma_mps
    if speed is None or course is None:
        return None
    if speed < max(MIN_COURSE_SPEED_MPS, 2.0 * (sigma or 0.0)):
        return None
    return course


def _speed(p: Position, factor: float) -> float | None:
    return None if p.speed_mps is None or not p.has_position else p.speed_mps * factor


def gga(p: Position) -> str:
    alt = _num(p.alt_msl_m, 1) if p.has_position else ""
    fields = [f"{TALKER}GGA", utc_time(p.t), *_coordinates(p), str(GGA_QUALITY[p.quality]),
              "", "", alt, "M" if alt else "", "", "", "", ""]
    return sentence(",".join(fields))


def rmc(p: Position) -> str:
    course = course_of(p) if p.has_position else None
    fields = [f"{TALKER}RMC", utc_time(p.t), RMC_STATUS[p.quality], *_coordinates(p),
              _num(_speed(p, KNOTS_PER_MPS), 2), _num(course, 1), utc_date(p.t), "", "",
              MODE[p.quality]]
    return sentence(",".join(fields))


def vtg(p: Position) -> str:
    course = course_of(p) if p.has_position else None
    fields = [f"{TALKER}VTG", _num(course, 1), "T", "", "M", _num(_speed(p, KNOTS_PER_MPS), 2),
              "N", _num(_speed(p, KMH_PER_MPS), 2), "K", MODE[p.quality]]
    return sentence(",".join(fields))


def gst(p: Position) -> str:
    """The accuracy sentence (empty accuracy fields without a position or a covariance)."""
    e = p.ellipse if p.has_position else None
    accuracy = (["", "", "", "", "", ""] if e is None else
                [_num(e.major_m, 2), _num(e.minor_m, 2), _num(e.orientation_deg, 1),
                 _num(e.sigma_north_m, 2), _num(e.sigma_east_m, 2)])
    alt_sigma = _num(p.alt_sigma_m, 2) if p.has_position and p.alt_msl_m is not None else ""
    fields = [f"{TALKER}GST", utc_time(p.t), "", *accuracy[:5], alt_sigma]
    return sentence(",".join(fields))


def sentences(p: Position) -> list[str]:
    """The sentences of one position (one epoch): GGA, RMC, VTG, GST. Every epoch ends with
    the same sentence, GST, which always carries the time: gpsd takes the last sentence of a
    cycle as its end and reports the epoch there."""
    return [gga(p), rmc(p), vtg(p), gst(p)]
