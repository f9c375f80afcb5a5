"""``/health``, ``/scenarios`` and ``/parameters`` (the defaults of new sessions)."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter
from starlette.concurrency import run_in_threadpool

from bbw.core.errors import ParameterError
from bbw.core.params import Params, describe, with_overrides
from bbw.server.deps import State
from bbw.server.errors import InvalidInputError, parameter_error
from bbw.server.schemas import (
    Health,
    ParameterRow,
    ParametersPatch,
    ParametersPublic,
    ParametersUpdate,
    ScenarioPublic,
    error_responses,
    overrides_of,
    parameter_kind,
)
from bbw.sessions.scenarios import SCENARIOS
from bbw.sessions.version import package_version

__all__ = ["LAPS_PARAMETER", "check_laps", "checked_overrides", "router"]

router = APIRouter(tags=["service"])
_BUILTIN = {row["name"]: row for row in describe()}
_VERSION = package_version()
#: The parameter that sets how long a ``stint`` runs (bounded by ``BBW_MAX_SESSION_LAPS``).
LAPS_PARAMETER = "scenario.laps"


def check_laps(laps: Any, max_laps: int, loc: tuple[str | int, ...]) -> None:
    """422 at ``loc`` if ``laps`` is more than one session may run on this server.

    ``laps`` is a validated value as the request gave it (``21`` or ``21.0``).
    """
    if isinstance(laps, int | float) and not isinstance(laps, bool) and laps > max_laps:
        raise InvalidInputError(
            loc, f"{laps} laps is more than this server runs in one session"
            f" (BBW_MAX_SESSION_LAPS={max_laps})", value=laps, kind="parameter_error",
        )


def checked_overrides(overrides: dict[str, Any], *loc: str | int, max_laps: int) -> Params:
    """The tree with ``overrides`` applied; 422 at ``loc + name`` if it is rejected.

    Parameters
    ----------
    overrides : dict
        Dotted name -> value.
    *loc : str or int
        Where the overrides are in the request (default ``("body", "set")``).
    max_laps : int
        Largest ``scenario.laps`` accepted (``Settings.max_session_laps``).
    """
    prefix = loc or ("body", "set")
    try:
        params = with_overrides(Params(), overrides)
    except ParameterError as exc:
        raise parameter_error(exc, *prefix) from None
    check_laps(params.scenario.laps, max_laps, (*prefix, LAPS_PARAMETER))
    return params


def _parameters(defaults: dict[str, Any], max_laps: int) -> ParametersPublic:
    """The rows of every parameter, with the bound this server puts on ``scenario.laps``."""
    try:
        rows = describe(with_overrides(Params(), defaults))
    except ParameterError:  # stored defaults that a newer core no longer takes
        rows = describe()
    out = []
    for row in rows:
        builtin = _BUILTIN.get(row["name"], row)
        row = {**row, "type": parameter_kind(builtin), "builtin": builtin["value"]}
        if row["name"] == LAPS_PARAMETER:
            row["max"] = min(row["max"], max_laps)
        out.append(ParameterRow(**row))
    return ParametersPublic(overrides=defaults, parameters=out)


@router.get("/health", response_model=Health, summary="Service status",
            responses=error_responses(503))
async def health(state: State) -> Health:
    """Liveness, version, event-loop lag, the engine's queues and the viewer."""
    viewer = state.viewer.status() if state.viewer is not None else {"enabled": False,
                                                                     "running": False}
    return Health(
        version=_VERSION,
        uptime_s=time.monotonic() - state.started_at,
        max_loop_lag_ms=state.monitor.max_ms,
        recent_max_loop_lag_ms=state.monitor.recent_max_ms,
        engine=state.engine.stats(),
        viewer=viewer,
    )


@router.get("/scenarios", response_model=list[ScenarioPublic], summary="Built-in scenarios")
async def scenarios() -> list[ScenarioPublic]:
    """The scenarios a session can run (docs/design.md §4.5)."""
    return [ScenarioPublic(name=s.name, description=s.description) for s in SCENARIOS.values()]


@router.get("/parameters", response_model=ParametersPublic, summary="Defaults of new sessions",
            responses=error_responses(503))
async def get_parameters(state: State) -> ParametersPublic:
    """Every parameter with its unit, bounds, built-in value and the stored default."""
    return _parameters(state.store.parameter_defaults(), state.settings.max_session_laps)


@router.put("/parameters", response_model=ParametersPublic, summary="Replace the defaults",
            responses=error_responses(401, 413, 422, 503))
async def put_parameters(body: ParametersUpdate, state: State) -> ParametersPublic:
    """Replace the stored overrides that new sessions start from.

    The same checks as a session's ``set``, ``scenario.laps`` at most
    ``BBW_MAX_SESSION_LAPS`` included.
    """
    overrides = overrides_of(body.set)
    checked_overrides(overrides, max_laps=state.settings.max_session_laps)
    await run_in_threadpool(state.store.set_parameter_defaults, overrides)
    return _parameters(overrides, state.settings.max_session_laps)


@router.patch("/parameters", response_model=ParametersPublic, summary="Change the defaults",
              responses=error_responses(401, 413, 422, 503))
async def patch_parameters(body: ParametersPatch, state: State) -> ParametersPublic:
    """Merge changes into the stored overrides; ``null`` removes one.

    The merged overrides are checked as in ``PUT /parameters``.
    """
    merged = dict(state.store.parameter_defaults())
    for name, value in overrides_of(body.set).items():
        if value is None:
            merged.pop(name, None)
        else:
            merged[name] = value
    checked_overrides(merged, max_laps=state.settings.max_session_laps)
    await run_in_threadpool(state.store.set_parameter_defaults, merged)
    return _parameters(merged, state.settings.max_session_laps)
