"""What is published: one frame's position, its accuracy and how it was placed.

A ``Position`` is a frozen value made from a smoothed ``TrackPoint`` (or from nothing, when the
flight has no position yet); the NMEA and MAVLink builders are pure functions of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from service.trajectory import Cov2, Source, TrackPoint

Quality = Literal["fix", "estimated", "none"]
"""``fix``: placed by the frame's own fix; ``estimated``: placed without one (odometry, the
motion model, the telemetry prior); ``none``: no position."""


@dataclass(frozen=True)
class Ellipse:
    """The 1-σ error ellipse of a horizontal position: semi-axes (m), the major axis'
    orientation (degrees clockwise from true north, [0, 180)), and the σ of latitude (north)
    and longitude (east) in metres."""

    major_m: float
    minor_m: float
    orientation_deg: float
    sigma_north_m: float
    sigma_east_m: float


def ellipse(cov_m2: Cov2) -> Ellipse:
    """The error ellipse of an east/north covariance (m²)."""
    ee, en, nn = cov_m2[0][0], 0.5 * (cov_m2[0][1] + cov_m2[1][0]), cov_m2[1][1]
    half_trace, diff = 0.5 * (ee + nn), 0.5 * (ee - nn)
    root = math.hypot(diff, en)
    major2, minor2 = half_trace + root, half_trace - root
    # the major axis' angle from east, counter-clockwise, is ½·atan2(2·en, ee − nn)
    from_east = 0.5 * math.degrees(math.atan2(2.0 * en, ee - nn))
    return Ellipse(math.sqrt(max(major2, 0.0)), math.sqrt(max(minor2, 0.0)),
                   (90.0 - from_east) % 180.0, math.sqrt(max(nn, 0.0)), math.sqrt(max(ee, 0.0)))


def _largest_sigma(cov: Cov2) -> float:
    return ellipse(cov).major_m


@dataclass(frozen=True)
class Position:
    """One frame's published position. ``t``: the frame's time (epoch seconds, UTC);
    ``source``: what placed it (``TrackPoint.source``), None without a position;
    ``velocity_mps``: (east, north); covariances east/north (m², (m/s)²). irfix has no
    altitude above mean sea level (it knows no terrain), so ``alt_msl_m`` is None unless a
    caller supplies one."""

    frame_id: str
    t: float
    lat: float | None = None
    lon: float | None = None
    source: Source | None = None
    velocity_mps: tuple[float, float] | None = None
    position_cov_m2: Cov2 | None = None
    velocity_cov: Cov2 | None = None
    alt_msl_m: float | None = None
    alt_sigma_m: float | None = None

    @classmethod
    def of_point(cls, p: TrackPoint) -> Position:
        return cls(p.frame_id, p.t, p.lat, p.lon, p.source, p.velocity_mps, p.position_cov_m2,
                   p.velocity_cov)

    @property
    def has_position(self) -> bool:
        return self.lat is not None and self.lon is not None

    @property
    def quality(self) -> Quality:
        if not self.has_position:
            return "none"
        return "fix" if self.source == "fix" else "estimated"

    @property
    def speed_mps(self) -> float | None:
        return None if self.velocity_mps is None else math.hypot(*self.velocity_mps)

    @property
    def course_deg(self) -> float | None:
        """Course over ground (degrees clockwise from true north); None without velocity."""
        if self.velocity_mps is None:
            return None
        east, north = self.velocity_mps
        return math.degrees(math.atan2(east, north)) % 360.0

    @property
    def speed_sigma_mps(self) -> float | None:
        """1-σ of the velocity along its least certain direction."""
        return None if self.velocity_cov is None else _largest_sigma(self.velocity_cov)

    @property
    def ellipse(self) -> Ellipse | None:
        return None if self.position_cov_m2 is None else ellipse(self.position_cov_m2)

    @property
    def sigma_m(self) -> float | None:
        """1-σ of the position along its least certain direction (the ellipse's semi-major)."""
        e = self.ellipse
        return None if e is None else e.major_m
