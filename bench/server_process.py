"""A real ``bbw`` server in a subprocess for the benchmarks (uvicorn on 127.0.0.1)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
#: How long the server may take to answer ``/health`` after its start, s.
START_TIMEOUT_S = 120.0


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def start_server(
    data_dir: Path, env_extra: dict[str, str], *, python: str = sys.executable
) -> tuple[subprocess.Popen[bytes], str]:
    """Start the server on ``data_dir`` with the ``BBW_*`` settings of ``env_extra`` (the
    caller's own ``BBW_*`` variables are dropped); its process and base URL once healthy.
    ``python`` runs it (another virtualenv's interpreter runs that checkout's bbw).

    Its log goes to ``data_dir.parent / "server.log"``.
    """
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("BBW_")}
    env.update(BBW_DATA_DIR=str(data_dir), **env_extra)
    log = open(data_dir.parent / "server.log", "ab")  # noqa: SIM115 - the server keeps it
    proc = subprocess.Popen(
        [python, "-m", "uvicorn", "bbw.server.app:create_app", "--factory", "--host",
         "127.0.0.1", "--port", str(port), "--log-level", "warning"],
        cwd=ROOT, env=env, stdout=log, stderr=log,
    )
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}")
        try:
            if httpx.get(f"{base}/health", timeout=2).status_code == 200:
                return proc, base
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise TimeoutError("server did not start")


def stop_server(proc: subprocess.Popen[bytes], timeout_s: float = 60.0) -> None:
    """SIGTERM (the server's clean shutdown), then SIGKILL after ``timeout_s``."""
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
