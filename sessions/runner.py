"""Run a scenario or a logged lever reference through the closed loop.

:func:`run_scenario` and :func:`run_reference` run to the end in one kernel call;
:class:`ChunkedRun` advances chunk by chunk so that a caller (a live session) can pace
it, stream each chunk and change parameters between chunks. :class:`StreamingRun` does
the same without keeping the telemetry: its KPIs, braking events and fault intervals
are computed chunk by chunk (from a buffer of the braking event in progress), so a run
of any length (``bbw run stint --mcap``) holds only one chunk and the inputs of about
a lap (:class:`bbw.core.simulation.InputStream`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields
from typing import Any, TypedDict

import numpy as np

from bbw.core.metrics import braking_events
from bbw.core.params import Params, flatten, with_overrides
from bbw.core.simulation import PRESSURE_RATE_HZ, Inputs, InputSource, Simulation
from bbw.core.supervisor import FaultInterval, fault_intervals, fault_label
from bbw.core.telemetry import COLUMN_INDEX, BrakingEvent, Telemetry
from bbw.sessions.scenarios import Scenario, get_scenario
from bbw.sessions.version import package_version

__all__ = [
    "STREAM_CHUNK_TICKS",
    "ChunkedRun",
    "ParameterChange",
    "RunDocument",
    "SessionResult",
    "StreamedResult",
    "StreamingRun",
    "run_reference",
    "run_scenario",
    "stream_to_mcap",
    "summary_kpis",
]

#: Ticks a :class:`StreamingRun` advances per kernel call (10 s simulated).
STREAM_CHUNK_TICKS = 2000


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
    in_event = np.flatnonzero(telemetry["event"] >= 0)
    err = telemetry["p_ref_bar"][in_event] - telemetry["p_bar"][in_event]
    crossing = [e.dead_zone_crossing_ms for e in events if np.isfinite(e.dead_zone_crossing_ms)]
    return {
        "duration_s": float(len(telemetry) / PRESSURE_RATE_HZ),
        "braking_events": len(events),
        "mse_bar2": float(np.mean(err**2)) if len(in_event) else 0.0,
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
    inputs: InputSource,
    changes: list[ParameterChange],
) -> SessionResult:
    events = braking_events(telemetry)
    kpis = summary_kpis(telemetry, events)
    if not name.startswith("replay:"):
        if len(telemetry) == len(inputs):
            kpis.update(_scenario_kpis(get_scenario(name), telemetry, inputs))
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
    inputs : Inputs or InputStream
        Per-tick inputs.
    """

    def __init__(self, name: str, params: Params, inputs: InputSource) -> None:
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


# --- streaming: constant memory -------------------------------------------------------

_EVENT = COLUMN_INDEX["event"]


@dataclass
class StreamedResult:
    """What a :class:`StreamingRun` keeps of a finished run: everything but the telemetry.

    Attributes are those of :class:`SessionResult` without ``telemetry``, and ``faults``:
    the fault intervals (``bbw.FaultEvent``).
    """

    scenario: str
    params: Params
    events: list[BrakingEvent]
    kpis: dict[str, Any]
    faults: list[FaultInterval]
    parameter_changes: list[ParameterChange] = field(default_factory=list)

    def as_json(self) -> RunDocument:
        """The ``--json`` document of ``bbw run`` (as :meth:`SessionResult.as_json`)."""
        return {
            "scenario": self.scenario,
            "kpis": self.kpis,
            "events": [dict(e.as_dict()) for e in self.events],
            "faults": self.faults,
            "parameter_changes": self.parameter_changes,
        }


