"""The browser side of the service: a landing page, the map viewer, Web Mercator map tiles of
the references, browser sign-in, and Swagger UI / ReDoc served from vendored files.

    install_viewer(app, ctx)     # in create_app, after the API routes

Every script and style sheet is served from ``service/api/static`` (the libraries under
``static/vendor``, vendored from npm by ``web/vendor.sh``); no page loads anything from another
host. docs/VIEWER.md describes the pages, the tiles and how a browser presents an API key.
"""

from __future__ import annotations

import html
import logging
import math
from pathlib import Path
from typing import Annotated, Any

from fastapi import FastAPI, Form, Header, Request
from fastapi import Path as PathParam
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles

from service.api.context import ServiceContext
from service.api.maptiles import MAX_ZOOM, TileRenderer
from service.api.schemas import Problem
from service.api.security import (
    MAX_KEY_CHARS,
    SESSION_COOKIE,
    SESSION_TTL_S,
    FailureLimiter,
    KeyRing,
    client_address,
)
from service.errors import AuthRateLimitedError, CrossSiteRequestError

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).with_name("static")
VENDOR = "static/vendor"
FAVICON = f"{VENDOR}/swagger-ui-dist/favicon-32x32.png"
TILE_CACHE = "private, max-age=3600"
VIEWER_CSP = ("default-src 'self'; img-src 'self' data:; style-src 'self' 'unsafe-inline'; "
              "script-src 'self'; connect-src 'self'; object-src 'none'; base-uri 'none'; "
              "frame-ancestors 'none'")
PROBLEM = {"model": Problem, "content": {"application/problem+json": {
    "schema": {"$ref": "#/components/schemas/Problem"}}}}
TILE_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
          "description": "256×256 RGBA PNG, transparent where no reference has data"},
    304: {"description": "not modified (If-None-Match matched the ETag)"},
    404: {**PROBLEM, "description": "the tile is outside every loaded reference"},
    422: {**PROBLEM, "description": "z not in 0..24, or x/y not in 0..2^z − 1"},
}


def _root(request: Request) -> str:
    """The app's mount prefix (``root_path``), for absolute links."""
    return str(request.scope.get("root_path", "")).rstrip("/")


def _page(title: str, body: str) -> str:
    return (f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>{title}</title>'
            '<link rel="icon" href="data:,"><meta name="viewport" '
            'content="width=device-width,initial-scale=1"><style>body{font:15px/1.5 system-ui,'
            "sans-serif;max-width:40em;margin:3em auto;padding:0 1em}input{font:inherit}"
            ".err{color:#b00020}</style></head><body>" + body + "</body></html>")


def landing_html(keys: bool) -> str:
    sign_in = '<li><a href="login">Sign in</a> (this server needs an API key)</li>' if keys else ""
    return _page("irfix", (
        "<h1>irfix localization service</h1><ul>"
        '<li><a href="viewer">Map viewer</a>: a flight\'s fixes, track and error ellipses over '
        "the reference imagery</li>"
        '<li><a href="docs">API documentation</a> (Swagger UI) · <a href="redoc">ReDoc</a> · '
        '<a href="openapi.json">openapi.json</a></li>'
        '<li><a href="references">Loaded references</a> · <a href="ready">readiness</a> · '
        f'<a href="health">health</a></li>{sign_in}</ul>'))


def login_html(keys: bool, next_url: str, error: str = "") -> str:
    if not keys:
        return _page("irfix: sign in", "<h1>Sign in</h1><p>This server has no API keys: "
                     'every page is open. <a href="./">Back</a></p>')
    err = f'<p class="err">{html.escape(error)}</p>' if error else ""
    return _page("irfix: sign in", (
        f"<h1>Sign in</h1>{err}<p>Your API key is checked once; the browser then keeps a "
        f"session cookie (valid {SESSION_TTL_S // 3600} h, read-only requests) instead of the "
        'key.</p><form method="post" action="login">'
        f'<input type="hidden" name="next" value="{html.escape(next_url)}">'
        '<label>API key <input type="password" name="key" autocomplete="current-password" '
        'size="40" required></label> <button type="submit">Sign in</button></form>'))


def safe_next(url: str | None) -> str:
    """A local path to go to after signing in (never another host)."""
    if not url or not url.startswith("/") or url.startswith("//") or "\\" in url:
        return "/"
    return url


def check_same_origin(request: Request) -> None:
    """Refuse a form post sent from another site (login CSRF)."""
    origin = request.headers.get("origin")
    if origin and origin != "null":
        own = f"{request.url.scheme}://{request.headers.get('host', '')}"
        if origin != own:
            raise CrossSiteRequestError(f"a sign-in from origin {origin[:100]!r} is refused "
                                        "(only this server's own pages may post it)")


