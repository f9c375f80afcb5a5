"""A thread whose SQLite connection was opened while the data folder was read-only writes
again once the folder is writable (issue 14, finding 6; seen on CI).

SQLite opens a database file it cannot write read-only, silently, and that connection
stays read-only. The store keeps one connection per thread, so a worker thread that
served a read during the read-only spell answered every later write with 503 "the
database cannot be written" although the folder was writable again.

The check runs as an unprivileged user in a user namespace (``unshare --user``), because
the file modes do not bind root.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from server_harness import user_namespaces

#: Runs in the namespace: a read on a fresh thread while read-only, then a write on it.
_SCRIPT = """
import os, stat, sys, threading
from pathlib import Path
from bbw.server.store import Store

store = Store(Path(sys.argv[1]))
paths = [store.data_dir, *store.data_dir.rglob("*")]
modes = {p: stat.S_IMODE(p.stat().st_mode) for p in paths}
out = {}

def on_one_thread(step):
    def run():
        try:
            step()
        except Exception as error:  # shown in the comparison below
            out["error"] = str(error)
    worker = threading.Thread(target=run)
    worker.start()
    worker.join()

def read_while_read_only():
    for p in sorted(paths, reverse=True):
        p.chmod(modes[p] & ~0o222)
    out["listed"] = len(store.list_sessions())
    try:
        store.set_parameter_defaults({"plant.x_dz_mm": 2.2})
    except OSError as error:
        out["refused"] = error.errno
    for p in paths:
        p.chmod(modes[p])
    store.set_parameter_defaults({"plant.x_dz_mm": 2.3})  # the same thread, writable again
    out["stored"] = store.parameter_defaults()

on_one_thread(read_while_read_only)
print(out)
"""


@pytest.mark.skipif(not user_namespaces(), reason="no user namespaces here")
def test_a_connection_opened_while_read_only_writes_once_the_folder_is_writable(
    tmp_path: Path,
) -> None:
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    ran = subprocess.run(
        ["unshare", "--user", "--map-user=1000", "--map-group=1000",
         sys.executable, "-c", _SCRIPT, str(data_dir)],
        capture_output=True, text=True, timeout=60,
    )
    assert ran.returncode == 0, ran.stderr[-2000:]
    assert ran.stdout.strip() == str(
        {"listed": 0, "refused": 13, "stored": {"plant.x_dz_mm": 2.3}}
    ), ran.stdout