class _RunningKpis:
    """:func:`summary_kpis` and the events and faults, fed one chunk at a time.

    Braking events are computed by :func:`bbw.core.metrics.braking_events` on the ticks
    of the events completed in a chunk, after the run's first two ticks (marked outside
    any event): that function takes the tick period from its first two ticks, and so
    sees exactly the period it sees on the whole run. Only the ticks of the event still
    in progress are kept between chunks; faults keep the ticks where the mask changes.
    """

    def __init__(self) -> None:
        self.ticks = 0
        self.head = np.empty((0, len(COLUMN_INDEX)))
        self.open_rows = np.empty((0, len(COLUMN_INDEX)))
        self.events: list[BrakingEvent] = []
        self.sq_error_bar2 = 0.0
        self.event_ticks = 0
        self.max_abs_i_a = 0.0
        self.saturated_ticks = 0
        self.fault_mask = 0
        self.fault_t_s: list[float] = []
        self.fault_masks: list[int] = []
        self.last_t_s = 0.0
        self.last_mask = 0

    def add(self, chunk: Telemetry) -> None:
        if len(chunk) == 0:
            return
        data = chunk.data
        if len(self.head) < 2:
            self.head = np.concatenate([self.head, data[: 2 - len(self.head)]])
            self.head[:, _EVENT] = -1.0
        in_event = data[:, _EVENT] >= 0
        err = chunk["p_ref_bar"][in_event] - chunk["p_bar"][in_event]
        self.sq_error_bar2 += float(np.sum(err**2))
        self.event_ticks += int(in_event.sum())
        self.max_abs_i_a = max(self.max_abs_i_a, float(np.max(np.abs(chunk["i_a"]))))
        self.saturated_ticks += int(np.count_nonzero(chunk["current_saturated"]))
        masks = chunk["fault"].astype(np.int64)
        self.fault_mask |= int(np.bitwise_or.reduce(masks))
        previous = np.concatenate([[self.last_mask if self.ticks else -1], masks[:-1]])
        changed = np.flatnonzero(masks != previous)
        self.fault_t_s.extend(chunk["t_s"][changed].tolist())
        self.fault_masks.extend(masks[changed].tolist())
        self.last_t_s, self.last_mask = float(chunk["t_s"][-1]), int(masks[-1])
        self.ticks += len(chunk)
        rows = np.concatenate([self.open_rows, data[in_event]])
        open_event = rows[-1, _EVENT] if len(rows) and in_event[-1] else None
        done = rows[:, _EVENT] != open_event if open_event is not None else np.ones(len(rows), bool)
        self._events_of(rows[done])
        self.open_rows = rows[~done]

    def _events_of(self, rows: np.ndarray) -> None:
        if len(rows) and self.ticks >= 2:
            self.events.extend(braking_events(Telemetry(np.concatenate([self.head, rows]))))

    def finish(self) -> tuple[list[BrakingEvent], dict[str, Any], list[FaultInterval]]:
        self._events_of(self.open_rows)
        self.open_rows = self.open_rows[:0]
        events = self.events
        crossing = [e.dead_zone_crossing_ms for e in events if np.isfinite(e.dead_zone_crossing_ms)]
        kpis = {
            "duration_s": float(self.ticks / PRESSURE_RATE_HZ),
            "braking_events": len(events),
            "mse_bar2": self.sq_error_bar2 / self.event_ticks if self.event_ticks else 0.0,
            "max_overshoot_pct": max((e.overshoot_pct for e in events), default=0.0),
            "mean_delay_ms": float(np.mean([e.delay_ms for e in events])) if events else 0.0,
            "max_dead_zone_crossing_ms": max(crossing, default=float("nan")),
            "max_abs_current_a": self.max_abs_i_a,
            "current_saturated_pct": 100.0 * self.saturated_ticks / max(self.ticks, 1),
            "faults": fault_label(self.fault_mask),
        }
        t_s = np.array([*self.fault_t_s, self.last_t_s])
        masks = np.array([*self.fault_masks, self.last_mask])
        return events, kpis, fault_intervals(t_s, masks) if self.ticks else []


def _has_whole_run_kpis(scenario: Scenario) -> bool:
    """Whether the scenario computes KPIs of its own from the whole telemetry."""
    default = next(f for f in fields(Scenario) if f.name == "kpis").default
    return scenario.kpis is not default


def _scenario_kpis(scenario: Scenario, telemetry: Telemetry, inputs: InputSource) -> dict[str, Any]:
    """The scenario's own KPIs of a whole run (none without such KPIs: a stint's inputs,
    streamed, are not built again for them)."""
    if not _has_whole_run_kpis(scenario):
        return {}
    return scenario.kpis(telemetry, inputs.window(0, len(inputs)))


class StreamingRun:
    """A scenario run chunk by chunk that keeps no telemetry (see the module docstring).

    Each :meth:`step` returns its chunk for the caller to write (e.g. to a
    :class:`bbw.sessions.io.telemetry_mcap.SessionMcapWriter`) and drop. A scenario
    with KPIs of its own over the whole run (``step``, ``sweep``, ``ramp``, the
    ``fault-*``: runs of seconds) keeps its telemetry for them.

    Parameters
    ----------
    name : str
        Scenario name.
    overrides : dict, optional
        Dotted-name parameter overrides.
    """

    def __init__(self, name: str, overrides: dict[str, Any] | None = None) -> None:
        self.name = name
        self._scenario = get_scenario(name)
        self.start_params, self.inputs = self._scenario.build(
            with_overrides(Params(), overrides or {})
        )
        self._sim = Simulation(self.start_params, self.inputs)
        self._kpis = _RunningKpis()
        self._parts: list[Telemetry] | None = [] if _has_whole_run_kpis(self._scenario) else None

    @property
    def done(self) -> bool:
        """True once the whole input has been simulated."""
        return self._sim.done

    def step(self, n_ticks: int = STREAM_CHUNK_TICKS) -> Telemetry:
        """Advance up to ``n_ticks`` pressure-loop ticks; returns their telemetry."""
        chunk = self._sim.step(n_ticks)
        self._kpis.add(chunk)
        if self._parts is not None:
            self._parts.append(chunk)
        return chunk

    def finish(self) -> StreamedResult:
        """KPIs, events and faults of everything simulated so far."""
        events, kpis, faults = self._kpis.finish()
        if self._parts is not None:
            telemetry = Telemetry.concatenate(self._parts)
            if len(telemetry) == len(self.inputs):
                kpis.update(_scenario_kpis(self._scenario, telemetry, self.inputs))
        return StreamedResult(self.name, self.start_params, events, kpis, faults)


def stream_to_mcap(
    name: str, overrides: dict[str, Any] | None, path: str | os.PathLike[str]
) -> StreamedResult:
    """Run scenario ``name`` and write its telemetry MCAP (docs/design.md §4.4) chunk by
    chunk as the kernel advances: memory stays that of one chunk and its inputs."""
    from bbw.sessions.io.telemetry_mcap import SessionMcapWriter

    run = StreamingRun(name, overrides)
    with SessionMcapWriter(
        path, scenario=name, params=flatten(run.start_params), version=package_version()
    ) as out:
        while not run.done:
            out.add_telemetry(run.step())
        result = run.finish()
        out.finish(result.events, result.faults, result.parameter_changes)
    return result
