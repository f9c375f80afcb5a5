"""``/sessions``: submit, list, show, download, change parameters live, stop, resubmit,
delete.

A session is ``queued`` until a worker (or its live process) takes it, ``running``, then
``done`` or ``failed``; a session that a previous server process left queued or running
is ``interrupted`` and can be run again with ``POST /sessions/{id}/resubmit`` (same id,
same request) or submitted anew with ``POST /sessions``.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import FileResponse
from pydantic import TypeAdapter
from starlette.concurrency import run_in_threadpool

from bbw.server.deps import AppState, State
from bbw.server.errors import ConflictError, InvalidInputError, NotFoundError
from bbw.server.records import (
    ACTIVE_STATUSES,
    RESUBMITTABLE_STATUSES,
    LapRow,
    SessionFile,
    SessionLabels,
    SessionRow,
    Status,
)
from bbw.server.routes.laps import lap_source
from bbw.server.routes.meta import checked_overrides
from bbw.server.schemas import (
    CornerTablePublic,
    Limit,
    LiveParameterChange,
    Offset,
    ParameterChangePublic,
    SessionCreate,
    SessionLabelsPatch,
    SessionPublic,
    SessionSummary,
    error_responses,
    file_response,
    not_live_settable,
    overrides_of,
    rounded,
)
from bbw.server.store import check_id
from bbw.sessions.corners import corner_table
from bbw.sessions.runner import ParameterChange

__all__ = ["router", "session_public"]

router = APIRouter(prefix="/sessions", tags=["sessions"], responses=error_responses(422, 503))
_SUMMARIES = TypeAdapter(list[SessionSummary])
_MEDIA_TYPES = {
    SessionFile.TELEMETRY_MCAP: "application/octet-stream",
    SessionFile.TELEMETRY_CSV: "text/csv; charset=utf-8",
    SessionFile.RECORDING_RRD: "application/octet-stream",
}
_FILE_RESPONSES = {
    name: {**file_response(media_type.split(";")[0], f"the session's {name}"),
           **error_responses(404, 409)}
    for name, media_type in _MEDIA_TYPES.items()
}


def _time(value: float | None) -> datetime | None:
    return None if value is None else datetime.fromtimestamp(value, UTC)


def session_public(
    row: SessionRow, state: AppState, base_url: str, *, detail: bool = True,
    labels: SessionLabels | None = None, laps: dict[str, LapRow] | None = None,
) -> SessionPublic | SessionSummary:
    """The API view of a session row (with live progress and viewer links); ``labels``
    and the session's lap (among ``laps``) are looked up when not given."""
    sid = row.id
    if labels is None:
        labels = state.store.session_labels([sid]).get(sid, SessionLabels())
    if laps is None:
        laps = state.store.find_laps([row.lap_id] if row.lap_id else [])
    lap = laps.get(row.lap_id) if row.lap_id else None
    progress = row.progress_t_s
    handle = state.engine.live_session(sid)
    duration_s = row.duration_s
    events, changes = row.events, row.parameter_changes
    if row.status in ACTIVE_STATUSES:  # known so far, not null (issue 13)
        events, changes = [], []
        if handle is not None:
            changes = list(handle.parameter_changes)
            duration_s = duration_s if handle.duration_s is None else handle.duration_s
        if duration_s is None and lap is not None:
            duration_s = lap.duration_s
    if handle is not None and row.status == Status.RUNNING:
        progress = max(progress or 0.0, handle.t_s)
    viewer = state.viewer
    streamed = row.viewer is not None and row.viewer["streamed"]
    live_now = handle is not None and handle.viewer
    recording = f"{base_url}sessions/{sid}/{SessionFile.RECORDING_RRD}"
    fields: dict[str, Any] = {
        "id": sid, "name": labels.name, "tags": list(labels.tags), "notes": labels.notes,
        "status": row.status, "scenario": row.scenario,
        "lap_id": row.lap_id, "lap": None if lap is None else lap_source(lap),
        "live": row.live, "set": row.request_set,
        "overrides": row.overrides, "created_at": _time(row.created_at),
        "started_at": _time(row.started_at), "finished_at": _time(row.finished_at),
        "progress_t_s": progress, "duration_s": duration_s, "kpis": row.kpis,
        "error": row.error, "stopped": row.stopped, "attempts": row.attempts,
        "viewer": row.viewer,
        "viewer_url": viewer.web_url() if viewer is not None and (streamed or live_now)
        else None,
        "recording_viewer_url": viewer.recording_url(recording)
        if viewer is not None and row.status == Status.DONE else None,
        "links": {name.link: f"/sessions/{sid}/{name}" for name in SessionFile},
    }
    fields = rounded(fields)
    if not detail:
        return SessionSummary(**fields)
    label = lap.filename if lap is not None else str(row.scenario or sid)
    return SessionPublic(**fields, events=rounded(events), parameter_changes=rounded(changes),
                         corners=_corners(label, events))


