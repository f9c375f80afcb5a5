"""Request and response schemas of the REST API, split by role (Create / Update / Public).

The parameter sets are built from :func:`bbw.core.params.describe`, one optional field per
leaf of the parameter tree named by its dotted name, with its unit in the description and
its bounds (or choices) in the schema, so ``/docs`` shows every parameter and a request
is checked field by field: an unknown name, a value out of bounds, NaN or infinity, or a
boolean where a number belongs is a 422 naming the parameter.

The error bodies are documented too (:class:`ErrorPublic`, :class:`ValidationErrorPublic`):
each route lists the 4xx/5xx statuses it can answer with :func:`error_responses`, and a
file download its media type with :func:`file_response`.
"""

from __future__ import annotations

import math
from datetime import datetime
from enum import StrEnum
from typing import TYPE_CHECKING, Annotated, Any, Literal

from fastapi import Query
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    create_model,
    model_validator,
)
from pydantic.config import JsonDict

from bbw.core.params import describe
from bbw.server.db import ID_REGEX
from bbw.server.errors import InvalidInputError
from bbw.server.records import Status
from bbw.sessions.io.telemetry_mcap import FLOAT_FORMAT
from bbw.sessions.scenarios import SCENARIOS

__all__ = [
    "MAX_OFFSET",
    "NOT_LIVE_SETTABLE",
    "BatchCreate",
    "BrakingEventPublic",
    "CornerRowPublic",
    "CornerTablePublic",
    "ErrorPublic",
    "Health",
    "LapPublic",
    "LapSource",
    "Limit",
    "LiveParameterChange",
    "Offset",
    "ParameterChangePublic",
    "ParameterKind",
    "ParameterPatch",
    "ParameterRow",
    "ParameterSet",
    "ParametersPatch",
    "ParametersPublic",
    "ParametersUpdate",
    "ScenarioPublic",
    "SessionCreate",
    "SessionLabelsPatch",
    "SessionLinks",
    "SessionPublic",
    "STRICT_BODY",
    "SessionSummary",
    "ValidationErrorPublic",
    "ValidationIssue",
    "check_grid",
    "error_responses",
    "file_response",
    "overrides_of",
    "parameter_kind",
    "not_live_settable",
    "rounded",
]

#: The config of every request body: unknown fields refused, and strict types (``"3"`` is
#: not a number, ``"yes"`` or ``1`` not a boolean, a grid value ``"2.0"`` not a float).
STRICT_BODY = ConfigDict(extra="forbid", strict=True)
Id = Annotated[str, Field(pattern=ID_REGEX, description="an id given by this service")]
Scalar = bool | int | float | str
#: Largest ``offset`` of a list (SQLite takes 64-bit integers only; no list is this long).
MAX_OFFSET = 10**9
Limit = Annotated[int, Query(ge=1, le=1000, description="at most this many")]
Offset = Annotated[
    int, Query(ge=0, le=MAX_OFFSET, description="skip this many (newest first)")
]


#: What the API adds to the bounds of a parameter (see ``bbw.server.routes.meta.check_laps``).
_API_NOTES = {"scenario.laps": "at most BBW_MAX_SESSION_LAPS (default 20) through this API"}


class ParameterKind(StrEnum):
    """The kind of value a parameter takes (and of input the dashboard shows for it)."""

    FLOAT = "float"
    INT = "int"
    BOOL = "bool"
    CHOICE = "choice"


def parameter_kind(row: dict[str, Any]) -> ParameterKind:
    """The kind of a row of :func:`bbw.core.params.describe` (from its built-in value)."""
    if "choices" in row:
        return ParameterKind.CHOICE
    if isinstance(row["value"], bool):
        return ParameterKind.BOOL
    return ParameterKind.INT if isinstance(row["value"], int) else ParameterKind.FLOAT


def _no_bool(value: Any) -> Any:
    if isinstance(value, bool):
        raise ValueError("a boolean is not a number")
    return value


def _no_default(schema: JsonDict) -> None:
    schema.pop("default", None)


