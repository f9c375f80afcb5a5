"""The on-line damping estimate (bbw.core.damping_estimate) and the U plant whose
5 -> 10 bar step it brought within the 3 % target."""

from __future__ import annotations

import numpy as np
import pytest

from bbw.core.damping_estimate import (
    DAMPING_RANGE,
    DAMPING_STATE_SIZE,
    MIN_SPEED_INFORMATION,
    damping_in_use,
    damping_step,
)
from bbw.core.kernel_state import S_DAMP_EST
from bbw.core.params import Params, with_overrides
from bbw.core.simulation import Simulation
from bbw.core.supervisor import SUP_OBS, SUP_PFORCE, SUP_STATE_SIZE
from bbw.sessions.scenarios import get_scenario
from bbw.sessions.uncertainty import U, campaign_plants
from bbw.sessions.worst_case import run_figures

_MODEL_N_S_PER_M = Params().controller.model.damping_n_s_per_m
_AREA_M2 = Params().controller.model.master_cylinder_area_m2


def _feed(est: np.ndarray, v_m_per_s: float, residual_n: float) -> None:
    """One fitted tick of the observer's filtered speed and force residual."""
    sup = np.zeros(SUP_STATE_SIZE)
    sup[SUP_OBS + 1] = v_m_per_s
    sup[SUP_OBS + 4] = 1e5  # filtered pressure reading, Pa
    sup[SUP_PFORCE] = 1e5 + residual_n / _AREA_M2  # force-balance pressure, Pa
    damping_step(est, sup, _AREA_M2)


def test_the_fit_separates_damping_from_a_static_force() -> None:
    # r = dc v + beta with dc = -1200 N s/m (a plant at 0.6 of the model) and a static
    # 15 N (the force constant's error at ~10 bar): the 2-parameter fit returns dc exactly
    est = np.zeros(DAMPING_STATE_SIZE)
    assert damping_in_use(est, _MODEL_N_S_PER_M) == _MODEL_N_S_PER_M  # nothing seen
    speeds = 0.03 * np.sin(np.linspace(0.0, 6.0 * np.pi, 600))
    for v in speeds[:5]:
        _feed(est, float(v), -1200.0 * float(v) + 15.0)
    # 5 ticks of motion are below MIN_SPEED_INFORMATION: still the model's
    assert damping_in_use(est, _MODEL_N_S_PER_M) == _MODEL_N_S_PER_M
    for v in speeds[5:]:
        _feed(est, float(v), -1200.0 * float(v) + 15.0)
    assert est[0] > MIN_SPEED_INFORMATION
    assert damping_in_use(est, _MODEL_N_S_PER_M) == pytest.approx(1800.0, rel=1e-9)
    # a residual beyond the a priori range is clamped to it
    for v in speeds:
        _feed(est, float(v), -5000.0 * float(v))
    assert damping_in_use(est, _MODEL_N_S_PER_M) == DAMPING_RANGE[0] * _MODEL_N_S_PER_M


def _estimate_after_step(damping_factor: float) -> float:
    params, inputs = get_scenario("step").build(with_overrides(
        Params(), {"plant.damping_n_s_per_m": damping_factor * _MODEL_N_S_PER_M}))
    sim = Simulation(params, inputs)
    sim.run()
    return damping_in_use(sim.state[S_DAMP_EST : S_DAMP_EST + DAMPING_STATE_SIZE],
                          _MODEL_N_S_PER_M)


def test_the_estimate_follows_the_plant_damping() -> None:
    # U's K_damp x0.5-2 against the nominal model, after the step scenario's three steps.
    # Measured: x0.5 -> below 0.4 (clamped), x1 -> 0.85, x2 -> 1.87 of the model: the fit
    # reads ~400 N s/m less than the plant has (not resolved; it errs towards braking
    # early). Bands: 25 % of the plant's damping.
    light, nominal, heavy = (_estimate_after_step(f) for f in (0.5, 1.0, 2.0))
    assert light < nominal < heavy
    assert light <= 0.5 * _MODEL_N_S_PER_M
    assert nominal == pytest.approx(_MODEL_N_S_PER_M, rel=0.25)
    assert heavy == pytest.approx(2.0 * _MODEL_N_S_PER_M, rel=0.25)


def test_a_lightly_damped_plant_of_u_does_not_overshoot() -> None:
    # U's plant #287 (T_i 3.5 ms, play 0.003 mm, K_damp x0.52, 9 A): braking on the
    # model's damping left the piston 0.02 mm past its reference, 3.51 % overshoot
    # (U's target 3 %); braking on the estimate: 1.6 %
    plant = campaign_plants(U, 300, 0)[287].overrides(U, Params().plant)
    figures = run_figures("step", plant)
    assert figures["overshoot_5_10_pct"] <= 3.0
    assert figures["rise_5_10_ms"] <= 40.0
