"""The HTTP boundary's checks, in front of every route: one pure-ASGI middleware.

:class:`RequestGuard` answers before any route (or body parsing) runs, in this order:

1. **Host** (no ``api_token`` set): the ``Host`` header, without its port, must be in
   ``settings.allowed_hosts`` (loopback names by default, plus ``http_host`` when that is a
   specific address; ``*`` allows any): a page on another site that re-points its DNS name at
   127.0.0.1 (DNS rebinding) cannot read or drive the API. 400 otherwise.
2. **Token** (``api_token`` set): mutating requests, and with ``api_protect_reads`` every
   request except ``/api/health`` and ``/static``, need ``Authorization: Bearer <token>``. 401.
   A browser cannot send that header when it navigates, so a page (``GET`` of a path outside
   ``/api``, ``/docs`` and ``/openapi.json``) refused for want of it is answered with the
   401 *unlock page* (``static/unlock.html``, no data of the server's): it asks for the token,
   keeps it in the tab's ``sessionStorage`` and fetches the page again with the header
   (``static/unlock.js``); the page's own requests then carry it (``static/report.js``).
3. **Origin** (mutating, no token): a browser's ``Sec-Fetch-Site`` must be ``same-origin`` or
   ``none`` and its ``Origin`` the server's own; programs that send neither pass. 403: a form or
   ``fetch`` on another site cannot cancel a campaign.
4. **Media type** (mutating): ``Content-Type: application/json`` (415 otherwise). HTML forms
   cannot send it, and a cross-site ``fetch`` with it needs a CORS preflight, which is never
   granted. Only a request without a body *and* without a ``Content-Type`` may omit it (a
   ``cancel`` has no body in the OpenAPI document); a browser sending one from another site
   is refused by check 3, and an HTML form always sends a (non-JSON) ``Content-Type``.
5. **Body** (mutating): at most ``settings.max_body_bytes`` (413, whether announced by
   ``Content-Length`` or streamed); UTF-8 (422), nested at most
   ``robot_agent.contract.messages.MAX_DEPTH`` levels (422) and without a lone UTF-16
   surrogate escape in any string (``"\\ud800"``, which no database can store; 422).

``HEAD`` is served as ``GET`` without the body, wherever ``GET`` is. Every response carries
``X-Content-Type-Options: nosniff``, ``X-Frame-Options: DENY``, ``Referrer-Policy:
no-referrer`` and a Content-Security-Policy allowing only this origin's scripts (styles may be
inline: Plotly sets them).

Pure ASGI rather than Starlette's BaseHTTPMiddleware, which costs about a millisecond per
request; the error bodies have the shapes the OpenAPI document declares.
"""

from __future__ import annotations

import json
import re
import secrets
from collections.abc import Iterable
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from fastapi.responses import JSONResponse, Response
from pydantic import SecretStr
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from robot_agent.contract.messages import MAX_DEPTH, nesting_depth
from service.settings import Settings

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})

#: Paths served without a token even with ``api_protect_reads`` (load balancers, page assets).
OPEN_PATHS = ("/api/health", "/static/")

#: Only this origin's scripts; inline styles for Plotly; no framing, plugins or form targets
#: elsewhere. 'unsafe-eval' because Plotly's WebGL traces (the parallel-coordinates view,
#: drawn by regl) build their draw calls with ``new Function``; no inline script is allowed.
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self' 'unsafe-eval'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data: blob:; font-src 'self' data:; connect-src 'self'; "
    "object-src 'none'; base-uri 'none'; frame-ancestors 'none'; form-action 'self'"
)

#: Paths that are documents for programs, not pages: refused with JSON like the API.
_NOT_PAGES = ("/api", "/docs", "/openapi.json", "/static/")
_UNLOCK_PAGE = (Path(__file__).with_name("static") / "unlock.html").read_bytes()


def is_page(path: str) -> bool:
    """Whether ``path`` is one of the web report's pages (``service.pages``)."""
    return not path.startswith(_NOT_PAGES)


