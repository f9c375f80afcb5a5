"""Session telemetry to the Rerun viewer: default blueprint, ``.rrd`` files, live streams.

The layout follows docs/design.md §4.8 (entities, styles and the blueprint in
:mod:`bbw.sessions.io.rerun_layout`, derived from :data:`bbw.core.telemetry.FIELDS`).
One :class:`rerun.RecordingStream` per session (application id ``"bbw"``, recording id
= session id) carries a ``sim_time`` timeline (a duration, seconds from session start)
and the entities

============================  =========================================================
entity                        content
============================  =========================================================
``/pressure/reference``       ``p_ref_bar``, bar
``/pressure/measured``        ``p_bar``, bar
``/position/reference``       ``x_ref_mm``, mm
``/position/measured``        ``x_mm``, mm
``/current/reference``        ``i_ref_a``, A
``/current/measured``         ``i_a``, A
``/estimates/a``              ``a_hat_bar_per_mm2``, bar/mm²
``/estimates/b``              ``b_hat_bar_per_mm``, bar/mm
``/estimates/a_true``         ``a_true_bar_per_mm2`` (not sent when all NaN: real data)
``/estimates/b_true``         ``b_true_bar_per_mm`` (not sent when all NaN: real data)
``/zone``                     FSM zone code, 0 = ``dead_zone``, 1 = ``operative_zone``
``/events``                   text log: one entry per braking event (at its start, with
                              its KPIs), per parameter change (``WARN``) and per fault
                              the supervisor reported (``ERROR``, at its start)
``/events/kpis``              markdown table of the per-event KPIs (static)
``/laps/{lap}/...``           pressure and position again, on a ``lap_time`` timeline
                              (seconds from the lap's start) and, for a lap placed on
                              its track, a ``lap_distance`` timeline (a sequence, whole
                              metres from the start line), so laps overlay; the legend
                              names each lap by its file or session
============================  =========================================================

Whole runs go out with :func:`rerun.send_columns`, one call per entity; only the static
series styling (:class:`rerun.SeriesLines`) and the static KPI table are logged row-wise.
Samples that are not finite (NaN estimates before the estimator starts, say) are left
out of a series rather than sent, so a line never has to bridge a NaN.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol

import numpy as np
import rerun as rr

from bbw.core.supervisor import fault_intervals
from bbw.core.telemetry import BrakingEvent, Telemetry
from bbw.sessions.io.rerun_layout import (
    APPLICATION_ID,
    EVENTS_ENTITY,
    KPI_ENTITY,
    LAP_DISTANCE_TIMELINE,
    LAP_PALETTE,
    LAP_SERIES,
    LAP_TIMELINE,
    SERIES,
    TIMELINE,
    build_blueprint,
    check_lap,
)

__all__ = [
    "APPLICATION_ID",
    "LAP_DISTANCE_TIMELINE",
    "LAP_TIMELINE",
    "TIMELINE",
    "LapSeries",
    "LiveRecording",
    "build_blueprint",
    "log_laps",
    "log_run",
    "write_laps_rrd",
    "write_rrd",
]

_PARAMETER_CHANGE_KEYS = ("t_s", "name", "old", "new")


# --------------------------------------------------------------------------- logging


def _send_series(
    rec: rr.RecordingStream,
    entity: str,
    timeline: str,
    t_s: np.ndarray,
    values: np.ndarray,
    time_column: rr.TimeColumn,
) -> None:
    """Send one scalar series; non-finite samples are left out, all-NaN sends nothing."""
    finite = np.isfinite(values)
    if finite.all():
        rec.send_columns(entity, indexes=[time_column], columns=rr.Scalars.columns(scalars=values))
    elif finite.any():
        rec.send_columns(
            entity,
            indexes=[rr.TimeColumn(timeline, duration=t_s[finite])],
            columns=rr.Scalars.columns(scalars=values[finite]),
        )


def _log_styles(rec: rr.RecordingStream) -> None:
    for entity, (_, name, color, width, steps) in SERIES.items():
        rec.log(
            entity,
            rr.SeriesLines(
                names=name,
                colors=color,
                widths=width,
                interpolation_mode=rr.components.InterpolationMode.StepAfter if steps else None,
            ),
            static=True,
        )


def _send_telemetry(rec: rr.RecordingStream, telemetry: Telemetry) -> None:
    if len(telemetry) == 0:
        return
    t_s = np.ascontiguousarray(telemetry["t_s"], dtype=np.float64)
    if not np.isfinite(t_s).all():
        raise ValueError("telemetry column t_s contains non-finite times")
    time_column = rr.TimeColumn(TIMELINE, duration=t_s)
    for entity, (column, *_) in SERIES.items():
        values = np.ascontiguousarray(telemetry[column], dtype=np.float64)
        _send_series(rec, entity, TIMELINE, t_s, values, time_column)


def _send_lap(
    rec: rr.RecordingStream,
    telemetry: Columns,
    lap: int,
    *,
    label: str | None = None,
    distance_m: np.ndarray | None = None,
) -> None:
    """Pressure and position of one lap under ``/laps/{lap}/`` on ``lap_time`` and, with
    ``distance_m`` (m at each row), on ``lap_distance`` resampled to one sample a metre;
    the legend names each series by the lap's ``label`` (by default ``lap {lap}`` and
    the quantity)."""
    t_s = np.ascontiguousarray(telemetry["t_s"], dtype=np.float64)
    if len(t_s) == 0:
        return
    lap_t_s = t_s - t_s[0]
    time_column = rr.TimeColumn(LAP_TIMELINE, duration=lap_t_s)
    grid_m = None
    if distance_m is not None:
        d_m = np.maximum.accumulate(np.asarray(distance_m, dtype=np.float64))  # never back
        if d_m.shape != t_s.shape or not np.isfinite(d_m).all():
            raise ValueError(f"lap {lap}: distance_m must be finite, one value per row")
        grid_m = np.arange(math.ceil(d_m[0]), math.floor(d_m[-1]) + 1, dtype=np.int64)
        distance_column = rr.TimeColumn(LAP_DISTANCE_TIMELINE, sequence=grid_m)
    color = LAP_PALETTE[lap % len(LAP_PALETTE)]
    for entity in LAP_SERIES:
        column, name, *_ = SERIES[entity]
        path = f"/laps/{lap}{entity}"
        measured = entity.endswith("/measured")
        rec.log(
            path,
            rr.SeriesLines(
                names=label or f"lap {lap} {name}",
                colors=color if measured else tuple(int(0.5 * c + 127.5) for c in color),
                widths=1.5 if measured else 1.0,
            ),
            static=True,
        )
        values = np.ascontiguousarray(telemetry[column], dtype=np.float64)
        _send_series(rec, path, LAP_TIMELINE, lap_t_s, values, time_column)
        if grid_m is not None and grid_m.size:
            finite = np.isfinite(values)
            on_grid = np.interp(grid_m, d_m[finite], values[finite])
            rec.send_columns(
                path, indexes=[distance_column], columns=rr.Scalars.columns(scalars=on_grid)
            )


def _fmt(value: float, spec: str) -> str:
    return format(value, spec) if math.isfinite(value) else "n/a"


def _event_text(event: BrakingEvent) -> str:
    return (
        f"braking event {event.event}: {event.t_start_s:.3f}-{event.t_end_s:.3f} s, "
        f"peak p_ref {_fmt(event.peak_p_ref_bar, '.2f')} bar, "
        f"MSE {_fmt(event.mse_bar2, '.4g')} bar², "
        f"dead-zone crossing {_fmt(event.dead_zone_crossing_ms, '.1f')} ms, "
        f"overshoot {_fmt(event.overshoot_pct, '.1f')} %, "
        f"delay {_fmt(event.delay_ms, '.1f')} ms"
    )


def _kpi_markdown(events: Sequence[BrakingEvent]) -> str:
    header = (
        "| event | start [s] | end [s] | peak p_ref [bar] | MSE [bar²] "
        "| dead-zone crossing [ms] | overshoot [%] | delay [ms] |\n"
        "|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    rows = "".join(
        f"| {e.event} | {e.t_start_s:.3f} | {e.t_end_s:.3f} | {_fmt(e.peak_p_ref_bar, '.2f')} "
        f"| {_fmt(e.mse_bar2, '.4g')} | {_fmt(e.dead_zone_crossing_ms, '.1f')} "
        f"| {_fmt(e.overshoot_pct, '.1f')} | {_fmt(e.delay_ms, '.1f')} |\n"
        for e in events
    )
    return "## Braking events\n\n" + (header + rows if events else "No braking event.\n")


def _parameter_change_text(change: Mapping[str, Any]) -> tuple[float, str]:
    missing = [key for key in _PARAMETER_CHANGE_KEYS if key not in change]
    if missing:
        raise ValueError(f"parameter change {dict(change)!r} lacks the keys {missing}")
    t_s = float(change["t_s"])
    if not math.isfinite(t_s):
        raise ValueError(f"parameter change {dict(change)!r}: t_s={t_s} must be finite")
    return t_s, f"parameter {change['name']}: {change['old']!r} -> {change['new']!r}"


def _send_text_log(
    rec: rr.RecordingStream, entries: Iterable[tuple[float, str]], *, level: str
) -> None:
    entries = sorted(entries, key=lambda entry: entry[0])
    if not entries:
        return
    rec.send_columns(
        EVENTS_ENTITY,
        indexes=[rr.TimeColumn(TIMELINE, duration=[t for t, _ in entries])],
        columns=rr.TextLog.columns(
            text=[text for _, text in entries], level=[level] * len(entries)
        ),
    )


def _check_run(
    telemetry: Telemetry,
    lap: int | None,
    parameter_changes: Sequence[Mapping[str, Any]] | None,
) -> int | None:
    """Reject bad inputs before anything is sent; the lap number, checked."""
    if not np.isfinite(telemetry["t_s"]).all():
        raise ValueError("telemetry column t_s contains non-finite times")
    for change in parameter_changes or ():
        _parameter_change_text(change)
    return None if lap is None else check_lap(lap)


def _send_events(
    rec: rr.RecordingStream,
    events: Sequence[BrakingEvent],
    parameter_changes: Sequence[Mapping[str, Any]] | None,
    t_s: np.ndarray,
    fault_mask: np.ndarray,
) -> None:
    """The ``/events`` log (braking events, parameter changes, the faults of the
    ``fault`` column ``fault_mask`` at ``t_s``) and the KPI table."""
    changes = [_parameter_change_text(change) for change in parameter_changes or ()]
    _send_text_log(rec, ((e.t_start_s, _event_text(e)) for e in events), level="INFO")
    _send_text_log(rec, changes, level="WARN")
    faults = fault_intervals(t_s, fault_mask)
    _send_text_log(rec, ((f["t_start_s"], _fault_text(f)) for f in faults), level="ERROR")
    rec.log(
        KPI_ENTITY,
        rr.TextDocument(_kpi_markdown(events), media_type=rr.MediaType.MARKDOWN),
        static=True,
    )


def _fault_text(fault: Mapping[str, Any]) -> str:
    end = "still active at the end" if fault["active_at_end"] else f"until {fault['t_end_s']:.3f} s"
    return f"fault {fault['fault']} reported at {fault['t_start_s']:.3f} s, {end}"


def _fault_changes(t_s: np.ndarray, fault_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ticks of a ``fault`` column where it changes, with its first and last tick:
    all :func:`bbw.core.supervisor.fault_intervals` needs to find the same intervals."""
    keep = np.ones(len(t_s), dtype=bool)
    keep[1:-1] = fault_mask[1:-1] != fault_mask[:-2]
    return t_s[keep], fault_mask[keep]


