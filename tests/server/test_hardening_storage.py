"""A data folder made read-only and a database held by another process answer 503 naming
the cause, while the service keeps answering reads (issue 14, finding 6).

Both against the real server process:

* read-only: the server runs as an unprivileged user (``unshare --user --map-user``: a user
  namespace in which it owns the data folder and has no capabilities, so the file modes
  bind it even when the tests run as root), and the test takes the write bits off every
  folder and file of the data folder while it runs (``chmod -R a-w``);
* busy: the test holds ``BEGIN EXCLUSIVE`` on ``bbw.sqlite3`` from a connection of its own
  for longer than the server's busy timeout (``BBW_DB_BUSY_TIMEOUT_S``).

Every write route answers 503 with ``Retry-After`` and one line, nothing of the refused
requests is stored (rows, lap files, uploads in ``tmp/``), the reads answer as before,
and once the folder is writable (the lock released) a new session runs to ``done`` and
``PRAGMA integrity_check`` is ok.
"""

from __future__ import annotations

import contextlib
import sqlite3
import stat
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from server_harness import (
    ServerProcess,
    partial_files,
    upload,
    user_namespaces,
    wait_session,
    wait_until,
)

from bbw.sessions.io.lever import write_lever_csv

pytestmark = pytest.mark.slow  # a server, a session before and after: ~30 s each

#: The server as an unprivileged owner of its files (no capability in its namespace).
UNPRIVILEGED = ("unshare", "--user", "--map-user=1000", "--map-group=1000")
#: The busy timeout of the server in the busy test [s]: short, so the test is.
BUSY_TIMEOUT_S = 2.0
#: What a refused write may take beyond the busy timeout [s]: one request's work and a
#: loaded machine (two cores shared by the whole test run).
BUSY_MARGIN_S = 3.0
READ_ONLY = "the data folder cannot be written (Permission denied)"
BUSY = "the database is busy (held by another process): try again"

#: Length of the lap replayed live while the folder turns read-only [s]: longer than the
#: test, so the stop ends it.
LIVE_LAP_S = 600.0

Write = tuple[str, str, dict[str, Any]]


def _writes(lap_id: str) -> list[Write]:
    """One request of each write route that stores something."""
    return [
        ("POST", "/sessions", {"json": {"scenario": "step"}}),
        ("PUT", "/parameters", {"json": {"set": {"plant.x_dz_mm": 2.2}}}),
        ("PATCH", "/parameters", {"json": {"set": {"plant.x_dz_mm": 2.3}}}),
        ("POST", "/batches", {"json": {"lap_ids": [lap_id]}}),
    ]


def _reads(session_id: str) -> list[str]:
    return ["/health", "/sessions?status=done", "/laps", "/batches", "/parameters",
            f"/sessions/{session_id}", f"/sessions/{session_id}/telemetry.csv", "/sessions"]


def _state(client: httpx.Client, session_id: str) -> dict[str, Any]:
    """What the reads answer (the health's counters and times left out)."""
    out: dict[str, Any] = {}
    for path in _reads(session_id)[1:-1]:
        answer = client.get(path)
        assert answer.status_code == 200, (path, answer.status_code, answer.text)
        out[path] = answer.text
    return out


def _files(data_dir: Path, *, but: str = "") -> list[str]:
    """Every file and folder of the data folder but the database's own (and ``but``'s)."""
    return sorted(str(p.relative_to(data_dir)) for p in data_dir.rglob("*")
                  if not p.name.startswith("bbw.sqlite3") and not (but and but in str(p)))


def _refused(client: httpx.Client, writes: list[Write], lap: Path, line: str) -> list[float]:
    """Each write (and a lap upload) answers 503 with ``line``; their durations [s]."""
    took_s = []
    for method, path, kwargs in writes:
        t0 = time.monotonic()
        answer = client.request(method, path, **kwargs)
        took_s.append(time.monotonic() - t0)
        assert answer.status_code == 503, (method, path, answer.status_code, answer.text)
        assert answer.json() == {"detail": line}, (method, path, answer.text)
        assert answer.headers["retry-after"] == "5"
    t0 = time.monotonic()
    answer = upload(client, lap)
    took_s.append(time.monotonic() - t0)
    assert answer.status_code == 503, answer.text
    assert answer.json() == {"detail": line}
    return took_s


def _works_again(client: httpx.Client, data_dir: Path) -> None:
    again = client.post("/sessions", json={"scenario": "step"})
    assert again.status_code == 202, again.text
    assert wait_session(client, again.json()["id"])["status"] == "done"
    with contextlib.closing(sqlite3.connect(data_dir / "bbw.sqlite3")) as db:
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


