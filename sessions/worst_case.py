"""The worst case of the racing figures over an uncertainty set (``bbw analyze
robustness --uncertainty U``, issue 11).

Every plant of :func:`bbw.sessions.uncertainty.campaign_plants` runs ``step``, ``sweep``
and ``knock-off``, one job per run through :mod:`bbw.sessions.batch`.
:func:`worst_case_task` runs in the worker and keeps only the figures of the run,
measured on the plant's pressure ``p_true_bar`` (what the caliper gets):

- ``step``: the steps of the reference, found in the telemetry (every jump of
  ``p_ref_bar``; each lasts until the next): the 5 -> 10 bar step's 10-90 % rise and
  overshoot, the 0 -> 10 bar step from rest's time to 0.5 bar and overshoot (the first
  contact), and the plant's own time-optimal limits of both
  (:func:`bbw.core.analysis.time_optimal.time_optimal_step`);
- ``sweep``: bandwidth and resonant peak of ``p_ref -> p_true`` measured only where the
  coherence is above 0.8 (:meth:`bbw.core.metrics.FrequencyResponse.coherent`);
- ``knock-off``: the excess of every braking event's highest pressure over its peak
  reference, per cent of that peak.

:data:`FIGURES` is the table of what is reported, with its target; :func:`worst_rows`
gives the worst plant of each, :func:`markdown_table` the README table.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bbw.core.analysis.time_optimal import time_optimal_step
from bbw.core.metrics import ABOVE_BAND, NO_COHERENT_BANDWIDTH, step_metrics
from bbw.core.params import Params
from bbw.core.supervisor import FAULT_MAP, fault_names
from bbw.core.telemetry import Telemetry
from bbw.sessions.batch import LapJob, LapOutcome
from bbw.sessions.boundedness import detected_faults, map_change_detected
from bbw.sessions.robustness import condensed_run
from bbw.sessions.runner import run_scenario
from bbw.sessions.scenarios import sweep_response

__all__ = [
    "FIGURES",
    "SCENARIOS",
    "Figure",
    "WorstRow",
    "extract_figures",
    "fault_plants",
    "map_change_plants",
    "knock_off_figures",
    "markdown_table",
    "merge_runs",
    "no_coherent_counts",
    "reference_steps",
    "run_figures",
    "step_figures",
    "sweep_figures",
    "worst_case_task",
    "worst_rows",
]

#: The scenarios every plant runs.
SCENARIOS: tuple[str, ...] = ("step", "sweep", "knock-off")
#: The play up to which the sweep must meet the tight targets, mm.
TIGHT_PLAY_MM = 0.02


# --- figures of one run ---------------------------------------------------------------


def reference_steps(t_s: np.ndarray, p_ref_bar: np.ndarray
                    ) -> list[tuple[float, float, float, float]]:
    """Every jump of the reference: ``(t_step_s, t_end_s, p0_bar, p1_bar)``, each lasting
    until the next jump (or the end of the record)."""
    jumps = np.flatnonzero(np.abs(np.diff(p_ref_bar)) > 1e-9) + 1
    ends = [*jumps[1:], len(t_s) - 1]
    return [(float(t_s[k]), float(t_s[e]), float(p_ref_bar[k - 1]), float(p_ref_bar[k]))
            for k, e in zip(jumps, ends, strict=True)]


def step_figures(tel: Telemetry, params: Params) -> dict[str, float]:
    """Figures of a ``step`` run (module docstring) and the plant's time-optimal limits."""
    t, p = tel["t_s"], tel["p_true_bar"]
    out: dict[str, float] = {}
    for t0, t1, p0, p1 in reference_steps(t, tel["p_ref_bar"]):
        if p1 <= p0:
            continue
        m = step_metrics(t, p, t_step_s=t0, t_end_s=t1, p0_bar=p0, p1_bar=p1)
        if p0 == 0.0:
            out["reach_0_5_bar_ms"] = m.reach_ms
            out["first_contact_overshoot_pct"] = m.overshoot_pct
            out["optimal_reach_ms"] = time_optimal_step(params, p0, p1).reach_ms
        else:
            out["rise_5_10_ms"], out["overshoot_5_10_pct"] = m.rise_ms, m.overshoot_pct
            out["optimal_rise_ms"] = time_optimal_step(params, p0, p1).rise_ms
    out["rise_ratio"] = out["rise_5_10_ms"] / out["optimal_rise_ms"]
    out["reach_ratio"] = out["reach_0_5_bar_ms"] / out["optimal_reach_ms"]
    return out


