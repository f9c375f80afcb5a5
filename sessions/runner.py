"""Run a scenario or a logged lever reference through the closed loop.

:func:`run_scenario` and :func:`run_reference` run to the end in one kernel call;
:class:`ChunkedRun` advances chunk by chunk so that a caller (a live session) can pace
it, stream each chunk and change parameters between chunks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, TypedDict

import numpy as np

from bbw.core.metrics import braking_events
from bbw.core.params import Params, flatten, with_overrides
from bbw.core.simulation import PRESSURE_RATE_HZ, Inputs, Simulation
from bbw.core.supervisor import FaultInterval, fault_intervals, fault_label
from bbw.core.telemetry import BrakingEvent, Telemetry
from bbw.sessions.scenarios import get_scenario

__all__ = [
    "ChunkedRun",
    "ParameterChange",
    "RunDocument",
    "SessionResult",
    "run_reference",
    "run_scenario",
    "summary_kpis",
]


class ParameterChange(TypedDict):
    """One parameter changed during a run (``/bbw/parameter_changes``, docs/design.md §4.4)."""

    t_s: float
    name: str
    old: Any
    new: Any


class RunDocument(TypedDict):
    """The ``--json`` document of ``bbw run`` (docs/design.md §4.6): KPIs (units in the
    keys), one row per braking event (``bbw.BrakingEvent``), the fault intervals
    (``bbw.FaultEvent``) and the parameter changes."""

    scenario: str
    kpis: dict[str, Any]
    events: list[dict[str, Any]]
    faults: list[FaultInterval]
    parameter_changes: list[ParameterChange]


@dataclass
class SessionResult:
    """What a finished run produced.

    Attributes
    ----------
    scenario : str
        Scenario name, or ``"replay:<source>"`` for a logged reference.
    params : Params
        The parameter tree the run started with.
    telemetry : Telemetry
        One row per pressure-loop tick.
    events : list of BrakingEvent
        Per-braking-event KPIs.
    kpis : dict
        Whole-run and scenario-specific figures (units in the keys).
    parameter_changes : list of ParameterChange
        One for each change made during the run.
    """

    scenario: str
    params: Params
    telemetry: Telemetry
    events: list[BrakingEvent]
    kpis: dict[str, Any]
    parameter_changes: list[ParameterChange] = field(default_factory=list)

    def as_json(self) -> RunDocument:
        """The ``--json`` document of ``bbw run`` (docs/design.md §4.6), with ``faults``: the
        intervals the supervisor reported a fault (``bbw.FaultEvent``, issue 6)."""
        return {
            "scenario": self.scenario,
            "kpis": self.kpis,
            "events": [dict(e.as_dict()) for e in self.events],
            "faults": fault_intervals(self.telemetry["t_s"], self.telemetry["fault"]),
            "parameter_changes": self.parameter_changes,
        }


def summary_kpis(telemetry: Telemetry, events: list[BrakingEvent]) -> dict[str, Any]:
    """Whole-run figures: pressure error over the events and the worst event KPIs."""
    in_event = telemetry.event_index >= 0
    err = telemetry["p_ref_bar"] - telemetry["p_bar"]
    crossing = [e.dead_zone_crossing_ms for e in events if np.isfinite(e.dead_zone_crossing_ms)]
    return {
        "duration_s": float(len(telemetry) / PRESSURE_RATE_HZ),
        "braking_events": len(events),
        "mse_bar2": float(np.mean(err[in_event] ** 2)) if in_event.any() else 0.0,
        "max_overshoot_pct": max((e.overshoot_pct for e in events), default=0.0),
        "mean_delay_ms": float(np.mean([e.delay_ms for e in events])) if events else 0.0,
        "max_dead_zone_crossing_ms": max(crossing, default=float("nan")),
        "max_abs_current_a": float(np.max(np.abs(telemetry["i_a"]))),
        "current_saturated_pct": float(100 * np.mean(telemetry["current_saturated"])),
        "faults": fault_label(int(np.bitwise_or.reduce(telemetry["fault"].astype(np.int64)))),
    }


def _finish(
    name: str,
    params: Params,
    telemetry: Telemetry,
    inputs: Inputs,
    changes: list[ParameterChange],
) -> SessionResult:
    events = braking_events(telemetry)
    kpis = summary_kpis(telemetry, events)
    if not name.startswith("replay:"):
        if len(telemetry) == len(inputs):
            kpis.update(get_scenario(name).kpis(telemetry, inputs))
        else:  # stopped early: the scenario's windows were not all simulated
            kpis["scenario_kpis"] = (
                f"not computed: the run stopped at {len(telemetry) / PRESSURE_RATE_HZ:g} s"
                f" of {inputs.duration_s:g} s"
            )
    return SessionResult(name, params, telemetry, events, kpis, changes)


class ChunkedRun:
    """A run advanced chunk by chunk, with parameter changes between chunks.

    Parameters
    ----------
    name : str
        Scenario name or ``"replay:<source>"``.
    params : Params
        Parameters the run starts with.
    inputs : Inputs
        Per-tick inputs.
    """

    def __init__(self, name: str, params: Params, inputs: Inputs) -> None:
        self.name = name
        self.start_params = params
        self.inputs = inputs
        self._sim = Simulation(params, inputs)
        self._parts: list[Telemetry] = []
        self.parameter_changes: list[ParameterChange] = []

    @classmethod
    def for_scenario(cls, name: str, overrides: dict[str, Any] | None = None) -> ChunkedRun:
        """Prepare scenario ``name`` with dotted-name ``overrides``."""
        scenario = get_scenario(name)
        params, inputs = scenario.build(with_overrides(Params(), overrides or {}))
        return cls(name, params, inputs)

    @classmethod
    def for_reference(
        cls, p_ref_bar: np.ndarray, *, source: str, overrides: dict[str, Any] | None = None
    ) -> ChunkedRun:
        """Prepare a lever reference sampled at the pressure-loop rate (200 Hz), named
        ``"replay:<source>"``, from rest with the defaults and dotted-name ``overrides``."""
        params = with_overrides(Params(), overrides or {})
        return cls(f"replay:{source}", params, Inputs(np.asarray(p_ref_bar, dtype=float)))

    @property
    def done(self) -> bool:
        """True once the whole input has been simulated."""
        return self._sim.done

    @property
    def t_s(self) -> float:
        """Simulated time so far, s."""
        return self._sim.tick / PRESSURE_RATE_HZ

    @property
    def params(self) -> Params:
        """Parameters in force now."""
        return self._sim.params

    def step(self, n_ticks: int) -> Telemetry:
        """Advance up to ``n_ticks`` pressure-loop ticks; returns their telemetry."""
        chunk = self._sim.step(n_ticks)
        self._parts.append(chunk)
        return chunk

    def set_parameters(self, overrides: dict[str, Any]) -> list[ParameterChange]:
        """Apply dotted-name changes from the next pressure-loop tick on.

        Returns the change records ``{"t_s", "name", "old", "new"}``; raises
        :class:`bbw.core.errors.ParameterError` (and changes nothing) on a bad name or value.
        """
        new = with_overrides(self._sim.params, overrides)
        old_flat, new_flat = flatten(self._sim.params), flatten(new)
        self._sim.set_params(new)
        records = [
            ParameterChange(t_s=self.t_s, name=k, old=old_flat[k], new=new_flat[k])
            for k in overrides
        ]
        self.parameter_changes.extend(records)
        return records

    def finish(self) -> SessionResult:
        """Telemetry, events and KPIs of everything simulated so far."""
        telemetry = Telemetry.concatenate(self._parts)
        return _finish(self.name, self.start_params, telemetry, self.inputs, self.parameter_changes)


def run_scenario(name: str, overrides: dict[str, Any] | None = None) -> SessionResult:
    """Run built-in scenario ``name`` to the end."""
    run = ChunkedRun.for_scenario(name, overrides)
    run.step(len(run.inputs))
    return run.finish()


def run_reference(
    p_ref_bar: np.ndarray, *, source: str, overrides: dict[str, Any] | None = None
) -> SessionResult:
    """Run a lever reference already sampled at the pressure-loop rate (200 Hz)."""
    run = ChunkedRun.for_reference(p_ref_bar, source=source, overrides=overrides)
    run.step(len(run.inputs))
    return run.finish()
