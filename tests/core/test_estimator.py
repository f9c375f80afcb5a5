"""The RLS of the map coefficients, eq. (15)-(17), with regularised forgetting.

Units as in bbw.core.estimator: d in mm, pressure in bar, theta = [b, a] in bar/mm and
bar/mm^2; the truth is the design map a* = b* = 2 (docs/design.md §3).

Measured with the seeds below (for the report): under collinear excitation
d = 1.56 +- 0.06 mm with a 0.05 bar bias and 0.05 bar sensor noise, the largest
excursion of a over 5 s of ticks is 0.13-0.18 bar/mm^2 with floor = 0 and 0.025-0.048
with the simulation's floor of 2 (3.7-6.2x less); b: 0.24-0.31 against 0.07-0.11
bar/mm (2.9-3.9x less). When the excitation then collapses to +-0.002 mm, floor = 0
runs into the clamps (a = 20, b = 0.05) while floor = 2 stays within 0.07 of the truth.
"""

from __future__ import annotations

import numpy as np
import pytest

from bbw.core.estimator import RLS_STATE_SIZE, rls_init, rls_update

A_TRUE, B_TRUE = 2.0, 2.0
MU = 0.995  # estimator.forgetting default
FLOOR = 2.0  # bbw.core.simulation._RLS_INFORMATION_FLOOR
CLAMPS = (0.05, 20.0, 0.05, 20.0)  # b_min, b_max, a_min, a_max (estimator defaults)


def _pressure(d_mm: np.ndarray, a: float = A_TRUE, b: float = B_TRUE) -> np.ndarray:
    return a * d_mm**2 + b * d_mm


def _run(d_mm, y_bar, *, floor, start=(0.5, 6.0), info0=0.01, mu=MU, deadband=0.0,
         clamps=CLAMPS):
    """Feed the estimator; returns the final state and the [b, a] history."""
    state = rls_init(start[0], start[1], info0)
    hist = np.empty((len(d_mm), 2))
    for k, (d, y) in enumerate(zip(d_mm, y_bar, strict=True)):
        rls_update(state, d, d * d, y, mu, floor, deadband, *clamps)
        hist[k] = state[:2]
    return state, hist


def test_state_layout() -> None:
    s = rls_init(2.5, 1.5, 0.01)
    assert s.shape == (RLS_STATE_SIZE,)
    np.testing.assert_array_equal(s, [2.5, 1.5, 0.01, 0.0, 0.01])
    with pytest.raises(ValueError, match="information0"):
        rls_init(2.0, 2.0, 0.0)
    with pytest.raises(ValueError, match="information0"):
        rls_init(2.0, 2.0, float("nan"))


@pytest.mark.parametrize("floor", [0.0, FLOOR, 20.0])
def test_noiseless_data_recover_the_map(floor: float) -> None:
    # travel spread over the operative zone (0.2-4 mm, 0.5-40 bar): a and b separable.
    # The estimation error decays at least like mu^n after any clamping transient, so
    # 4000 ticks (0.995^4000 ~ 2e-9) reach rtol 1e-6 from the wrong start (b=0.5, a=6)
    d = np.random.default_rng(0).uniform(0.2, 4.0, 4000)
    state, hist = _run(d, _pressure(d), floor=floor)
    assert state[0] == pytest.approx(B_TRUE, rel=1e-6), f"b with floor={floor}"
    assert state[1] == pytest.approx(A_TRUE, rel=1e-6), f"a with floor={floor}"
    # the prediction error, the quantity the RLS minimises, is gone
    final_err = _pressure(d[-100:]) - (state[0] * d[-100:] + state[1] * d[-100:] ** 2)
    assert np.max(np.abs(final_err)) < 1e-5  # bar


def test_floor_zero_is_the_papers_information_update() -> None:
    # with floor = 0 the information matrix is exactly R_t = mu R_{t-1} + phi phi^T
    d = np.random.default_rng(1).uniform(0.2, 4.0, 300)
    state, _ = _run(d, _pressure(d), floor=0.0)
    weights = MU ** np.arange(len(d) - 1, -1, -1)
    phi = np.stack([d, d**2], axis=1)
    r = MU ** len(d) * 0.01 * np.eye(2) + (phi * weights[:, None]).T @ phi
    np.testing.assert_allclose(state[2:], [r[0, 0], r[0, 1], r[1, 1]], rtol=1e-10)


def test_information_never_drops_below_the_floor_bound() -> None:
    # R_t >= (1 - mu^t) R_floor + mu^t R_0 whatever the excitation: P = R^-1 stays
    # below 1/floor in every direction (the whole point of the regularisation)
    rng = np.random.default_rng(2)
    d = np.concatenate([rng.uniform(0.2, 4.0, 200), np.full(3000, 1.56)])  # then no spread
    state = rls_init(0.5, 6.0, 0.01)
    for t, di in enumerate(d, start=1):
        rls_update(state, di, di * di, _pressure(di), MU, FLOOR, 0.0, *CLAMPS)
        r = np.array([[state[2], state[3]], [state[3], state[4]]])
        bound = (1 - MU**t) * FLOOR + MU**t * 0.01
        assert np.linalg.eigvalsh(r)[0] >= bound * (1 - 1e-9), f"tick {t}"


