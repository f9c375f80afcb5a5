"""The inner position loop: the compiled PID against its transfer function, stability
margins of the sampled loop at three working points of the map, anti-windup.

Margins are measured on the discretised loop ``C(z) * G_zoh(z)`` (1 kHz), which is what
runs. The design is for a noise budget (issue 11): a 40 Hz, 71 deg design needed 7.7 A/um
of gain at Nyquist, which 2 um of encoder noise turns into a saturated current; at 30 Hz
the spec here is crossover 27-33 Hz, PM >= 55 deg, GM >= 10 dB and at most 1 A/um at
Nyquist. Measured at the defaults (this file's numbers, for the report):

    working point        slope (bar/mm)   crossover (Hz)   PM (deg)   GM (dB) @ f (Hz)
    dead zone            0                30.00            57.86      13.77 @ 103.7
    5 bar (d=1.158 mm)   6.633            30.38            57.64      13.76 @ 103.7
    12 bar (d=2 mm)      10.0             30.57            57.53      13.75 @ 103.7

and 0.74 A/um at Nyquist.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from scipy import signal

from bbw.core.params import Params, with_overrides
from bbw.core.position_loop import (
    POSITION_DT_S,
    design_position_controller,
    position_plant,
    position_step,
)
from bbw.core.pressure_map import invert_map_m


@pytest.fixture(scope="module")
def model():
    return Params().controller.model


@pytest.fixture(scope="module")
def ctrl(model):
    return design_position_controller(model, crossover_hz=Params().controller.position_crossover_hz)


def _run_pid(coef: np.ndarray, error_m: np.ndarray, *, ff_a: float = 0.0, limit_a: float = 1e12,
             mem: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Drive position_step with an error sequence; returns outputs and integrator history."""
    mem = np.zeros(6) if mem is None else mem
    out = np.empty(len(error_m))
    integ = np.empty(len(error_m))
    for k, e in enumerate(error_m):
        out[k] = position_step(coef, mem, float(e), ff_a, limit_a)
        integ[k] = mem[3]
    return out, integ


# ---------------------------------------------------------------------------------------
# (1) the compiled controller is C(z) = Tustin(C(s))


@pytest.mark.parametrize("kind", ["impulse", "random"])
def test_position_step_matches_tustin_transfer_function(ctrl, kind: str) -> None:
    n = 1500
    if kind == "impulse":
        error = np.zeros(n)
        error[0] = 1e-3  # 1 mm
    else:
        error = np.random.default_rng(0).standard_normal(n) * 1e-4  # 0.1 mm rms
    got, _ = _run_pid(ctrl.coefficients(), error)
    cz = control.c2d(ctrl.continuous_tf(), POSITION_DT_S, "tustin")
    t = np.arange(n) * POSITION_DT_S
    want = np.squeeze(control.forced_response(cz, t, error).outputs)
    # rtol 1e-9 with an absolute floor of 1e-9 of the response's peak: elementwise rtol is
    # meaningless where the response crosses zero. python-control's c2d goes through a
    # state-space round trip that itself carries ~3e-10 (measured) on this controller,
    # whose numerator coefficients cancel to 1e-4 of their size (zeros near z = 1).
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.max(np.abs(want)))


def test_position_step_matches_exact_product_of_sections(ctrl) -> None:
    # the same check without python-control's conversion error: the series form
    # kp (1 + I(z)) F1(z) F2(z) multiplied out exactly, filtered by lfilter; 1e-12 (the
    # two realisations differ only by rounding, measured 3e-15)
    kp, kih, b0, b1, a1, c0, c1, d1 = ctrl.coefficients()
    num = kp * np.polymul(np.polymul([1 + kih, kih - 1], [b0, b1]), [c0, c1])
    den = np.polymul(np.polymul([1.0, -1.0], [1.0, a1]), [1.0, d1])
    error = np.random.default_rng(1).standard_normal(3000) * 1e-4
    got, _ = _run_pid(ctrl.coefficients(), error)
    want = signal.lfilter(num, den, error)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.max(np.abs(want)))
    # and the controller's own discrete_tf is that same C(z); rtol 1e-6 because c2d's
    # ~1e-9 coefficient error is amplified near z = 1, where C's zeros and pole cancel
    dz = ctrl.discrete_tf()
    for f_hz in (1.0, 10.0, 40.0, 200.0):
        z = np.exp(2j * math.pi * f_hz * POSITION_DT_S)
        assert dz(z) == pytest.approx(np.polyval(num, z) / np.polyval(den, z), rel=1e-6)


