"""Held-open connections (slowloris) cannot starve ``bbw serve`` (issue 14, finding 7).

1000 connections that send half a request and wait were held as long as their clients
liked; at the file-descriptor limit ``/health`` timed out and the log grew by tracebacks.
Now a request's headers must be in within ``BBW_HEADER_TIMEOUT_S``, an idle keep-alive
connection is closed after ``BBW_KEEP_ALIVE_S``, and past ``BBW_MAX_CONNECTIONS`` a new
connection gets 503 at once. The server is ``bbw serve`` (serve_cli), which installs them.
"""

from __future__ import annotations

import contextlib
import socket
import time
from collections.abc import Callable, Iterator

import httpx
import numpy as np
import pytest
from server_harness import ServerProcess

HELD = 1000
HEADER_TIMEOUT_S = 4.0
HALF_REQUEST = b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: "


def _hold(port: int, n: int) -> list[socket.socket]:
    held = []
    for _ in range(n):
        sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        sock.sendall(HALF_REQUEST)
        held.append(sock)
    return held


def _closed_by_server(sock: socket.socket) -> bool:
    """True if the server has closed ``sock`` (whatever it sent before is read first)."""
    sock.settimeout(0.01)
    try:
        while sock.recv(65536):
            pass
    except TimeoutError:
        return False
    except OSError:  # reset
        return True
    return True


@contextlib.contextmanager
def _closing(socks: list[socket.socket]) -> Iterator[None]:
    try:
        yield
    finally:
        for sock in socks:
            sock.close()


@pytest.fixture(scope="module")
def served(make_server: Callable[..., ServerProcess]) -> ServerProcess:
    return make_server(cli=True, header_timeout_s=HEADER_TIMEOUT_S, keep_alive_s=2,
                       max_connections=1500)


def test_1000_held_connections_neither_delay_health_nor_stay(served: ServerProcess) -> None:
    log_before = served.log_path.stat().st_size
    started = time.monotonic()
    held = _hold(served.port, HELD)
    opened = time.monotonic()
    with _closing(held), httpx.Client(base_url=served.base_url, timeout=5) as client:
        latencies_ms = []
        while time.monotonic() - started < HEADER_TIMEOUT_S - 0.5:
            t0 = time.perf_counter()
            assert client.get("/health").status_code == 200
            latencies_ms.append((time.perf_counter() - t0) * 1000)
            time.sleep(0.01)
        p99_ms = float(np.percentile(latencies_ms, 99))
        assert len(latencies_ms) >= 50
        assert p99_ms < 100, (p99_ms, len(latencies_ms))  # the bar
        print(f"{HELD} held, opened in {opened - started:.2f} s: /health p99 {p99_ms:.1f} ms"
              f" over {len(latencies_ms)} requests")
        assert not any(_closed_by_server(s) for s in held[-50:])  # still in their timeout
        time.sleep(HEADER_TIMEOUT_S + 1.5 - (time.monotonic() - opened))
        closed = sum(_closed_by_server(s) for s in held)
        assert closed == HELD, closed
        assert client.get("/health").status_code == 200
    grew = served.log_path.stat().st_size - log_before
    print(f"the log grew {grew} B")
    assert grew < 1_000_000


def test_an_idle_keep_alive_connection_is_closed(served: ServerProcess) -> None:
    with socket.create_connection(("127.0.0.1", served.port), timeout=5) as sock:
        sock.sendall(b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        assert sock.recv(65536).startswith(b"HTTP/1.1 200")
        time.sleep(3.0)  # keep_alive_s=2
        assert _closed_by_server(sock)


def test_connections_past_the_cap_get_503_and_the_service_recovers(
    make_server: Callable[..., ServerProcess],
) -> None:
    capped = make_server(cli=True, header_timeout_s=2.0, max_connections=64)
    held = _hold(capped.port, 64)
    with _closing(held):
        with socket.create_connection(("127.0.0.1", capped.port), timeout=5) as extra:
            answer = extra.recv(65536)
        assert answer.startswith(b"HTTP/1.1 503"), answer
        time.sleep(3.0)  # the held ones time out
        with httpx.Client(base_url=capped.base_url, timeout=5) as client:
            assert client.get("/health").status_code == 200
