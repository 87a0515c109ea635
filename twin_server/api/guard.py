"""The HTTP edge in front of every route: NUL characters, Host and Origin checks, security headers.

One pure ASGI middleware (streaming responses pass through untouched) that refuses, before any
route runs, a request

- whose path or query holds a NUL character (422: no text column of PostgreSQL can store one,
  and no file name can contain one),
- whose ``Host`` header names a host the server does not answer to (400: DNS rebinding),
- that would change state from a page of another origin (403: cross-site requests, which a
  browser sends without asking when they look like a form post),

and adds the security headers of :data:`SECURITY_HEADERS` to every response it lets through.
The answers have the error body of :mod:`twin_server.api.errors`.
"""

from __future__ import annotations

import ipaddress
from collections.abc import Iterable
from urllib.parse import parse_qsl, unquote, urlsplit

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from twin_server.api.errors import error_response
from twin_server.settings import TwinSettings

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
TEST_CLIENT_HOST = "testserver"
"""The name Starlette's and schemathesis' in-process clients send: a single-label name that no
public DNS resolves, so accepting it opens no rebinding route."""
WILDCARD_HOSTS = ("0.0.0.0", "::", "")
DEFAULT_PORTS = {"http": 80, "https": 443}

SECURITY_HEADERS: tuple[tuple[bytes, bytes], ...] = (
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
    (b"cross-origin-opener-policy", b"same-origin"),
    (b"cross-origin-resource-policy", b"same-origin"),
)
"""On every response (a header the route set itself is kept)."""
API_HEADERS: tuple[tuple[bytes, bytes], ...] = (
    (b"content-security-policy", b"default-src 'none'; frame-ancestors 'none'"),
    (b"cache-control", b"no-store"),
)
"""On the JSON API's responses as well (the dashboard sets its own policy, /docs needs a CDN)."""


def allowed_host_names(settings: TwinSettings) -> frozenset[str] | None:
    """The ``Host`` names the server answers, lower case; ``None``: every name.

    The setting ``allowed_hosts`` when given (``"*"`` for every name); else the loopback names,
    :data:`TEST_CLIENT_HOST` and ``host``, or every name when ``host`` is a wildcard address
    (the server was asked to answer whatever the network calls it).
    """
    names = settings.allowed_hosts
    if not names:
        if settings.host in WILDCARD_HOSTS:
            return None
        names = (*LOOPBACK_NAMES, TEST_CLIENT_HOST, settings.host)
    if "*" in names:
        return None
    return frozenset(_normal_name(n) for n in names)


def _normal_name(name: str) -> str:
    name = name.strip().lower().rstrip(".")
    if name.startswith("[") and name.endswith("]"):
        name = name[1:-1]
    try:
        return ipaddress.ip_address(name).compressed
    except ValueError:
        return name


def split_host(value: str, scheme: str) -> tuple[str, int | None]:
    """``(name, port)`` of a ``Host`` header value (``[::1]:8000``, ``example:80``, ``a.b``);
    the port is ``None`` when it is not a number."""
    default = DEFAULT_PORTS.get(scheme)
    if value.startswith("["):
        name, _, rest = value[1:].partition("]")
        port_text = rest[1:] if rest.startswith(":") else ""
    elif value.count(":") == 1:
        name, _, port_text = value.partition(":")
    else:
        name, port_text = value, ""
    if not port_text:
        return _normal_name(name), default
    return _normal_name(name), int(port_text) if port_text.isdigit() else None


def _origin(value: str) -> tuple[str, str, int | None] | None:
    """``(scheme, name, port)`` of an ``Origin`` header value; ``None`` for ``null`` or junk."""
    try:
        parts = urlsplit(value)
        port = parts.port
    except ValueError:
        return None
    if parts.scheme not in DEFAULT_PORTS or not parts.hostname:
        return None
    return parts.scheme, _normal_name(parts.hostname), port or DEFAULT_PORTS[parts.scheme]


def _nul_location(scope: Scope) -> str | None:
    """``path`` or ``query.<name>`` when that part of the request holds a NUL character."""
    raw_path = scope.get("raw_path") or scope["path"].encode("utf-8", "surrogateescape")
    if b"\x00" in raw_path or "\x00" in unquote(raw_path.decode("latin-1")):
        return "path"
    query = scope.get("query_string", b"").decode("latin-1")
    if "\x00" in query or "%00" in query:
        for name, value in parse_qsl(query, keep_blank_values=True):
            if "\x00" in name or "\x00" in value:
                return f"query.{name.replace(chr(0), '')}"
    return None


class RequestGuard:
    """ASGI middleware: the checks of the module docstring, then the app, then the headers.

    Parameters
    ----------
    app : ASGIApp
    allowed_hosts : frozenset of str or None
        Lower-case ``Host`` names (:func:`allowed_host_names`); ``None`` accepts every name.
    allowed_origins : iterable of str
        Origins besides the request's own that may send state-changing requests.
    api_prefix : str
        Responses under this path also get :data:`API_HEADERS`.
    """

    def __init__(
        self,
        app: ASGIApp,
        *,
        allowed_hosts: frozenset[str] | None,
        allowed_origins: Iterable[str] = (),
        api_prefix: str = "/api/",
    ) -> None:
        self.app = app
        self.allowed_hosts = allowed_hosts
        self.allowed_origins = {o for o in map(_origin, allowed_origins) if o is not None}
        self.api_prefix = api_prefix

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        extra = API_HEADERS if scope["path"].startswith(self.api_prefix) else ()

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", ()))
                present = {name.lower() for name, _ in headers}
                headers += [(k, v) for k, v in (*SECURITY_HEADERS, *extra) if k not in present]
                message = {**message, "headers": headers}
            await send(message)

        refusal = self._refusal(scope)
        if refusal is not None:
            status, detail, where = refusal
            await error_response(status, detail, where)(scope, receive, send_with_headers)
            return
        await self.app(scope, receive, send_with_headers)

    def _refusal(self, scope: Scope) -> tuple[int, str, str] | None:
        """``(status, detail, where)`` of the first check the request fails, else ``None``."""
        where = _nul_location(scope)
        if where is not None:
            return 422, f"{where}: NUL characters are not allowed", where
        headers = {k.lower(): v for k, v in scope.get("headers", ())}
        scheme = scope.get("scheme", "http")
        host_value = headers.get(b"host", b"").decode("latin-1")
        host = split_host(host_value, scheme) if host_value else None
        allowed = self.allowed_hosts
        if host is not None and allowed is not None and host[0] not in allowed:
            return (
                400,
                f"Host {host_value!r} is not a name of this server (setting TWIN_ALLOWED_HOSTS)",
                "header.host",
            )
        origin_value = headers.get(b"origin")
        if origin_value is None or scope["method"] in SAFE_METHODS:
            return None
        text = origin_value.decode("latin-1")
        origin = _origin(text)
        same = host is not None and origin == (scheme, host[0], host[1])
        if not same and origin not in self.allowed_origins:
            return (
                403,
                f"Origin {text!r}: state-changing requests from another site's page are refused "
                "(setting TWIN_ALLOWED_ORIGINS)",
                "header.origin",
            )
        return None
