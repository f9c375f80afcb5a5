"""The physical limit of a plant: the fastest pressure step a current-limited drive can
make, whatever the controller (docs/design.md §3).

The drive's current command is bang-bang: ``+I_max`` until ``t1``, ``-I_max`` until
``t2``, then the static current that holds the target pressure. The drive takes a new
command every 1 ms (the position loop's rate); a switch inside a millisecond is that
millisecond's mean command, which the drive's own current loop (first order,
``plant.current_bandwidth_hz``) smooths exactly as it would a switch there. The plant is
the kernel's, integrated at 10 kHz with its play and hydraulic lag.

A plan is judged on its first approach: up to the first pressure peak once the piston
has turned back after ``t1`` (after which holding is the feedback's job). It is
*admissible* when the pressure stays below the target plus ``max_overshoot_pct`` of
the step until then, and *complete* when it has reached 90 % of the step. For every
``t1`` on a 0.25 ms grid the shortest admissible braking ``t2 - t1`` is found by
bisection (the first peak falls as the braking lengthens); of the complete plans
:func:`time_optimal_step` keeps the one with the shortest 10-90 % rise and,
separately, the one that first reaches ``reach_bar`` (the dead-zone crossing of a step from rest).

The step starts at rest on the map (``p0_bar > 0``: at the equilibrium approached from
above, the play on its lower side, as after the ``step`` scenario's 10 -> 5 bar step;
``p0_bar = 0``: retracted, as at the start of a run).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numba import njit

from bbw.core.kernel import _plant_substeps
from bbw.core.kernel_state import S_I, S_P, S_V, S_X, S_XH, STATE_SIZE, KernelConfig
from bbw.core.metrics import DEAD_ZONE_CROSSED_BAR
from bbw.core.params import Params, PlantParams
from bbw.core.pressure_map import invert_map_m
from bbw.core.simulation import kernel_config

__all__ = ["TimeOptimalStep", "time_optimal_step"]

#: Command period of the drive (the position loop's 1 kHz), s.
_COMMAND_DT_S = 1e-3
#: Grid of ``t1``, s.
_T1_STEP_S = 2.5e-4
#: Longest searched durations of the +limit and the -limit phase, s.
_MAX_ACCELERATION_S = 0.15
_MAX_BRAKING_S = 0.06
#: Resolution of the bisection on the braking duration, s.
_BRAKING_RESOLUTION_S = 2e-5
#: Longest simulated step, s (several periods of the plant's mechanical mode).
_HORIZON_S = 0.6


@dataclass(frozen=True)
class TimeOptimalStep:
    """The fastest admissible bang-bang steps of one plant.

    Attributes
    ----------
    p0_bar, p1_bar : float
        The step, bar.
    rise_ms : float
        Shortest 10-90 % rise of an admissible plan, ms (NaN if none reaches 90 %).
    rise_switch_ms : (float, float)
        Its switching times ``t1, t2`` after the step, ms.
    reach_ms : float
        Earliest time an admissible plan reaches ``reach_bar``, ms.
    reach_switch_ms : (float, float)
        Its switching times, ms.
    reach_bar : float
        The level of ``reach_ms``, bar.
    max_overshoot_pct : float
        The admissibility bound, per cent of the step.
    """

    p0_bar: float
    p1_bar: float
    rise_ms: float
    rise_switch_ms: tuple[float, float]
    reach_ms: float
    reach_switch_ms: tuple[float, float]
    reach_bar: float
    max_overshoot_pct: float

    def as_dict(self) -> dict[str, object]:
        """The record as a plain dict."""
        return asdict(self)


@njit(cache=True)
def _overlap(lo: float, hi: float, a: float, b: float) -> float:
    return max(0.0, min(hi, b) - max(lo, a))


@njit(cache=True)
def _first_approach(
    state0: np.ndarray, cfg: KernelConfig, a_pa: float, b_pa: float, i_hold: float,
    limit: float, t1: float, t2: float, n_steps: int, levels_pa: np.ndarray,
) -> tuple[float, np.ndarray]:
    """Run the plan ``(t1, t2)`` up to its first pressure peak after ``t1``: the highest
    pressure until then (Pa) and the first crossing times of ``levels_pa`` (s, NaN if
    not crossed)."""
    dt = 1e-3
    state = state0.copy()
    times = np.full(levels_pa.size, np.nan)
    peak = state[S_P]
    for k in range(n_steps):
        lo, hi = k * dt, (k + 1) * dt
        i_cmd = (limit * _overlap(lo, hi, 0.0, t1) - limit * _overlap(lo, hi, t1, t2)
                 + i_hold * _overlap(lo, hi, t2, math.inf)) / dt
        p_prev = state[S_P]
        _plant_substeps(state, cfg, i_cmd, limit, a_pa, b_pa)
        p = state[S_P]
        peak = max(peak, p)
        for j in range(levels_pa.size):
            if math.isnan(times[j]) and p_prev < levels_pa[j] <= p:
                times[j] = lo + dt * (levels_pa[j] - p_prev) / (p - p_prev)
        if lo >= t1 and state[S_V] < 0.0 and p < p_prev:
            break
    return peak, times


@njit(cache=True)
def _search(
    state0: np.ndarray, cfg: KernelConfig, a_pa: float, b_pa: float, i_hold: float,
    limit: float, t1s: np.ndarray, max_braking: float, resolution: float, n_steps: int,
    levels_pa: np.ndarray, p_max_pa: float,
) -> np.ndarray:
    """For every ``t1`` of ``t1s``: the shortest admissible braking (bisection), then
    the crossing times of ``levels_pa`` and ``t2`` (NaN throughout if no braking up to
    ``max_braking`` is admissible)."""
    out = np.full((t1s.size, levels_pa.size + 1), np.nan)
    for n in range(t1s.size):
        t1 = t1s[n]
        peak, times = _first_approach(state0, cfg, a_pa, b_pa, i_hold, limit, t1,
                                      t1 + max_braking, n_steps, levels_pa)
        if peak > p_max_pa:
            continue
        lo, hi = 0.0, max_braking  # lo inadmissible unless 0, hi admissible
        peak0, times0 = _first_approach(state0, cfg, a_pa, b_pa, i_hold, limit, t1, t1,
                                        n_steps, levels_pa)
        if peak0 <= p_max_pa:
            hi, times = 0.0, times0
        while hi - lo > resolution:
            mid = 0.5 * (lo + hi)
            peak, times_mid = _first_approach(state0, cfg, a_pa, b_pa, i_hold, limit, t1,
                                              t1 + mid, n_steps, levels_pa)
            if peak <= p_max_pa:
                hi, times = mid, times_mid
            else:
                lo = mid
        out[n, :levels_pa.size] = times
        out[n, levels_pa.size] = t1 + hi
    return out


def _initial_state(plant: PlantParams, p0_bar: float) -> np.ndarray:
    """The plant at rest at ``p0_bar``, its current the one that holds it there."""
    state = np.zeros(STATE_SIZE)
    h = plant.hysteresis_mm * 1e-3
    if p0_bar > 0:
        xh = plant.x_dz_mm * 1e-3 + invert_map_m(
            p0_bar * 1e5, plant.a_bar_per_mm2 * 1e11, plant.b_bar_per_mm * 1e8)
        state[S_XH], state[S_X], state[S_P] = xh, xh - h, p0_bar * 1e5
    state[S_I] = _holding_current_a(plant, state[S_X], p0_bar)
    return state


def _holding_current_a(plant: PlantParams, x_m: float, p_bar: float) -> float:
    return (plant.spring_n_per_m * x_m + plant.master_cylinder_area_m2 * p_bar * 1e5) \
        / plant.force_per_amp_n_per_a


def time_optimal_step(
    params: Params | PlantParams,
    p0_bar: float,
    p1_bar: float,
    *,
    reach_bar: float = DEAD_ZONE_CROSSED_BAR,
    max_overshoot_pct: float = 0.0,
) -> TimeOptimalStep:
    """The fastest admissible bang-bang plans of the step ``p0_bar -> p1_bar`` (module
    docstring).

    Parameters
    ----------
    params : Params or PlantParams
        The plant (a tree's ``plant``; the controller is not used).
    p0_bar, p1_bar : float
        The step, ``0 <= p0_bar < p1_bar``, bar.
    reach_bar : float
        Level whose first crossing ``reach_ms`` times, bar.
    max_overshoot_pct : float
        Largest admissible excess over ``p1_bar``, per cent of the step.

    Returns
    -------
    TimeOptimalStep
    """
    plant = params.plant if isinstance(params, Params) else params
    if not (0.0 <= p0_bar < p1_bar):
        raise ValueError(f"p0_bar={p0_bar}, p1_bar={p1_bar}: need 0 <= p0_bar < p1_bar")
    cfg, _ = kernel_config(Params(plant=plant))
    state0 = _initial_state(plant, p0_bar)
    x1 = plant.x_dz_mm * 1e-3 + plant.hysteresis_mm * 1e-3 + invert_map_m(
        p1_bar * 1e5, plant.a_bar_per_mm2 * 1e11, plant.b_bar_per_mm * 1e8)
    i_hold = _holding_current_a(plant, x1, p1_bar)
    span = p1_bar - p0_bar
    levels = np.array([reach_bar, p0_bar + 0.1 * span, p0_bar + 0.9 * span]) * 1e5

    t1s = np.arange(0.0, _MAX_ACCELERATION_S + 1e-12, _T1_STEP_S)
    out = _search(state0, cfg, plant.a_bar_per_mm2 * 1e11, plant.b_bar_per_mm * 1e8, i_hold,
                  plant.current_limit_a, t1s, _MAX_BRAKING_S, _BRAKING_RESOLUTION_S,
                  int(round(_HORIZON_S / _COMMAND_DT_S)), levels,
                  (p1_bar + max_overshoot_pct / 100 * span) * 1e5)
    complete = ~np.isnan(out[:, 2])  # plans that reach 90 % of the step
    objectives = (np.where(complete, out[:, 2] - out[:, 1], np.nan),
                  np.where(complete, out[:, 0], np.nan))
    found = []
    for objective in objectives:  # rise, reach
        if np.all(np.isnan(objective)):
            found.append((math.nan, (math.nan, math.nan)))
            continue
        n = int(np.nanargmin(objective))
        found.append((1e3 * float(objective[n]), (1e3 * float(t1s[n]), 1e3 * float(out[n, 3]))))
    (rise_ms, rise_switch), (reach_ms, reach_switch) = found
    if reach_bar <= p0_bar:
        reach_ms, reach_switch = math.nan, (math.nan, math.nan)
    return TimeOptimalStep(p0_bar, p1_bar, rise_ms, rise_switch, reach_ms, reach_switch,
                           reach_bar, max_overshoot_pct)
