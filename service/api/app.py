"""The FastAPI application: ``create_app(settings)``.

Blocking handlers are plain ``def`` (FastAPI runs them in its thread pool); errors become
RFC 9457 ``application/problem+json`` through ``service.errors.HTTP_STATUS``.
"""

from __future__ import annotations

import logging
import math
import time
import uuid
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Annotated, Any, cast

from fastapi import Depends, FastAPI, File, Form, Header, Path, Query, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response, StreamingResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Receive, Scope, Send

from models.errors import ModelError
from service.api import events as sse
from service.api.context import ServiceContext
from service.api.limits import RESPONSE_429, Admission, AdmissionLimit
from service.api.observability import REQUEST_ID_HEADER, current_request_id, install_observability
from service.api.schemas import (
    FLIGHT_ID_SCHEMA,
    FORMAT_SCHEMA,
    FixOut,
    Health,
    JobAccepted,
    JobOut,
    Problem,
    ReferenceOut,
    TrajectoryOut,
)
from service.api.security import current_owner, install_security
from service.api.uploads import (
    TelemetryRow,
    UploadedFile,
    check_flight_id,
    check_name,
    check_prior_fields,
    expand_archives,
    name_timestamp,
    parse_telemetry,
    parse_timestamp,
    require_form,
    split_telemetry,
)
from service.api.viewer import install_viewer
from service.calibration import heading_offset
from service.engine import Prior
from service.errors import (
    FrameExistsError,
    InvalidImageError,
    InvalidParameterError,
    OutOfCoverageError,
    PayloadTooLargeError,
    ServiceError,
    UnknownFlightError,
    UnknownJobError,
    http_status,
    problem_headers,
    problem_type,
)
from service.imageio import decode_image
from service.sequence import resolve_prior, with_heading_offset
from service.settings import Settings
from service.store import NewFrame, PendingFrame, ServiceStore, scoped, unscoped
from service.trajectory import (
    FORMATS,
    LAYERS,
    Layer,
    flight_track,
    observations,
    point_dict,
    to_csv,
    to_geojson,
    to_gpx,
)
from tiles.errors import TilesError

FLIGHT_HELP = ("record the fix in this flight; the flight's frames run as a sequence "
               "(odometry from the frame before, the track narrowing the search)")
PITCH_HELP = ("camera tilt off nadir toward the frame's top edge (deg; 0 = straight down); with "
              "hfov_deg the frame is rectified to a nadir view")
ROLL_HELP = "camera tilt off nadir toward the frame's right edge (deg; 0 = straight down)"
HEADING_OFFSET_HELP = ("the camera's boresight: degrees clockwise from the telemetry heading to "
                       "the frame's top edge, added to every frame's heading_deg (a flight "
                       "with GNSS shows it: GET /trajectory's heading_offset)")

log = logging.getLogger(__name__)

PROBLEM_JSON = "application/problem+json"
FORM_SLACK_BYTES = 1 << 20
ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": Problem, "description": text,
           "content": {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}}}
    for code, text in ((404, "unknown flight or job"), (413, "upload over the size limit"),
                       (400, "malformed multipart body, or a form field over 1 MiB"),
                       (415, "not multipart/form-data, not an image, or a corrupt one"),
                       (422, "invalid field, or a prior outside every reference"),
                       (503, "model or references not loaded, or no inference slot came "
                             "free within two frame budgets (Retry-After)"))
}
ERRORS[429] = RESPONSE_429
ERRORS[409] = {**ERRORS[404], "description": "a frame id already in the flight (send "
                                             "replace=true)"}


def problem(status: int, title: str, detail: str, type_: str, instance: str,
            headers: dict[str, str] | None = None) -> JSONResponse:
    rid = current_request_id()
    extra = {**(headers or {}), **({REQUEST_ID_HEADER: rid} if rid else {})}
    return JSONResponse({"type": type_, "title": title, "status": status, "detail": detail,
                         "instance": instance, "request_id": rid}, status_code=status,
                        media_type=PROBLEM_JSON, headers=extra or None)