def sweep_figures(tel: Telemetry, params: Params) -> dict[str, float]:
    """Coherence-gated bandwidth and peak of a ``sweep`` run. A response coherent over
    the whole band that never drops 3 dB counts as the band's top (a lower bound)."""
    coherent = sweep_response(tel, column="p_true_bar").coherent()
    bandwidth = coherent.bandwidth_hz
    if coherent.status == ABOVE_BAND:
        bandwidth = coherent.coherent_to_hz
    return {"bandwidth_hz": bandwidth, "peak_db": coherent.peak_db,
            "coherent_to_hz": coherent.coherent_to_hz,
            "no_coherent_bandwidth": float(coherent.status == NO_COHERENT_BANDWIDTH)}


def knock_off_figures(tel: Telemetry, params: Params) -> dict[str, float]:
    """Excess of every event of a ``knock-off`` run over its peak reference, per cent:
    the first event's (a first contact), the largest of the later ones, the largest."""
    ev, p, p_ref = tel.event_index, tel["p_true_bar"], tel["p_ref_bar"]
    excess = [100 * (float(p[ev == k].max()) / float(p_ref[ev == k].max()) - 1)
              for k in np.unique(ev[ev >= 0])]
    return {"knock_off_first_overshoot_pct": max(excess[0], 0.0),
            "later_overshoot_pct": max(max(excess[1:]), 0.0),
            "knock_off_excess_pct": max(max(excess), 0.0)}


_EXTRACTORS: dict[str, Callable[[Telemetry, Params], dict[str, float]]] = {
    "step": step_figures, "sweep": sweep_figures, "knock-off": knock_off_figures,
}


def extract_figures(scenario: str, tel: Telemetry, params: Params) -> dict[str, float]:
    """The figures of one run of ``scenario`` (one of :data:`SCENARIOS`)."""
    return _EXTRACTORS[scenario](tel, params)


def run_figures(scenario: str, overrides: Mapping[str, Any] | None = None) -> dict[str, float]:
    """Run ``scenario`` (one of :data:`SCENARIOS`) in this process on the tree with
    ``overrides`` and return its figures, as the campaign measures them (for tests at
    one plant of the set)."""
    result = run_scenario(scenario, dict(overrides or {}))
    return extract_figures(scenario, result.telemetry, result.params)


def worst_case_task(job: LapJob) -> LapOutcome:
    """:func:`bbw.sessions.batch.run_job` condensed in the worker: adds
    ``result_json["worst_case"] = {"figures": ..., "faults_detected": mask,
    "map_change_detected": bool, "play_mm": ...}`` and drops the telemetry. A map change
    flagged only while the plant's map really changed (the knock-off:
    :func:`bbw.sessions.boundedness.map_change_detected`) is a detection, not a fault of a
    healthy plant: it leaves the mask and sets ``map_change_detected``. A failed run
    comes back as is."""

    def condense(tel: Telemetry, params: Params) -> dict[str, Any]:
        faults = detected_faults(tel)
        detected = map_change_detected(tel, params.supervisor.hold_s)
        return {
            "figures": extract_figures(str(job.scenario), tel, params),
            "faults_detected": faults & ~FAULT_MAP if detected else faults,
            "map_change_detected": detected,
            "play_mm": params.plant.hysteresis_mm,
        }

    return condensed_run(job, "worst_case", condense)


# --- the table ------------------------------------------------------------------------