def log_run(
    rec: rr.RecordingStream,
    telemetry: Telemetry,
    events: list[BrakingEvent],
    *,
    lap: int | None = None,
    parameter_changes: Sequence[Mapping[str, Any]] | None = None,
) -> None:
    """Send a whole run to ``rec`` in columns (one ``send_columns`` call per entity).

    Parameters
    ----------
    rec : rerun.RecordingStream
        The session's stream, already attached to its sink(s).
    telemetry : Telemetry
        The run, one row per pressure-loop tick; ``t_s`` (seconds from session start)
        becomes the ``sim_time`` timeline.
    events : list of BrakingEvent
        Braking events of the run: one ``/events`` text-log entry each at
        ``t_start_s`` with its KPIs, and the static KPI table at ``/events/kpis``.
    lap : int, optional
        Lap number. When given, pressure and position are also sent under
        ``/laps/{lap}/`` on the ``lap_time`` timeline, in seconds from the first row.
    parameter_changes : list of dict, optional
        Parameter changes during the run, each with keys ``t_s`` (s), ``name``, ``old``,
        ``new``; sent to ``/events`` as ``WARN`` entries at ``t_s``.

    Raises
    ------
    ValueError
        If ``t_s`` holds a non-finite time, ``lap`` is not a non-negative integer or a
        parameter change lacks a key.
    """
    lap_number = _check_run(telemetry, lap, parameter_changes)
    _log_styles(rec)
    _send_telemetry(rec, telemetry)
    if lap_number is not None:
        _send_lap(rec, telemetry, lap_number)
    _send_events(rec, events, parameter_changes, telemetry["t_s"], telemetry["fault"])


