"""The lag overdrive of the planner (:func:`bbw.core.planner.lag_overdrive_pa`): alone on
its slots of the kernel state, and on U's slow-lag corner in the ``step`` scenario."""

from __future__ import annotations

import numpy as np
import pytest

from bbw.core.kernel_state import (
    S_LAG,
    S_LAG_S,
    S_OVERDRIVE,
    S_PEXP,
    S_PLAN,
    S_PLAY_M,
    STATE_SIZE,
)
from bbw.core.lag_estimate import LAG_HI, LAG_LO
from bbw.core.params import Params
from bbw.core.planner import (
    OVERDRIVE_ARM_PA,
    OVERDRIVE_MAX_PLAY_M,
    OVERDRIVE_MAX_SPREAD_S,
    OVERDRIVE_MIN_LAG_S,
    lag_overdrive_pa,
)
from bbw.core.pressure_map import invert_map_m
from bbw.core.simulation import kernel_config
from bbw.core.strategy_steps import position_on_map_step, rest_step
from bbw.sessions.uncertainty import U, campaign_plants
from bbw.sessions.worst_case import run_figures

MODEL_LAG_S = Params().controller.model.pressure_lag_s
B_SI, A_SI = 2.0e8, 2.0e11  # the model's map, Pa/m and Pa/m^2
X_DZ_M = 0.0015
U_PA = 10.0e5


def _state(lag_s: float, spread_s: float, p_expected_pa: float) -> np.ndarray:
    """A state whose lag estimate settled at ``lag_s`` (within ``spread_s``), with the
    plan resting where the model's map gives ``p_expected_pa``."""
    state = np.zeros(STATE_SIZE)
    state[S_LAG_S] = lag_s
    state[S_LAG + LAG_LO] = lag_s - spread_s
    state[S_LAG + LAG_HI] = lag_s
    state[S_PLAY_M] = Params().controller.model.hysteresis_mm * 1e-3
    state[S_PEXP] = p_expected_pa
    state[S_PLAN] = X_DZ_M + invert_map_m(p_expected_pa, A_SI, B_SI)
    return state


def _overdrive(state: np.ndarray, request_step_pa: float) -> float:
    return float(lag_overdrive_pa(state, U_PA, request_step_pa, MODEL_LAG_S, X_DZ_M, A_SI, B_SI))


def test_a_step_on_a_trusted_slow_lag_is_overdriven_within_its_bound() -> None:
    state = _state(0.010, 0.0, 5.0e5)
    od = _overdrive(state, 5.0e5)
    # g = 0.4 (10/5 - 1) on 5 bar to go is 2 bar: the 1 bar bound
    assert od == pytest.approx(1.0e5, rel=1e-12)
    assert state[S_OVERDRIVE] == 1.0
    # the step runs on while the request holds...
    assert _overdrive(state, 0.0) == pytest.approx(1.0e5, rel=1e-12)
    # ...and ends once the expected pressure a horizon ahead reaches the target
    state[S_PEXP] = 9.9e5
    state[S_PLAN] = X_DZ_M + invert_map_m(10.5e5, A_SI, B_SI)
    assert _overdrive(state, 0.0) == 0.0
    assert state[S_OVERDRIVE] == 0.0
    state[S_PEXP] = 5.0e5
    assert _overdrive(state, 0.0) == 0.0  # not before the next step


def test_a_fall_of_the_request_ends_a_running_overdrive() -> None:
    state = _state(0.010, 0.0, 5.0e5)
    assert _overdrive(state, 5.0e5) > 0.0 and state[S_OVERDRIVE] == 1.0
    assert _overdrive(state, -0.5e5) == 0.0
    assert state[S_OVERDRIVE] == 0.0
    assert _overdrive(state, 0.0) == 0.0  # and it stays off while the request holds


def test_the_dead_zone_and_the_position_mode_clear_the_overdrive() -> None:
    """The flag is cleared with the pressure loop's other memories: a release into the
    dead zone or a drop to position control (hybrid, pressure fault) does not leave an
    overdrive armed for the next pressure-loop tick."""
    cfg, _ = kernel_config(Params())
    for clear in (lambda st: rest_step(st, cfg),
                  lambda st: position_on_map_step(st, cfg, 5.0e5, A_SI, B_SI)):
        state = _state(0.010, 0.0, 5.0e5)
        _overdrive(state, 5.0e5)
        assert state[S_OVERDRIVE] == 1.0
        clear(state)
        assert state[S_OVERDRIVE] == 0.0


@pytest.mark.parametrize(
    ("lag_s", "spread_s", "request_step_pa"),
    [
        (0.010, 0.0, 0.9 * OVERDRIVE_ARM_PA),  # a ramp or the sweep's multisine
        (0.995 * OVERDRIVE_MIN_LAG_S, 0.0, 5.0e5),  # too close to a play read as lag
        (0.011, 0.0, 5.0e5),  # beyond U's lags: play read as lag
        (0.010, 1.01 * OVERDRIVE_MAX_SPREAD_S, 5.0e5),  # transients that disagree
        (0.010, np.inf, 5.0e5),  # nothing settled yet (a first application)
    ],
)
def test_no_overdrive_without_a_step_or_a_trusted_lag(
    lag_s: float, spread_s: float, request_step_pa: float
) -> None:
    state = _state(lag_s, 0.0, 5.0e5)
    if np.isinf(spread_s):
        state[S_LAG + LAG_LO] = state[S_LAG + LAG_HI] = 0.0
    else:
        state[S_LAG + LAG_LO] = lag_s - spread_s
    assert _overdrive(state, request_step_pa) == 0.0


def test_no_overdrive_through_a_play_wider_than_its_bound() -> None:
    state = _state(0.010, 0.0, 5.0e5)
    state[S_PLAY_M] = 1.01 * OVERDRIVE_MAX_PLAY_M
    assert _overdrive(state, 5.0e5) == 0.0
    state[S_PLAY_M] = OVERDRIVE_MAX_PLAY_M
    assert _overdrive(state, 5.0e5) > 0.0


def test_the_slow_lag_corner_of_u_rises_within_its_time_optimal_bound() -> None:
    # U's corner #12 (T_i 10 ms, no play, 2 um encoder, a and b x2): the plan came to
    # rest at the target in about the time-optimal travel and the pressure followed the
    # lag from there, 27.9 ms against a bang-bang 16.3 ms (1.71; U's bound 1.4);
    # overdriven, 22.2 ms (1.36) at 0.25 % overshoot
    plant = campaign_plants(U, 0, 0)[12]
    assert plant.values["pressure_lag_s"] == 0.010 and plant.values["hysteresis_mm"] == 0.0
    figures = run_figures("step", plant.overrides(U, Params().plant))
    assert figures["rise_ratio"] <= 1.4
    assert figures["overshoot_5_10_pct"] <= 3.0


def test_a_wide_play_read_as_lag_is_not_overdriven() -> None:
    # U's corner #16 (T_i 10 ms, play 0.05 mm, 2 um encoder, a and b x2): its lag
    # estimate settled at 15 ms after the first application and at 11.7 ms after the
    # fall to 5 bar. Overdriven on it regardless, the 5 -> 10 bar step overshot 10.7 %
    # (15.3 % with a 3 bar bound; U's target 3 %): returning through a play the model
    # does not have, the piston held the pressure up
    plant = campaign_plants(U, 0, 0)[16]
    assert plant.values["pressure_lag_s"] == 0.010 and plant.values["hysteresis_mm"] == 0.05
    figures = run_figures("step", plant.overrides(U, Params().plant))
    assert figures["overshoot_5_10_pct"] <= 3.0
