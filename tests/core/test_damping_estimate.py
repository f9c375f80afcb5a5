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
from bbw.core.metrics import step_metrics
from bbw.core.params import Params, with_overrides
from bbw.core.rates import POSITION_DT_S
from bbw.core.simulation import Simulation, supervisor_config
from bbw.core.supervisor import SUP_STATE_SIZE, observe_force
from bbw.sessions.scenarios import get_scenario
from bbw.sessions.uncertainty import U, campaign_plants
from bbw.sessions.worst_case import reference_steps, run_figures

_MODEL = Params().controller.model
_MODEL_N_S_PER_M = _MODEL.damping_n_s_per_m
_AREA_M2 = _MODEL.master_cylinder_area_m2
_MASS_KG = _MODEL.equivalent_mass_kg


def _fit_observed_motion(damping_n_s_per_m: float, static_n: float, ticks: int) -> np.ndarray:
    """The estimate's sums after ``ticks`` of the supervisor's force-balance observer on
    a piston the model describes but for its damping and a static force: 0.5 mm at 8 Hz
    past the dead zone, the pressure 1 bar about 6 bar, 0.3 rad behind; the force is
    what that motion takes, sampled at 1 kHz. The observer runs for 0.2 s before the
    fit (its 20 Hz filters start from zero: their transient is no balance)."""
    est = np.zeros(DAMPING_STATE_SIZE)
    sup = np.zeros(SUP_STATE_SIZE)
    scfg = supervisor_config(Params())
    w_rad_per_s = 2.0 * np.pi * 8.0
    warm_up = 200
    for n, t_s in enumerate(np.arange(warm_up + ticks) * POSITION_DT_S):
        x_m = 3e-3 + 0.5e-3 * np.sin(w_rad_per_s * t_s)
        v_m_per_s = 0.5e-3 * w_rad_per_s * np.cos(w_rad_per_s * t_s)
        a_m_per_s2 = -(w_rad_per_s**2) * (x_m - 3e-3)
        p_pa = 6e5 + 1e5 * np.sin(w_rad_per_s * t_s - 0.3)
        force_n = (
            _MASS_KG * a_m_per_s2 + damping_n_s_per_m * v_m_per_s
            + _MODEL.spring_n_per_m * x_m + _AREA_M2 * p_pa + static_n
        )
        observe_force(sup, scfg, x_m, force_n, p_pa, _MASS_KG, _MODEL_N_S_PER_M,
                      _MODEL.spring_n_per_m, _AREA_M2, POSITION_DT_S)
        if n >= warm_up:
            damping_step(est, sup, _MODEL.spring_n_per_m, _AREA_M2)
    return est


def test_the_fit_reads_the_damping_of_the_observed_motion() -> None:
    # A plant at 0.6 of the model's damping (U spans x0.5-2) with a static 15 N (the
    # force constant's error at ~10 bar). The observer's own residual takes its
    # acceleration a tick before force, position and pressure: with the ~149 kg
    # equivalent mass that read m dt w^2 = 375 N s/m less at 8 Hz (1425 for 1800). The
    # fit at the start of the tick reads 1800 to the discretisation's (w dt)^2 ~ 0.3 %
    # (measured 1799.2; the observer's own residual gives 1424.6).
    est = np.zeros(DAMPING_STATE_SIZE)
    assert damping_in_use(est, _MODEL_N_S_PER_M) == _MODEL_N_S_PER_M  # nothing seen
    # 5 ticks of motion are below MIN_SPEED_INFORMATION: still the model's
    est = _fit_observed_motion(1800.0, 15.0, 5)
    assert est[0] < MIN_SPEED_INFORMATION
    assert damping_in_use(est, _MODEL_N_S_PER_M) == _MODEL_N_S_PER_M
    est = _fit_observed_motion(1800.0, 15.0, 500)
    assert est[0] > MIN_SPEED_INFORMATION
    assert damping_in_use(est, _MODEL_N_S_PER_M) == pytest.approx(1800.0, rel=0.003)
    # a damping beyond the a priori range is clamped to it
    est = _fit_observed_motion(0.2 * _MODEL_N_S_PER_M, 0.0, 500)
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
    # Measured: x0.5 -> 0.53, x1 -> 1.03, x2 -> 2.03 of the model (0.4 clamped, 0.85 and
    # 1.87 while the fit took the observer's acceleration a tick late). The closed loop
    # reads ~3 % high (not resolved; the observed motion above reads true). Bands: 8 %.
    light, nominal, heavy = (_estimate_after_step(f) for f in (0.5, 1.0, 2.0))
    assert light < nominal < heavy
    assert light == pytest.approx(0.5 * _MODEL_N_S_PER_M, rel=0.08)
    assert nominal == pytest.approx(_MODEL_N_S_PER_M, rel=0.08)
    assert heavy == pytest.approx(2.0 * _MODEL_N_S_PER_M, rel=0.08)


def test_a_lightly_damped_plant_of_u_does_not_overshoot() -> None:
    # U's plant #287 (T_i 3.5 ms, play 0.003 mm, K_damp x0.52, 9 A): braking on the
    # model's damping left the piston 0.02 mm past its reference, 3.51 % overshoot
    # (U's target 3 %); braking on the estimate: 1.6 %
    plant = campaign_plants(U, 300, 0)[287].overrides(U, Params().plant)
    figures = run_figures("step", plant)
    assert figures["overshoot_5_10_pct"] <= 3.0
    assert figures["rise_5_10_ms"] <= 40.0


def test_a_lightly_damped_plant_of_u_rises_within_its_time_optimal_bound() -> None:
    # U's plant #49 (T_i 7.0 ms, play 0.024 mm, a x1.31, b x0.79, K_damp x0.64, 8.7 A):
    # its time-optimal 5 -> 10 bar rise is 18.24 ms (time_optimal_step, measured once:
    # it takes minutes). Reading the damping 400 N s/m low, the planner braked early:
    # 26.3 ms, 1.44 of it (U's bound 1.4); braking on the damping it has, 24.0 ms.
    plant = campaign_plants(U, 60, 0)[49].overrides(U, Params().plant)
    params, inputs = get_scenario("step").build(with_overrides(Params(), plant))
    sim = Simulation(params, inputs)
    tel = sim.run()
    estimate = damping_in_use(sim.state[S_DAMP_EST : S_DAMP_EST + DAMPING_STATE_SIZE],
                              _MODEL_N_S_PER_M)
    assert estimate == pytest.approx(params.plant.damping_n_s_per_m, rel=0.08)
    (rise_ms,) = [
        step_metrics(tel["t_s"], tel["p_true_bar"], t_step_s=t0, t_end_s=t1, p0_bar=p0,
                     p1_bar=p1).rise_ms
        for t0, t1, p0, p1 in reference_steps(tel["t_s"], tel["p_ref_bar"]) if 0.0 < p0 < p1
    ]
    assert rise_ms <= 1.4 * 18.24
