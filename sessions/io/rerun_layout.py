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
    "LAP_DISTANCE_TIMELINE",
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
#: Lap timeline: distance from the start line, a sequence in whole metres (one sample per
#: metre, only under ``/laps``, only for laps placed on their track).
LAP_DISTANCE_TIMELINE = "lap_distance"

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


#: The overlay views: title -> the entity under ``/laps/{lap}`` each shows, one legend
#: entry (the lap's label) per lap.
_OVERLAY_VIEWS = {
    "brake pressure [bar]": "/pressure/measured",
    "lever request p_ref [bar]": "/pressure/reference",
    "position [mm]": "/position/measured",
}


#: The overlay shows the whole lap, whatever the time cursor.
_WHOLE_LAP = rrb.TimeRange(
    start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()
)


def _overlay(laps: Sequence[int], timeline: str) -> rrb.Vertical:
    """The laps overlaid, one view per quantity; the x axis is the time panel's
    timeline (``lap_distance`` or ``lap_time``: switch it there)."""
    lap_numbers = [check_lap(lap) for lap in laps]
    return rrb.Vertical(
        *(
            rrb.TimeSeriesView(
                name=f"{title} by {timeline}",
                origin="/laps",
                contents=[f"/laps/{lap}{entity}" for lap in lap_numbers],
                plot_legend=rrb.PlotLegend(corner="RightTop"),
                axis_x=rrb.TimeAxis(view_range=_WHOLE_LAP),
            )
            for title, entity in _OVERLAY_VIEWS.items()
        ),
        row_shares=[3, 2, 2],
        name=f"laps overlaid ({timeline})",
    )


def build_blueprint(
    *, laps: Sequence[int] = (), session: bool = True, by_distance: bool = False
) -> rrb.Blueprint:
    """The default viewer layout of a session, or of laps overlaid.

    A stack of time-series views, one per quantity (pressure, position, current,
    estimate a with its true value, estimate b with its true value, FSM zone as a 0/1
    step track), all linked to the global ``sim_time`` axis so they zoom and pan
    together; beside it the event log and the KPI table.

    Parameters
    ----------
    laps : sequence of int, optional
        Lap numbers logged under ``/laps/{lap}``. When given, a tab overlays pressure
        and position of those laps; it is the active tab when ``session`` is False.
    session : bool, default True
        Whether the recording holds a session on ``sim_time`` (a tab of its own, active);
        False for recordings of laps only (replays, batches, comparisons).
    by_distance : bool, default False
        Open the overlay on ``lap_distance`` (the laps were placed on their track) rather
        than on ``lap_time``.

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    if not laps and not session:
        raise ValueError("a blueprint without a session needs laps")
    overlay_timeline = LAP_DISTANCE_TIMELINE if by_distance else LAP_TIMELINE
    tabs: list[rrb.Container] = []
    if session:
        views = [
            _time_series_view(
                title,
                entities,
                y_range=_STATE_RANGE if all(SERIES[e][4] for e in entities) else None,
            )
            for title, entities in _VIEWS.items()
        ]
        tabs.append(rrb.Vertical(
            *views,
            row_shares=[_VIEW_SHARES.get(title, 1.5) for title in _VIEWS],
            name="session (sim_time)",
        ))
    if laps:
        tabs.append(_overlay(laps, overlay_timeline))
    left = tabs[0] if len(tabs) == 1 else rrb.Tabs(*tabs, active_tab=0)
    events = rrb.Vertical(
        rrb.TextLogView(name="events", origin=EVENTS_ENTITY),
        rrb.TextDocumentView(name="braking-event KPIs", origin=KPI_ENTITY),
        row_shares=[2, 1] if session else [1, 2],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, events, column_shares=[3, 1] if session else [3, 2]),
        rrb.TimePanel(timeline=TIMELINE) if session
        else rrb.TimePanel(timeline=overlay_timeline, play_state="paused"),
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
