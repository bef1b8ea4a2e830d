"""Access control: optional API keys, per-key ownership of flights and jobs, CORS.

Keys come from ``IRFIX_API_KEYS`` (a JSON list of ``NAME=KEY`` or bare ``KEY`` entries) and/or
``IRFIX_API_KEYS_FILE`` (one entry a line, ``#`` comments). With no key configured the API is
open (single tenant). With keys, every request but ``GET /health`` (and ``/metrics`` when
``metrics_public``) must send one as ``X-API-Key: KEY`` or ``Authorization: Bearer KEY``;
otherwise 401 problem+json with ``WWW-Authenticate``. A browser, which cannot add a header
to a page, an ``<img>`` tile or an ``EventSource``, signs in once at ``/login`` instead: the
``irfix_session`` cookie it gets is accepted on GET and HEAD requests only (docs/VIEWER.md).

* A key is compared as its SHA-256 digest with ``hmac.compare_digest`` against *every*
  configured key (no early exit, equal-length inputs), and only digests are kept in memory.
* Neither the key nor its digest is ever logged: a key is known by its *name* — the ``NAME``
  of ``NAME=KEY``, else ``key-`` + 12 hex of its SHA-256. The name is the owner stored on the
  flights and jobs the key creates; another key gets 404 for them (ids do not leak).
* Failed key checks are counted (``irfix_auth_failures_total{reason}``) and limited per
  client address: after ``AUTH_FAILURE_LIMIT`` in ``AUTH_WINDOW_S`` the address gets 429 with
  ``Retry-After`` (the key is not even checked) until the window has room again — except for a
  key that already authenticated from that address, so a guessing neighbour behind the same
  NAT does not lock out a drone that is flying.
* CORS is off (no ``Access-Control-Allow-Origin`` at all) unless ``cors_origins`` lists origins.
"""

from __future__ import annotations

import base64
import contextvars
import hashlib
import hmac
import logging
import math
import re
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.responses import JSONResponse
from starlette.middleware.cors import CORSMiddleware
from starlette.types import ASGIApp, Receive, Scope, Send

from service.api.observability import KEY_NAME_SCOPE, current_request_id
from service.errors import (
    HTTP_STATUS,
    AuthRateLimitedError,
    ConfigurationError,
    UnauthorizedError,
    problem_type,
)
from service.settings import Settings

log = logging.getLogger(__name__)

KEY_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
MIN_KEY_CHARS = 16
MAX_KEY_CHARS = 1024
PUBLIC_PATHS = frozenset({"/health", "/login", "/logout"})
SESSION_COOKIE = "irfix_session"
SESSION_TTL_S = 12 * 3600
SAFE_METHODS = frozenset({"GET", "HEAD"})
CHALLENGE = 'Bearer realm="irfix"'
AUTH_FAILURE_LIMIT = 10
AUTH_WINDOW_S = 60.0
MAX_TRACKED_CLIENTS = 10_000
"""Client addresses remembered by the limiter (least recently seen forgotten first)."""
SCHEMES: dict[str, dict[str, Any]] = {
    "ApiKeyHeader": {"type": "apiKey", "in": "header", "name": "X-API-Key",
                     "description": "An API key of the server (IRFIX_API_KEYS or "
                                    "IRFIX_API_KEYS_FILE). Needed only when keys are "
                                    "configured; each key sees only its own flights and jobs."},
    "BearerKey": {"type": "http", "scheme": "bearer",
                  "description": "The same API key as `Authorization: Bearer KEY`."},
}

OWNER: contextvars.ContextVar[str | None] = contextvars.ContextVar("irfix_owner", default=None)


def current_owner() -> str | None:
    """The name of the request's API key (None when the server has no keys)."""
    return OWNER.get()


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode("utf-8")).digest()


@dataclass(frozen=True)
class ApiKey:
    """A configured key: its name (the owner recorded on flights and jobs) and digest."""

    name: str
    digest: bytes = field(repr=False)