@dataclass(frozen=True)
class Figure:
    """One line of the worst-case table.

    Attributes
    ----------
    key : str
        The figure's name in the runs' figures.
    scenario : str
        The scenario whose run measures it.
    label : str
    unit : str
    worst : str
        ``"max"`` (larger is worse) or ``"min"``.
    target : float or None
        The bound (``<=`` for ``max``, ``>=`` for ``min``); None: reported for scale.
    play : str
        Which plants count: ``"all"``, ``"tight"`` (play <= :data:`TIGHT_PLAY_MM`) or
        ``"wide"`` (more play).
    """

    key: str
    scenario: str
    label: str
    unit: str
    worst: str
    target: float | None
    play: str = "all"

    def applies(self, play_mm: float) -> bool:
        if self.play == "tight":
            return play_mm <= TIGHT_PLAY_MM + 1e-12
        if self.play == "wide":
            return play_mm > TIGHT_PLAY_MM + 1e-12
        return True

    def target_text(self) -> str:
        if self.target is None:
            return "(for scale)"
        return f"{'≤' if self.worst == 'max' else '≥'} {self.target:g} {self.unit}".rstrip()

    def met(self, value: float) -> bool:
        """Does the worst ``value`` meet the target (NaN never does)?"""
        if self.target is None or not math.isfinite(value):
            return self.target is None
        return value <= self.target if self.worst == "max" else value >= self.target


#: What the table reports, in order (issue 11, docs/design.md §3.1).
FIGURES: tuple[Figure, ...] = (
    Figure("rise_5_10_ms", "step", "5→10 bar rise, 10–90 %", "ms", "max", 40.0),
    Figure("rise_ratio", "step", "5→10 bar rise / the plant's time-optimal rise", "", "max",
           1.4),
    Figure("overshoot_5_10_pct", "step", "5→10 bar overshoot", "%", "max", 3.0),
    Figure("reach_0_5_bar_ms", "step", "from rest: 0.5 bar reached", "ms", "max", 75.0),
    Figure("first_contact_overshoot_pct", "step", "from rest: first-contact overshoot (step)",
           "%", "max", 10.0),
    Figure("knock_off_first_overshoot_pct", "knock-off", "first event of knock-off: overshoot",
           "%", "max", 10.0),
    Figure("later_overshoot_pct", "knock-off",
           "later events (knock-off and the one after): overshoot", "%", "max", 5.0),
    Figure("knock_off_excess_pct", "knock-off", "knock-off: any event over its peak reference",
           "%", "max", 5.0),
    Figure("bandwidth_hz", "sweep", "sweep bandwidth, play ≤ 0.02 mm (coherence ≥ 0.8)", "Hz",
           "min", 15.0, "tight"),
    Figure("peak_db", "sweep", "sweep resonant peak, play ≤ 0.02 mm", "dB", "max", 2.0,
           "tight"),
    Figure("bandwidth_hz", "sweep", "sweep bandwidth, play 0.02–0.05 mm (coherence ≥ 0.8)",
           "Hz", "min", 10.0, "wide"),
    Figure("peak_db", "sweep", "sweep resonant peak, play 0.02–0.05 mm", "dB", "max", 6.0,
           "wide"),
    Figure("optimal_rise_ms", "step", "time-optimal 5→10 bar rise (bang-bang)", "ms", "max",
           None),
    Figure("optimal_reach_ms", "step", "time-optimal 0.5 bar from rest (bang-bang)", "ms",
           "max", None),
)


@dataclass(frozen=True)
class WorstRow:
    """The worst plant of one :class:`Figure`.

    Attributes
    ----------
    figure : Figure
    value : float
        The worst value (NaN: a plant never reached it, or had no coherent bandwidth).
    plant : int or None
        Its plant (None without plants).
    nominal : float
        The nominal plant's value (NaN if it never reached it).
    nominal_applies : bool
        The figure applies to the nominal plant (its play).
    plants : int
        Plants the figure applies to.
    missed : int
        Of those, how many miss the target.
    best : float
        The best value over those plants (the range, for scale).
    """

    figure: Figure
    value: float
    plant: int | None
    nominal: float
    nominal_applies: bool
    plants: int
    missed: int
    best: float

    @property
    def met(self) -> bool:
        return self.figure.met(self.value)


