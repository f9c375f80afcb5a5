"""Ten SIGKILLs of the server at random moments leave no process and lose nothing (issue 14,
finding 5).

Before, pool workers that had never run a job had no parent watchdog, and in 2 of 4
kills they stayed alive, with the forkserver and the resource tracker, for 10-15
minutes. Now every pool worker starts its watchdog in the pool's initializer.

The server runs in a process group of its own (``setsid``), so that every process it
leaves, however it was started and whoever adopted it, is found by its group. Each cycle
starts the server on the same data folder, runs a session to the end, puts a batch, a
live session and whole sessions in flight, kills it with SIGKILL after a random delay,
and checks: no process of the group alive 10 s later, ``PRAGMA integrity_check`` ok,
and the files of every session that was ``done`` before any kill byte for byte as they
were, after the kill and after the next start.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import random
import sqlite3
import time
from pathlib import Path

import psutil
import pytest
from server_harness import PYTHON, ServerProcess, free_port, server_env, upload, wait_session

pytestmark = pytest.mark.slow

N_KILLS = 10
GONE_WITHIN_S = 10.0


def _group(pgid: int) -> list[psutil.Process]:
    """Live (not zombie) processes of process group ``pgid``."""
    found = []
    for proc in psutil.process_iter():
        with contextlib.suppress(psutil.Error, ProcessLookupError):
            if os.getpgid(proc.pid) == pgid and proc.status() != psutil.STATUS_ZOMBIE:
                found.append(proc)
    return found


def _integrity(data_dir: Path) -> str:
    with contextlib.closing(sqlite3.connect(data_dir / "bbw.sqlite3")) as db:
        return str(db.execute("PRAGMA integrity_check").fetchone()[0])


def _digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def test_ten_sigkills_leave_no_process_and_lose_nothing(
    tmp_path: Path, lap_files: list[Path]
) -> None:
    rng = random.Random(14)
    data_dir = tmp_path / "data"
    finished: dict[str, dict[str, str]] = {}  # session id -> file name -> sha256
    cleared_s: list[float] = []
    lap_ids: list[str] = []
    for kill in range(N_KILLS):
        port = free_port()
        argv = ["setsid", PYTHON, "-m", "uvicorn", "bbw.server.app:create_app", "--factory",
                "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"]
        server = ServerProcess(data_dir=data_dir, port=port,
                               env=server_env(data_dir, workers=2), argv=argv,
                               log_path=tmp_path / f"server-{kill}.log")
        try:
            server.start()
            assert server.proc is not None
            assert os.getpgid(server.proc.pid) == server.proc.pid  # a group of its own
            for session_id, digests in finished.items():  # untouched by the kills
                assert _digests(data_dir / "sessions" / session_id) == digests, session_id
            with server.client() as client:
                if not lap_ids:
                    lap_ids = [upload(client, path).json()["id"] for path in lap_files[:4]]
                first = client.post("/sessions", json={"scenario": "step"}).json()
                assert wait_session(client, first["id"], timeout_s=120)["status"] == "done"
                assert client.post("/batches", json={
                    "lap_ids": lap_ids, "grid": {"plant.x_dz_mm": [2.0, 2.4]}
                }).status_code == 202
                assert client.post("/sessions", json={"scenario": "lap", "live": True}
                                   ).status_code == 202
                for _ in range(3):
                    assert client.post("/sessions", json={"scenario": "step"}
                                       ).status_code == 202
                time.sleep(rng.uniform(0.2, 3.0))
                for session in client.get("/sessions", params={"status": "done"}).json():
                    if session["id"] not in finished:
                        finished[session["id"]] = _digests(data_dir / "sessions" / session["id"])
            pgid = server.proc.pid
            assert len(_group(pgid)) >= 4  # server, forkserver, workers, tracker...
            server.kill()
            killed = time.monotonic()
            left = _group(pgid)
            while left and time.monotonic() - killed < GONE_WITHIN_S:
                time.sleep(0.1)
                left = _group(pgid)
            assert left == [], [(p.pid, p.cmdline()) for p in left]
            cleared_s.append(time.monotonic() - killed)
            assert _integrity(data_dir) == "ok"
            for session_id, digests in finished.items():  # as the kill left them
                assert _digests(data_dir / "sessions" / session_id) == digests, session_id
        finally:
            server.reap()
    assert len(finished) >= N_KILLS  # each cycle finished one session at least
    print(f"{N_KILLS} kills: every process gone after {min(cleared_s):.1f}-"
          f"{max(cleared_s):.1f} s; {len(finished)} finished sessions byte-identical")
