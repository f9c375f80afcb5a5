"""Middleware that guards the API: bearer token, body size, host names, CORS.

- :class:`TokenAuthMiddleware`: with ``BBW_API_TOKEN`` set, every POST/PUT/PATCH/DELETE
  needs ``Authorization: Bearer <token>`` (compared in constant time), else 401 before
  the body is read. Reads stay open.
- :class:`BodyLimitMiddleware`: a request body over its limit gets 413, told by
  ``Content-Length`` or counted while streaming, before the route sees it. A body
  somewhat over the limit is read and dropped first, so that the client gets the 413
  rather than a connection reset.
- :func:`install_security`: the above, trusted ``Host`` names (loopback names when bound
  to a loopback address, against DNS rebinding), and CORS only for ``cors_origins``.
"""

from __future__ import annotations

import hmac
from collections.abc import Callable

from fastapi import FastAPI
from starlette.middleware.cors import CORSMiddleware
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from bbw.server.settings import Settings

__all__ = [
    "JSON_BODY_LIMIT",
    "MULTIPART_OVERHEAD",
    "MUTATING_METHODS",
    "BodyLimitMiddleware",
    "TokenAuthMiddleware",
    "install_security",
]

MUTATING_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
_LOOPBACK = {"127.0.0.1", "localhost", "::1"}
#: Bytes past the limit that are still read (and dropped) to answer 413 cleanly.
_DRAIN_BYTES = 64 * 1024 * 1024
#: Limit of JSON bodies (every route but uploads) [bytes].
JSON_BODY_LIMIT = 1024 * 1024
#: Room for the multipart framing around an uploaded file [bytes].
MULTIPART_OVERHEAD = 64 * 1024


class _TooLargeError(Exception):
    pass


class TokenAuthMiddleware:
    """401 for a mutating request without the bearer token."""

    def __init__(self, app: ASGIApp, *, token: str) -> None:
        self.app = app
        self._expected = f"Bearer {token}".encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] in MUTATING_METHODS:
            given = dict(scope["headers"]).get(b"authorization", b"")
            if not hmac.compare_digest(given, self._expected):
                response = JSONResponse(
                    {"detail": "this route needs 'Authorization: Bearer <BBW_API_TOKEN>'"},
                    status_code=401, headers={"WWW-Authenticate": "Bearer"},
                )
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)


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
    app.add_middleware(BodyLimitMiddleware, limit_for=limit_for)
    token = settings.token()
    if token:
        app.add_middleware(TokenAuthMiddleware, token=token)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware, allow_origins=list(settings.cors_origins),
            allow_methods=["GET", "POST", "PUT", "PATCH", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
        )
    if settings.host in _LOOPBACK:
        hosts: list[str] = sorted(_LOOPBACK - {"::1"})
        app.add_middleware(TrustedHostMiddleware, allowed_hosts=hosts)
