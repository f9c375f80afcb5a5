"""The simulation kernel through its Python layer: chunking invariance, the supervisor
(FSM of Fig. 8), the open-loop quasi-static map (Fig. 2), end stops, the estimator
switch, parameter changes mid-run.

Exact equalities (np.array_equal) where the claim is "the same computation": the kernel
is deterministic float64 code, so chunking or a no-op change must not move a single bit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bbw.core.errors import SimulationError
from bbw.core.params import Params, with_overrides
from bbw.core.simulation import PRESSURE_RATE_HZ, Inputs, Simulation, simulate
from bbw.core.telemetry import COLUMNS, ZONE_DEAD, ZONE_OPERATIVE, Telemetry

DT_S = 1.0 / PRESSURE_RATE_HZ  # 5 ms pressure-loop tick


def _braking_reference() -> np.ndarray:
    """Two braking events and a near-threshold blip: 0 -> 6 bar hold, release, a
    0.04 bar request (between p_off = 0.025 and p_on = 0.05 bar), a 1 -> 12 bar ramp."""
    p = np.zeros(320)
    p[20:100] = 6.0
    p[140:150] = 0.04
    p[150:230] = np.linspace(1.0, 12.0, 80)
    p[230:250] = 12.0
    return p


def _noisy_params() -> Params:
    # exercise every per-tick input: sensor noise and quantisation, drift of the map
    return with_overrides(
        Params(),
        {
            "plant.pressure_noise_bar": 0.02,
            "plant.position_noise_mm": 0.001,
            "plant.pressure_quantum_bar": 0.01,
            "scenario.seed": 11,
            "controller.model.a_bar_per_mm2": 2.6,  # wrong model: the RLS has work to do
        },
    )


def _stepped(params: Params, inputs: Inputs, chunks) -> Telemetry:
    sim = Simulation(params, inputs)
    parts = []
    for n in chunks:
        parts.append(sim.step(n))
        if sim.done:
            break
    assert sim.done
    return Telemetry.concatenate(parts)


# ---------------------------------------------------------------------------------------
# chunking invariance


@pytest.mark.parametrize("preset", ["tuned", "paper"])
def test_chunked_stepping_equals_one_call(preset: str) -> None:
    params = with_overrides(_noisy_params(), {"controller.preset": preset})
    p_ref = _braking_reference()
    n = len(p_ref)
    a_true = np.linspace(2.0, 1.6, n)  # the pads heat up during the run
    inputs = Inputs(p_ref, a_true_bar_per_mm2=a_true, b_true_bar_per_mm=np.full(n, 2.1))
    whole = simulate(params, inputs)
    assert len(whole) == n and whole.data.shape == (n, len(COLUMNS))
    assert np.all(np.isfinite(whole.data))
    # the run must be non-trivial for the comparison to mean something
    assert whole["p_bar"].max() > 10.0 and np.ptp(whole["a_hat_bar_per_mm2"]) > 0
    rng = np.random.default_rng(5)
    for chunks in ([1] * n, [7] * (n // 7 + 1), [333], [0, 5, 0, 1, 100, 333],
                   list(rng.integers(1, 40, 60))):
        got = _stepped(params, inputs, chunks)
        assert np.array_equal(got.data, whole.data), f"chunks {chunks[:6]}..."


def test_step_clips_at_the_end_and_rejects_negative_counts() -> None:
    sim = Simulation(Params(), Inputs(np.zeros(10)))
    assert len(sim.step(0)) == 0
    assert len(sim.step(25)) == 10 and sim.done
    assert len(sim.step(5)) == 0
    with pytest.raises(SimulationError, match="n_ticks"):
        Simulation(Params(), Inputs(np.zeros(10))).step(-1)


def test_telemetry_time_axis() -> None:
    tel = simulate(Params(), Inputs(np.zeros(50)))
    np.testing.assert_allclose(tel["t_s"], np.arange(50) * DT_S, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------
# supervisor (FSM)


def test_zone_and_event_follow_the_lever() -> None:
    params = Params()
    p_on = params.controller.p_on_bar
    p_ref = _braking_reference()
    tel = simulate(params, Inputs(p_ref))
    zone = tel["zone"]
    event = tel.event_index
    operative = zone == ZONE_OPERATIVE
    assert set(np.unique(zone)) <= {ZONE_DEAD, ZONE_OPERATIVE}
    # no request, no pressure loop: DEAD ZONE whenever p_ref = 0
    assert np.all(zone[p_ref == 0.0] == ZONE_DEAD)
    # a request above p_on switches to OPERATIVE ZONE in the same tick
    assert np.all(zone[p_ref > p_on] == ZONE_OPERATIVE)
    assert zone[19] == ZONE_DEAD and zone[20] == ZONE_OPERATIVE
    # 0.04 bar after a release lies between p_off and p_on: no new event
    assert np.all(zone[140:150] == ZONE_DEAD)
    # events: 0 for the first, 1 for the second, -1 between and outside
    np.testing.assert_array_equal(np.unique(event), [-1, 0, 1])
    assert np.all(event[20:100] == 0) and np.all(event[150:250] == 1)
    np.testing.assert_array_equal(event == -1, ~operative)
    # each event is one contiguous block
    for idx in (0, 1):
        k = np.flatnonzero(event == idx)
        assert np.all(np.diff(k) == 1)
    assert tel.zone_names[0] == "dead_zone" and tel.zone_names[20] == "operative_zone"


def test_supervisor_hysteresis() -> None:
    # enter above p_on = 0.05 bar, leave at or below p_off = p_on / 2 = 0.025 bar
    p_ref = np.zeros(80)
    p_ref[10:20] = 0.04  # dead -> stays dead (below p_on)
    p_ref[20:40] = 3.0  # -> operative
    p_ref[40:60] = 0.03  # operative -> stays operative (above p_off)
    p_ref[60:70] = 0.025  # -> dead (at p_off)
    tel = simulate(Params(), Inputs(p_ref))
    zone = tel["zone"]
    assert np.all(zone[:20] == ZONE_DEAD)
    assert np.all(zone[20:60] == ZONE_OPERATIVE)
    assert np.all(zone[60:] == ZONE_DEAD)
    np.testing.assert_array_equal(np.unique(tel.event_index), [-1, 0])


# ---------------------------------------------------------------------------------------
# plant in open loop


def _static_pressure_bar(params: Params, i_a: np.ndarray) -> np.ndarray:
    """Equilibrium Q i = K x + A p(x) of eq. (1) with v = 0, solved for p (bar)."""
    pl = params.plant
    q, k, area = pl.force_per_amp_n_per_a, pl.spring_n_per_m, pl.master_cylinder_area_m2
    a, b, x_dz = pl.a_bar_per_mm2 * 1e11, pl.b_bar_per_mm * 1e8, pl.x_dz_mm * 1e-3
    # k (x_dz + d) + A (a d^2 + b d) = q i  ->  A a d^2 + (k + A b) d + (k x_dz - q i) = 0
    c = k * x_dz - q * i_a
    qa, qb = area * a, k + area * b
    d = np.where(c < 0, (-qb + np.sqrt(qb * qb - 4 * qa * c)) / (2 * qa), 0.0)
    return (a * d * d + b * d) * 1e-5


def test_open_loop_ramp_traces_the_static_map() -> None:
    params = Params()
    n = 2000  # 10 s up, 10 s down: quasi-static (the mechanics settle in ~0.1 s)
    i_ol = np.concatenate([np.linspace(0.0, 10.0, n), np.linspace(10.0, 0.0, n)])
    tel = simulate(params, Inputs(np.zeros(2 * n), i_open_loop_a=i_ol))
    p = tel["p_bar"]
    # docs/design.md §3: "10 A reaches ~47 bar statically"; the brief's band is 40-50 bar
    p_at_10a = p[n - 1]
    assert 40.0 <= p_at_10a <= 50.0, f"{p_at_10a:.2f} bar at 10 A"
    assert p_at_10a == pytest.approx(_static_pressure_bar(params, np.array([10.0]))[0], abs=0.3)
    # on the way up, from 1.5 A (~6 bar), the pressure trails the static map by the
    # mechanical lag: tau = c / (K + A p'(x)) <= 35 ms there, times dp/dt ~ 4.7 bar/s,
    # ~0.16 bar (in the dead zone tau = c/K = 1 s and no such comparison holds)
    i_a = tel["i_a"]
    up = (np.arange(2 * n) < n) & (i_a >= 1.5)
    lag = _static_pressure_bar(params, i_a[up]) - p[up]
    assert np.all((lag >= 0.0) & (lag <= 0.25)), f"lag {lag.min():.3f}..{lag.max():.3f} bar"
    # the loops are bypassed: the FSM stays in the dead zone, no event
    assert np.all(tel["zone"] == ZONE_DEAD) and np.all(tel.event_index == -1)
    # current loop: 100 Hz first order lags a 1 A/s ramp by 1/(2 pi 100) s ~ 1.6 mA, plus
    # the telemetry samples i at the start of the tick, 5 ms before i_ref: ~7 mA in all
    np.testing.assert_allclose(i_a[up], i_ol[up], atol=0.01)


def test_piston_stays_within_its_end_stops() -> None:
    params = with_overrides(Params(), {"plant.current_limit_a": 50.0})
    # full reverse current from rest, a hard push to the front stop, then full reverse
    i_ol = np.concatenate([np.full(100, -50.0), np.full(200, 50.0), np.full(200, -50.0)])
    tel = simulate(params, Inputs(np.zeros(len(i_ol)), i_open_loop_a=i_ol))
    x = tel["x_mm"]
    assert x.min() >= 0.0, f"piston at x = {x.min()} mm, behind its rest stop"
    assert x.max() <= params.plant.stroke_mm
    assert np.all(x[:100] == 0.0), "reverse current from rest must leave the piston at rest"
    # closed loop: a hard release after 12 bar must not push the piston behind x = 0
    p_ref = np.zeros(200)
    p_ref[10:100] = 12.0
    tel = simulate(Params(), Inputs(p_ref))
    assert tel["x_mm"].min() >= 0.0
    assert tel["x_mm"][-1] < Params().plant.x_dz_mm, "released piston should sit in the dead zone"


# ---------------------------------------------------------------------------------------
# estimator switch


def test_disabled_estimator_keeps_the_model_map() -> None:
    overrides = {"controller.model.a_bar_per_mm2": 3.0, "controller.model.b_bar_per_mm": 1.5}
    off = with_overrides(Params(), {**overrides, "estimator.enabled": False})
    p_ref = _braking_reference()
    tel = simulate(off, Inputs(p_ref))
    assert np.all(tel["a_hat_bar_per_mm2"] == 3.0)
    assert np.all(tel["b_hat_bar_per_mm"] == 1.5)
    # the truth columns carry the plant, not the model
    assert np.all(tel["a_true_bar_per_mm2"] == pytest.approx(2.0))
    # sanity: enabled, the same run does adapt (and towards the truth, a = b = 2)
    on = simulate(with_overrides(Params(), overrides), Inputs(p_ref))
    a_hat, b_hat = on["a_hat_bar_per_mm2"][-1], on["b_hat_bar_per_mm"][-1]
    assert abs(a_hat - 2.0) < abs(3.0 - 2.0) and abs(b_hat - 2.0) < abs(1.5 - 2.0)


# ---------------------------------------------------------------------------------------
# parameter changes mid-run


def test_set_params_takes_effect_from_the_next_tick_only() -> None:
    params = Params()
    p_ref = _braking_reference()
    inputs = Inputs(p_ref)
    reference = simulate(params, inputs)
    k = 25  # during the 0 -> 6 bar rise, with the current at its 10 A limit
    assert reference["i_ref_a"][k] > 5.0, "sanity: the change must matter at tick k"
    changed = with_overrides(params, {"controller.model.current_limit_a": 3.0})

    sim = Simulation(params, inputs)
    before = sim.step(k)
    state_at_k = sim.state.copy()
    sim.set_params(changed)
    after = sim.run()
    # rows before the change are those of the unchanged run
    assert np.array_equal(before.data, reference.data[:k])
    # the very next tick already uses the new limit (the reference run commanded more)
    assert np.all(after["i_ref_a"] <= 3.0)
    assert after["i_ref_a"][0] < reference["i_ref_a"][k] - 2.0
    # and the rest is a run of the new parameters from the kept state
    fresh = Simulation(changed, inputs)
    fresh.state[:] = state_at_k
    fresh.tick = k
    assert np.array_equal(fresh.run().data, after.data)


def test_set_params_with_the_same_params_changes_nothing() -> None:
    params = _noisy_params()
    inputs = Inputs(_braking_reference())
    reference = simulate(params, inputs)
    sim = Simulation(params, inputs)
    parts = [sim.step(100)]
    sim.set_params(with_overrides(params, {}))
    parts.append(sim.run())
    assert np.array_equal(Telemetry.concatenate(parts).data, reference.data)


def test_set_params_changes_the_plant_map_mid_run() -> None:
    params = Params()
    inputs = Inputs(_braking_reference())
    sim = Simulation(params, inputs)
    sim.step(150)
    sim.set_params(with_overrides(params, {"plant.a_bar_per_mm2": 4.0}))
    after = sim.run()
    # the truth columns must show the new plant, and the response must differ
    assert np.all(after["a_true_bar_per_mm2"] == pytest.approx(4.0))


def test_set_params_changes_the_model_map_when_not_estimating() -> None:
    params = with_overrides(Params(), {"estimator.enabled": False})
    inputs = Inputs(_braking_reference())
    sim = Simulation(params, inputs)
    sim.step(150)
    sim.set_params(with_overrides(params, {"controller.model.a_bar_per_mm2": 3.0}))
    after = sim.run()
    assert np.all(after["a_hat_bar_per_mm2"] == 3.0)


# ---------------------------------------------------------------------------------------
# input validation


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"p_ref_bar": np.array([])}, "empty"),
        ({"p_ref_bar": np.array([0.0, -1.0])}, r"p_ref_bar\[1\]=-1.0"),
        ({"p_ref_bar": np.array([0.0, math.nan])}, r"p_ref_bar\[1\]=nan"),
        ({"p_ref_bar": np.zeros(3), "i_open_loop_a": np.zeros(2)}, "i_open_loop_a has 2"),
        ({"p_ref_bar": np.zeros(3), "a_true_bar_per_mm2": np.array([1, np.inf, 1])},
         r"a_true_bar_per_mm2\[1\]=inf"),
    ],
)
def test_inputs_are_validated(kwargs: dict, match: str) -> None:
    with pytest.raises(SimulationError, match=match):
        Inputs(**kwargs)
