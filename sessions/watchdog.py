"""Child processes that exit on their own once the process that started the work is gone.

A process killed with SIGKILL runs no clean-up: its pool workers, live-session processes
and batch processes would wait on their queues for ever. Each of them runs
:func:`start_parent_watchdog` (a :class:`bbw.sessions.pool.WorkerPool` runs it in every
worker as the pool's initializer), a thread that ends the process within
``interval_s`` of the death of the watched process. The watched process is named by the
environment variable :data:`WATCH_ENV`, which :func:`watch_me` sets before the first
child is started, so that it reaches every process forked by a forkserver too.

A forkserver gets its own guard, :func:`die_with_parent` (imported with the pools'
preload, :mod:`bbw.sessions.forkserver_guard`): told by its parent's SIGKILL it
would exit through the interpreter's clean shutdown, which takes seconds with the
simulation modules loaded, holding the resource tracker open meanwhile.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import threading
import time
from pathlib import Path

__all__ = [
    "WATCHDOG_EXIT_CODE",
    "WATCH_ENV",
    "die_with_parent",
    "start_parent_watchdog",
    "watch_me",
]

#: Environment variable naming the process whose end makes a worker exit.
WATCH_ENV = "_BBW_WATCH_PID"
#: Exit status of a process that its watchdog ended (``EX_SOFTWARE``).
WATCHDOG_EXIT_CODE = 70
#: ``prctl`` option: the signal this process gets when its parent ends (Linux).
_PR_SET_PDEATHSIG = 1

_watchdog_started = False


def watch_me() -> None:
    """Make the processes started from now on (through a new forkserver) watch this one.

    Call it before the first child process is started: the forkserver, and every process
    it forks, inherit the environment variable :data:`WATCH_ENV` naming this process.
    """
    os.environ[WATCH_ENV] = str(os.getpid())


def _gone(pid: int) -> bool:
    """True once process ``pid`` has exited (a zombie counts as exited)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # pragma: no cover - someone else's pid: ours is gone
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[-1].split()[0] in ("Z", "X")


def start_parent_watchdog(interval_s: float = 0.5) -> None:
    """Exit this process (``os._exit``) once the process that started the work is gone.

    The watched process is the one named by :data:`WATCH_ENV` (the server, or a batch
    process for its pool), else the parent. Watching the parent alone is not enough
    under the forkserver: the forkserver outlives the server as long as any of its
    children runs, and its children wait for it. Idempotent.
    """
    global _watchdog_started
    if _watchdog_started:
        return
    _watchdog_started = True
    watched = int(os.environ.get(WATCH_ENV) or os.getppid())
    if watched == os.getpid():
        return

    def watch() -> None:
        while True:
            time.sleep(interval_s)
            if _gone(watched):
                os._exit(WATCHDOG_EXIT_CODE)

    threading.Thread(target=watch, name="bbw-parent-watchdog", daemon=True).start()


def die_with_parent() -> None:
    """Have the kernel SIGKILL this process when its parent ends (Linux; else nothing).

    For a process that runs no Python thread of its own, such as a forkserver (a
    thread would be copied into none of its forks). Exits at once if the parent named by
    :data:`WATCH_ENV` is already gone.
    """
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    watched = os.environ.get(WATCH_ENV)
    if watched and int(watched) != os.getppid():
        os._exit(WATCHDOG_EXIT_CODE)
