"""The FastAPI application of ``bbw serve``.

:func:`create_app` builds the app from a :class:`~bbw.server.settings.Settings` (the
environment's by default, so ``uvicorn --factory bbw.server.app:create_app`` works). Its
lifespan opens the store (marking work a previous process left unfinished as
``interrupted``), starts the Rerun viewer, the worker pool and the loop-lag monitor, and
stops them in reverse order at shutdown; live sessions are stopped cleanly (files
written) and a running batch is stopped (its unfinished runs ``interrupted``).
"""

from __future__ import annotations

import gc
import importlib
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager, suppress

from fastapi import FastAPI
from starlette.routing import NoMatchFound

from bbw.server.deps import AppState, ResponseCache
from bbw.server.docs import install_docs, local_swagger_dir
from bbw.server.engine import Engine
from bbw.server.errors import install_error_handlers
from bbw.server.monitor import LoopLagMonitor
from bbw.server.routes import ROUTERS
from bbw.server.security import install_security
from bbw.server.settings import Settings, get_settings
from bbw.server.store import Store
from bbw.server.viewer import ViewerSupervisor
from bbw.sessions.version import package_version

__all__ = ["DESCRIPTION", "create_app"]

_log = logging.getLogger("bbw.server")

DESCRIPTION = """\
REST API of bbw, the brake-by-wire controller simulator (docs/design.md §4.7).

* Runs execute in worker processes; `POST /sessions` and `POST /batches` answer at once
  (202) and the work shows its status: `queued`, `running`, `done`, `failed`, or
  `interrupted` if the server stopped meanwhile (resubmit with `POST .../resubmit`).
* Parameters are dotted names (`plant.x_dz_mm`); the schemas list each with its unit
  and bounds. Bad input is a 4xx naming the field, never a 500.
* Request bodies are strictly typed: `"3"` is not a number, `"yes"` or `1` not a boolean,
  a grid value has its parameter's type. A body has at most 2000 keys, 10,000 items and
  256 objects and arrays; a 422 lists at most 20 problems, then how many more.
* POST/PUT/PATCH/DELETE from another web page (a cross-origin `Origin`, or
  `Sec-Fetch-Site` other than `same-origin`/`none`) get 403 unless they carry the token.
* With `BBW_API_TOKEN` set, POST/PUT/PATCH/DELETE need `Authorization: Bearer <token>`.
* A full disk answers 507, a read-only data folder or a busy database 503, each with one
  line naming the cause.
"""


def _freeze_heap() -> None:
    """Move everything allocated at start-up out of the garbage collector's sight.

    The server imports numpy, scipy, numba, rerun and pydantic: a full (generation 2)
    collection walks all of it and paused the event loop for 80-180 ms under load.
    Frozen objects are never collected (they live as long as the process anyway), so
    later full collections only walk what requests allocate.
    """
    gc.collect()
    gc.freeze()


def _import_lazy_libraries() -> None:
    """Import now what a request's thread would otherwise import at the first request.

    The library imports its heavy modules where they are used (a run loads no analysis
    library, issue 12); of those, the service uses pyarrow's Parquet writer, for
    ``GET /batches/{id}/kpis.parquet`` (:meth:`bbw.sessions.kpi_table.KpiTable.write`).
    """
    importlib.import_module("pyarrow.parquet")


def _build_routes(app: FastAPI) -> None:
    """Build every route's request and response models now, not on its first request.

    FastAPI builds the routes of an included router when the first request reaches it:
    on the event loop, 0.2-0.6 s under load (the first ``POST /laps`` of a server, seen
    by ``bench/api.py``). Looking up a route name that none has walks them all.
    """
    with suppress(NoMatchFound):
        app.url_path_for("bbw: build every route")


def create_app(settings: Settings | None = None) -> FastAPI:
    """The API, configured by ``settings`` (default: :func:`get_settings`).

    Parameters
    ----------
    settings : Settings, optional
        With ``settings.dashboard`` the dashboard router of :mod:`bbw.server.dashboard` is
        mounted at ``/``.

    Returns
    -------
    FastAPI
        The service state is at ``app.state.bbw`` (:class:`bbw.server.deps.AppState`) while
        the app runs.
    """
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = Store(settings.data_dir, busy_timeout_s=settings.db_busy_timeout_s)
        recovered = store.recover()
        if any(recovered.values()):
            _log.warning("marked interrupted after the last run: %s", recovered)
        store.clear_tmp()
        viewer = None
        if settings.viewer:
            viewer = ViewerSupervisor(
                store.data_dir, grpc_port=settings.viewer_grpc_port,
                web_port=settings.viewer_web_port, memory_limit=settings.viewer_memory_limit,
            )
            await viewer.start()
        engine = Engine(settings, store, viewer)
        monitor = LoopLagMonitor()
        try:
            await engine.start()
            _import_lazy_libraries()
            _build_routes(app)
            _freeze_heap()
            monitor.start()
            app.state.bbw = AppState(
                settings=settings, store=store, engine=engine, viewer=viewer,
                monitor=monitor, cache=ResponseCache(store),
            )
            yield
        finally:
            app.state.bbw = None
            await monitor.stop()
            await engine.shutdown()
            if viewer is not None:
                await viewer.stop()
            store.close()

    offline_docs = local_swagger_dir() is not None
    app = FastAPI(
        title="bbw", version=package_version(), description=DESCRIPTION, lifespan=lifespan,
        docs_url=None if offline_docs else "/docs",
    )
    if offline_docs:
        install_docs(app)
    app.state.settings = settings
    app.state.bbw = None
    install_error_handlers(app)
    install_security(app, settings)
    for router in ROUTERS:
        app.include_router(router)
    if settings.dashboard:
        from bbw.server.dashboard import router as dashboard_router

        app.include_router(dashboard_router)
    return app
