"""The built-in scenarios (docs/design.md §4.5): lever references, map schedules and the
scenario-specific KPIs.

Each scenario turns the parameter tree into :class:`bbw.core.simulation.Inputs` (one value
per 200 Hz tick; ``stint``: an :class:`bbw.core.simulation.InputStream` built lap by lap as
the run advances) and knows which figures describe its run (:meth:`Scenario.kpis`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from bbw.core.map_drift import StintDrift, dilated_map
from bbw.core.metrics import FrequencyResponse, frequency_response, step_metrics
from bbw.core.params import FAULT_KINDS, Params
from bbw.core.simulation import PRESSURE_RATE_HZ, Inputs, InputSource, InputStream
from bbw.core.telemetry import Telemetry

if TYPE_CHECKING:
    from bbw.sessions.lapgen import LapLever

__all__ = [
    "SCENARIOS", "Scenario", "UnknownScenarioError", "get_scenario", "scenario_names",
    "stint_dilations", "sweep_response",
]

_DT_S = 1.0 / PRESSURE_RATE_HZ


class UnknownScenarioError(KeyError):
    """A scenario name that is not built in."""

    def __init__(self, name: str) -> None:
        self.name = name
        super().__init__(name)

    def __str__(self) -> str:
        return f"unknown scenario {self.name!r}; known: {', '.join(scenario_names())}"


@dataclass(frozen=True)
class Scenario:
    """A named way to drive the closed loop.

    Attributes
    ----------
    name, description : str
    build : callable
        ``build(params) -> (params, inputs)``; may adjust the parameters the scenario
        is defined with (e.g. wrong initial estimates for ``adaptation``).
    kpis : callable
        ``kpis(telemetry, inputs) -> dict`` of scenario-specific figures (of the whole
        inputs: a scenario with such figures builds :class:`Inputs`).
    """

    name: str
    description: str
    build: Callable[[Params], tuple[Params, InputSource]]
    kpis: Callable[[Telemetry, Inputs], dict[str, Any]] = field(default=lambda tel, inp: {})


def _time(duration_s: float) -> np.ndarray:
    return np.arange(int(round(duration_s * PRESSURE_RATE_HZ))) * _DT_S


def _event_windows(p_ref_bar: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges ``[start, stop)`` where the lever is pulled."""
    on = np.concatenate([[False], p_ref_bar > 0, [False]])
    edges = np.flatnonzero(np.diff(on.astype(int)))
    return list(zip(edges[::2], edges[1::2], strict=True))


def _braking_shape(
    t_s: np.ndarray, t0_s: float, *, peak_bar: float, rise_s: float, hold_s: float, release_s: float
) -> np.ndarray:
    """A smooth braking event: raised-cosine rise, hold, linear release."""
    tau = t_s - t0_s
    p = np.zeros_like(t_s)
    rise = (tau >= 0) & (tau < rise_s)
    p[rise] = peak_bar * 0.5 * (1 - np.cos(np.pi * tau[rise] / rise_s))
    hold = (tau >= rise_s) & (tau < rise_s + hold_s)
    p[hold] = peak_bar
    rel = (tau >= rise_s + hold_s) & (tau < rise_s + hold_s + release_s)
    p[rel] = peak_bar * (1 - (tau[rel] - rise_s - hold_s) / release_s)
    return p


# --- step (Fig. 13) -------------------------------------------------------------------

_STEPS = ((0.2, 1.2, 0.0, 10.0), (1.2, 2.2, 10.0, 5.0), (2.2, 3.2, 5.0, 10.0))


def _build_step(params: Params) -> tuple[Params, Inputs]:
    t = _time(3.2)
    p = np.zeros_like(t)
    for t0, _, _, p1 in _STEPS:
        p[t >= t0 - 1e-9] = p1
    return params, Inputs(p)