class BodyLimit:
    """Refuse a request whose declared body is over the route's limit before reading it."""

    def __init__(self, app: ASGIApp, limit_for: Callable[[str], int]) -> None:
        self.app = app
        self.limit_for = limit_for

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            headers = dict(scope.get("headers") or [])
            length = headers.get(b"content-length")
            limit = self.limit_for(scope["path"])
            if length is not None and length.isdigit() and int(length) > limit:
                resp = problem(413, "Payload too large",
                               f"request body of {int(length)} bytes is over the limit of "
                               f"{limit} bytes", "urn:irfix:problem:payload-too-large",
                               scope["path"])
                await resp(scope, receive, send)
                return
        await self.app(scope, receive, send)


def _read_upload(upload: UploadFile, limit: int, what: str) -> bytes:
    name = upload.filename or what
    if upload.size is not None and upload.size > limit:
        raise PayloadTooLargeError(f"{name}: {upload.size} bytes is over the limit of "
                                   f"{limit} bytes")
    data = upload.file.read(limit + 1)
    if len(data) > limit:
        raise PayloadTooLargeError(f"{name}: over the limit of {limit} bytes")
    return data


def _finite(name: str, value: float | None) -> float | None:
    if value is not None and not math.isfinite(value):
        raise InvalidParameterError(f"{name} must be a finite number, got {value}")
    return value


