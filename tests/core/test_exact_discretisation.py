"""The run's discretisations without python-control (issue 12): a run designs its
position controller and filters its drift and lever noise with numpy and numba only.

- the zero-order hold of the position plant (:func:`position_plant_response`, from the
  matrix exponential) against its closed form by partial fractions,
  ``G(z) = sum r_i/p_i (e^{p_i T} - 1)/(z - e^{p_i T})``, with real and with complex
  mechanical poles;
- the Tustin response of the controller (:meth:`PositionController.discrete_response`)
  against the compiled controller's own sections (:meth:`coefficients` multiplied out);
- python-control's ``c2d`` against both, within its own polynomial round trip's error,
  and the design's gain against the one ``c2d`` gave;
- :func:`first_order_filter` against ``scipy.signal.lfilter``, to the bit.
"""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest
from scipy import signal

from bbw.core.first_order_filter import first_order_filter
from bbw.core.params import Params, PlantParams
from bbw.core.position_loop import (
    POSITION_DT_S,
    design_position_controller,
    position_plant,
    position_plant_response,
)

# the design band (the crossover is 30 Hz); above it the loop gain is small and the
# partial fractions below cancel (their error grows to 3e-11 at 500 Hz)
FREQUENCIES_HZ = (1.0, 10.0, 30.0, 100.0)
# map slopes, bar/mm: the dead zone (real mechanical poles) up to 40 (complex poles)
SLOPES_BAR_PER_MM = (0.0, 6.633, 10.0, 40.0)


#: The controller's model and its position controller, at the defaults.
MODEL = Params().controller.model
CTRL = design_position_controller(MODEL, crossover_hz=Params().controller.position_crossover_hz)


def _z(f_hz: float) -> complex:
    return cmath.exp(2j * math.pi * f_hz * POSITION_DT_S)


def _partial_fractions(model: PlantParams, slope_bar_per_mm: float, z: complex) -> complex:
    """The hold equivalent of ``Q w_i / ((M s^2 + c s + k)(s + w_i))``, pole by pole."""
    m, c = model.equivalent_mass_kg, model.damping_n_s_per_m
    k = model.spring_n_per_m + model.master_cylinder_area_m2 * slope_bar_per_mm * 1e8
    w_i = 2 * math.pi * model.current_bandwidth_hz
    root = cmath.sqrt(c * c - 4 * m * k)
    poles = ((-c + root) / (2 * m), (-c - root) / (2 * m), complex(-w_i))
    total = 0j
    for i, p in enumerate(poles):
        others = [q for j, q in enumerate(poles) if j != i]
        residue = model.force_per_amp_n_per_a * w_i / m / ((p - others[0]) * (p - others[1]))
        e = cmath.exp(p * POSITION_DT_S)
        total += residue / p * (e - 1) / (z - e)
    return total


@pytest.mark.parametrize("slope", SLOPES_BAR_PER_MM)
def test_the_hold_equivalent_is_the_partial_fraction_closed_form(slope: float) -> None:
    for f_hz in FREQUENCIES_HZ:
        z = _z(f_hz)
        # 1e-11: the two agree to 1.6e-12 (measured); the fractions' sum cancels more as
        # the frequency rises, and the slow pole (1 Hz) divides by 1 - e^{pT} ~ 1e-3
        assert position_plant_response(MODEL, slope, z) == pytest.approx(
            _partial_fractions(MODEL, slope, z), rel=1e-11)


def test_the_tustin_response_is_the_compiled_controllers() -> None:
    kp, kih, b0, b1, a1, c0, c1, d1 = CTRL.coefficients()
    num = kp * np.polymul(np.polymul([1 + kih, kih - 1], [b0, b1]), [c0, c1])
    den = np.polymul(np.polymul([1.0, -1.0], [1.0, a1]), [1.0, d1])
    for f_hz in (*FREQUENCIES_HZ, 400.0):
        z = _z(f_hz)
        # 1e-11: measured 2.5e-12 at 1 Hz, where the polynomials' zeros and poles near
        # z = 1 cancel (the product form of discrete_response does not)
        assert CTRL.discrete_response(z) == pytest.approx(
            np.polyval(num, z) / np.polyval(den, z), rel=1e-11)


def test_python_control_agrees_within_its_round_trip() -> None:
    # c2d goes through tf -> ss -> tf: 2e-10 to 5e-9 relative in this band (measured),
    # hence 2e-8; the exact forms above agree with each other 1000x closer
    c_z = CTRL.discrete_tf()
    for slope in SLOPES_BAR_PER_MM:
        g_z = position_plant(MODEL, slope)
        for f_hz in FREQUENCIES_HZ:
            z = _z(f_hz)
            assert position_plant_response(MODEL, slope, z) == pytest.approx(g_z(z), rel=2e-8)
            assert CTRL.discrete_response(z) == pytest.approx(complex(c_z(z)), rel=2e-8)
    # the design's gain: 1 / |C G| at the crossover, as it was computed with c2d (the
    # change, 4.5e-10, moves a run's telemetry as much as one ulp of k_p does)
    w_c = 2 * math.pi * Params().controller.position_crossover_hz
    unit = CTRL.discrete_tf() / CTRL.kp_a_per_m * position_plant(MODEL, 0.0)
    kp_c2d = 1.0 / abs(unit(cmath.exp(1j * w_c * POSITION_DT_S)))
    assert CTRL.kp_a_per_m == pytest.approx(kp_c2d, rel=2e-9)


@pytest.mark.parametrize(("decay", "gain", "y0"), [(0.999, 1.0, 3.5), (0.8, 0.2, 0.0)])
def test_first_order_filter_is_lfilter_to_the_bit(decay: float, gain: float, y0: float) -> None:
    x = np.random.default_rng(3).standard_normal(5000)
    want, _ = signal.lfilter([gain], [1.0, -decay], x, zi=[decay * y0])
    np.testing.assert_array_equal(first_order_filter(x, decay, gain=gain, y0=y0), want)
    assert first_order_filter(np.empty(0), decay).shape == (0,)
