"""The time-optimal (bang-bang) limit of a plant: against a closed form, the design
notes and the closed loop that must not beat it."""

from __future__ import annotations

import math

import pytest

from bbw.core.analysis.time_optimal import time_optimal_step
from bbw.core.metrics import step_metrics
from bbw.core.params import Params, with_overrides
from bbw.core.simulation import PRESSURE_RATE_HZ, Inputs, simulate


def _double_integrator(play_mm: float) -> Params:
    """No damping, no spring, a fast current loop and lag: a pure mass in the dead zone."""
    return with_overrides(Params(), {
        "plant.damping_n_s_per_m": 0.0, "plant.spring_n_per_m": 0.0,
        "plant.current_bandwidth_hz": 2000.0, "plant.pressure_lag_s": 1e-4,
        "plant.hysteresis_mm": play_mm,
    })


@pytest.mark.parametrize("play_mm", [0.0, 0.05])
def test_reach_from_rest_of_a_pure_mass_is_the_constant_acceleration_time(
    play_mm: float,
) -> None:
    params = _double_integrator(play_mm)
    plant = params.plant
    result = time_optimal_step(params, 0.0, 20.0)
    # to 20 bar the map stops the mass in time, so full current until 0.5 bar is
    # admissible: x = (Q I / M) t^2 / 2 must cover the dead zone, the play and the
    # travel d of 0.5 bar (a d^2 + b d = 0.5 with a = b = 2), and the pressure follows
    # behind the current loop (1 / (2 pi 2 kHz)) and the lag (0.1 ms)
    acc = plant.current_limit_a * plant.force_per_amp_n_per_a / plant.equivalent_mass_kg
    d_mm = (-2.0 + math.sqrt(4.0 + 8.0 * 0.5)) / 4.0
    x_m = (plant.x_dz_mm + play_mm + d_mm) * 1e-3
    expected_ms = 1e3 * (math.sqrt(2 * x_m / acc) + 1 / (2 * math.pi * 2000.0) + 1e-4)
    # within 0.2 ms: semi-implicit Euler at 0.1 ms and the crossing interpolated on 1 ms
    assert result.reach_ms == pytest.approx(expected_ms, abs=0.2)
    assert result.reach_switch_ms[0] >= result.reach_ms, "full current until 0.5 bar"
    # to 10 bar an undamped mass at full speed cannot stop in time: it must brake
    # before 0.5 bar, and the limit comes later
    tight = time_optimal_step(params, 0.0, 10.0)
    assert tight.reach_switch_ms[0] < tight.reach_ms
    assert tight.reach_ms > result.reach_ms


def test_the_nominal_limits_are_those_of_the_design_notes() -> None:
    # docs/design.md §3: a 5->10 bar step cannot rise 10-90 % faster than ~17 ms without
    # overshoot; 0.5 bar from rest not sooner than ~43 ms (both on a 0.5 ms grid there:
    # within 0.5 ms)
    assert time_optimal_step(Params(), 5.0, 10.0).rise_ms == pytest.approx(17.0, abs=0.5)
    assert time_optimal_step(Params(), 0.0, 10.0).reach_ms == pytest.approx(43.0, abs=0.5)


def test_the_closed_loop_does_not_beat_the_limit_and_overshoot_buys_speed() -> None:
    params = Params()
    limit = time_optimal_step(params, 5.0, 10.0)
    # the tuned loop on the 5->10 bar step (a 1 s hold at 5 bar first)
    p_ref = [5.0] * int(PRESSURE_RATE_HZ) + [10.0] * int(PRESSURE_RATE_HZ)
    tel = simulate(params, Inputs(p_ref))
    loop = step_metrics(tel["t_s"], tel["p_true_bar"], t_step_s=1.0, t_end_s=2.0,
                        p0_bar=5.0, p1_bar=10.0)
    assert loop.rise_ms >= limit.rise_ms
    # the plan itself: accelerate, brake, hold, in that order, within the step
    t1, t2 = limit.rise_switch_ms
    assert 0.0 < t1 < t2 < 100.0
    # an admissible overshoot can only shorten the fastest rise
    assert time_optimal_step(params, 5.0, 10.0, max_overshoot_pct=2.0).rise_ms <= limit.rise_ms
    # a slower drive is slower
    weak = with_overrides(params, {"plant.current_limit_a": 8.0})
    assert time_optimal_step(weak, 5.0, 10.0).rise_ms > limit.rise_ms
    assert time_optimal_step(weak, 0.0, 10.0).reach_ms > time_optimal_step(
        params, 0.0, 10.0).reach_ms


def test_bad_steps_are_rejected_and_a_reach_below_the_start_is_nan() -> None:
    with pytest.raises(ValueError, match="p0_bar"):
        time_optimal_step(Params(), 10.0, 5.0)
    assert math.isnan(time_optimal_step(Params(), 5.0, 10.0).reach_ms)
