"""Imported first by every forkserver of :func:`bbw.sessions.pool.pool_context`: the
forkserver dies with the process that started it, even when that one is killed with
SIGKILL (:func:`bbw.sessions.watchdog.die_with_parent`).

Listed in the preload of :func:`bbw.sessions.pool.pool_context`; never imported otherwise.
"""

from bbw.sessions.watchdog import die_with_parent

__all__: list[str] = []

die_with_parent()