def test_estimates_stay_within_their_clamps() -> None:
    # a plant beyond the admissible range (a = 35, b = 0.01) and noisy, outlier-ridden
    # data: the projection keeps every intermediate estimate inside [min, max]
    rng = np.random.default_rng(3)
    d = rng.uniform(0.1, 4.0, 3000)
    y = _pressure(d, a=35.0, b=0.01) + rng.standard_normal(3000) * 0.5
    y[::97] += 200.0  # spikes
    for floor in (0.0, FLOOR):
        _, hist = _run(d, y, floor=floor, start=(2.0, 2.0))
        b_min, b_max, a_min, a_max = CLAMPS
        assert np.all((hist[:, 0] >= b_min) & (hist[:, 0] <= b_max)), "b left its range"
        assert np.all((hist[:, 1] >= a_min) & (hist[:, 1] <= a_max)), "a left its range"
        assert hist[:, 1].max() == a_max, "the a clamp should have been active (sanity)"


def test_deadband_freezes_small_errors() -> None:
    state = rls_init(2.0, 2.0, 0.01)
    before = state.copy()
    err = rls_update(state, 1.0, 1.0, 4.0 + 0.019, MU, FLOOR, 0.02, *CLAMPS)
    assert err == pytest.approx(0.019)
    np.testing.assert_array_equal(state, before)  # nothing forgotten either
    rls_update(state, 1.0, 1.0, 4.0 + 0.021, MU, FLOOR, 0.02, *CLAMPS)
    assert not np.array_equal(state, before)


# ---------------------------------------------------------------------------------------
# poor (collinear) excitation


def _collinear(seed: int, n: int = 6000, spread_mm: float = 0.06):
    rng = np.random.default_rng(seed)
    d = 1.56 + rng.uniform(-spread_mm, spread_mm, n)  # ~ 8 bar, a sweep around one point
    return rng, d


def test_floor_still_converges_to_the_biased_least_squares_fit() -> None:
    # the floor pulls towards the previous estimate, not towards a prior: with a bias
    # the fixed point is the same least-squares fit as the paper's RLS (a constant
    # 0.05 bar over 1.5-1.62 mm is absorbed as da = -c/d0^2, db = 2c/d0)
    _, d = _collinear(4, n=20000)
    y = _pressure(d) + 0.05
    ls = np.linalg.lstsq(np.stack([d, d**2], axis=1), y, rcond=None)[0]
    assert ls[1] == pytest.approx(A_TRUE - 0.05 / 1.56**2, abs=2e-3)
    for floor in (0.0, FLOOR):
        state, _ = _run(d, y, floor=floor, start=(2.0, 2.0))
        np.testing.assert_allclose(state[:2], ls, atol=5e-3, err_msg=f"floor={floor}")


@pytest.mark.parametrize("seed", range(5))
def test_regularised_forgetting_limits_drift_under_collinear_excitation(seed: int) -> None:
    rng, d = _collinear(seed)
    # small bias (0.05 bar, less than the +-0.066 bar the 0.01 mm play makes at this
    # slope) plus 0.05 bar sensor noise; both estimators start at the truth
    y = _pressure(d) + 0.05 + 0.05 * rng.standard_normal(len(d))
    start = (B_TRUE, A_TRUE)
    _, free = _run(d, y, floor=0.0, start=start)
    _, reg = _run(d, y, floor=FLOOR, start=start)
    burn = 1000  # 5 s at 200 Hz: past the start-up from the small initial information
    dev_free = np.max(np.abs(free[burn:] - start), axis=0)
    dev_reg = np.max(np.abs(reg[burn:] - start), axis=0)
    print(f"seed {seed}: max |b - b*|, |a - a*|: floor=0 {dev_free.round(3)}, "
          f"floor={FLOOR:g} {dev_reg.round(3)}")
    # the noise excites the weak direction of [d, d^2]: E[phi phi^T] has eigenvalues
    # 8.4 and 8.7e-4 mm^2..mm^4 here, so with floor = 0 and a memory of 1/(1 - mu) = 200
    # ticks the information along it is ~0.17 (P ~ 6) and each noise sample moves a, b
    # along it; the floor raises that information to ~2.2. Threshold 2.5x (measured
    # 2.9-6.2x over these seeds).
    assert np.all(dev_reg * 2.5 < dev_free), (dev_free, dev_reg)
    assert dev_reg[1] < 0.06, f"a drifted by {dev_reg[1]:.3f} bar/mm^2 despite the floor"


def test_regularised_forgetting_survives_loss_of_excitation() -> None:
    # the brake held: after 10 s of the sweep the travel stays within +-0.002 mm for
    # 20 s. With floor = 0 the information in the weak direction decays like mu^t and
    # noise then drives the estimates into the clamps (the paper's covariance windup)
    rng, d = _collinear(0)
    d[2000:] = 1.56 + rng.uniform(-0.002, 0.002, len(d) - 2000)
    y = _pressure(d) + 0.05 + 0.05 * rng.standard_normal(len(d))
    start = (B_TRUE, A_TRUE)
    _, free = _run(d, y, floor=0.0, start=start)
    _, reg = _run(d, y, floor=FLOOR, start=start)
    dev_free = np.max(np.abs(free[1000:] - start), axis=0)
    dev_reg = np.max(np.abs(reg[1000:] - start), axis=0)
    # a and b are each around 2: a drift of more than 1 in either is the windup
    assert np.max(dev_free) > 1.0, f"sanity: floor=0 should wind up, drifted {dev_free}"
    assert np.all(dev_reg < 0.15), f"regularised estimator drifted {dev_reg}"