def test_feedforward_is_added_ahead_of_the_limit(ctrl) -> None:
    coef = ctrl.coefficients()
    error = np.random.default_rng(2).standard_normal(200) * 1e-5
    base, _ = _run_pid(coef, error)
    shifted, _ = _run_pid(coef, error, ff_a=3.0)
    np.testing.assert_allclose(shifted - base, 3.0, rtol=0, atol=1e-9)
    clipped, _ = _run_pid(coef, error, ff_a=9.9, limit_a=10.0)
    assert np.all(np.abs(clipped) <= 10.0), "output exceeds the current limit"


# ---------------------------------------------------------------------------------------
# (2) margins of the sampled loop


def _slope_bar_per_mm(model, p_bar: float) -> float:
    """Local slope 2 a d + b at d = inv(p); 0 in the dead zone (no hydraulic stiffness)."""
    if p_bar == 0:
        return 0.0
    a, b = model.a_bar_per_mm2, model.b_bar_per_mm
    d_mm = invert_map_m(p_bar, a, b)  # units cancel: bar, bar/mm, bar/mm^2 -> mm
    return 2 * a * d_mm + b


@pytest.mark.parametrize(
    ("p_bar", "expected_slope"), [(0.0, 0.0), (5.0, math.sqrt(44.0)), (12.0, 10.0)]
)
def test_position_loop_margins(model, ctrl, p_bar: float, expected_slope: float) -> None:
    slope = _slope_bar_per_mm(model, p_bar)
    assert slope == pytest.approx(expected_slope, rel=1e-12)
    loop = ctrl.discrete_tf() * position_plant(model, slope)
    gm, pm, wcg, wcp = control.margin(loop)
    f_c = wcp / (2 * math.pi)
    gm_db = 20 * math.log10(gm)
    print(f"p={p_bar:g} bar slope={slope:.3f} bar/mm: crossover {f_c:.2f} Hz, "
          f"PM {pm:.2f} deg, GM {gm_db:.2f} dB @ {wcg / (2 * math.pi):.1f} Hz")
    assert 27.0 <= f_c <= 33.0, f"crossover {f_c:.2f} Hz outside 27-33 Hz"
    assert pm >= 55.0, f"phase margin {pm:.2f} deg < 55 deg"
    assert gm_db >= 10.0, f"gain margin {gm_db:.2f} dB < 10 dB"

    # independent check on a dense grid: one gain crossover, and |L| = 1 there
    f = np.linspace(0.5, 0.5 / POSITION_DT_S * 0.999, 20000)
    mag = np.abs(loop(np.exp(2j * math.pi * f * POSITION_DT_S)))
    crossings = np.flatnonzero(np.diff(np.sign(mag - 1.0)))
    assert len(crossings) == 1, f"{len(crossings)} gain crossovers"
    assert f[crossings[0]] == pytest.approx(f_c, abs=0.1)
    # the closed loop is stable (margins of an unstable loop mean nothing)
    poles = control.poles(control.feedback(loop, 1))
    assert np.max(np.abs(poles)) < 1.0


def test_design_puts_crossover_where_asked(model) -> None:
    # k_p sets |L| = 1 at the requested frequency for the dead-zone working point
    for f_req in (20.0, 40.0, 60.0):
        c = design_position_controller(model, crossover_hz=f_req)
        loop = c.discrete_tf() * position_plant(model, 0.0)
        # rtol 1e-6: c2d rounding differs between the unit-gain and the scaled design
        assert abs(loop(np.exp(2j * math.pi * f_req * POSITION_DT_S))) == pytest.approx(
            1.0, rel=1e-6
        )
    with pytest.raises(ValueError, match="crossover_hz"):
        design_position_controller(model, crossover_hz=300.0)  # above fs/4
    with pytest.raises(ValueError, match="crossover_hz"):
        design_position_controller(model, crossover_hz=float("nan"))
    with pytest.raises(ValueError, match="slope_bar_per_mm"):
        position_plant(model, -1.0)


