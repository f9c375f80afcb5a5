"""The on-line lag estimate (:mod:`bbw.core.lag_estimate`) and the caution of the tuned
preset (:mod:`bbw.core.caution`), called alone on their slots of the kernel state.

The lag estimate is fed a travel and the pressure a known map gives through a known
first-order lag, discretised as the kernel's regressors are (1 kHz, ``1 - exp(-dt/T)``),
so that the candidate equal to the plant's lag fits exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from bbw.core.caution import (
    begin_event_caution,
    caution_factor,
    correction_scale,
    gain_confidence,
)
from bbw.core.estimator import RLS_STATE_SIZE
from bbw.core.kernel_state import (
    S_CONFIDENCE,
    S_P_EVENT_START,
    S_RLS,
    STATE_SIZE,
    KernelConfig,
)
from bbw.core.lag_estimate import (
    LAG_CANDIDATES_S,
    LAG_HI,
    LAG_LO,
    LAG_S,
    LAG_STATE_SIZE,
    LAG_W,
    lag_bank_step,
    lag_estimate_step,
    lag_new_event,
    lag_settled_spread_s,
)
from bbw.core.params import Params
from bbw.core.planner import OVERDRIVE_MAX_SPREAD_S
from bbw.core.rates import POSITION_DT_S, POSITION_SUBSTEPS
from bbw.core.simulation import kernel_config
from bbw.core.supervisor import COMPARE_TRAVEL_MM

B_BAR_PER_MM, A_BAR_PER_MM2 = 1.8, 0.9  # the plant's map in this test


def _applications(lag_s: float, travel_mm: Callable[[int], float], events: int,
                  event_ms: int, *, b_model: float = B_BAR_PER_MM,
                  a_model: float = A_BAR_PER_MM2, use: bool = True,
                  start_s: float = 0.005) -> np.ndarray:
    """A lag block after ``events`` applications of ``event_ms`` each, the travel
    ``travel_mm(t_ms)`` into each, on a plant of lag ``lag_s``, the estimate starting at
    ``start_s`` and stepped at 200 Hz."""
    lag = np.zeros(LAG_STATE_SIZE)
    lag[LAG_S] = start_s
    alpha = 1.0 - math.exp(-POSITION_DT_S / lag_s)
    f1 = f2 = 0.0
    tick = 0
    for _ in range(events):
        lag_new_event(lag)
        for t_ms in range(event_ms):
            d_mm = travel_mm(t_ms)
            f1 += (d_mm - f1) * alpha
            f2 += (d_mm * d_mm - f2) * alpha
            p_bar = B_BAR_PER_MM * f1 + A_BAR_PER_MM2 * f2
            lag_bank_step(lag, d_mm, b_model, a_model, p_bar, use)
            tick += 1
            if tick % POSITION_SUBSTEPS == 0:
                lag_estimate_step(lag)
    return lag


def _braking(lag_s: float, *, b_model: float, a_model: float, use: bool = True) -> np.ndarray:
    """Three 0 -> 3 mm applications of 60 ms (ramps of 20 ms, released for 40 ms)."""
    return _applications(
        lag_s, lambda t_ms: 3.0 * min(t_ms / 20.0, 1.0) if t_ms < 60 else 0.0, 3, 100,
        b_model=b_model, a_model=a_model, use=use,
    )


@pytest.mark.parametrize("lag_s", [0.004, 0.005, 0.010])
def test_the_estimate_finds_the_plants_lag_between_the_candidates(lag_s: float) -> None:
    lag = _braking(lag_s, b_model=B_BAR_PER_MM, a_model=A_BAR_PER_MM2)
    # 5 %: a seventh of the grid's step (x1.43); the parabola through three residuals
    # of a curve that is not one in log T errs by a fraction of a step (here <= 2 %)
    assert abs(lag[LAG_S] / lag_s - 1.0) <= 0.05


def test_a_map_not_learnt_yet_does_not_read_as_lag() -> None:
    # each candidate fits its own map: the estimated map (half the plant's here) only
    # decides which ticks are a transient, not which lag fits
    right = _braking(0.005, b_model=B_BAR_PER_MM, a_model=A_BAR_PER_MM2)
    wrong = _braking(0.005, b_model=0.5 * B_BAR_PER_MM, a_model=0.5 * A_BAR_PER_MM2)
    # 2 %: which ticks count changes a little, not the fit (here 0.1 to 0.5 %)
    assert abs(wrong[LAG_S] / right[LAG_S] - 1.0) <= 0.02


def test_no_statistics_while_not_in_use() -> None:
    # ``use`` False (released, a sensor fault, in the dead zone): the bank filters, the
    # estimate stays where it started
    lag = _braking(0.010, b_model=B_BAR_PER_MM, a_model=A_BAR_PER_MM2, use=False)
    assert lag[LAG_S] == 0.005
    assert np.all(lag[len(LAG_CANDIDATES_S) * 2 : LAG_W + 1] == 0.0)
    assert lag_settled_spread_s(lag) == np.inf


def _held_travel_mm(t_ms: int) -> float:
    """0 -> 3 mm, held 500 ms, -> 1.5 mm, held 500 ms, released for 200 ms (ramps of
    20 ms)."""
    if t_ms < 500:
        return 3.0 * min(t_ms / 20.0, 1.0)
    if t_ms < 1000:
        return 3.0 - 1.5 * min((t_ms - 500) / 20.0, 1.0)
    return 0.0


def test_a_lag_settles_alike_in_every_transient() -> None:
    lag = _applications(0.008, _held_travel_mm, 2, 1200)
    assert abs(lag[LAG_S] / 0.008 - 1.0) <= 0.05  # as above
    # settled before the fall and the release of each application (the rise starts
    # each event's fit afresh), and the estimate now; the exact lag: only
    # the interpolation between the candidates differs from one transient's data to the
    # next (within 2 % of the lag each, above). A play read as lag in U's step runs:
    # 1.9 ms median with 0.04-0.05 mm (tests/core/test_planner.py)
    assert lag[LAG_HI] - lag[LAG_LO] > 0.0
    assert lag_settled_spread_s(lag) <= 0.04 * 0.008 < OVERDRIVE_MAX_SPREAD_S


def _tuned() -> tuple[KernelConfig, np.ndarray]:
    cfg, _ = kernel_config(Params())
    state = np.zeros(STATE_SIZE)
    return cfg, state


def test_the_caution_relaxes_from_the_stiffer_map_to_the_estimate() -> None:
    cfg, state = _tuned()
    assert caution_factor(state, cfg) == cfg.caution_stiffness
    assert correction_scale(state, cfg) == cfg.corr_caution_ratio
    for _ in range(200):
        gain_confidence(state, cfg)
    # (1 - confidence_rate)^200 of the caution is left
    left = (1.0 - cfg.confidence_rate) ** 200
    assert state[S_CONFIDENCE] == pytest.approx(1.0 - left, rel=1e-12)
    assert caution_factor(state, cfg) == pytest.approx(1.0, abs=2 * left)
    assert correction_scale(state, cfg) == pytest.approx(1.0, abs=2 * left)


def test_an_estimate_that_softened_over_the_last_event_restores_caution() -> None:
    cfg, state = _tuned()
    rls = state[S_RLS : S_RLS + RLS_STATE_SIZE]
    rls[0], rls[1] = B_BAR_PER_MM, A_BAR_PER_MM2
    state[S_CONFIDENCE] = 1.0
    begin_event_caution(state, cfg, rls)  # the first event: nothing to compare with
    d = COMPARE_TRAVEL_MM
    p_start = B_BAR_PER_MM * d + A_BAR_PER_MM2 * d * d
    assert state[S_CONFIDENCE] == 1.0 and state[S_P_EVENT_START] == p_start
    # the estimator followed a knock-off: the map 20 % softer at the compare travel
    rls[0], rls[1] = 0.8 * B_BAR_PER_MM, 0.8 * A_BAR_PER_MM2
    begin_event_caution(state, cfg, rls)
    drop = 1.0 - state[S_P_EVENT_START] / p_start
    assert drop == pytest.approx(0.2, rel=1e-12)
    assert state[S_CONFIDENCE] == pytest.approx(1.0 - drop / cfg.caution_softening, rel=1e-12)
    # a stiffer estimate leaves the confidence alone
    before = state[S_CONFIDENCE]
    rls[0], rls[1] = B_BAR_PER_MM, A_BAR_PER_MM2
    begin_event_caution(state, cfg, rls)
    assert state[S_CONFIDENCE] == before
