"""``/batches``: replay uploaded laps × a parameter grid, with progress and results.

Every lap runs once per grid point (the cartesian product of the ``grid`` values, first
name slowest, on top of ``set`` and the stored defaults). Everything is checked before
anything runs, off the event loop (a 10,000-run batch is checked and stored in a worker
thread). ``GET /batches/{id}?offset=&limit=`` shows the progress, one page of the runs'
results, and :func:`bbw.sessions.batch_summary.summarize` over the runs ended so far (mean
and worst KPIs per grid point, the worst braking events, the failures), recomputed at most
every :data:`SUMMARY_MAX_AGE_S` while runs finish. ``GET /batches/{id}/kpis.parquet`` is
the per-event KPI table of every ended run; the telemetry MCAP is kept for the runs
:data:`bbw.sessions.batch_output.DEFAULT_TELEMETRY` chooses. ``POST /batches/{id}/cancel``
ends a queued or running batch: one request wins, the others get 409. ``DELETE
/batches/{id}`` removes an ended batch with its files.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Annotated, Any

from fastapi import APIRouter, Query, Response
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool

from bbw.core.errors import ParameterError
from bbw.core.params import with_overrides
from bbw.server.batch_runner import telemetry_link, write_kpi_table
from bbw.server.batch_schemas import BatchPublic, BatchReportPublic, BatchRunPublic, BatchSummary
from bbw.server.deps import AppState, State
from bbw.server.errors import ConflictError, InvalidInputError, NotFoundError, parameter_error
from bbw.server.records import (
    ACTIVE_STATUSES,
    ENDED_STATUSES,
    BatchRow,
    BatchRunRow,
    LapRow,
    Status,
)
from bbw.server.routes.laps import lap_source
from bbw.server.routes.meta import LAPS_PARAMETER, check_laps, checked_overrides
from bbw.server.schemas import (
    BatchCreate,
    Limit,
    Offset,
    check_grid,
    error_responses,
    file_response,
    overrides_of,
)
from bbw.sessions.batch import LapDocument, LapOutcome, expand_grid
from bbw.sessions.batch_summary import summarize

__all__ = ["MAX_RUNS", "PAGE_RUNS", "SUMMARY_MAX_AGE_S", "router"]

router = APIRouter(prefix="/batches", tags=["batches"], responses=error_responses(422, 503))
#: Most runs (laps × grid points) one batch may have.
MAX_RUNS = 10_000
#: Runs of a batch one response lists by default (``limit``).
PAGE_RUNS = 100
#: How stale the summary of a running batch may be [s]: it is recomputed over all ended
#: runs, so not at every run that finishes.
SUMMARY_MAX_AGE_S = 2.0
#: The reason a cancelled batch and its unfinished runs carry.
CANCELLED = "cancelled by request"

RunOffset = Annotated[int, Query(ge=0, le=MAX_RUNS, description="first run listed (index)")]
RunLimit = Annotated[int, Query(ge=1, le=1000, description="runs listed, at most")]


def _time(value: float | None) -> datetime | None:
    return None if value is None else datetime.fromtimestamp(value, UTC)


def _summary_fields(row: BatchRow, laps: dict[str, LapRow]) -> dict[str, Any]:
    """The fields of :class:`BatchSummary`; ``laps`` holds (at least) the batch's laps
    still stored."""
    return {
        "id": row.id, "status": row.status, "lap_ids": row.lap_ids,
        "laps": [lap_source(laps[i]) for i in row.lap_ids if i in laps],
        "set": row.request_set,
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


@dataclass(frozen=True)
class _Report:
    """A batch's summary as computed at ``at_s`` with ``done`` runs ended."""

    done: int
    at_s: float
    report: BatchReportPublic


class _Reports:
    """The summaries of the batches, recomputed when runs have ended since, at most every
    :data:`SUMMARY_MAX_AGE_S` while the batch runs (always once it has ended)."""

    def __init__(self, max_entries: int = 64) -> None:
        self._lock = threading.Lock()
        self._entries: dict[str, _Report] = {}
        self.max_entries = max_entries

    def get(self, state: AppState, row: BatchRow) -> BatchReportPublic:
        with self._lock:
            hit = self._entries.get(row.id)
        ended = row.status not in ACTIVE_STATUSES
        if hit is not None and (hit.done == row.done or (
                not ended and time.monotonic() - hit.at_s < SUMMARY_MAX_AGE_S)):
            return hit.report
        report = _summary(state.store.batch_runs(row.id))
        with self._lock:
            if len(self._entries) >= self.max_entries:
                self._entries.clear()
            self._entries[row.id] = _Report(row.done, time.monotonic(), report)
        return report


_reports = _Reports()


