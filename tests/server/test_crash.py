"""A worker process killed (SIGKILL) under a running server costs no accepted work.

A worker can die of things no input explains (the OOM killer, an operator's ``kill``, a
crash in a native library). The service contract is that this loses nothing:

* **batch**: the laps in flight in the dead worker's pool are rerun one by one on a fresh
  pool (:func:`bbw.sessions.batch.run_batch`), so every lap of the batch gets an outcome,
  ``done``, or ``failed`` with a reason naming the worker's death;
* **whole sessions**: a session whose pool broke under it is rerun alone on a fresh
  process; the broken pool is replaced, so later sessions and lap uploads (checked in
  the same pool) run. No session is left ``running`` or ``queued``.

The processes are found in the server's process tree (see :func:`_forkserver`): every
process the engine starts is forked by the server's forkserver; a batch process starts a
forkserver of its own, whose children are the batch's pool workers.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Callable
from pathlib import Path

import httpx
import psutil
import pytest
from server_harness import (
    ServerProcess,
    mcap_topics,
    partial_files,
    still_serving,
    upload,
    wait_batch,
    wait_session,
    wait_until,
)

from bbw.server.worker import LAP_WORKER_NAME
from bbw.sessions.circuit import load_track
from bbw.sessions.io.lever import write_lever_mcap
from bbw.sessions.lapgen import generate_stint, riders

#: long-running: `make test-slow` (and CI) runs it, not the quick `make test`
pytestmark = pytest.mark.slow

N_LAPS = 8  # ~0.5 s of compute each: the batch runs a few seconds on 2 workers


@pytest.fixture(scope="module")
def many_laps(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Eight whole generated laps (~100 s of lever reference each), as lever MCAP files."""
    folder = tmp_path_factory.mktemp("crash_laps")
    paths = []
    for trace in generate_stint(load_track("valle"), laps=N_LAPS, rider=riders()[1], seed=5):
        path = folder / f"lap{trace.lap_index}.mcap"
        write_lever_mcap(path, trace.t_s, trace.p_ref_bar, metadata=trace.metadata())
        paths.append(path)
    return paths


# --------------------------------------------------------------------------- processes


def _is_forkserver(proc: psutil.Process) -> bool:
    return any("multiprocessing.forkserver" in part for part in proc.cmdline())


def _forkserver(server: ServerProcess) -> psutil.Process:
    """The server's forkserver: the parent of every process the engine starts."""
    assert server.proc is not None
    (forkserver,) = [p for p in psutil.Process(server.proc.pid).children() if _is_forkserver(p)]
    return forkserver


def _batch_workers(server: ServerProcess) -> list[psutil.Process]:
    """Pool workers of the running batch: children of the batch process's forkserver.

    The batch process is the one child of the server's forkserver that has a forkserver
    of its own.
    """
    workers = []
    for child in _forkserver(server).children():
        for grandchild in child.children():
            if _is_forkserver(grandchild):
                workers += grandchild.children()
    return workers


def _session_workers(server: ServerProcess) -> list[psutil.Process]:
    """Processes of the session pool, when no live session or batch runs: the children of
    the server's forkserver (a batch process would have children of its own), less the
    lap-check worker (named by its initializer)."""
    return [p for p in _forkserver(server).children()
            if not p.children() and p.name() != LAP_WORKER_NAME]


def _kill(proc: psutil.Process) -> None:
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)


def _stats(client: httpx.Client) -> dict:
    return client.get("/health").raise_for_status().json()["engine"]


# --------------------------------------------------------------------------- batches


def test_killing_a_batch_worker_loses_no_lap(
    make_server: Callable[..., ServerProcess], many_laps: list[Path]
) -> None:
    server = make_server(workers=2)
    with server.client() as client:
        lap_ids = [upload(client, path).json()["id"] for path in many_laps]
        batch = client.post("/batches", json={"lap_ids": lap_ids}).json()
        midway = wait_until(
            lambda: client.get(f"/batches/{batch['id']}").json(),
            lambda b: b["done"] >= 2 or b["status"] not in ("queued", "running"),
            timeout_s=60, interval_s=0.02,
        )
        assert midway["status"] == "running" and midway["done"] < N_LAPS - 2, midway
        workers = _batch_workers(server)
        assert len(workers) == 2, workers  # BBW_WORKERS=2, more laps left than workers
        _kill(workers[0])  # it is replaying a lap: every worker has one while laps remain

        final = wait_batch(client, batch["id"], timeout_s=120)
        assert final["status"] == "done", final["error"]
        results = final["results"]
        assert len(results) == final["total"] == final["done"] == N_LAPS
        assert len({r["index"] for r in results}) == N_LAPS
        # done, or failed saying the worker died; but the laps were killed from outside,
        # not by their input, so each one rerun succeeds
        reasons = [(r["status"], r["error"]) for r in results if r["status"] != "done"]
        assert reasons == [], reasons
        for run in results[:2]:  # whole telemetry: ~100 s at 200 Hz, CRCs valid
            topics = mcap_topics(client.get(run["telemetry_mcap"]).content)
            assert len(topics["/bbw/telemetry"]) > 20_000
        # what the killed worker was writing, if anything, is not left on the disk
        assert partial_files(server.data_dir) == []

        still_serving(client)
        wait_until(lambda: _stats(client), lambda s: s["batch_running"] is None, timeout_s=30)
        assert _batch_workers(server) == []  # the batch's processes ended with it
        again = client.post("/batches", json={"lap_ids": lap_ids[:1]}).json()
        assert wait_batch(client, again["id"])["status"] == "done"
        session = client.post("/sessions", json={"scenario": "step"}).json()
        assert wait_session(client, session["id"])["status"] == "done"