def test_continuous_plant_matches_eq4(model) -> None:
    # G(s) = Q / (M s^2 + c s + K + A p') * w_i/(s + w_i): DC gain Q/(K + A p')
    slope = 10.0
    g = position_plant(model, slope, dt_s=None)
    stiffness = model.spring_n_per_m + model.master_cylinder_area_m2 * slope * 1e8
    assert g.dcgain() == pytest.approx(model.force_per_amp_n_per_a / stiffness, rel=1e-12)
    # ZOH discretisation keeps the DC gain. In state space that holds to the rounding of
    # (I - A_d)^-1, i.e. cond(I - A_d) * eps (about 6e-12 here).
    sd = control.c2d(control.ss(g), POSITION_DT_S, method="zoh")
    cond = np.linalg.cond(np.eye(sd.nstates) - sd.A)
    assert sd.dcgain() == pytest.approx(g.dcgain(), rel=cond * np.finfo(float).eps)
    # The transfer function evaluates num(1)/den(1): its coefficients (rounded to about
    # 1e-13 relative by the tf <-> ss round trip) cancel with a loss of
    # sum|c| / |sum c| (about 1.7e4 here), which bounds the error of the z-domain gain.
    gz = position_plant(model, slope)
    num, den = (np.asarray(c[0][0], dtype=float) for c in (gz.num, gz.den))
    loss = np.abs(num).sum() / abs(num.sum()) + np.abs(den).sum() / abs(den.sum())
    assert gz.dcgain() == pytest.approx(g.dcgain(), rel=loss * 1e-12)


def test_margins_hold_for_a_heavier_model() -> None:
    # the design is relative to the model: double the rotor inertia, redesign, same margins
    p = with_overrides(Params(), {"controller.model.motor_inertia_kg_m2": 2.74e-5})
    m = p.controller.model
    c = design_position_controller(m, crossover_hz=30.0)
    gm, pm, _, wcp = control.margin(c.discrete_tf() * position_plant(m, 10.0))
    assert 27.0 <= wcp / (2 * math.pi) <= 33.0
    assert pm >= 54.0 and 20 * math.log10(gm) >= 10.0


def test_noise_budget_at_nyquist(ctrl) -> None:
    # 2 um RMS of encoder noise (the uncertainty set's worst sensor) must leave the current
    # far from its 10 A limit: at most 1 A/um at Nyquist (the 40 Hz design had 7.7 A/um)
    assert ctrl.nyquist_gain_a_per_m() <= 1e6
    # and it is what the coefficients the kernel runs give: |C(-1)| from the sections
    coef = ctrl.coefficients()
    f1 = (coef[2] - coef[3]) / (1 - coef[4])
    f2 = (coef[5] - coef[6]) / (1 - coef[7])
    assert abs(coef[0] * f1 * f2) == pytest.approx(ctrl.nyquist_gain_a_per_m(), rel=1e-6)


# ---------------------------------------------------------------------------------------
# (3) anti-windup


def _smooth_move(e0_m: float, e1_m: float, n: int) -> np.ndarray:
    """A raised-cosine move of the error over n ticks. A step or a ramp's corner would
    excite the controller's derivative kick, which alternates in sign (its Tustin poles
    sit at z = -0.17 and -0.11) and is not what these tests are about."""
    return e0_m + (e1_m - e0_m) * 0.5 * (1 - np.cos(np.pi * np.arange(1, n + 1) / n))


def _check_conditional_integration(out: np.ndarray, integ: np.ndarray, limit_a: float) -> None:
    """On every tick that ends at +limit the integrator did not increase; at -limit it
    did not decrease (the anti-windup invariant, tick by tick)."""
    prev = np.concatenate([[0.0], integ[:-1]])
    high = out >= limit_a
    low = out <= -limit_a
    assert np.all(integ[high] <= prev[high]), "integrator grew while saturated high"
    assert np.all(integ[low] >= prev[low]), "integrator fell while saturated low"