@contextlib.contextmanager
def _read_only(folder: Path) -> Iterator[None]:
    """``chmod -R a-w folder`` for the block; the modes restored after."""
    paths = [folder, *folder.rglob("*")]
    modes = {path: stat.S_IMODE(path.stat().st_mode) for path in paths}
    for path in sorted(paths, reverse=True):  # children first: the folders stay open
        path.chmod(modes[path] & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    try:
        yield
    finally:
        for path in paths:
            path.chmod(modes[path])


def _finished_session(client: httpx.Client, lap: Path) -> tuple[str, str]:
    """A lap uploaded and a session run to ``done``: their ids."""
    lap_id = upload(client, lap).raise_for_status().json()["id"]
    session = client.post("/sessions", json={"scenario": "step"}).raise_for_status().json()
    assert wait_session(client, session["id"])["status"] == "done"
    return lap_id, session["id"]


@pytest.mark.skipif(not user_namespaces(), reason="no user namespaces here")
def test_a_read_only_data_folder_is_503_in_one_line_and_reads_go_on(
    make_server: Callable[..., ServerProcess], lap_files: list[Path], tmp_path: Path
) -> None:
    server = make_server(wrap=UNPRIVILEGED, workers=1)
    data_dir = server.data_dir
    t_s = np.arange(0.0, LIVE_LAP_S, 0.01)
    long_lap = tmp_path / "long.csv"  # live, it lasts until it is stopped
    write_lever_csv(long_lap, t_s, np.where(t_s % 10.0 < 2.0, 15.0, 0.0))
    with server.client() as client:
        lap_id, session_id = _finished_session(client, lap_files[0])
        long_id = upload(client, long_lap).raise_for_status().json()["id"]
        live = client.post("/sessions", json={"lap_id": long_id, "live": True}).json()["id"]
        wait_until(lambda: client.get(f"/sessions/{live}").json(),
                   lambda s: (s["progress_t_s"] or 0) > 0.2 or s["status"] != "running"
                   and s["status"] != "queued", timeout_s=60)
        before, files = _state(client, session_id), _files(data_dir, but=live)
        with _read_only(data_dir):
            _refused(client, _writes(lap_id), lap_files[1], READ_ONLY)
            for path in _reads(session_id):
                assert client.get(path).status_code == 200, path
            assert _state(client, session_id) == before
            # a run under way when the folder became read-only cannot write its files:
            # it ends failed, saying why (not left running)
            stopped = client.post(f"/sessions/{live}/stop", timeout=90)
            assert stopped.status_code == 200, stopped.text
            ended = stopped.json()
            assert ended["status"] == "failed", ended
            assert "Permission denied" in ended["error"] and "\n" not in ended["error"]
        assert _files(data_dir, but=live) == files  # nothing of the refused requests stored
        assert partial_files(data_dir) == []
        assert _state(client, session_id) == before
        _works_again(client, data_dir)


def test_a_database_held_by_another_process_is_503_and_reads_go_on(
    make_server: Callable[..., ServerProcess], lap_files: list[Path]
) -> None:
    server = make_server(workers=1, db_busy_timeout_s=BUSY_TIMEOUT_S)
    data_dir = server.data_dir
    with server.client() as client:
        lap_id, session_id = _finished_session(client, lap_files[0])
        before, files = _state(client, session_id), _files(data_dir)
        holder = sqlite3.connect(data_dir / "bbw.sqlite3", isolation_level=None)
        try:
            holder.execute("BEGIN EXCLUSIVE")
            with server.client() as writer, ThreadPoolExecutor(1) as pool:
                writes = pool.submit(_refused, writer, _writes(lap_id), lap_files[1], BUSY)
                read_s = []
                while not writes.done():  # WAL: the readers do not wait for the writer
                    for path in _reads(session_id):
                        t0 = time.monotonic()
                        assert client.get(path).status_code == 200, path
                        read_s.append(time.monotonic() - t0)
                took_s = writes.result()
            assert all(BUSY_TIMEOUT_S <= t <= BUSY_TIMEOUT_S + BUSY_MARGIN_S
                       for t in took_s), took_s
            # a read queued behind a waiting write would take up to the busy timeout, and
            # only a few could be made while the writes wait
            assert max(read_s) < BUSY_TIMEOUT_S / 2 and len(read_s) >= 4 * len(took_s), read_s
            assert _state(client, session_id) == before
        finally:
            holder.execute("ROLLBACK")
            holder.close()
        assert _files(data_dir) == files
        assert _state(client, session_id) == before
        _works_again(client, data_dir)
