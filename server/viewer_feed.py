"""The live session's path to the Rerun viewer: a pipe that never blocks, to a process
of its own that does every rerun call.

The control loop of a live session (:func:`bbw.server.live.live_main`) must never wait
on the viewer. It did while it streamed to the viewer itself: on a loaded machine the
SDK's work (Arrow conversion, encoding, the gRPC client's threads) shared the live
process and its GIL with the loop, which then fell behind the wall clock (issue 13: 162 s
of wall time for 103 s simulated; 1-2 s behind after 5 s with four busy processes on two
cores, measured, while the same session without a viewer kept within 0.07 s), and a
viewer whose server reads nothing (``re_grpc_server broadcast: Sender has been blocked``)
made the SDK's sends and final flush wait ("Flush timed out").

The guarantee is :class:`ViewerFeed`: the loop hands each chunk to
:meth:`ViewerFeed.chunk`, which pickles it and writes it to a non-blocking pipe (enlarged
to :data:`PIPE_BYTES`); what the pipe cannot take at once waits as one pending message,
and a chunk that arrives while one is pending is dropped and counted. Nothing there can
block. The other end is a sender process (:func:`sender_main`) that owns the
:class:`~bbw.sessions.io.rerun_output.LiveRecording` and reports at the end on its
stdout. It watches its parent by the pipe: when the live process dies it reads
end-of-file, flushes what it has and exits.

The sender runs at the live process's priority. At ``nice`` +10 beside four busy
processes on two cores it got so little CPU that importing rerun took over 60 s
(measured): the viewer got nothing of the session. The loop needs no lower priority
beside it: it sleeps between chunks and a waking process gets a CPU within a few ms.

The sender sends the first chunk at once (the live view has the ``sim_time`` timeline and
data from the session's start) and then what arrived over :data:`BATCH_S` of wall time as
one send: the web viewer pays per message (one per entity and send), and in headless
chromium on a loaded machine it took in 50 ms chunks about 20x slower than they came
(1 s of a lap shown after 46 s, measured), so the live view stayed on its first second.

A viewer that dies severs the SDK's gRPC stream for good (rerun-sdk 0.41 neither
reconnects nor raises on a send; only a flush raises). Before each send the sender
flushes with a short timeout; a flush that fails at once means the stream is severed:
the batch sent before it is counted lost, and once the viewer's port answers again (the
supervisor restarts it on the same ports) a new stream is opened, blueprint included,
and counted in ``reconnects``. All of that waits in the sender, never in the loop.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import pickle
import select
import socket
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import IO, TYPE_CHECKING, Any
from urllib.parse import urlsplit

import numpy as np

from bbw.core.telemetry import BrakingEvent, Telemetry
from bbw.sessions.errors import one_line

if TYPE_CHECKING:
    from bbw.server.records import ViewerReport
    from bbw.sessions.io.rerun_output import LiveRecording

__all__ = ["BATCH_S", "PIPE_BYTES", "ViewerFeed", "sender_main"]

#: Size asked for the pipe to the sender (Linux caps it at /proc/sys/fs/pipe-max-size,
#: 1 MiB by default): a 50 ms chunk pickles to about 1.7 kB, so the sender may fall about
#: 30 s behind before chunks are dropped (it took 5-7 s to start on two cores at a load
#: of 9-17, measured; a 128 kB pipe dropped the session's first 8 s), and it catches up
#: in one send.
PIPE_BYTES = 1 << 20
#: Errors the SDK raises on a stream it cannot write (see ``LiveRecording``).
_SEND_ERRORS = (RuntimeError, ValueError, OSError)
#: Wall time over which the sender gathers chunks into one send, after the first [s].
BATCH_S = 1.0
#: How long after a failed stream the sender tries to open it again [s].
_REOPEN_AFTER_S = 1.0
#: Timeout of the flush that checks the stream before each send [s]: a severed stream
#: fails it at once, a slow viewer only by running out of it.
_CHECK_TIMEOUT_S = 0.2
_HEADER = struct.Struct("<I")
_FLUSH_TIMEOUT_S = 5.0
#: The sender's program (``-c``, not ``-m``: the messages it unpickles must be this
#: module's classes, not those of a ``__main__`` copy).
_SENDER = "import sys; from bbw.server.viewer_feed import sender_main; sys.exit(sender_main())"


@dataclass(frozen=True)
class _Chunk:
    telemetry: Telemetry


@dataclass(frozen=True)
class _Mark:
    t_s: float
    text: str


@dataclass(frozen=True)
class _End:
    events: list[BrakingEvent]


_Message = _Chunk | _Mark | _End


def _span_s(t_s: np.ndarray) -> float:
    """Simulated time covered by a chunk of samples ``t_s`` (n samples of one period)."""
    n = len(t_s)
    return 0.0 if n < 2 else float(t_s[-1] - t_s[0]) * n / (n - 1)


# --------------------------------------------------------------------------- live side


class ViewerFeed:
    """Send a live session to the viewer without ever blocking the caller.

    Parameters
    ----------
    session_id : str
        The recording id.
    url : str
        The viewer's gRPC proxy.
    """

    def __init__(self, session_id: str, url: str) -> None:
        self.dropped_chunks = 0
        self.dropped_s = 0.0
        self._pending = b""
        self._end_sent = False
        self._events: list[BrakingEvent] = []
        self._error: str | None = None
        self._proc: subprocess.Popen[bytes] | None
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _SENDER, session_id, url],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, close_fds=True,
            )
        except OSError as exc:
            self._proc = None
            self._error = f"the viewer feed could not start ({one_line(exc)})"
            return
        assert self._proc.stdin is not None  # noqa: S101 - stdin=PIPE above
        self._fd = self._proc.stdin.fileno()
        with contextlib.suppress(OSError, AttributeError):  # Linux only; a smaller pipe works
            fcntl.fcntl(self._fd, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        os.set_blocking(self._fd, False)

    def _write_pending(self) -> None:
        """Write what the pipe takes now of the pending message."""
        if not self._pending or self._proc is None:
            return
        try:
            written = os.write(self._fd, self._pending)
        except BlockingIOError:
            return
        except OSError as exc:  # the sender is gone
            self._error = self._error or f"the viewer feed ended ({one_line(exc)})"
            self._proc_gone()
            return
        self._pending = self._pending[written:]

    def _proc_gone(self) -> None:
        self._pending = b""
        if self._proc is not None:
            with contextlib.suppress(OSError):
                self._proc.kill()
            self._proc.wait()
            self._proc = None

    def _offer(self, message: _Message) -> bool:
        """Queue ``message`` unless one is still pending; never blocks."""
        self._write_pending()
        if self._pending or self._proc is None:
            return False
        data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        self._pending = _HEADER.pack(len(data)) + data
        self._write_pending()
        return True

    def chunk(self, telemetry: Telemetry) -> None:
        """Send the next chunk of telemetry, or drop it (counted) if the viewer lags."""
        if not self._offer(_Chunk(telemetry)):
            self.dropped_chunks += 1
            self.dropped_s += _span_s(telemetry["t_s"])

    def mark(self, t_s: float, text: str) -> None:
        """Send a ``/events`` text entry (a parameter change), or drop it."""
        self._offer(_Mark(t_s, text))

    def end(self, events: list[BrakingEvent]) -> None:
        """Offer the end of the stream (the braking events) without waiting: the sender
        flushes while the caller writes the files; :meth:`close` finishes."""
        self._events = events
        self._end_sent = self._offer(_End(events))

    def cancel(self) -> None:
        """Stop the sender without sending anything more (the run could not be built)."""
        self._proc_gone()

    def close(self, *, timeout_s: float = 15.0) -> ViewerReport:
        """Finish sending the end of the stream (:meth:`end`), let the sender flush, and
        report; waits at most ``timeout_s`` in all (half of it for the sender to take
        the end), then stops the sender.
        """
        deadline = time.monotonic() + timeout_s
        sent = self._end_sent
        while self._proc is not None and time.monotonic() < deadline - timeout_s / 2:
            if not self._pending and not sent:
                sent = self._offer(_End(self._events))
            if not self._pending and sent:
                break
            with contextlib.suppress(OSError, ValueError):
                select.select([], [self._fd], [], 0.1)
            self._write_pending()
        report: dict[str, Any] = {}
        if self._proc is not None and not sent:
            self._error = self._error or "the viewer did not take the data in time"
            self._proc_gone()
        if self._proc is not None:
            try:  # it closes the pipe: the sender reads its end, flushes and reports
                out, _ = self._proc.communicate(timeout=max(deadline - time.monotonic(), 0.1))
                report = json.loads(out.decode() or "{}")
            except subprocess.TimeoutExpired:
                self._error = self._error or "the viewer did not take the data in time"
            except ValueError:
                self._error = self._error or "the viewer feed sent no report"
            self._proc_gone()
        # imported here: the sender process imports this module, and bbw.server.records
        # pulls in the runner (scipy, control, matplotlib: 4 s on a loaded machine)
        from bbw.server.records import ViewerReport

        error = report.get("error") or self._error
        return ViewerReport(
            streamed=bool(report.get("streamed")) and sent,
            error=error,
            sent_chunks=int(report.get("sent_chunks", 0)),
            dropped_chunks=self.dropped_chunks + int(report.get("lost_chunks", 0)),
            dropped_s=round(self.dropped_s + float(report.get("lost_s", 0.0)), 3),
            reconnects=int(report.get("reconnects", 0)),
        )


# --------------------------------------------------------------------------- sender


def _read_message(stream: IO[bytes]) -> _Message | None:
    header = stream.read(_HEADER.size)
    if len(header) < _HEADER.size:
        return None
    (size,) = _HEADER.unpack(header)
    data = stream.read(size)
    if len(data) < size:
        return None
    message: _Message = pickle.loads(data)  # noqa: S301 - our own live process wrote it
    return message


def _answers(url: str) -> bool:
    """True if something accepts a TCP connection on the port of the viewer's ``url``."""
    parts = urlsplit(url)
    try:
        with socket.create_connection((parts.hostname or "127.0.0.1", parts.port or 80),
                                      timeout=0.2):
            return True
    except OSError:
        return False


