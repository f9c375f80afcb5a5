"""The kernel's steps one by one: each strategy's 200 Hz and 1 kHz step, the dispatch
the strategy table describes, the supervisor's and the estimator's 200 Hz steps.

The steps are the compiled functions :func:`bbw.core.kernel.advance` calls, called here
on a state vector laid out by :mod:`bbw.core.kernel_state`. Expected values are the
control laws written out (the paper's PI, the map inversion of eq. (13), the hybrid's
bumpless switch), so equalities are exact where the law is the same float operations
and relative to 1e-12 where the test writes them in another order.
"""

from __future__ import annotations

import numpy as np
import pytest

import bbw.core.strategy_steps as steps
from bbw.core.estimator import RLS_STATE_SIZE
from bbw.core.kernel import estimator_step, supervisor_step
from bbw.core.kernel_state import (
    S_CORR,
    S_CORR_INT,
    S_DPID_I,
    S_DPID_U,
    S_DVAR,
    S_EVENT,
    S_MODE,
    S_PHI,
    S_PID,
    S_PLAN,
    S_RLS,
    S_SUP,
    S_XREF,
    S_XTARGET,
    S_ZONE,
    STATE_SIZE,
)
from bbw.core.params import Params, with_overrides
from bbw.core.pressure_map import static_pressure_pa
from bbw.core.rates import PRESSURE_DT_S
from bbw.core.simulation import initial_state, kernel_config, supervisor_config
from bbw.core.strategies import STRATEGIES, STRATEGY_NAMES
from bbw.core.supervisor import (
    FAULT_LEVER,
    FAULT_PRESSURE,
    SUP_EVID,
    SUP_GOOD,
    SUP_STATE_SIZE,
)
from bbw.core.telemetry import ZONE_DEAD, ZONE_OPERATIVE

REL = 1e-12  # the same law in another order of float operations: a few ulps


def _cfg(**overrides: object):
    params = with_overrides(Params(), dict(overrides))
    cfg, coef = kernel_config(params)
    return params, cfg, coef


def _map_si(params: Params) -> tuple[float, float]:
    """The controller model's a (Pa/m^2) and b (Pa/m)."""
    model = params.controller.model
    return model.a_bar_per_mm2 * 1e11, model.b_bar_per_mm * 1e8


# ---------------------------------------------------------------------------------------
# 200 Hz steps of the strategies


def test_cascade_pressure_step_is_the_papers_pi_through_the_map_inverse() -> None:
    params, cfg, _ = _cfg(**{"controller.preset": "paper"})
    a, b = _map_si(params)
    state = np.zeros(STATE_SIZE)
    p_ref, p_meas, x_past_dz = 8e5, 5e5, cfg.m_x_dz_m + 1e-3
    target = steps.cascade_pressure_step(state, cfg, p_ref, p_meas, x_past_dz, a, b)
    error = p_ref - p_meas
    integral = cfg.pi_ki * error * PRESSURE_DT_S
    u = cfg.pi_kp * error + integral
    assert state[S_CORR_INT] == integral
    assert state[S_CORR] == u - p_ref
    # the target is where the model map gives the PI's output (eq. (13) inverted)
    assert static_pressure_pa(target - cfg.m_x_dz_m, a, b) == pytest.approx(u, rel=REL)
    # in the dead zone the integrator holds (Section VI)
    steps.cascade_pressure_step(state, cfg, p_ref, p_meas, 0.5 * cfg.m_x_dz_m, a, b)
    assert state[S_CORR_INT] == integral