def install_viewer(app: FastAPI, ctx: ServiceContext) -> None:
    """Add /, /viewer, /login, /logout, /docs, /redoc, /tiles and /static to ``app``."""
    renderer: dict[str, TileRenderer] = {}

    def tiles() -> TileRenderer:
        if "r" not in renderer:  # the references are opened by the lifespan, after install
            renderer["r"] = TileRenderer(ctx.references)
        return renderer["r"]

    def ring() -> KeyRing:
        return getattr(app.state, "key_ring", None) or KeyRing(())

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    viewer_page = (STATIC_DIR / "viewer.html").read_text(encoding="utf-8")

    @app.get("/", include_in_schema=False)
    def landing() -> HTMLResponse:
        return HTMLResponse(landing_html(bool(ring())))

    @app.get("/viewer", include_in_schema=False)
    def viewer() -> HTMLResponse:
        return HTMLResponse(viewer_page, headers={"Cache-Control": "no-cache",
                                                  "Content-Security-Policy": VIEWER_CSP})

    @app.get("/login", include_in_schema=False)
    def login_form(next: str | None = None) -> HTMLResponse:
        return HTMLResponse(login_html(bool(ring()), safe_next(next)))

    @app.post("/login", include_in_schema=False)
    def login(request: Request, key: Annotated[str, Form()] = "",
              next: Annotated[str, Form()] = "/") -> Response:
        check_same_origin(request)
        keys = ring()
        if not keys:
            return HTMLResponse(login_html(False, "/"))
        limiter: FailureLimiter = app.state.auth_limiter  # the API's own failure count
        client = client_address(request.scope)
        wait_s = limiter.blocked_for_s(client)
        if wait_s > 0:
            raise AuthRateLimitedError(f"more than {limiter.limit} failed API key checks from "
                                       f"this address in {limiter.window_s:g} s; retry in "
                                       f"{math.ceil(wait_s)} s", max(math.ceil(wait_s), 1))
        found = keys.authenticate(key.strip()[:MAX_KEY_CHARS + 1]) if key.strip() else None
        if found is None:
            limiter.failed(client)
            log.warning("sign-in refused from %s: %s", client,
                        "unknown API key" if key.strip() else "no key")
            return HTMLResponse(login_html(True, safe_next(next), "Unknown API key."),
                                status_code=401)
        limiter.succeeded(client, found.name)
        resp = RedirectResponse(_root(request) + safe_next(next), status_code=303)
        resp.set_cookie(SESSION_COOKIE, keys.session_token(found), max_age=SESSION_TTL_S,
                        path="/", httponly=True, samesite="strict",
                        secure=request.url.scheme == "https")
        log.info("signed in: %s", found.name)
        return resp

    @app.post("/logout", include_in_schema=False)
    def logout(request: Request) -> Response:
        check_same_origin(request)
        resp = RedirectResponse(_root(request) + "/", status_code=303)
        resp.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict")
        return resp

    @app.get("/docs", include_in_schema=False)
    def swagger(request: Request) -> HTMLResponse:
        root = _root(request)
        return get_swagger_ui_html(
            openapi_url=f"{root}{app.openapi_url}", title=f"{app.title} — API",
            swagger_js_url=f"{root}/{VENDOR}/swagger-ui-dist/swagger-ui-bundle.js",
            swagger_css_url=f"{root}/{VENDOR}/swagger-ui-dist/swagger-ui.css",
            swagger_favicon_url=f"{root}/{FAVICON}",
            swagger_ui_parameters={"validatorUrl": None, "tryItOutEnabled": False})

    @app.get("/redoc", include_in_schema=False)
    def redoc(request: Request) -> HTMLResponse:
        root = _root(request)
        return get_redoc_html(openapi_url=f"{root}{app.openapi_url}",
                              title=f"{app.title} — ReDoc",
                              redoc_js_url=f"{root}/{VENDOR}/redoc/bundles/redoc.standalone.js",
                              redoc_favicon_url=f"{root}/{FAVICON}", with_google_fonts=False)

    @app.get("/tiles/{z}/{x}/{y}.png", tags=["viewer"], response_class=Response,
             responses=TILE_RESPONSES)
    def tile(z: Annotated[int, PathParam(description=f"zoom, 0..{MAX_ZOOM}")],
             x: Annotated[int, PathParam(description="column, 0..2^z − 1 (west to east)")],
             y: Annotated[int, PathParam(description="row, 0..2^z − 1 (north to south)")],
             if_none_match: Annotated[str | None, Header()] = None) -> Response:
        """A Web Mercator (XYZ, EPSG:3857) map tile of the loaded references' imagery."""
        render = tiles()
        etag = render.etag(z, x, y)
        headers = {"ETag": etag, "Cache-Control": TILE_CACHE}
        if if_none_match and etag in {t.strip() for t in if_none_match.split(",")}:
            return Response(status_code=304, headers=headers)
        return Response(render.render(z, x, y), media_type="image/png", headers=headers)