# --------------------------------------------------------------------------- sessions


def _ended(client: httpx.Client, ids: list[str]) -> list[dict]:
    """The sessions once none is ``queued`` or ``running`` any more."""
    return [wait_session(client, sid, timeout_s=120) for sid in ids]


def test_killing_a_session_worker_loses_no_session(
    make_server: Callable[..., ServerProcess], many_laps: list[Path]
) -> None:
    server = make_server(workers=2)
    with server.client() as client:
        ids = [client.post("/sessions", json={"scenario": "lap"}).json()["id"] for _ in range(5)]
        wait_until(lambda: _stats(client), lambda s: s["sessions_running"] == 2,
                   timeout_s=60, interval_s=0.02)
        workers = _session_workers(server)
        assert len(workers) == 2, workers
        _kill(workers[0])  # both workers have a session: 2 slots for 2 workers

        sessions = _ended(client, ids)
        # done, or failed saying the worker died; but the session in the dead worker is
        # innocent: rerun alone, it completes
        failed = [(s["status"], s["error"]) for s in sessions if s["status"] != "done"]
        assert failed == [], failed
        assert all(s["duration_s"] > 100 for s in sessions)  # the whole ~103 s lap
        assert partial_files(server.data_dir) == []

        # the pool was replaced: new sessions and lap checks (both in the pool) work
        still_serving(client)
        lap = upload(client, many_laps[0])
        assert lap.status_code == 201, lap.text
        later = client.post("/sessions", json={"lap_id": lap.json()["id"]}).json()
        assert wait_session(client, later["id"])["status"] == "done"
        assert _stats(client)["sessions_running"] == 0


def test_a_pool_worker_killed_while_idle_breaks_nothing(
    make_server: Callable[..., ServerProcess], many_laps: list[Path]
) -> None:
    """A worker that dies between jobs breaks the pool; the next job must not pay for it."""
    server = make_server(workers=2)
    with server.client() as client:
        workers = _session_workers(server)
        assert len(workers) == 2, workers
        _kill(workers[0])
        lap = upload(client, many_laps[1])  # checked in the pool
        assert lap.status_code == 201, lap.text
        ids = [client.post("/sessions", json={"scenario": "step"}).json()["id"] for _ in range(3)]
        assert [s["status"] for s in _ended(client, ids)] == ["done"] * 3
        still_serving(client)


def test_killing_a_live_session_process_ends_it_with_the_reason(
    make_server: Callable[..., ServerProcess],
) -> None:
    """A live run cannot be rerun behind the user's back (it is paced by the wall clock
    and may have taken parameter changes): it ends ``failed``, saying how, and can be
    resubmitted; it no longer counts against ``max_live_sessions``."""
    server = make_server(workers=2)
    with server.client() as client:
        pool = {p.pid for p in _forkserver(server).children()}
        live = client.post("/sessions", json={"scenario": "lap", "live": True}).json()
        wait_until(lambda: client.get(f"/sessions/{live['id']}").json(),
                   lambda s: (s["progress_t_s"] or 0) > 0.3, timeout_s=30)
        (process,) = [p for p in _forkserver(server).children() if p.pid not in pool]
        _kill(process)
        ended = wait_session(client, live["id"], timeout_s=30)
        assert ended["status"] == "failed", ended
        assert "ended unexpectedly (killed by SIGKILL)" in ended["error"]
        wait_until(lambda: _stats(client), lambda s: s["live_sessions"] == 0, timeout_s=10)
        rerun = client.post(f"/sessions/{live['id']}/resubmit").json()
        assert rerun["status"] == "queued" and rerun["attempts"] == 2
        wait_until(lambda: client.get(f"/sessions/{live['id']}").json(),
                   lambda s: (s["progress_t_s"] or 0) > 0.1, timeout_s=30)
        assert client.post(f"/sessions/{live['id']}/stop").json()["status"] == "done"
        still_serving(client)