def create_app(settings: Settings | None = None, *, extractor: Any = None) -> FastAPI:
    """The service app. ``extractor`` overrides ``settings.model`` (tests, benchmarks)."""
    settings = settings or Settings()
    ctx = ServiceContext(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        ctx.open(extractor)
        try:
            yield
        finally:
            ctx.close()

    app = FastAPI(
        title="irfix localization service",
        version="0.1.0",
        summary="Where is this UAV infrared frame? LLFE features against a satellite reference.",
        lifespan=lifespan,
        docs_url=None, redoc_url=None,  # served offline by install_viewer
        responses={500: {"model": Problem, "description": "server error", "content": {
            PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}}}},
    )
    app.state.ctx = ctx

    def limit_for(path: str) -> int:
        if path.startswith("/flights/"):
            return settings.max_batch_bytes + FORM_SLACK_BYTES
        return settings.max_upload_bytes + FORM_SLACK_BYTES

    app.add_middleware(BodyLimit, limit_for=limit_for)
    app.state.admission = Admission(settings.concurrency, settings.max_queue)
    app.add_middleware(AdmissionLimit, admission=app.state.admission)  # 429 when overloaded
    install_security(app, settings)  # API keys, CORS: outside the limits above
    install_observability(app, settings, ctx)  # request id, logs, /metrics: outermost

    async def on_error(request: Request, exc: Exception) -> JSONResponse:
        status, title = http_status(exc)
        ours = isinstance(exc, ServiceError | TilesError | ModelError)
        if status >= 500:
            log.error("%s %s: %s", request.method, request.url.path, exc, exc_info=not ours)
        # our own errors carry messages written for the client; anything else may carry
        # library internals (paths, source lines), which stay in the server log
        detail = (str(exc) or title) if ours else "unexpected server error (see the server log)"
        return problem(status, title, detail, problem_type(exc), request.url.path,
                       problem_headers(exc))

    for base in (ServiceError, TilesError, ModelError, Exception):
        app.add_exception_handler(base, on_error)

    @app.exception_handler(RequestValidationError)
    async def on_validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err.get("loc", ()) if p not in ("body", "query",
                                                                             "path", "form"))
            parts.append(f"{loc or 'request'}: {err.get('msg', 'invalid')}")
        return problem(422, "Invalid parameter", "; ".join(parts),
                       "urn:irfix:problem:invalid-parameter", request.url.path)

    @app.exception_handler(StarletteHTTPException)
    async def on_http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return problem(exc.status_code, str(exc.detail), f"{request.method} "
                       f"{request.url.path}: {exc.detail}", "about:blank", request.url.path,
                       dict(exc.headers or {}))  # 405: Allow

    # --- health --------------------------------------------------------------------------

    @app.get("/health", response_model=Health, tags=["service"])
    def health() -> dict[str, Any]:
        """Liveness: the process answers."""
        return {"status": "ok", "uptime_s": round(time.time() - ctx.started, 1)}

    @app.get("/ready", tags=["service"], responses={503: ERRORS[503]})
    def ready() -> JSONResponse:
        """Readiness: model loaded, reference caches open, job runner alive."""
        ok, why = ctx.ready
        body = {"ready": ok, "model": None if ctx.extractor is None else ctx.extractor.name,
                "references": len(ctx.references),
                "jobs_running": _own_job(ctx, None if ctx.runner is None else ctx.runner.current)}
        if ok:
            return JSONResponse(body)
        return problem(503, "Service not ready", why, "urn:irfix:problem:not-ready", "/ready")

    @app.get("/references", response_model=list[ReferenceOut], tags=["service"])
    def references() -> list[dict[str, Any]]:
        """The loaded reference caches."""
        out = []
        for ref in ctx.references:
            m = ref.store.manifest
            f = m.grid.frame
            out.append({"name": ref.name, "crs": f.crs,
                        "gsd_m": f.gsd_m, "lonlat_bounds": list(m.lonlat_bounds),
                        "tiles": len(m.grid),
                        "keypoints": None if m.stats is None else m.stats.keypoints,
                        "model": m.model.name, "model_sha256": m.model.sha256})
        return out

    # --- localize ------------------------------------------------------------------------

    @app.post("/localize", response_model=FixOut, response_model_exclude_none=False,
              tags=["localize"], dependencies=[Depends(require_form)],
              responses={k: ERRORS[k] for k in (400, 409, 413, 415, 422, 429, 503)})
    def localize_frame(
        frame: Annotated[UploadFile, File(description="IR frame: PNG/TIFF (8/16-bit), JPEG, "
                                                      "DJI R-JPEG")],
        lat: Annotated[float, Form(description="prior latitude (deg, WGS 84)")],
        lon: Annotated[float, Form(description="prior longitude (deg, WGS 84)")],
        prior_sigma_m: Annotated[float | None, Form(description="1-σ of the prior (m)")] = None,
        altitude_m: Annotated[float | None, Form(description="height above ground (m)")] = None,
        heading_deg: Annotated[float | None, Form(description="frame top edge heading, deg "
                                                              "clockwise from north")] = None,
        hfov_deg: Annotated[float | None, Form(description="horizontal field of view")] = None,
        pitch_deg: Annotated[float | None, Form(description=PITCH_HELP)] = None,
        roll_deg: Annotated[float | None, Form(description=ROLL_HELP)] = None,
        heading_offset_deg: Annotated[float | None, Form(description=HEADING_OFFSET_HELP)]
        = None,
        flight_id: Annotated[str | None, Form(description=FLIGHT_HELP,
                                              json_schema_extra=FLIGHT_ID_SCHEMA)]
        = None,
        timestamp: Annotated[str | None, Form(description="ISO 8601 or epoch seconds")] = None,
        frame_id: Annotated[str | None, Form(description="id of the frame in its flight")]
        = None,
        replace: Annotated[bool, Form(description="replace the flight's fix of the same "
                                                  "frame_id (else 409)")] = False,
    ) -> dict[str, Any]:
        """Localize one frame near a prior position."""
        _, store = ctx.require_ready()
        fields = {"lat": _finite("lat", lat), "lon": _finite("lon", lon),
                  "prior_sigma_m": _finite("prior_sigma_m", prior_sigma_m),
                  "altitude_m": _finite("altitude_m", altitude_m),
                  "heading_deg": _finite("heading_deg", heading_deg),
                  "hfov_deg": _finite("hfov_deg", hfov_deg),
                  "pitch_deg": _finite("pitch_deg", pitch_deg),
                  "roll_deg": _finite("roll_deg", roll_deg)}
        offset = {"heading_offset_deg": _finite("heading_offset_deg", heading_offset_deg)} \
            if heading_offset_deg is not None else {}
        check_prior_fields({**fields, **offset}, "request")
        owner = current_owner()
        if flight_id is not None:
            check_flight_id(flight_id)
        if frame_id is not None:
            check_name(frame_id, "frame_id")
            if flight_id is not None and not replace:
                _check_new_frames(store, flight_id, scoped(flight_id, owner), [frame_id])
        t = parse_timestamp(timestamp, "timestamp") if timestamp else time.time()
        data = _read_upload(frame, settings.max_upload_bytes, "frame")
        name = check_name(frame.filename or "frame", "frame file name")
        heading = with_heading_offset({"heading_deg": heading_deg}, offset)["heading_deg"]
        prior = Prior(lat, lon, prior_sigma_m, altitude_m, heading, hfov_deg,
                      pitch_deg=pitch_deg, roll_deg=roll_deg)
        if not ctx.covered(prior):
            raise OutOfCoverageError(f"prior ({lat:.6f}, {lon:.6f}) is outside every loaded "
                                     "reference (see GET /references)")
        fid = frame_id or f"{name}-{uuid.uuid4().hex[:8]}"
        if flight_id is None:
            return ctx.localize_bytes(data, name, prior, {"frame_id": fid, "t": t,
                                                          "flight_id": flight_id})
        frame_in = PendingFrame(0, fid, t, fields, data)
        return ctx.localize_in_flight(scoped(flight_id, owner), frame_in, name,
                                      {"flight_id": flight_id}, owner, defaults=offset)

    # --- flights -------------------------------------------------------------------------

    @app.get("/trajectory/{flight}", tags=["flights"], response_model=TrajectoryOut,
             responses={404: ERRORS[404], 422: ERRORS[422], 200: {"content": {
                 "application/geo+json": {}, "application/gpx+xml": {}, "text/csv": {}}}})
    def trajectory(flight: Annotated[str, Path(description="flight id",
                                               json_schema_extra=FLIGHT_ID_SCHEMA)],
                   format: Annotated[str, Query(description="json, geojson, gpx or csv",
                                                json_schema_extra=FORMAT_SCHEMA)]
                   = "json",
                   layer: Annotated[str, Query(
                       description="geojson only: track (the smoothed LineString), points "
                                   "(a Point per track point) or fixes (a Point per raw fix)",
                       json_schema_extra={"enum": list(LAYERS)})] = "track",
                   ) -> Response:
        """A flight's fixes in timestamp order and the smoothed track (position, velocity,
        covariance)."""
        check_flight_id(flight)
        store = ctx.store
        owner = current_owner()
        if store is None or not store.flight_exists(scoped(flight, owner), owner):
            raise UnknownFlightError(f"no flight {flight[:80]!r}")
        if format not in FORMATS:
            raise InvalidParameterError(f"format {format[:20]!r} is not one of "
                                        f"{', '.join(FORMATS)}")
        if layer not in LAYERS:
            raise InvalidParameterError(f"layer {layer[:20]!r} is not one of "
                                        f"{', '.join(LAYERS)}")
        fixes = store.fixes(scoped(flight, owner))
        track = flight_track(fixes, settings.accel_sigma_mps2)
        if format == "geojson":
            return JSONResponse(to_geojson(track, fixes, cast(Layer, layer)),
                                media_type="application/geo+json")
        if format == "gpx":
            return Response(to_gpx(track, flight), media_type="application/gpx+xml")
        if format == "csv":
            return PlainTextResponse(to_csv(track, fixes), media_type="text/csv")
        return JSONResponse({"flight_id": flight, "crs": track.crs, "fixes": fixes,
                             "track": [point_dict(p) for p in track.points],
                             "heading_offset": heading_offset(fixes)})

    @app.get("/flights/{flight}/events", tags=["flights"],
             responses={404: ERRORS[404], 422: ERRORS[422], 200: {
                 "description": "Server-Sent Events: `fix` (a stored fix, as in "
                                "GET /trajectory) and `progress` (a job step); `id` is the "
                                "event's sequence number",
                 "content": {"text/event-stream": {"schema": {"type": "string"}}}}})
    async def flight_events(
        request: Request,
        flight: Annotated[str, Path(description="flight id",
                                    json_schema_extra=FLIGHT_ID_SCHEMA)],
        last_event_id: Annotated[str | None, Header(
            description="resume after this event id (EventSource sends it on reconnect)")]
        = None,
        after: Annotated[int | None, Query(ge=0, description="resume after this event id "
                                                             "(when no Last-Event-ID)")]
        = None,
    ) -> StreamingResponse:
        """The flight's events from the start (or after the given id), then live ones as
        they are stored."""
        check_flight_id(flight)
        start = sse.parse_last_event_id(last_event_id, after)
        store, owner = ctx.store, current_owner()
        if store is None or not store.flight_exists(scoped(flight, owner), owner):
            raise UnknownFlightError(f"no flight {flight[:80]!r}")
        server = request.app.state

        def stopped() -> bool:
            return bool(getattr(getattr(server, "server", None), "should_exit", False))

        return StreamingResponse(
            sse.stream(store, scoped(flight, owner), start, stopped, request.is_disconnected),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})

    @app.post("/flights/{flight}/frames", status_code=202, response_model=JobAccepted,
              tags=["flights"], dependencies=[Depends(require_form)],
              responses={k: ERRORS[k] for k in (400, 409, 413, 415, 422, 429, 503)})
    def upload_flight(
        flight: Annotated[str, Path(description="flight id (created if new)",
                                    json_schema_extra=FLIGHT_ID_SCHEMA)],
        files: Annotated[list[UploadFile], File(description="frames, zip archives of frames, "
                                                            "telemetry .csv/.json")] = [],  # noqa: B006
        telemetry: Annotated[UploadFile | None, File(description="telemetry CSV or JSON: file, "
                                                                 "timestamp, lat, lon, …")]
        = None,
        lat: Annotated[float | None, Form(description="default prior latitude")] = None,
        lon: Annotated[float | None, Form(description="default prior longitude")] = None,
        prior_sigma_m: Annotated[float | None, Form()] = None,
        altitude_m: Annotated[float | None, Form()] = None,
        heading_deg: Annotated[float | None, Form()] = None,
        hfov_deg: Annotated[float | None, Form()] = None,
        pitch_deg: Annotated[float | None, Form(description=PITCH_HELP)] = None,
        roll_deg: Annotated[float | None, Form(description=ROLL_HELP)] = None,
        heading_offset_deg: Annotated[float | None, Form(description=HEADING_OFFSET_HELP)]
        = None,
        replace: Annotated[bool, Form(description="replace fixes of frame ids the flight "
                                                  "already has (else 409)")] = False,
    ) -> dict[str, Any]:
        """Upload a whole flight; frames are localized in the background in timestamp order
        (202 + a job id; poll ``GET /jobs/{id}``)."""
        _, store = ctx.require_ready()
        check_flight_id(flight)
        owner = current_owner()
        stored = scoped(flight, owner)
        defaults = {k: _finite(k, v) for k, v in (
            ("lat", lat), ("lon", lon), ("prior_sigma_m", prior_sigma_m),
            ("altitude_m", altitude_m), ("heading_deg", heading_deg), ("hfov_deg", hfov_deg),
            ("pitch_deg", pitch_deg), ("roll_deg", roll_deg),
            ("heading_offset_deg", heading_offset_deg))
            if v is not None}
        if ("lat" in defaults) != ("lon" in defaults):
            raise InvalidParameterError("give both lat and lon, or neither")
        check_prior_fields(defaults, "request")
        budget = settings.max_batch_bytes
        uploads: list[UploadedFile] = []
        for up in [*files, *([telemetry] if telemetry is not None else [])]:
            data = _read_upload(up, budget, "file")
            budget -= len(data)
            uploads.append(UploadedFile(up.filename or f"file{len(uploads)}", data))
        everything = expand_archives(uploads, settings.max_batch_bytes,
                                     max_member_bytes=settings.max_upload_bytes,
                                     max_members=settings.max_batch_frames + 16)
        frames, tele_files = split_telemetry(everything)
        if not frames:
            raise InvalidParameterError("no frame in the upload (send files=@frame.png … or a "
                                        "zip)")
        if len(frames) > settings.max_batch_frames:
            raise PayloadTooLargeError(f"{len(frames)} frames, more than "
                                       f"{settings.max_batch_frames}")
        rows: dict[str, TelemetryRow] = {}
        for tf in tele_files:
            rows.update(parse_telemetry(tf.name, tf.data))
        batch = _batch(frames, rows, defaults, settings.max_frame_pixels)
        if not replace:
            _check_new_frames(store, flight, stored, [f.frame_id for f in batch])
        first = batch[0]
        history = observations(store.recent_fixes(stored, first.t))
        prior, why = resolve_prior(first.prior, defaults, history, first.t,
                                   settings.accel_sigma_mps2)
        if prior is None:
            raise InvalidParameterError(f"{first.frame_id}: {why} (give lat/lon fields or a "
                                        "telemetry file)")
        explicit = [f.prior for f in batch if f.prior and "lat" in f.prior]
        candidates = [Prior(p["lat"], p["lon"], p.get("prior_sigma_m")) for p in explicit]
        if not candidates:
            candidates = [prior]
        if not any(ctx.covered(p) for p in candidates):
            raise OutOfCoverageError(f"flight {flight!r}: the priors are outside every loaded "
                                     "reference (see GET /references)")
        job_id = uuid.uuid4().hex
        store.create_job(job_id, stored, batch, defaults, owner=owner)
        assert ctx.runner is not None
        ctx.runner.submit(job_id)
        return {"job_id": job_id, "flight_id": flight, "frames": len(batch),
                "status_url": f"/jobs/{job_id}", "trajectory_url": f"/trajectory/{flight}"}

    @app.get("/jobs/{job_id}", response_model=JobOut, tags=["flights"],
             responses={404: ERRORS[404], 422: ERRORS[422]})
    def job(job_id: Annotated[str, Path(description="job id from the upload")]
            ) -> dict[str, Any]:
        """Progress of a flight upload."""
        found = None if ctx.store is None else ctx.store.job(job_id, current_owner())
        if found is None:
            raise UnknownJobError(f"no job {job_id[:80]!r}")
        return {**found, "flight_id": unscoped(found["flight_id"])}

    install_viewer(app, ctx)  # /, /viewer, /tiles, /login, offline /docs and /redoc
    return app


