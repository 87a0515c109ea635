"""The web dashboard: ``/`` answers the page, ``/static/...`` its assets (twin_server/dashboard).

The charting libraries are copied into ``static/vendor/`` at install time by
``scripts/build-dashboard``; without them the server still starts and the page says how to
install them. Every dashboard response carries a Content-Security-Policy that lets the page
talk to this server only.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, Response

from twin_server.services.errors import NotFoundError

router = APIRouter(tags=["dashboard"], include_in_schema=False)

STATIC_DIR = Path(__file__).resolve().parents[2] / "dashboard" / "static"
VENDOR_DIR = STATIC_DIR / "vendor"
VENDOR_FILES = (
    "uPlot.iife.min.js",
    "uPlot.min.css",
    "plotly.min.js",
    "swagger-ui-bundle.js",
    "swagger-ui.css",
)
"""What scripts/build-dashboard puts into ``static/vendor/``."""

MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".json": "application/json",
}
"""Assets by suffix; anything else under the static directory is not served."""

# Same origin only. 'unsafe-inline' styles: uPlot and Plotly position their elements with
# inline styles; no inline or foreign script runs.
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data: blob:; font-src 'self'; connect-src 'self'; object-src 'none'; "
    "base-uri 'self'; form-action 'self'; frame-ancestors 'none'"
)
HEADERS = {"Content-Security-Policy": CSP, "Cache-Control": "no-cache"}


@router.api_route("/docs", methods=["GET", "HEAD"], summary="The API docs (Swagger UI)")
def api_docs(request: Request) -> Response:
    """Swagger UI from this server's own copy (``static/vendor``), so that the docs work on a
    shop-floor network without internet access."""
    return get_swagger_ui_html(
        openapi_url=request.app.openapi_url or "/openapi.json",
        title=f"{request.app.title}: API",
        swagger_js_url="/static/vendor/swagger-ui-bundle.js",
        swagger_css_url="/static/vendor/swagger-ui.css",
        swagger_favicon_url="/static/favicon.svg",
    )


@router.api_route("/", methods=["GET", "HEAD"], summary="The dashboard page")
def index() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", media_type=MEDIA_TYPES[".html"], headers=HEADERS)


@router.api_route("/static/{path:path}", methods=["GET", "HEAD"], summary="A dashboard asset")
def asset(path: str, request: Request) -> Response:
    """A file of the static directory; ``If-None-Match`` with its ETag answers 304, so that a
    reload revalidates the 5 MB of charting libraries instead of fetching them again."""
    file = (STATIC_DIR / path).resolve()
    media_type = MEDIA_TYPES.get(file.suffix)
    if media_type is None or not file.is_relative_to(STATIC_DIR) or not file.is_file():
        hint = ""
        if file.parent == VENDOR_DIR:
            hint = " (the charting libraries are not installed: run ./scripts/build-dashboard)"
        raise NotFoundError(f"no dashboard asset {path!r}{hint}")
    stat = file.stat()
    etag = f'"{stat.st_mtime_ns:x}-{stat.st_size:x}"'
    headers = {**HEADERS, "ETag": etag}
    if etag in request.headers.get("if-none-match", ""):
        return Response(status_code=304, headers=headers)
    return FileResponse(file, media_type=media_type, headers=headers, stat_result=stat)