def _leaf(row: dict[str, Any], *, nullable: bool) -> tuple[Any, Any]:
    name = row["name"]
    doc = row.get("doc", "")
    extra: dict[str, Any] = {}
    kind: Any
    match parameter_kind(row):
        case ParameterKind.CHOICE:
            kind = Literal[tuple(row["choices"])]
            description = f"{doc}; one of {', '.join(row['choices'])} (default {row['value']!r})"
        case ParameterKind.BOOL:
            kind = bool
            description = f"{doc}; true or false (default {str(row['value']).lower()})"
        case number:
            base = int if number == ParameterKind.INT else float
            kind = Annotated[base, BeforeValidator(_no_bool)]
            extra = {"ge": row["min"], "le": row["max"]}
            if base is float:
                extra["allow_inf_nan"] = False
            description = (
                f"{doc} [{row['unit']}], {row['min']:g} to {row['max']:g}"
                f" (default {row['value']:g})"
            )
    if name in _API_NOTES:
        description += f"; {_API_NOTES[name]}"
    if nullable:
        kind = kind | None
        description += "; null resets it to the built-in default"
    field = Field(
        None, alias=name, title=name, description=description, json_schema_extra=_no_default,
        **extra,
    )
    return kind, field


def _parameter_model(model_name: str, *, nullable: bool, doc: str) -> type[BaseModel]:
    fields: dict[str, Any] = {
        row["name"].replace(".", "__"): _leaf(row, nullable=nullable) for row in describe()
    }
    model: type[BaseModel] = create_model(
        model_name, __config__=ConfigDict(**STRICT_BODY, populate_by_name=False),
        __doc__=doc, **fields,
    )
    return model


if TYPE_CHECKING:  # built from the parameter tree at import: to mypy, plain models

    class ParameterSet(BaseModel):
        """Dotted-name parameter overrides, e.g. ``{"plant.x_dz_mm": 2.2}``."""

    class ParameterPatch(BaseModel):
        """Like :data:`ParameterSet`, where ``null`` removes a stored override."""

else:
    ParameterSet = _parameter_model(
        "ParameterSet", nullable=False,
        doc="Parameter overrides by dotted name; every name is optional.",
    )
    ParameterPatch = _parameter_model(
        "ParameterPatch", nullable=True,
        doc="Changes to the stored defaults; null removes an override.",
    )


def overrides_of(model: BaseModel) -> dict[str, Any]:
    """The dotted-name overrides that a request actually gave."""
    return model.model_dump(by_alias=True, exclude_unset=True)


def check_grid(grid: dict[str, list[Any]]) -> None:
    """Validate every grid value as a parameter value; 422 at ``grid.<name>.<k>``."""
    for name, values in grid.items():
        for k, value in enumerate(values):
            try:
                ParameterSet.model_validate({name: value})
            except ValidationError as exc:
                msg = exc.errors()[0]["msg"]
                raise InvalidInputError(("body", "grid", name, k), msg, value=value) from None


# --------------------------------------------------------------------------- requests


SessionName = Annotated[str, Field(min_length=1, max_length=200)]
SessionTag = Annotated[str, Field(min_length=1, max_length=50)]
SessionTags = Annotated[list[SessionTag], Field(max_length=20)]
SessionNotes = Annotated[str, Field(max_length=10_000)]


class SessionLabelsPatch(BaseModel):
    """PATCH /sessions/{id}: what to change of its name, tags and notes (null clears)."""

    model_config = ConfigDict(extra="forbid")

    name: SessionName | None = Field(None, description="a name for the session")
    tags: SessionTags | None = Field(None, description="tags (replace the old ones)")
    notes: SessionNotes | None = Field(None, description="free text")


class SessionCreate(BaseModel):
    """A session to run: a built-in scenario or an uploaded lap."""

    model_config = STRICT_BODY

    name: SessionName | None = Field(None, description="a name for the session")
    tags: SessionTags = Field(default_factory=list, description="tags, at most 20")
    notes: SessionNotes | None = Field(None, description="free text")

    scenario: Literal[tuple(SCENARIOS)] | None = Field(  # type: ignore[valid-type]  # names known at import, not to mypy
        None, description="built-in scenario (GET /scenarios); give this or lap_id"
    )
    lap_id: Id | None = Field(None, description="an uploaded lap (POST /laps); or scenario")
    set: ParameterSet = Field(
        default_factory=ParameterSet,
        description="overrides on top of the stored defaults (GET /parameters)",
    )
    live: bool = Field(
        False, description="run at wall-clock pace, streaming to the viewer, taking "
        "PATCH /sessions/{id}/parameters while it runs"
    )

    @model_validator(mode="after")
    def _one_source(self) -> SessionCreate:
        if (self.scenario is None) == (self.lap_id is None):
            raise ValueError("give exactly one of scenario and lap_id")
        return self