def parse_key(entry: str, where: str) -> ApiKey:
    """``NAME=KEY`` or a bare ``KEY``. Errors name the entry's position, never its text."""
    entry = entry.strip()
    name, sep, key = entry.partition("=")
    if not (sep and key and KEY_NAME.match(name)):
        name, key = "", entry
    if not MIN_KEY_CHARS <= len(key) <= MAX_KEY_CHARS or not key.isprintable() or any(
            c.isspace() for c in key):
        raise ConfigurationError(
            f"{where}: an API key must be {MIN_KEY_CHARS}–{MAX_KEY_CHARS} printable "
            "characters without spaces (write entries as NAME=KEY)")
    digest = _digest(key)
    return ApiKey(name or f"key-{digest.hex()[:12]}", digest)


def _file_entries(path: Path) -> list[tuple[str, str]]:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigurationError(f"api_keys_file {path}: cannot read it: "
                                 f"{type(exc).__name__}") from exc
    return [(line, f"api_keys_file {path} line {i}") for i, line in
            enumerate(text.splitlines(), 1) if line.strip() and not line.lstrip().startswith("#")]


class KeyRing:
    """The configured keys; ``authenticate`` maps a presented key to its ``ApiKey``."""

    def __init__(self, keys: Iterable[ApiKey]) -> None:
        self.keys = tuple(keys)
        names = [k.name for k in self.keys]
        if len(set(names)) != len(names):
            raise ConfigurationError("two API keys have the same name")
        if len({k.digest for k in self.keys}) != len(self.keys):
            raise ConfigurationError("the same API key is configured twice")

    @classmethod
    def from_settings(cls, settings: Settings) -> KeyRing:
        entries = [(s.get_secret_value(), f"IRFIX_API_KEYS entry {i}")
                   for i, s in enumerate(settings.api_keys, 1)]
        if settings.api_keys_file is not None:
            entries += _file_entries(settings.api_keys_file)
        return cls(parse_key(text, where) for text, where in entries)

    def __bool__(self) -> bool:
        return bool(self.keys)

    def authenticate(self, presented: str) -> ApiKey | None:
        """The key whose digest equals the presented key's, comparing against all keys."""
        digest = _digest(presented)
        found = None
        for key in self.keys:
            same = hmac.compare_digest(digest, key.digest)
            found = key if same else found
        return found

    def session_token(self, key: ApiKey, now: float | None = None) -> str:
        """A session cookie value for ``key``: its name, an expiry and an HMAC of both keyed by
        the key's digest (the key itself is not in it; removing the key revokes it)."""
        expires = int(now if now is not None else time.time()) + SESSION_TTL_S
        name = base64.urlsafe_b64encode(key.name.encode()).decode().rstrip("=")
        return f"{expires}.{name}.{_session_mac(key, expires)}"

    def session(self, token: str, now: float | None = None) -> ApiKey | None:
        """The key a session token was issued for, None when it is malformed, expired, forged
        or its key is no longer configured."""
        expires, _, rest = token.partition(".")
        name_b64, _, mac = rest.partition(".")
        try:
            name = base64.urlsafe_b64decode(name_b64 + "=" * (-len(name_b64) % 4)).decode()
            until = int(expires)
        except ValueError:
            return None
        if until < (now if now is not None else time.time()):
            return None
        key = next((k for k in self.keys if k.name == name), None)
        if key is None or not hmac.compare_digest(_session_mac(key, until), mac):
            return None
        return key


def _session_mac(key: ApiKey, expires: int) -> str:
    msg = f"irfix-session|{key.name}|{expires}".encode()
    return hmac.new(key.digest, msg, hashlib.sha256).hexdigest()


def presented_key(headers: Iterable[tuple[bytes, bytes]]) -> str | None:
    """``X-API-Key``, else the token of ``Authorization: Bearer``."""
    api_key = bearer = None
    for name, value in headers:
        lname = name.lower()
        if lname == b"x-api-key" and api_key is None:
            api_key = value.decode("latin-1").strip()
        elif lname == b"authorization" and bearer is None:
            scheme, _, token = value.decode("latin-1").strip().partition(" ")
            if scheme.lower() == "bearer":
                bearer = token.strip()
    key = api_key or bearer
    return key[:MAX_KEY_CHARS + 1] if key else None


