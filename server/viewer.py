"""The supervised Rerun viewer: ``rerun --serve-web --bind 127.0.0.1`` as a child process.

:class:`ViewerSupervisor` starts the binary that
:func:`bbw.sessions.io.rerun_viewer.spawn_viewer_command` names (the real ``rerun`` binary, not
the venv's Python wrapper, which would not pass signals on) on free ports, with a memory
limit, waits until both its ports answer, restarts it when it dies, and stops it at
shutdown. Its pid is kept in ``<data_dir>/viewer.pid`` so that a viewer left behind by a
server that was killed is stopped by the next one.

Sessions reach it in two ways: live and whole runs stream to its gRPC proxy
(:meth:`ViewerSupervisor.grpc_url`), and :meth:`ViewerSupervisor.recording_url` opens the
web viewer on a session's ``recording.rrd`` fetched from the API (the API lets the
viewer's origin, and only it, read those files cross-origin).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import time
from pathlib import Path
from typing import Any
from urllib.parse import quote

from bbw.server.monitor import cancel_and_wait
from bbw.sessions.io.rerun_viewer import grpc_url, spawn_viewer_command, web_viewer_url

__all__ = ["ViewerSupervisor", "free_port"]

_log = logging.getLogger("bbw.viewer")
_READY_TIMEOUT_S = 20.0
_POLL_S = 0.5
_MAX_BACKOFF_S = 10.0


def free_port(exclude: set[int] | None = None) -> int:
    """A TCP port that nothing listens on at 127.0.0.1 right now."""
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            sock.bind(("127.0.0.1", 0))
            port = int(sock.getsockname()[1])
        if not exclude or port not in exclude:
            return port
    raise OSError("no free TCP port found")


async def _answers(port: int) -> bool:
    try:
        _, writer = await asyncio.wait_for(asyncio.open_connection("127.0.0.1", port), 0.5)
    except (OSError, TimeoutError):
        return False
    writer.close()
    with contextlib.suppress(OSError):
        await writer.wait_closed()
    return True


def _cmdline(pid: int) -> list[str]:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return []
    return [part.decode(errors="replace") for part in raw.split(b"\0") if part]


class ViewerSupervisor:
    """Start, watch and stop the viewer process.

    Parameters
    ----------
    data_dir : Path
        Where ``viewer.pid`` and ``viewer.log`` go.
    grpc_port, web_port : int
        Ports to use; 0 picks free ones.
    memory_limit : str
        ``--server-memory-limit`` of the viewer, e.g. ``"500MiB"``.
    """

    def __init__(
        self, data_dir: Path, *, grpc_port: int = 0, web_port: int = 0,
        memory_limit: str = "500MiB",
    ) -> None:
        self.data_dir = Path(data_dir)
        self._want = (grpc_port, web_port)
        self.memory_limit = memory_limit
        self.grpc_port = 0
        self.web_port = 0
        self.restarts = 0
        self.last_error: str | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._ready = False
        self._monitor: asyncio.Task[None] | None = None
        self._pidfile = self.data_dir / "viewer.pid"

    # --- state ------------------------------------------------------------------------

    @property
    def running(self) -> bool:
        """True while the viewer process is up and answered on its ports."""
        return self._ready and self._proc is not None and self._proc.poll() is None

    @property
    def pid(self) -> int | None:
        """Pid of the viewer process, or None."""
        return self._proc.pid if self._proc is not None and self._proc.poll() is None else None

    def grpc_url(self) -> str | None:
        """``rerun+http://127.0.0.1:G/proxy`` while running, else None."""
        return grpc_url(self.grpc_port) if self.running else None

    def web_url(self) -> str | None:
        """The web viewer connected to the gRPC proxy (live and recent sessions)."""
        return web_viewer_url(self.web_port, self.grpc_port) if self.running else None

    def recording_url(self, rrd_url: str) -> str | None:
        """The web viewer opened on the recording at ``rrd_url`` (an http URL)."""
        if not self.running:
            return None
        return f"http://127.0.0.1:{self.web_port}/?url={quote(rrd_url, safe='')}"

    def origins(self) -> set[str]:
        """Browser origins of the web viewer (allowed to fetch recordings)."""
        if not self.web_port:
            return set()
        return {f"http://127.0.0.1:{self.web_port}", f"http://localhost:{self.web_port}"}

    def status(self) -> dict[str, Any]:
        """What ``GET /health`` shows."""
        return {
            "enabled": True, "running": self.running, "pid": self.pid,
            "grpc_port": self.grpc_port or None, "web_port": self.web_port or None,
            "url": self.web_url(), "restarts": self.restarts, "last_error": self.last_error,
        }

    # --- lifecycle --------------------------------------------------------------------

    async def start(self) -> None:
        """Start the viewer and its supervision (errors are logged, not raised)."""
        self._stop_stale()
        await self._disable_analytics()
        self.grpc_port = self._want[0] or free_port()
        self.web_port = self._want[1] or free_port({self.grpc_port})
        await self._spawn()
        self._monitor = asyncio.create_task(self._watch(), name="bbw-viewer-monitor")

    async def stop(self) -> None:
        """Stop supervising and stop the viewer (SIGTERM, then SIGKILL after 5 s)."""
        await cancel_and_wait(self._monitor)
        self._monitor = None
        await asyncio.to_thread(self._terminate)
        self._pidfile.unlink(missing_ok=True)

    def _terminate(self) -> None:
        proc, self._proc, self._ready = self._proc, None, False
        if proc is None or proc.poll() is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5.0)

    async def _disable_analytics(self) -> None:
        argv = [spawn_viewer_command(grpc_port=1, web_port=2)[0], "analytics", "disable"]
        try:
            proc = await asyncio.create_subprocess_exec(
                *argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
            )
            await asyncio.wait_for(proc.wait(), 10.0)
        except (OSError, TimeoutError) as exc:
            _log.warning("rerun analytics disable failed: %s", exc)

    def _stop_stale(self) -> None:
        """Stop a viewer that a killed server left running (recorded in viewer.pid)."""
        try:
            record = json.loads(self._pidfile.read_text())
            pid, exe = int(record["pid"]), str(record["exe"])
        except (OSError, ValueError, KeyError, TypeError):
            return
        argv = _cmdline(pid)
        if argv and argv[0] == exe and "--serve-web" in argv:
            _log.warning("stopping the viewer left by a previous server (pid %d)", pid)
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGKILL)
        self._pidfile.unlink(missing_ok=True)

    async def _spawn(self) -> bool:
        argv = spawn_viewer_command(
            grpc_port=self.grpc_port, web_port=self.web_port, memory_limit=self.memory_limit
        )
        self._ready = False
        with open(self.data_dir / "viewer.log", "ab") as log:
            try:
                self._proc = subprocess.Popen(
                    argv, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                    start_new_session=True, close_fds=True,
                )
            except OSError as exc:
                self.last_error = f"cannot start {argv[0]}: {exc}"
                _log.error("%s", self.last_error)
                self._proc = None
                return False
        self._pidfile.write_text(json.dumps({"pid": self._proc.pid, "exe": argv[0]}))
        deadline = time.monotonic() + _READY_TIMEOUT_S
        while time.monotonic() < deadline and self._proc.poll() is None:
            if await _answers(self.grpc_port) and await _answers(self.web_port):
                self._ready = True
                _log.info("viewer up (pid %d): %s", self._proc.pid, self.web_url())
                return True
            await asyncio.sleep(0.1)
        self.last_error = (
            f"viewer exited with code {self._proc.returncode}" if self._proc.poll() is not None
            else f"viewer did not answer on ports {self.grpc_port}/{self.web_port}"
        )
        _log.error("%s", self.last_error)
        await asyncio.to_thread(self._terminate)
        return False

    async def _watch(self) -> None:
        backoff = 0.5
        while True:
            await asyncio.sleep(_POLL_S)
            if self._proc is not None and self._proc.poll() is None and self._ready:
                backoff = 0.5
                continue
            if self._proc is not None and self._proc.poll() is not None:
                self.last_error = f"viewer exited with code {self._proc.returncode}"
                _log.warning("%s; restarting it", self.last_error)
            self.restarts += 1
            if not await self._spawn():
                # the ports may have been taken meanwhile: try fresh ones next time
                self.grpc_port = free_port()
                self.web_port = free_port({self.grpc_port})
                await asyncio.sleep(backoff)
                backoff = min(2 * backoff, _MAX_BACKOFF_S)
