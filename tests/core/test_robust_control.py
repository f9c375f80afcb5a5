"""The tuned preset at corners of the uncertainty set U (docs/design.md §3.1) that the
earlier design failed: each case names the figure it had then.

The controller keeps its nominal model; only the plant (and its sensors) move. Each run
is a short scenario (step 3.2 s, sweep 31.5 s, knock-off 6.2 s of simulated time).
"""

from __future__ import annotations

import pytest

from bbw.core.kernel_state import S_LAG_S, S_PLAY_H, S_PLAY_M
from bbw.core.params import Params, with_overrides
from bbw.core.play_estimate import compensated_play_m
from bbw.core.simulation import Simulation
from bbw.sessions.runner import run_scenario
from bbw.sessions.scenarios import get_scenario
from bbw.sessions.uncertainty import U, campaign_plants
from bbw.sessions.worst_case import run_figures, sweep_figures

_ENCODER_2UM = {"plant.position_noise_mm": 0.002, "plant.position_quantum_mm": 0.001}


def test_encoder_noise_does_not_saturate_the_current() -> None:
    # 2 um RMS with 1 um quantisation: the earlier loop (7.7 A/um at Nyquist) saturated
    # 72 % of the step run and never settled the 5 -> 10 bar step
    step = run_scenario("step", _ENCODER_2UM).kpis
    # the noise budget (0.74 A/um at Nyquist): ~1.5 A RMS of current noise, so saturation
    # stays where the planner asks for current near the limit (nominal: 0.5 %)
    assert step["current_saturated_pct"] < 5.0
    s = step["step_5_to_10_bar"]
    assert s["rise_ms"] <= 22.0  # the racing figure holds (earlier: 29.4 ms)
    assert s["settling_ms"] <= 60.0
    sweep = run_scenario("sweep", _ENCODER_2UM).kpis
    assert sweep["bandwidth_hz"] >= 20.0 and sweep["peak_db"] <= 1.0  # earlier 3.3 Hz


@pytest.mark.parametrize(
    ("a_factor", "b_factor"), [(2.0, 1.0), (2.0, 2.0), (2.0, 0.5)]
)
def test_first_contact_on_a_stiffer_map(a_factor: float, b_factor: float) -> None:
    # from rest against a map stiffer than the model: planned against twice the estimate,
    # the first contact stays within the 10 % of U's target (earlier 38.6 / 62 / 26 %)
    kpis = run_scenario("step", {
        "plant.a_bar_per_mm2": 2.0 * a_factor, "plant.b_bar_per_mm": 2.0 * b_factor,
    }).kpis["step_0_to_10_bar"]
    assert kpis["overshoot_pct"] <= 10.0
    # the caution costs no dead-zone time: the crossing is planned at near-full current
    assert kpis["reach_0_5_bar_ms"] <= 50.0


@pytest.mark.parametrize("lag_s", [0.008, 0.010])
def test_a_slower_hydraulic_lag_is_estimated(lag_s: float) -> None:
    # T_i 8-10 ms against the model's 5 ms: the on-line lag estimate keeps the 5 -> 10
    # bar step within U's 3 % (earlier 4.1 % and 6.8 %) and the first contact within 10 %
    kpis = run_scenario("step", {"plant.pressure_lag_s": lag_s}).kpis
    assert kpis["step_5_to_10_bar"]["overshoot_pct"] <= 3.0
    assert kpis["step_5_to_10_bar"]["rise_ms"] <= 40.0
    assert kpis["step_0_to_10_bar"]["overshoot_pct"] <= 10.0


def test_the_event_after_a_knock_off_does_not_overshoot() -> None:
    # the estimator learnt the dilated map in the knock-off event; the next (nominal)
    # event overshot 10.9 %. Error-driven forgetting re-learns within its rise.
    result = run_scenario("knock-off")
    assert [e.overshoot_pct <= 5.0 for e in result.events] == [True, True, True]
    assert result.kpis["faults"] == "none"


def test_a_healthy_drive_at_8_a_is_not_a_fault() -> None:
    # a current limit of 8 A is inside U: adopted by the supervisor, not reported
    result = run_scenario("step", {"plant.current_limit_a": 8.0})
    assert result.kpis["faults"] == "none"
    assert result.kpis["step_5_to_10_bar"]["overshoot_pct"] <= 3.0


@pytest.mark.parametrize("lag_s", [0.003, 0.005, 0.010])
def test_the_lag_estimate_is_unbiased_over_u(lag_s: float) -> None:
    # the earlier fit compared the measurement with the estimated map through each lag,
    # so a map not learnt yet read as lag: 12 ms for a 10 ms plant, and 12 ms for every
    # plant after a knock-off. Each candidate now fits its own map (d, d^2).
    params, inputs = get_scenario("step").build(
        with_overrides(Params(), {"plant.pressure_lag_s": lag_s}))
    sim = Simulation(params, inputs)
    sim.run()
    # 15 %: a tenth of an octave; T_i 15 % off moves the lead's zero by as much, which
    # costs less than 1 dB of the pressure loop's response up to its 30 Hz band
    assert abs(sim.state[S_LAG_S] / lag_s - 1.0) <= 0.15


