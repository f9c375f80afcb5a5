"""The HTTP protocol of ``bbw serve``: uvicorn's h11 protocol with the limits it lacks.

uvicorn times out an idle keep-alive connection, but not a request whose headers never
end: 1000 half-sent requests were held for as long as their clients wished, and at the
file-descriptor limit every ``accept`` failed and logged a traceback (82 MB of log in
30 s) while ``/health`` timed out. :func:`guarded_protocol` adds:

- a **header timeout**: a connection whose request headers are not complete within
  ``header_timeout_s`` of its opening (or of the end of its previous response) is
  closed; a request whose headers are in is never cut off (an upload can take its time);
- a **cap on connections**: past ``max_connections`` open at once, a new connection gets
  ``503`` and is closed at once, so the process stays clear of its file-descriptor
  limit (which :func:`raise_fd_limit` lifts to the hard limit).

The keep-alive timeout is uvicorn's own (``timeout_keep_alive``).
"""

from __future__ import annotations

import asyncio
import contextlib
import resource

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

__all__ = ["FD_RESERVE", "guarded_protocol", "raise_fd_limit"]

#: File descriptors kept for everything but client connections (database, pipes of the
#: worker processes, session files).
FD_RESERVE = 256
_BUSY_TEXT = b"too many connections: try again later"
_BUSY = (
    b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: text/plain; charset=utf-8\r\n"
    b"connection: close\r\ncontent-length: %d\r\n\r\n%s" % (len(_BUSY_TEXT), _BUSY_TEXT)
)


def raise_fd_limit() -> int:
    """Lift the soft limit of open files to the hard one; returns the soft limit now."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard == resource.RLIM_INFINITY or soft < hard:
        with contextlib.suppress(ValueError, OSError):
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    return resource.getrlimit(resource.RLIMIT_NOFILE)[0]


def guarded_protocol(*, header_timeout_s: float, max_connections: int) -> type[H11Protocol]:
    """The h11 protocol class with a header timeout and a cap on open connections.

    Parameters
    ----------
    header_timeout_s : float
        Longest wait for a request's headers to be complete [s].
    max_connections : int
        Most connections open at once; more are answered 503 and closed.
    """

    class GuardedH11Protocol(H11Protocol):
        _header_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: asyncio.BaseTransport) -> None:
            if len(self.connections) >= max_connections:
                assert isinstance(transport, asyncio.WriteTransport), "a TCP transport"
                transport.write(_BUSY)
                transport.close()
                return
            super().connection_made(transport)  # type: ignore[arg-type] # a TCP transport
            self._arm_header_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            if self.transport is None:  # refused in connection_made
                return
            self._disarm_header_timer()
            super().connection_lost(exc)

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm_header_timer()

        def _arm_header_timer(self) -> None:
            self._disarm_header_timer()
            self._header_timer = self.loop.call_later(header_timeout_s, self._header_timeout)

        def _disarm_header_timer(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _header_timeout(self) -> None:
            self._header_timer = None
            # h11 stays IDLE for the client until the request's headers have all arrived
            if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
                self.transport.close()

    return GuardedH11Protocol
