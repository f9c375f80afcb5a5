"""Middleware that guards the API: bearer token, origin, body size, host names, CORS.

- :class:`TokenAuthMiddleware`: with ``BBW_API_TOKEN`` set, every POST/PUT/PATCH/DELETE
  needs ``Authorization: Bearer <token>`` (compared in constant time), else 401 before
  the body is read. Reads stay open.
- :class:`SameOriginMiddleware`: a POST/PUT/PATCH/DELETE that a browser sends from
  another web page (``Origin`` not this service nor a ``cors_origins`` entry, or
  ``Sec-Fetch-Site`` other than ``same-origin``/``none``) gets 403 before the body is
  read, unless it carries the API token. A form or multipart upload needs no CORS
  preflight, so without this any page the user opens could post to the local service.
- :class:`BodyLimitMiddleware`: a request body over its limit gets 413, told by
  ``Content-Length`` or counted while streaming, before the route sees it. A body
  somewhat over the limit is read and dropped first, so that the client gets the 413
  rather than a connection reset.
- :class:`JsonShapeMiddleware`: a JSON body with more than :data:`JSON_MAX_KEYS` keys,
  :data:`JSON_MAX_ITEMS` items or :data:`JSON_MAX_CONTAINERS` objects and arrays gets
  422 before anything parses it (a 1 MiB body of 110,000 unknown keys made a 21 MB 422
  and held the event loop 8 s).
- :class:`LocalHostMiddleware`: when bound to a loopback address, only loopback ``Host``
  names (``127.0.0.1``, ``localhost``, ``[::1]``) and the configured host are served
  (against DNS rebinding), else 400.
- :func:`install_security`: the above in the right order, and CORS only for
  ``cors_origins``.
"""

from __future__ import annotations

import hmac
from collections.abc import Callable, Iterable
from urllib.parse import urlsplit

from fastapi import FastAPI
from starlette.middleware.cors import CORSMiddleware
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from bbw.server.errors import unprocessable
from bbw.server.settings import Settings

__all__ = [
    "JSON_BODY_LIMIT",
    "JSON_MAX_CONTAINERS",
    "JSON_MAX_ITEMS",
    "JSON_MAX_KEYS",
    "MULTIPART_OVERHEAD",
    "MUTATING_METHODS",
    "BodyLimitMiddleware",
    "JsonShapeMiddleware",
    "LocalHostMiddleware",
    "SameOriginMiddleware",
    "TokenAuthMiddleware",
    "host_name",
    "install_security",
]

MUTATING_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
_LOOPBACK = {"127.0.0.1", "localhost", "::1"}
#: ``Sec-Fetch-Site`` values of a request the user or the service's own pages made.
_OWN_FETCH_SITES = (b"same-origin", b"none")
#: Bytes past the limit that are still read (and dropped) to answer 413 cleanly.
_DRAIN_BYTES = 64 * 1024 * 1024
#: Limit of JSON bodies (every route but uploads) [bytes].
JSON_BODY_LIMIT = 1024 * 1024
#: Room for the multipart framing around an uploaded file [bytes].
MULTIPART_OVERHEAD = 64 * 1024
#: Most object keys in a JSON body, all objects together (a ``set`` of every parameter
#: has about 60; a grid a handful).
JSON_MAX_KEYS = 2000
#: Most items (keys and array elements) in a JSON body (1000 lap ids, a grid of 8 x 100
#: values and a full ``set`` stay under 2000).
JSON_MAX_ITEMS = 10_000
#: Most objects and arrays in a JSON body, which bounds its nesting too (the API's
#: bodies have a dozen, 3 deep).
JSON_MAX_CONTAINERS = 256


class _TooLargeError(Exception):
    pass


class TokenAuthMiddleware:
    """401 for a mutating request without the bearer token."""

    def __init__(self, app: ASGIApp, *, token: str) -> None:
        self.app = app
        self._expected = f"Bearer {token}".encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        mutating = scope["type"] == "http" and scope["method"] in MUTATING_METHODS
        if mutating and not _given_token(scope, self._expected):
            response = JSONResponse(
                {"detail": "this route needs 'Authorization: Bearer <BBW_API_TOKEN>'"},
                status_code=401, headers={"WWW-Authenticate": "Bearer"},
            )
            await response(scope, receive, send)
            return
        await self.app(scope, receive, send)