def test_hybrid_step_switches_bumplessly_and_back() -> None:
    params, cfg, _ = _cfg(**{"controller.strategy": "hybrid", "controller.preset": "paper"})
    a, b = _map_si(params)
    state = np.zeros(STATE_SIZE)
    x = cfg.m_x_dz_m + 1e-3
    p_ref = 10e5
    below = 0.5 * max(cfg.hyb_switch_fraction * p_ref, cfg.hyb_switch_min_pa)
    target = steps.hybrid_step(state, cfg, p_ref, below, x, a, b)
    assert state[S_MODE] == 0.0  # position control on the map: the target gives p_ref
    assert static_pressure_pa(target - cfg.m_x_dz_m, a, b) == pytest.approx(p_ref, rel=REL)
    assert state[S_CORR_INT] == 0.0
    above = 0.9 * p_ref
    target = steps.hybrid_step(state, cfg, p_ref, above, x, a, b)
    assert state[S_MODE] == 1.0
    # bumpless: the pressure loop starts at p_ref, up to one integrator increment
    one_increment = cfg.pi_ki * (p_ref - above) * PRESSURE_DT_S
    p_target = static_pressure_pa(target - cfg.m_x_dz_m, a, b)
    assert p_target - p_ref == pytest.approx(one_increment, rel=1e-9)
    steps.hybrid_step(state, cfg, 0.5 * cfg.hyb_release_pa, above, x, a, b)
    assert state[S_MODE] == 0.0


@pytest.mark.parametrize("strategy", STRATEGY_NAMES)
def test_rest_step_retracts_the_cascade_and_rests_the_baselines(strategy: str) -> None:
    _, cfg, _ = _cfg(**{"controller.strategy": strategy})
    state = np.ones(STATE_SIZE)
    steps.rest_step(state, cfg)
    assert state[S_CORR_INT] == state[S_CORR] == 0.0
    if strategy == "adaptive-cascade":
        assert state[S_XTARGET] == 0.0 and state[S_DPID_I] == 1.0  # baselines' slots untouched
    else:
        assert state[S_XTARGET] == cfg.rest_position_m
        assert state[S_MODE] == state[S_DPID_I] == state[S_DPID_U] == 0.0
    # only no-retract rests past the reservoir holes
    assert (cfg.rest_position_m > cfg.m_x_dz_m) == (strategy == "no-retract")


@pytest.mark.parametrize("strategy", STRATEGIES, ids=lambda s: s.name)
@pytest.mark.parametrize("pressure_fault", [False, True])
def test_pressure_step_runs_the_step_the_strategy_table_names(strategy, pressure_fault) -> None:
    """The dispatch of :func:`pressure_step` is the table's: the same state, bit for bit,
    as calling the named step (or the map fallback on a pressure fault) directly."""
    params, cfg, _ = _cfg(**{"controller.strategy": strategy.name})
    a, b = _map_si(params)
    rng = np.random.default_rng(7)
    state = rng.uniform(0.0, 1e-3, STATE_SIZE)
    state[S_MODE] = 0.0
    expected = state.copy()
    p_ref, p_meas, x = 8e5, 7.5e5, cfg.m_x_dz_m + 1e-3
    direct = steps.pressure_step(state, cfg, True, pressure_fault, p_ref, p_meas, x, a, b)
    if pressure_fault:
        expected[S_MODE] = 0.0
        expected[S_XTARGET] = steps.position_on_map_step(expected, cfg, p_ref, a, b)
    elif strategy.pressure_step == "direct_pid_step":
        expected[S_DPID_U] = steps.direct_pid_step(expected, cfg, p_ref, p_meas, x)
        expected[S_XTARGET] = x
    else:
        named = getattr(steps, strategy.pressure_step)
        expected[S_XTARGET] = named(expected, cfg, p_ref, p_meas, x, a, b)
    np.testing.assert_array_equal(state, expected)
    assert direct == (strategy.drives_current and not pressure_fault)
    # the estimator runs where the table says
    assert (cfg.est_enabled > 0.0) == strategy.estimator


def test_every_step_the_table_names_exists() -> None:
    for s in STRATEGIES:
        assert callable(getattr(steps, s.pressure_step)), s.pressure_step
    assert [s.name for s in STRATEGIES] == ["adaptive-cascade", "direct-pid", "hybrid",
                                            "no-retract"]  # the order of `bbw compare`
    assert len({s.code for s in STRATEGIES}) == len(STRATEGIES)


# ---------------------------------------------------------------------------------------
# 1 kHz steps