def _batch_public(state: AppState, row: BatchRow, offset: int = 0,
                  limit: int = PAGE_RUNS) -> BatchPublic:
    """The batch with runs ``offset`` to ``offset + limit - 1`` (blocking: a thread)."""
    runs = state.store.batch_runs_page(row.id, offset=offset, limit=limit)
    results = [
        BatchRunPublic(
            index=r.idx, lap_id=r.lap_id, grid_point=r.grid_point, status=r.status,
            kpis=r.kpis, error=r.error,
            telemetry_mcap=telemetry_link(state.store, row.id, r.idx)
            if r.status == Status.DONE else None,
        )
        for r in runs
    ]
    laps = state.store.find_laps(row.lap_ids)
    return BatchPublic(**_summary_fields(row, laps), results=results, offset=offset, limit=limit,
                       summary=_reports.get(state, row))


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

    At most ``MAX_RUNS`` (10000) runs, counted before the grid is expanded. The response
    lists the first ``PAGE_RUNS`` runs (``GET /batches/{id}?offset=`` pages on).
    """
    row = await run_in_threadpool(_create, body, state)
    state.engine.submit_batch(row.id)
    return await run_in_threadpool(_batch_public, state, row)


def _create(body: BatchCreate, state: AppState) -> BatchRow:
    """Check the request and store the batch and its runs (blocking: in a thread)."""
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
    return state.store.create_batch(
        lap_ids=list(body.lap_ids), request_set=request_set, overrides=overrides,
        grid=grid, runs=runs,
    )


@router.get("", response_model=list[BatchSummary], summary="List batches")
async def list_batches(
    state: State,
    limit: Limit = 100,
    offset: Offset = 0,
) -> list[BatchSummary]:
    """Batches, newest first, with their progress."""
    rows = state.store.list_batches(limit=limit, offset=offset)
    laps = state.store.find_laps(sorted({i for r in rows for i in r.lap_ids}))
    return [BatchSummary(**_summary_fields(r, laps)) for r in rows]


@router.get("/{batch_id}", response_model=BatchPublic, summary="Show a batch",
            responses=error_responses(404))
async def get_batch(batch_id: str, state: State, offset: RunOffset = 0,
                    limit: RunLimit = PAGE_RUNS) -> Response:
    """Progress, the results of runs ``offset`` to ``offset + limit - 1``, mean/worst KPIs
    per grid point and the worst events over every run ended so far (at most
    ``SUMMARY_MAX_AGE_S`` old while the batch runs)."""

    def render() -> bytes:
        row = state.store.get_batch(batch_id)
        return _batch_public(state, row, offset, limit).model_dump_json().encode()

    def cached() -> bytes:
        return state.cache.get(("batches", batch_id, offset, limit), render)

    return Response(await run_in_threadpool(cached), media_type="application/json")


@router.get("/{batch_id}/kpis.parquet", response_class=FileResponse,
            summary="KPI table of a batch",
            responses={**file_response("application/vnd.apache.parquet",
                                       "one row per braking event of every ended run"),
                       **error_responses(404)})
async def kpi_table(batch_id: str, state: State) -> FileResponse:
    """The per-event KPI table (Parquet) of the runs ended so far: run, lap id, the lap's
    file name and provenance, ``grid.<name>`` per grid parameter, the run's KPIs, each
    event's KPIs (with ``corner``/``distance_m`` when known) and the telemetry link."""
    row = await run_in_threadpool(state.store.get_batch, batch_id)
    path = state.store.batch_table_file(batch_id)
    if row.status in ACTIVE_STATUSES or not path.is_file():
        path = await run_in_threadpool(write_kpi_table, state.store, batch_id)
    return FileResponse(path, media_type="application/vnd.apache.parquet",
                        filename=f"bbw-batch-{batch_id}-kpis.parquet")


@router.post("/{batch_id}/cancel", response_model=BatchSummary, summary="Cancel a batch",
             responses=error_responses(401, 404, 409))
async def cancel_batch(batch_id: str, state: State) -> BatchSummary:
    """End a ``queued`` or ``running`` batch as ``interrupted`` ("cancelled by request"):
    its unfinished runs are not run, the finished ones are kept (and it can be
    resubmitted). Of concurrent cancels one wins; the others, and a cancel of a batch
    that has ended, get 409."""

    def cancel() -> BatchSummary:
        row = state.store.get_batch(batch_id)
        if not state.store.end_batch(batch_id, Status.INTERRUPTED, error=CANCELLED):
            raise ConflictError(f"batch is {state.store.get_batch(batch_id).status}: "
                                "only a queued or running batch is cancelled")
        state.engine.cancel_batch(batch_id, CANCELLED)
        row = state.store.get_batch(row.id)
        return BatchSummary(**_summary_fields(row, state.store.find_laps(row.lap_ids)))

    return await run_in_threadpool(cancel)


@router.get("/{batch_id}/runs/{index}/telemetry.mcap", response_class=FileResponse,
            summary="Telemetry of one run",
            responses={**file_response("application/octet-stream", "the telemetry MCAP"),
                       **error_responses(404, 409)})
async def run_telemetry(batch_id: str, index: int, state: State) -> FileResponse:
    """The session telemetry MCAP of one finished run of a batch."""
    await run_in_threadpool(state.store.get_batch, batch_id)
    page = await run_in_threadpool(
        lambda: state.store.batch_runs_page(batch_id, offset=index, limit=1))
    run = page[0] if page and page[0].idx == index else None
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
    """Queue an ``interrupted`` or ``failed`` batch again; finished runs are kept. Of
    concurrent resubmits one wins; the others, and a resubmit of a batch in another
    status, get 409."""
    row = await run_in_threadpool(state.store.requeue_batch, batch_id)
    state.engine.submit_batch(batch_id)
    return await run_in_threadpool(_batch_public, state, row)


@router.delete("/{batch_id}", status_code=204, summary="Delete a batch",
               responses=error_responses(401, 404, 409))
async def delete_batch(batch_id: str, state: State) -> Response:
    """Delete a batch that has ended, its runs and its files (``batches/<id>/``); 409
    while it is queued or running, or while the process of a cancelled one still stops."""

    def delete() -> None:
        row = state.store.get_batch(batch_id)
        if row.status not in ACTIVE_STATUSES and state.engine.batch_process_alive(batch_id):
            raise ConflictError(f"batch {batch_id} is still stopping: try again in a moment")
        state.store.delete_batch(batch_id)

    await run_in_threadpool(delete)
    return Response(status_code=204)
