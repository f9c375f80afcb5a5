"""A live session whose viewer's client reads nothing, whose viewer stops reading, and
whose viewer is killed and restarted, keeps wall-clock pace (issue 13).

The session streams a lap live to the supervised viewer while four busy processes load
the two cores. A client of the viewer's proxy connects and then reads nothing (SIGSTOP:
the issue's frozen browser, ``re_grpc_server broadcast: Sender has been blocked``) for
30 s, the last 10 s of which the viewer itself is frozen too (its gRPC server reads
nothing, so the SDK's stream backs up); then the viewer is killed and the supervisor
restarts it. All the while the simulated time must follow the wall clock within 5 % (the
live process never waits on the viewer: :mod:`bbw.server.viewer_feed`); the stream is
picked up by the new viewer (a fresh client of its proxy reads the session's data from
after the restart), and the session reports how much it dropped and that it reconnected.
Before the feed, the same session fell 1-2 s behind within 5 s of load alone, viewer
not even frozen. And a viewer that a SIGKILLed server left running is stopped by the
next server on the same data folder (``viewer.pid``).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import psutil
import pytest
from server_harness import ServerProcess, wait_session, wait_until
from test_viewer import proxy_sim_times, stalled_client

pytestmark = pytest.mark.slow

#: Pacing tolerance of the brief: simulated time within 5 % of the wall clock, plus
#: two 50 ms chunks of quantisation and 0.25 s of progress-write interval.
PACE_TOL = 0.05
SLACK_S = 0.35
#: The client reads nothing this long [s]; the viewer itself is frozen for the last part.
STALLED_S = 30.0
FROZEN_S = 10.0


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


@dataclass(frozen=True)
class _PaceSample:
    """Simulated time read while ``before_s``..``after_s`` of wall time passed [s]."""

    sim_s: float
    before_s: float
    after_s: float

    def lag_s(self) -> float:
        """How far the simulated time is outside the wall-clock interval (0 inside)."""
        return min(self.sim_s - self.before_s, 0.0) + max(self.sim_s - self.after_s, 0.0)

    def within(self, tol: float, slack_s: float) -> bool:
        return abs(self.lag_s()) <= tol * self.after_s + slack_s


def _pace(client: httpx.Client, sid: str, wall0: float, sim0: float) -> _PaceSample:
    """The session's simulated time and the wall time around the request, since the
    reference point (a slow request is the server's latency, not the loop's pace)."""
    before_s = time.monotonic() - wall0
    progress = client.get(f"/sessions/{sid}").json()["progress_t_s"]
    return _PaceSample(progress - sim0, before_s, time.monotonic() - wall0)


def _sample_for(client: httpx.Client, sid: str, ref: tuple[float, float], until_s: float,
                samples: list[_PaceSample]) -> None:
    """Pace samples, one a second, until ``until_s`` of wall time since ``ref``."""
    while time.monotonic() - ref[0] < until_s:
        time.sleep(1.0)
        samples.append(_pace(client, sid, *ref))


def test_live_pace_holds_while_the_viewer_stalls_and_is_restarted(
    make_server: Callable[..., ServerProcess], tmp_path: Path
) -> None:
    began = time.monotonic()
    server = make_server(viewer=True)  # started before the load: it compiles meanwhile
    phases = {"server_s": time.monotonic() - began}
    with server.client() as client, busy():
        viewer = client.get("/health").json()["viewer"]
        assert viewer["running"], viewer
        sid = client.post("/sessions", json={"scenario": "lap", "live": True}).json()["id"]
        first = wait_until(lambda: client.get(f"/sessions/{sid}").json(),
                           lambda s: (s["progress_t_s"] or 0) > 0.5, timeout_s=60)
        ref = (time.monotonic(), first["progress_t_s"])
        phases["first_progress_s"] = ref[0] - began
        assert first["status"] == "running" and first["viewer_url"], first
        samples: list[_PaceSample] = []

        with stalled_client(viewer["grpc_port"], tmp_path / "stalled.rrd"):
            _sample_for(client, sid, ref, STALLED_S - FROZEN_S, samples)
            os.kill(viewer["pid"], signal.SIGSTOP)
            try:
                _sample_for(client, sid, ref, STALLED_S, samples)
            finally:
                os.kill(viewer["pid"], signal.SIGCONT)
        os.kill(viewer["pid"], signal.SIGKILL)
        back = wait_until(lambda: client.get("/health").json()["viewer"],
                          lambda v: v["running"] and v["pid"] != viewer["pid"], timeout_s=30)
        assert back["restarts"] >= 1 and back["grpc_port"] == viewer["grpc_port"], back
        restarted_t_s = client.get(f"/sessions/{sid}").json()["progress_t_s"]
        phases["restarted_s"] = time.monotonic() - began
        # the stream is picked up: a client of the new viewer gets the data that follows
        pulled = proxy_sim_times(back["grpc_port"], tmp_path / "after.rrd", sid,
                                 after_s=restarted_t_s + 1.0)
        samples.append(_pace(client, sid, *ref))
        phases["pulled_s"] = time.monotonic() - began
        # the stop writes the files (fsync): give a loaded disk time
        client.post(f"/sessions/{sid}/stop", timeout=60)
        done = wait_session(client, sid, timeout_s=60)
        phases["stopped_s"] = time.monotonic() - began

    assert done["status"] == "done" and done["stopped"], done["error"]
    print("phases [s since the start]:", {k: round(v, 1) for k, v in phases.items()})
    lags = [round(sample.lag_s(), 2) for sample in samples]
    report = done["viewer"]
    print("viewer report:", report, "lag of the simulated time [s]:", lags)
    assert all(sample.within(PACE_TOL, SLACK_S) for sample in samples), lags
    assert pulled.size and pulled[-1] > restarted_t_s + 1.0, (restarted_t_s, pulled[-3:])
    assert report["streamed"] is True and report["reconnects"] >= 1, report
    # what went into the severed stream and what came while the viewer was away is lost
    assert report["dropped_chunks"] > 0, report
    assert 0.0 < report["dropped_s"] <= done["duration_s"], report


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
