"""Per-tick telemetry of a closed-loop run and the per-braking-event records.

The simulation kernel writes one row per pressure-loop tick (200 Hz) into a float
array whose columns are listed in :data:`COLUMNS`; :class:`Telemetry` gives named,
unit-carrying access to it. Zones are stored as integer codes (:data:`ZONE_NAMES`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "COLUMNS",
    "ZONE_DEAD",
    "ZONE_NAMES",
    "ZONE_OPERATIVE",
    "BrakingEvent",
    "Telemetry",
]

#: Column names of the telemetry array, in order. Units are in the names.
COLUMNS: tuple[str, ...] = (
    "t_s",
    "p_ref_bar",
    "p_bar",
    "x_ref_mm",
    "x_mm",
    "i_ref_a",
    "i_a",
    "zone",
    "a_hat_bar_per_mm2",
    "b_hat_bar_per_mm",
    "a_true_bar_per_mm2",
    "b_true_bar_per_mm",
    "event",
    "current_saturated",
    "p_true_bar",
    "force_residual_bar",
    "fault",
    "fault_injected",
)
COLUMN_INDEX: dict[str, int] = {name: k for k, name in enumerate(COLUMNS)}

ZONE_DEAD = 0
ZONE_OPERATIVE = 1
#: Zone code -> the name used in files and APIs.
ZONE_NAMES: dict[int, str] = {ZONE_DEAD: "dead_zone", ZONE_OPERATIVE: "operative_zone"}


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
        return self.data.shape[0]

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
