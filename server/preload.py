"""Imported by the engine's forkserver before its first fork: the kernel, loaded once.

Every process the engine starts (session workers, live sessions, batch processes) is
forked from the forkserver, so it starts with the simulation kernel already loaded
instead of spending ~0.5 s of CPU loading it at its first tick: 20 live sessions started
at once spent ~10 s of CPU on it on 2 cores, starving each other and the API.
"""

from bbw.server.worker import load_kernel

__all__: list[str] = []

load_kernel()
