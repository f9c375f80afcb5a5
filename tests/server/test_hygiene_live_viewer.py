"""A live session whose viewer stops reading, or dies, keeps wall-clock pace (issue 13).

The session streams a lap live to the supervised viewer while four busy processes load
the two cores. The viewer is frozen (SIGSTOP: its gRPC server reads nothing, so the SDK's
stream backs up) for 20 s, thawed, then killed and restarted by the supervisor. All the
while the simulated time must follow the wall clock within 5 % (the live process never
waits on the viewer: :mod:`bbw.server.viewer_feed`), and the session reports how much of
its stream it dropped. Before the feed, the same session fell 1-2 s behind within 5 s of
load alone, viewer not even frozen. And a viewer that a SIGKILLed server left running is
stopped by the next server on the same data folder (``viewer.pid``).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import psutil
import pytest
from server_harness import ServerProcess, wait_session, wait_until

pytestmark = pytest.mark.slow

#: Pacing tolerance of the brief: simulated time within 5 % of the wall clock, plus
#: two 50 ms chunks of quantisation and 0.25 s of progress-write interval.
PACE_TOL = 0.05
SLACK_S = 0.35
FROZEN_S = 20.0


@contextlib.contextmanager
def busy() -> Iterator[None]:
    """Four processes spinning on the CPU (the loaded machine of the issue)."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(4)]
    try:
        yield
    finally:
        for proc in procs:
            proc.kill()
            proc.wait()


def _pace(client: httpx.Client, sid: str, wall0: float, sim0: float) -> tuple[float, float]:
    """(simulated, wall) seconds since the reference point."""
    progress = client.get(f"/sessions/{sid}").json()["progress_t_s"]
    return progress - sim0, time.monotonic() - wall0


def test_live_pace_holds_while_the_viewer_is_frozen_and_restarted(
    make_server: Callable[..., ServerProcess]
) -> None:
    server = make_server(viewer=True)  # started before the load: it compiles meanwhile
    with server.client() as client, busy():
        viewer = client.get("/health").json()["viewer"]
        assert viewer["running"], viewer
        sid = client.post("/sessions", json={"scenario": "lap", "live": True}).json()["id"]
        first = wait_until(lambda: client.get(f"/sessions/{sid}").json(),
                           lambda s: (s["progress_t_s"] or 0) > 0.5, timeout_s=60)
        wall0, sim0 = time.monotonic(), first["progress_t_s"]
        assert first["status"] == "running" and first["viewer_url"], first
        samples: list[tuple[float, float]] = []

        os.kill(viewer["pid"], signal.SIGSTOP)
        try:
            while time.monotonic() - wall0 < FROZEN_S:
                time.sleep(1.0)
                samples.append(_pace(client, sid, wall0, sim0))
        finally:
            os.kill(viewer["pid"], signal.SIGCONT)
        os.kill(viewer["pid"], signal.SIGKILL)
        back = wait_until(lambda: client.get("/health").json()["viewer"],
                          lambda v: v["running"] and v["pid"] != viewer["pid"], timeout_s=30)
        assert back["restarts"] >= 1
        for _ in range(5):
            time.sleep(1.0)
            samples.append(_pace(client, sid, wall0, sim0))
        # the stop writes the files (fsync): give a loaded disk time
        client.post(f"/sessions/{sid}/stop", timeout=60)
        done = wait_session(client, sid, timeout_s=60)

    assert done["status"] == "done" and done["stopped"], done["error"]
    lags = [round(sim_s - wall_s, 2) for sim_s, wall_s in samples]
    for sim_s, wall_s in samples:
        assert abs(sim_s - wall_s) <= PACE_TOL * wall_s + SLACK_S, lags
    report = done["viewer"]
    print("viewer report:", report, "lag of the simulated time [s]:", lags)
    assert set(report) >= {"streamed", "error", "sent_chunks", "dropped_chunks", "dropped_s"}
    # (sent_chunks is the sender's own count: lost when it is stopped, stuck, at the end)
    assert report["dropped_chunks"] > 0  # 20 s frozen is more than the pipe holds (~4 s)
    assert 0.0 < report["dropped_s"] <= done["duration_s"]


def test_a_viewer_left_by_a_killed_server_is_stopped_at_the_next_start(
    make_server: Callable[..., ServerProcess], tmp_path: Path
) -> None:
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    first = make_server(data_dir, viewer=True)
    with first.client() as client:
        old_pid = client.get("/health").json()["viewer"]["pid"]
    first.kill()  # SIGKILL: no shutdown, the viewer (a session of its own) stays
    assert psutil.pid_exists(old_pid)
    second = make_server(data_dir, viewer=True)
    try:
        gone = wait_until(lambda: {"alive": psutil.pid_exists(old_pid) and
                                   psutil.Process(old_pid).status() != psutil.STATUS_ZOMBIE},
                          lambda s: not s["alive"], timeout_s=10)
        assert not gone["alive"]
        with second.client() as client:
            assert client.get("/health").json()["viewer"]["pid"] != old_pid
    finally:
        second.stop()