def worst_rows(figures: Mapping[int, Mapping[str, float]], play_mm: Mapping[int, float],
               *, nominal: int = 0) -> list[WorstRow]:
    """The worst plant of every figure of :data:`FIGURES`.

    Parameters
    ----------
    figures : mapping
        Plant index -> its figures (all scenarios merged).
    play_mm : mapping
        Plant index -> its play, mm.
    nominal : int
        Index of the nominal plant.
    """
    rows = []
    for fig in FIGURES:
        values = {k: float(f.get(fig.key, math.nan)) for k, f in figures.items()
                  if fig.applies(play_mm[k])}
        if not values:
            rows.append(WorstRow(fig, math.nan, None, math.nan, False, 0, 0, math.nan))
            continue
        sign = 1.0 if fig.worst == "max" else -1.0
        badness = {k: sign * v if math.isfinite(v) else math.inf for k, v in values.items()}
        worst = max(badness, key=badness.__getitem__)
        finite = [v for v in values.values() if math.isfinite(v)]
        best = (min(finite) if fig.worst == "max" else max(finite)) if finite else math.nan
        missed = sum(not fig.met(v) for v in values.values())
        rows.append(WorstRow(fig, values[worst], worst, values.get(nominal, math.nan),
                             nominal in values, len(values), missed, best))
    return rows


def _num(value: float, unit: str, *, no_value: str = "never") -> str:
    if not math.isfinite(value):
        return no_value
    return f"{value:.3g} {unit}".rstrip() if abs(value) < 1000 else f"{value:.0f} {unit}"


def markdown_table(rows: Sequence[WorstRow], describe: Callable[[int], str]) -> str:
    """The README table: figure, target, worst over the set (and its plant), nominal,
    how many plants miss, met. ``describe(plant)`` names a plant."""
    lines = ["| figure | target | worst over the set | worst plant | nominal | plants missing |"
             " met |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        f = r.figure
        no_value = "no coherent bandwidth" if f.key in ("bandwidth_hz", "peak_db") else "never"
        worst = _num(r.value, f.unit, no_value=no_value)
        if f.target is None and math.isfinite(r.best):
            worst = f"{_num(r.best, f.unit)} – {worst}"
        missed = "-" if f.target is None else f"{r.missed} of {r.plants}"
        met = "-" if f.target is None else ("yes" if r.met else "**no**")
        plant = "-" if r.plant is None else describe(r.plant)
        nominal = _num(r.nominal, f.unit, no_value=no_value) if r.nominal_applies else "-"
        lines.append(f"| {f.label} | {f.target_text()} | {worst} | {plant} | {nominal} | "
                     f"{missed} | {met} |")
    return "\n".join(lines)


def fault_plants(masks: Mapping[int, int]) -> dict[str, list[int]]:
    """Per fault name, the plants on which the supervisor reported it (in order)."""
    out: dict[str, list[int]] = {}
    for index in sorted(masks):
        for name in fault_names(masks[index]):
            out.setdefault(name, []).append(index)
    return out


def map_change_plants(records: Sequence[tuple[int, Mapping[str, Any]]]) -> list[int]:
    """The plants on which the supervisor flagged a real change of the plant's map (a
    knock-off detected), from ``(plant index, result_json["worst_case"])`` pairs."""
    return sorted({index for index, doc in records if doc.get("map_change_detected")})


def no_coherent_counts(figures: Mapping[int, Mapping[str, float]],
                       play_mm: Mapping[int, float]) -> dict[str, int]:
    """Plants whose sweep had no coherent bandwidth, by play (up to and above
    :data:`TIGHT_PLAY_MM`)."""
    out = {f"<= {TIGHT_PLAY_MM:g} mm": 0, f"> {TIGHT_PLAY_MM:g} mm": 0}
    for k, f in figures.items():
        if f.get("no_coherent_bandwidth", 0.0) == 1.0:
            out[f"{'<=' if play_mm[k] <= TIGHT_PLAY_MM + 1e-12 else '>'} {TIGHT_PLAY_MM:g} mm"] += 1
    return out


def merge_runs(records: Sequence[tuple[int, dict[str, Any]]]
               ) -> tuple[dict[int, dict[str, float]], dict[int, float], dict[int, int]]:
    """Per plant, its figures merged over its runs, its play and its fault mask, from
    ``(plant index, result_json["worst_case"])`` pairs."""
    figures: dict[int, dict[str, float]] = {}
    play: dict[int, float] = {}
    faults: dict[int, int] = {}
    for index, doc in records:
        figures.setdefault(index, {}).update(
            {k: math.nan if v is None else float(v) for k, v in doc["figures"].items()})
        play[index] = float(doc["play_mm"])
        faults[index] = faults.get(index, 0) | int(doc["faults_detected"])
    return figures, play, faults
