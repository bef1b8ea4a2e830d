"""Exceptions raised by the ``service`` package (one flat hierarchy) and the ONE table that maps
them — and the ``tiles`` / ``models`` errors that reach the service — to HTTP status codes.

A frame that cannot be localized is *not* an error (it is a ``Fix`` with a status); these are
for bad input, unknown resources and an unusable server configuration.
"""

from __future__ import annotations

from models.errors import ImageInputError, ModelError, ModelIntegrityError, ModelNotFoundError
from tiles.errors import (
    CacheError,
    IncompleteCacheError,
    StaleCacheError,
    TilesError,
)


class ServiceError(Exception):
    """Base class of every error raised by ``service``."""


class InvalidImageError(ServiceError):
    """An uploaded frame is not an image, is corrupt, or has an unusable shape."""


class UnsupportedMediaTypeError(ServiceError):
    """The request body is not of the content type the endpoint takes (multipart/form-data)."""


class PayloadTooLargeError(ServiceError):
    """An upload is over the configured size limit."""


class InvalidParameterError(ServiceError):
    """A request field is out of range or malformed (lat/lon, sigma, timestamp, telemetry)."""


class OutOfCoverageError(ServiceError):
    """The prior position lies outside every loaded reference."""


class UnknownFlightError(ServiceError):
    """No flight of that id exists."""


class UnknownJobError(ServiceError):
    """No job of that id exists."""


class NoMapTileError(ServiceError):
    """A map tile outside every loaded reference (or none of their GeoTIFFs is readable)."""


class FrameExistsError(ServiceError):
    """A frame id is already in the flight (409 unless the request says ``replace=true``)."""


class CrossSiteRequestError(ServiceError):
    """A browser form post sent from another site's page (the sign-in form)."""


class UnauthorizedError(ServiceError):
    """No API key, or an unknown one, on a server that requires keys."""


class AuthRateLimitedError(ServiceError):
    """Too many failed key checks from one client address (429; retry after
    ``retry_after_s``)."""

    def __init__(self, message: str = "", retry_after_s: int = 1) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class NotReadyError(ServiceError):
    """The model or the reference caches are not loaded (yet)."""


class ConfigurationError(ServiceError):
    """The server settings are unusable (no cache, bad database path, model/cache mismatch)."""


class StoreError(ServiceError):
    """The service database cannot be opened or written."""


class OverloadedError(ServiceError):
    """Every inference slot is busy and the wait queue is full (429 with Retry-After)."""


class BusyError(ServiceError):
    """No inference slot came free within the bounded wait of an HTTP request (503; retry
    after ``retry_after_s``)."""

    def __init__(self, message: str, retry_after_s: int) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


# The one table: exception class → (HTTP status, problem title). Looked up along the MRO, so
# subclasses inherit their base's entry unless they have their own.
HTTP_STATUS: dict[type[Exception], tuple[int, str]] = {
    InvalidImageError: (415, "Unsupported or corrupt image"),
    UnsupportedMediaTypeError: (415, "Unsupported media type"),
    ImageInputError: (415, "Unsupported or corrupt image"),
    PayloadTooLargeError: (413, "Payload too large"),
    InvalidParameterError: (422, "Invalid parameter"),
    OutOfCoverageError: (422, "Prior outside every reference"),
    UnknownFlightError: (404, "Unknown flight"),
    UnknownJobError: (404, "Unknown job"),
    NoMapTileError: (404, "No map tile"),
    FrameExistsError: (409, "Frame already in the flight"),
    UnauthorizedError: (401, "Unauthorized"),
    CrossSiteRequestError: (403, "Cross-site request refused"),
    AuthRateLimitedError: (429, "Too many failed API key checks"),
    NotReadyError: (503, "Service not ready"),
    OverloadedError: (429, "Too many requests"),
    BusyError: (503, "Service busy"),
    ConfigurationError: (500, "Server configuration error"),
    StoreError: (500, "Storage error"),
    IncompleteCacheError: (503, "Reference cache incomplete"),
    StaleCacheError: (500, "Reference cache is stale"),
    CacheError: (500, "Reference cache error"),
    TilesError: (500, "Reference error"),
    ModelNotFoundError: (500, "Model not found"),
    ModelIntegrityError: (500, "Model integrity error"),
    ModelError: (500, "Model error"),
    ServiceError: (500, "Service error"),
}


def http_status(exc: BaseException) -> tuple[int, str]:
    """(status, title) of an exception from the table (500 for anything unknown)."""
    for cls in type(exc).__mro__:
        if cls in HTTP_STATUS:
            return HTTP_STATUS[cls]
    return 500, "Internal server error"


def problem_headers(exc: BaseException) -> dict[str, str]:
    """Extra response headers of a problem document: ``Retry-After`` for errors that say when
    to come back (``retry_after_s``)."""
    retry = getattr(exc, "retry_after_s", None)
    return {"Retry-After": str(retry)} if isinstance(retry, int) else {}


def problem_type(exc: BaseException) -> str:
    """Stable ``type`` URI of a problem document, from the exception class name."""
    name = type(exc).__name__.removesuffix("Error")
    slug = "".join("-" + c.lower() if c.isupper() else c for c in name).lstrip("-")
    return f"urn:irfix:problem:{slug}"