def _own_job(ctx: ServiceContext, job_id: str | None) -> str | None:
    """``job_id`` if the caller may see it (another API key's job id is not shown)."""
    owner = current_owner()
    if job_id is None or owner is None or ctx.store is None:
        return job_id
    return job_id if ctx.store.job(job_id, owner) is not None else None


def _check_new_frames(store: ServiceStore, flight: str, stored: str, frame_ids: list[str]) -> None:
    """409 when the flight (stored as ``stored``) already has any of these frame ids (nothing
    is stored)."""
    taken = store.existing_frames(stored, frame_ids)
    if taken:
        more = f" and {len(taken) - 3} more" if len(taken) > 3 else ""
        raise FrameExistsError(f"flight {flight!r} already has frame(s) "
                               f"{', '.join(repr(t[:80]) for t in taken[:3])}{more}: send "
                               "replace=true to replace their fixes")


def _batch(frames: list[UploadedFile], rows: dict[str, TelemetryRow],
           defaults: dict[str, Any], max_pixels: int) -> list[NewFrame]:
    """Validate every frame (decodable, unique name) and give it a time and a prior."""
    seen: set[str] = set()
    out = []
    now = time.time()
    for i, f in enumerate(frames):
        if f.name in seen:
            raise InvalidParameterError(f"{f.name}: two frames have this name")
        seen.add(f.name)
        decode_image(f.data, f.name, max_pixels=max_pixels)  # 415 naming the file if corrupt
        row = rows.get(f.name) or rows.get(f.name.rsplit(".", 1)[0])
        t = row.timestamp if row is not None and row.timestamp is not None else None
        if t is None:
            t = name_timestamp(f.name)
        if t is None:
            t = now + i  # no time anywhere: upload order, 1 s apart
        prior = dict(row.prior) if row is not None and row.prior else None
        out.append(NewFrame(f.name, float(t), prior, f.data))
    unknown = set(rows) - seen - {n.rsplit(".", 1)[0] for n in seen}
    if unknown and len(unknown) == len(rows):
        raise InvalidParameterError(f"telemetry names no uploaded frame (e.g. "
                                    f"{sorted(unknown)[0]!r})")
    return sorted(out, key=lambda f: (f.t, f.frame_id))


__all__ = ["InvalidImageError", "create_app"]
