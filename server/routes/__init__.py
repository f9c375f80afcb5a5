"""The routes of the REST API (docs/design.md §4.7), one module per resource."""

from bbw.server.routes import batches, compare, laps, meta, sessions

__all__ = ["ROUTERS"]

#: Every API router, in the order they are shown in ``/docs``.
ROUTERS = (meta.router, compare.router, sessions.router, laps.router, batches.router)