def _corners(label: str, events: list[dict[str, Any]] | None) -> CornerTablePublic | None:
    """The per-corner table of the session's events (one lap, labelled ``label``); None
    when no event has a corner."""
    if not events or not any(event.get("corner") for event in events):
        return None
    return CornerTablePublic(**rounded(dict(corner_table([(label, events)]).as_json())))


@router.post("", status_code=202, response_model=SessionPublic, summary="Submit a session",
             responses=error_responses(401, 409, 413, 429))
async def create_session(body: SessionCreate, request: Request, state: State) -> Any:
    """Run a scenario or an uploaded lap, whole (as fast as it computes) or live.

    The overrides in force are the stored defaults (``GET /parameters``) with ``set``
    on top; ``scenario.laps`` may be at most ``BBW_MAX_SESSION_LAPS`` (20 by default).
    The answer comes at once with the session ``queued``; poll ``GET /sessions/{id}``
    for its status, progress and, once ``done``, its KPIs. 429 for a live session while
    ``BBW_MAX_LIVE_SESSIONS`` run.
    """
    request_set = overrides_of(body.set)
    overrides = {**state.store.parameter_defaults(), **request_set}
    checked_overrides(overrides, max_laps=state.settings.max_session_laps)
    if body.lap_id is not None and not state.store.find_laps([body.lap_id]):
        raise InvalidInputError(("body", "lap_id"), "no uploaded lap has this id",
                                value=body.lap_id)
    if body.live:
        state.engine.check_live_capacity()
    labels = SessionLabels(name=body.name, tags=tuple(body.tags), notes=body.notes)

    def create() -> SessionRow:
        row = state.store.create_session(
            scenario=body.scenario, lap_id=body.lap_id, live=body.live,
            request_set=request_set, overrides=overrides,
        )
        if labels != SessionLabels():
            state.store.set_session_labels(row.id, labels)
        return row

    row = await run_in_threadpool(create)
    state.engine.submit_session(row)
    return session_public(row, state, str(request.base_url), labels=labels)


@router.get("", response_model=list[SessionSummary], summary="List sessions")
async def list_sessions(
    request: Request,
    state: State,
    status: Annotated[Status | None, Query(description="only sessions in this status")] = None,
    limit: Limit = 100,
    offset: Offset = 0,
) -> Response:
    """Sessions, newest first, with their KPIs (events: ``GET /sessions/{id}``)."""
    base = str(request.base_url)
    viewer_up = state.viewer is not None and state.viewer.running

    def render() -> bytes:
        rows = state.store.list_sessions(status=status, limit=limit, offset=offset)
        labels = state.store.session_labels([r.id for r in rows])
        laps = state.store.find_laps([r.lap_id for r in rows if r.lap_id])
        items = [session_public(r, state, base, detail=False,
                                labels=labels.get(r.id, SessionLabels()), laps=laps)
                 for r in rows]
        return _SUMMARIES.dump_json(items)

    body = state.cache.get(("sessions", status, limit, offset, base), render, extra=viewer_up)
    return Response(body, media_type="application/json")


@router.get("/{session_id}", response_model=SessionPublic, summary="Show a session",
            responses=error_responses(404))
async def get_session(session_id: str, request: Request, state: State) -> Any:
    """Status, progress, KPIs, braking events, parameter changes, links."""
    return session_public(state.store.get_session(session_id), state, str(request.base_url))


def _file(state: AppState, session_id: str, name: SessionFile, request: Request) -> FileResponse:
    row = state.store.get_session(session_id)
    if row.status != Status.DONE:
        raise ConflictError(f"session is {row.status}: its files are written when it is done")
    path = state.store.session_file(session_id, name)
    if not path.is_file():
        raise NotFoundError("session file", f"{session_id}/{name}")
    headers = {}
    origin = request.headers.get("origin")
    if (name == SessionFile.RECORDING_RRD and state.viewer is not None
            and origin in state.viewer.origins()):
        headers = {"Access-Control-Allow-Origin": origin, "Vary": "Origin"}
    return FileResponse(path, media_type=_MEDIA_TYPES[name], headers=headers,
                        filename=f"bbw-{session_id}-{name}")


@router.get("/{session_id}/telemetry.mcap", summary="Telemetry (MCAP)",
            response_class=FileResponse, responses=_FILE_RESPONSES[SessionFile.TELEMETRY_MCAP])