def write_rrd(
    path: str | Path,
    telemetry: Telemetry,
    events: list[BrakingEvent],
    *,
    session_id: str,
    lap: int | None = None,
    parameter_changes: Sequence[Mapping[str, Any]] | None = None,
) -> None:
    """Write a whole run to an ``.rrd`` file, with the default blueprint embedded.

    Parameters
    ----------
    path : str or Path
        Output file; overwritten if it exists.
    telemetry, events, lap, parameter_changes
        As for :func:`log_run`.
    session_id : str
        Recording id of the file (the session id).

    Raises
    ------
    ValueError
        As for :func:`log_run`, or if ``session_id`` is empty.
    """
    if not session_id:
        raise ValueError(f"session_id={session_id!r} must be a non-empty string")
    lap_number = _check_run(telemetry, lap, parameter_changes)  # before creating the file
    blueprint = build_blueprint(laps=() if lap_number is None else (lap_number,))
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=session_id)
    rec.save(path, default_blueprint=blueprint)
    try:
        log_run(rec, telemetry, events, lap=lap, parameter_changes=parameter_changes)
        rec.flush()
    finally:
        rec.disconnect()


class Columns(Protocol):
    """Telemetry columns by name: a :class:`~bbw.core.telemetry.Telemetry`, or the
    ``columns`` of a telemetry file read back."""

    def __getitem__(self, name: str, /) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class LapSeries:
    """One lap (or session) of an overlay recording.

    Parameters
    ----------
    lap : int
        Number of the lap in the recording (its entity path ``/laps/{lap}``).
    label : str
        What the legend calls it: the lap file or the session name.
    telemetry : Columns
        Its run, one row per pressure-loop tick (``t_s`` and the lap series' columns).
    events : list of dict
        Its braking-event rows (``bbw.BrakingEvent`` fields, with ``corner`` and
        ``distance_m`` when known).
    distance_m : ndarray or None
        Distance from the start line at each telemetry row (m), None if not placed.
    """

    lap: int
    label: str
    telemetry: Columns
    events: list[dict[str, Any]]
    distance_m: np.ndarray | None = None