def _kpis_step(tel: Telemetry, inputs: Inputs) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for t0, t1, p0, p1 in _STEPS:
        m = step_metrics(tel["t_s"], tel["p_bar"], t_step_s=t0, t_end_s=t1, p0_bar=p0, p1_bar=p1)
        key = f"step_{p0:g}_to_{p1:g}_bar"
        out[key] = {
            "rise_ms": m.rise_ms,
            "overshoot_pct": m.overshoot_pct,
            "settling_ms": m.settling_ms,
            "reach_0_5_bar_ms": m.reach_ms,
        }
    return out


# --- sweep ----------------------------------------------------------------------------

_SWEEP_MEAN_BAR = 8.0
_SWEEP_AMPLITUDE_BAR = 0.5
_SWEEP_BAND_HZ = (1.0, 40.0)
_SWEEP_PERIOD_S = 2.0
_SWEEP_START_S = 1.5
# Random-phase realisations, each run for one settling period and two measured ones;
# averaging over realisations averages out the distortion of the play and the map.
_SWEEP_REALISATIONS = 5
_SWEEP_PERIODS_PER_REALISATION = 3


def _multisine(t_s: np.ndarray, seed: int) -> np.ndarray:
    """Flat-spectrum multisine on the harmonics of 1/period in the sweep band, with
    Schroeder-like random phases, scaled to the sweep amplitude."""
    f = np.arange(_SWEEP_BAND_HZ[0], _SWEEP_BAND_HZ[1] + 1e-9, 1.0 / _SWEEP_PERIOD_S)
    phase = np.random.default_rng(seed).uniform(0, 2 * np.pi, f.size)
    u = np.sin(2 * np.pi * np.outer(t_s, f) + phase).sum(axis=1)
    return _SWEEP_AMPLITUDE_BAR * u / np.max(np.abs(u))


def _sweep_block_ticks() -> tuple[int, int, int]:
    period = int(round(_SWEEP_PERIOD_S * PRESSURE_RATE_HZ))
    start = int(round(_SWEEP_START_S * PRESSURE_RATE_HZ))
    return start, period, period * _SWEEP_PERIODS_PER_REALISATION


def _build_sweep(params: Params) -> tuple[Params, Inputs]:
    start, _, block = _sweep_block_ticks()
    t = _time((start + _SWEEP_REALISATIONS * block) / PRESSURE_RATE_HZ)
    p = np.minimum(t / 0.5, 1.0) * _SWEEP_MEAN_BAR
    for r in range(_SWEEP_REALISATIONS):
        k = slice(start + r * block, start + (r + 1) * block)
        p[k] += _multisine(t[k] - t[k][0], params.scenario.seed * 1000 + r)
    return params, Inputs(p)


def sweep_response(tel: Telemetry, *, column: str = "p_bar") -> FrequencyResponse:
    """The closed-loop frequency response ``p_ref -> column`` of a ``sweep`` run, over
    the measured periods of every realisation (the first period of each settles)."""
    start, period, block = _sweep_block_ticks()
    steady = np.concatenate(
        [np.arange(start + r * block + period, start + (r + 1) * block)
         for r in range(_SWEEP_REALISATIONS)]
    )
    return frequency_response(
        tel["p_ref_bar"][steady],
        tel[column][steady],
        fs_hz=PRESSURE_RATE_HZ,
        f_min_hz=_SWEEP_BAND_HZ[0],
        f_max_hz=_SWEEP_BAND_HZ[1],
        segment_s=_SWEEP_PERIOD_S,
        periodic=True,
    )


def _kpis_sweep(tel: Telemetry, inputs: Inputs) -> dict[str, Any]:
    frf = sweep_response(tel)
    coherent = frf.coherent()
    return {
        "bandwidth_hz": frf.bandwidth_hz(),
        "peak_db": frf.peak_db(),
        "coherent_bandwidth_hz": coherent.bandwidth_hz,
        "coherent_peak_db": coherent.peak_db,
        "coherence": coherent.status,
        "a_drift_pct": _final_error_pct(tel, "a"),
        "b_drift_pct": _final_error_pct(tel, "b"),
    }


