"""The baseline strategies the paper argues against (``controller.strategy``): the
direct PID's design from eq. (7), its compiled form, and how each baseline behaves in
closed loop against the adaptive cascade.

Measured at the defaults (tuned preset), the figures these tests bound:

    scenario        strategy           MSE (bar^2)  overshoot (%)  p at rest (bar)  retracted
    step            adaptive-cascade   2.233        0.28           -                -
    step            direct-pid         3.592        10.4           -                -
    sharp-braking   adaptive-cascade   0.780        0.12           0.009            yes
    sharp-braking   direct-pid         4.828        26.7           0.035            yes
    sharp-braking   hybrid             0.784        0.10           0.009            yes
    sharp-braking   no-retract         0.368        0.11           0.287            no

    direct-pid on sweep (8 +- 0.5 bar): bandwidth 13.7 Hz, resonant peak +7.1 dB
    (adaptive-cascade: 30.9 Hz, +0.6 dB)

So the paper's finding on the direct PID shows as a large overshoot where the dead
zone is crossed fast (26.7 % on sharp-braking, against 0.1 % for the cascade); on the
issue's `step` criterion (overshoot > 25 % or bandwidth < 10 Hz) the honest design does
*not* meet it: 10.4 % and 13.7 Hz. The hybrid ties the cascade when the model map is
right and loses once it is wrong; no-retract tracks better than the cascade (no dead
zone to cross, as the paper concedes for ref. [17]) at the price of a residual pressure
and no fluid compensation.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from bbw.core.baselines import design_direct_pid, preload_travel_m, pressure_plant
from bbw.core.errors import ParameterError
from bbw.core.kernel_state import S_DPID_I, S_MODE, STATE_SIZE
from bbw.core.params import Params, with_overrides
from bbw.core.simulation import Inputs, kernel_config, simulate
from bbw.core.strategies import STRATEGY_NAMES
from bbw.core.strategy_steps import direct_pid_step
from bbw.sessions.runner import run_scenario
from bbw.sessions.scenarios import scenario_names

STRATEGIES = STRATEGY_NAMES
BASELINES = STRATEGIES[1:]


def _run(scenario: str, strategy: str, **overrides: object):
    return run_scenario(scenario, {"controller.strategy": strategy, **overrides})


@pytest.fixture(scope="module")
def sharp() -> dict:
    return {s: _run("sharp-braking", s) for s in STRATEGIES}


@pytest.fixture(scope="module")
def step() -> dict:
    return {s: _run("step", s) for s in STRATEGIES}


# ---------------------------------------------------------------------------------------
# parameters


def test_every_strategy_is_accepted_and_others_are_not() -> None:
    for s in STRATEGIES:
        assert with_overrides(Params(), {"controller.strategy": s}).controller.strategy == s
    with pytest.raises(ParameterError, match="controller.strategy"):
        with_overrides(Params(), {"controller.strategy": "bang-bang"})
    with pytest.raises(ParameterError, match="controller.hybrid_switch_fraction"):
        with_overrides(Params(), {"controller.hybrid_switch_fraction": 1.5})


def test_baseline_parameters_leave_the_cascade_bit_for_bit() -> None:
    base = run_scenario("sharp-braking").telemetry.data
    knobs = {
        "controller.direct_pid_bandwidth_hz": 10.0,
        "controller.direct_pid_working_point_bar": 3.0,
        "controller.hybrid_switch_fraction": 0.9,
        "controller.hybrid_switch_min_bar": 2.0,
        "controller.hybrid_release_bar": 4.0,
        "controller.no_retract_preload_bar": 1.0,
    }
    assert np.array_equal(run_scenario("sharp-braking", knobs).telemetry.data, base)


# ---------------------------------------------------------------------------------------
# the direct PID's design (eq. (7) at 6 bar)


def test_design_meets_its_target_with_margins() -> None:
    model = Params().controller.model
    pid = design_direct_pid(model, bandwidth_hz=15.0, working_point_bar=6.0)
    assert pid.bandwidth_hz == pytest.approx(15.0, abs=0.2)
    assert pid.slope_bar_per_mm == pytest.approx(7.211, rel=1e-3)  # 4 d + 2 at d = 1.303 mm
    assert pid.crossover_hz == pytest.approx(7.6, abs=0.3)
    assert pid.phase_margin_deg > 45.0
    assert pid.gain_margin_db > 8.0
    assert 5.0 < pid.step_overshoot_pct < 20.0  # ~13 %: the linear loop is sound
    d = pid.as_dict()
    assert d["kp_a_per_bar"] == pytest.approx(0.331, rel=0.02)
    assert d["ki_a_per_bar_s"] == pytest.approx(9.32, rel=0.02)
    assert d["kd_a_s_per_bar"] == pytest.approx(0.0164, rel=0.02)


def test_design_zeros_cancel_the_mechanical_poles() -> None:
    model = Params().controller.model
    pid = design_direct_pid(model, bandwidth_hz=15.0, working_point_bar=6.0)
    zeros = np.sort_complex(np.roots([pid.kd_a_s_per_pa, pid.kp_a_per_pa, pid.ki_a_per_pa_s]))
    plant = pressure_plant(model, 6.0, dt_s=None)
    poles = np.asarray(control.poles(plant))
    mech = np.sort_complex(poles[np.abs(poles) < 100.0])  # 3.79 Hz pair, damping 0.42
    np.testing.assert_allclose(zeros, mech, rtol=1e-9)
    assert abs(mech[0]) / (2 * math.pi) == pytest.approx(3.794, abs=0.01)
    # the static gain is Q_eq / A_mc reduced by the spring: 4.72 bar/A
    assert control.dcgain(plant) * 1e-5 == pytest.approx(4.723, rel=1e-3)


def test_design_rejects_an_unreachable_bandwidth() -> None:
    model = Params().controller.model
    with pytest.raises(ValueError, match="bandwidth"):
        design_direct_pid(model, bandwidth_hz=150.0, working_point_bar=6.0)
    with pytest.raises(ValueError, match="30 Hz"):  # only a marginal loop gets there
        design_direct_pid(model, bandwidth_hz=30.0, working_point_bar=6.0)
    # within the parameter's bounds but not on this model: a ParameterError naming it
    params = with_overrides(Params(), {
        "controller.strategy": "direct-pid", "controller.direct_pid_bandwidth_hz": 25.0,
        "controller.model.pressure_lag_s": 0.05,
    })
    with pytest.raises(ParameterError, match="controller.direct_pid_bandwidth_hz"):
        kernel_config(params)


def test_compiled_direct_pid_is_its_transfer_function() -> None:
    params = with_overrides(Params(), {"controller.strategy": "direct-pid"})
    cfg, _ = kernel_config(params)
    pid = design_direct_pid(params.controller.model, bandwidth_hz=15.0, working_point_bar=6.0)
    # small errors (no saturation), piston past the dead zone (integrating)
    rng = np.random.default_rng(3)
    error_pa = np.concatenate([[0.0], rng.normal(0.0, 0.2e5, 199)])
    state = np.zeros(STATE_SIZE)
    out = np.array([
        direct_pid_step(state, cfg, 6e5 + e, 6e5, cfg.m_x_dz_m + 1e-3) for e in error_pa
    ])
    _, expected = control.forced_response(pid.discrete_tf(), U=error_pa)
    np.testing.assert_allclose(out, np.asarray(expected).ravel(), rtol=1e-9, atol=1e-12)
    assert state[S_MODE] == 1.0


def test_compiled_direct_pid_holds_its_integrator_in_the_dead_zone_and_at_the_limit() -> None:
    cfg, _ = kernel_config(with_overrides(Params(), {"controller.strategy": "direct-pid"}))
    state = np.zeros(STATE_SIZE)
    for _ in range(20):  # 10 bar of error with the piston before the reservoir holes
        u = direct_pid_step(state, cfg, 10e5, 0.0, 0.5 * cfg.m_x_dz_m)
    assert state[S_DPID_I] == 0.0
    assert u == pytest.approx(cfg.dpid_kp * 10e5)  # P only: no kick at switch-on, no I
    for _ in range(50):  # a huge error past the dead zone: saturated, integrator held
        u = direct_pid_step(state, cfg, 100e5, 0.0, cfg.m_x_dz_m + 1e-3)
    assert u == cfg.m_current_limit_a
    assert state[S_DPID_I] == 0.0


# ---------------------------------------------------------------------------------------
# closed loop


@pytest.mark.parametrize("scenario", scenario_names())
def test_every_strategy_runs_every_scenario(scenario: str) -> None:
    for s in STRATEGIES:
        tel = _run(scenario, s).telemetry
        assert np.all(np.isfinite(tel.data)), (scenario, s)
        # the plant's pressure (a faulty sensor may read anything in its range)
        assert tel["p_true_bar"].max() < 60.0, (scenario, s)


@pytest.mark.parametrize("strategy", BASELINES)
def test_chunked_stepping_equals_one_call(strategy: str) -> None:
    from bbw.core.simulation import Simulation

    params = with_overrides(Params(), {"controller.strategy": strategy,
                                       "plant.pressure_noise_bar": 0.02, "scenario.seed": 4})
    p = np.zeros(400)
    p[20:120] = 8.0
    p[180:300] = np.linspace(1.0, 12.0, 120)
    whole = simulate(params, Inputs(p))
    sim = Simulation(params, Inputs(p))
    parts = [sim.step(n).data for n in [7] * 58]
    assert np.array_equal(np.concatenate(parts), whole.data)


def test_direct_pid_overshoots_where_the_cascade_does_not(step: dict, sharp: dict) -> None:
    cascade, direct = step["adaptive-cascade"].kpis, step["direct-pid"].kpis
    # step 0 -> 10 bar: 10.4 % against 0.3 %; 5 -> 10 bar: 7.4 % against 0.1 %
    assert direct["step_0_to_10_bar"]["overshoot_pct"] == pytest.approx(10.4, abs=3.0)
    assert direct["step_5_to_10_bar"]["overshoot_pct"] == pytest.approx(7.4, abs=3.0)
    assert cascade["step_0_to_10_bar"]["overshoot_pct"] < 1.0
    # sharp braking, the dead zone crossed at speed: 26.7 % (the paper's "big overshoot")
    assert sharp["direct-pid"].kpis["max_overshoot_pct"] > 22.0
    assert sharp["adaptive-cascade"].kpis["max_overshoot_pct"] < 1.0


def test_direct_pid_small_signal_bandwidth() -> None:
    direct = _run("sweep", "direct-pid").kpis
    cascade = _run("sweep", "adaptive-cascade").kpis
    # designed for 15 Hz at 6 bar; measured at 8 +- 0.5 bar: 13.7 Hz with +7.1 dB of
    # resonance (the play of the map eats phase the linear design did not count)
    assert direct["bandwidth_hz"] == pytest.approx(13.7, abs=1.5)
    assert direct["peak_db"] > 4.0
    assert cascade["bandwidth_hz"] > 2 * direct["bandwidth_hz"]
    assert cascade["peak_db"] < 1.0


def test_sharp_braking_mse_ranking(sharp: dict) -> None:
    mse = {s: r.kpis["mse_bar2"] for s, r in sharp.items()}
    assert mse["adaptive-cascade"] < mse["direct-pid"] / 4  # 1.03 against 4.83
    # with the right map the hybrid is the cascade without adaptation (0.78); the cascade
    # pays for planning its first contact against a map twice as stiff as its estimate
    # (it cannot exclude one: the uncertainty set spans a, b x0.5-2), at most 40 %
    assert mse["hybrid"] < mse["adaptive-cascade"] < 1.4 * mse["hybrid"]
    # no-retract never crosses the dead zone and tracks better (0.37): its costs are
    # the residual pressure and the fluid compensation, not the MSE
    assert mse["no-retract"] < 0.6 * mse["adaptive-cascade"]


def test_hybrid_suffers_from_a_wrong_map_the_cascade_adapts_to() -> None:
    wrong = {"controller.model.a_bar_per_mm2": 2.6}  # 30 % too stiff
    # after the first event (which the cascade plans against a map twice its estimate,
    # the caution of the first contact) the cascade has adapted and the hybrid has not
    cascade = _run("sharp-braking", "adaptive-cascade", **wrong).events[1:]
    hybrid = _run("sharp-braking", "hybrid", **wrong).events[1:]
    assert np.mean([e.mse_bar2 for e in hybrid]) > 1.15 * np.mean([e.mse_bar2 for e in cascade])


def test_hybrid_switches_to_pressure_control() -> None:
    wrong = {"controller.model.a_bar_per_mm2": 2.6, "controller.preset": "paper"}
    never = {**wrong, "controller.hybrid_switch_min_bar": 20.0}
    for overrides, closed in ((wrong, True), (never, False)):
        tel = _run("step", "hybrid", **overrides).telemetry
        hold = (tel["t_s"] > 1.0) & (tel["t_s"] < 1.2)  # end of the 10 bar hold
        err = abs(float(np.mean(tel["p_bar"][hold])) - 10.0)
        # pressure control removes the map error; position control on the map keeps it
        assert (err < 0.1) if closed else (err > 0.5), (overrides, err)


def test_baselines_without_estimator_do_not_adapt() -> None:
    for s in ("direct-pid", "hybrid"):
        tel = _run("adaptation", s).telemetry
        assert np.ptp(tel["a_hat_bar_per_mm2"]) == 0.0 and np.ptp(tel["b_hat_bar_per_mm"]) == 0.0
    tel = _run("adaptation", "no-retract").telemetry
    assert np.ptp(tel["a_hat_bar_per_mm2"]) > 0.1  # the cascade's estimator, as configured


def test_no_retract_holds_a_preload_and_never_retracts(sharp: dict) -> None:
    x_dz = Params().plant.x_dz_mm
    for s, r in sharp.items():
        tel = r.telemetry
        first_end = int(np.flatnonzero(tel.event_index == 0)[-1]) + 1
        rest = np.arange(len(tel)) >= first_end
        rest &= tel.event_index == -1
        idle = rest & (tel["p_ref_bar"] == 0.0)
        residual = float(np.mean(tel["p_bar"][idle]))
        if s == "no-retract":
            assert tel["x_mm"][rest].min() > x_dz
            assert residual == pytest.approx(0.3, abs=0.05)  # the 0.3 bar preload: 0.287
            assert tel["p_bar"][idle][-1] == pytest.approx(0.3, abs=0.03)
        else:
            assert tel["x_mm"][rest].min() < x_dz, s
            assert residual < 0.05, s
    # the rest position: x_dz plus the model-map travel of 0.3 bar
    model = Params().controller.model
    rest_x = x_dz + 1e3 * preload_travel_m(model, 0.3)
    tel = sharp["no-retract"].telemetry
    assert tel["x_mm"][-1] == pytest.approx(rest_x, abs=0.02)