def test_integrator_stops_growing_while_saturated(ctrl) -> None:
    coef = ctrl.coefficients()
    # 5 mm: k_p e ~ 60 A, far beyond the 10 A limit; held for 0.9 s
    error = np.concatenate([_smooth_move(0.0, 5e-3, 100), np.full(900, 5e-3)])
    out, integ = _run_pid(coef, error, limit_a=10.0)
    assert np.all(out[100:] == 10.0), "5 mm must pin the current at +10 A"
    _check_conditional_integration(out, integ, 10.0)
    # it integrated only until the output reached the limit (~1 mm): a fraction of an A
    assert abs(integ[-1]) < 0.5, f"integrator {integ[-1]:.3g} A after 0.9 s of saturation"
    # the same error without a limit: the integrator of the series form integrates the
    # lead's output e + T_D de/dt, so it winds up by k_p (sum(e) dt + T_D e_end) / T_I
    _, free = _run_pid(coef, error)
    expected = ctrl.kp_a_per_m * (np.sum(error) * POSITION_DT_S + ctrl.td_s * 5e-3) / ctrl.ti_s
    assert free[-1] == pytest.approx(expected, rel=0.01), "reference windup (sanity)"
    assert free[-1] > 100 * max(abs(integ[-1]), 0.01)

    # symmetric on the negative side, with feed-forward in the sum; and with steps, the
    # invariant still holds tick by tick through the alternating kick
    out, integ = _run_pid(coef, -error, ff_a=-2.0, limit_a=10.0)
    assert np.all(out[100:] == -10.0)
    _check_conditional_integration(out, integ, 10.0)
    steps = np.repeat(np.random.default_rng(3).uniform(-5e-3, 5e-3, 40), 25)
    out, integ = _run_pid(coef, steps, limit_a=10.0)
    assert np.any(out == 10.0) and np.any(out == -10.0)
    _check_conditional_integration(out, integ, 10.0)


def test_output_leaves_saturation_when_the_error_reverses(ctrl) -> None:
    coef = ctrl.coefficients()
    error = np.concatenate([
        _smooth_move(0.0, 5e-3, 100), np.full(400, 5e-3),
        _smooth_move(5e-3, -1e-4, 50), np.full(300, -1e-4),
    ])
    k_neg = 550  # first tick with the error back at -0.1 mm
    out, _ = _run_pid(coef, error, limit_a=10.0)
    # with conditional integration the current is off the limit once k_p e + I < 10 A,
    # already during the reversal, and stays off
    assert np.all(out[k_neg:] < 10.0), "output stuck at the limit after the reversal"
    # and follows k_p * (-0.1 mm) = -1.2 A plus an integral growing at k_p e / T_I = -9 A/s
    t_s = (np.arange(len(out) - k_neg) + 1) * POSITION_DT_S
    drift = ctrl.kp_a_per_m * -1e-4 * t_s / ctrl.ti_s
    np.testing.assert_allclose(out[k_neg + 50 :], -1.2 + drift[50:], atol=1.0)
    # a wound-up integrator (no anti-windup: clip an unlimited controller) stays stuck
    free, _ = _run_pid(coef, error)
    assert np.all(np.minimum(free[k_neg : k_neg + 100], 10.0) == 10.0), "sanity: windup"


def test_integrator_may_unwind_while_saturated(ctrl) -> None:
    # conditional integration blocks only increments that push further into the limit
    coef = ctrl.coefficients()
    mem = np.zeros(6)
    mem[3] = 50.0  # integrator preloaded far above the limit
    out, integ = _run_pid(coef, np.full(50, -1e-5), limit_a=10.0, mem=mem)
    assert np.all(out == 10.0)
    assert np.all(np.diff(integ) <= 0.0) and integ[-1] < 50.0 - 0.05, (
        "the integrator must be allowed to unwind towards the limit"
    )
