"""Response models (they document the API in ``openapi.yaml``)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from service.store import FLIGHT_ID
from service.trajectory import FORMATS

StatusField = Literal["ok", "low_confidence", "no_match", "out_of_coverage"]
#: JSON Schema of parameters the handlers validate themselves (friendlier messages than
#: FastAPI's), so that the spec still says what is accepted.
FLIGHT_ID_SCHEMA: dict[str, Any] = {"pattern": FLIGHT_ID.pattern}
FORMAT_SCHEMA: dict[str, Any] = {"enum": list(FORMATS)}


class Problem(BaseModel):
    """RFC 9457 problem details."""

    type: str = Field(examples=["urn:irfix:problem:invalid-parameter"])
    title: str
    status: int
    detail: str
    instance: str | None = None
    request_id: str | None = Field(None, description="the request's X-Request-ID (for logs)")


class FixOut(BaseModel):
    """One frame's localization. A frame of a flight also carries ``odometry`` (its step from
    the frame before) and, when its telemetry heading got one, ``heading_offset`` (``deg``;
    ``source`` "upload" for ``heading_offset_deg``, or "flight": measured on the flight's GNSS
    stretch, with ``sigma_deg``, ``steps``, ``baseline_m``)."""

    model_config = ConfigDict(extra="allow")

    frame_id: str
    flight_id: str | None = None
    t: float | None = Field(None, description="frame time, seconds since the epoch (UTC)")
    time: str | None = Field(None, description="frame time, ISO 8601 UTC")
    status: StatusField
    reason: str = Field("", description="why the fix is not 'ok' (empty when it is)")
    lat: float | None = Field(None, description="frame centre, WGS 84 latitude (deg)")
    lon: float | None = Field(None, description="frame centre, WGS 84 longitude (deg)")
    x: float | None = Field(None, description="frame centre, easting in `crs` (m)")
    y: float | None = Field(None, description="frame centre, northing in `crs` (m)")
    crs: str | None = Field(None, description="the reference's working CRS")
    reference: str | None = None
    homography: list[list[float]] | None = Field(
        None, description="3×3, frame pixel (corner origin) → reference map coordinates")
    homography_px: list[list[float]] | None = Field(
        None, description="3×3, frame pixel → reference working-frame pixel")
    footprint: list[list[float]] | None = Field(
        None, description="frame outline as a closed ring of [lon, lat]")
    heading_deg: float | None = Field(None, description="frame top edge, degrees from north")
    frame_gsd_m: float | None = None
    inliers: int = 0
    matches: int = 0
    inlier_ratio: float = 0.0
    rmse_px: float | None = Field(None, description="inlier reprojection RMSE, reference px")
    rmse_m: float | None = None
    covariance_m: list[list[float]] | None = Field(
        None, description="2×2 position covariance (east, north) in m²")
    sigma_m: float | None = Field(None, description="1-σ of the major axis of covariance_m")
    prior_distance_m: float | None = None
    diagnostics: dict[str, Any] = Field(default_factory=dict)
    timings_ms: dict[str, float] = Field(default_factory=dict)


class TrackPointOut(BaseModel):
    frame_id: str
    t: float
    time: str
    lat: float
    lon: float
    velocity_mps: list[float] = Field(description="[east, north] m/s")
    speed_mps: float
    course_deg: float
    sigma_m: float
    position_cov_m2: list[list[float]]
    velocity_cov: list[list[float]] = Field(description="2×2 (m/s)²")
    measured: bool = Field(description="this frame's fix was used")
    gated: bool = Field(description="this frame's fix was rejected: it disagrees with the flight")
    source: Literal["fix", "odometry", "prior", "predicted"] = Field(
        description="what placed the point: its own fix; the frame-to-frame odometry to its "
                    "neighbours; only its telemetry position; only the motion model")


class HeadingOffsetOut(BaseModel):
    deg: float = Field(description="degrees clockwise from the telemetry heading to the "
                                   "frame's top edge: upload the next flight with "
                                   "heading_offset_deg set to it")
    sigma_deg: float
    steps: int = Field(description="odometry steps with GNSS at both ends")
    baseline_m: float = Field(description="GNSS distance over those steps")


class TrajectoryOut(BaseModel):
    flight_id: str
    crs: str | None = Field(None, description="local metric frame the filter ran in")
    fixes: list[FixOut]
    track: list[TrackPointOut]
    heading_offset: HeadingOffsetOut | None = Field(
        None, description="the camera's heading offset that the flight's GNSS-grade "
                          "telemetry shows against its odometry (service.calibration); null "
                          "without 3 such steps over 30 m")


class JobOut(BaseModel):
    id: str
    flight_id: str
    state: Literal["queued", "running", "done", "failed"]
    total: int
    done: int
    progress: float = Field(description="done / total in [0, 1]")
    statuses: dict[str, int]
    created_utc: str
    updated_utc: str
    error: str | None = None
    defaults: dict[str, Any] = Field(default_factory=dict)


class JobAccepted(BaseModel):
    job_id: str
    flight_id: str
    frames: int
    status_url: str
    trajectory_url: str


class ReferenceOut(BaseModel):
    """A loaded reference (no server paths: its name is the cache directory's name)."""

    name: str
    crs: str
    gsd_m: float
    lonlat_bounds: list[float] = Field(description="[west, south, east, north]")
    tiles: int
    keypoints: int | None
    model: str
    model_sha256: str


class Health(BaseModel):
    status: Literal["ok"]
    uptime_s: float


class Ready(BaseModel):
    ready: bool
    model: str | None
    references: int
    jobs_running: str | None = None