def _header(scope: Scope, name: bytes) -> bytes | None:
    for key, value in scope["headers"]:
        if key == name:
            return bytes(value)
    return None


def _given_token(scope: Scope, expected: bytes | None) -> bool:
    given = _header(scope, b"authorization")
    return expected is not None and given is not None and hmac.compare_digest(given, expected)


def host_name(host_header: str) -> str:
    """The host of a ``Host`` header without its port: ``"[::1]:8000"`` -> ``"::1"``."""
    host = host_header.strip().lower()
    if host.startswith("["):
        return host[1:].split("]", 1)[0]
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


async def _refuse(scope: Scope, receive: Receive, send: Send, status: int, detail: str) -> None:
    await JSONResponse({"detail": detail}, status_code=status)(scope, receive, send)


class SameOriginMiddleware:
    """403 for a mutating request sent by a browser from another site (module docstring).

    Parameters
    ----------
    token : str or None
        The API token: a request that carries it passes (scripts, other tools).
    allowed_origins : iterable of str
        Origins allowed besides the service's own (``cors_origins``).
    """

    def __init__(
        self, app: ASGIApp, *, token: str | None, allowed_origins: Iterable[str] = ()
    ) -> None:
        self.app = app
        self._expected = f"Bearer {token}".encode() if token else None
        self._allowed = {o.rstrip("/").lower() for o in allowed_origins}

    def _foreign(self, scope: Scope) -> str | None:
        """Why the request comes from another site, or None."""
        site = _header(scope, b"sec-fetch-site")
        if site is not None and site.lower() not in _OWN_FETCH_SITES:
            return f"Sec-Fetch-Site: {site.decode('latin-1')}"
        raw = _header(scope, b"origin")
        if raw is None:
            return None
        origin = raw.decode("latin-1").strip().rstrip("/").lower()
        if origin in self._allowed:
            return None
        own = (_header(scope, b"host") or b"").decode("latin-1").strip().lower()
        if origin != "null" and own and urlsplit(origin).netloc == own:
            return None
        return f"Origin: {origin[:100]}"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] in MUTATING_METHODS:
            why = self._foreign(scope)
            if why is not None and not _given_token(scope, self._expected):
                await _refuse(
                    scope, receive, send, 403,
                    f"cross-origin request refused ({why}): state changes come from this"
                    " service's own pages, or from a script with 'Authorization: Bearer"
                    " <BBW_API_TOKEN>'",
                )
                return
        await self.app(scope, receive, send)


class LocalHostMiddleware:
    """400 for a ``Host`` header that names none of ``allowed`` (see the module docstring)."""

    def __init__(self, app: ASGIApp, *, allowed: Iterable[str]) -> None:
        self.app = app
        self._allowed = {host_name(h) for h in allowed}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] in ("http", "websocket"):
            host = host_name((_header(scope, b"host") or b"").decode("latin-1"))
            if host not in self._allowed:
                if scope["type"] == "http":
                    await _refuse(scope, receive, send, 400, "Invalid host header")
                else:
                    await send({"type": "websocket.close", "code": 1008})
                return
        await self.app(scope, receive, send)


def _shape_problem(body: bytes) -> str | None:
    """Why ``body`` is over a shape limit, or None.

    Counted on the raw text, so that no body is parsed to find it too big (parsing 1 MiB
    of 110,000 keys holds the interpreter ~0.15 s): a ``:``, ``,`` or bracket inside a
    string counts too, which no request of this API comes near.
    """
    if body.count(b":") > JSON_MAX_KEYS:
        return f"more than {JSON_MAX_KEYS} keys"
    if body.count(b",") > JSON_MAX_ITEMS:
        return f"more than {JSON_MAX_ITEMS} items"
    if body.count(b"{") + body.count(b"[") > JSON_MAX_CONTAINERS:
        return f"more than {JSON_MAX_CONTAINERS} objects and arrays (or nested deeper)"
    return None


