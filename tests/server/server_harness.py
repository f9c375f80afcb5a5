"""Harness of the service tests: a real uvicorn server in a subprocess, polling helpers.

Every server runs as ``python -m uvicorn --factory bbw.server.app:create_app`` (or
``python -m bbw.server.serve_cli``) on a free port with its own temporary data directory and
is reached over HTTP with httpx. The viewer is off unless a test turns it on. Every wait
is bounded in time.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psutil
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from rerun.chunk import RrdReader

from bbw.sessions.io.message_schemas import TELEMETRY_FIELDS
from bbw.sessions.io.rerun_viewer import rerun_executable

ROOT = Path(__file__).resolve().parents[2]
PYTHON = sys.executable
WINDOW_S = 10.0
ACTIVE = ("queued", "running")
TICK_S = 0.005  # the pressure loop runs at 200 Hz: one telemetry row per tick


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@dataclass
class ServerProcess:
    """A server started by a test; stopped (and its process tree reaped) at the end."""

    data_dir: Path
    port: int
    env: dict[str, str]
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None
    token: str | None = None
    seen_pids: set[int] = field(default_factory=set)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def client(self, **kwargs: Any) -> httpx.Client:
        headers = kwargs.pop("headers", {})
        if self.token and "authorization" not in {k.lower() for k in headers}:
            headers["Authorization"] = f"Bearer {self.token}"
        return httpx.Client(base_url=self.base_url, timeout=30.0, headers=headers, **kwargs)

    def start(self, *, timeout_s: float = 90.0) -> ServerProcess:
        log = open(self.log_path, "ab")  # noqa: SIM115 - closed with the process
        self.proc = subprocess.Popen(self.argv, cwd=ROOT, env=self.env, stdout=log, stderr=log)
        log.close()
        deadline = time.monotonic() + timeout_s
        with httpx.Client(base_url=self.base_url, timeout=2.0) as client:
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
                with contextlib.suppress(httpx.TransportError):
                    if client.get("/health").status_code == 200:
                        self.remember_children()
                        return self
                time.sleep(0.1)
        raise TimeoutError(f"server did not answer within {timeout_s} s:\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:]

    def remember_children(self) -> set[int]:
        """Pids of the server's process tree now (kept for the cleanup)."""
        assert self.proc is not None
        with contextlib.suppress(psutil.NoSuchProcess):
            kids = psutil.Process(self.proc.pid).children(recursive=True)
            self.seen_pids |= {p.pid for p in kids}
        return set(self.seen_pids)

    def stop(self, *, timeout_s: float = 60.0) -> int:
        """SIGTERM (a clean shutdown); returns the exit status.

        uvicorn shuts down cleanly on SIGTERM and then re-raises the signal, so a clean
        stop exits with -SIGTERM (see :func:`stopped_cleanly`).
        """
        assert self.proc is not None
        if self.proc.poll() is None:
            self.remember_children()
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self.reap()
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL the server process alone (its children are left to notice)."""
        assert self.proc is not None
        self.remember_children()
        self.proc.kill()
        self.proc.wait(timeout=10)

    def leftovers(self, *, wait_s: float = 10.0) -> list[int]:
        """Processes of the old tree still alive after ``wait_s``."""
        deadline = time.monotonic() + wait_s
        alive = list(self.seen_pids)
        while time.monotonic() < deadline:
            alive = [pid for pid in self.seen_pids if _alive(pid)]
            if not alive:
                break
            time.sleep(0.1)
        return alive

    def reap(self) -> None:
        """Kill (by pid) whatever of this server's tree is still running."""
        for pid in self.seen_pids:
            if _alive(pid):
                with contextlib.suppress(psutil.NoSuchProcess, ProcessLookupError):
                    psutil.Process(pid).kill()


def stopped_cleanly(returncode: int) -> bool:
    """Exit status of a server that shut down on SIGTERM (0, or -15 from uvicorn)."""
    return returncode in (0, -signal.SIGTERM)


def _alive(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def user_namespaces() -> bool:
    """``unshare`` can make a user and mount namespace here (no privileges needed)."""
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-rm", "true"], capture_output=True, timeout=10)
    return probe.returncode == 0


def server_env(data_dir: Path, **settings: Any) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("BBW_")}
    env.update(
        BBW_DATA_DIR=str(data_dir), BBW_VIEWER="false", BBW_WORKERS="2",
        BBW_DASHBOARD="true", PYTHONUNBUFFERED="1",
    )
    env.update({f"BBW_{k.upper()}": str(v) for k, v in settings.items()})
    return env


