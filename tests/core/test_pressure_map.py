"""The static map of the operative zone, eq. (11), its slope and its inverse, eq. (13).

SI units throughout: 1 bar/mm^2 = 1e11 Pa/m^2, 1 bar/mm = 1e8 Pa/m. Round trips are
compared at rtol 1e-12: a handful of float64 operations (a few ulp, ~1e-15) with two
orders of margin; the textbook form of eq. (13) would lose ~8 digits to cancellation
when a*p << b^2, which is what the "tiny a" cases catch.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bbw.core.pressure_map import invert_map_m, map_slope_pa_per_m, static_pressure_pa

BAR_PER_MM2 = 1e11  # Pa/m^2
BAR_PER_MM = 1e8  # Pa/m
RTOL = 1e-12

# Curvatures and slopes over the parameter ranges of bbw.core.params (0.01 .. 100)
A_GRID = [0.01 * BAR_PER_MM2, 0.5 * BAR_PER_MM2, 2.0 * BAR_PER_MM2, 20.0 * BAR_PER_MM2,
          100.0 * BAR_PER_MM2]
B_GRID = [0.01 * BAR_PER_MM, 0.5 * BAR_PER_MM, 2.0 * BAR_PER_MM, 20.0 * BAR_PER_MM,
          100.0 * BAR_PER_MM]
D_GRID_M = np.unique(np.concatenate([np.geomspace(1e-9, 1e-3, 25), np.linspace(1e-3, 10e-3, 25)]))
P_GRID_PA = np.unique(np.concatenate([np.geomspace(1.0, 1e5, 20), np.linspace(1e5, 200e5, 30)]))


@pytest.mark.parametrize("a", A_GRID)
@pytest.mark.parametrize("b", B_GRID)
def test_invert_of_map_is_identity(a: float, b: float) -> None:
    for d in D_GRID_M:
        back = invert_map_m(static_pressure_pa(d, a, b), a, b)
        assert back == pytest.approx(d, rel=RTOL), f"d={d} m, a={a}, b={b}"


@pytest.mark.parametrize("a", A_GRID)
@pytest.mark.parametrize("b", B_GRID)
def test_map_of_invert_is_identity(a: float, b: float) -> None:
    for p in P_GRID_PA:
        again = static_pressure_pa(invert_map_m(p, a, b), a, b)
        assert again == pytest.approx(p, rel=RTOL), f"p={p} Pa, a={a}, b={b}"


def test_defaults_give_the_design_pressures() -> None:
    a, b = 2.0 * BAR_PER_MM2, 2.0 * BAR_PER_MM
    # p(d = 2 mm) = 2*4 + 2*2 = 12 bar (docs/design.md §3); 5 bar at d = (sqrt(11) - 1)/2 mm
    assert static_pressure_pa(2e-3, a, b) == pytest.approx(12e5, rel=RTOL)
    assert invert_map_m(12e5, a, b) == pytest.approx(2e-3, rel=RTOL)
    assert invert_map_m(5e5, a, b) == pytest.approx((math.sqrt(11.0) - 1.0) / 2 * 1e-3, rel=RTOL)


@pytest.mark.parametrize("a", [0.0, 1e-30, 1e-3, 1.0, 1e3])
def test_inverse_is_stable_for_tiny_curvature(a: float) -> None:
    # With a*p << b^2 the map is linear: d = p/b. The paper's form
    # (-b + sqrt(b^2 + 4 a p)) / (2 a) divides a cancelled difference by a tiny a.
    b = 2.0 * BAR_PER_MM
    for p in (1.0, 1e3, 5e5, 50e5):
        d = invert_map_m(p, a, b)
        assert math.isfinite(d)
        linear = p / b
        # first-order correction of the series d = p/b - a p^2/b^3 + ...
        assert d == pytest.approx(linear - a * p * p / b**3, rel=RTOL), (a, p)
        assert static_pressure_pa(d, a, b) == pytest.approx(p, rel=RTOL)


def test_inverse_agrees_with_paper_form_where_that_form_is_accurate() -> None:
    a, b = 2.0 * BAR_PER_MM2, 2.0 * BAR_PER_MM
    for p in P_GRID_PA[P_GRID_PA > 1e4]:
        paper = (-b + math.sqrt(b * b + 4 * a * p)) / (2 * a)
        # the paper's form loses digits to cancellation: compare at 1e-9 only
        assert invert_map_m(p, a, b) == pytest.approx(paper, rel=1e-9)


def test_slope_is_the_derivative_of_the_map() -> None:
    for a in A_GRID:
        for b in B_GRID:
            for d in (1e-4, 1e-3, 2e-3, 5e-3):
                h = 1e-9  # central difference of a quadratic is exact up to rounding
                fd = (static_pressure_pa(d + h, a, b) - static_pressure_pa(d - h, a, b)) / (2 * h)
                slope = map_slope_pa_per_m(d, a, b)
                assert slope == pytest.approx(2 * a * d + b, rel=RTOL)
                assert slope == pytest.approx(fd, rel=1e-6), (a, b, d)
    # in and at the edge of the dead zone the slope is b (the map's right derivative)
    assert map_slope_pa_per_m(0.0, 2e11, 2e8) == 2e8
    assert map_slope_pa_per_m(-1e-3, 2e11, 2e8) == 2e8
    # design working points: 5 bar -> 6.633 bar/mm, 12 bar -> 10 bar/mm
    a, b = 2.0 * BAR_PER_MM2, 2.0 * BAR_PER_MM
    assert map_slope_pa_per_m(invert_map_m(5e5, a, b), a, b) / BAR_PER_MM == pytest.approx(
        math.sqrt(44.0), rel=RTOL
    )
    assert map_slope_pa_per_m(invert_map_m(12e5, a, b), a, b) / BAR_PER_MM == pytest.approx(
        10.0, rel=RTOL
    )


def test_dead_zone_gives_zero() -> None:
    a, b = 2.0 * BAR_PER_MM2, 2.0 * BAR_PER_MM
    for d in (-5e-3, -1e-9, 0.0):
        assert static_pressure_pa(d, a, b) == 0.0, "no pressure before the reservoir holes close"
    for p in (-1e5, -1e-12, 0.0):
        assert invert_map_m(p, a, b) == 0.0, "non-positive pressure maps to the dead-zone edge"
    # continuous at the edge: the first micrometre gives b * 1e-6 m of pressure
    assert static_pressure_pa(1e-6, a, b) == pytest.approx(b * 1e-6 + a * 1e-12, rel=RTOL)


def test_map_is_monotonic() -> None:
    # the inversion of eq. (13) relies on a strictly increasing map for a, b > 0
    a, b = 2.0 * BAR_PER_MM2, 2.0 * BAR_PER_MM
    p = np.array([static_pressure_pa(d, a, b) for d in D_GRID_M])
    assert np.all(np.diff(p) > 0)
    d = np.array([invert_map_m(q, a, b) for q in P_GRID_PA])
    assert np.all(np.diff(d) > 0)