_SECURITY_HEADERS: tuple[tuple[bytes, bytes], ...] = (
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
    (b"content-security-policy", CONTENT_SECURITY_POLICY.encode()),
)

#: A ``\uD800``-``\uDFFF`` escape: only then can a JSON body hold a lone surrogate.
_SURROGATE_ESCAPE = re.compile(rb"\\u[dD][89a-fA-F][0-9a-fA-F]{2}")


def token_ok(settings: Settings, authorization: str | None) -> bool:
    """Whether ``authorization`` carries ``settings.api_token`` (True when none is set)."""
    token = settings.api_token
    if token is None:
        return True
    if not authorization:
        return False
    scheme, _, credentials = authorization.partition(" ")
    if scheme.lower() != "bearer":
        return False
    # Constant-time comparison of bytes (compare_digest on str refuses non-ASCII).
    # (A plain str gets here when settings were copied without validation.)
    expected = (token.get_secret_value() if isinstance(token, SecretStr) else str(token)).encode()
    if not expected:
        return False  # never match an empty secret (Settings refuses one at start-up)
    return secrets.compare_digest(credentials.strip().encode("utf-8", "replace"), expected)


def host_name(host_header: str | None) -> str | None:
    """The host of a ``Host`` header without its port (``[::1]:8000`` → ``::1``), lowercase."""
    if not host_header:
        return None
    host = host_header.strip().lower()
    if host.startswith("["):
        end = host.find("]")
        return host[1:end] if end > 0 else None
    if host.count(":") == 1:
        host = host.split(":", 1)[0]
    return host or None


def allowed_hosts(settings: Settings) -> frozenset[str]:
    """``settings.allowed_hosts`` plus ``http_host`` when it names one address."""
    hosts = {h.strip().strip("[]").lower() for h in settings.allowed_hosts if h.strip()}
    if settings.http_host not in ("0.0.0.0", "::", ""):
        hosts.add(settings.http_host.strip("[]").lower())
    return frozenset(hosts)


def same_origin(headers: Headers) -> bool:
    """Whether a browser says the request comes from this server's own pages (or no browser
    is involved: programs send neither ``Sec-Fetch-Site`` nor ``Origin``)."""
    site = headers.get("sec-fetch-site")
    if site is not None and site not in ("same-origin", "none"):
        return False
    origin = headers.get("origin")
    if origin is None:
        return True
    if origin == "null":  # sandboxed frames, file: pages, some redirects
        return False
    try:
        netloc = urlsplit(origin).netloc.lower()
    except ValueError:
        return False
    return bool(netloc) and netloc == (headers.get("host") or "").strip().lower()


def _has_lone_surrogate(value: Any) -> bool:
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            return True
        return False
    if isinstance(value, dict):
        return any(_has_lone_surrogate(k) or _has_lone_surrogate(v) for k, v in value.items())
    if isinstance(value, list):
        return any(_has_lone_surrogate(v) for v in value)
    return False


def body_problem(body: bytes) -> str | None:
    """Why a JSON request body cannot be accepted as text (422), or None. JSON syntax itself
    is left to the route's parser, which answers 422 ``json_invalid``."""
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as exc:
        return f"the request body is not UTF-8 (byte {exc.start})"
    if nesting_depth(text) > MAX_DEPTH:
        return f"the request body nests deeper than {MAX_DEPTH} levels"
    if _SURROGATE_ESCAPE.search(body):
        try:
            value = json.loads(text)
        except (ValueError, RecursionError):
            return None  # not JSON: the route's parser says so
        if _has_lone_surrogate(value):
            return "a string in the request body holds a lone UTF-16 surrogate escape"
    return None


def _is_json(content_type: str | None) -> bool:
    if not content_type:
        return False
    media = content_type.split(";", 1)[0].strip().lower()
    return media == "application/json" or (
        media.startswith("application/") and media.endswith("+json")
    )


