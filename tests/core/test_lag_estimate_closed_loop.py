"""The on-line lag estimate in the closed loop of the tuned preset, on plants of the
uncertainty set U (docs/design.md §3.1) running the ``sweep`` scenario: what it reads
comes from the plant's measurements only, with the controller's model nominal
(T_i* 5 ms, play 0.01 mm)."""

from __future__ import annotations

import pytest

from bbw.core.kernel_state import S_LAG_S
from bbw.core.lag_estimate import LAG_CANDIDATES_S
from bbw.core.params import Params, with_overrides
from bbw.core.rates import PRESSURE_DT_S
from bbw.core.simulation import Simulation
from bbw.sessions.scenarios import get_scenario

#: U's plant #87 (seed 0): slow lag, almost no play, soft and heavily damped, noisy.
SLOW_LAG_NO_PLAY = {
    "plant.pressure_lag_s": 0.00886, "plant.hysteresis_mm": 0.000727,
    "plant.position_noise_mm": 0.001436, "plant.pressure_noise_bar": 0.01992,
    "plant.a_bar_per_mm2": 1.997, "plant.b_bar_per_mm": 1.317,
    "plant.damping_n_s_per_m": 5441.0, "plant.current_limit_a": 9.195,
}
#: U's plant #96 (seed 0): slow lag, a play of 0.018 mm (the model's 0.01 mm).
SLOW_LAG_WIDER_PLAY = {
    "plant.pressure_lag_s": 0.009834, "plant.hysteresis_mm": 0.01824,
    "plant.position_noise_mm": 0.000167, "plant.pressure_noise_bar": 0.0329,
    "plant.a_bar_per_mm2": 2.7, "plant.b_bar_per_mm": 1.675,
    "plant.damping_n_s_per_m": 2011.0,
}


def _lag_in_sweep_s(plant: dict[str, float], t_s: float, seed: int = 0) -> float:
    overrides = {**plant, "plant.position_quantum_mm": 0.001,
                 "plant.pressure_quantum_bar": 0.01, "scenario.seed": seed}
    params, inputs = get_scenario("sweep").build(with_overrides(Params(), overrides))
    sim = Simulation(params, inputs)
    sim.step(round(t_s / PRESSURE_DT_S))
    return float(sim.state[S_LAG_S])


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_a_first_contact_on_a_slow_ramp_leaves_the_model_lag(seed: int) -> None:
    """The sweep starts on a 0 -> 8 bar ramp over 0.5 s: its ~30 transient ticks do not
    tell the lags apart, and the pressure noise (0.02 bar) decides which candidate fits
    best. The estimate moves only towards a candidate that fits significantly better, so
    it stays between the grid points around the model's 5 ms and the plant's 8.86 ms
    (3.6-10.5 ms); it had run to the grid's edges (2.5 or 15 ms on seeds 1-4) and, read at
    15 ms, held the plant's sweep at 11 Hz."""
    lag_s = _lag_in_sweep_s(SLOW_LAG_NO_PLAY, 1.0, seed)
    assert LAG_CANDIDATES_S[1] <= lag_s <= LAG_CANDIDATES_S[4]


def test_a_play_wider_than_the_model_is_not_read_as_lag() -> None:
    """The regressors follow the play estimate in full: with the inverse's play (the
    estimate less its 5 um margin) the lag estimate read the margin as lag and ran to the
    grid's 15 ms on this 9.83 ms plant. Within 10 % (the grid's interpolation between
    10.5 and 7.3 ms points plus the noise of a 60 s sweep)."""
    assert _lag_in_sweep_s(SLOW_LAG_WIDER_PLAY, 59.0) == pytest.approx(0.009834, rel=0.10)
