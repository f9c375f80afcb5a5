"""``/batches``: replay uploaded laps × a parameter grid, with progress and results.

Every lap runs once per grid point (the cartesian product of the ``grid`` values, first
name slowest, on top of ``set`` and the stored defaults). Everything is checked before
anything runs. ``GET /batches/{id}`` shows the progress, the result of every run as it
ends, and :func:`bbw.sessions.batch_summary.summarize` over the runs so far (mean and worst KPIs per
grid point, the worst braking events, the failures).
"""

from __future__ import annotations

import math
from datetime import UTC, datetime
from typing import Any

from fastapi import APIRouter, Response
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool

from bbw.core.errors import ParameterError
from bbw.core.params import with_overrides
from bbw.server.deps import State
from bbw.server.errors import ConflictError, InvalidInputError, NotFoundError, parameter_error
from bbw.server.records import (
    ENDED_STATUSES,
    RESUBMITTABLE_STATUSES,
    BatchRow,
    BatchRunRow,
    Status,
)
from bbw.server.routes.meta import LAPS_PARAMETER, check_laps, checked_overrides
from bbw.server.schemas import (
    BatchCreate,
    BatchPublic,
    BatchReportPublic,
    BatchRunPublic,
    BatchSummary,
    Limit,
    Offset,
    check_grid,
    error_responses,
    file_response,
    overrides_of,
)
from bbw.sessions.batch import LapDocument, LapOutcome, expand_grid
from bbw.sessions.batch_summary import summarize

__all__ = ["MAX_RUNS", "router"]

router = APIRouter(prefix="/batches", tags=["batches"], responses=error_responses(422, 503))
#: Most runs (laps × grid points) one batch may have.
MAX_RUNS = 10_000


def _time(value: float | None) -> datetime | None:
    return None if value is None else datetime.fromtimestamp(value, UTC)


def _summary_fields(row: BatchRow) -> dict[str, Any]:
    return {
        "id": row.id, "status": row.status, "lap_ids": row.lap_ids, "set": row.request_set,
        "overrides": row.overrides, "grid": row.grid, "total": row.total, "done": row.done,
        "failed": row.failed, "progress": row.done / row.total if row.total else 1.0,
        "created_at": _time(row.created_at), "started_at": _time(row.started_at),
        "finished_at": _time(row.finished_at), "error": row.error,
    }


def _document(run: BatchRunRow) -> LapDocument | None:
    """What summarize reads of a run: its KPIs and events (the lap id as its source)."""
    if run.status != Status.DONE:
        return None
    return LapDocument(scenario=f"replay:{run.lap_id}", kpis=run.kpis or {},
                       events=run.events or [], faults=[], parameter_changes=[],
                       source=run.lap_id)


def _summary(runs: list[BatchRunRow]) -> BatchReportPublic:
    outcomes = [
        LapOutcome(path=r.lap_id, grid_point=r.grid_point, ok=r.status == Status.DONE,
                   error=r.error, result_json=_document(r))
        for r in runs if r.status in ENDED_STATUSES
    ]
    summary = summarize(outcomes)
    return BatchReportPublic.model_validate({
        **summary,
        "worst_events": [{**e, "lap_id": e["source"]} for e in summary["worst_events"]],
        "failures": [{**f, "lap_id": f["source"]} for f in summary["failures"]],
    })


def _batch_public(row: BatchRow, runs: list[BatchRunRow]) -> BatchPublic:
    results = [
        BatchRunPublic(
            index=r.idx, lap_id=r.lap_id, grid_point=r.grid_point, status=r.status,
            kpis=r.kpis, error=r.error,
            telemetry_mcap=f"/batches/{row.id}/runs/{r.idx}/telemetry.mcap"
            if r.status == Status.DONE else None,
        )
        for r in runs
    ]
    return BatchPublic(**_summary_fields(row), results=results, summary=_summary(runs))


def _unique(values: list[Any]) -> list[Any]:
    out: list[Any] = []
    for value in values:
        if not any(value == seen and type(value) is type(seen) for seen in out):
            out.append(value)
    return out


@router.post("", status_code=202, response_model=BatchPublic, summary="Submit a batch",
             responses=error_responses(401, 409, 413))
