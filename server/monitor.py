"""Event-loop stall measurement: a task that measures how late its own wake-ups are.

:class:`LoopLagMonitor` sleeps ``interval_s`` at a time and records by how much each
wake-up was late. Anything that blocks the loop (a slow synchronous call in a route, a
long computation) shows up as lag; ``GET /health`` reports the largest since start and
over the last 10 s.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import deque
from typing import Any

__all__ = ["LoopLagMonitor", "cancel_and_wait"]


async def cancel_and_wait(task: asyncio.Task[Any] | None) -> None:
    """Cancel ``task`` (if any) and wait until it has ended."""
    if task is not None:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


class LoopLagMonitor:
    """Measure the scheduling lag of the running event loop.

    Parameters
    ----------
    interval_s : float
        Sleep between measurements [s].
    window_s : float
        Span of :attr:`recent_max_ms` [s].
    """

    def __init__(self, *, interval_s: float = 0.01, window_s: float = 10.0) -> None:
        if not (interval_s > 0 and window_s > 0):
            raise ValueError(f"interval_s={interval_s}, window_s={window_s} must be positive")
        self.interval_s = interval_s
        self.window_s = window_s
        self.max_ms = 0.0
        self.samples = 0
        self._recent: deque[tuple[float, float]] = deque()
        self._task: asyncio.Task[None] | None = None

    @property
    def recent_max_ms(self) -> float:
        """Largest lag over the last ``window_s`` [ms]."""
        self._forget(time.monotonic())
        return max((lag for _, lag in self._recent), default=0.0)

    def _forget(self, now: float) -> None:
        while self._recent and self._recent[0][0] < now - self.window_s:
            self._recent.popleft()

    def start(self) -> None:
        """Start measuring on the running loop."""
        if self._task is None:
            self._task = asyncio.create_task(self._run(), name="bbw-loop-lag")

    async def stop(self) -> None:
        """Stop measuring."""
        await cancel_and_wait(self._task)
        self._task = None

    async def _run(self) -> None:
        while True:
            before = time.monotonic()
            await asyncio.sleep(self.interval_s)
            now = time.monotonic()
            lag_ms = max(0.0, (now - before - self.interval_s) * 1e3)
            self.samples += 1
            self.max_ms = max(self.max_ms, lag_ms)
            if lag_ms > 0.5:  # keep the window small: only what could matter
                self._recent.append((now, lag_ms))
            self._forget(now)
