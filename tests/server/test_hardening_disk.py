"""A full disk under the data folder answers 507 naming it, and breaks nothing (issue 14,
finding 6).

The server runs with its data folder on a small tmpfs of its own (``unshare -rm``: a user
and mount namespace, no privileges needed); the test fills that tmpfs through
``/proc/<pid>/root`` until ``ENOSPC``, a real full file system, not an injected error.
Then every write route answers 507 with one line, the keep-alive connection carries the
next request, reads keep answering, nothing half-written is left, and once space is freed
the service writes again. (Before: 500 "internal error" and a dropped connection.)
"""

from __future__ import annotations

import contextlib
import errno
import http.client
import json
import shutil
import sqlite3
from pathlib import Path
from typing import Any

import pytest
from server_harness import (
    PYTHON,
    ServerProcess,
    free_port,
    server_env,
    upload,
    user_namespaces,
    wait_session,
)

TMPFS_SIZE = "48m"


pytestmark = pytest.mark.skipif(not user_namespaces(), reason="no user namespaces here")


@pytest.fixture()
def on_tmpfs(tmp_path: Path) -> Any:
    mount = tmp_path / "mnt"
    mount.mkdir()
    data_dir = mount / "data"
    port = free_port()
    script = f'mount -t tmpfs -o size={TMPFS_SIZE} bbw-test "{mount}" && exec "$@"'
    argv = ["unshare", "-rm", "sh", "-c", script, "sh", PYTHON, "-m", "uvicorn",
            "bbw.server.app:create_app", "--factory", "--host", "127.0.0.1", "--port",
            str(port), "--log-level", "warning"]
    server = ServerProcess(data_dir=data_dir, port=port, env=server_env(data_dir, workers=1),
                           argv=argv, log_path=tmp_path / "server.log")
    try:
        yield server.start()
    finally:
        server.stop(timeout_s=30)


def _fill(folder: Path) -> Path:
    """Write zeros into ``folder`` until its file system is full; the filler file."""
    filler = folder / "filler"
    block = bytes(1 << 20)
    with open(filler, "wb") as file:
        try:
            while True:
                file.write(block)
                file.flush()
        except OSError as exc:
            assert exc.errno == errno.ENOSPC, exc
    return filler


def _request(conn: http.client.HTTPConnection, method: str, path: str,
             body: Any = None) -> tuple[int, dict[str, Any]]:
    headers = {"Content-Type": "application/json"} if body is not None else {}
    conn.request(method, path, body=None if body is None else json.dumps(body),
                 headers=headers)
    response = conn.getresponse()
    return response.status, json.loads(response.read())


def test_a_full_disk_is_507_in_one_line_and_nothing_is_half_written(
    on_tmpfs: ServerProcess, lap_files: list[Path], tmp_path: Path
) -> None:
    server = on_tmpfs
    assert server.proc is not None
    inside = Path(f"/proc/{server.proc.pid}/root{server.data_dir}")  # the server's tmpfs
    with server.client() as client:
        lap = upload(client, lap_files[0]).json()
        first = client.post("/sessions", json={"scenario": "step"}).json()
        assert wait_session(client, first["id"])["status"] == "done"
        sessions_before = client.get("/sessions").json()
        laps_before = sorted(p.name for p in (inside / "laps").iterdir())
        parameters_before = client.get("/parameters").json()
    filler = _fill(inside)
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
    try:
        writes = [
            ("POST", "/sessions", {"scenario": "step"}),
            ("PATCH", "/parameters", {"set": {"plant.x_dz_mm": 2.2}}),
            ("POST", "/batches", {"lap_ids": [lap["id"]]}),
        ]
        status, answer = _request(conn, "GET", "/health")
        assert status == 200
        assert conn.sock is not None
        local = conn.sock.getsockname()
        for method, path, body in writes:
            status, answer = _request(conn, method, path, body)
            assert status == 507, (method, path, status, answer)
            assert answer == {"detail": "the disk of the data folder is full (the database "
                                        "cannot grow)"}, answer
            status, _ = _request(conn, "GET", "/sessions")  # reads keep answering
            assert status == 200
        assert conn.sock is not None and conn.sock.getsockname() == local  # never dropped
    finally:
        conn.close()
    with server.client() as client:
        lap_upload = upload(client, lap_files[1])
        assert lap_upload.status_code == 507, lap_upload.text
        assert "the disk of the data folder is full" in lap_upload.json()["detail"]
        assert client.get("/sessions").json() == sessions_before
        assert client.get("/parameters").json() == parameters_before
        assert sorted(p.name for p in (inside / "laps").iterdir()) == laps_before
        assert list((inside / "tmp").iterdir()) == []
        filler.unlink()  # space again: the service writes again
        again = client.post("/sessions", json={"scenario": "step"})
        assert again.status_code == 202, again.text
        assert wait_session(client, again.json()["id"])["status"] == "done"
    # SQLite follows the /proc/<pid>/root link out of the namespace: check a copy (idle)
    copy = tmp_path / "copy"
    copy.mkdir()
    for name in ("bbw.sqlite3", "bbw.sqlite3-wal"):
        shutil.copyfile(inside / name, copy / name)
    with contextlib.closing(sqlite3.connect(copy / "bbw.sqlite3")) as db:
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