@pytest.mark.parametrize("plant", [
    {"plant.pressure_lag_s": 0.010},  # earlier: the knock-off event 5.5 %
    {"plant.a_bar_per_mm2": 1.0, "plant.b_bar_per_mm": 1.0,  # the soft, damped 8 A drive
     "plant.damping_n_s_per_m": 2.0 * Params().plant.damping_n_s_per_m,
     "plant.current_limit_a": 8.0},  # earlier: 9.5 %
])
def test_no_knock_off_event_exceeds_its_reference_at_corners(plant: dict[str, float]) -> None:
    # the correction integrator and the estimator both answered the softer knocked-off
    # map within the rise and the pressure overshot; a softer map learnt now takes its
    # share out of the integrator, so that it is not counted twice
    result = run_scenario("knock-off", plant)
    assert [round(e.overshoot_pct, 2) <= 5.0 for e in result.events] == [True, True, True]


def test_an_encoder_too_noisy_for_the_spec_is_reported() -> None:
    # 4 um RMS: the 5 -> 10 bar step overshoots 11 % (U's spec: 3 %), so the supervisor
    # must say so; 2 um with 1 um quantisation (the top of U) keeps the spec, reported
    # nowhere, here at U's corner of the slowest lag, widest play and stiffest map
    noisy = run_scenario("step", {**_ENCODER_2UM, "plant.position_noise_mm": 0.004}).kpis
    assert noisy["step_5_to_10_bar"]["overshoot_pct"] > 3.0
    assert "position_sensor" in noisy["faults"]
    corner = {**_ENCODER_2UM, "plant.pressure_lag_s": 0.010, "plant.hysteresis_mm": 0.05,
              "plant.a_bar_per_mm2": 4.0, "plant.b_bar_per_mm": 4.0}
    for scenario in ("step", "sweep"):
        assert run_scenario(scenario, corner).kpis["faults"] == "none"


_QUANTA = {"plant.position_quantum_mm": 0.001, "plant.pressure_quantum_bar": 0.01}


@pytest.mark.parametrize(("plant", "play_mm"), [
    # U's corner T_i 3 ms, no play, 2 um encoder, map x2: the model's 0.01 mm play
    # inverse kicked a play that is not there, +4.6 dB
    ({"plant.pressure_lag_s": 0.003, "plant.hysteresis_mm": 0.0,
      "plant.position_noise_mm": 0.002, "plant.a_bar_per_mm2": 4.0,
      "plant.b_bar_per_mm": 4.0}, 0.0),
    # T_i 10 ms, 0.03 mm of play, map x0.5: the inverse of the model's play left most
    # of it, 9.3 Hz
    ({"plant.pressure_lag_s": 0.010, "plant.hysteresis_mm": 0.03,
      "plant.a_bar_per_mm2": 1.0, "plant.b_bar_per_mm": 1.0}, 0.03),
])
def test_the_sweep_holds_with_the_play_estimated(plant: dict[str, float],
                                                 play_mm: float) -> None:
    params, inputs = get_scenario("sweep").build(
        with_overrides(Params(), {**_QUANTA, **plant}))
    sim = Simulation(params, inputs)
    figures = sweep_figures(sim.run(), params)
    # 0.004 mm: 0.4 of the candidates' grid step (tests/core/test_play_estimate.py);
    # the controller compensates it (beyond the model's play, less its accuracy), as
    # adopted at the plan's last reversal
    assert abs(sim.state[S_PLAY_H] * 1e3 - play_mm) <= 0.004
    compensated_m = compensated_play_m(
        play_mm * 1e-3, params.controller.model.hysteresis_mm * 1e-3)
    assert abs(sim.state[S_PLAY_M] - compensated_m) <= 0.004e-3
    # U's targets for the play (<= 0.02 mm: 15 Hz, 2 dB; up to 0.05 mm: 10 Hz, 6 dB),
    # measured where the coherence is >= 0.8
    bandwidth_hz, peak_db = (15.0, 2.0) if play_mm <= 0.02 else (10.0, 6.0)
    assert figures["bandwidth_hz"] >= bandwidth_hz and figures["peak_db"] <= peak_db


def test_a_hold_does_not_read_as_play() -> None:
    # in the step's holds the piston only jitters with the encoder's noise, where the
    # widest candidate fits best (its play filters the noise): no fit without a moving
    # request, so the model's play stays
    params, inputs = get_scenario("step").build(with_overrides(
        Params(), {**_ENCODER_2UM, "plant.hysteresis_mm": 0.0}))
    sim = Simulation(params, inputs)
    sim.run()
    assert sim.state[S_PLAY_M] == params.controller.model.hysteresis_mm * 1e-3


def _u_plant(index: int) -> dict[str, float]:
    """Plant ``index`` of the README's campaign over U (seed 0, 300 draws)."""
    plant = campaign_plants(U, 300, 0)[index]
    return plant.overrides(U, Params().plant)


def test_the_event_after_a_knock_off_starts_from_the_earned_map() -> None:
    # U's plant #216 (T_i 9.7 ms, b x0.52, K_damp x1.9, 8.6 A): the event after the
    # knock-off began on the map softened by it and overshot 7.2 % (the knock-off's own
    # 3.3 %); it now begins on the estimates the knock-off event began with
    figures = run_figures("knock-off", _u_plant(216))
    assert figures["knock_off_excess_pct"] <= 5.0

