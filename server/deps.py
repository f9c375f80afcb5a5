"""What the routes get injected: the service state opened by the app's lifespan.

:class:`AppState` holds the settings, the store, the engine, the viewer supervisor and the
loop-lag monitor; :func:`create_app <bbw.server.app.create_app>` keeps it at
``app.state.bbw``. Routes take it with ``Depends(get_state)`` (or the settings alone with
``Depends(app_settings)``), which tests can replace through ``app.dependency_overrides``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import Depends, Request

from bbw.server.engine import Engine
from bbw.server.errors import UnavailableError
from bbw.server.monitor import LoopLagMonitor
from bbw.server.settings import Settings
from bbw.server.store import Store
from bbw.server.viewer import ViewerSupervisor

__all__ = ["AppState", "ResponseCache", "State", "app_settings", "get_state"]


class ResponseCache:
    """Rendered response bodies, valid until their table of the store is written to.

    Keys are tuples chosen by the route, the first item naming the table (``"sessions"``,
    ``"batches"``...); an entry is reused while that table's
    :meth:`~bbw.server.store.Store.table_version` (and the ``extra`` value given) is unchanged.
    """

    def __init__(self, store: Store, *, max_entries: int = 256) -> None:
        self.store = store
        self.max_entries = max_entries
        self._entries: dict[tuple[Any, ...], tuple[int, Any, bytes]] = {}

    def get(self, key: tuple[Any, ...], render: Callable[[], bytes], extra: Any = None) -> bytes:
        """The cached body for ``key``, or ``render()`` stored under it."""
        version = self.store.table_version(str(key[0]))
        hit = self._entries.get(key)
        if hit is not None and hit[0] == version and hit[1] == extra:
            return hit[2]
        body = render()
        if len(self._entries) >= self.max_entries:
            self._entries.clear()
        self._entries[key] = (version, extra, body)
        return body


@dataclass
class AppState:
    """The running service."""

    settings: Settings
    store: Store
    engine: Engine
    viewer: ViewerSupervisor | None
    monitor: LoopLagMonitor
    cache: ResponseCache
    started_at: float = field(default_factory=time.monotonic)


def get_state(request: Request) -> AppState:
    """The service state (503 while the server is starting or stopping)."""
    state: AppState | None = getattr(request.app.state, "bbw", None)
    if state is None:
        raise UnavailableError("the service is starting or stopping")
    return state


def app_settings(request: Request) -> Settings:
    """The settings the app was created with."""
    settings: Settings = request.app.state.settings
    return settings


State = Annotated[AppState, Depends(get_state)]
