"""The web dashboard at ``/``: one server-rendered page and its static script and style.

The page (``templates/dashboard.html``) is rendered with Jinja2 and carries what does not
change while the server runs: the layout, the table headers with their units, and a first
copy of the scenario list and of the parameter rows (names, units, bounds) from
:mod:`bbw.sessions.scenarios` and :func:`bbw.core.params.describe`, so that the form is usable as
soon as it is shown. Its plain script (ES modules in ``static/``, no build step: the entry
``dashboard.js`` with ``lib.js``, ``params.js``, ``compare.js`` and ``batches.js``) then
talks to the REST API of docs/design.md §4.7 on the same origin: it replaces those lists with
the server's current ones (``GET /scenarios``, ``GET /parameters``, ``GET /laps``), lists
sessions, laps and batches, refreshes them every 1.5 s while anything runs, submits
sessions, lap uploads, batches and live parameter changes, compares two sessions event by
event and links each session to its files and to the Rerun web viewer.

The static files are served by name from a table of the package's ``static`` folder, read
once, so no request can make the server read a path it chose.
"""

from __future__ import annotations

from functools import cache
from importlib import resources
from typing import Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import HTMLResponse, Response
from fastapi.templating import Jinja2Templates

from bbw.core.params import describe
from bbw.sessions.scenarios import SCENARIOS

__all__ = ["KPI_COLUMNS", "EVENT_KPI_COLUMNS", "router"]

#: Whole-run KPIs shown in the sessions table: (key, header, unit).
KPI_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("mse_bar2", "MSE", "bar²"),
    ("max_overshoot_pct", "Max overshoot", "%"),
    ("mean_delay_ms", "Mean delay", "ms"),
    ("max_dead_zone_crossing_ms", "Max dead-zone crossing", "ms"),
    ("faults", "Faults", "-"),
)
#: Per-braking-event KPIs compared between two sessions: (key, header, unit).
EVENT_KPI_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("mse_bar2", "MSE", "bar²"),
    ("overshoot_pct", "Overshoot", "%"),
    ("delay_ms", "Delay", "ms"),
    ("dead_zone_crossing_ms", "Dead-zone crossing", "ms"),
)

_PACKAGE = __package__ or "server"
_MEDIA_TYPES = {
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".ico": "image/x-icon",
}

router = APIRouter(tags=["dashboard"])
_templates = Jinja2Templates(
    directory=str(resources.files(_PACKAGE).joinpath("templates"))
)


@cache
def _static_files() -> dict[str, tuple[bytes, str]]:
    """Name -> (content, media type) of every file shipped in ``server/static``."""
    folder = resources.files(_PACKAGE).joinpath("static")
    files: dict[str, tuple[bytes, str]] = {}
    for entry in folder.iterdir():
        suffix = "." + entry.name.rsplit(".", 1)[-1] if "." in entry.name else ""
        if entry.is_file() and suffix in _MEDIA_TYPES:
            files[entry.name] = (entry.read_bytes(), _MEDIA_TYPES[suffix])
    return files


def _parameter_rows() -> list[dict[str, Any]]:
    """The default parameter rows, with the kind of input each one needs."""
    rows = []
    for row in describe():
        value = row["value"]
        if "choices" in row:
            kind = "choice"
        elif isinstance(value, bool):
            kind = "bool"
        elif isinstance(value, int):
            kind = "int"
        else:
            kind = "float"
        rows.append({**row, "kind": kind})
    return rows


@router.get("/", response_class=HTMLResponse, summary="The web dashboard")
def dashboard(request: Request) -> HTMLResponse:
    """The dashboard page: sessions, laps, batches, the session form, comparison."""
    root_path = request.scope.get("root_path", "").rstrip("/")
    context = {
        "api_base": root_path,
        "kpi_columns": KPI_COLUMNS,
        "event_kpi_columns": EVENT_KPI_COLUMNS,
        "scenarios": [
            {"name": s.name, "description": s.description} for s in SCENARIOS.values()
        ],
        "parameters": _parameter_rows(),
    }
    response = _templates.TemplateResponse(request, "dashboard.html", context)
    response.headers["Cache-Control"] = "no-cache"
    return response


@router.get("/static/{name}", include_in_schema=False)
def static_file(name: str) -> Response:
    """One of the dashboard's static files, by name (404 for any other name)."""
    try:
        content, media_type = _static_files()[name]
    except KeyError:
        raise HTTPException(status_code=404, detail=f"no static file {name!r}") from None
    return Response(content, media_type=media_type, headers={"Cache-Control": "no-cache"})
