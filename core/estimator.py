"""Recursive least squares of the map coefficients, eq. (15)-(17).

The regressor is ``phi = [d, d**2]`` with ``d = x - x_dz`` in millimetres and the
parameter vector ``theta = [b, a]`` in bar/mm and bar/mm^2 (the estimator works in
these units so that its information matrix stays well conditioned; callers convert).

The update is the paper's RLS with forgetting factor ``mu`` written in information
form, ``R_t = mu R_{t-1} + phi phi^T``, with three guards against the drift a constant
forgetting factor shows under poor excitation:

* *regularised forgetting*: ``R_t = mu R_{t-1} + (1 - mu) R_floor + phi phi^T``. What
  is forgotten is replaced by a floor of information, so the covariance ``P = R^-1``
  stays below ``R_floor^-1`` in every direction however long the excitation stays in
  one direction; with ``R_floor = 0`` this is exactly eq. (17);
* a dead band: no update while the prediction error is below ``deadband_bar``;
* error-driven forgetting: a prediction error ``e`` well beyond what the map explains
  forgets faster, ``1 - mu_e = (1 - mu) (1 + (e / e_0)**2)`` (at most ``1 - MU_MIN``),
  so that a map that changed back between two events (the pads knocked off, then
  pushed back) is re-learnt within the rise, not over a second of holding;
* projection of the estimate onto the physical ranges of a and b, in the metric of
  the information matrix.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["MU_MIN", "RLS_STATE_SIZE", "rls_init", "rls_update"]

#: Layout of the estimator state: ``[b, a, R00, R01, R11]``.
RLS_STATE_SIZE = 5
#: Lowest forgetting factor the error-driven forgetting reaches (memory ~ 5 updates).
MU_MIN = 0.8


def rls_init(b0_bar_per_mm: float, a0_bar_per_mm2: float, information0: float) -> np.ndarray:
    """Initial estimator state.

    Parameters
    ----------
    b0_bar_per_mm, a0_bar_per_mm2 : float
        Initial estimates (the controller's model of the map).
    information0 : float
        Initial information ``R_0 = information0 * I``; small means little trust in
        the initial estimates.
    """
    if not (information0 > 0):
        raise ValueError(f"information0={information0} must be positive")
    return np.array([b0_bar_per_mm, a0_bar_per_mm2, information0, 0.0, information0])


@njit(cache=True)
def rls_update(
    state: np.ndarray,
    phi1: float,
    phi2: float,
    y: float,
    mu: float,
    floor: float,
    deadband: float,
    b_min: float,
    b_max: float,
    a_min: float,
    a_max: float,
    error_scale: float = 0.0,
) -> float:
    """One estimator update with regressor ``[phi1, phi2]`` and measurement ``y``.

    Parameters
    ----------
    state : ndarray, shape (5,)
        ``[b, a, R00, R01, R11]``, updated in place.
    phi1, phi2 : float
        Regressors ``d`` (mm) and ``d**2`` (mm^2).
    y : float
        Measured pressure, bar.
    mu : float
        Forgetting factor.
    floor : float
        Information floor ``R_floor = floor * I`` (0 gives the paper's eq. (17)).
    deadband : float
        No update while ``|y - phi^T theta| < deadband`` (bar).
    b_min, b_max, a_min, a_max : float
        Admissible ranges of the estimates.
    error_scale : float
        ``e_0`` of the error-driven forgetting, bar (0: constant ``mu``).

    Returns
    -------
    float
        The prediction error before the update, bar.
    """
    err = y - (phi1 * state[0] + phi2 * state[1])
    if abs(err) < deadband:
        return err
    if error_scale > 0.0:
        ratio = err / error_scale
        mu = max(1.0 - (1.0 - mu) * (1.0 + ratio * ratio), MU_MIN)
    r00 = mu * state[2] + (1.0 - mu) * floor + phi1 * phi1
    r01 = mu * state[3] + phi1 * phi2
    r11 = mu * state[4] + (1.0 - mu) * floor + phi2 * phi2
    det = r00 * r11 - r01 * r01
    if det <= 0.0:
        return err
    # theta += R^-1 phi err
    g0 = (r11 * phi1 - r01 * phi2) / det
    g1 = (r00 * phi2 - r01 * phi1) / det
    b = state[0] + g0 * err
    a = state[1] + g1 * err
    # Projection in the metric of R: when one estimate leaves its range, the other takes
    # its best value given the bound (clamping each alone would let the coupled one run
    # away, as it did in the knock-off event), then is kept in its own range.
    a_c = min(max(a, a_min), a_max)
    if a_c != a:
        b -= r01 / r00 * (a_c - a)
    b_c = min(max(b, b_min), b_max)
    if b_c != b:
        a_c = min(max(a_c - r01 / r11 * (b_c - b), a_min), a_max)
    state[0] = b_c
    state[1] = a_c
    state[2] = r00
    state[3] = r01
    state[4] = r11
    return err
