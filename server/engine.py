"""The engine: where sessions and batches run, never on the event loop.

- **Whole sessions** go to a :class:`~concurrent.futures.ProcessPoolExecutor` of
  ``settings.workers`` processes (:func:`bbw.server.worker.run_session_job`). At most that
  many are submitted at a time, so ``running`` means a worker has it; the others wait,
  ``queued``, in arrival order.
- **Live sessions** each get a process of their own (:class:`bbw.server.live.LiveSession`).
- **Batches** run one after the other, each in a process of its own that calls
  :func:`bbw.sessions.batch.run_batch` on the local pool or on ``settings.dask_scheduler``
  (:class:`bbw.server.batch_runner.BatchProcess`).
- **Lap uploads** are checked in a pool of their own (:func:`bbw.server.worker.inspect_lap`,
  :data:`LAP_WORKERS` processes), so that no upload, however slow to read, delays a
  session.

A worker that dies (SIGKILL, the OOM killer, a crash in native code) fails only the job
that killed it: the session pool is a :class:`bbw.sessions.pool.WorkerPool`, the one
that ``bbw replay`` runs on, which replaces a broken pool and reruns alone each job it
took down.

All processes come from one forkserver that has the simulation modules and the kernel
preloaded (:mod:`bbw.server.preload`), so a process starts in milliseconds, ready to
simulate, and none of them is forked from the threaded server.
Store writes that fsync are made from threads, not from the event loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypedDict

from bbw.server.batch_runner import BatchProcess, BatchRunSpec, BatchSpec
from bbw.server.errors import CapacityError, ConflictError, NotFoundError, UnavailableError
from bbw.server.live import LiveSession
from bbw.server.monitor import cancel_and_wait
from bbw.server.records import LapInfo, SessionRow, Status
from bbw.server.settings import Settings
from bbw.server.store import Store
from bbw.server.viewer import ViewerSupervisor
from bbw.server.worker import (
    JobFailure,
    LapRejected,
    LiveSpec,
    SessionSpec,
    TableImport,
    init_lap_worker,
    init_worker,
    inspect_lap,
    run_session_job,
    warm_up,
    watch_me,
)
from bbw.sessions.errors import one_line
from bbw.sessions.pool import WorkerPool, pool_context
from bbw.sessions.runner import ParameterChange

__all__ = ["LAP_WORKERS", "SHUTDOWN_REASON", "WORKER_DIED_REASON", "Engine", "EngineStats"]

_log = logging.getLogger("bbw.engine")
#: Reason recorded for work that a clean shutdown ended.
SHUTDOWN_REASON = "server stopped before it finished"
#: Reason recorded for a session whose worker died twice, the second time alone.
WORKER_DIED_REASON = (
    "the worker process died while running this session, and again when it was rerun alone"
)
#: Processes of the pool that checks lap uploads.
LAP_WORKERS = 1
_PRELOAD = ["bbw.server.worker", "bbw.server.live", "bbw.server.batch_runner", "bbw.server.preload"]


class EngineStats(TypedDict):
    """What the engine is doing (``GET /health``, ``engine``)."""

    workers: int
    sessions_waiting: int
    sessions_running: int
    live_sessions: int
    batches_queued: int
    batch_running: str | None
    db_connections: int


class Engine:
    """Runs the work that the API accepts.

    Parameters
    ----------
    settings : Settings
    store : Store
    viewer : ViewerSupervisor or None
        Where runs stream to, when it is running.
    """

    def __init__(self, settings: Settings, store: Store, viewer: ViewerSupervisor | None) -> None:
        self.settings = settings
        self.store = store
        self.viewer = viewer
        self._ctx = pool_context(_PRELOAD)
        self._pool: WorkerPool | None = None
        self._lap_pool: WorkerPool | None = None
        self._slots = asyncio.Semaphore(settings.workers)
        self._waiting: dict[str, asyncio.Task[None]] = {}
        self._running: dict[str, asyncio.Task[None]] = {}
        self._live: dict[str, LiveSession] = {}
        self._stopping: set[str] = set()  # live sessions a stop request is ending
        self._batches: asyncio.Queue[str] = asyncio.Queue()
        self._batch: BatchProcess | None = None
        self._batch_loop: asyncio.Task[None] | None = None
        self._closing = False

    # --- lifecycle --------------------------------------------------------------------

    async def start(self) -> None:
        """Start the pools (all their processes) and the batch queue."""
        watch_me()  # every worker exits when this process does, even after a SIGKILL
        pool = self._pool = WorkerPool(self.settings.workers, self._ctx, initializer=init_worker)
        laps = self._lap_pool = WorkerPool(LAP_WORKERS, self._ctx, initializer=init_lap_worker)
        warm = [asyncio.wrap_future(p.submit(warm_up)) for p in (pool, laps)
                for _ in range(p.workers)]
        await asyncio.wait_for(asyncio.gather(*warm), 120.0)
        self._batch_loop = asyncio.create_task(self._run_batches(), name="bbw-batches")

    async def shutdown(self) -> None:
        """Stop cleanly: live sessions write their files, a batch is stopped, the whole
        sessions in a worker are waited for (20 s at most), queued ones are marked."""
        self._closing = True
        await cancel_and_wait(self._batch_loop)
        if self._batch is not None:
            self._batch.terminate("server stopped before the batch finished")
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(asyncio.wrap_future(self._batch.finished), 40.0)
        await asyncio.to_thread(self._interrupt_queued_batches)
        lives = list(self._live.values())
        if lives:
            await asyncio.gather(*(h.stop(timeout_s=20.0) for h in lives), return_exceptions=True)
        for task in list(self._waiting.values()):
            task.cancel()
        running = list(self._running.values())
        if running:
            await asyncio.wait(running, timeout=20.0)
            for task in running:
                task.cancel()
        tasks = [*self._waiting.values(), *running]
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)
        for pool in (self._lap_pool, self._pool):
            if pool is not None:
                await asyncio.to_thread(pool.shutdown, wait=True)
        self._pool = self._lap_pool = None

    def _interrupt_queued_batches(self) -> None:
        while not self._batches.empty():
            batch_id = self._batches.get_nowait()
            self.store.end_batch(batch_id, Status.INTERRUPTED, error=SHUTDOWN_REASON)

    # --- state ------------------------------------------------------------------------

    def live_session(self, session_id: str) -> LiveSession | None:
        """The handle of a live session that has not ended, or None."""
        return self._live.get(session_id)

    def stats(self) -> EngineStats:
        """Counts for ``GET /health``."""
        return EngineStats(
            workers=self.settings.workers, sessions_waiting=len(self._waiting),
            sessions_running=len(self._running), live_sessions=len(self._live),
            batches_queued=self._batches.qsize(),
            batch_running=self._batch.batch_id if self._batch is not None else None,
            db_connections=self.store.connection_count(),
        )

    def check_live_capacity(self) -> None:
        """:class:`CapacityError` if ``max_live_sessions`` are running."""
        if len(self._live) >= self.settings.max_live_sessions:
            raise CapacityError(
                f"{len(self._live)} live sessions are running, the most this server runs at"
                f" once (BBW_MAX_LIVE_SESSIONS={self.settings.max_live_sessions});"
                " stop one or submit a whole session"
            )

    # --- sessions ---------------------------------------------------------------------

    def _spec(self, row: SessionRow) -> SessionSpec:
        lap = self.store.get_lap(row.lap_id) if row.lap_id else None
        return SessionSpec(
            session_id=row.id, out_dir=str(self.store.session_dir(row.id)),
            overrides=row.overrides, scenario=row.scenario,
            lap_path=None if lap is None else str(self.store.lap_file(lap.id, lap.format)),
            lap_source=None if lap is None else lap.filename,
            lap_metadata={} if lap is None else lap.metadata,
            viewer_url=self.viewer.grpc_url() if self.viewer is not None else None,
            max_lap_s=self.settings.max_lap_s,
        )

    def submit_session(self, row: SessionRow) -> None:
        """Start a ``queued`` session (live or whole) that the store holds."""
        if self._closing:
            raise ConflictError("the server is shutting down")
        if row.live:
            self.check_live_capacity()
            spec = LiveSpec(**vars(self._spec(row)), chunk_ticks=self.settings.live_chunk_ticks,
                            pace=self.settings.live_pace)
            handle = LiveSession(spec, self.store, self._ctx)
            self._live[row.id] = handle
            loop = asyncio.get_running_loop()
            handle.finished.add_done_callback(
                lambda _: loop.call_soon_threadsafe(self._live.pop, row.id, None)
            )
            return
        task = asyncio.create_task(self._run_whole(row), name=f"bbw-session-{row.id[:8]}")
        self._waiting[row.id] = task

    async def _run_whole(self, row: SessionRow) -> None:
        session_id = row.id
        started = False
        try:
            async with self._slots:
                self._waiting.pop(session_id, None)
                task = asyncio.current_task()
                assert task is not None, "a coroutine of a task"
                self._running[session_id] = task
                started = True
                spec = await asyncio.to_thread(self._spec, row)
                await asyncio.to_thread(self.store.mark_session_running, session_id)
                await self._execute(spec)
        except asyncio.CancelledError:
            reason = SHUTDOWN_REASON if started else "server stopped before it ran"
            await asyncio.to_thread(
                self.store.finish_session, session_id, Status.INTERRUPTED, error=reason
            )
            raise
        except Exception as exc:  # a bug, not a bad input: the session must still end
            _log.exception("session %s failed unexpectedly", session_id)
            await asyncio.to_thread(
                self.store.finish_session, session_id, Status.FAILED,
                error=f"the run failed unexpectedly: {type(exc).__name__}: {one_line(exc)}",
            )
        finally:
            self._waiting.pop(session_id, None)
            self._running.pop(session_id, None)

    def _workers(self) -> WorkerPool:
        assert self._pool is not None, "engine not started"
        return self._pool

    def _lap_workers(self) -> WorkerPool:
        assert self._lap_pool is not None, "engine not started"
        return self._lap_pool

    async def _execute(self, spec: SessionSpec) -> None:
        try:
            outcome = await asyncio.wrap_future(self._workers().submit(run_session_job, spec))
        except BrokenProcessPool:
            outcome = JobFailure(WORKER_DIED_REASON)
        # a worker killed while writing this session's files left a partial one
        await asyncio.to_thread(self.store.remove_partial_files, "session", spec.session_id)
        if isinstance(outcome, JobFailure):
            await asyncio.to_thread(
                self.store.finish_session, spec.session_id, Status.FAILED, error=outcome.error
            )
        else:
            await asyncio.to_thread(self.store.session_done, spec.session_id, outcome)

    async def set_live_parameters(
        self, session_id: str, overrides: dict[str, Any]
    ) -> list[ParameterChange]:
        """Send a parameter change to a live session; its change records."""
        handle = self._live.get(session_id)
        if handle is None:
            raise ConflictError(_not_live(self.store.get_session(session_id)))
        return await handle.set_parameters(overrides)

    async def stop_session(self, session_id: str) -> None:
        """Stop a live session cleanly (its files are written).

        Of concurrent stops one wins; the others get :class:`ConflictError` at once (the
        check and the claim run on the event loop, with no ``await`` between them).
        """
        handle = self._live.get(session_id)
        if handle is None:
            raise ConflictError(_not_live(self.store.get_session(session_id)))
        if session_id in self._stopping:
            raise ConflictError("the session is already being stopped")
        self._stopping.add(session_id)
        try:
            await handle.stop()
        finally:
            self._stopping.discard(session_id)

    # --- laps -------------------------------------------------------------------------

    async def inspect_lap(
        self, path: str, table: TableImport | None = None
    ) -> LapInfo | LapRejected:
        """Check an uploaded lap file in a worker (never on the event loop); ``table``
        reads it as a channel table and writes it converted
        (:func:`bbw.server.worker.inspect_lap`).

        Raises
        ------
        UnavailableError
            If the worker dies while reading the file, twice.
        """
        try:
            # submit in a thread: the pool may start (or replace) a worker process then,
            # which waits on the forkserver (0.26 s on the loop, measured under load)
            future = await asyncio.to_thread(
                self._lap_workers().submit, inspect_lap, path, self.settings.max_lap_s, table
            )
            return await asyncio.wrap_future(future)
        except BrokenProcessPool:
            raise UnavailableError(
                "the worker process died while checking the file, twice"
            ) from None

    # --- batches ----------------------------------------------------------------------

    def submit_batch(self, batch_id: str) -> None:
        """Queue a batch (they run one at a time, in order)."""
        if self._closing:
            raise ConflictError("the server is shutting down")
        self._batches.put_nowait(batch_id)

    def cancel_batch(self, batch_id: str, reason: str) -> None:
        """Stop the batch's process if it is the one running; the store has already ended
        the batch (:meth:`~bbw.server.store.Store.end_batch`), so a queued one never starts.
        Blocking (it signals a process): call it off the event loop."""
        batch = self._batch
        if batch is not None and batch.batch_id == batch_id:
            batch.terminate(reason)

    def batch_process_alive(self, batch_id: str) -> bool:
        """True while the process of batch ``batch_id`` runs (a cancelled batch has ended
        in the store before its process has stopped writing)."""
        batch = self._batch
        return batch is not None and batch.batch_id == batch_id and not batch.finished.done()

    def _batch_spec(self, batch_id: str) -> BatchSpec:
        batch = self.store.get_batch(batch_id)
        laps = self.store.find_laps(batch.lap_ids)
        runs = []
        for run in self.store.batch_runs(batch_id):
            if run.status != Status.QUEUED:
                continue
            lap = laps[run.lap_id]
            runs.append(BatchRunSpec(
                index=run.idx, lap_path=str(self.store.lap_file(lap.id, lap.format)),
                lap_name=lap.filename, grid_point=run.grid_point,
                out_path=str(self.store.batch_run_file(batch_id, run.idx)),
            ))
        return BatchSpec(runs=runs, overrides=batch.overrides, workers=self.settings.workers,
                         scheduler=self.settings.dask_scheduler)

    async def _run_batches(self) -> None:
        while True:
            batch_id = await self._batches.get()
            try:
                spec = await asyncio.to_thread(self._batch_spec, batch_id)
            except NotFoundError:  # cancelled while queued, then deleted
                continue
            if not spec.runs:
                await asyncio.to_thread(self.store.end_batch, batch_id, Status.DONE)
                continue
            self._batch = BatchProcess(batch_id, spec, self.store, self._ctx)
            try:
                await asyncio.shield(asyncio.wrap_future(self._batch.finished))
            finally:
                if self._batch.finished.done():
                    self._batch = None


def _not_live(row: SessionRow) -> str:
    if not row.live:
        return "not a live session: only live sessions take parameter changes and stops"
    return f"the live session is {row.status}, not running"
