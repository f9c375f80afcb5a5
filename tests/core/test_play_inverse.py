"""The play inverse (:mod:`bbw.core.play_inverse`): its steps alone on a kernel state,
and the sweep at U's corners of the widest play that the rate lead lost."""

from __future__ import annotations

import numpy as np
import pytest

from bbw.core.kernel_state import S_PLAY_M, STATE_SIZE
from bbw.core.params import PlantParams
from bbw.core.play_estimate import PLAY_MARGIN_M
from bbw.core.play_inverse import (
    PLANNED_FROM_MODEL_PLAYS,
    REVERSAL_DEADBAND_M,
    map_side_m,
    planned_target_m,
)
from bbw.sessions.uncertainty import U, campaign_plants
from bbw.sessions.worst_case import run_figures

MODEL_PLAY_M = 0.01e-3
WIDE_PLAY_M = 0.045e-3  # the play in use (estimate less its accuracy)
RATE = 1.5  # controller.play_compensation_rate (0: the inverse off)


def _state(play_in_use_m: float) -> np.ndarray:
    state = np.zeros(STATE_SIZE)
    state[S_PLAY_M] = play_in_use_m
    return state


def test_the_planner_crosses_the_estimated_play_at_a_reversal() -> None:
    state = _state(WIDE_PLAY_M)
    planned_m = WIDE_PLAY_M + PLAY_MARGIN_M  # the estimate in full
    x_m = 0.004
    assert planned_target_m(state, x_m, MODEL_PLAY_M, RATE) == pytest.approx(x_m + planned_m)
    # a retreat within the deadband (the correction's noise) keeps the side of the play
    back_m = x_m - 0.9 * REVERSAL_DEADBAND_M
    target_m = planned_target_m(state, back_m, MODEL_PLAY_M, RATE)
    assert target_m == pytest.approx(back_m + planned_m)
    # beyond it the planned piston goes to the other side: 2 h crossed in one plan
    back_m = x_m - 1.1 * REVERSAL_DEADBAND_M
    target_m = planned_target_m(state, back_m, MODEL_PLAY_M, RATE)
    assert target_m == pytest.approx(back_m - planned_m)


@pytest.mark.parametrize(("play_in_use_m", "rate"), [
    (PLANNED_FROM_MODEL_PLAYS * MODEL_PLAY_M, RATE),  # the rate lead compensates it
    (WIDE_PLAY_M, 0.0),  # the inverse off
])
def test_a_play_near_the_models_is_not_planned(play_in_use_m: float, rate: float) -> None:
    # the target is the map's and so is the plan
    state = _state(play_in_use_m)
    assert planned_target_m(state, 0.004, MODEL_PLAY_M, rate) == 0.004
    assert map_side_m(state, 0.004, MODEL_PLAY_M, rate) == 0.004


def test_the_models_pressure_follows_the_map_side_of_the_plan() -> None:
    # the planned piston crosses the play; its map side holds until 2 h are crossed
    state = _state(WIDE_PLAY_M)
    h = WIDE_PLAY_M + PLAY_MARGIN_M
    assert map_side_m(state, 0.004, MODEL_PLAY_M, RATE) == pytest.approx(0.004 - h)
    assert map_side_m(state, 0.004 - 1.5 * h, MODEL_PLAY_M, RATE) == pytest.approx(0.004 - h)
    assert map_side_m(state, 0.004 - 3.0 * h, MODEL_PLAY_M, RATE) == pytest.approx(0.004 - 2.0 * h)


@pytest.mark.parametrize("corner", [
    # U's corners T_i 3 ms, play 0.05 mm, map x0.5, without and with the 2 um encoder:
    # the rate lead crossed each reversal of the sweep in part, and the coherence fell
    # below 0.8 at 4.5 Hz (no coherent bandwidth); now 18.2 and 12.4 Hz at <= 1.2 dB
    5, 7,
])
def test_the_sweep_holds_at_the_widest_play(corner: int) -> None:
    plant = campaign_plants(U, 0, 0)[corner]
    assert plant.values["hysteresis_mm"] == 0.05 and plant.values["pressure_lag_s"] == 0.003
    figures = run_figures("sweep", plant.overrides(U, PlantParams()))
    # U's target up to 0.05 mm of play: 10 Hz at <= 6 dB, where the coherence is >= 0.8
    assert figures["no_coherent_bandwidth"] == 0.0
    assert figures["bandwidth_hz"] >= 10.0 and figures["peak_db"] <= 6.0