def _cell(value: Any, spec: str) -> str:
    if isinstance(value, int | float) and not isinstance(value, bool):
        return _fmt(float(value), spec)
    return "-" if value is None else str(value)


def log_laps(rec: rr.RecordingStream, laps: Sequence[LapSeries]) -> None:
    """Send laps under ``/laps/{lap}/`` on ``lap_time`` (and ``lap_distance`` for those
    placed on their track), one ``/events`` entry per braking event and one KPI table
    with a row per lap and event."""
    rows = ["| lap | event | corner | at [m] | peak p_ref [bar] | MSE [bar²] | delay [ms] |",
            "|---|---:|---|---:|---:|---:|---:|"]
    for series in laps:
        lap = check_lap(series.lap)
        _send_lap(rec, series.telemetry, lap, label=series.label, distance_m=series.distance_m)
        texts = [
            f"{series.label}: braking event {e['event']}"
            + (f" at {e['corner']}" if e.get("corner") else "")
            + f", peak p_ref {_cell(e.get('peak_p_ref_bar'), '.2f')} bar,"
            f" MSE {_cell(e.get('mse_bar2'), '.4g')} bar²,"
            f" delay {_cell(e.get('delay_ms'), '.1f')} ms"
            for e in series.events
        ]
        if texts:
            t_s = [float(e["t_start_s"]) - float(series.telemetry["t_s"][0]) for e in series.events]
            indexes = [rr.TimeColumn(LAP_TIMELINE, duration=t_s)]
            where = [e.get("distance_m") for e in series.events]
            placed = [round(d) for d in where if isinstance(d, int | float)]
            if len(placed) == len(where):
                indexes.append(rr.TimeColumn(LAP_DISTANCE_TIMELINE, sequence=placed))
            rec.send_columns(EVENTS_ENTITY, indexes=indexes,
                             columns=rr.TextLog.columns(text=texts, level=["INFO"] * len(texts)))
        rows += [
            f"| {series.label} | {e['event']} | {e.get('corner') or '-'} "
            f"| {_cell(e.get('distance_m'), '.0f')} | {_cell(e.get('peak_p_ref_bar'), '.2f')} "
            f"| {_cell(e.get('mse_bar2'), '.4f')} | {_cell(e.get('delay_ms'), '.1f')} |"
            for e in series.events
        ]
    rec.log(KPI_ENTITY, rr.TextDocument("\n".join(rows), media_type="text/markdown"),
            static=True)


