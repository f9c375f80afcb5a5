"""The exceptions of the service and their one mapping to HTTP statuses.

Everything a request can get wrong ends as a 4xx with a message that names the field:

==================================================  ======
exception                                           status
==================================================  ======
:class:`bbw.core.errors.ParameterError`                 422 (``loc`` = the parameter name)
:class:`bbw.sessions.scenarios.UnknownScenarioError`    422 (``loc`` = ``scenario``)
:class:`bbw.sessions.errors.SessionsError`              422
:class:`InvalidInputError`                          422
pydantic's ``RequestValidationError``               422
a body that cannot be parsed (HTTP 400 of FastAPI)  422 (``loc`` = ``body``)
:class:`NotFoundError` (unknown or malformed id)    404
:class:`ConflictError` (wrong state)                409
:class:`PayloadTooLargeError`                       413
:class:`CapacityError` (too many live sessions)     429
:class:`UnavailableError`                           503
the disk of the data folder full (``ENOSPC``,         507
SQLite "database or disk is full")
the data folder read-only or the database busy        503
(``EROFS``, ``EACCES``, SQLite "locked"/"readonly")
==================================================  ======

A 422 lists at most :data:`MAX_PROBLEMS` problems, then how many more there were. A storage
failure answers one line naming the cause, with ``Retry-After`` on a 503; the
transaction it interrupted is rolled back and the files of the request removed, so
nothing half-written stays, and reads keep answering.

A 422 body is FastAPI's shape, ``{"detail": [{"loc", "msg", "type", "input"}]}``, plus
``"message"``: the same as one readable line. Other errors are ``{"detail": "..."}``.
Non-finite numbers in a body (a NaN that was rejected, say) are written as strings so the
body stays strict JSON.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import sqlite3
from collections.abc import Awaitable, Callable, Sequence
from typing import Any, TypeVar

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException

from bbw.core.errors import ParameterError
from bbw.sessions.errors import SessionsError, one_line
from bbw.sessions.scenarios import UnknownScenarioError

__all__ = [
    "CapacityError",
    "ConflictError",
    "MAX_PROBLEMS",
    "InvalidInputError",
    "NotFoundError",
    "PayloadTooLargeError",
    "ServiceError",
    "UnavailableError",
    "install_error_handlers",
    "parameter_error",
    "storage_failure",
    "strict_json",
    "unprocessable",
]

_log = logging.getLogger("bbw.server")
_E = TypeVar("_E", bound=Exception)
#: The most problems a 422 lists; the rest are counted ("and 3 more").
MAX_PROBLEMS = 20
#: Seconds a client is told to wait after a 503 of a busy or read-only store.
_RETRY_AFTER_S = 5
_DISK_FULL = (errno.ENOSPC, errno.EDQUOT)
_READ_ONLY = (errno.EROFS, errno.EACCES, errno.EPERM)


class ServiceError(Exception):
    """Root of the errors raised on purpose by :mod:`bbw.server`."""

    status_code = 500


class NotFoundError(ServiceError):
    """No ``kind`` with this id (or the id is not one of ours)."""

    status_code = 404

    def __init__(self, kind: str, item_id: str) -> None:
        self.kind = kind
        self.item_id = item_id
        shown = item_id if len(item_id) <= 64 else item_id[:61] + "..."
        super().__init__(f"no {kind} with id {shown!r}")


class ConflictError(ServiceError):
    """The request does not fit the state of the item (e.g. PATCH to a finished session)."""

    status_code = 409


class PayloadTooLargeError(ServiceError):
    """A request body over the configured limit."""

    status_code = 413


class CapacityError(ServiceError):
    """Too many live sessions at once."""

    status_code = 429


class UnavailableError(ServiceError):
    """A part of the service that is not running (e.g. the viewer)."""

    status_code = 503


class InvalidInputError(ServiceError):
    """Bad input found after parsing, with the location of the field.

    Parameters
    ----------
    loc : sequence of str or int
        Where the field is, e.g. ``("body", "lap_ids", 2)``.
    msg : str
        What is wrong with it.
    value : object, optional
        The value that was rejected.
    kind : str
        Error type, e.g. ``"parameter_error"``.
    """

    status_code = 422

    def __init__(
        self, loc: Sequence[str | int], msg: str, *, value: Any = None, kind: str = "value_error"
    ) -> None:
        self.loc = tuple(loc)
        self.msg = msg
        self.value = value
        self.kind = kind
        super().__init__(f"{'.'.join(str(p) for p in self.loc[1:] or self.loc)}: {msg}")

    def detail(self) -> list[dict[str, Any]]:
        """The FastAPI-shaped detail list."""
        return [{"loc": list(self.loc), "msg": self.msg, "type": self.kind, "input": self.value}]


def parameter_error(exc: ParameterError, *loc_prefix: str | int) -> InvalidInputError:
    """A :class:`ParameterError` as an :class:`InvalidInputError` at ``loc_prefix + name``."""
    prefix = loc_prefix or ("body", "set")
    return InvalidInputError(
        (*prefix, exc.name), str(exc), value=exc.value, kind="parameter_error"
    )


def strict_json(value: Any) -> Any:
    """``value`` with non-finite floats as strings (``"nan"``, ``"inf"``) for strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, dict):
        return {str(k): strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    return value


def _loc_text(loc: Sequence[Any]) -> str:
    parts = [str(p) for p in loc]
    if parts and parts[0] in ("body", "query", "path", "header"):
        parts = parts[1:] or parts
    return ".".join(parts)


def _line(item: dict[str, Any]) -> str:
    text = f"{_loc_text(item.get('loc', ()))}: {item.get('msg', '')}"
    value = item.get("input")
    shown = json.dumps(value)  # JSON, as the client sent it: false, null, "x"
    if value is not None and not isinstance(value, dict | list) and len(shown) < 80:
        text += f" (got {shown})"
    return text


def unprocessable(detail: Sequence[dict[str, Any]]) -> JSONResponse:
    """The 422 of ``detail``: its first :data:`MAX_PROBLEMS` items, then a count."""
    more = max(0, len(detail) - MAX_PROBLEMS)
    shown: list[dict[str, Any]] = strict_json(jsonable_encoder(list(detail[:MAX_PROBLEMS])))
    for item in shown:
        loc = item.get("loc") or []
        if item.get("type") == "extra_forbidden" and len(loc) >= 2 and loc[-2] == "set":
            item["msg"] = "unknown parameter (GET /parameters lists them all)"
    message = "; ".join(_line(item) for item in shown)
    if more:
        message += f"; and {more} more"
    content: dict[str, Any] = {"detail": shown, "message": message}
    if more:
        content["more"] = more
    return JSONResponse(status_code=422, content=content)



async def _on_validation(request: Request, exc: RequestValidationError) -> JSONResponse:
    return unprocessable(exc.errors())


async def _on_http(request: Request, exc: HTTPException) -> Response:
    if exc.status_code == 400:  # FastAPI and Starlette: a body that cannot be parsed
        detail = str(exc.detail).rstrip(".")
        return unprocessable(
            [{"loc": ["body"], "msg": f"cannot be parsed ({detail})", "type": "body_unparsable"}]
        )
    return await http_exception_handler(request, exc)


async def _on_invalid(request: Request, exc: InvalidInputError) -> JSONResponse:
    return unprocessable(exc.detail())


async def _on_parameter(request: Request, exc: ParameterError) -> JSONResponse:
    return unprocessable(parameter_error(exc).detail())


async def _on_scenario(request: Request, exc: UnknownScenarioError) -> JSONResponse:
    return unprocessable(
        InvalidInputError(("body", "scenario"), str(exc), value=exc.name).detail()
    )


async def _on_sessions(request: Request, exc: SessionsError) -> JSONResponse:
    return unprocessable([{"loc": ["body"], "msg": str(exc), "type": type(exc).__name__}])


async def _on_service(request: Request, exc: ServiceError) -> JSONResponse:
    return JSONResponse(status_code=exc.status_code, content={"detail": str(exc)})


def storage_failure(exc: BaseException) -> tuple[int, str] | None:
    """``(status, one line)`` if ``exc`` is the disk or the database failing, else None.

    507 for a full disk (``ENOSPC``, ``EDQUOT``, SQLite ``SQLITE_FULL``); 503 for a
    read-only or unwritable data folder, or a database that another process holds.
    """
    if isinstance(exc, sqlite3.OperationalError):
        text = str(exc).lower()
        if "full" in text:
            return 507, "the disk of the data folder is full (the database cannot grow)"
        if "readonly" in text or "read-only" in text:
            return 503, "the data folder is read-only: the database cannot be written"
        if "locked" in text or "busy" in text:
            return 503, "the database is busy (held by another process): try again"
        if "disk i/o" in text or "unable to open" in text:
            return 503, f"the database cannot be written ({one_line(exc)})"
        return None
    if isinstance(exc, OSError):
        where = f" ({exc.strerror})" if exc.strerror else ""
        if exc.errno in _DISK_FULL:
            return 507, f"the disk of the data folder is full{where}"
        if exc.errno in _READ_ONLY:
            return 503, f"the data folder cannot be written{where}"
        if exc.errno == errno.EIO:
            return 503, f"the disk of the data folder failed{where}"
    return None


async def _on_storage(request: Request, exc: Exception) -> JSONResponse:
    known = storage_failure(exc)
    if known is None:
        return await _on_unexpected(request, exc)
    status, line = known
    _log.warning("%s %s: %d, %s", request.method, request.url.path, status, line)
    headers = {"Retry-After": str(_RETRY_AFTER_S)} if status == 503 else None
    return JSONResponse(status_code=status, content={"detail": line}, headers=headers)


async def _on_unexpected(request: Request, exc: Exception) -> JSONResponse:
    _log.exception("unexpected error on %s %s", request.method, request.url.path)
    return JSONResponse(status_code=500, content={"detail": "internal error (see the log)"})


def _on(
    app: FastAPI, kind: type[_E], handle: Callable[[Request, _E], Awaitable[Response]]
) -> None:
    """Register ``handle`` for ``kind`` (Starlette types every handler for Exception)."""

    async def handler(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, kind), "Starlette calls it for its own kind only"
        return await handle(request, exc)

    app.add_exception_handler(kind, handler)


def install_error_handlers(app: FastAPI) -> None:
    """Register the mapping above on ``app``."""
    _on(app, RequestValidationError, _on_validation)
    _on(app, HTTPException, _on_http)
    _on(app, InvalidInputError, _on_invalid)
    _on(app, ParameterError, _on_parameter)
    _on(app, UnknownScenarioError, _on_scenario)
    _on(app, SessionsError, _on_sessions)
    _on(app, ServiceError, _on_service)
    # handled here, not by the catch-all: the connection stays open for the next request
    _on(app, sqlite3.OperationalError, _on_storage)
    _on(app, OSError, _on_storage)
    _on(app, Exception, _on_unexpected)