def _final_error_pct(tel: Telemetry, which: str) -> float:
    hat = "a_hat_bar_per_mm2" if which == "a" else "b_hat_bar_per_mm"
    true = "a_true_bar_per_mm2" if which == "a" else "b_true_bar_per_mm"
    return float(100 * (tel[hat][-1] / tel[true][-1] - 1))


# --- sharp braking (Fig. 11), fine modulation (Fig. 12) --------------------------------


def _build_sharp(params: Params) -> tuple[Params, Inputs]:
    t = _time(4.5)
    p = np.zeros_like(t)
    for k, (peak, rise) in enumerate(((12.0, 0.12), (13.5, 0.10), (11.0, 0.18))):
        p += _braking_shape(t, 0.2 + 1.4 * k, peak_bar=peak, rise_s=rise, hold_s=0.5, release_s=0.5)
    return params, Inputs(p)


def _build_fine(params: Params) -> tuple[Params, Inputs]:
    t = _time(4.0)
    base = _braking_shape(t, 0.2, peak_bar=2.5, rise_s=0.35, hold_s=2.6, release_s=0.6)
    wave = 0.8 * np.sin(2 * np.pi * 1.3 * (t - 0.55)) * ((t > 0.55) & (t < 3.15))
    return params, Inputs(np.maximum(base + wave * (base > 0), 0.0))


# --- adaptation (Fig. 14) ---------------------------------------------------------------

_ADAPTATION_EVENTS = 6
_ADAPTATION_PERIOD_S = 2.0


def _build_adaptation(params: Params) -> tuple[Params, Inputs]:
    """Braking events starting from a* = 0.4 a and b* = 2.5 b."""
    plant = params.plant
    model = dataclasses.replace(
        params.controller.model,
        a_bar_per_mm2=0.4 * plant.a_bar_per_mm2,
        b_bar_per_mm=2.5 * plant.b_bar_per_mm,
    )
    params = dataclasses.replace(
        params, controller=dataclasses.replace(params.controller, model=model)
    )
    t = _time(_ADAPTATION_EVENTS * _ADAPTATION_PERIOD_S + 0.2)
    p = np.zeros_like(t)
    for k in range(_ADAPTATION_EVENTS):
        p += _braking_shape(
            t, 0.2 + _ADAPTATION_PERIOD_S * k, peak_bar=10.0, rise_s=0.15, hold_s=0.6, release_s=0.6
        )
    return params, Inputs(p)


def _kpis_estimates_per_event(tel: Telemetry, inputs: Inputs) -> dict[str, Any]:
    ev = tel.event_index
    out = []
    for idx in np.unique(ev[ev >= 0]):
        last = int(np.flatnonzero(ev == idx)[-1])
        out.append(
            {
                "event": int(idx),
                "a_err_pct": float(
                    100 * (tel["a_hat_bar_per_mm2"][last] / tel["a_true_bar_per_mm2"][last] - 1)
                ),
                "b_err_pct": float(
                    100 * (tel["b_hat_bar_per_mm"][last] / tel["b_true_bar_per_mm"][last] - 1)
                ),
            }
        )
    return {"estimates_at_event_end": out}


# --- knock-off (Figs. 15-16) -------------------------------------------------------------

#: Extra travel the knocked-back pads need (dilation of the map on the position axis).
KNOCK_OFF_DILATION = 1.4


def _build_knock_off(params: Params) -> tuple[Params, Inputs]:
    """A nominal event, a knock-off event (map dilated), then a nominal event again."""
    t = _time(6.2)
    p = np.zeros_like(t)
    for k in range(3):
        p += _braking_shape(t, 0.2 + 2.0 * k, peak_bar=10.0, rise_s=0.15, hold_s=0.6, release_s=0.6)
    dilation = np.ones_like(t)
    (_, _), (k_start, k_stop), _ = _event_windows(p)
    dilation[k_start - 20 : k_stop + 20] = KNOCK_OFF_DILATION
    a, b = dilated_map(params.plant.a_bar_per_mm2, params.plant.b_bar_per_mm, dilation)
    return params, Inputs(p, a_true_bar_per_mm2=a, b_true_bar_per_mm=b)