def test_direct_position_step_idles_on_the_piston() -> None:
    state = np.ones(STATE_SIZE)
    state[S_DPID_U] = 3.5
    plan, pid_mem = state[S_PLAN : S_PLAN + 3], state[S_PID : S_PID + 6]
    x_ref, i_ref = steps.direct_position_step(state, plan, pid_mem, 2.5e-3, 4e5)
    assert (x_ref, i_ref) == (2.5e-3, 3.5)  # the PID's current, the piston as reference
    assert list(plan) == [2.5e-3, 0.0, 0.0] and not pid_mem.any()
    assert state[S_XREF] == state[S_XREF + 1] == 2.5e-3


# ---------------------------------------------------------------------------------------
# the supervisor's and the estimator's steps


def _views(state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``state`` with its estimator's and supervisor's slots, as the kernel hands them."""
    return state, state[S_RLS : S_RLS + RLS_STATE_SIZE], state[S_SUP : S_SUP + SUP_STATE_SIZE]


def _start(**overrides: object):
    params, cfg, _ = _cfg(**overrides)
    return initial_state(params), cfg, supervisor_config(params)


def test_supervisor_step_runs_the_fsm_of_fig_8() -> None:
    state, cfg, scfg = _start()
    state[S_CORR_INT] = 1.0
    p_ref, zone, faults = supervisor_step(*_views(state), cfg, scfg, 5e5, 0.0, 0.0)
    assert (p_ref, zone, faults) == (5e5, ZONE_OPERATIVE, 0)
    assert state[S_EVENT] == 0.0 and state[S_CORR_INT] == 0.0  # a new event starts clean
    # hysteresis: below p_on but above p_off stays operative, below p_off releases
    _, zone, _ = supervisor_step(*_views(state), cfg, scfg, 0.75 * cfg.p_on_pa, 0.0, 0.0)
    assert zone == ZONE_OPERATIVE
    _, zone, _ = supervisor_step(*_views(state), cfg, scfg, 0.9 * cfg.p_off_pa, 0.0, 0.0)
    assert zone == ZONE_DEAD and state[S_ZONE] == ZONE_DEAD and state[S_EVENT] == 0.0


def test_supervisor_step_holds_a_bad_lever_sample_and_reports_it() -> None:
    state, cfg, scfg = _start()
    supervisor_step(*_views(state), cfg, scfg, 5e5, 0.0, 0.0)
    p_ref, zone, faults = supervisor_step(*_views(state), cfg, scfg, float("nan"), 0.0, 0.0)
    assert p_ref == 5e5 and zone == ZONE_OPERATIVE
    assert faults == FAULT_LEVER


def test_supervisor_step_falls_back_on_the_good_estimates_at_a_sensor_fault() -> None:
    state, cfg, scfg = _start()
    sup = state[S_SUP:]
    good = (sup[SUP_GOOD], sup[SUP_GOOD + 1])
    state[S_RLS], state[S_RLS + 1] = 9.0, 9.0  # estimates the faulty reading led astray
    sup[SUP_EVID] = FAULT_PRESSURE  # what the pressure check records for a bad reading
    _, _, faults = supervisor_step(*_views(state), cfg, scfg, 5e5, 0.0, 0.0)
    assert faults == FAULT_PRESSURE
    assert (state[S_RLS], state[S_RLS + 1]) == good


def test_estimator_step_adapts_only_when_active_and_excited() -> None:
    state, cfg, _ = _start()
    d_mm = 1.5
    state[S_PHI], state[S_PHI + 1] = d_mm, d_mm**2
    state[S_DVAR] = 10.0 * cfg.est_min_spread_mm2  # excited
    x = cfg.m_x_dz_m + d_mm * 1e-3
    b0, a0 = state[S_RLS], state[S_RLS + 1]
    p_model_bar = b0 * d_mm + a0 * d_mm**2
    p_meas = 1.3 * p_model_bar * 1e5  # a stiffer map than the model's
    before = state.copy()
    estimator_step(*_views(state)[:2], cfg, False, p_meas, x)
    np.testing.assert_array_equal(state, before)  # inactive: nothing moves
    estimator_step(*_views(state)[:2], cfg, True, p_meas, x)
    p_after_bar = state[S_RLS] * d_mm + state[S_RLS + 1] * d_mm**2
    assert p_model_bar < p_after_bar <= p_meas * 1e-5  # towards the reading, not past it
