"""Imported by every forkserver of a :class:`bbw.sessions.pool.WorkerPool` context, first:
the forkserver dies with the process that started it (:func:`bbw.sessions.watchdog.
die_with_parent`), even when that one is killed with SIGKILL.

Listed in the preload of :func:`bbw.sessions.pool.pool_context`; never imported otherwise.
"""

from bbw.sessions.watchdog import die_with_parent

__all__: list[str] = []

die_with_parent()
