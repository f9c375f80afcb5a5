"""On-line estimate of the hydraulic lag ``T_i`` (tuned preset).

A bank of first-order lags, one per candidate of :data:`LAG_CANDIDATES_S`, filters the
estimator's regressors ``d, d^2`` at 1 kHz. In a transient (the estimated map through
the fastest and the slowest candidate disagree by more than ``_LAG_TRANSIENT_BAR``)
each candidate's pair is fitted to the measured pressure by least squares with its
own map, so that a map the estimator has not learnt yet (first contact, knock-off)
does not read as lag; at 200 Hz the estimate moves towards the best-fitting candidate.
The controller then uses it in place of the model's ``T_i*``.

The estimate's state is a block of :data:`LAG_STATE_SIZE` slots of the kernel state
(``S_LAG`` in :mod:`bbw.core.kernel_state`), laid out here: the filtered regressors
(``LAG_F``, two per candidate), the statistics of each fit (``LAG_M``,
:data:`bbw.core.candidate_fit.FIT_SUMS` per candidate), the weight seen (``LAG_W``),
the range of the estimates settled after the transients seen (``LAG_LO``, ``LAG_HI``,
with ``LAG_W_SEEN`` and ``LAG_IDLE`` telling when one ends) and the estimate, s
(``LAG_S``). A first-order lag reads the same in every transient; a play read as lag
does not, so the range (:func:`lag_settled_spread_s`) tells how far the estimate can be
trusted (the lag overdrive of :mod:`bbw.core.planner` uses it).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from bbw.core.candidate_fit import FIT_SUMS, accumulate_fit, best_candidate, significantly_better
from bbw.core.rates import POSITION_DT_S

__all__ = [
    "LAG_CANDIDATES_S",
    "LAG_S",
    "LAG_STATE_SIZE",
    "lag_bank_step",
    "lag_estimate_step",
    "lag_new_event",
    "lag_settled_spread_s",
]

#: Hydraulic lags the on-line lag estimate compares (geometric, the range of the
#: uncertainty set with margin), s.
LAG_CANDIDATES_S = tuple(0.0025 * 6.0 ** (k / 5) for k in range(6))  # 2.5 ... 15 ms
_LAG_ALPHAS = tuple(1.0 - np.exp(-POSITION_DT_S / t) for t in LAG_CANDIDATES_S)
# A position tick counts for the lag estimate while the fastest and slowest candidates
# disagree by more than this (a transient), bar; its statistics forget per counted tick.
_LAG_TRANSIENT_BAR = 0.3
_LAG_FORGETTING = 0.998
# Counted ticks before the estimate moves, and the fraction it moves per pressure tick.
_LAG_MIN_WEIGHT = 20.0
_LAG_RATE = 0.1
# Pressure ticks without a counted one after which the estimate counts as settled.
_LAG_SETTLE_TICKS = 20.0

# Layout of the block.
LAG_F = 0  # 2 slots per candidate: d (mm), d^2 (mm^2) through its lag
LAG_M = LAG_F + 2 * len(LAG_CANDIDATES_S)  # FIT_SUMS slots per candidate
LAG_W = LAG_M + FIT_SUMS * len(LAG_CANDIDATES_S)  # weight of the statistics
LAG_P2 = LAG_W + 1  # their sum of p^2, bar^2
LAG_W_SEEN = LAG_P2 + 1  # the weight at the last pressure tick
LAG_IDLE = LAG_W_SEEN + 1  # pressure ticks since the weight last grew
LAG_LO = LAG_IDLE + 1  # lowest and highest settled estimate, s (0: none yet)
LAG_HI = LAG_LO + 1
#: Slot of the estimate T_i (s) in the block.
LAG_S = LAG_HI + 1
#: Length of the lag estimate's block of the kernel state.
LAG_STATE_SIZE = LAG_S + 1


@njit(cache=True)
def lag_new_event(lag: np.ndarray) -> None:
    """At the start of a braking event: each event's fit is its own (one map per fit;
    a knock-off changes it), the filtered regressors and the estimate carry on."""
    lag[LAG_M : LAG_P2 + 1] = 0.0


@njit(cache=True)
def lag_bank_step(
    lag: np.ndarray, d_mm: float, b: float, a: float, p_meas_bar: float, use: bool
) -> None:
    """One 1 kHz step of the lag estimate: the regressors ``d, d^2`` through each
    candidate lag and, in a transient (the estimated map through the fastest and the
    slowest candidate disagree) when ``use``, the statistics of a least-squares fit of
    the measurement on each candidate's pair. Each candidate fits its own map, so a map
    the estimator has not learnt yet (first contact, knock-off) does not read as lag."""
    n = len(LAG_CANDIDATES_S)
    for k in range(n):
        f = LAG_F + 2 * k
        lag[f] += (d_mm - lag[f]) * _LAG_ALPHAS[k]
        lag[f + 1] += (d_mm * d_mm - lag[f + 1]) * _LAG_ALPHAS[k]
    last = LAG_F + 2 * (n - 1)
    spread = b * (lag[LAG_F] - lag[last]) + a * (lag[LAG_F + 1] - lag[last + 1])
    if not use or abs(spread) < _LAG_TRANSIENT_BAR:
        return
    for k in range(n):
        accumulate_fit(
            lag, LAG_M + FIT_SUMS * k, lag[LAG_F + 2 * k], lag[LAG_F + 2 * k + 1], p_meas_bar,
            _LAG_FORGETTING,
        )
    lag[LAG_W] = _LAG_FORGETTING * lag[LAG_W] + 1.0
    lag[LAG_P2] = _LAG_FORGETTING * lag[LAG_P2] + p_meas_bar * p_meas_bar


@njit(cache=True)
def lag_estimate_step(lag: np.ndarray) -> None:
    """At 200 Hz: move the lag estimate towards the candidate that fits best (parabolic
    interpolation of the residuals on the geometric grid), once it fits significantly
    better than the grid point nearest the estimate
    (:func:`bbw.core.candidate_fit.significantly_better`). When a transient starts after
    :data:`_LAG_SETTLE_TICKS` without one, the estimate the last one settled at widens the
    range of settled estimates (:func:`lag_settled_spread_s`)."""
    if lag[LAG_W] > lag[LAG_W_SEEN]:
        if lag[LAG_IDLE] >= _LAG_SETTLE_TICKS and lag[LAG_W] > _LAG_MIN_WEIGHT:
            settled = lag[LAG_S]
            first = lag[LAG_HI] == 0.0
            lag[LAG_LO] = settled if first else min(lag[LAG_LO], settled)
            lag[LAG_HI] = settled if first else max(lag[LAG_HI], settled)
        lag[LAG_IDLE] = 0.0
    else:
        lag[LAG_IDLE] += 1.0
    lag[LAG_W_SEEN] = lag[LAG_W]
    if lag[LAG_W] < _LAG_MIN_WEIGHT:
        return
    n = len(LAG_CANDIDATES_S)
    best, shift = best_candidate(lag, LAG_M, n)
    ratio = LAG_CANDIDATES_S[1] / LAG_CANDIDATES_S[0]
    # a first contact on a slow ramp, whose few transient ticks the pressure noise
    # decides, leaves the estimate where it is
    held = round(math.log(lag[LAG_S] / LAG_CANDIDATES_S[0]) / math.log(ratio))
    held = min(max(held, 0), n - 1)
    if not significantly_better(lag, LAG_M, best, held, lag[LAG_P2], lag[LAG_W]):
        return
    estimate = LAG_CANDIDATES_S[best] * ratio**shift
    lag[LAG_S] += (estimate - lag[LAG_S]) * _LAG_RATE


@njit(cache=True, inline="always")
def lag_settled_spread_s(lag: np.ndarray) -> float:
    """How far apart the estimates settled after the transients seen (the estimate now
    among them). A first-order lag reads the same in every transient; a play read as lag
    does not (its crossing depends on the transient's direction and speed). The range is
    kept for the whole run: one transient that disagrees keeps the lag overdrive of
    :mod:`bbw.core.planner` off from then on (the controller of before it).

    Parameters
    ----------
    lag : ndarray
        The lag estimate's block of the kernel state.

    Returns
    -------
    float
        The spread, s; infinite before a transient has settled.
    """
    if lag[LAG_HI] == 0.0:
        return np.inf
    return float(max(lag[LAG_HI], lag[LAG_S]) - min(lag[LAG_LO], lag[LAG_S]))
