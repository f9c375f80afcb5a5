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
==================================================  ======

A 422 body is FastAPI's shape, ``{"detail": [{"loc", "msg", "type", "input"}]}``, plus
``"message"``: the same as one readable line. Other errors are ``{"detail": "..."}``.
Non-finite numbers in a body (a NaN that was rejected, say) are written as strings so the
body stays strict JSON.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Awaitable, Callable, Sequence
from typing import Any, TypeVar

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException

from bbw.core.errors import ParameterError
from bbw.sessions.errors import SessionsError
from bbw.sessions.scenarios import UnknownScenarioError

__all__ = [
    "CapacityError",
    "ConflictError",
    "InvalidInputError",
    "NotFoundError",
    "PayloadTooLargeError",
    "ServiceError",
    "UnavailableError",
    "install_error_handlers",
    "parameter_error",
    "strict_json",
]

_log = logging.getLogger("bbw.server")
_E = TypeVar("_E", bound=Exception)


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


def _unprocessable(detail: list[dict[str, Any]]) -> JSONResponse:
    detail = strict_json(jsonable_encoder(detail))
    for item in detail:
        loc = item.get("loc") or []
        if item.get("type") == "extra_forbidden" and len(loc) >= 2 and loc[-2] == "set":
            item["msg"] = "unknown parameter (GET /parameters lists them all)"
    message = "; ".join(_line(item) for item in detail)
    return JSONResponse(status_code=422, content={"detail": detail, "message": message})


async def _on_validation(request: Request, exc: RequestValidationError) -> JSONResponse:
    return _unprocessable(list(exc.errors()))


async def _on_http(request: Request, exc: HTTPException) -> Response:
    if exc.status_code == 400:  # FastAPI and Starlette: a body that cannot be parsed
        detail = str(exc.detail).rstrip(".")
        return _unprocessable(
            [{"loc": ["body"], "msg": f"cannot be parsed ({detail})", "type": "body_unparsable"}]
        )
    return await http_exception_handler(request, exc)


async def _on_invalid(request: Request, exc: InvalidInputError) -> JSONResponse:
    return _unprocessable(exc.detail())


async def _on_parameter(request: Request, exc: ParameterError) -> JSONResponse:
    return _unprocessable(parameter_error(exc).detail())


async def _on_scenario(request: Request, exc: UnknownScenarioError) -> JSONResponse:
    return _unprocessable(
        InvalidInputError(("body", "scenario"), str(exc), value=exc.name).detail()
    )


async def _on_sessions(request: Request, exc: SessionsError) -> JSONResponse:
    return _unprocessable([{"loc": ["body"], "msg": str(exc), "type": type(exc).__name__}])


async def _on_service(request: Request, exc: ServiceError) -> JSONResponse:
    return JSONResponse(status_code=exc.status_code, content={"detail": str(exc)})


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
    _on(app, Exception, _on_unexpected)