class JsonShapeMiddleware:
    """422 for a JSON body over the key-count or nesting limit (module docstring)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in MUTATING_METHODS:
            await self.app(scope, receive, send)
            return
        content_type = _header(scope, b"content-type")
        if content_type is not None and b"json" not in content_type.lower():
            await self.app(scope, receive, send)  # FastAPI reads no content type as JSON
            return
        chunks: list[bytes] = []
        while True:
            message = await receive()
            if message["type"] != "http.request":
                await self.app(scope, _replay([message]), send)
                return
            chunks.append(message.get("body", b""))
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        problem = _shape_problem(body)
        if problem is not None:
            detail = [{"loc": ["body"], "msg": f"too large a JSON document: {problem}",
                       "type": "json_too_complex"}]
            await unprocessable(detail)(scope, receive, send)
            return
        await self.app(scope, _replay([{"type": "http.request", "body": body}], receive), send)


def _replay(messages: list[Message], then: Receive | None = None) -> Receive:
    """A ``receive`` that gives ``messages``, then defers to ``then`` (or waits)."""
    pending = list(messages)

    async def receive() -> Message:
        if pending:
            return pending.pop(0)
        if then is not None:
            return await then()
        return {"type": "http.disconnect"}

    return receive


class BodyLimitMiddleware:
    """413 for a request body over its limit.

    ``limit_for(method, path)`` gives ``(limit_bytes, what)``, ``what`` naming the limit
    in the 413 message.
    """

    def __init__(
        self, app: ASGIApp, *, limit_for: Callable[[str, str], tuple[int, str]]
    ) -> None:
        self.app = app
        self.limit_for = limit_for

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in MUTATING_METHODS:
            await self.app(scope, receive, send)
            return
        limit, what = self.limit_for(scope["method"], scope["path"])
        length = _content_length(scope)
        if length is not None and length > limit:
            if length <= limit + _DRAIN_BYTES:
                await _drain(receive)
            await _reply_too_large(scope, receive, send, what)
            return
        seen = 0
        too_large = started = replied = False

        async def reply() -> None:
            nonlocal replied
            if not replied:
                replied = True
                await _drain(receive, budget=_DRAIN_BYTES)
                await _reply_too_large(scope, receive, send, what)

        async def counting_receive() -> Message:
            nonlocal seen, too_large
            if too_large:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    too_large = True
                    raise _TooLargeError
            return message

        async def watching_send(message: Message) -> None:
            # whatever the app makes of the aborted body (FastAPI: a 400), answer 413
            nonlocal started
            if too_large:
                await reply()
                return
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counting_receive, watching_send)
        except _TooLargeError:
            if started:
                raise
        if too_large:
            await reply()


def _content_length(scope: Scope) -> int | None:
    raw = dict(scope["headers"]).get(b"content-length")
    try:
        return int(raw) if raw is not None else None
    except ValueError:
        return None


async def _drain(receive: Receive, *, budget: int | None = None) -> None:
    read = 0
    while True:
        message = await receive()
        if message["type"] != "http.request":
            return
        read += len(message.get("body", b""))
        if not message.get("more_body", False) or (budget is not None and read > budget):
            return


async def _reply_too_large(scope: Scope, receive: Receive, send: Send, what: str) -> None:
    response = JSONResponse(
        {"detail": f"request body is larger than {what}"},
        status_code=413, headers={"Connection": "close"},
    )
    await response(scope, receive, send)


def install_security(app: FastAPI, settings: Settings) -> None:
    """Add the middleware above to ``app`` in the right order."""
    upload = (
        settings.max_upload_bytes + MULTIPART_OVERHEAD,
        f"the upload limit of {settings.max_upload_mb:g} MiB (BBW_MAX_UPLOAD_MB)",
    )
    json_body = (JSON_BODY_LIMIT, f"the limit of {JSON_BODY_LIMIT // 1024} KiB for JSON bodies")

    def limit_for(method: str, path: str) -> tuple[int, str]:
        return upload if (method, path.rstrip("/")) == ("POST", "/laps") else json_body

    # Starlette runs the last one added first.
    app.add_middleware(JsonShapeMiddleware)
    app.add_middleware(BodyLimitMiddleware, limit_for=limit_for)
    token = settings.token()
    if token:
        app.add_middleware(TokenAuthMiddleware, token=token)
    app.add_middleware(SameOriginMiddleware, token=token, allowed_origins=settings.cors_origins)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware, allow_origins=list(settings.cors_origins),
            allow_methods=["GET", "POST", "PUT", "PATCH", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
        )
    if host_name(settings.host) in _LOOPBACK:
        app.add_middleware(LocalHostMiddleware, allowed=[*_LOOPBACK, settings.host])
