"""Batches: :func:`bbw.sessions.batch.run_batch` (the engine of ``bbw replay``) in a process
of its own.

A batch runs in a dedicated process (:func:`batch_main`) that calls ``run_batch`` on the
local process pool, or on the Dask scheduler of the settings, and reports every finished
run over a pipe. Keeping it out of the server process keeps the pool's bookkeeping (and
the unpickling of results) off the API's interpreter; stopping the server stops the batch
process, and its pool workers follow it (:func:`bbw.server.worker.start_parent_watchdog`).

The parent side (:class:`BatchProcess`) starts the process from a thread of its own
(never on the event loop) and records each run in the store as it arrives.
"""

from __future__ import annotations

import concurrent.futures
import logging
import signal
import sys
import threading
from collections import defaultdict, deque
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, assert_never

from bbw.server.records import ENDED_STATUSES, RunResult, Status
from bbw.server.store import Store
from bbw.server.worker import batch_task, exit_reason, start_parent_watchdog, watch_me
from bbw.sessions.batch import LapJob, LapOutcome, grid_label, run_job
from bbw.sessions.batch_output import DEFAULT_TELEMETRY, run_batch_keeping
from bbw.sessions.errors import one_line
from bbw.sessions.io.json_safe import json_safe
from bbw.sessions.kpi_table import KpiTable, TableRun
from bbw.sessions.pool import ProcessContext

__all__ = [
    "BatchDone",
    "BatchFailed",
    "BatchProcess",
    "BatchRunSpec",
    "BatchSpec",
    "RunFinished",
    "batch_main",
    "telemetry_link",
    "write_kpi_table",
]

_log = logging.getLogger("bbw.batches")


@dataclass(frozen=True)
class BatchRunSpec:
    """One queued run of a batch: run ``index`` of the batch, a lap (stored at
    ``lap_path``, uploaded as ``lap_name``) at a grid point."""

    index: int
    lap_path: str
    grid_point: dict[str, Any]
    out_path: str
    lap_name: str | None = None


@dataclass(frozen=True)
class BatchSpec:
    """What the batch process runs: the queued runs, the overrides of every run, the
    local pool's size or the Dask scheduler."""

    runs: list[BatchRunSpec]
    overrides: dict[str, Any]
    workers: int
    scheduler: str | None


@dataclass(frozen=True)
class RunFinished:
    """Batch process to parent: run ``index`` has ended."""

    index: int
    result: RunResult


@dataclass(frozen=True)
class BatchDone:
    """Batch process to parent: every run has ended."""


@dataclass(frozen=True)
class BatchFailed:
    """Batch process to parent: the batch could not run, and why."""

    reason: str


FromBatch = RunFinished | BatchDone | BatchFailed


def _result(outcome: LapOutcome) -> RunResult:
    doc = outcome.result_json
    return RunResult(
        ok=outcome.ok, error=outcome.error,
        kpis=None if doc is None else json_safe(doc["kpis"]),
        events=None if doc is None else json_safe(doc["events"]),
    )


def batch_main(conn: Connection, spec: BatchSpec) -> None:
    """Body of a batch process: sends a :class:`RunFinished` per finished run, then
    :class:`BatchDone` or :class:`BatchFailed`.

    Parameters
    ----------
    conn : Connection
        This end of the pipe to the parent.
    spec : BatchSpec
    """
    start_parent_watchdog()
    watch_me()  # the pool below stops when this process does
    # SIGTERM (the server stopping) unwinds run_batch, which shuts its pool down cleanly
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    jobs = [
        LapJob(path=r.lap_path, overrides=dict(spec.overrides), grid_point=dict(r.grid_point),
               out_path=r.out_path, name=r.lap_name)
        for r in spec.runs
    ]
    by_out = {r.out_path: r.index for r in spec.runs}
    by_key: dict[tuple[str, str], deque[int]] = defaultdict(deque)
    for r in spec.runs:
        by_key[(r.lap_path, grid_label(r.grid_point))].append(r.index)
    seen: set[int] = set()

    def send(message: FromBatch) -> None:
        conn.send(message)

    def progress(done: int, total: int, outcome: LapOutcome) -> None:
        index = by_out.get(outcome.out_path) if outcome.out_path else None
        if index is None or index in seen:
            queue = by_key[(outcome.path, grid_label(outcome.grid_point))]
            while queue and queue[0] in seen:
                queue.popleft()
            index = queue.popleft()
        seen.add(index)
        send(RunFinished(index, _result(outcome)))

    try:
        run_batch_keeping(
            jobs,
            telemetry=DEFAULT_TELEMETRY,
            workers=min(spec.workers, max(1, len(jobs))),
            scheduler=spec.scheduler,
            progress=progress,
            _task=run_job if spec.scheduler else batch_task,
        )
    except (OSError, ValueError, RuntimeError) as exc:
        send(BatchFailed(f"batch could not run: {one_line(exc)}"))
        return
    send(BatchDone())


