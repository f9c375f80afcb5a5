"""The web dashboard at ``/``: one server-rendered page and its static script and style.

The page (``templates/dashboard.html``) is rendered with Jinja2 and carries what does not
change while the server runs: the layout, the table headers with their units, and a first
copy of the scenario list and of the parameter rows (names, units, bounds) from
:mod:`bbw.sessions.scenarios` and :func:`bbw.core.params.describe`, so that the form is usable as
soon as it is shown. The facts the script needs are rendered into the page as one JSON
block (``<script id="bbw-facts">``, :func:`page_facts`): the statuses and which of them
are active or can be resubmitted, the KPI columns, the parameter kinds and the session
files, all taken from the Python definitions, so the script lists none of its own. Its
plain script (ES modules in ``static/``, no build step: the entry
``dashboard.js`` with ``lib.js``, ``params.js``, ``compare.js``, ``batches.js`` and
``corners.js``) then
talks to the REST API of docs/design.md §4.7 on the same origin: it replaces those lists with
the server's current ones (``GET /scenarios``, ``GET /parameters``, ``GET /laps``), lists
sessions, laps and batches, refreshes them every 1.5 s while anything runs, submits
sessions, lap uploads, batches and live parameter changes, shows a batch's per-corner table,
compares two sessions event by event with the Rerun web viewer embedded on one recording
of both overlaid (``POST /sessions/compare``; a warning, and no better/worse colours, when
their lever references differ) and links each session to its files and to the viewer.

The static files are served by name from a table of the package's ``static`` folder, read
once, so no request can make the server read a path it chose.
"""

from __future__ import annotations

from functools import cache
from importlib import resources
from typing import Any, TypedDict

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import HTMLResponse, Response
from fastapi.templating import Jinja2Templates

from bbw.core.params import describe
from bbw.server.records import ACTIVE_STATUSES, RESUBMITTABLE_STATUSES, SessionFile, Status
from bbw.server.schemas import ParameterKind, parameter_kind
from bbw.sessions.batch_summary import RUN_KPIS
from bbw.sessions.scenarios import SCENARIOS

__all__ = [
    "EVENT_KPI_COLUMNS",
    "KPI_COLUMNS",
    "PageFacts",
    "dashboard",
    "page_facts",
    "router",
    "static_file",
]

#: Header and unit of each whole-run KPI the dashboard shows.
_KPI_HEADERS: dict[str, tuple[str, str]] = {
    "mse_bar2": ("MSE", "bar²"),
    "max_overshoot_pct": ("Max overshoot", "%"),
    "mean_delay_ms": ("Mean delay", "ms"),
    "max_dead_zone_crossing_ms": ("Max dead-zone crossing", "ms"),
    "faults": ("Faults", "-"),
}
#: Whole-run KPIs shown in the sessions and batch tables: (key, header, unit): those a
#: batch summarizes, then the faults the supervisor reported.
KPI_COLUMNS: tuple[tuple[str, str, str], ...] = tuple(
    (key, *_KPI_HEADERS[key]) for key in (*RUN_KPIS, "faults")
)
#: Labels of the session files in the dashboard.
_FILE_LABELS = {
    SessionFile.TELEMETRY_MCAP: "MCAP", SessionFile.TELEMETRY_CSV: "CSV",
    SessionFile.RECORDING_RRD: "RRD",
}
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
    return [{**row, "kind": parameter_kind(row)} for row in describe()]


class _FileFact(TypedDict):
    name: str
    link: str
    label: str


class PageFacts(TypedDict):
    """The JSON block of the page: what the script knows of the service."""

    statuses: list[str]
    active: list[str]
    resubmittable: list[str]
    with_files: list[str]
    kpi_columns: list[tuple[str, str, str]]
    event_kpi_columns: list[tuple[str, str, str]]
    parameter_kinds: list[str]
    session_files: list[_FileFact]


@cache
def page_facts() -> PageFacts:
    """The statuses, KPI columns, parameter kinds and session files, for the script."""
    return PageFacts(
        statuses=[s.value for s in Status],
        active=[s.value for s in Status if s in ACTIVE_STATUSES],
        resubmittable=[s.value for s in Status if s in RESUBMITTABLE_STATUSES],
        with_files=[Status.DONE.value],
        kpi_columns=list(KPI_COLUMNS),
        event_kpi_columns=list(EVENT_KPI_COLUMNS),
        parameter_kinds=[k.value for k in ParameterKind],
        session_files=[
            _FileFact(name=f.value, link=f.link, label=_FILE_LABELS[f]) for f in SessionFile
        ],
    )


@router.get("/", response_class=HTMLResponse, summary="The web dashboard")
def dashboard(request: Request) -> HTMLResponse:
    """The dashboard page: sessions, laps, batches, the session form, comparison."""
    root_path = request.scope.get("root_path", "").rstrip("/")
    context = {
        "api_base": root_path,
        "kpi_columns": KPI_COLUMNS,
        "facts": page_facts(),
        "scenarios": [
            {"name": s.name, "description": s.description} for s in SCENARIOS.values()
        ],
        "parameters": _parameter_rows(),
    }
    response: HTMLResponse = _templates.TemplateResponse(request, "dashboard.html", context)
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
