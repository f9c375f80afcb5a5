"""Stability of the pressure loop under mismatch (paper Section V).

Measured at the defaults (k_p = 2 pi 15 rad/s, T_i = 5 ms), for the report:

    continuous (eq. (20)), [0.25, 4]:  certified, margin 0.078 at k3 = 0.25, 24 Hz
    continuous, largest [1/k, k]:       [0.201, 4.98]; [0.25, 4] holds up to T_i = 9.4 ms
    sampled (200 Hz, kernel's hold):    [0.25, 4] NOT certified (margin -0.78 at k3 = 4)
    sampled, largest [1/k, k]:          [0.582, 1.72]  (zero-order hold: [0.48, 2.08])
    sampled, over T_i, K_damp x0.8-1.25: [0.610, 1.64]
    Monte Carlo (step test + 1 s hold, [0.25, 4], 35 grid + 100 draws): 92.6 % stable, no
    run inside [0.610, 1.64] diverged (62 runs inside, worst overshoot 15.5 %); the
    unstable runs (k1, k2 <~ 0.4: psi's slope 2.5-4) limit-cycle at the current limit,
    and 15 of them lie inside the continuous proof's sector: it does not carry over
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from bbw.core.analysis.monte_carlo import monte_carlo
from bbw.core.analysis.stability import (
    DEFAULT_SECTOR,
    StabilityError,
    check_sector,
    circle_distance,
    continuous_certificate,
    largest_certified_lag_s,
    largest_certified_sector,
    pressure_loop_tf,
    psi,
    sampled_certificate,
    sampled_loop,
    sector_bounds,
    spread_plants,
)
from bbw.core.params import Params, with_overrides
from bbw.core.position_loop import design_position_controller
from bbw.core.simulation import Inputs, simulate


@pytest.fixture(scope="module")
def sampled_largest():
    return largest_certified_sector(Params(), mode="sampled")


@pytest.fixture(scope="module")
def robust_largest():
    """The largest sector certified over T_i and K_damp spreads of x0.8 to x1.25."""
    plants = spread_plants(Params().plant, lag_spread=(0.8, 1.25), damping_spread=(0.8, 1.25))
    assert len(plants) == 5
    return largest_certified_sector(Params(), mode="sampled", plants=plants)


# --- the nonlinearity ---------------------------------------------------------------------


@pytest.mark.parametrize("k1,k2", [(1.0, 1.0), (2.0, 2.0), (0.25, 4.0), (4.0, 0.25),
                                   (0.5, 1.7), (3.0, 1.2)])
def test_psi_is_the_plant_map_after_the_mismatched_inverse_and_lies_in_its_sector(k1, k2):
    a, b = 2.0, 2.0  # bar/mm^2, bar/mm
    u = np.concatenate([np.geomspace(1e-6, 1e4, 400)])
    p = psi(u, k1, k2, a=a, b=b)
    # eq. (21) written out
    big_a = k2 * b**2 * (k1 - k2) / (2 * a * k1**2)
    big_b = 4 * k1 * a / (k2**2 * b**2)
    np.testing.assert_allclose(p, u / k1 + big_a * (np.sqrt(1 + big_b * u) - 1),
                               rtol=1e-7, atol=1e-12)
    lower, upper = sector_bounds(k1, k2, a=a, b=b)
    # eqs. (25)/(28): the slopes at u -> 0 and u -> inf, 1/k2 and 1/k1
    assert (lower, upper) == pytest.approx((min(1 / k1, 1 / k2), max(1 / k1, 1 / k2)))
    ratio = p / u
    assert np.all(ratio >= lower * (1 - 1e-9)) and np.all(ratio <= upper * (1 + 1e-9))
    # psi is increasing and every chord slope also lies in the sector (incremental sector)
    slopes = np.diff(p) / np.diff(u)
    assert np.all(slopes > 0)
    assert np.all(slopes >= lower * (1 - 1e-6)) and np.all(slopes <= upper * (1 + 1e-6))


def test_perfect_map_gives_the_identity():
    u = np.linspace(0, 50, 11)
    np.testing.assert_allclose(psi(u, 1.0, 1.0, a=2.0, b=2.0), u, atol=1e-12)


def test_circle_distance_geometry():
    # disc on [-4, -0.25]: centre -2.125, radius 1.875
    assert circle_distance(np.array([0.0]), 0.25, 4.0)[0] == pytest.approx(0.25)
    assert circle_distance(np.array([-2.125]), 0.25, 4.0)[0] == pytest.approx(-1.875)
    assert circle_distance(np.array([-2.125 + 2j]), 0.25, 4.0)[0] == pytest.approx(0.125)


# --- Proposition 1 (continuous) ---------------------------------------------------------------


def test_continuous_certificate_holds_for_the_papers_sector():
    cert = continuous_certificate(Params(), DEFAULT_SECTOR)
    assert cert.certified
    assert cert.loops_stable
    assert 0 < cert.margin < 0.25  # the plot reaches within 1/beta of the disc at best
    assert cert.sector == DEFAULT_SECTOR
    assert cert.nonlinearity_sector == pytest.approx((0.25, 4.0))
    # the closest approach: the PI zero far below the pole (k3 = lo), near crossover
    assert cert.worst_k3 == pytest.approx(0.25)
    assert 5 < cert.worst_f_hz < 60
    # and the margin really is the distance of L(j w) at that point
    lj = pressure_loop_tf(cert.worst_k3, kp_rad_per_s=cert.kp_rad_per_s, lag_s=cert.lag_s)(
        2j * math.pi * cert.worst_f_hz)
    assert circle_distance(np.array([lj]), 0.25, 4.0)[0] == pytest.approx(cert.margin, abs=1e-6)


def test_continuous_certificate_flips_for_a_wide_sector():
    wide = continuous_certificate(Params(), (0.05, 20.0))
    assert not wide.certified
    assert wide.margin < 0
    (lo, hi), at_edge = largest_certified_sector(Params(), mode="continuous")
    assert lo < 0.25 and hi > 4.0  # the paper's sector is inside the largest one
    assert hi < 20.0
    assert at_edge is not None and at_edge.certified
    assert not continuous_certificate(Params(), (lo / 1.05, hi * 1.05)).certified


def test_continuous_proof_needs_a_short_hydraulic_lag():
    """docs/design.md §3 says the proof holds only while T_i stays below ~8 ms: with k_p fixed,
    a longer lag moves L(j w) towards the disc."""
    lag_max = largest_certified_lag_s(Params(), DEFAULT_SECTOR)
    assert 0.006 < lag_max < 0.012
    assert continuous_certificate(Params(), DEFAULT_SECTOR, lag_s=0.9 * lag_max).certified
    assert not continuous_certificate(Params(), DEFAULT_SECTOR, lag_s=1.1 * lag_max).certified


def test_bad_sectors_are_rejected():
    for sector, match in [((4.0, 1.0), "LO < HI"), ((1.0, 1.0), "LO < HI"),
                          ((-1.0, 4.0), "positive"), ((0.0, 4.0), "positive"),
                          ((float("nan"), 4.0), "positive"), ((1.0, float("inf")), "finite")]:
        with pytest.raises(StabilityError, match=match):
            check_sector(sector)
    with pytest.raises(StabilityError):
        continuous_certificate(Params(), (2.0, 0.5))


# --- the sampled-data loop --------------------------------------------------------------------


def _paper_loop_at(k3: float) -> Params:
    return with_overrides(Params(), {
        "controller.preset": "paper", "estimator.enabled": False, "plant.hysteresis_mm": 0.0,
        "controller.model.pressure_lag_s": 0.005 * k3,
    })


def _paper_model_at_8_bar(params: Params, k3: float) -> control.StateSpace:
    """The sampled model of the paper loop at 8 bar on the nominal map (a = b = 2)."""
    a, b = 2.0, 2.0
    d = 2 * 8.0 / (b + math.sqrt(b * b + 4 * a * 8.0))
    ctrl = design_position_controller(
        params.controller.model, crossover_hz=params.controller.position_crossover_hz)
    return sampled_loop(params.plant, ctrl, slope_bar_per_mm=2 * a * d + b,
                        kp_rad_per_s=2 * math.pi * 15, ti_star_s=0.005 * k3)


@pytest.mark.parametrize("k3", [0.25, 1.0, 2.5])
def test_sampled_loop_model_matches_the_kernel_small_signal(k3):
    """The 200 Hz model (PI, the kernel's interpolating hold, 1 kHz PID, current loop,
    mechanics with the pressure force, hydraulic lag) against the compiled kernel: the
    response to a 1 mbar step at 8 bar (small enough that nothing saturates), play off.
    Agreement to 5 % of the step, sample by sample, over the first 55 ms. At k3 = 2.5 the
    loop rings (closed-loop spectral radius 0.98 with the 30 Hz position loop), the
    hardest test of the model that a stable loop gives."""
    params = _paper_loop_at(k3)
    n, k0 = 1000, 800
    ref0 = np.full(n, 8.0)
    ref = ref0.copy()
    ref[k0:] += 0.001
    sim = (simulate(params, Inputs(ref))["p_bar"] - simulate(params, Inputs(ref0))["p_bar"])
    sim = sim[k0:k0 + 11] / 0.001
    loop = _paper_model_at_8_bar(params, k3)
    _, model = control.step_response(control.feedback(loop, 1), T=np.arange(11) * 0.005)
    np.testing.assert_allclose(sim, np.squeeze(model), atol=0.05)


def test_sampled_loop_model_and_kernel_agree_where_the_loop_is_unstable():
    """At k3 = 3 (the PI's zero on a 15 ms lag, the plant's is 5 ms) the model's closed
    loop has a pole outside the unit circle (radius 1.03 with the 30 Hz position loop),
    and the kernel, asked to hold 8 bar, settles into a limit cycle instead of on 8 bar."""
    k3 = 3.0
    params = _paper_loop_at(k3)
    loop = _paper_model_at_8_bar(params, k3)
    assert np.abs(np.linalg.eigvals(control.feedback(loop, 1).A)).max() > 1.0
    p_bar = simulate(params, Inputs(np.full(1000, 8.0)))["p_bar"]
    # a stable loop holds 8 bar to well under a millibar after 4.5 s (k3 = 2.5: 1e-7 bar)
    assert np.abs(p_bar[900:] - 8.0).max() > 0.1


def test_sampled_certificate_is_narrower_than_the_papers_claim(sampled_largest):
    """With the 200 Hz PI, the hold and the inner loop, [0.25, 4] is not certified: the
    PI zero far above the pole (k3 = 4) with the steep side of psi rings near 35 Hz."""
    cert = sampled_certificate(Params(), DEFAULT_SECTOR)
    assert not cert.certified
    assert cert.margin < 0
    (lo, hi), at_edge = sampled_largest
    assert lo == pytest.approx(1 / hi)
    assert 1.3 < hi < 4.0
    assert at_edge is not None and at_edge.certified and at_edge.margin >= 0
    assert sampled_certificate(Params(), (lo * 1.01, hi / 1.01)).certified
    assert not sampled_certificate(Params(), (lo / 1.05, hi * 1.05)).certified


def test_sampled_certificate_over_plant_spreads_is_inside_the_nominal_one(
    sampled_largest, robust_largest
):
    (lo, hi), cert = robust_largest
    assert hi <= sampled_largest[0][1] + 1e-9
    assert cert is not None and cert.n_plants == 5


def test_monte_carlo_is_consistent_with_the_sampled_certificate(robust_largest):
    """No run inside the certified sector (over the spreads) diverges, while corners of
    [0.25, 4] do: the simulation has teeth."""
    certified, _ = robust_largest
    mc = monte_carlo(Params(), n_runs=16, sector=DEFAULT_SECTOR, certified_sector=certified,
                     seed=1)
    assert mc.n_runs == 27 + 8 + 16
    assert mc.n_inside >= 8 + 8  # the certified corners and half the draws
    assert mc.consistent, mc.message
    assert mc.fraction_stable_inside == 1.0
    assert mc.fraction_stable < 1.0  # e.g. k1 = k2 = 0.25: psi's slope 4, a limit cycle
    corner = next(r for r in mc.runs if (r.k1, r.k2, r.k3) == (0.25, 0.25, 1.0))
    assert not corner.stable
    # ... although Proposition 1 (continuous, ideal inner loop) certifies that point
    assert continuous_certificate(Params(), DEFAULT_SECTOR).certified
    assert mc.worst_overshoot_inside_pct < 25  # the paper's perceptible-overshoot limit
    assert "no run inside the certified sector" in mc.message
    d = mc.as_dict()
    assert d["consistent"] is True and d["diverged_inside"] == []


def test_monte_carlo_flags_a_contradicted_certificate():
    """Claim a sector that is not certified: the runs inside it that diverge are named."""
    mc = monte_carlo(Params(), n_runs=0, sector=(0.25, 0.5), certified_sector=(0.25, 0.5))
    assert not mc.consistent
    assert "DIVERGED" in mc.message
    assert all(r.inside_certified and not r.stable for r in mc.diverged_inside)