class BatchProcess:
    """The server's handle on one running batch.

    Parameters
    ----------
    batch_id : str
    spec : BatchSpec
    store : Store
    context : multiprocessing context
        Used to start the process (not daemonic: its pool has children of its own).
    """

    def __init__(
        self, batch_id: str, spec: BatchSpec, store: Store, context: ProcessContext
    ) -> None:
        self.batch_id = batch_id
        self.store = store
        self.finished: concurrent.futures.Future[Status] = concurrent.futures.Future()
        self._conn, child_conn = context.Pipe(duplex=False)
        self.process = context.Process(
            target=batch_main, args=(child_conn, spec), name=f"bbw-batch-{batch_id[:8]}",
            daemon=False,
        )
        self._lock = threading.Lock()
        self._stop_reason: str | None = None
        self._thread = threading.Thread(
            target=self._pump, args=(child_conn,), name=f"bbw-batch-pump-{batch_id[:8]}",
            daemon=True,
        )
        self._thread.start()

    def _start(self, child_conn: Connection) -> str | None:
        """Mark the batch running and start its process; None if it runs, else why not.

        Called in the pump thread: ``Process.start`` waits until the forkserver has
        forked the child, which under load takes long enough to stall the event loop.
        """
        with self._lock:
            try:
                if self._stop_reason is not None:
                    return self._stop_reason
                if not self.store.start_batch(self.batch_id):
                    self._stop_reason = "the batch ended before it started (cancelled)"
                    return self._stop_reason
                self.process.start()
            except OSError as exc:
                return f"the batch process could not start ({one_line(exc)})"
            finally:
                child_conn.close()
        return None

    def _pump(self, child_conn: Connection) -> None:
        status, error = Status.FAILED, None
        try:
            error = self._start(child_conn)
            if error is not None:
                status = Status.INTERRUPTED if self._stop_reason is not None else Status.FAILED
                self.store.end_batch(self.batch_id, status, error=error, only_running=True)
                return
            status, error = self._receive()
            self.process.join(timeout=30.0)
            self.store.remove_partial_files("batch", self.batch_id)  # of a killed worker
            if status != Status.DONE and error is None:
                error = (f"the batch process ended unexpectedly"
                         f" ({exit_reason(self.process.exitcode)})")
            try:  # before the batch shows as ended, so that its table is there then
                write_kpi_table(self.store, self.batch_id)
            except OSError as exc:  # GET .../kpis.parquet writes it again
                _log.warning("batch %s: the KPI table could not be written: %s",
                             self.batch_id, one_line(exc))
            self.store.end_batch(self.batch_id, status, error=error, only_running=True)
        finally:
            self._conn.close()
            self.store.release_connection()  # this thread ends here
            self.finished.set_result(status)

    def _receive(self) -> tuple[Status, str | None]:
        """Runs into the store as they finish; the final status and error."""
        while True:
            try:
                message: FromBatch = self._conn.recv()
            except (EOFError, OSError):
                return Status.FAILED, None
            match message:
                case RunFinished(index, result):
                    with self._lock:  # once stopped, its runs may be queued again
                        if self._stop_reason is None:
                            self.store.set_run_result(self.batch_id, index, result)
                case BatchDone():
                    return Status.DONE, None
                case BatchFailed(reason):
                    return Status.FAILED, reason
                case _:
                    assert_never(message)

    def terminate(self, reason: str) -> None:
        """Stop the batch now; the runs not finished are marked ``interrupted``."""
        with self._lock:
            self._stop_reason = reason  # if it has not started yet, it will not
            running = self.process.is_alive()
        if running:
            self.store.end_batch(self.batch_id, Status.INTERRUPTED, error=reason,
                                 only_running=True)
            self.process.terminate()


def telemetry_link(store: Store, batch_id: str, index: int) -> str | None:
    """The download link of a run's telemetry MCAP, None if the batch did not keep it."""
    if not store.batch_run_file(batch_id, index).is_file():
        return None
    return f"/batches/{batch_id}/runs/{index}/telemetry.mcap"


def write_kpi_table(store: Store, batch_id: str) -> Path:
    """The batch's KPI table (:mod:`bbw.sessions.kpi_table`) over its runs that have ended,
    written to :meth:`~bbw.server.store.Store.batch_table_file`; its path.

    A run's ``source`` is its lap id, ``file_name`` the name the lap was uploaded with,
    the provenance the lap's ``bbw.lap`` metadata, ``telemetry`` the download link of the
    runs whose telemetry was kept.
    """
    runs = [r for r in store.batch_runs(batch_id) if r.status in ENDED_STATUSES]
    laps = store.find_laps(sorted({r.lap_id for r in runs}))
    table = KpiTable()
    for r in runs:
        lap = laps.get(r.lap_id)
        table.add(TableRun(
            run=r.idx, source=r.lap_id, file_name=None if lap is None else lap.filename,
            lap={} if lap is None else lap.metadata, grid_point=r.grid_point,
            ok=r.status == Status.DONE, error=r.error, kpis=r.kpis or {},
            events=r.events or [], telemetry=telemetry_link(store, batch_id, r.idx),
        ))
    path = store.batch_table_file(batch_id)
    table.write(path)
    return path
