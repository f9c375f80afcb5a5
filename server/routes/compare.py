"""``/sessions/compare``: one Rerun recording overlaying two or more finished sessions.

``POST /sessions/compare`` with ``{"session_ids": [...]}`` (ids, never paths) reads the
telemetry of each session and writes one recording
(:func:`bbw.sessions.io.rerun_output.write_laps_rrd`) with the sessions overlaid under
``/laps/{k}``, each labelled by its name (its lap file or scenario when it has none), on
``lap_distance`` when every session replays a lap placed on its track
(:mod:`bbw.sessions.corners`), else on ``lap_time``. The answer links the recording and
the web viewer opened on it, and says whether the sessions followed different lever
references (then KPI deltas compare different requests, not controllers).
Comparisons are derived data: they live in ``comparisons/<id>.rrd`` of the data directory
and can be made again at any time.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from bbw.server.deps import AppState, State
from bbw.server.errors import ConflictError, InvalidInputError, NotFoundError
from bbw.server.records import SessionFile, SessionRow, Status
from bbw.server.schemas import error_responses, file_response
from bbw.server.store import check_id, new_id
from bbw.sessions.corners import annotate_events, place_lap
from bbw.sessions.io.lever import read_lever
from bbw.sessions.io.rerun_output import LapSeries, write_laps_rrd
from bbw.sessions.io.telemetry_mcap import read_telemetry_mcap

__all__ = ["MAX_SESSIONS", "P_REF_TOLERANCE_BAR", "router"]

router = APIRouter(prefix="/sessions", tags=["sessions"], responses=error_responses(422, 503))
#: Most sessions one comparison overlays (the overlay palette has eight colours).
MAX_SESSIONS = 8
#: Two sessions followed the same lever reference if their ``p_ref_bar`` columns are as
#: long and agree to this [bar]: the telemetry MCAP keeps 12 significant digits.
P_REF_TOLERANCE_BAR = 1e-6
_FOLDER = "comparisons"


class CompareCreate(BaseModel):
    """The sessions to overlay, by id, in legend order."""

    model_config = ConfigDict(extra="forbid")

    session_ids: list[str] = Field(
        min_length=2, max_length=MAX_SESSIONS, description="ids of finished sessions"
    )


class ComparedSession(BaseModel):
    """One session of a comparison."""

    id: str
    label: str = Field(description="its legend entry: name, lap file or scenario")
    reference: str = Field(description='what it followed: "lap:<lap id>" or "scenario:<name>"')
    placed: bool = Field(description="placed on its track (it has a lap_distance series)")


class ComparePublic(BaseModel):
    """A comparison recording."""

    id: str
    sessions: list[ComparedSession]
    timeline: str = Field(description="the timeline the recording opens on")
    references_differ: bool = Field(
        description="the sessions followed different lever references: deltas are not "
                    "better or worse, only different"
    )
    warning: str | None
    recording_rrd: str = Field(description="link to the recording")
    recording_viewer_url: str | None = Field(description="the web viewer opened on it")


def _label(state: AppState, row: SessionRow) -> str:
    name = getattr(row, "name", None)  # sessions may carry a name given by the user
    if name:
        return str(name)
    if row.lap_id is not None:
        return state.store.get_lap(row.lap_id).filename
    return str(row.scenario)


def _series(state: AppState, k: int, row: SessionRow, label: str) -> LapSeries:
    file = read_telemetry_mcap(state.store.session_file(row.id, SessionFile.TELEMETRY_MCAP))
    events = [dict(e) for e in file.events]
    distance_m = None
    if row.lap_id is not None:
        lap = state.store.get_lap(row.lap_id)
        placement = place_lap(read_lever(state.store.lap_file(lap.id, lap.format)))
        annotate_events(events, placement)
        if placement is not None:
            distance_m = placement.distance_m_at(file.columns["t_s"])
    return LapSeries(k, label, file.columns, events, distance_m)


def _same_reference(a: LapSeries, b: LapSeries) -> bool:
    p_a, p_b = a.telemetry["p_ref_bar"], b.telemetry["p_ref_bar"]
    return bool(p_a.shape == p_b.shape and np.max(np.abs(p_a - p_b)) <= P_REF_TOLERANCE_BAR)


def _build(state: AppState, ids: list[str], path: Path) -> tuple[list[ComparedSession], bool]:
    rows = [state.store.get_session(sid) for sid in ids]
    for row in rows:
        if row.status != Status.DONE:
            raise ConflictError(f"session {row.id} is {row.status}: only done sessions compare")
    labels = [_label(state, row) for row in rows]
    labels = [
        f"{label} ({row.id[:8]})" if labels.count(label) > 1 else label
        for label, row in zip(labels, rows, strict=True)
    ]
    series = [_series(state, k, row, label) for k, (row, label) in
              enumerate(zip(rows, labels, strict=True))]
    differ = not all(_same_reference(series[0], s) for s in series[1:])
    path.parent.mkdir(exist_ok=True)
    write_laps_rrd(path, series, session_id=path.stem)
    sessions = [
        ComparedSession(
            id=row.id, label=s.label, placed=s.distance_m is not None,
            reference=f"lap:{row.lap_id}" if row.lap_id else f"scenario:{row.scenario}",
        )
        for row, s in zip(rows, series, strict=True)
    ]
    return sessions, differ


def _path(state: AppState, compare_id: str) -> Path:
    return state.store.data_dir / _FOLDER / f"{check_id('comparison', compare_id)}.rrd"


@router.post("/compare", status_code=201, response_model=ComparePublic,
             summary="Overlay sessions in one Rerun recording",
             responses=error_responses(404, 409))
async def compare_sessions(body: CompareCreate, request: Request, state: State) -> Any:
    """One recording overlaying the sessions (ids in the body), each labelled by name."""
    ids = [check_id("session", sid) for sid in body.session_ids]
    if len(set(ids)) != len(ids):
        raise InvalidInputError(("body", "session_ids"), "a session is listed twice")
    compare_id = new_id()
    path = _path(state, compare_id)
    sessions, differ = await run_in_threadpool(_build, state, ids, path)
    link = f"{request.base_url}sessions/compare/{compare_id}/recording.rrd"
    warning = (
        "the sessions followed different lever references: their KPIs differ by what was "
        "asked as much as by how it was followed, so deltas are not better or worse"
        if differ else None
    )
    return ComparePublic(
        id=compare_id, sessions=sessions, references_differ=differ, warning=warning,
        timeline="lap_distance" if all(s.placed for s in sessions) else "lap_time",
        recording_rrd=link,
        recording_viewer_url=state.viewer.recording_url(link) if state.viewer else None,
    )


@router.get("/compare/{compare_id}/recording.rrd", summary="A comparison recording",
            response_class=FileResponse,
            responses={**file_response("application/octet-stream", "the recording"),
                       **error_responses(404)})
async def comparison_rrd(compare_id: str, request: Request, state: State) -> FileResponse:
    """The recording of ``POST /sessions/compare`` (readable cross-origin by the viewer)."""
    path = _path(state, compare_id)
    if not path.is_file():
        raise NotFoundError("comparison", compare_id)
    headers = {}
    origin = request.headers.get("origin")
    if state.viewer is not None and origin in state.viewer.origins():
        headers = {"Access-Control-Allow-Origin": origin, "Vary": "Origin"}
    return FileResponse(path, media_type="application/octet-stream", headers=headers,
                        filename=f"bbw-compare-{compare_id}.rrd")