def _kpis_knock_off(tel: Telemetry, inputs: Inputs) -> dict[str, Any]:
    ev = tel.event_index
    mse = []
    excess = []
    for idx in (1, 2):
        m = ev == idx
        mse.append(float(np.mean((tel["p_ref_bar"][m] - tel["p_bar"][m]) ** 2)))
        peak = tel["p_ref_bar"][m].max()
        excess.append(float(100 * (tel["p_bar"][m].max() / peak - 1)))
    return {
        "knock_off_mse_bar2": mse[0],
        "following_nominal_mse_bar2": mse[1],
        "mse_ratio": mse[0] / mse[1] if mse[1] > 0 else float("inf"),
        "knock_off_peak_excess_pct": excess[0],
    }


# --- ramp (Fig. 2) ------------------------------------------------------------------------


def _build_ramp(params: Params) -> tuple[Params, Inputs]:
    """Open-loop current ramp 0 -> 10 A in 30 s, then 10 -> 0 A in 30 s."""
    t = _time(60.0)
    i = 10.0 * (1 - np.abs(t - 30.0) / 30.0)
    return params, Inputs(np.zeros_like(t), i_open_loop_a=i)


def _kpis_ramp(tel: Telemetry, inputs: Inputs) -> dict[str, Any]:
    p, x = tel["p_bar"], tel["x_mm"]
    n = len(p)
    up, down = slice(0, n // 2), slice(n // 2, n)
    # position of the up and down branches at the same pressures
    levels = np.linspace(2.0, 0.8 * p.max(), 20)
    x_up = np.interp(levels, p[up], x[up])
    x_down = np.interp(levels, p[down][::-1], x[down][::-1])
    return {
        "p_at_max_current_bar": float(p.max()),
        "branch_gap_mm": float(np.mean(x_up - x_down)),
    }


def _build_lap(params: Params) -> tuple[Params, Inputs]:
    (trace,) = _laps(params, laps=1)
    return params, Inputs(_lap_reference_bar(trace))


#: A knock-off: probability per braking event of a stint, travel multiplier, and the ticks
#: it starts before the event and lasts after it.
_KNOCK_OFF_CHANCE = 0.05
_KNOCK_OFF_DILATION = 1.25
_KNOCK_OFF_MARGIN_TICKS = 20


def _build_stint(params: Params) -> tuple[Params, InputStream]:
    """``scenario.laps`` laps with temperature drift, pad wear and random knock-offs,
    generated lap by lap as the run advances (the run holds two laps of inputs)."""
    from bbw.sessions.circuit import load_track
    from bbw.sessions.lapgen import lap_sample_times_s, riders, stint_lap_times_s

    scenario = params.scenario
    lap_times_s = stint_lap_times_s(
        load_track(scenario.track), laps=scenario.laps, rider=riders()[0], seed=scenario.seed
    )
    n_ticks = sum(len(_lap_grid_s(lap_sample_times_s(t, _LAP_RATE_HZ)[-1])) for t in lap_times_s)
    return params, InputStream(n_ticks, lambda: _stint_blocks(params))


def _stint_blocks(params: Params) -> Iterator[Inputs]:
    """The stint's inputs, one lap per block."""
    plant = params.plant
    laps = (_lap_reference_bar(trace) for trace in _laps(params, laps=params.scenario.laps))
    for p_ref_bar, dilation in stint_dilations(laps, seed=params.scenario.seed):
        a, b = dilated_map(plant.a_bar_per_mm2, plant.b_bar_per_mm, dilation)
        yield Inputs(p_ref_bar, a_true_bar_per_mm2=a, b_true_bar_per_mm=b)


def stint_dilations(
    laps: Iterable[np.ndarray], *, seed: int
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """``(p_ref_bar, dilation)`` of each lap of a stint: the drift of the map with the
    brakes' temperature and wear (:class:`bbw.core.map_drift.StintDrift`) and random
    knock-offs (each braking event, drawn in order from one generator of ``seed``, has a
    knock-off with probability ``_KNOCK_OFF_CHANCE``: the travel grows by
    ``_KNOCK_OFF_DILATION`` from ``_KNOCK_OFF_MARGIN_TICKS`` before the event to as many
    after it).

    ``laps`` are the lap references (bar per pressure-loop tick), each starting and ending
    with the lever released (as ``bbw.sessions.lapgen`` makes them: no braking event spans
    two laps) and longer than the margin. The values are those of the whole stint's
    reference taken at once, bit for bit: a knock-off whose margin crosses the line
    multiplies the lap before or after in the order of the draws, so a lap is given once
    the next one has been drawn.
    """
    drift = StintDrift(_DT_S)
    knock_rng = np.random.default_rng(seed + 7919)
    held: tuple[np.ndarray, np.ndarray] | None = None  # the lap before, not yet given
    reaching: list[int] = []  # ends of the knock-offs reaching past the lap before
    start = 0  # tick of this lap's first value
    for p in laps:
        dilation, _ = drift.advance(p)
        for hi in reaching:
            dilation[: hi - start] *= _KNOCK_OFF_DILATION
        reaching = []
        for k0, k1 in _event_windows(p):
            if knock_rng.random() < _KNOCK_OFF_CHANCE:
                lo = max(start + k0 - _KNOCK_OFF_MARGIN_TICKS, 0)
                hi = start + k1 + _KNOCK_OFF_MARGIN_TICKS
                if held is not None and lo < start:
                    held[1][lo - start :] *= _KNOCK_OFF_DILATION
                dilation[max(lo - start, 0) : hi - start] *= _KNOCK_OFF_DILATION
                if hi > start + len(p):
                    reaching.append(hi)
        if held is not None:
            yield held
        held, start = (p, dilation), start + len(p)
    if held is not None:
        yield held


# --- fault-* (reliability) ---------------------------------------------------------------

#: Start times of the four braking events of the fault scenarios, s.
FAULT_EVENT_STARTS_S = (0.2, 1.7, 3.2, 4.7)
#: Braking event (index) during which the fault acts, and the first one after it.
FAULT_EVENT, RECOVERY_EVENT = 1, 2
# Sensors as a real actuator has them: a pressure ADC of 0.01 bar with 0.02 bar noise and
# a position encoder of 1 um (a stuck output is then told apart from a quiet one).
_FAULT_SENSORS = {
    "pressure_noise_bar": 0.02,
    "pressure_quantum_bar": 0.01,
    "position_quantum_mm": 0.001,
}


def _fault_builder(kind: str) -> Callable[[Params], tuple[Params, Inputs]]:
    def build(params: Params) -> tuple[Params, Inputs]:
        """Four hard stops to 12 bar; ``fault.kind`` acts from ``fault.start_s`` (by
        default in the rise of the second) for ``fault.duration_s`` (by default cleared
        before the third)."""
        plant = dataclasses.replace(params.plant, **_FAULT_SENSORS)
        params = dataclasses.replace(
            params, plant=plant, fault=dataclasses.replace(params.fault, kind=kind)
        )
        t = _time(6.0)
        p = np.zeros_like(t)
        for t0 in FAULT_EVENT_STARTS_S:
            p += _braking_shape(t, t0, peak_bar=12.0, rise_s=0.08, hold_s=0.45, release_s=0.35)
        return params, Inputs(p)

    return build


def _kpis_fault(tel: Telemetry, inputs: Inputs) -> dict[str, Any]:
    """Detection of the injected fault, safety and per-event tracking."""
    injected = tel["fault_injected"].astype(np.int64)
    detected = tel["fault"].astype(np.int64)
    t = tel["t_s"]
    active = np.flatnonzero(injected)
    detection_ms = None
    if active.size:
        bit = int(injected[active[0]])
        hits = np.flatnonzero((detected & bit) != 0)
        hits = hits[hits >= active[0]]
        if hits.size:
            # to the microsecond: tick times are k * 5 ms in floating point
            detection_ms = round(float(1e3 * (t[hits[0]] - t[active[0]])), 3)
    outputs = ("x_ref_mm", "i_ref_a", "a_hat_bar_per_mm2", "b_hat_bar_per_mm", "p_bar", "x_mm")
    ev = tel.event_index
    mse = [
        float(np.mean((inputs.p_ref_bar[ev == k] - tel["p_true_bar"][ev == k]) ** 2))
        for k in np.unique(ev[ev >= 0])
    ]
    return {
        "fault_detected": detection_ms is not None,
        "detection_ms": detection_ms,
        "outputs_finite": bool(all(np.all(np.isfinite(tel[name])) for name in outputs)),
        "max_excess_over_peak_bar": float(np.max(tel["p_true_bar"]) - np.max(inputs.p_ref_bar)),
        "event_true_mse_bar2": mse,
    }


#: Sample rate of the synthetic lap traces the lap scenarios resample, Hz.
_LAP_RATE_HZ = 500.0


def _laps(params: Params, *, laps: int) -> Iterator[LapLever]:
    """The levers of the synthetic laps of ``scenario.track``, generated one at a time."""
    from bbw.sessions.circuit import load_track
    from bbw.sessions.lapgen import iter_stint_levers, riders

    return iter_stint_levers(load_track(params.scenario.track), laps=laps, rider=riders()[0],
                             seed=params.scenario.seed, rate_hz=_LAP_RATE_HZ)


def _lap_grid_s(trace_end_s: float) -> np.ndarray:
    """Pressure-loop tick times of a lap whose trace's last sample is at ``trace_end_s``."""
    return np.arange(0.0, trace_end_s, _DT_S)


def _lap_reference_bar(trace: LapLever) -> np.ndarray:
    """A lap's lever reference at the pressure-loop ticks, bar."""
    return np.maximum(np.interp(_lap_grid_s(trace.t_s[-1]), trace.t_s, trace.p_ref_bar), 0.0)


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("step", "Fig. 13: p_ref 0->10 bar at 0.2 s, 10->5 at 1.2 s, 5->10 at 2.2 s",
                 _build_step, _kpis_step),
        Scenario("sweep", "multisine 8 +- 0.5 bar, 1-40 Hz: closed-loop frequency response",
                 _build_sweep, _kpis_sweep),
        Scenario("sharp-braking", "Fig. 11: three hard straight-end stops to 11-13.5 bar",
                 _build_sharp),
        Scenario("fine-modulation", "Fig. 12: 1.7-3.3 bar modulation in a fast corner",
                 _build_fine),
        Scenario("adaptation", "Fig. 14: 6 braking events from a* = 0.4 a, b* = 2.5 b",
                 _build_adaptation, _kpis_estimates_per_event),
        Scenario("knock-off", "Figs. 15-16: nominal, knock-off (map x1.4 travel), nominal",
                 _build_knock_off, _kpis_knock_off),
        Scenario("ramp", "Fig. 2: open-loop current ramp 0->10->0 A over 60 s",
                 _build_ramp, _kpis_ramp),
        Scenario("lap", "one synthetic lap of scenario.track", _build_lap),
        Scenario("stint", "scenario.laps laps with temperature drift, wear and knock-offs",
                 _build_stint),
        *(
            Scenario(f"fault-{kind}", f"four hard stops; {kind} injected in the second "
                     "(fault.start_s, fault.duration_s)", _fault_builder(kind), _kpis_fault)
            for kind in FAULT_KINDS[1:]
        ),
    )
}


def scenario_names() -> list[str]:
    """Names of the built-in scenarios."""
    return list(SCENARIOS)


def get_scenario(name: str) -> Scenario:
    """The scenario called ``name``; :class:`UnknownScenarioError` if there is none."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise UnknownScenarioError(name) from None
