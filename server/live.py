"""Live sessions: a dedicated process runs the closed loop at wall-clock pace.

The process (:func:`live_main`) advances a :class:`bbw.sessions.runner.ChunkedRun` one chunk
(``chunk_ticks`` pressure-loop ticks, 50 ms by default) at a time. Before each chunk it
waits until the wall clock reaches the chunk's start (``t_s / pace`` after the start),
serving commands meanwhile, so a chunk is computed when its first tick is due and a
parameter change received at wall time ``w`` applies from the first tick not yet
simulated, ``t_s >= w``: at most one chunk after the request. Each chunk is offered to
the Rerun viewer's feed (:class:`bbw.server.viewer_feed.ViewerFeed`, when one is running),
which never blocks the loop: a viewer that falls behind loses chunks, counted in the
session's ``viewer`` report. The chunk's end time goes to the parent as progress. At
the end, or on ``stop``, the files are written and the result sent back.

The parent side (:class:`LiveSession`) talks to it over a :func:`multiprocessing.Pipe`;
a thread starts the process, receives its messages and writes them to the store, so the
event loop never blocks on the start or on the pipe.

The messages are the dataclasses below: parent to child :class:`SetParameters` and
:class:`Stop`; child to parent :class:`Started`, :class:`Progress`, :class:`Applied`,
:class:`Rejected`, :class:`Finished` and :class:`Failed`.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import itertools
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, assert_never

from bbw.core.errors import ParameterError
from bbw.core.rates import PRESSURE_RATE_HZ
from bbw.server.errors import ConflictError, InvalidInputError, UnavailableError
from bbw.server.records import SessionOutcome, Status
from bbw.server.store import Store
from bbw.server.viewer_feed import ViewerFeed
from bbw.server.worker import (
    EXPECTED_ERRORS,
    LiveSpec,
    exit_reason,
    outcome_of,
    start_parent_watchdog,
    write_session_files,
)
from bbw.sessions.errors import one_line
from bbw.sessions.pool import ProcessContext
from bbw.sessions.runner import ChunkedRun, ParameterChange

__all__ = [
    "Applied",
    "Failed",
    "Finished",
    "LiveSession",
    "Progress",
    "Rejected",
    "SetParameters",
    "Started",
    "Stop",
    "live_main",
]

#: How often the progress of a live session is written to the database [s].
PROGRESS_WRITE_INTERVAL_S = 0.25


# --------------------------------------------------------------------------- messages


@dataclass(frozen=True)
class SetParameters:
    """Parent to child: apply ``overrides`` from the next tick not yet simulated."""

    request_id: int
    overrides: dict[str, Any]


@dataclass(frozen=True)
class Stop:
    """Parent to child: end the run after the current chunk, files written."""


@dataclass(frozen=True)
class Started:
    """Child to parent: the run is built (``ticks`` long); ``viewer``: it streams."""

    viewer: bool
    ticks: int


@dataclass(frozen=True)
class Progress:
    """Child to parent: simulated time reached [s]."""

    t_s: float


@dataclass(frozen=True)
class Applied:
    """Child to parent: the change records of request ``request_id``."""

    request_id: int
    records: list[ParameterChange]


@dataclass(frozen=True)
class Rejected:
    """Child to parent: request ``request_id`` named a value the run does not take."""

    request_id: int
    name: str
    value: Any
    message: str


@dataclass(frozen=True)
class Finished:
    """Child to parent: the files are written; what the run produced."""

    outcome: SessionOutcome


@dataclass(frozen=True)
class Failed:
    """Child to parent: the run could not be built or its files written."""

    reason: str


ToChild = SetParameters | Stop
FromChild = Started | Progress | Applied | Rejected | Finished | Failed


# --------------------------------------------------------------------------- child


def _open_feed(spec: LiveSpec) -> ViewerFeed | None:
    """The feed to the viewer, if the session has one (its sender process opens the
    stream)."""
    return ViewerFeed(spec.session_id, spec.viewer_url) if spec.viewer_url else None


class _Child:
    """State of the live process between chunks."""

    def __init__(self, conn: Connection, run: ChunkedRun, feed: ViewerFeed | None) -> None:
        self.conn = conn
        self.run = run
        self.feed = feed
        self.stopped = False

    def send(self, message: FromChild) -> None:
        self.conn.send(message)

    def handle(self, message: ToChild) -> None:
        match message:
            case Stop():
                self.stopped = True
            case SetParameters(request_id, overrides):
                try:
                    records = self.run.set_parameters(overrides)
                except ParameterError as exc:
                    self.send(Rejected(request_id, exc.name, exc.value, str(exc)))
                    return
                if self.feed is not None:
                    for record in records:
                        self.feed.mark(record["t_s"], f"parameter {record['name']}:"
                                       f" {record['old']!r} -> {record['new']!r}")
                self.send(Applied(request_id, records))
            case _:
                assert_never(message)

    def wait_until(self, deadline: float) -> None:
        """Serve commands until the monotonic ``deadline`` (or a stop)."""
        while not (self.stopped and self.run.t_s > 0):
            timeout = deadline - time.monotonic()
            if not self.conn.poll(max(timeout, 0.0)):
                if timeout <= 0:
                    return
                continue
            self.handle(self.conn.recv())  # EOFError: the parent is gone


def live_main(conn: Connection, spec: LiveSpec) -> None:
    """Body of a live-session process (see the module docstring).

    Parameters
    ----------
    conn : Connection
        This end of the pipe to the parent.
    spec : LiveSpec
    """
    start_parent_watchdog()
    feed = _open_feed(spec)  # first: its sender imports rerun while the run is built
    try:
        run, placement = spec.build()
    except EXPECTED_ERRORS as exc:
        if feed is not None:
            feed.cancel()
        conn.send(Failed(one_line(exc)))
        return
    child = _Child(conn, run, feed)
    child.send(Started(viewer=feed is not None, ticks=len(run.inputs)))
    t0 = time.monotonic()
    try:
        while not run.done:
            child.wait_until(t0 + run.t_s / spec.pace)
            if child.stopped and run.t_s > 0:  # a run has at least one chunk
                break
            telemetry = run.step(spec.chunk_ticks)
            if feed is not None:
                feed.chunk(telemetry)  # never blocks: see bbw.server.viewer_feed
            child.send(Progress(run.t_s))
    except (EOFError, OSError):
        return  # the server is gone: nobody to report to
    try:
        result = run.finish()
        if feed is not None:
            feed.end(result.events)  # the sender flushes while the files are written
        write_session_files(result, Path(spec.out_dir), session_id=spec.session_id,
                            lap=spec.lap_provenance())
    except EXPECTED_ERRORS as exc:
        child.send(Failed(one_line(exc)))
        return
    viewer = None if feed is None else feed.close()
    child.send(Finished(outcome_of(result, viewer=viewer, stopped=child.stopped,
                                   placement=placement)))


# --------------------------------------------------------------------------- parent


class LiveSession:
    """The server's handle on one live-session process.

    Parameters
    ----------
    session_id : str
    spec : LiveSpec
    store : Store
        Where the progress and the outcome are written.
    context : multiprocessing context
        Used to start the process (the engine's forkserver context).
    """

    def __init__(self, spec: LiveSpec, store: Store, context: ProcessContext) -> None:
        session_id = spec.session_id
        self.session_id = session_id
        self.store = store
        self.t_s = 0.0
        self.duration_s: float | None = None
        self.parameter_changes: list[ParameterChange] = []
        self.viewer = False
        self.finished: concurrent.futures.Future[Status] = concurrent.futures.Future()
        self._pending: dict[int, concurrent.futures.Future[Applied | Rejected]] = {}
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._closed = False
        self._conn, child_conn = context.Pipe()
        self.process = context.Process(
            target=live_main, args=(child_conn, spec), name=f"bbw-live-{session_id[:8]}",
            daemon=True,
        )
        self._thread = threading.Thread(
            target=self._pump, args=(child_conn,), name=f"bbw-live-pump-{session_id[:8]}",
            daemon=True,
        )
        self._thread.start()

    # --- messages from the child ------------------------------------------------------

    def _pump(self, child_conn: Connection) -> None:
        """The thread: start the process, then record what it reports until it ends.

        ``Process.start`` waits until the forkserver has forked the child, which took up
        to 0.3 s each with 20 live sessions starting on 2 loaded cores: on the event loop
        that stalled every request.
        """
        status = Status.FAILED
        try:
            try:
                self.process.start()
            except OSError as exc:
                self.store.finish_session(
                    self.session_id, Status.FAILED,
                    error=f"the live-session process could not start ({one_line(exc)})",
                )
                return
            finally:
                child_conn.close()
            status = self._receive()
        finally:
            self._end(status)

    def _receive(self) -> Status:
        """Messages of the child into the store; the final status."""
        last_write = 0.0
        error: str | None = None
        while True:
            try:
                message: FromChild = self._conn.recv()
            except (EOFError, OSError):
                break
            match message:
                case Started(viewer=viewer, ticks=ticks):
                    self.viewer = viewer
                    self.duration_s = ticks / PRESSURE_RATE_HZ
                    self.store.mark_session_running(self.session_id)
                case Progress(t_s):
                    self.t_s = t_s
                    now = time.monotonic()
                    if now - last_write >= PROGRESS_WRITE_INTERVAL_S:
                        self.store.set_session_progress(self.session_id, self.t_s)
                        last_write = now
                case Applied(request_id, records):
                    self.parameter_changes.extend(records)
                    future = self._take(request_id)
                    if future is not None:
                        future.set_result(message)
                case Rejected(request_id):
                    future = self._take(request_id)
                    if future is not None:
                        future.set_result(message)
                case Finished(outcome):
                    self.store.session_done(self.session_id, outcome)
                    return Status.DONE
                case Failed(reason):
                    error = reason
                    break
                case _:
                    assert_never(message)
        self.process.join(timeout=5.0)
        error = error or (
            "the live-session process ended unexpectedly"
            f" ({exit_reason(self.process.exitcode)})"
        )
        self.store.finish_session(self.session_id, Status.FAILED, error=error)
        return Status.FAILED

    def _take(self, request_id: int) -> concurrent.futures.Future[Applied | Rejected] | None:
        with self._lock:
            return self._pending.pop(request_id, None)

    def _end(self, status: Status) -> None:
        with self._lock:
            self._closed = True
            pending, self._pending = list(self._pending.values()), {}
        for future in pending:
            future.set_exception(ConflictError("the live session ended before the change"))
        self._conn.close()
        if self.process.pid is not None:  # it started
            self.process.join(timeout=10.0)
        if self.process.is_alive():  # pragma: no cover - it has reported; it is exiting
            self.process.kill()
            self.process.join(timeout=5.0)
        self.store.release_connection()  # this thread ends here
        self.finished.set_result(status)

    # --- requests from the API --------------------------------------------------------

    def _send(self, overrides: dict[str, Any]) -> concurrent.futures.Future[Applied | Rejected]:
        future: concurrent.futures.Future[Applied | Rejected] = concurrent.futures.Future()
        with self._lock:
            if self._closed:
                raise ConflictError("the live session has ended")
            request_id = next(self._ids)
            self._pending[request_id] = future
            try:
                self._conn.send(SetParameters(request_id, overrides))
            except (OSError, ValueError) as exc:
                self._pending.pop(request_id, None)
                raise ConflictError(f"the live session has ended ({one_line(exc)})") from exc
        return future

    async def set_parameters(
        self, overrides: dict[str, Any], *, timeout_s: float = 10.0
    ) -> list[ParameterChange]:
        """Apply ``overrides`` at the next pressure-loop tick; the change records.

        Raises
        ------
        InvalidInputError
            If the live run rejects a value (e.g. a minimum above its maximum).
        ConflictError
            If the session ends first.
        """
        future = self._send(overrides)
        try:
            answer = await asyncio.wait_for(asyncio.wrap_future(future), timeout_s)
        except TimeoutError:
            raise UnavailableError("the live session did not answer in time") from None
        if isinstance(answer, Rejected):
            raise InvalidInputError(("body", "set", answer.name), answer.message,
                                    value=answer.value, kind="parameter_error")
        return answer.records

    async def stop(self, *, timeout_s: float = 60.0) -> Status:
        """End the run cleanly (files written, fsynced: slow on a busy disk, and the
        viewer's sender given up to 15 s); returns the final status."""
        if not self.finished.done():
            with self._lock:
                if not self._closed:
                    with contextlib.suppress(OSError, ValueError):
                        self._conn.send(Stop())
        try:
            return await asyncio.wait_for(asyncio.wrap_future(self.finished), timeout_s)
        except TimeoutError:
            self.kill()
            return await asyncio.wait_for(asyncio.wrap_future(self.finished), 10.0)

    def kill(self) -> None:
        """Terminate the process at once (shutdown of last resort)."""
        if self.process.is_alive():
            self.process.kill()
