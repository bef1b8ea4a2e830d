"""Service settings (``pydantic-settings``; every field can be set as ``IRFIX_<NAME>``).

    IRFIX_CACHES='["/data/cache-a", "/data/cache-b"]'  IRFIX_MODEL=llfe-fast  irfix serve
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from models.registry import DEFAULT_MODEL
from models.rotation import rotation_hypotheses


class Settings(BaseSettings):
    """Everything the service needs to start; immutable once built."""

    model_config = SettingsConfigDict(env_prefix="IRFIX_", frozen=True, extra="ignore")

    caches: tuple[Path, ...] = Field(
        default=(), description="tile cache directories built by `irfix index` (one per reference)")
    model: str = Field(
        default=DEFAULT_MODEL,
        description="LLFE model name, .onnx path, or 'sift' (OpenCV baseline); must be the "
                    "extractor the caches were built with")
    db: Path = Field(default=Path("irfix-service.sqlite"),
                     description="SQLite database of flights, fixes and jobs (WAL mode)")
    database_url: SecretStr | None = Field(
        default=None,
        description="PostgreSQL database shared by service replicas instead of the SQLite "
                    "`db` (postgresql://USER[:PASSWORD]@HOST[:PORT]/DBNAME; psycopg 3, the "
                    "`postgres` extra; docs/DEPLOYMENT.md); unset: the SQLite file")
    job_lease_s: float = Field(
        default=30.0, gt=0,
        description="with database_url: a replica's lease on the job it runs (renewed every "
                    "third of it); a killed replica's job is taken over once it expires")
    threads: int = Field(default=0, ge=0, description="onnxruntime threads (0: all cores)")
    max_upload_bytes: int = Field(default=32 << 20, gt=0,
                                  description="largest accepted single frame upload")
    max_batch_bytes: int = Field(default=1 << 30, gt=0,
                                 description="largest accepted flight upload (all parts)")
    max_batch_frames: int = Field(default=5000, gt=0,
                                  description="most frames in one flight upload")
    max_frame_pixels: int = Field(default=40_000_000, gt=0, description="largest frame in pixels")
    default_prior_sigma_m: float = Field(
        default=60.0, gt=0, description="1-σ uncertainty of a prior given without one (m)")
    max_search_radius_m: float = Field(
        default=2000.0, gt=0, description="cap on the candidate-tile search radius (m)")
    max_candidate_tiles: int = Field(default=16, gt=0,
                                     description="most reference tiles matched per frame")
    frame_max_keypoints: int = Field(default=2048, gt=0, description="keypoints per frame")
    ransac_threshold_px: float = Field(default=3.0, gt=0,
                                       description="RANSAC inlier threshold in reference pixels")
    ransac_refit_px: float = Field(
        default=1.5, ge=0,
        description="after RANSAC, refit the homography by least squares on the matches within "
                    "this many reference pixels (kept when it lowers the truncated squared "
                    "error; 0: off)")
    min_inliers: int = Field(default=12, ge=4, description="fewer inliers: no_match")
    confident_inliers: int = Field(default=25, ge=4,
                                   description="fewer inliers: low_confidence")
    rotation_step_deg: int = Field(
        default=45, gt=0, le=360,
        description="frames without heading_deg are tried under rotations this far apart (the "
                    "90° multiples first, stopping at a clear match); the model tolerates about "
                    "±30° of residual rotation; must divide 360")
    max_unknown_scale: float = Field(
        default=2.0, ge=1.0, le=8.0,
        description="frames without altitude_m and hfov_deg are tried at scales √2 apart "
                    "within this factor of the reference GSD (1, 1/√2, √2, 1/2, 2 for 2; "
                    "1: none); the model tolerates about 1.5× of scale change")
    refine_passes: int = Field(
        default=1, ge=0, le=4,
        description="times the winning hypothesis' frame is warped onto the reference grid and "
                    "matched again (models.refine), each pass kept when it verifies at least "
                    "half as many inliers as the estimate before it, and none when the first "
                    "homography is within 5 % / 0.05 rad of a translation; 0: off; each pass "
                    "costs about one more extraction and match")
    dense: Literal["fallback", "only", "off"] = Field(
        default="fallback",
        description="dense registration of the frame in the window around the prior "
                    "(models.dense; needs altitude_m, hfov_deg and the indexed GeoTIFF): "
                    "fallback = when keypoints do not verify, only = instead of keypoints "
                    "(night thermal), off = never; its fixes are low_confidence")
    frame_budget_s: float = Field(
        default=5.0,
        description="time budget of one frame (s): its hypotheses run in order of likelihood "
                    "and none, nor the refinement or a dense rotation, starts unless it would "
                    "end within the budget, judged by the last step of its kind (the answer "
                    "says so in diagnostics.budget); an HTTP request waits at most twice this "
                    "for an inference slot, else 503 with Retry-After")
    concurrency: int = Field(default=1, gt=0, description="frames localized at the same time")
    max_queue: int = Field(
        default=16, ge=0,
        description="localize / flight-upload requests that may wait for a slot beyond "
                    "`concurrency`; more at once are refused with 429 and Retry-After")
    accel_sigma_mps2: float = Field(default=1.5, gt=0,
                                    description="the track's motion model: white-acceleration 1-σ "
                                                "(m/s²); turns are a manoeuvre component at 3×")
    job_poll_s: float = Field(default=0.5, gt=0, description="job worker idle poll period")
    api_keys: tuple[SecretStr, ...] = Field(
        default=(), description="API keys, a JSON list of 'NAME=KEY' or bare 'KEY' entries; when "
                                "any key is configured every endpoint but /health needs one")
    api_keys_file: Path | None = Field(
        default=None, description="file of API keys, one 'NAME=KEY' or 'KEY' a line (# comments)")
    metrics_public: bool = Field(
        default=False, description="serve /metrics without an API key even when keys are set")
    cors_origins: tuple[str, ...] = Field(
        default=(), description="origins allowed by CORS (JSON list); empty: CORS off")
    log_format: Literal["text", "json"] = Field(
        default="text", description="log lines: text, or JSON lines (one object a line)")
    nmea_listen: str | None = Field(
        default=None,
        description="HOST:PORT of a TCP server sending NMEA 0183 (GGA, RMC, VTG, GST) of each "
                    "new position of the streamed flight (docs/AUTOPILOT.md); unset: off")
    mavlink_out: str | None = Field(
        default=None,
        description="pymavlink connection string (e.g. udpout:127.0.0.1:14550) to send MAVLink "
                    "GPS_INPUT of each new position and a 1 Hz HEARTBEAT to; unset: off")
    mavlink_gps_id: int = Field(
        default=0, ge=0, le=255,
        description="GPS_INPUT's gps_id: the autopilot's GPS instance fed (0 = GPS1, 1 = GPS2)")
    stream_flight: str | None = Field(
        default=None, description="the flight whose positions NMEA and MAVLink carry (KEYNAME/ID "
                                  "when API keys are set); unset: the flight of the newest fix")

    @field_validator("frame_budget_s")
    @classmethod
    def _positive_budget(cls, v: float) -> float:
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"frame_budget_s must be a finite number of seconds > 0 (the time "
                             f"one frame may take), got {v}")
        return v

    @field_validator("nmea_listen")
    @classmethod
    def _host_port(cls, v: str | None) -> str | None:
        if v:
            from service.stream.nmea_server import parse_listen

            parse_listen(v)  # raises ValueError naming the value
        return v or None

    @field_validator("stream_flight")
    @classmethod
    def _flight_id(cls, v: str | None) -> str | None:
        from service.store import FLIGHT_ID, OWNER_SEP

        owner, sep, flight = (v or "").rpartition(OWNER_SEP)
        if v and not (FLIGHT_ID.fullmatch(flight) and (not sep or FLIGHT_ID.fullmatch(owner))):
            raise ValueError(f"stream_flight {v[:80]!r} must be a flight id (1–64 letters, "
                             "digits, '.', '_' or '-'), as KEYNAME/ID when API keys are set")
        return v or None

    @field_validator("rotation_step_deg")
    @classmethod
    def _divides_360(cls, v: int) -> int:
        rotation_hypotheses(v)  # the one rule: raises ValueError naming the step
        return v
