"""Identification (paper Sections III-IV) on the simulated plant: the quasi-static map
from the ``ramp`` scenario, current -> position and reference-position -> pressure
responses at three working points, the gray-box ``K_damp``, the Hammerstein lag and the
design step.

Tolerances and why (measured at the defaults, for the report):

- map from ``ramp``: x_dz, a, b within 5 % (measured 0.1-0.2 %: the average of the
  branches cancels the play); hysteresis width within 20 % of ``2 * hysteresis_mm``
  (measured +10 %: the 5 ms hydraulic lag delays the pressure on each branch by
  ``T_i dx/dt``, which widens the loop by ~0.0015 mm at this ramp's speed);
- current -> position: within 1 dB between 15 and 100 Hz (measured 0.53 dB at 15 Hz:
  above the ~4-6 Hz mechanical poles the mass dominates, eq. (6)) and more than 3 dB
  apart below 5 Hz (measured 6.1 dB at 1 Hz: the static gain ``Q / (A p')`` of eq. (5)
  halves from 1 to 2.5 mm past the dead zone);
- K_damp within 10 % (measured 0.0 % at the default play, +2.5 % without play, the
  model lacking the 10 kHz integration's and the current samples' skew);
- position -> pressure: the hydraulic lag within 5 % without play (measured +1.2 %),
  the slopes within 3 %; the play makes the lag look longer (6.1 ms at +-0.01 mm).
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from bbw.core.analysis.design import (
    design_from_identification,
    discrete_bandwidth_hz,
    identified_plant,
)
from bbw.core.analysis.experiments import (
    DEFAULT_WORKING_POINTS_MM,
    current_position_experiment,
    equilibrium_current_a,
    position_pressure_experiment,
    ramp_experiment,
)
from bbw.core.analysis.identification import (
    IdentificationError,
    WorkingPointFrf,
    estimate_frf,
    fit_damping,
    fit_hammerstein,
    fit_quasi_static_map,
    frf_spread_db,
)
from bbw.core.metrics import FrequencyResponse
from bbw.core.params import Params, with_overrides
from bbw.core.position_loop import POSITION_DT_S, design_position_controller, position_plant
from bbw.core.simulation import simulate
from bbw.sessions.scenarios import get_scenario

NOISY = {"plant.position_noise_mm": 0.003, "plant.pressure_noise_bar": 0.05}
#: A plant unlike the defaults, to show the fits do not just return the defaults. (With
#: less damping or more play, e.g. K_damp 2200 N s/m with a = 3 bar/mm^2, or a play of
#: 0.02 mm at the defaults, the open-loop ramp's down branch self-oscillates at ~3.8 Hz
#: inside the play, driven by the lagged pressure force; no quasi-static map then.)
OTHER = {
    "plant.x_dz_mm": 2.4, "plant.a_bar_per_mm2": 2.5, "plant.b_bar_per_mm": 1.5,
    "plant.hysteresis_mm": 0.012, "plant.damping_n_s_per_m": 3500.0,
}


def _rel(found: float, true: float) -> float:
    return abs(found / true - 1)


def _frfs(records, inp: str, out: str, unit: str, f_max_hz: float) -> list[WorkingPointFrf]:
    return [
        WorkingPointFrf(
            r.working_point_mm,
            estimate_frf(getattr(r, inp), getattr(r, out), fs_hz=r.fs_hz, f_min_hz=0.5,
                         f_max_hz=f_max_hz, segment_s=r.period_s, lines_hz=r.lines_hz,
                         periodic=True),
            unit,
        )
        for r in records
    ]


@pytest.fixture(scope="module")
def position_frfs() -> list[WorkingPointFrf]:
    return _frfs(current_position_experiment(Params()), "i_a", "x_mm", "mm/A", 200.0)


# --- (1) the quasi-static map ------------------------------------------------------------


def test_map_fit_from_the_ramp_scenario():
    params, inputs = get_scenario("ramp").build(Params())
    tel = simulate(params, inputs)
    fit = fit_quasi_static_map(tel["x_mm"], tel["p_bar"], tel["i_a"])
    plant = params.plant
    assert _rel(fit.x_dz_mm, plant.x_dz_mm) < 0.05
    assert _rel(fit.a_bar_per_mm2, plant.a_bar_per_mm2) < 0.05
    assert _rel(fit.b_bar_per_mm, plant.b_bar_per_mm) < 0.05
    assert _rel(fit.hysteresis_width_mm, 2 * plant.hysteresis_mm) < 0.20
    # the up branch lies right of the down branch at every level (play, not noise)
    assert np.all(fit.x_up_mm > fit.x_down_mm)
    # the average curve is the fitted map to well under the 0.05 bar of a sensor
    assert fit.rms_residual_bar < 0.02


@pytest.mark.parametrize("overrides", [NOISY, {**OTHER, **NOISY}], ids=["default", "other"])
def test_map_fit_recovers_known_parameters_from_noisy_data(overrides):
    """3 um position and 0.05 bar pressure noise: the local regressions over ~100
    samples per level average it out; the width keeps 25 % (its std over levels grows
    with the noise)."""
    params = with_overrides(Params(), {**overrides, "scenario.seed": 7})
    rec = ramp_experiment(params)
    assert np.std(rec["p_bar"][:20]) > 0.02  # the noise is really there (dead zone: p = 0)
    fit = fit_quasi_static_map(rec["x_mm"], rec["p_bar"], rec["i_a"])
    plant = params.plant
    assert _rel(fit.x_dz_mm, plant.x_dz_mm) < 0.05
    assert _rel(fit.a_bar_per_mm2, plant.a_bar_per_mm2) < 0.05
    assert _rel(fit.b_bar_per_mm, plant.b_bar_per_mm) < 0.05
    assert _rel(fit.hysteresis_width_mm, 2 * plant.hysteresis_mm) < 0.25


def test_map_fit_without_current_splits_on_position():
    rec = ramp_experiment(Params())
    with_i = fit_quasi_static_map(rec["x_mm"], rec["p_bar"], rec["i_a"])
    without = fit_quasi_static_map(rec["x_mm"], rec["p_bar"])
    assert without.a_bar_per_mm2 == pytest.approx(with_i.a_bar_per_mm2, rel=1e-3)


def test_map_fit_rejects_records_that_are_not_ramps():
    x = np.linspace(0, 5, 500)
    p = np.maximum(x - 2, 0) * 3
    with pytest.raises(IdentificationError, match="not a ramp up and down"):
        fit_quasi_static_map(x, p)  # only up
    with pytest.raises(IdentificationError, match="needs >= 100 samples"):
        fit_quasi_static_map(x[:50], p[:50])
    with pytest.raises(IdentificationError, match=r"x_mm\[3\]=nan is not finite"):
        fit_quasi_static_map(np.where(np.arange(500) == 3, np.nan, x), p)
    flat = np.concatenate([x, x[::-1]])
    with pytest.raises(IdentificationError, match="reaches"):
        fit_quasi_static_map(flat, np.zeros_like(flat))


# --- (2) + (3) current -> position -------------------------------------------------------


def test_position_frfs_converge_above_10_hz_and_differ_below(position_frfs):
    """Fig. 4: the responses coincide above the mechanical poles and separate below."""
    assert len(position_frfs) >= 3
    spread_hi, _ = frf_spread_db(position_frfs, 15.0, 100.0)
    spread_lo, f_lo = frf_spread_db(position_frfs, 0.5, 5.0)
    assert spread_hi < 1.0
    assert spread_lo > 3.0
    assert f_lo < 5.0
    # the static gain Q / (K_spring + A p') falls as the working point moves in, eq. (5)
    low = [abs(r.gain[0]) for r in position_frfs]
    assert low[0] > low[1] > low[2]


def test_damping_gray_box_fit_within_10_pct(position_frfs):
    params = Params()
    plant, model = params.plant, params.controller.model  # the fit sees the model only
    fit = fit_damping(position_frfs, model)
    assert _rel(fit.damping_n_s_per_m, plant.damping_n_s_per_m) < 0.10
    for x, slope in zip(fit.working_points_mm, fit.slope_bar_per_mm, strict=True):
        true = 2 * plant.a_bar_per_mm2 * (x - plant.x_dz_mm) + plant.b_bar_per_mm
        assert _rel(slope, true) < 0.05
    # eq. (4) as printed (no hydraulic lag) reads the pressure force's phase lag as a
    # damping deficit of about A p' T_i: the lag belongs in the gray box
    no_lag = fit_damping(position_frfs, model, include_lag=False)
    assert no_lag.damping_n_s_per_m < 0.85 * plant.damping_n_s_per_m


def test_damping_fit_recovers_another_plant_from_noisy_data():
    params = with_overrides(Params(), {**OTHER, **NOISY})
    records = current_position_experiment(params, working_points_mm=(3.4, 4.1, 4.8), seed=3)
    fit = fit_damping(_frfs(records, "i_a", "x_mm", "mm/A", 200.0), params.controller.model)
    assert _rel(fit.damping_n_s_per_m, 3500.0) < 0.10


def test_damping_and_mass_come_out_in_units_of_the_a_priori_force_constant():
    """Motor inertia +10 %, torque constant -10 % against a nominal model: the mass is
    identified, and a response fixes ``M / Q`` and ``c / Q`` only, so both come out
    scaled by ``Q_model / Q_plant``; the measured hydraulic lag goes into the fit."""
    params = with_overrides(Params(), {"plant.motor_inertia_kg_m2": 1.1 * 1.37e-5,
                                       "plant.torque_constant_nm_per_a": 0.9 * 0.0168})
    plant, model = params.plant, params.controller.model
    hydraulic = fit_hammerstein(
        _frfs(position_pressure_experiment(params, seed=4), "x_mm", "p_bar", "bar/mm", 100.0))
    records = current_position_experiment(params, seed=4)
    fit = fit_damping(_frfs(records, "i_a", "x_mm", "mm/A", 200.0), model,
                      lag_s=hydraulic.lag_s)
    scale = model.force_per_amp_n_per_a / plant.force_per_amp_n_per_a  # 1/0.9
    assert fit.lag_s == hydraulic.lag_s
    # within the 10 % of the nominal fit (which the play's extra lag biases by ~3 %)
    assert _rel(fit.mass_kg, scale * plant.equivalent_mass_kg) < 0.03
    assert _rel(fit.damping_n_s_per_m, scale * plant.damping_n_s_per_m) < 0.10


def test_experiments_are_pure_functions_of_params_and_seed():
    params = with_overrides(Params(), NOISY)
    a = current_position_experiment(params, working_points_mm=(3.5,), periods=2, seed=5)[0]
    b = current_position_experiment(params, working_points_mm=(3.5,), periods=2, seed=5)[0]
    c = current_position_experiment(params, working_points_mm=(3.5,), periods=2, seed=6)[0]
    np.testing.assert_array_equal(a.x_mm, b.x_mm)
    assert not np.array_equal(a.x_mm, c.x_mm)
    # the hold loop keeps the working point
    assert np.mean(a.x_mm) == pytest.approx(3.5, abs=0.01)
    assert np.mean(a.i_a) == pytest.approx(equilibrium_current_a(params, 3.5), rel=0.02)


def test_experiments_start_at_rest_and_reach_a_working_point_the_model_misplaces():
    """The plant's map differs from the model's (OTHER: dead zone 2.4 mm, a and b off):
    the runs start retracted, the hold loop is designed on the model, and its integrator
    finds the plant's own current before the kept periods: the record is that of an
    experimenter who knew the plant."""
    params = with_overrides(Params(), OTHER)
    knew = with_overrides(params, {k.replace("plant.", "controller.model."): v
                                   for k, v in OTHER.items()})
    assert abs(equilibrium_current_a(params, 3.6)
               / equilibrium_current_a(params.controller.model, 3.6) - 1) > 0.1
    cp = current_position_experiment(params, working_points_mm=(3.6,), periods=2, seed=1)[0]
    ref = current_position_experiment(knew, working_points_mm=(3.6,), periods=2, seed=1)[0]
    assert np.mean(cp.x_mm) == pytest.approx(3.6, abs=0.01)
    # the mean current over the record (above the static equilibrium by the play and
    # the map's curvature under the excitation) agrees to 0.1 % (measured 0.03 %)
    assert np.mean(cp.i_a) == pytest.approx(np.mean(ref.i_a), rel=1e-3)
    pp = position_pressure_experiment(params, working_points_mm=(3.6,), periods=2, seed=1)[0]
    assert np.mean(pp.x_mm) == pytest.approx(3.6, abs=0.02)


def test_experiments_reject_working_points_outside_the_operative_zone():
    with pytest.raises(ValueError, match="operative zone"):
        current_position_experiment(Params(), working_points_mm=(1.0,))
    with pytest.raises(ValueError, match="current limit"):
        position_pressure_experiment(Params(), working_points_mm=(11.0,))


# --- (4) reference-position -> pressure --------------------------------------------------


def test_hammerstein_fit_recovers_the_hydraulic_lag_and_the_map_slopes():
    """Without play, position -> pressure is ``p'(x) / (T_i s + 1)`` exactly; pressure
    noise (0.05 bar) and a little position noise (0.5 um, which the position PID's
    derivative already turns into amperes of current noise) do not bias it."""
    params = with_overrides(Params(), {"plant.hysteresis_mm": 0.0,
                                       "plant.pressure_noise_bar": 0.05,
                                       "plant.position_noise_mm": 0.0005})
    records = position_pressure_experiment(params, seed=2)
    hydraulic = fit_hammerstein(_frfs(records, "x_mm", "p_bar", "bar/mm", 100.0))
    plant = params.plant
    assert _rel(hydraulic.lag_s, plant.pressure_lag_s) < 0.05
    for x, slope in zip(hydraulic.working_points_mm, hydraulic.slope_bar_per_mm, strict=True):
        true = 2 * plant.a_bar_per_mm2 * (x - plant.x_dz_mm) + plant.b_bar_per_mm
        assert _rel(slope, true) < 0.03
    # from the reference, the position loop adds its own lag and its peaking (Fig. 6): a
    # first-order fit then trades lag for static gain. The same fit of the linear model
    # of that path, slope * T_pos(z) / (T_i s + 1), is what the measured fit must match.
    frfs = _frfs(records, "x_ref_mm", "p_bar", "bar/mm", 100.0)
    reference = fit_hammerstein(frfs)
    assert plant.pressure_lag_s < reference.lag_s < 3 * plant.pressure_lag_s
    pid = design_position_controller(plant, crossover_hz=params.controller.position_crossover_hz)
    predicted = []
    for r in frfs:
        slope = 2 * plant.a_bar_per_mm2 * (r.working_point_mm - plant.x_dz_mm) \
            + plant.b_bar_per_mm
        t_pos = control.feedback(pid.discrete_tf() * position_plant(plant, slope), 1)
        f = r.response.f_hz
        gain = slope * np.squeeze(t_pos(np.exp(2j * np.pi * f * POSITION_DT_S))) \
            / (1 + 2j * np.pi * f * plant.pressure_lag_s)
        predicted.append(WorkingPointFrf(r.working_point_mm,
                                         FrequencyResponse(f, gain, np.ones_like(f)), r.gain_unit))
    expected = fit_hammerstein(predicted)
    for slope, model_slope in zip(reference.slope_bar_per_mm, expected.slope_bar_per_mm,
                                  strict=True):
        assert _rel(slope, model_slope) < 0.05  # the 3 % of the direct fit, plus noise
    assert reference.rms_error_db < 1.5  # a first-order model is a fair summary to 20 Hz


# --- (5) design ---------------------------------------------------------------------------


def test_design_from_identified_models():
    params = Params()
    model = identified_plant(params.plant, damping_n_s_per_m=2950.0, lag_s=0.0061)
    report = design_from_identification(model, working_points_mm=DEFAULT_WORKING_POINTS_MM,
                                        ti_star_s=0.0103)
    assert len(report.position) == 3
    target_hz = params.controller.position_crossover_hz  # the design the kernel runs
    for m in report.position:
        # the identified damping and lag (not the model's) move the crossover a little
        assert 0.9 * target_hz < m.crossover_hz < 1.1 * target_hz
        # the noise-budget design's spec (tests/core/test_position_loop.py): PM >= 55 deg
        assert m.phase_margin_deg > 55
        assert m.gain_margin_db > 10
    # the paper's PI on the Hammerstein model: L = k_p / s, 15 Hz, 90 deg, GM inf
    assert report.pressure_bandwidth_hz == pytest.approx(15.0, rel=0.01)
    assert report.pressure_phase_margin_deg == pytest.approx(90.0, abs=0.5)
    assert math.isinf(report.pressure_gain_margin_db)
    # at 200 Hz with the position loop and a PI zero at twice the hydraulic lag the
    # margins shrink: what Proposition 1 (continuous, ideal inner loop) does not see
    assert report.sampled_phase_margin_deg < 70
    d = report.as_dict()
    assert d["pressure_ti_ms"] == pytest.approx(10.3)


def test_discrete_bandwidth_of_a_known_first_order_system():
    """``a / (z - (1 - a))`` is the 200 Hz exact discretisation of ``w / (s + w)``."""
    w = 2 * math.pi * 15
    dt = 0.005
    pole = math.exp(-w * dt)
    sys = control.tf([1 - pole], [1, -pole], dt)
    bw = discrete_bandwidth_hz(sys)
    # closed form: |H(e^{jwT})| = 10^(-3/20)
    g2 = 10 ** (-3 / 10)
    c = (1 + pole**2 - (1 - pole) ** 2 / g2) / (2 * pole)
    assert bw == pytest.approx(math.acos(c) / dt / (2 * math.pi), rel=1e-4)


def test_estimate_frf_input_checks():
    u = np.random.default_rng(0).standard_normal(2000)
    with pytest.raises(IdentificationError, match="2000 samples; output has 1999"):
        estimate_frf(u, u[:-1], fs_hz=1000, f_min_hz=1, f_max_hz=100)
    with pytest.raises(IdentificationError, match="must satisfy"):
        estimate_frf(u, u, fs_hz=1000, f_min_hz=100, f_max_hz=10)
    fr = estimate_frf(u, 2 * u, fs_hz=1000, f_min_hz=1, f_max_hz=100)
    np.testing.assert_allclose(np.abs(fr.gain), 2.0, rtol=1e-9)
