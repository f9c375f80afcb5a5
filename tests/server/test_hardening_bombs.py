"""Decompression bombs uploaded to the real server (issue 14, finding 1): each is answered
422 within 2 s, the lap-check worker stays under 300 MB above its idle level, and a
session submitted meanwhile is not delayed by them.

The family is the one of ``tests/sessions/test_lap_bombs.py`` (which measures the reader
alone in a child process), built by its builder: 8 zstd chunks of 64 MiB each of a
repeated ``{"t_s":0,"p_ref_bar":0}``, of ``[{},{},...]``, of nested arrays, and of a
repeated message on a topic the reader does not decode. The worker's memory is its
resident set: the peak (``VmHWM``, reset through ``/proc/<pid>/clear_refs`` before each
upload) against its resident set once warm (after a real lap was checked).
"""

from __future__ import annotations

import importlib.util
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import psutil
import pytest
from server_harness import ROOT, ServerProcess, upload, wait_session

from bbw.server.worker import LAP_WORKER_NAME

pytestmark = pytest.mark.slow  # ~15 s: a server, five bombs of 512 MiB built and sent


def _bomb_module() -> ModuleType:
    """``tests/sessions/test_lap_bombs.py``: its bomb builder and bounds (one copy)."""
    path = ROOT / "tests" / "sessions" / "test_lap_bombs.py"
    spec = importlib.util.spec_from_file_location("lap_bombs", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


BOMBS = _bomb_module()
#: name, message payload, topic of each bomb of the family
FAMILY = [
    ("repeated", b'{"t_s":0,"p_ref_bar":0}', "/bbw/lever"),
    ("empty-objects", b"[" + b"{}," * 200_000 + b"{}]", "/bbw/lever"),
    ("nested-arrays", b"[" * 100_000 + b"]" * 100_000, "/bbw/lever"),
    ("nested-in-object", b'{"t_s":' + b"[" * 100_000 + b"]" * 100_000 + b"}", "/bbw/lever"),
    ("other-topic", b'{"t_s":0,"p_ref_bar":0}', "/camera"),
]


def _lap_worker(server: ServerProcess) -> psutil.Process:
    assert server.proc is not None
    kids = psutil.Process(server.proc.pid).children(recursive=True)
    found = [p for p in kids if p.name() == LAP_WORKER_NAME]
    assert len(found) == 1, [(p.pid, p.name()) for p in kids]
    return found[0]


def _status_kb(pid: int, field: str) -> int:
    with open(f"/proc/{pid}/status") as status:
        return next(int(line.split()[1]) for line in status if line.startswith(f"{field}:"))


def test_uploaded_bombs_are_422_fast_in_bounded_worker_memory(
    make_server: Callable[..., ServerProcess], lap_files: list[Path], tmp_path: Path
) -> None:
    server = make_server(workers=1)
    with server.client() as client:
        assert upload(client, lap_files[0]).status_code == 201  # the worker warm
        worker = _lap_worker(server)
        idle_mb = _status_kb(worker.pid, "VmRSS") / 1024
        figures = []
        for name, payload, topic in FAMILY:
            path = tmp_path / f"{name}.mcap"
            assert BOMBS._bomb(path, payload, topic=topic) > 500 * 2**20
            Path(f"/proc/{worker.pid}/clear_refs").write_text("5")  # VmHWM := VmRSS
            t0 = time.monotonic()
            answer = upload(client, path)
            took_s = time.monotonic() - t0
            peak_mb = _status_kb(worker.pid, "VmHWM") / 1024
            figures.append((name, path.stat().st_size, round(took_s, 3),
                            round(peak_mb - idle_mb, 1)))
            assert answer.status_code == 422, (name, answer.text)
            assert "\n" not in answer.json()["message"]
            assert took_s < BOMBS.DEADLINE_S, figures
            assert peak_mb - idle_mb < BOMBS.MEMORY_MB, figures
        assert _lap_worker(server).pid == worker.pid  # the same worker: none was lost
        assert client.get("/laps").json()[0]["filename"] == lap_files[0].name
        session = client.post("/sessions", json={"scenario": "step"}).json()
        assert wait_session(client, session["id"])["status"] == "done"
    print("bombs (name, bytes, s to the 422, worker MB above idle):", figures)