async def telemetry_mcap(session_id: str, request: Request, state: State) -> FileResponse:
    """The session telemetry MCAP (docs/design.md §4.4), once done."""
    return _file(state, session_id, SessionFile.TELEMETRY_MCAP, request)


@router.get("/{session_id}/telemetry.csv", summary="Telemetry (CSV)",
            response_class=FileResponse, responses=_FILE_RESPONSES[SessionFile.TELEMETRY_CSV])
async def telemetry_csv(session_id: str, request: Request, state: State) -> FileResponse:
    """The ``/bbw/telemetry`` fields as CSV, once done."""
    return _file(state, session_id, SessionFile.TELEMETRY_CSV, request)


@router.get("/{session_id}/recording.rrd", summary="Rerun recording",
            response_class=FileResponse, responses=_FILE_RESPONSES[SessionFile.RECORDING_RRD])
async def recording_rrd(session_id: str, request: Request, state: State) -> FileResponse:
    """The Rerun recording, once done (readable cross-origin by the web viewer only)."""
    return _file(state, session_id, SessionFile.RECORDING_RRD, request)


@router.patch("/{session_id}/parameters", response_model=list[ParameterChangePublic],
              summary="Change parameters of a live session",
              responses=error_responses(401, 404, 409, 413))
async def patch_session_parameters(
    session_id: str, body: LiveParameterChange, state: State
) -> list[ParameterChange]:
    """Apply the change at the live session's next pressure-loop tick.

    Answers with the change records (``t_s`` is the first tick they apply to); they
    also go into the telemetry MCAP (``/bbw/parameter_changes``) and the recording.
    409 unless the session is live and not finished.
    """
    check_id("session", session_id)
    row = state.store.get_session(session_id)
    overrides = overrides_of(body.set)
    for name, value in overrides.items():
        why = not_live_settable(name)
        if why is not None:
            raise InvalidInputError(("body", "set", name), f"cannot change while the session"
                                    f" runs: {why}", value=value, kind="not_live_settable")
    checked_overrides({**row.overrides, **overrides}, max_laps=state.settings.max_session_laps)
    return await state.engine.set_live_parameters(session_id, overrides)


@router.post("/{session_id}/stop", response_model=SessionPublic, summary="Stop a live session",
             responses=error_responses(401, 404, 409, 413))
async def stop_session(session_id: str, request: Request, state: State) -> Any:
    """End a live session cleanly: its files are written and it is ``done``, ``stopped``."""
    state.store.get_session(session_id)
    await state.engine.stop_session(session_id)
    return session_public(state.store.get_session(session_id), state, str(request.base_url))


@router.post("/{session_id}/resubmit", status_code=202, response_model=SessionPublic,
             summary="Run an interrupted or failed session again",
             responses=error_responses(401, 404, 409, 413, 429))
async def resubmit_session(session_id: str, request: Request, state: State) -> Any:
    """Queue the same request again under the same id (``interrupted`` or ``failed``)."""
    row = state.store.get_session(session_id)
    if row.status not in RESUBMITTABLE_STATUSES:
        raise ConflictError(
            f"session is {row.status}; only interrupted or failed sessions are resubmitted"
        )
    if row.live:
        state.engine.check_live_capacity()
    row = await run_in_threadpool(state.store.requeue_session, session_id)
    state.engine.submit_session(row)
    return session_public(row, state, str(request.base_url))


@router.patch("/{session_id}", response_model=SessionPublic,
              summary="Name, tag or annotate a session",
              responses=error_responses(401, 404, 413))
async def patch_session(
    session_id: str, body: SessionLabelsPatch, request: Request, state: State
) -> Any:
    """Change the name, tags or notes of a session (in any status): the fields given
    replace the old ones, ``null`` clears one, the others are kept."""
    check_id("session", session_id)
    given = body.model_fields_set

    def update() -> SessionLabels:
        old = state.store.session_labels([session_id]).get(session_id, SessionLabels())
        new = SessionLabels(
            name=body.name if "name" in given else old.name,
            tags=tuple(body.tags or ()) if "tags" in given else old.tags,
            notes=body.notes if "notes" in given else old.notes,
        )
        return state.store.set_session_labels(session_id, new)

    labels = await run_in_threadpool(update)
    return session_public(state.store.get_session(session_id), state, str(request.base_url),
                          labels=labels)


@router.delete("/{session_id}", status_code=204, summary="Delete a session",
               responses=error_responses(401, 404, 409))
async def delete_session(session_id: str, state: State) -> Response:
    """Delete a finished session and its files; 409 while it is queued or running."""
    check_id("session", session_id)
    await run_in_threadpool(state.store.delete_session, session_id)
    return Response(status_code=204)