class _Sender:
    """The sender process's state: the stream (opened again after it was severed) and the
    chunks gathered for the next send."""

    def __init__(self, session_id: str, url: str) -> None:
        self.session_id, self.url = session_id, url
        self.rec: LiveRecording | None = None
        self.failed_at = -_REOPEN_AFTER_S
        self.error: str | None = None
        self.opened = 0
        self.sent_chunks = 0
        self.lost_chunks = 0
        self.lost_s = 0.0
        self.batch: list[Telemetry] = []
        self.last_send = -BATCH_S  # the first chunk goes at once
        self.last_sent = (0, 0.0)  # chunks and span of the previous send (lost if severed)

    def stream(self) -> LiveRecording | None:
        """The open stream; a new one once the viewer answers after a failure."""
        if self.rec is None and time.monotonic() - self.failed_at >= _REOPEN_AFTER_S:
            if self.opened and not _answers(self.url):  # not back yet: no 5 s connect wait
                self.failed_at = time.monotonic()
                return None
            from bbw.sessions.io.rerun_output import LiveRecording

            try:
                self.rec = LiveRecording(session_id=self.session_id, url=self.url,
                                         flush_timeout_s=_FLUSH_TIMEOUT_S)
                self.opened += 1
            except _SEND_ERRORS as exc:
                self.fail(exc)
        return self.rec

    def fail(self, exc: BaseException) -> None:
        self.error = one_line(exc)
        self.failed_at = time.monotonic()
        if self.rec is not None:
            with contextlib.suppress(*_SEND_ERRORS):
                self.rec.close()
        self.rec = None

    def _lose(self, chunks: int, span_s: float) -> None:
        self.lost_chunks += chunks
        self.lost_s += span_s

    def _check(self, rec: LiveRecording) -> bool:
        """False (the stream closed, the previous send counted lost) if it is severed."""
        started = time.monotonic()
        try:
            rec.recording.flush(timeout_sec=_CHECK_TIMEOUT_S)
        except _SEND_ERRORS as exc:
            if time.monotonic() - started >= _CHECK_TIMEOUT_S:
                return True  # a slow viewer, not a dead one: the data is still queued
            self.sent_chunks -= self.last_sent[0]
            self._lose(*self.last_sent)
            self.last_sent = (0, 0.0)
            self.fail(exc)
            self.failed_at -= _REOPEN_AFTER_S  # open the next one as soon as it answers
            return False
        return True

    def send_batch(self) -> None:
        """Send the gathered chunks as one (or count them lost without a stream)."""
        if not self.batch:
            return
        chunks, span_s = len(self.batch), sum(_span_s(c["t_s"]) for c in self.batch)
        telemetry = Telemetry.concatenate(self.batch)
        self.batch, self.last_send = [], time.monotonic()
        rec = self.stream()
        if rec is not None and not self._check(rec):
            rec = self.stream()  # at once if the viewer is back already
        if rec is None:
            self._lose(chunks, span_s)
            return
        try:
            rec.send_chunk(telemetry)
        except _SEND_ERRORS as exc:
            self.fail(exc)
            self._lose(chunks, span_s)
            return
        self.sent_chunks += chunks
        self.last_sent = (chunks, span_s)

    def handle(self, message: _Message) -> bool:
        """Take one message; True once the end was sent."""
        match message:
            case _Chunk(telemetry):
                self.batch.append(telemetry)
                if time.monotonic() - self.last_send >= BATCH_S:
                    self.send_batch()
                return False
            case _Mark(t_s, text):
                self.send_batch()
                rec = self.stream()
                if rec is not None:
                    try:
                        rec.mark(t_s, text, level="WARN")
                    except _SEND_ERRORS as exc:
                        self.fail(exc)
                return False
            case _End(events):
                self.send_batch()
                rec = self.stream()
                if rec is None:
                    return False
                try:
                    rec.send_events(events)
                    rec.close()
                except _SEND_ERRORS as exc:
                    self.fail(exc)
                    return False
                return True

    def report(self, streamed: bool) -> dict[str, Any]:
        return {"streamed": streamed, "error": self.error,
                "sent_chunks": self.sent_chunks, "lost_chunks": self.lost_chunks,
                "lost_s": self.lost_s, "reconnects": max(self.opened - 1, 0)}


def sender_main() -> int:
    """Body of the sender process: ``argv`` is the session id and the viewer's URL; the
    messages come on stdin; the report goes to stdout as one JSON object."""
    session_id, url = sys.argv[1:]
    sender = _Sender(session_id, url)
    sender.stream()  # import rerun and connect while the live process builds its run
    streamed = False
    while (message := _read_message(sys.stdin.buffer)) is not None:
        streamed = sender.handle(message)
        if streamed:
            break
    if not streamed:  # the live process died: send and flush what came
        sender.send_batch()
        if sender.rec is not None:
            with contextlib.suppress(*_SEND_ERRORS):
                sender.rec.close()
    sys.stdout.write(json.dumps(sender.report(streamed)))
    return 0

