"""A process pool in which a worker that dies fails only the job that killed it.

A worker that dies (SIGKILL, the OOM killer, a crash in native code) breaks a
:class:`~concurrent.futures.ProcessPoolExecutor`: every job in it fails with
``BrokenProcessPool``, and which job killed it is unknown. :class:`WorkerPool` replaces the
broken pool at once and reruns each job it took down alone, in a fresh pool of one
process, so that only the culprit dies again; the future of that one fails with
``BrokenProcessPool``, every other completes. A pool found broken when a job is
submitted (a worker died while idle) is replaced first.

Every worker of every pool (the shared one, its replacements, the reruns alone) starts
with :func:`bbw.sessions.watchdog.start_parent_watchdog` and then the pool's
``initializer``: a worker that never ran a job still exits within a second of the death
of the process that started the work (a SIGKILL runs no clean-up).

Both the batch replay (:func:`bbw.sessions.batch.run_batch`) and the server's session
pool (:class:`bbw.server.engine.Engine`) run their jobs through it.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import threading
from collections.abc import Callable
from concurrent.futures import Future, InvalidStateError, ProcessPoolExecutor
from concurrent.futures import wait as wait_for
from concurrent.futures.process import BrokenProcessPool
from multiprocessing.context import BaseContext, ForkServerContext, SpawnContext
from typing import Any, TypeVar

from bbw.sessions.watchdog import start_parent_watchdog

__all__ = ["DIED_TWICE", "ProcessContext", "WorkerPool", "pool_context"]

#: The contexts :func:`pool_context` gives (both start a process with ``Process``).
ProcessContext = ForkServerContext | SpawnContext

_log = logging.getLogger("bbw.pool")
_T = TypeVar("_T")
#: Imported first by every forkserver (see :func:`pool_context`).
_GUARD = "bbw.sessions.forkserver_guard"
#: The ``BrokenProcessPool`` message of a job that killed its worker again, alone.
DIED_TWICE = "a worker process terminated abruptly, twice (the second time running alone)"


def pool_context(preload: list[str]) -> ProcessContext:
    """A forkserver with ``preload`` imported (processes start in milliseconds, ready to
    simulate, and none is forked from a threaded parent) where available, else spawn.

    The forkserver imports :mod:`bbw.sessions.forkserver_guard` first, so that it dies
    with the process that started it.
    """
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx: ForkServerContext = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload([_GUARD, *preload])
        return ctx
    spawn: SpawnContext = multiprocessing.get_context("spawn")  # pragma: no cover - not Linux
    return spawn


class WorkerPool:
    """A process pool that survives the death of its workers (see the module docstring).

    Parameters
    ----------
    workers : int
        Processes of the shared pool.
    context : multiprocessing context
        Used to start every process (of the shared pool and of the reruns alone).
    initializer : callable, optional
        Run in every worker when it starts, after the parent watchdog (picklable: a
        module-level function).
    """

    def __init__(
        self, workers: int, context: BaseContext, *,
        initializer: Callable[[], None] | None = None,
    ) -> None:
        self.workers = workers
        self.context = context
        self.initializer = initializer
        self._lock = threading.Lock()
        self._pool = self._new_pool()

    def _executor(self, workers: int) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(max_workers=workers, mp_context=self.context,
                                   initializer=_start_worker, initargs=(self.initializer,))

    def _new_pool(self) -> ProcessPoolExecutor:
        return self._executor(self.workers)

    def _replace(self, broken: ProcessPoolExecutor) -> ProcessPoolExecutor:
        """The shared pool, a new one if it is still ``broken``."""
        with self._lock:
            if self._pool is broken:
                _log.warning("a worker process died: the pool is replaced")
                broken.shutdown(wait=False, cancel_futures=True)  # its workers are gone
                self._pool = self._new_pool()
            return self._pool

    def submit(self, fn: Callable[..., _T], /, *args: Any) -> Future[_T]:
        """``fn(*args)`` in a worker; a ``BrokenProcessPool`` from the future means that
        this job killed its worker twice, the second time running alone."""
        pool = self._pool
        try:
            inner = pool.submit(fn, *args)
        except BrokenProcessPool:
            pool = self._replace(pool)
            inner = pool.submit(fn, *args)
        outer: Future[_T] = Future()
        outer.add_done_callback(lambda f: f.cancelled() and inner.cancel())

        def settle(done: Future[_T]) -> None:
            if done.cancelled():
                outer.cancel()
            elif isinstance(done.exception(), BrokenProcessPool):
                # off the broken pool's thread: starting a process waits on the forkserver
                threading.Thread(target=self._rerun_alone, args=(outer, pool, fn, args),
                                 name="bbw-pool-rerun", daemon=True).start()
            else:
                _copy(done, outer)

        inner.add_done_callback(settle)
        return outer

    def _rerun_alone(
        self, outer: Future[_T], broken: ProcessPoolExecutor, fn: Callable[..., _T],
        args: tuple[Any, ...],
    ) -> None:
        self._replace(broken)
        if outer.cancelled():
            return
        alone = self._executor(1)
        try:
            again = alone.submit(fn, *args)
            outer.add_done_callback(lambda f: f.cancelled() and again.cancel())
            wait_for([again])
            if not again.cancelled() and isinstance(again.exception(), BrokenProcessPool):
                with contextlib.suppress(InvalidStateError):
                    outer.set_exception(BrokenProcessPool(DIED_TWICE))
            else:
                _copy(again, outer)
        finally:
            alone.shutdown(wait=False, cancel_futures=True)

    def shutdown(self, *, wait: bool = True) -> None:
        """Stop the pool; jobs not started are cancelled (``wait``: for those running)."""
        self._pool.shutdown(wait=wait, cancel_futures=True)


def _start_worker(initializer: Callable[[], None] | None) -> None:
    """Initializer of every worker: the parent watchdog, then the pool's own."""
    start_parent_watchdog()
    if initializer is not None:
        initializer()


def _copy(done: Future[_T], outer: Future[_T]) -> None:
    """The outcome of ``done`` into ``outer`` (unless ``outer`` was cancelled meanwhile)."""
    with contextlib.suppress(InvalidStateError):
        if done.cancelled():
            outer.cancel()
        elif (exc := done.exception()) is not None:
            outer.set_exception(exc)
        else:
            outer.set_result(done.result())
