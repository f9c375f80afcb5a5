"""The Rerun layout of a session: its timelines, the series of the telemetry fields
that have one (:data:`bbw.core.telemetry.FIELDS`), their styles, and the default
blueprint (docs/design.md §4.8). :mod:`bbw.sessions.io.rerun_output` sends to it."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import rerun.blueprint as rrb

from bbw.core.telemetry import FIELDS, SeriesRole

__all__ = [
    "APPLICATION_ID",
    "EVENTS_ENTITY",
    "KPI_ENTITY",
    "LAP_PALETTE",
    "LAP_SERIES",
    "LAP_TIMELINE",
    "SERIES",
    "TIMELINE",
    "build_blueprint",
    "check_lap",
]

#: Application id of every bbw recording.
APPLICATION_ID = "bbw"
#: Session timeline: duration since session start.
TIMELINE = "sim_time"
#: Lap timeline: duration since the lap's start (only under ``/laps``).
LAP_TIMELINE = "lap_time"

# Okabe-Ito colours: distinguishable for colour-blind readers.
_BLUE = (0, 114, 178)
_ORANGE = (230, 159, 0)
_GREEN = (0, 158, 115)
_GREY = (110, 110, 110)
_PURPLE = (204, 121, 167)
LAP_PALETTE = (
    (0, 114, 178),
    (213, 94, 0),
    (0, 158, 115),
    (204, 121, 167),
    (230, 159, 0),
    (86, 180, 233),
    (240, 228, 66),
    (0, 0, 0),
)

#: Colour and line width (ui points) of a series by what it shows.
_ROLE_STYLE: dict[SeriesRole, tuple[tuple[int, int, int], float]] = {
    SeriesRole.REFERENCE: (_ORANGE, 1.5),
    SeriesRole.MEASURED: (_BLUE, 1.5),
    SeriesRole.ESTIMATE: (_GREEN, 1.5),
    SeriesRole.TRUTH: (_GREY, 1.0),
    SeriesRole.STATE: (_PURPLE, 1.5),
}
#: entity -> (telemetry column, legend name with unit, colour, line width, drawn as steps),
#: from the Rerun series of :data:`bbw.core.telemetry.FIELDS`.
SERIES: dict[str, tuple[str, str, tuple[int, int, int], float, bool]] = {
    f.rerun.entity: (
        f.name, f.rerun.legend, *_ROLE_STYLE[f.rerun.role], f.rerun.role is SeriesRole.STATE
    )
    for f in FIELDS
    if f.rerun is not None
}
#: Time-series views of the session stack: title -> entities, in table order.
_VIEWS: dict[str, list[str]] = {}
for _field in FIELDS:
    if _field.rerun is not None:
        _VIEWS.setdefault(_field.rerun.view, []).append(_field.rerun.entity)
# Relative heights of the views (1.5 unless listed).
_VIEW_SHARES = {"pressure [bar]": 3.0, "position [mm]": 2.0, "current [A]": 2.0, "FSM zone": 1.0}
# A state series is drawn on a fixed 0/1 axis.
_STATE_RANGE = (-0.15, 1.15)
EVENTS_ENTITY = "/events"
KPI_ENTITY = "/events/kpis"
#: Entities repeated under /laps/{lap}/ on the lap timeline.
LAP_SERIES = (
    "/pressure/reference",
    "/pressure/measured",
    "/position/reference",
    "/position/measured",
)


# --------------------------------------------------------------------------- blueprint


def _time_series_view(
    name: str, contents: Sequence[str], *, y_range: tuple[float, float] | None = None
) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        name=name,
        origin="/",
        contents=list(contents),
        axis_x=rrb.TimeAxis(link=rrb.components.LinkAxis.LinkToGlobal),
        axis_y=None if y_range is None else rrb.ScalarAxis(range=y_range, zoom_lock=True),
        plot_legend=rrb.PlotLegend(corner="LeftTop"),
    )


def build_blueprint(*, laps: Sequence[int] = ()) -> rrb.Blueprint:
    """The default viewer layout of a session.

    A stack of time-series views, one per quantity (pressure, position, current,
    estimate a with its true value, estimate b with its true value, FSM zone as a 0/1
    step track), all linked to the global ``sim_time`` axis so they zoom and pan
    together; beside it the event log and the KPI table.

    Parameters
    ----------
    laps : sequence of int, optional
        Lap numbers logged under ``/laps/{lap}``. When given, the session stack becomes
        the first tab and a second tab overlays pressure and position of those laps on
        the ``lap_time`` timeline.

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    views = [
        _time_series_view(
            title,
            entities,
            y_range=_STATE_RANGE if all(SERIES[e][4] for e in entities) else None,
        )
        for title, entities in _VIEWS.items()
    ]
    session = rrb.Vertical(
        *views,
        row_shares=[_VIEW_SHARES.get(title, 1.5) for title in _VIEWS],
        name="session (sim_time)",
    )
    left: rrb.Container = session
    if laps:
        lap_numbers = [check_lap(lap) for lap in laps]
        by_lap = rrb.Vertical(
            rrb.TimeSeriesView(
                name="pressure by lap [bar] (lap_time)",
                origin="/laps",
                contents=[f"/laps/{lap}/pressure/**" for lap in lap_numbers],
            ),
            rrb.TimeSeriesView(
                name="position by lap [mm] (lap_time)",
                origin="/laps",
                contents=[f"/laps/{lap}/position/**" for lap in lap_numbers],
            ),
            name="laps (lap_time)",
        )
        left = rrb.Tabs(session, by_lap, active_tab=0)
    events = rrb.Vertical(
        rrb.TextLogView(name="events", origin=EVENTS_ENTITY),
        rrb.TextDocumentView(name="braking-event KPIs", origin=KPI_ENTITY),
        row_shares=[2, 1],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, events, column_shares=[3, 1]),
        rrb.TimePanel(timeline=TIMELINE),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_layout=False,
        auto_views=False,
    )




def check_lap(lap: int) -> int:
    """``lap`` as an int; ``ValueError`` unless it is a non-negative integer."""
    if isinstance(lap, bool) or not isinstance(lap, int | np.integer) or lap < 0:
        raise ValueError(f"lap={lap!r} must be a non-negative integer")
    return int(lap)