class ParametersUpdate(BaseModel):
    """PUT /parameters: the complete set of stored defaults (replaces them)."""

    model_config = STRICT_BODY
    set: ParameterSet = Field(
        default_factory=ParameterSet, description="overrides new sessions start from"
    )


class ParametersPatch(BaseModel):
    """PATCH /parameters: changes merged into the stored defaults."""

    model_config = STRICT_BODY
    set: ParameterPatch = Field(
        default_factory=ParameterPatch, description="overrides to add, change or (null) remove"
    )


#: What a live session cannot change mid-run: dotted-name prefix -> why (the one table
#: PATCH /sessions/{id}/parameters checks and the OpenAPI describes).
NOT_LIVE_SETTABLE: dict[str, str] = {
    "scenario.": "the scenario's lever reference (track, laps, seed) is built when the run"
                 " starts",
}


def rounded(value: Any) -> Any:
    """``value`` with every float written as the telemetry files write it
    (:data:`~bbw.sessions.io.telemetry_mcap.FLOAT_FORMAT`, 12 significant digits): 0.205,
    not 0.20500000000000002. Dicts and lists are rounded inside; the rest is kept."""
    if isinstance(value, float):
        return float(FLOAT_FORMAT % value) if math.isfinite(value) else value
    if isinstance(value, dict):
        return {k: rounded(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [rounded(v) for v in value]
    return value


def not_live_settable(name: str) -> str | None:
    """Why parameter ``name`` cannot change in a running session, or None if it can."""
    return next((why for prefix, why in NOT_LIVE_SETTABLE.items()
                 if name.startswith(prefix)), None)


class LiveParameterChange(BaseModel):
    """PATCH /sessions/{id}/parameters: applied at the live session's next tick."""

    model_config = STRICT_BODY
    set: ParameterSet = Field(
        description="the parameters to change, at least one; not "
        + ", ".join(f"{prefix}*" for prefix in NOT_LIVE_SETTABLE) + " (422)"
    )

    @model_validator(mode="after")
    def _not_empty(self) -> LiveParameterChange:
        if not overrides_of(self.set):
            raise ValueError("set must name at least one parameter")
        return self


class BatchCreate(BaseModel):
    """Laps × a parameter grid, replayed with the engine of ``bbw replay``."""

    model_config = STRICT_BODY

    lap_ids: list[Id] = Field(min_length=1, max_length=1000, description="uploaded laps")
    set: ParameterSet = Field(
        default_factory=ParameterSet, description="overrides for every run"
    )
    grid: dict[str, Annotated[list[Scalar], Field(min_length=1, max_length=100)]] = Field(
        default_factory=dict,
        description="parameter -> values; every lap runs at every combination",
        max_length=8,
    )


# --------------------------------------------------------------------------- errors


class ErrorPublic(BaseModel):
    """Every error but a 422: one line saying what is wrong."""

    detail: str = Field(description="what is wrong, naming the item or the limit")


class ValidationIssue(BaseModel):
    """One problem with the input (FastAPI's shape)."""

    model_config = ConfigDict(extra="allow")
    loc: list[str | int] = Field(description='where, e.g. ["body", "set", "plant.x_dz_mm"]')
    msg: str = Field(description="what is wrong with it")
    type: str = Field(description="kind of problem, e.g. parameter_error")
    input: Any = Field(None, description="the value rejected (non-finite numbers as strings)")


class ValidationErrorPublic(BaseModel):
    """422: every problem with the field it is in, and all of them as one line."""

    detail: list[ValidationIssue]
    message: str = Field(description="the problems as one readable line")
    more: int | None = Field(
        None, ge=1, description="problems past the first 20, not listed (absent: none)"
    )


_ERRORS: dict[int, tuple[type[BaseModel], str]] = {
    401: (ErrorPublic, "no valid bearer token (only when BBW_API_TOKEN is set)"),
    404: (ErrorPublic, "no item with this id"),
    409: (ErrorPublic, "the item (or the server) is in the wrong state for this request"),
    413: (ErrorPublic, "request body over its limit (BBW_MAX_UPLOAD_MB, 1 MiB for JSON)"),
    422: (ValidationErrorPublic, "bad input, naming the field"),
    429: (ErrorPublic, "as many live sessions as BBW_MAX_LIVE_SESSIONS are running"),
    503: (ErrorPublic, "the service is starting or stopping, or the data folder cannot be"
                       " written (read-only, the database busy)"),
    403: (ErrorPublic, "a state change sent from another web page, without the token"),
    507: (ErrorPublic, "the disk of the data folder is full"),
}
#: What every state-changing route (those that list 401) can answer besides: a
#: cross-origin refusal, a full disk, a read-only data folder or a busy database.
_STATE_CHANGE_ERRORS = (403, 503, 507)


def error_responses(*status_codes: int) -> dict[int | str, dict[str, Any]]:
    """The ``responses=`` of a route that can answer these error statuses (with 401, a
    state-changing route: :data:`_STATE_CHANGE_ERRORS` too)."""
    if 401 in status_codes:
        status_codes = tuple(dict.fromkeys((*status_codes, *_STATE_CHANGE_ERRORS)))
    return {
        code: {"model": _ERRORS[code][0], "description": _ERRORS[code][1]}
        for code in status_codes
    }


def file_response(media_type: str, description: str) -> dict[int | str, dict[str, Any]]:
    """The ``responses=`` entry of a route that sends a file of ``media_type``."""
    binary = {"schema": {"type": "string", "format": "binary"}}
    return {200: {"description": description, "content": {media_type: binary}}}


# --------------------------------------------------------------------------- responses


class Health(BaseModel):
    """GET /health."""

    status: Literal["ok"] = "ok"
    version: str
    uptime_s: float = Field(ge=0, description="time since the server started [s]")
    max_loop_lag_ms: float = Field(
        ge=0, description="largest event-loop scheduling lag since start [ms]"
    )
    recent_max_loop_lag_ms: float = Field(ge=0, description="the same over the last 10 s [ms]")
    engine: dict[str, Any] = Field(description="workers, waiting/running/live sessions, batches")
    viewer: dict[str, Any] = Field(description="the Rerun viewer: running, pid, ports, url")


class ScenarioPublic(BaseModel):
    name: str
    description: str


class ParameterRow(BaseModel):
    """One leaf of the parameter tree."""

    name: str = Field(description="dotted name")
    type: ParameterKind
    value: Any = Field(description="default for new sessions (stored override or built-in)")
    builtin: Any = Field(description="built-in default")
    unit: str | None = None
    min: float | None = None
    max: float | None = None
    choices: list[str] | None = None
    doc: str = ""


class ParametersPublic(BaseModel):
    """The defaults new sessions start from."""

    overrides: dict[str, Any] = Field(description="stored overrides of the built-in values")
    parameters: list[ParameterRow]


class BrakingEventPublic(BaseModel):
    """KPIs of one braking event (docs/design.md §4.4)."""

    model_config = ConfigDict(extra="allow")
    event: int = Field(ge=0, description="index from 0")
    t_start_s: float | None = Field(None, description="start [s]")
    t_end_s: float | None = Field(None, description="end [s]")
    peak_p_ref_bar: float | None = Field(None, description="peak requested pressure [bar]")
    mse_bar2: float | None = Field(None, ge=0, description="mean squared error [bar²]")
    dead_zone_crossing_ms: float | None = Field(None, description="dead-zone crossing [ms]")
    overshoot_pct: float | None = Field(None, description="overshoot [%]")
    delay_ms: float | None = Field(None, description="delay [ms]")
    distance_m: float | None = Field(
        None, description="distance along the lap at the start [m]; null when the lap "
        "cannot be placed on its track (a scenario, a lap without distance or known track)")
    corner: str | None = Field(
        None, description='the corner braked for, e.g. "T1 Faro"; null outside every '
        "braking zone or when the lap cannot be placed")


class CornerRowPublic(BaseModel):
    """One corner across the laps (:class:`bbw.sessions.corners.CornerRowJson`)."""

    corner: str = Field(description='the corner braked for, e.g. "T1 Faro"')
    distance_m: float | None = Field(description="mean start of its events [m]")
    laps: int = Field(ge=0, description="laps with a value here")
    mean: float | None
    worst: float | None
    worst_lap: str | None
    reference: float | None = Field(description="the reference lap's value")
    per_lap: dict[str, float | None] = Field(description="lap -> the worst event's value")
    delta: dict[str, float | None] = Field(description="lap -> value minus the reference's")


class CornerTablePublic(BaseModel):
    """The per-corner table of a batch grid point or of a session
    (:func:`bbw.sessions.corners.corner_table`)."""

    kpi: str = Field(description="the event KPI compared (larger is worse)")
    reference_lap: str | None = Field(description="the lap the deltas are taken against")
    laps: list[str]
    corners: list[CornerRowPublic] = Field(description="in lap order")


class ParameterChangePublic(BaseModel):
    """A parameter changed during a live session."""

    t_s: float = Field(ge=0, description="simulated time of the first tick it applied to [s]")
    name: str
    old: Any
    new: Any


class SessionLinks(BaseModel):
    telemetry_mcap: str
    telemetry_csv: str
    recording_rrd: str


class LapSource(BaseModel):
    """The uploaded lap a session or batch replays, named as it was uploaded."""

    id: str
    filename: str = Field(description="name it was uploaded with")
    metadata: dict[str, str] = Field(
        description="its bbw.lap record: track, lap, rider, date where known")


class SessionSummary(BaseModel):
    """A session in a list."""

    id: str
    name: str | None = Field(description="the name it was given, if any")
    tags: list[str] = Field(description="its tags")
    notes: str | None = Field(description="its notes")
    status: Status
    scenario: str | None = Field(description="scenario name, or null for a lap")
    lap_id: str | None
    lap: LapSource | None = Field(
        None, description="the lap replayed; null for a scenario or once the lap is deleted")
    live: bool
    set: dict[str, Any] = Field(description="overrides given with the request")
    overrides: dict[str, Any] = Field(description="overrides in force: defaults + set")
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    progress_t_s: float | None = Field(description="simulated time reached [s]")
    duration_s: float | None = Field(description="simulated duration [s]")
    kpis: dict[str, Any] | None = Field(description="whole-run KPIs, units in the keys")
    error: str | None = Field(description="why it failed or was interrupted")
    stopped: bool = Field(description="a live session ended by POST /stop")
    attempts: int = Field(ge=1, description="1 + number of resubmits")
    viewer: dict[str, Any] | None = Field(
        description="streaming to the viewer: streamed, error; live sessions also"
        " sent_chunks, dropped_chunks, dropped_s (simulated seconds not shown because"
        " the viewer fell behind or was away) and reconnects")
    viewer_url: str | None = Field(description="web viewer on the live gRPC stream")
    recording_viewer_url: str | None = Field(description="web viewer on this recording.rrd")
    links: SessionLinks


class SessionPublic(SessionSummary):
    """A session with its events and parameter changes."""

    events: list[BrakingEventPublic] | None = Field(
        description="braking events: [] until the run is done; null if it failed")
    parameter_changes: list[ParameterChangePublic] | None = Field(
        description="parameter changes so far (live sessions); null if it failed")
    corners: CornerTablePublic | None = Field(
        None, description="the events' mse_bar2 per corner of the track; null when no "
        "event has a corner")


class LapPublic(BaseModel):
    """An uploaded lever reference."""

    id: str
    filename: str = Field(description="name it was uploaded with (display only)")
    format: Literal["mcap", "csv"]
    size_bytes: int = Field(ge=0)
    samples: int = Field(ge=2)
    duration_s: float = Field(ge=0, description="first to last sample [s]")
    rate_hz: float = Field(gt=0, description="median sample rate [Hz]")
    metadata: dict[str, str] = Field(description="the bbw.lap record: track, lap, rider, date")
    has_measured: bool = Field(description="carries measured /bbw/telemetry")
    created_at: datetime