# --------------------------------------------------------------------------- helpers


def upload(client: httpx.Client, path: Path, name: str | None = None) -> httpx.Response:
    with open(path, "rb") as file:
        return client.post("/laps", files={"file": (name or path.name, file)})


def wait_until(
    get: Callable[[], dict[str, Any]], done: Callable[[dict[str, Any]], bool], *,
    timeout_s: float = 60.0, interval_s: float = 0.05,
) -> dict[str, Any]:
    """Poll ``get()`` until ``done(value)``; bounded by ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    value = get()
    while not done(value):
        if time.monotonic() > deadline:
            raise TimeoutError(f"condition not met within {timeout_s} s; last value: {value}")
        time.sleep(interval_s)
        value = get()
    return value


def wait_session(client: httpx.Client, session_id: str, *, timeout_s: float = 60.0,
                 statuses: list[str] | None = None) -> dict[str, Any]:
    """Poll a session until it leaves queued/running; records the statuses seen."""

    def get() -> dict[str, Any]:
        body = client.get(f"/sessions/{session_id}").raise_for_status().json()
        if statuses is not None and (not statuses or statuses[-1] != body["status"]):
            statuses.append(body["status"])
        return body

    return wait_until(get, lambda s: s["status"] not in ACTIVE, timeout_s=timeout_s,
                      interval_s=0.02)


def wait_batch(client: httpx.Client, batch_id: str, *, timeout_s: float = 120.0,
               progress: list[int] | None = None) -> dict[str, Any]:
    def get() -> dict[str, Any]:
        body = client.get(f"/batches/{batch_id}").raise_for_status().json()
        if progress is not None:
            progress.append(body["done"])
        return body

    return wait_until(get, lambda b: b["status"] not in ACTIVE, timeout_s=timeout_s,
                      interval_s=0.05)


def still_serving(client: httpx.Client) -> None:
    """The server answers after whatever the test did to it."""
    assert client.get("/health").status_code == 200


def mcap_topics(raw: bytes) -> dict[str, list[dict[str, Any]]]:
    """Topic -> decoded JSON messages of an MCAP file, every CRC validated.

    The stream reader checks each chunk's CRC and the data-section CRC; the seeking
    reader (``make_reader``) reads the summary and the messages through the index.
    """
    for _ in StreamReader(io.BytesIO(raw), validate_crcs=True).records:
        pass
    out: dict[str, list[dict[str, Any]]] = {}
    reader = make_reader(io.BytesIO(raw), validate_crcs=True)
    for _, channel, message in reader.iter_messages(log_time_order=True):
        out.setdefault(channel.topic, []).append(json.loads(message.data))
    return out


def check_session_files(folder: Path, session_id: str, duration_s: float) -> None:
    """The three files of a ``done`` session read back whole from ``folder``.

    ``telemetry.mcap``: every CRC valid, one ``/bbw/telemetry`` message per pressure-loop
    tick of ``duration_s``; ``telemetry.csv``: the telemetry header and one row per tick,
    its ``t_s`` column the tick times (none missing, none repeated); ``recording.rrd``:
    ``rerun rrd verify`` passes and it holds the session's recording alone.
    """
    ticks = round(duration_s / TICK_S)
    topics = mcap_topics((folder / "telemetry.mcap").read_bytes())
    assert len(topics["/bbw/telemetry"]) == ticks, (session_id, len(topics["/bbw/telemetry"]))
    with open(folder / "telemetry.csv", newline="") as file:
        header, *rows = list(csv.reader(file))
    assert tuple(header) == TELEMETRY_FIELDS
    assert len(rows) == ticks and all(len(row) == len(header) for row in rows)
    t_s = np.array([float(row[0]) for row in rows])
    np.testing.assert_allclose(t_s, np.arange(ticks) * TICK_S, atol=1e-9)
    rrd = folder / "recording.rrd"
    verify = subprocess.run([rerun_executable(), "rrd", "verify", str(rrd)],
                            capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    assert [r.recording_id for r in RrdReader(rrd).recordings()] == [session_id]


def partial_files(data_dir: Path) -> list[Path]:
    """Files being written (``.<name>.<pid>.<hex>.tmp``) under sessions/ and batches/."""
    return [p for sub in ("sessions", "batches") for p in (data_dir / sub).glob("*/.*.tmp")]


#: Debian's chromium, which the browser tests drive headless (``.ci/install-browser.sh``).
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