def write_laps_rrd(
    path: str | Path | None,
    laps: Sequence[LapSeries],
    *,
    session_id: str,
    url: str | None = None,
) -> None:
    """Write laps (or sessions) overlaid to an ``.rrd`` file and/or stream them to a
    viewer at ``url``, with a blueprint that opens on the overlay: on ``lap_distance``
    when every lap is placed on its track, else on ``lap_time``."""
    if not session_id:
        raise ValueError(f"session_id={session_id!r} must be a non-empty string")
    if path is None and url is None:
        raise ValueError("write_laps_rrd needs a path or a url")
    if not laps:
        raise ValueError("write_laps_rrd needs at least one lap")
    by_distance = all(series.distance_m is not None for series in laps)
    blueprint = build_blueprint(
        laps=[series.lap for series in laps], session=False, by_distance=by_distance
    )
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=session_id)
    if url is not None:
        sinks = [rr.GrpcSink(url)] + ([] if path is None else [rr.FileSink(str(path))])
        rec.set_sinks(*sinks, default_blueprint=blueprint)
    elif path is not None:
        rec.save(path, default_blueprint=blueprint)
    try:
        log_laps(rec, laps)
        rec.flush()
    finally:
        rec.disconnect()


# --------------------------------------------------------------------------- live


class LiveRecording:
    """A live session streamed chunk by chunk to a running Rerun gRPC server.

    Parameters
    ----------
    session_id : str
        Recording id (the session id).
    url : str
        gRPC proxy of the viewer, e.g. ``"rerun+http://127.0.0.1:9876/proxy"``.
    rrd_path : str or Path, optional
        Also write the stream, blueprint included, to this ``.rrd`` file (a second sink
        of the same stream; the footer is written at :meth:`close`).
    flush_timeout_s : float, optional
        How long :meth:`close` waits for buffered data to reach the viewer, in seconds.

    Notes
    -----
    A reachable viewer costs nothing to connect to. An unreachable one raises no error
    here: rerun-sdk 0.41 waits about 5 s in the constructor, then buffers, and
    :meth:`close` raises ``RuntimeError`` once the flush times out (after
    ``flush_timeout_s`` plus about 5 s more while the SDK gives up on the connection;
    the stream is closed and the file sink, if any, finished all the same). Usable as a
    context manager.
    """

    def __init__(
        self,
        *,
        session_id: str,
        url: str,
        rrd_path: str | Path | None = None,
        flush_timeout_s: float = 10.0,
    ) -> None:
        if not session_id:
            raise ValueError(f"session_id={session_id!r} must be a non-empty string")
        if not url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            raise ValueError(
                f"url={url!r} must start with rerun://, rerun+http:// or rerun+https://"
            )
        if not (flush_timeout_s > 0):
            raise ValueError(f"flush_timeout_s={flush_timeout_s} must be positive")
        self.session_id = session_id
        self.url = url
        self.rrd_path = None if rrd_path is None else Path(rrd_path)
        self._flush_timeout_s = float(flush_timeout_s)
        self._closed = False
        # the fault column where it changes, so far (for the fault log at send_events)
        self._fault_t_s = np.zeros(0)
        self._fault_mask = np.zeros(0)
        self._rec = rr.RecordingStream(APPLICATION_ID, recording_id=session_id)
        if self.rrd_path is None:
            self._rec.connect_grpc(url)
        else:
            self._rec.set_sinks(rr.GrpcSink(url), rr.FileSink(self.rrd_path))
        self._rec.send_blueprint(build_blueprint(), make_active=True, make_default=True)
        _log_styles(self._rec)

    @property
    def recording(self) -> rr.RecordingStream:
        """The underlying stream (for anything not covered here)."""
        return self._rec

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"live recording {self.session_id!r} is closed")

    def send_chunk(self, telemetry_chunk: Telemetry) -> None:
        """Send the next rows of the session (one ``send_columns`` call per entity).

        Parameters
        ----------
        telemetry_chunk : Telemetry
            Consecutive rows; ``t_s`` is seconds from session start.
        """
        self._check_open()
        _send_telemetry(self._rec, telemetry_chunk)
        self._fault_t_s, self._fault_mask = _fault_changes(
            np.concatenate([self._fault_t_s, telemetry_chunk["t_s"]]),
            np.concatenate([self._fault_mask, telemetry_chunk["fault"]]),
        )

    def mark(self, t_s: float, text: str, *, level: str = "INFO") -> None:
        """Add an ``/events`` text-log entry at ``t_s`` (seconds from session start)."""
        self._check_open()
        if not math.isfinite(t_s):
            raise ValueError(f"t_s={t_s} must be finite")
        _send_text_log(self._rec, [(float(t_s), text)], level=level)

    def send_events(
        self,
        events: list[BrakingEvent],
        *,
        parameter_changes: Sequence[Mapping[str, Any]] | None = None,
    ) -> None:
        """Send braking events, parameter changes and the faults reported in the chunks
        sent so far, as :func:`log_run` does."""
        self._check_open()
        _send_events(self._rec, events, parameter_changes, self._fault_t_s, self._fault_mask)

    def close(self) -> None:
        """Flush to the viewer (and file) and close the stream; idempotent.

        Raises
        ------
        RuntimeError
            If the viewer could not be reached within ``flush_timeout_s``.
        """
        if self._closed:
            return
        self._closed = True
        try:
            self._rec.flush(timeout_sec=self._flush_timeout_s)
        finally:
            self._rec.disconnect()

    def __enter__(self) -> LiveRecording:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
