"""The supervised Rerun viewer: started with the service on 127.0.0.1, a live session
streams to it, it comes back when killed, and nothing of it is left after shutdown."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from urllib.parse import quote

import httpx
import numpy as np
import psutil
from rerun.chunk import RrdReader
from server_harness import ServerProcess, free_port, stopped_cleanly, wait_session, wait_until

from bbw.sessions.io.rerun_layout import TIMELINE
from bbw.sessions.io.rerun_viewer import grpc_url, rerun_executable


def _reader_argv(grpc_port: int, path: Path) -> list[str]:
    """A client of the proxy that saves what it receives to ``path`` (``rerun --save``)."""
    return [rerun_executable(), "--bind", "127.0.0.1", "--port", str(free_port()),
            "--save", str(path), grpc_url(grpc_port)]


def _sim_times(path: Path, session_id: str) -> np.ndarray:
    """sim_time [s] of the ``/pressure/reference`` rows of ``session_id`` in ``path``."""
    times: list[float] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a stream being written has no footer yet
        reader = RrdReader(path)
        for store in reader.recordings():
            if store.recording_id != session_id:
                continue
            for chunk in reader.stream(store=store):
                batch = chunk.to_record_batch()
                if chunk.entity_path == "/pressure/reference" and TIMELINE in batch.schema.names:
                    times += [t.total_seconds() for t in batch.column(TIMELINE).to_pylist()]
    return np.sort(np.array(times))


def proxy_sim_times(grpc_port: int, path: Path, session_id: str, *, after_s: float = -1.0,
                    timeout_s: float = 30.0) -> np.ndarray:
    """sim_time [s] of the ``/pressure/reference`` rows of recording ``session_id`` that a
    late client of the proxy has received, read back once one lies after ``after_s`` (or
    when ``timeout_s`` ran out: then maybe empty)."""
    proc = subprocess.Popen(_reader_argv(grpc_port, path), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    times = np.zeros(0)
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not (times.size and times[-1] > after_s):
            time.sleep(0.3)
            with contextlib.suppress(Exception):  # not written yet, or half a record
                times = _sim_times(path, session_id)
        return times
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@contextlib.contextmanager
def stalled_client(grpc_port: int, path: Path) -> Iterator[None]:
    """A client of the proxy that connects, then reads nothing (SIGSTOP) while inside."""
    proc = subprocess.Popen(_reader_argv(grpc_port, path), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        wait_until(lambda: {"size": path.stat().st_size if path.exists() else 0},
                   lambda s: s["size"] > 0, timeout_s=30)
        proc.send_signal(signal.SIGSTOP)
        yield
    finally:
        proc.send_signal(signal.SIGCONT)
        proc.kill()
        proc.wait(timeout=10)


def _listening(pid: int) -> set[str]:
    return {c.laddr.ip for c in psutil.Process(pid).net_connections(kind="inet")
            if c.status == psutil.CONN_LISTEN}


def test_viewer_is_supervised_streamed_to_and_stopped(
    make_server: Callable[..., ServerProcess], tmp_path: Path
) -> None:
    server = make_server(viewer=True)
    with server.client() as client:
        viewer = client.get("/health").json()["viewer"]
        assert viewer["running"] and viewer["restarts"] == 0, viewer
        first_pid, grpc_port, web_port = viewer["pid"], viewer["grpc_port"], viewer["web_port"]
        assert _listening(first_pid) == {"127.0.0.1"}
        assert httpx.get(f"http://127.0.0.1:{web_port}/", timeout=10).status_code == 200

        session = client.post("/sessions", json={"scenario": "step", "live": True}).json()
        done = wait_session(client, session["id"], timeout_s=60)
        assert done["status"] == "done", done["error"]
        report = done["viewer"]
        assert report["streamed"] is True and report["error"] is None, report
        assert done["viewer"]["dropped_chunks"] == 0  # nothing held the viewer back
        assert done["viewer_url"] == viewer["url"]
        rrd_url = f"{server.base_url}/sessions/{session['id']}/recording.rrd"
        assert done["recording_viewer_url"] == (
            f"http://127.0.0.1:{web_port}/?url={quote(rrd_url, safe='')}")
        own = client.get(f"/sessions/{session['id']}/recording.rrd",
                         headers={"Origin": f"http://127.0.0.1:{web_port}"})
        assert own.headers["access-control-allow-origin"] == f"http://127.0.0.1:{web_port}"
        other = client.get(f"/sessions/{session['id']}/recording.rrd",
                           headers={"Origin": "http://evil.example"})
        assert "access-control-allow-origin" not in other.headers
        pulled = proxy_sim_times(grpc_port, tmp_path / "pulled.rrd", session["id"], after_s=3.0)
        assert pulled.size and pulled[-1] > 3.0, pulled  # the whole 3.2 s step reached it

        os.kill(first_pid, signal.SIGKILL)
        back = wait_until(
            lambda: client.get("/health").json()["viewer"],
            lambda v: v["running"] and v["pid"] not in (None, first_pid),
            timeout_s=30, interval_s=0.2,
        )
        assert back["restarts"] >= 1 and back["web_port"] == web_port
        second_pid = back["pid"]
        whole = client.post("/sessions", json={"scenario": "step"}).json()
        assert wait_session(client, whole["id"])["viewer"]["streamed"] is True
    assert stopped_cleanly(server.stop())
    for pid in (first_pid, second_pid):
        assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    assert not (server.data_dir / "viewer.pid").exists()
