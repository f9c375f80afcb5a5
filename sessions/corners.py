"""Braking events by distance and corner, and the per-corner table across laps.

A lap is placed on its track by distance: from the lever file's own ``distance_m`` (when
the reader gives one), else from the speed profile of the track its ``bbw.lap`` metadata
names (:func:`bbw.sessions.circuit.speed_profile`), stretched to the lap's time. The
corners are the track's braking zones, named by the corner each one brakes for, so they
follow from the geometry of any track file. :func:`annotate_events` gives every braking
event of a replay ``distance_m`` and ``corner`` at its start; :func:`corner_table` puts
the laps side by side, corner by corner, against a reference lap.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, TypedDict

import numpy as np

from bbw.sessions.circuit import SpeedProfile, TrackError, load_track, speed_profile
from bbw.sessions.errors import SessionsError
from bbw.sessions.lapgen import profile_at

__all__ = [
    "CORNER_KPIS",
    "ANTICIPATION_S",
    "LAP_TIME_SPREAD",
    "ZONE_LEAD_FRACTION",
    "CornerError",
    "CornerRow",
    "CornerTable",
    "CornerTableJson",
    "CornerZone",
    "LapPlacement",
    "annotate_events",
    "corner_table",
    "place_lap",
    "reference_label",
]

#: Event KPIs the corner table can compare; for each, larger is worse.
CORNER_KPIS = ("mse_bar2", "delay_ms", "overshoot_pct", "dead_zone_crossing_ms")
#: How far a whole lap's time may be from the track model's (a fraction) for the lap's
#: span to stand for its lap time: riders of one class lap within a few per cent.
LAP_TIME_SPREAD = 0.15
#: How long before the start of a braking zone (s, at the zone's entry speed) a rider may
#: already touch the lever for it ...
ANTICIPATION_S = 1.0
#: ... or how far, as a fraction of the zone's length, if that is more: a rider braking at
#: 80 % of the grip-limit deceleration (the softest :class:`bbw.sessions.lapgen.Rider`)
#: needs 1.25 times the zone, and the ramps and the hand's spread come on top (0.45 seen
#: over 20-lap stints of every rider on both tracks). Earlier than both: no corner.
ZONE_LEAD_FRACTION = 0.75


class CornerError(SessionsError, ValueError):
    """A reference lap or KPI the corner table cannot use."""


class _LeverLike(Protocol):
    """What :func:`place_lap` reads of a :class:`bbw.sessions.io.lever.LeverReference`."""

    @property
    def t_s(self) -> np.ndarray: ...

    @property
    def metadata(self) -> dict[str, str]: ...


@dataclass(frozen=True)
class CornerZone:
    """Where the rider brakes for one corner.

    Parameters
    ----------
    corner : str
        Label of the corner (``"T1 Faro"``).
    s_start_m, s_end_m : float
        Start and end of the braking zone, m from the start line.
    v_entry_mps : float
        Speed at the start of the zone, m/s.
    """

    corner: str
    s_start_m: float
    s_end_m: float
    v_entry_mps: float


@dataclass(frozen=True, eq=False)
class LapPlacement:
    """A lap on its track: distance at each sample time and the corners.

    Parameters
    ----------
    t_s, distance_m : ndarray
        Sample times (s) and distance from the start line (m) at them.
    zones : tuple of CornerZone
        The track's braking zones in lap order; empty when the track is unknown.
    lap_length_m : float or None
        Lap length, m (None when the track is unknown).
    """

    t_s: np.ndarray
    distance_m: np.ndarray
    zones: tuple[CornerZone, ...]
    lap_length_m: float | None

    def distance_at(self, t_s: float) -> float:
        """Distance from the start line at ``t_s`` s, m."""
        return float(np.interp(t_s, self.t_s, self.distance_m))

    def distance_m_at(self, t_s: np.ndarray) -> np.ndarray:
        """Distance from the start line at each of ``t_s`` (s), m; held past the ends."""
        return np.interp(np.asarray(t_s, dtype=float), self.t_s, self.distance_m)

    def corner_at(self, distance_m: float) -> str | None:
        """The corner whose braking zone ``distance_m`` lies in, or lies at most
        :data:`ANTICIPATION_S` of travel or :data:`ZONE_LEAD_FRACTION` of the zone before
        (the nearest such zone ahead); None if none."""
        best: tuple[float, str] | None = None
        for zone in self.zones:
            if zone.s_start_m <= distance_m <= zone.s_end_m:
                return zone.corner
            ahead_m = zone.s_start_m - distance_m
            if self.lap_length_m is not None and ahead_m < 0:
                ahead_m += self.lap_length_m  # the zone comes round on the next lap
            lead_m = max(zone.v_entry_mps * ANTICIPATION_S,
                         ZONE_LEAD_FRACTION * (zone.s_end_m - zone.s_start_m))
            if 0 < ahead_m <= lead_m and (
                best is None or ahead_m < best[0]
            ):
                best = (ahead_m, zone.corner)
        return None if best is None else best[1]


@dataclass(frozen=True, eq=False)
class _TrackModel:
    zones: tuple[CornerZone, ...]
    profile: SpeedProfile
    length_m: float


def _track_model(name: str) -> _TrackModel | None:
    try:
        track = load_track(name)
        profile = speed_profile(track)
    except TrackError:
        return None
    zones = tuple(
        CornerZone(z.corner, z.s_start_m, z.s_end_m, z.v_entry_mps) for z in profile.zones
    )
    return _TrackModel(zones, profile, track.length_m)


def place_lap(ref: _LeverLike) -> LapPlacement | None:
    """Place a lever reference on its track; None when neither the file gives a distance
    nor its metadata names a known track.

    The distance is the reference's own ``distance_m`` when it has that attribute (and
    it is not None), else the track's profile with its time stretched to the lap's
    (``lap_time_s`` of the metadata, else the span of the samples plus one period).
    Only a whole lap is placed that way: samples from 0 s spanning the lap time, which
    is within :data:`LAP_TIME_SPREAD` of the model's; a part of a lap is not.
    """
    t_s = np.asarray(ref.t_s, dtype=float)
    own = getattr(ref, "distance_m", None)
    model = _track_model(ref.metadata["track"]) if "track" in ref.metadata else None
    zones, length_m = ((), None) if model is None else (model.zones, model.length_m)
    if own is not None:
        return LapPlacement(t_s, np.asarray(own, dtype=float), zones, length_m)
    if model is None:
        return None
    span_s = float(t_s[-1] + np.median(np.diff(t_s)))
    try:
        lap_time_s = float(ref.metadata["lap_time_s"])
    except (KeyError, ValueError):
        lap_time_s = span_s
    if not (math.isfinite(lap_time_s) and lap_time_s > 0):
        return None
    whole = (abs(span_s / lap_time_s - 1.0) <= LAP_TIME_SPREAD
             and abs(lap_time_s / model.profile.lap_time_s - 1.0) <= LAP_TIME_SPREAD)
    if t_s[0] != 0.0 or not whole:
        return None  # not a whole lap from the line: it cannot be stretched onto the track
    distance_m, _ = profile_at(model.profile, t_s, lap_time_s)
    return LapPlacement(t_s, distance_m, zones, length_m)


def annotate_events(events: Sequence[dict[str, Any]], placement: LapPlacement | None) -> None:
    """Give each event row ``distance_m`` and ``corner`` at its ``t_start_s`` (None for
    both when the lap cannot be placed; ``corner`` None outside every braking zone)."""
    for row in events:
        if placement is None:
            row["distance_m"], row["corner"] = None, None
            continue
        distance_m = placement.distance_at(float(row["t_start_s"]))
        row["distance_m"] = round(distance_m, 1)
        row["corner"] = placement.corner_at(distance_m)


# --- the table ------------------------------------------------------------------------


class CornerRowJson(TypedDict):
    """One corner of :class:`CornerTableJson`."""

    corner: str
    distance_m: float | None
    laps: int
    mean: float | None
    worst: float | None
    worst_lap: str | None
    reference: float | None
    per_lap: dict[str, float | None]
    delta: dict[str, float | None]


class CornerTableJson(TypedDict):
    """:meth:`CornerTable.as_json`: the per-corner table at a JSON boundary."""

    kpi: str
    reference_lap: str | None
    laps: list[str]
    corners: list[CornerRowJson]


@dataclass(frozen=True)
class CornerRow:
    """One corner across the laps.

    Parameters
    ----------
    corner : str
        Corner label.
    distance_m : float or None
        Mean distance of the events' start, m.
    per_lap : dict of str to float or None
        Lap label -> the KPI at this corner (the worst of its events there), None if the
        lap has no event there.
    reference : float or None
        The reference lap's value.
    """

    corner: str
    distance_m: float | None
    per_lap: dict[str, float | None]
    reference: float | None

    @property
    def values(self) -> list[tuple[float, str]]:
        """The finite values with their lap."""
        return [(v, lap) for lap, v in self.per_lap.items() if v is not None]

    @property
    def mean(self) -> float | None:
        """Mean over the laps with a value."""
        vals = self.values
        return float(np.mean([v for v, _ in vals])) if vals else None

    @property
    def worst(self) -> tuple[float, str] | None:
        """Largest value and its lap."""
        return max(self.values, default=None)

    def delta(self, lap: str) -> float | None:
        """``lap``'s value minus the reference's (positive is worse)."""
        value = self.per_lap.get(lap)
        return None if value is None or self.reference is None else value - self.reference


@dataclass(frozen=True)
class CornerTable:
    """The laps side by side, corner by corner, for one KPI.

    Parameters
    ----------
    kpi : str
        One of :data:`CORNER_KPIS`.
    reference_lap : str or None
        Label of the reference lap (None if no lap ran).
    laps : tuple of str
        Lap labels in input order.
    rows : tuple of CornerRow
        Corners in lap order (by mean distance).
    """

    kpi: str
    reference_lap: str | None
    laps: tuple[str, ...]
    rows: tuple[CornerRow, ...]

    def as_json(self) -> CornerTableJson:
        """The table as JSON-ready data."""
        corners = []
        for row in self.rows:
            worst = row.worst
            corners.append(CornerRowJson(
                corner=row.corner, distance_m=row.distance_m, laps=len(row.values),
                mean=row.mean, worst=None if worst is None else worst[0],
                worst_lap=None if worst is None else worst[1], reference=row.reference,
                per_lap=dict(row.per_lap), delta={lap: row.delta(lap) for lap in self.laps},
            ))
        return CornerTableJson(
            kpi=self.kpi, reference_lap=self.reference_lap, laps=list(self.laps),
            corners=corners,
        )


def _finite(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def reference_label(laps: Sequence[str], reference: str | int | None) -> str | None:
    """The label of the reference lap among ``laps``: ``reference`` as a label (with or
    without its suffix) or a 0-based index, the first lap when None (None if no laps);
    :class:`CornerError` naming the problem otherwise."""
    if not laps:
        return None
    if reference is None:
        return laps[0]
    if isinstance(reference, int) or str(reference).isdigit():
        k = int(reference)
        if not 0 <= k < len(laps):
            raise CornerError(f"reference lap {k} is out of range: {len(laps)} laps ran (0-based)")
        return laps[k]
    matches = [lap for lap in laps if lap == reference or lap.rsplit(".", 1)[0] == reference]
    if len(matches) != 1:
        shown = ", ".join(laps[:5]) + (", ..." if len(laps) > 5 else "")
        raise CornerError(f"reference lap {reference!r} is not one of the laps ({shown})")
    return matches[0]


def corner_table(
    laps: Sequence[tuple[str, Sequence[Mapping[str, Any]]]],
    *,
    kpi: str = "mse_bar2",
    reference: str | int | None = None,
) -> CornerTable:
    """The per-corner table of annotated laps (:func:`annotate_events`).

    Parameters
    ----------
    laps : sequence of (label, events)
        Each lap's label (its file name) and its event rows with ``corner``.
    kpi : str
        The event KPI compared, one of :data:`CORNER_KPIS`.
    reference : str or int, optional
        The reference lap: its label (with or without the suffix) or its 0-based index;
        the first lap by default.

    Raises
    ------
    CornerError
        For an unknown KPI or reference lap.
    """
    if kpi not in CORNER_KPIS:
        raise CornerError(f"kpi={kpi!r} must be one of {', '.join(CORNER_KPIS)}")
    labels = [label for label, _ in laps]
    ref_label = reference_label(labels, reference)
    values: dict[str, dict[str, float | None]] = {}
    where: dict[str, list[float]] = {}
    for label, events in laps:
        for event in events:
            corner = event.get("corner")
            if not corner:
                continue
            per_lap = values.setdefault(str(corner), dict.fromkeys(labels))
            value = _finite(event.get(kpi))
            if value is not None:
                old = per_lap[label]
                per_lap[label] = value if old is None else max(old, value)
            distance_m = _finite(event.get("distance_m"))
            if distance_m is not None:
                where.setdefault(str(corner), []).append(distance_m)
    rows = [
        CornerRow(
            corner, round(float(np.mean(where[corner])), 1) if corner in where else None,
            per_lap, None if ref_label is None else per_lap[ref_label],
        )
        for corner, per_lap in values.items()
    ]
    rows.sort(key=lambda r: math.inf if r.distance_m is None else r.distance_m)
    return CornerTable(kpi, ref_label, tuple(labels), tuple(rows))