def _with_headers(send: Send, extra: Iterable[tuple[bytes, bytes]]) -> Send:
    extra = tuple(extra)

    async def wrapped(message: Message) -> None:
        if message["type"] == "http.response.start":
            headers = list(message.get("headers", ()))
            present = {k.lower() for k, _ in headers}
            headers.extend((k, v) for k, v in extra if k not in present)
            message = {**message, "headers": headers}
        await send(message)

    return wrapped


def _without_body(send: Send) -> Send:
    async def wrapped(message: Message) -> None:
        if message["type"] == "http.response.body":
            if message.get("more_body", False):
                return  # drop the chunks; the last message ends the response
            message = {"type": "http.response.body", "body": b"", "more_body": False}
        await send(message)

    return wrapped


def _validation_error(msg: str) -> dict[str, Any]:
    # The shape of FastAPI's own 422 (HTTPValidationError), so clients parse one shape.
    return {"detail": [{"type": "value_error", "loc": ["body"], "msg": msg}]}


class RequestGuard:
    """The checks of the module docstring, for ``app`` under ``settings``."""

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app = app
        self.settings = settings
        self.hosts = allowed_hosts(settings)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        send = _with_headers(send, _SECURITY_HEADERS)
        s = self.settings
        headers = Headers(scope=scope)
        method = scope["method"]
        mutating = method not in SAFE_METHODS

        async def refuse(status: int, body: dict[str, Any], **extra: str) -> None:
            response = JSONResponse(body, status_code=status, headers=extra or None)
            if method == "HEAD":
                await response(scope, receive, _without_body(send))
            else:
                await response(scope, receive, send)

        if s.api_token is None and "*" not in self.hosts:
            host = host_name(headers.get("host"))
            if host is None or host not in self.hosts:
                await refuse(400, {"detail": "this server does not answer for that Host; "
                                             "see APETUNE_ALLOWED_HOSTS"})
                return
        path: str = scope.get("path", "")
        protected = mutating or (s.api_protect_reads and not path.startswith(OPEN_PATHS))
        if s.api_token is not None and protected and not token_ok(s, headers.get("authorization")):
            if not mutating and is_page(path):
                page = Response(_UNLOCK_PAGE, status_code=401, media_type="text/html",
                                headers={"Cache-Control": "no-store"})
                await page(scope, receive, _without_body(send) if method == "HEAD" else send)
                return
            await refuse(401, {"detail": "missing or invalid bearer token"},
                         **{"WWW-Authenticate": "Bearer"})
            return
        if mutating:
            if s.api_token is None and not same_origin(headers):
                await refuse(403, {"detail": "cross-origin request refused"})
                return
            content_type = headers.get("content-type")
            bodyless = headers.get("content-length", "0").strip() == "0" and (
                "transfer-encoding" not in headers
            )
            if not _is_json(content_type) and not (bodyless and content_type is None):
                await refuse(415, {"detail": "mutating requests need Content-Type: "
                                             "application/json"})
                return
            receive = await self._buffered(headers, receive, refuse)
            if receive is None:
                return
        if method == "HEAD":
            scope = {**scope, "method": "GET"}
            send = _without_body(send)
        await self.app(scope, receive, send)

    async def _buffered(self, headers: Headers, receive: Receive, refuse: Any) -> Receive | None:
        """Read the body (at most max_body_bytes) and check it; a receive that replays it, or
        None after answering the request with its refusal."""
        limit = self.settings.max_body_bytes
        too_large = {"detail": f"request body larger than {limit} bytes"}
        length = headers.get("content-length")
        if length is not None:
            if not length.strip().isdigit():
                await refuse(400, {"detail": "invalid Content-Length"})
                return None
            if int(length) > limit:
                await refuse(413, too_large)
                return None
        chunks: list[bytes] = []
        total = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return None  # the client left: nobody to answer
            chunk = message.get("body", b"")
            total += len(chunk)
            if total > limit:
                await refuse(413, too_large)
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        problem = body_problem(body) if body else None
        if problem is not None:
            await refuse(422, _validation_error(problem))
            return None
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        return replay
