"""Least-squares fits of a banked candidate parameter (the on-line lag and play
estimates, :mod:`bbw.core.lag_estimate` and :mod:`bbw.core.play_estimate`).

Each candidate of a bank filters the map's regressors ``d, d^2`` its own way and keeps
the statistics of a least-squares fit of the measured pressure on that pair, with its
own map: :data:`FIT_SUMS` slots, ``[phi1^2, phi1 phi2, phi2^2, phi1 p, phi2 p]``, forgotten
by a factor per counted tick. :func:`accumulate_fit` adds a sample, :func:`best_candidate`
finds the candidate whose fit leaves the least residual, interpolated between the grid's
points.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["FIT_SUMS", "SIGNIFICANCE", "accumulate_fit", "best_candidate", "significantly_better"]

#: Slots of one candidate's fit statistics.
FIT_SUMS = 5
#: How much less residual, in residual variances per counted tick, a candidate must leave
#: than the one an estimate holds for the estimate to move to it (a likelihood-ratio test,
#: 2 sigma were the ticks independent; the pressure noise is drawn once per 200 Hz tick
#: and shared by its five 1 kHz ticks, so the test is looser than that): few samples that
#: the pressure noise decides leave it where it is.
SIGNIFICANCE = 4.0


@njit(cache=True, inline="always")
def accumulate_fit(
    block: np.ndarray, m: int, f1: float, f2: float, p_bar: float, forgetting: float
) -> None:
    """Add the sample ``(f1, f2) -> p_bar`` to the statistics at ``block[m : m + 5]``."""
    block[m] = forgetting * block[m] + f1 * f1
    block[m + 1] = forgetting * block[m + 1] + f1 * f2
    block[m + 2] = forgetting * block[m + 2] + f2 * f2
    block[m + 3] = forgetting * block[m + 3] + f1 * p_bar
    block[m + 4] = forgetting * block[m + 4] + f2 * p_bar


@njit(cache=True, inline="always")
def _residual(block: np.ndarray, m: int) -> float:
    """The residual, up to the common sum of p^2, of the fit whose statistics start at
    ``block[m]``: ``-c^T M^-1 c`` with ``M = Phi^T Phi``, ``c = Phi^T p``."""
    m00, m01, m11, c0, c1 = block[m], block[m + 1], block[m + 2], block[m + 3], block[m + 4]
    det = m00 * m11 - m01 * m01
    if det > 1e-9 * max(m00 * m11, 1e-300):
        return float(-(m11 * c0 * c0 - 2.0 * m01 * c0 * c1 + m00 * c1 * c1) / det)
    return float(-c0 * c0 / max(m00, 1e-12))  # d and d^2 not told apart yet: the slope alone


@njit(cache=True, inline="always")
def significantly_better(
    block: np.ndarray, m0: int, best: int, held: int, p2_sum: float, weight: float
) -> bool:
    """Does candidate ``best`` fit significantly better (:data:`SIGNIFICANCE`) than
    candidate ``held``?

    Parameters
    ----------
    block : ndarray
        The bank's slots; the fit statistics start at ``block[m0]``, :data:`FIT_SUMS`
        per candidate.
    m0 : int
        Slot of the first candidate's statistics.
    best, held : int
        The candidate that fits best and the one the estimate holds (the grid point
        nearest it).
    p2_sum : float
        The statistics' sum of p^2, bar^2 (forgotten as they are).
    weight : float
        Their number of counted ticks (forgotten as they are).

    Returns
    -------
    bool
        True when ``best`` is ``held`` or leaves at least :data:`SIGNIFICANCE` residual
        variances per tick less residual.
    """
    if best == held:
        return True
    r_best = _residual(block, m0 + FIT_SUMS * best)
    variance = max(p2_sum + r_best, 0.0) / max(weight - 2.0, 1.0)
    return bool(_residual(block, m0 + FIT_SUMS * held) - r_best >= SIGNIFICANCE * variance)


@njit(cache=True)
def best_candidate(block: np.ndarray, m0: int, n: int) -> tuple[int, float]:
    """The candidate whose fit (statistics from ``block[m0]``, :data:`FIT_SUMS` per
    candidate) leaves the least residual: ``(index, shift)``, the best grid point and
    the move, in grid steps within ``[-1, 1]``, of the vertex of a parabola through it and
    its neighbours."""
    best = 0
    r_best = _residual(block, m0)
    for k in range(1, n):
        r = _residual(block, m0 + FIT_SUMS * k)
        if r < r_best:
            best, r_best = k, r
    shift = 0.0
    if 0 < best < n - 1:
        # the neighbours' residuals again (the same arithmetic: no array per call)
        r_lo = _residual(block, m0 + FIT_SUMS * (best - 1))
        r_hi = _residual(block, m0 + FIT_SUMS * (best + 1))
        curv = r_lo - 2.0 * r_best + r_hi
        if curv > 0.0:
            shift = 0.5 * (r_lo - r_hi) / curv
    return best, shift
