"""Rounds of concurrent live sessions leave nothing behind (the untimed part of
``bench/soak.py``).

Each round runs five live ``step`` sessions (3.2 s of simulated time each) at once. Every
session must end ``done`` by itself with files covering its whole run: a live run is
simulated in 50 ms chunks, and a chunk lost or repeated between the process and its
files would show as a gap or a repeat in the tick times. Afterwards the server's process
tree is the one it had before (each live session's process has exited), its memory is
back near where it was, and the database connections do not grow with the number of
sessions run (each live session has a thread of its own in the server, which opens one).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from datetime import datetime

import httpx
import psutil
import pytest
from server_harness import (
    ServerProcess,
    check_session_files,
    stopped_cleanly,
    wait_session,
    wait_until,
)

#: long-running: `make test-slow` (and CI) runs it, not the quick `make test`
pytestmark = pytest.mark.slow

SESSIONS_PER_ROUND = 5
ROUNDS = 2
STEP_DURATION_S = 3.2  # the ``step`` scenario
#: A live-session process holds ~150-200 MB (RSS) of its own: one left over would show.
LEFTOVER_RSS_MB = 50.0


def _tree(server: ServerProcess) -> list[psutil.Process]:
    assert server.proc is not None
    return psutil.Process(server.proc.pid).children(recursive=True)


def _tree_rss_mb(server: ServerProcess) -> float:
    assert server.proc is not None
    procs = [psutil.Process(server.proc.pid), *_tree(server)]
    return sum(p.memory_info().rss for p in procs) / 1e6


def _connections(client: httpx.Client) -> int:
    return int(client.get("/health").json()["engine"]["db_connections"])


def _round(client: httpx.Client, server: ServerProcess) -> None:
    body = {"scenario": "step", "live": True}
    ids = [client.post("/sessions", json=body).json()["id"] for _ in range(SESSIONS_PER_ROUND)]
    sessions = [wait_session(client, sid, timeout_s=60) for sid in ids]
    for session in sessions:
        assert session["status"] == "done", session["error"]
        assert not session["stopped"]
        assert math.isclose(session["duration_s"], STEP_DURATION_S)
        check_session_files(server.data_dir / "sessions" / session["id"], session["id"],
                            session["duration_s"])
    # they ran side by side: each started before any of them had finished
    started = [datetime.fromisoformat(s["started_at"]) for s in sessions]
    finished = [datetime.fromisoformat(s["finished_at"]) for s in sessions]
    assert max(started) < min(finished)


def test_rounds_of_live_sessions_leave_no_process_memory_or_connection(
    make_server: Callable[..., ServerProcess],
) -> None:
    server = make_server(workers=2, max_live_sessions=SESSIONS_PER_ROUND)
    with server.client() as client:
        before = {p.pid for p in _tree(server)}
        rss_before_mb = _tree_rss_mb(server)
        connections = []
        for _ in range(ROUNDS):
            _round(client, server)
            wait_until(lambda: client.get("/health").json()["engine"],
                       lambda e: e["live_sessions"] == 0, timeout_s=10)
            connections.append(_connections(client))
            server.remember_children()
        # the live processes exited; the pool's workers are the ones it started with
        wait_until(lambda: {"pids": sorted(p.pid for p in _tree(server))},
                   lambda t: set(t["pids"]) == before, timeout_s=10)
        assert _tree_rss_mb(server) - rss_before_mb < LEFTOVER_RSS_MB
        # a connection kept per ended session would add SESSIONS_PER_ROUND in a round
        assert connections[-1] - connections[0] < SESSIONS_PER_ROUND, connections
    assert stopped_cleanly(server.stop())
    assert server.leftovers() == [], "a process outlived the server"