def session_cookie(headers: Iterable[tuple[bytes, bytes]]) -> str | None:
    """The ``irfix_session`` cookie of a request, if any."""
    for name, value in headers:
        if name.lower() != b"cookie":
            continue
        for part in value.decode("latin-1").split(";"):
            k, _, v = part.strip().partition("=")
            if k == SESSION_COOKIE and v:
                return v[:512]
    return None


class FailureLimiter:
    """Failed key checks per client address in a sliding window, and the key names that
    authenticated from each address (thread-safe, bounded memory)."""

    def __init__(self, limit: int | None = None, window_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 max_clients: int = MAX_TRACKED_CLIENTS) -> None:
        self.limit = AUTH_FAILURE_LIMIT if limit is None else limit
        self.window_s = AUTH_WINDOW_S if window_s is None else window_s
        self.clock, self.max_clients = clock, max_clients
        self._failures: OrderedDict[str, deque[float]] = OrderedDict()
        self._known: OrderedDict[str, set[str]] = OrderedDict()
        self._lock = threading.Lock()

    def blocked_for_s(self, client: str) -> float:
        """Seconds until ``client`` may try an unknown key again (0: now)."""
        with self._lock:
            times = self._failures.get(client)
            if times is None:
                return 0.0
            now = self.clock()
            while times and times[0] <= now - self.window_s:
                times.popleft()
            if len(times) < self.limit:
                return 0.0
            return times[-self.limit] + self.window_s - now

    def failed(self, client: str) -> None:
        with self._lock:
            self._remember(self._failures, client, deque()).append(self.clock())

    def succeeded(self, client: str, name: str) -> None:
        with self._lock:
            self._remember(self._known, client, set()).add(name)

    def known(self, client: str, name: str) -> bool:
        with self._lock:
            return name in self._known.get(client, ())

    def _remember(self, table: OrderedDict[str, Any], client: str, empty: Any) -> Any:
        table.setdefault(client, empty)
        table.move_to_end(client)
        while len(table) > self.max_clients:
            table.popitem(last=False)
        return table[client]


def client_address(scope: Scope) -> str:
    client = scope.get("client")
    return str(client[0]) if client else "unknown"


def rate_limited(path: str, retry_s: int, limit: int, window_s: float) -> JSONResponse:
    exc = AuthRateLimitedError(f"more than {limit} failed API key checks from this address "
                               f"in {window_s:g} s; retry in {retry_s} s", retry_s)
    status, title = HTTP_STATUS[AuthRateLimitedError]
    return JSONResponse({"type": problem_type(exc), "title": title, "status": status,
                         "detail": str(exc), "instance": path,
                         "request_id": current_request_id()}, status_code=status,
                        media_type="application/problem+json",
                        headers={"Retry-After": str(retry_s)})


def unauthorized(path: str, detail: str, invalid: bool) -> JSONResponse:
    challenge = CHALLENGE + (', error="invalid_token"' if invalid else "")
    status, title = HTTP_STATUS[UnauthorizedError]
    return JSONResponse({"type": problem_type(UnauthorizedError()), "title": title,
                         "status": status, "detail": detail, "instance": path,
                         "request_id": current_request_id()}, status_code=status,
                        media_type="application/problem+json",
                        headers={"WWW-Authenticate": challenge})


