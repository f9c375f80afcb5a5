"""Per-tick telemetry of a closed-loop run and the per-braking-event records.

The simulation kernel writes one row per pressure-loop tick (200 Hz) into a float
array whose columns are listed in :data:`COLUMNS`; :class:`Telemetry` gives named,
unit-carrying access to it. Zones are stored as integer codes (:data:`ZONE_NAMES`).

:data:`FIELDS` is the one table of the telemetry fields: the column order and
indices the kernel writes, the ``bbw.Telemetry`` JSON schema and file encoding
(:mod:`bbw.sessions.io.message_schemas`, :mod:`bbw.sessions.io.telemetry_mcap`) and
the Rerun series (:mod:`bbw.sessions.io.rerun_output`) are derived from it. A new
field is one :class:`TelemetryField` row here plus the code that computes it.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

__all__ = [
    "COLUMNS",
    "COLUMN_INDEX",
    "FIELDS",
    "ZONE_DEAD",
    "ZONE_NAMES",
    "ZONE_OPERATIVE",
    "BrakingEvent",
    "FieldKind",
    "RerunSeries",
    "SeriesRole",
    "Telemetry",
    "TelemetryField",
]

ZONE_DEAD = 0
ZONE_OPERATIVE = 1
#: Zone code -> the name used in files and APIs.
ZONE_NAMES: dict[int, str] = {ZONE_DEAD: "dead_zone", ZONE_OPERATIVE: "operative_zone"}


class FieldKind(StrEnum):
    """How a column (always float64 in the array) is typed in files.

    ``number``: a JSON number (float64 when read); ``index``: a JSON integer (int64);
    ``zone``: a zone code written as its name (:data:`ZONE_NAMES`); ``faults``: a mask
    of :data:`bbw.core.supervisor.FAULT_BITS` written as its label (``"none"``,
    ``"pressure_sensor+map_change"``...).
    """

    NUMBER = "number"
    INDEX = "index"
    ZONE = "zone"
    FAULTS = "faults"


class SeriesRole(StrEnum):
    """The look of a Rerun series: what the line shows (colour and width follow)."""

    REFERENCE = "reference"
    MEASURED = "measured"
    ESTIMATE = "estimate"
    TRUTH = "truth"
    STATE = "state"  # a discrete state drawn as steps


@dataclass(frozen=True)
class RerunSeries:
    """The Rerun entity of a telemetry field (docs/design.md §4.8).

    Attributes
    ----------
    entity : str
        Entity path of the scalar series.
    legend : str
        Legend name with its unit.
    view : str
        Title of the time-series view that shows it (views in table order).
    role : SeriesRole
        What the line shows: sets its colour and width.
    """

    entity: str
    legend: str
    view: str
    role: SeriesRole


@dataclass(frozen=True)
class TelemetryField:
    """One column of the telemetry array and, unless ``in_file`` is false, one field
    of the ``bbw.Telemetry`` message.

    Attributes
    ----------
    name : str
        Column and JSON key, unit in the name.
    unit : str
        Unit as written in the schema's description (``-`` for none).
    description : str
        What it is; ``{faults}`` stands for the list of fault names.
    kind : FieldKind
        The type in files (and how it is encoded and decoded).
    nullable : bool
        JSON ``null`` is allowed (NaN, e.g. the plant truth of real data).
    optional : bool
        Added after the first files: not required when read; a file without it reads
        it as NaN (numbers) or ``"none"`` (faults).
    in_file : bool
        False for a column of the kernel's only (not in files or schemas).
    rerun : RerunSeries or None
        Its Rerun series, if any.
    """

    name: str
    unit: str
    description: str
    kind: FieldKind = FieldKind.NUMBER
    nullable: bool = True
    optional: bool = False
    in_file: bool = True
    rerun: RerunSeries | None = None


def _series(entity: str, legend: str, view: str, role: SeriesRole) -> RerunSeries:
    return RerunSeries(entity, legend, view, role)


_P, _X, _I = "pressure [bar]", "position [mm]", "current [A]"
_A, _B = "estimate a [bar/mm²]", "estimate b [bar/mm]"
_REF, _MEAS = SeriesRole.REFERENCE, SeriesRole.MEASURED
_EST, _TRUE = SeriesRole.ESTIMATE, SeriesRole.TRUTH
_ZONE_LEGEND = (
    f"zone ({ZONE_DEAD} = {ZONE_NAMES[ZONE_DEAD]}, {ZONE_OPERATIVE} = {ZONE_NAMES[ZONE_OPERATIVE]})"
)

#: The telemetry fields, in column (and file) order.
FIELDS: tuple[TelemetryField, ...] = (
    TelemetryField("t_s", "s", "time from session start", nullable=False),
    TelemetryField(
        "p_ref_bar", "bar", "brake pressure requested by the lever",
        rerun=_series("/pressure/reference", "p_ref [bar]", _P, _REF),
    ),
    TelemetryField(
        "p_bar", "bar", "caliper pressure",
        rerun=_series("/pressure/measured", "p [bar]", _P, _MEAS),
    ),
    TelemetryField(
        "x_ref_mm", "mm", "piston position reference",
        rerun=_series("/position/reference", "x_ref [mm]", _X, _REF),
    ),
    TelemetryField(
        "x_mm", "mm", "piston position",
        rerun=_series("/position/measured", "x [mm]", _X, _MEAS),
    ),
    TelemetryField(
        "i_ref_a", "A", "motor current command",
        rerun=_series("/current/reference", "i_ref [A]", _I, _REF),
    ),
    TelemetryField(
        "i_a", "A", "motor current",
        rerun=_series("/current/measured", "i [A]", _I, _MEAS),
    ),
    TelemetryField(
        "zone", "-", "supervisor (FSM) zone", kind=FieldKind.ZONE, nullable=False,
        rerun=_series("/zone", _ZONE_LEGEND, "FSM zone", SeriesRole.STATE),
    ),
    TelemetryField(
        "a_hat_bar_per_mm2", "bar/mm^2",
        "estimated quadratic coefficient a of the pressure map",
        rerun=_series("/estimates/a", "a_hat [bar/mm²]", _A, _EST),
    ),
    TelemetryField(
        "b_hat_bar_per_mm", "bar/mm", "estimated linear coefficient b of the pressure map",
        rerun=_series("/estimates/b", "b_hat [bar/mm]", _B, _EST),
    ),
    TelemetryField(
        "a_true_bar_per_mm2", "bar/mm^2", "plant a, null for real data",
        rerun=_series("/estimates/a_true", "a_true [bar/mm²]", _A, _TRUE),
    ),
    TelemetryField(
        "b_true_bar_per_mm", "bar/mm", "plant b, null for real data",
        rerun=_series("/estimates/b_true", "b_true [bar/mm]", _B, _TRUE),
    ),
    TelemetryField(
        "event", "-", "braking-event index from 0, -1 between events",
        kind=FieldKind.INDEX, nullable=False,
    ),
    TelemetryField(
        "current_saturated", "-", "1.0 where the current command hit its limit in the tick",
        in_file=False,
    ),
    TelemetryField("p_true_bar", "bar", "plant pressure, null for real data", optional=True),
    TelemetryField(
        "force_residual_bar", "bar",
        "low-passed pressure reading minus the pressure the force balance infers",
        optional=True,
    ),
    TelemetryField(
        "fault", "-", "faults the supervisor reports: {faults}",
        kind=FieldKind.FAULTS, nullable=False, optional=True,
    ),
    TelemetryField(
        "fault_injected", "-", "faults the simulation injects: {faults}; null for real data",
        kind=FieldKind.FAULTS, optional=True,
    ),
)

#: Column names of the telemetry array, in order. Units are in the names.
COLUMNS: tuple[str, ...] = tuple(f.name for f in FIELDS)
#: Column name -> its index in the telemetry array (the kernel writes by these).
COLUMN_INDEX: dict[str, int] = {name: k for k, name in enumerate(COLUMNS)}


@dataclass(frozen=True)
class Telemetry:
    """Telemetry of one run: one row per pressure-loop tick.

    Parameters
    ----------
    data : ndarray, shape (n_ticks, len(COLUMNS))
        Values in the units named by :data:`COLUMNS`. ``zone`` holds
        :data:`ZONE_DEAD` or :data:`ZONE_OPERATIVE`; ``event`` is the braking-event
        index from 0, or -1 between events; ``current_saturated`` is 1.0 where the
        current command hit its limit during the tick. ``p_true_bar`` is the plant's
        pressure (``p_bar`` is what the controller accepted from the sensor),
        ``force_residual_bar`` the supervisor's low-passed reading minus the pressure it
        infers from the force balance (motor current and piston motion);
        ``fault`` and ``fault_injected`` are masks of :data:`bbw.core.supervisor.FAULT_BITS`
        (detected, and injected by the simulation).
    """

    data: np.ndarray

    def __post_init__(self) -> None:
        if self.data.ndim != 2 or self.data.shape[1] != len(COLUMNS):
            raise ValueError(
                f"telemetry data has shape {self.data.shape}; expected (n, {len(COLUMNS)})"
            )

    def __len__(self) -> int:
        return int(self.data.shape[0])

    def __getitem__(self, name: str) -> np.ndarray:
        """Column ``name`` as a 1-D view (units as in the name)."""
        return self.data[:, COLUMN_INDEX[name]]

    @property
    def zone_names(self) -> list[str]:
        """The ``zone`` column as the strings of the file contract."""
        return [ZONE_NAMES[int(z)] for z in self["zone"]]

    @property
    def event_index(self) -> np.ndarray:
        """The ``event`` column as integers."""
        return self["event"].astype(np.int64)

    def columns(self) -> dict[str, np.ndarray]:
        """All columns as a name -> 1-D array mapping."""
        return {name: self.data[:, k] for k, name in enumerate(COLUMNS)}

    @classmethod
    def concatenate(cls, parts: list[Telemetry]) -> Telemetry:
        """Join consecutive chunks of one run."""
        if not parts:
            return cls(np.empty((0, len(COLUMNS))))
        if len(parts) == 1:
            return parts[0]
        return cls(np.concatenate([p.data for p in parts], axis=0))


@dataclass(frozen=True)
class BrakingEvent:
    """KPIs of one braking event (from a DEAD ZONE -> OPERATIVE ZONE transition to the
    return to DEAD ZONE).

    Attributes
    ----------
    event : int
        Index of the event from 0.
    t_start_s, t_end_s : float
        Start (lever request) and end (release) of the event, seconds from session start.
    peak_p_ref_bar : float
        Highest pressure requested during the event.
    mse_bar2 : float
        Mean squared pressure error over the event, eq. (31) of the paper.
    dead_zone_crossing_ms : float
        Time from the request until the measured pressure first reaches 0.5 bar
        (NaN if it never does).
    overshoot_pct : float
        Largest excess of the measured pressure over the peak reference, in per cent
        of the peak reference (0 if none).
    delay_ms : float
        Time shift of the measured pressure behind the reference that minimises their
        squared difference over the event.
    """

    event: int
    t_start_s: float
    t_end_s: float
    peak_p_ref_bar: float
    mse_bar2: float
    dead_zone_crossing_ms: float
    overshoot_pct: float
    delay_ms: float

    def as_dict(self) -> dict[str, float | int]:
        """The record as a plain dict (the ``bbw.BrakingEvent`` message)."""
        return {
            "event": self.event,
            "t_start_s": self.t_start_s,
            "t_end_s": self.t_end_s,
            "peak_p_ref_bar": self.peak_p_ref_bar,
            "mse_bar2": self.mse_bar2,
            "dead_zone_crossing_ms": self.dead_zone_crossing_ms,
            "overshoot_pct": self.overshoot_pct,
            "delay_ms": self.delay_ms,
        }
