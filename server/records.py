"""The records of the store: statuses, session files, and one dataclass per table row.

Rows come out of SQLite as :class:`SessionRow`, :class:`LapRow`, :class:`BatchRow` and
:class:`BatchRunRow`, with their JSON columns decoded and their flags as booleans; the
routes build the API views (:mod:`bbw.server.schemas`) from them. The statuses and the
session file names are defined here once; the store's SQL, the schemas (and so the
OpenAPI document) and the dashboard page take them from here.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, NotRequired, Self, TypedDict

from bbw.sessions.runner import ParameterChange

__all__ = [
    "ACTIVE_STATUSES",
    "ENDED_STATUSES",
    "RESUBMITTABLE_STATUSES",
    "BatchRow",
    "BatchRunRow",
    "LapInfo",
    "LapRow",
    "RunResult",
    "SessionFile",
    "SessionOutcome",
    "SessionRow",
    "Status",
    "SessionLabels",
    "ViewerReport",
    "sql_list",
]


class Status(StrEnum):
    """Where a session, a batch or one run of a batch is in its life."""

    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    INTERRUPTED = "interrupted"


#: Work that has not ended.
ACTIVE_STATUSES = frozenset({Status.QUEUED, Status.RUNNING})
#: Runs of a batch that have ended and count as done (ok or failed).
ENDED_STATUSES = frozenset({Status.DONE, Status.FAILED})
#: What ``POST .../resubmit`` accepts.
RESUBMITTABLE_STATUSES = frozenset({Status.INTERRUPTED, Status.FAILED})


def sql_list(statuses: frozenset[Status]) -> str:
    """``"'queued', 'running'"``: statuses as an SQL list (constants, never user input)."""
    return ", ".join(f"'{s.value}'" for s in sorted(statuses))


class SessionFile(StrEnum):
    """The files of a ``done`` session, in ``sessions/<id>/`` and at
    ``/sessions/{id}/<name>``."""

    TELEMETRY_MCAP = "telemetry.mcap"
    TELEMETRY_CSV = "telemetry.csv"
    RECORDING_RRD = "recording.rrd"

    @property
    def link(self) -> str:
        """Its key in a session's ``links``: ``telemetry_mcap``..."""
        return self.value.replace(".", "_")


class RunResult(TypedDict):
    """The outcome of one run of a batch, as the batch process reports it."""

    ok: bool
    error: str | None
    kpis: dict[str, Any] | None
    events: list[dict[str, Any]] | None


class ViewerReport(TypedDict):
    """Whether a session reached the Rerun viewer (the ``viewer`` column).

    A live session also says how much of its stream went out (``sent_chunks``) and how
    much was dropped because the viewer fell behind or was away (``dropped_chunks``,
    covering ``dropped_s`` of simulated time) and how often the stream was opened again
    after the viewer came back (``reconnects``); a whole run sends all at once and leaves
    them out.
    """

    streamed: bool
    error: str | None
    sent_chunks: NotRequired[int]
    dropped_chunks: NotRequired[int]
    dropped_s: NotRequired[float]
    reconnects: NotRequired[int]


_JSON_FIELDS = frozenset({
    "request_set", "overrides", "kpis", "events", "parameter_changes", "viewer", "metadata",
    "lap_ids", "grid", "grid_point",
})
_BOOL_FIELDS = frozenset({"live", "stopped", "has_measured"})


def _fields(row: sqlite3.Row) -> dict[str, Any]:
    """A row's columns with the JSON ones decoded and the flags as booleans."""
    out = dict(row)
    for key, value in out.items():
        if key in _JSON_FIELDS and value is not None:
            out[key] = json.loads(value)
        elif key in _BOOL_FIELDS:
            out[key] = bool(value)
        elif key == "status":
            out[key] = Status(value)
    return out


@dataclass(frozen=True)
class SessionOutcome:
    """What a finished run produced, as the store keeps it (strict JSON values)."""

    kpis: dict[str, Any]
    events: list[dict[str, Any]]
    parameter_changes: list[ParameterChange]
    duration_s: float
    viewer: ViewerReport | None = None
    stopped: bool = False


class _Row:
    @classmethod
    def from_row(cls, row: sqlite3.Row) -> Self:
        """The record of an SQLite row of its table."""
        return cls(**_fields(row))


@dataclass(frozen=True)
class SessionRow(_Row):
    """A row of ``sessions``: the request, the status and what the run produced.

    ``events`` and ``parameter_changes`` are None in lists
    (:meth:`bbw.server.store.Store.list_sessions`).
    Times are UNIX seconds.
    """

    id: str
    created_at: float
    status: Status
    scenario: str | None
    lap_id: str | None
    live: bool
    request_set: dict[str, Any]
    overrides: dict[str, Any]
    started_at: float | None = None
    finished_at: float | None = None
    progress_t_s: float | None = None
    duration_s: float | None = None
    kpis: dict[str, Any] | None = None
    events: list[dict[str, Any]] | None = None
    parameter_changes: list[ParameterChange] | None = None
    error: str | None = None
    stopped: bool = False
    viewer: ViewerReport | None = None
    attempts: int = 1


@dataclass(frozen=True)
class SessionLabels:
    """What the user calls a session (the ``session_labels`` table)."""

    name: str | None = None
    tags: tuple[str, ...] = ()
    notes: str | None = None


@dataclass(frozen=True)
class LapInfo:
    """What an uploaded lever reference that reads back is (checked in a worker)."""

    format: str
    samples: int
    duration_s: float
    rate_hz: float
    metadata: dict[str, str]
    has_measured: bool


@dataclass(frozen=True)
class LapRow(LapInfo, _Row):
    """A row of ``laps``: an uploaded lever reference (its file is ``laps/<id>.<format>``),
    with the name it was uploaded with and its size."""

    id: str
    created_at: float
    filename: str
    size_bytes: int


@dataclass(frozen=True)
class BatchRow(_Row):
    """A row of ``batches`` with the counts of its runs: ``done`` (ended, ok or failed) and
    ``failed``."""

    id: str
    created_at: float
    status: Status
    lap_ids: list[str]
    request_set: dict[str, Any]
    overrides: dict[str, Any]
    grid: dict[str, list[Any]]
    total: int
    done: int
    failed: int
    started_at: float | None = None
    finished_at: float | None = None
    error: str | None = None


@dataclass(frozen=True)
class BatchRunRow(_Row):
    """A row of ``batch_runs``: one lap at one grid point."""

    batch_id: str
    idx: int
    lap_id: str
    grid_point: dict[str, Any]
    status: Status
    kpis: dict[str, Any] | None = None
    events: list[dict[str, Any]] | None = None
    error: str | None = None
    finished_at: float | None = None