class ApiKeyAuth:
    """Refuse requests without a configured key (401), or from an address with too many
    failed checks (429); record the key's name as the owner."""

    def __init__(self, app: ASGIApp, ring: KeyRing, public: frozenset[str],
                 limiter: FailureLimiter | None = None,
                 refused: Callable[[str], None] = lambda reason: None) -> None:
        self.app = app
        self.ring = ring
        self.public = public
        self.limiter = limiter or FailureLimiter()
        self.refused = refused

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in self.public:
            OWNER.set(None)
            await self.app(scope, receive, send)
            return
        client = client_address(scope)
        headers = scope.get("headers") or []
        presented = presented_key(headers)
        key = self.ring.authenticate(presented) if presented else None
        cookie = None
        if presented is None and scope["method"] in SAFE_METHODS:
            cookie = session_cookie(headers)  # a browser's /login session (reads only)
            key = self.ring.session(cookie) if cookie else None
        wait_s = self.limiter.blocked_for_s(client)
        if wait_s > 0 and not (key is not None and self.limiter.known(client, key.name)):
            self.refused("rate_limited")
            lim = self.limiter
            resp = rate_limited(scope["path"], max(math.ceil(wait_s), 1), lim.limit,
                                lim.window_s)
            await resp(scope, receive, send)
            return
        if key is None:
            why = ("unknown API key" if presented else "session expired or invalid" if cookie
                   else "no API key")
            self.limiter.failed(client)
            self.refused("unknown" if presented or cookie else "missing")
            log.warning("refused %s %s from %s: %s", scope["method"], scope["path"][:200],
                        client, why)
            resp = unauthorized(scope["path"], f"{why}: send X-API-Key: KEY or "
                                "Authorization: Bearer KEY (a browser: sign in at /login)",
                                invalid=bool(presented or cookie))
            await resp(scope, receive, send)
            return
        self.limiter.succeeded(client, key.name)
        OWNER.set(key.name)
        scope[KEY_NAME_SCOPE] = key.name
        await self.app(scope, receive, send)


def document(app: FastAPI, public: Iterable[str], required: bool) -> None:
    """Add the security schemes, the requirement and a 401 response to the OpenAPI. A server
    without keys (``required`` False, as ``openapi.yaml`` is written) lists the empty
    requirement ``{}`` beside the keys: no key is needed until keys are configured."""
    build = app.openapi
    public = frozenset(public)

    def openapi() -> dict[str, Any]:
        spec = build()
        components = spec.setdefault("components", {})
        if "securitySchemes" in components:
            return spec
        components["securitySchemes"] = SCHEMES
        spec["security"] = [{name: []} for name in SCHEMES] + ([] if required else [{}])
        for path, ops in spec.get("paths", {}).items():
            for op in ops.values():
                if path in public:
                    op["security"] = []
                    continue
                op.setdefault("responses", {})["401"] = {
                    "description": "missing or unknown API key (when keys are configured)",
                    "content": {"application/problem+json": {
                        "schema": {"$ref": "#/components/schemas/Problem"}}}}
        return spec

    setattr(app, "openapi", openapi)  # noqa: B010 (FastAPI's documented override)


def install_security(app: FastAPI, settings: Settings) -> KeyRing:
    """API-key middleware (when keys are configured), CORS (when origins are), OpenAPI
    security. Call it after the app's own middleware and before ``install_observability``."""
    ring = KeyRing.from_settings(settings)
    app.state.key_ring = ring  # /login checks keys against these, counting failures in
    app.state.auth_limiter = FailureLimiter()  # the same limiter as the middleware
    public = PUBLIC_PATHS | ({"/metrics"} if settings.metrics_public else set())
    if ring:
        def refused(reason: str) -> None:  # the metrics are installed after this middleware
            metrics = getattr(app.state, "metrics", None)
            if metrics is not None:
                metrics.auth_failures.labels(reason).inc()

        app.add_middleware(ApiKeyAuth, ring=ring, public=frozenset(public), refused=refused,
                           limiter=app.state.auth_limiter)
        log.info("API keys required (%d configured: %s)", len(ring.keys),
                 ", ".join(k.name for k in ring.keys))
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=list(settings.cors_origins),
                           allow_methods=["GET", "POST"],
                           allow_headers=["Authorization", "X-API-Key", "Content-Type",
                                          "X-Request-ID"],
                           expose_headers=["X-Request-ID"], max_age=600)
    document(app, PUBLIC_PATHS, required=bool(ring))
    return ring