async def create_batch(body: BatchCreate, state: State) -> Any:
    """Replay laps × grid on the local pool (or the Dask scheduler of the settings).

    At most ``MAX_RUNS`` (10000) runs, counted before the grid is expanded.
    """
    request_set = overrides_of(body.set)
    overrides = {**state.store.parameter_defaults(), **request_set}
    base = checked_overrides(overrides, max_laps=state.settings.max_session_laps)
    check_grid(body.grid)
    seen: set[str] = set()
    for k, lap_id in enumerate(body.lap_ids):
        if lap_id in seen:
            raise InvalidInputError(("body", "lap_ids", k), "this lap is listed twice",
                                    value=lap_id)
        seen.add(lap_id)
    laps = state.store.find_laps(body.lap_ids)
    for k, lap_id in enumerate(body.lap_ids):
        if lap_id not in laps:
            raise InvalidInputError(("body", "lap_ids", k), "no uploaded lap has this id",
                                    value=lap_id)
    grid = {name: _unique(values) for name, values in body.grid.items()}
    n_points = math.prod(len(values) for values in grid.values())  # before expanding them
    if n_points * len(body.lap_ids) > MAX_RUNS:
        raise InvalidInputError(
            ("body", "grid"),
            f"{len(body.lap_ids)} laps × {n_points} grid points is more than {MAX_RUNS} runs",
        )
    for k, value in enumerate(grid.get(LAPS_PARAMETER, [])):
        check_laps(value, state.settings.max_session_laps, ("body", "grid", LAPS_PARAMETER, k))
    points = expand_grid(grid)
    for point in points:
        try:
            with_overrides(base, point)
        except ParameterError as exc:
            raise parameter_error(exc, "body", "grid") from None
    runs = [(lap_id, point) for lap_id in body.lap_ids for point in points]
    row = await run_in_threadpool(
        lambda: state.store.create_batch(
            lap_ids=list(body.lap_ids), request_set=request_set, overrides=overrides,
            grid=grid, runs=runs,
        )
    )
    state.engine.submit_batch(row.id)
    return _batch_public(row, state.store.batch_runs(row.id))


@router.get("", response_model=list[BatchSummary], summary="List batches")
async def list_batches(
    state: State,
    limit: Limit = 100,
    offset: Offset = 0,
) -> list[BatchSummary]:
    """Batches, newest first, with their progress."""
    rows = state.store.list_batches(limit=limit, offset=offset)
    return [BatchSummary(**_summary_fields(r)) for r in rows]


@router.get("/{batch_id}", response_model=BatchPublic, summary="Show a batch",
            responses=error_responses(404))
async def get_batch(batch_id: str, state: State) -> Response:
    """Progress, every run's result, mean/worst KPIs per grid point, the worst events."""
    row = state.store.get_batch(batch_id)

    def render() -> bytes:
        runs = state.store.batch_runs(batch_id)
        return _batch_public(row, runs).model_dump_json().encode()

    body = state.cache.get(("batches", batch_id), render)
    return Response(body, media_type="application/json")


@router.get("/{batch_id}/runs/{index}/telemetry.mcap", response_class=FileResponse,
            summary="Telemetry of one run",
            responses={**file_response("application/octet-stream", "the telemetry MCAP"),
                       **error_responses(404, 409)})
async def run_telemetry(batch_id: str, index: int, state: State) -> FileResponse:
    """The session telemetry MCAP of one finished run of a batch."""
    state.store.get_batch(batch_id)
    runs = {r.idx: r for r in state.store.batch_runs(batch_id)}
    run = runs.get(index)
    if run is None:
        raise NotFoundError("batch run", f"{batch_id}/{index}")
    if run.status != Status.DONE:
        raise ConflictError(f"run {index} is {run.status}: no telemetry")
    path = state.store.batch_run_file(batch_id, index)
    if not path.is_file():
        raise NotFoundError("batch run file", f"{batch_id}/{index}")
    return FileResponse(path, media_type="application/octet-stream",
                        filename=f"bbw-batch-{batch_id}-{index}.mcap")


@router.post("/{batch_id}/resubmit", status_code=202, response_model=BatchPublic,
             summary="Run the unfinished runs of a batch again",
             responses=error_responses(401, 404, 409, 413))
async def resubmit_batch(batch_id: str, state: State) -> Any:
    """Queue an ``interrupted`` or ``failed`` batch again; finished runs are kept."""
    row = state.store.get_batch(batch_id)
    if row.status not in RESUBMITTABLE_STATUSES:
        raise ConflictError(
            f"batch is {row.status}; only interrupted or failed batches are resubmitted"
        )
    row = await run_in_threadpool(state.store.requeue_batch, batch_id)
    state.engine.submit_batch(batch_id)
    return _batch_public(row, state.store.batch_runs(batch_id))
