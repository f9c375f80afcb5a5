"""Live sessions: a dedicated process runs the closed loop at wall-clock pace.

The process (:func:`live_main`) advances a :class:`bbw.sessions.runner.ChunkedRun` one chunk
(``chunk_ticks`` pressure-loop ticks, 50 ms by default) at a time. Before each chunk it
waits until the wall clock reaches the chunk's start (``t_s / pace`` after the start),
serving commands meanwhile, so a chunk is computed when its first tick is due and a
parameter change received at wall time ``w`` applies from the first tick not yet
simulated, ``t_s >= w``: at most one chunk after the request. Each chunk goes to the Rerun
viewer as it is computed (when one is running) and its end time to the parent as
progress. At the end, or on ``stop``, the files are written and the result sent back.

The parent side (:class:`LiveSession`) talks to it over a :func:`multiprocessing.Pipe`;
a thread starts the process, receives its messages and writes them to the store, so the
event loop never blocks on the start or on the pipe.

Messages, parent to child: ``("set", request_id, overrides)``, ``("stop", request_id)``.
Child to parent: ``("started", info)``, ``("progress", t_s)``, ``("applied",
request_id, records)``, ``("rejected", request_id, error)``, ``("done", document)``,
``("failed", reason)``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import itertools
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from bbw.core.errors import ParameterError
from bbw.core.params import Params, with_overrides
from bbw.core.simulation import PRESSURE_RATE_HZ, Inputs
from bbw.server.errors import ConflictError, InvalidInputError, UnavailableError
from bbw.server.store import Store
from bbw.server.worker import (
    EXPECTED_ERRORS,
    exit_reason,
    one_line,
    result_document,
    start_parent_watchdog,
    write_session_files,
)
from bbw.sessions.io.lever import read_lever, resample
from bbw.sessions.runner import ChunkedRun

__all__ = ["LiveSession", "live_main"]

#: How often the progress of a live session is written to the database [s].
PROGRESS_WRITE_INTERVAL_S = 0.25


# --------------------------------------------------------------------------- child


def _build(spec: dict[str, Any]) -> ChunkedRun:
    overrides = spec.get("overrides") or {}
    if spec.get("scenario"):
        return ChunkedRun.for_scenario(spec["scenario"], overrides)
    ref = read_lever(spec["lap_path"])
    _, p_ref_bar = resample(ref, PRESSURE_RATE_HZ)
    params = with_overrides(Params(), overrides)
    source = spec.get("lap_source") or ref.source
    return ChunkedRun(f"replay:{source}", params, Inputs(p_ref_bar))


def _open_viewer(spec: dict[str, Any]) -> tuple[Any, str | None]:
    url = spec.get("viewer_url")
    if not url:
        return None, None
    from bbw.sessions.io.rerun_output import LiveRecording

    try:
        return LiveRecording(session_id=spec["session_id"], url=url, flush_timeout_s=5.0), None
    except (RuntimeError, ValueError, OSError) as exc:
        return None, one_line(exc)


class _Child:
    """State of the live process between chunks."""

    def __init__(self, conn: Connection, run: ChunkedRun, rec: Any) -> None:
        self.conn = conn
        self.run = run
        self.rec = rec
        self.viewer_error: str | None = None
        self.stopped = False

    def handle(self, message: tuple[Any, ...]) -> None:
        kind = message[0]
        if kind == "stop":
            self.stopped = True
        elif kind == "set":
            _, request_id, overrides = message
            try:
                records = self.run.set_parameters(overrides)
            except ParameterError as exc:
                error = {"name": exc.name, "value": exc.value, "message": str(exc)}
                self.conn.send(("rejected", request_id, error))
                return
            for record in records:
                text = f"parameter {record['name']}: {record['old']!r} -> {record['new']!r}"
                self.to_viewer(lambda r=record, t=text: self.rec.mark(r["t_s"], t, level="WARN"))
            self.conn.send(("applied", request_id, records))

    def to_viewer(self, send: Any) -> None:
        if self.rec is None:
            return
        try:
            send()
        except (RuntimeError, ValueError, OSError) as exc:
            self.viewer_error = one_line(exc)
            self.rec = None

    def wait_until(self, deadline: float) -> None:
        """Serve commands until the monotonic ``deadline`` (or a stop)."""
        while not (self.stopped and self.run.t_s > 0):
            timeout = deadline - time.monotonic()
            if not self.conn.poll(max(timeout, 0.0)):
                if timeout <= 0:
                    return
                continue
            self.handle(self.conn.recv())  # EOFError: the parent is gone

    def close_viewer(self, events: list[Any]) -> dict[str, Any] | None:
        if self.rec is None:
            return None if self.viewer_error is None else {
                "streamed": False, "error": self.viewer_error}
        rec, self.rec = self.rec, None
        try:
            rec.send_events(events)
            rec.close()
        except (RuntimeError, ValueError, OSError) as exc:
            return {"streamed": False, "error": one_line(exc)}
        return {"streamed": True, "error": self.viewer_error}


def live_main(conn: Connection, spec: dict[str, Any]) -> None:
    """Body of a live-session process (see the module docstring).

    Parameters
    ----------
    conn : Connection
        This end of the pipe to the parent.
    spec : dict
        ``session_id``, ``out_dir``, ``overrides``, ``scenario`` or ``lap_path`` (and
        ``lap_source``), ``chunk_ticks``, ``pace``, ``viewer_url`` (or None).
    """
    start_parent_watchdog()
    try:
        run = _build(spec)
    except EXPECTED_ERRORS as exc:
        conn.send(("failed", one_line(exc)))
        return
    rec, viewer_error = _open_viewer(spec)
    child = _Child(conn, run, rec)
    child.viewer_error = viewer_error
    conn.send(("started", {"viewer": rec is not None, "ticks": len(run.inputs)}))
    chunk, pace = int(spec["chunk_ticks"]), float(spec["pace"])
    t0 = time.monotonic()
    try:
        while not run.done:
            child.wait_until(t0 + run.t_s / pace)
            if child.stopped and run.t_s > 0:  # a run has at least one chunk
                break
            telemetry = run.step(chunk)
            child.to_viewer(lambda tel=telemetry: child.rec.send_chunk(tel))
            conn.send(("progress", run.t_s))
    except (EOFError, OSError):
        return  # the server is gone: nobody to report to
    try:
        result = run.finish()
        write_session_files(result, Path(spec["out_dir"]), session_id=spec["session_id"])
    except EXPECTED_ERRORS as exc:
        conn.send(("failed", one_line(exc)))
        return
    document = result_document(result)
    document["stopped"] = child.stopped
    document["viewer"] = child.close_viewer(result.events)
    conn.send(("done", document))


# --------------------------------------------------------------------------- parent


class LiveSession:
    """The server's handle on one live-session process.

    Parameters
    ----------
    session_id : str
    spec : dict
        As for :func:`live_main`.
    store : Store
        Where the progress and the outcome are written.
    context : multiprocessing context
        Used to start the process (the engine's forkserver context).
    """

    def __init__(self, session_id: str, spec: dict[str, Any], store: Store, context: Any) -> None:
        self.session_id = session_id
        self.store = store
        self.t_s = 0.0
        self.viewer = False
        self.finished: concurrent.futures.Future[str] = concurrent.futures.Future()
        self._pending: dict[int, concurrent.futures.Future[Any]] = {}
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
        status = "failed"
        try:
            try:
                self.process.start()
            except OSError as exc:
                self.store.finish_session(
                    self.session_id, status="failed",
                    error=f"the live-session process could not start ({one_line(exc)})",
                )
                return
            finally:
                child_conn.close()
            status = self._receive()
        finally:
            self._end(status)

    def _receive(self) -> str:
        """Messages of the child into the store; the final status."""
        status, last_write = "failed", 0.0
        error: str | None = None
        while True:
            try:
                message = self._conn.recv()
            except (EOFError, OSError):
                break
            kind = message[0]
            if kind == "started":
                self.viewer = bool(message[1].get("viewer"))
                self.store.mark_session_running(self.session_id)
            elif kind == "progress":
                self.t_s = float(message[1])
                now = time.monotonic()
                if now - last_write >= PROGRESS_WRITE_INTERVAL_S:
                    self.store.set_session_progress(self.session_id, self.t_s)
                    last_write = now
            elif kind in ("applied", "rejected"):
                future = self._take(message[1])
                if future is not None:
                    future.set_result((kind, message[2]))
            elif kind == "done":
                doc = message[1]
                self.store.finish_session(
                    self.session_id, status="done", kpis=doc["kpis"], events=doc["events"],
                    parameter_changes=doc["parameter_changes"],
                    duration_s=doc["duration_s"], stopped=doc["stopped"],
                    viewer=doc["viewer"],
                )
                status = "done"
                break
            elif kind == "failed":
                error = str(message[1])
                break
        if status != "done":
            self.process.join(timeout=5.0)
            error = error or (
                "the live-session process ended unexpectedly"
                f" ({exit_reason(self.process.exitcode)})"
            )
            self.store.finish_session(self.session_id, status="failed", error=error)
        return status

    def _take(self, request_id: int) -> concurrent.futures.Future[Any] | None:
        with self._lock:
            return self._pending.pop(request_id, None)

    def _end(self, status: str) -> None:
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

    def _send(self, *message: Any) -> concurrent.futures.Future[Any]:
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()
        with self._lock:
            if self._closed:
                raise ConflictError("the live session has ended")
            request_id = next(self._ids)
            self._pending[request_id] = future
            try:
                self._conn.send((message[0], request_id, *message[1:]))
            except (OSError, ValueError) as exc:
                self._pending.pop(request_id, None)
                raise ConflictError(f"the live session has ended ({one_line(exc)})") from exc
        return future

    async def set_parameters(
        self, overrides: dict[str, Any], *, timeout_s: float = 10.0
    ) -> list[dict[str, Any]]:
        """Apply ``overrides`` at the next pressure-loop tick; the change records.

        Raises
        ------
        InvalidInputError
            If the live run rejects a value (e.g. a minimum above its maximum).
        ConflictError
            If the session ends first.
        """
        future = self._send("set", overrides)
        try:
            kind, payload = await asyncio.wait_for(asyncio.wrap_future(future), timeout_s)
        except TimeoutError:
            raise UnavailableError("the live session did not answer in time") from None
        if kind == "rejected":
            raise InvalidInputError(
                ("body", "set", payload["name"]), payload["message"],
                value=payload["value"], kind="parameter_error",
            )
        return list(payload)

    async def stop(self, *, timeout_s: float = 30.0) -> str:
        """End the run cleanly (files written); returns the final status."""
        if not self.finished.done():
            with self._lock:
                closed = self._closed
                if not closed:
                    with contextlib.suppress(OSError, ValueError):
                        self._conn.send(("stop", 0))
        try:
            return await asyncio.wait_for(asyncio.wrap_future(self.finished), timeout_s)
        except TimeoutError:
            self.kill()
            return await asyncio.wait_for(asyncio.wrap_future(self.finished), 10.0)

    def kill(self) -> None:
        """Terminate the process at once (shutdown of last resort)."""
        if self.process.is_alive():
            self.process.kill()
