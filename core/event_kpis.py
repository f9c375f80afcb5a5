"""The per-event KPIs of :func:`bbw.core.metrics.braking_events` in one compiled pass.

Every event's figures are those of the straightforward NumPy definition, to the bit:
the means are taken with NumPy's own pairwise summation (:func:`pairwise_sum`, the
algorithm of ``numpy.add.reduce`` on a contiguous float64 array: blocks of 128 summed
in 8 interleaved partial sums, halves of longer runs summed separately), the maxima and
the delay's arg-min propagate NaN as ``numpy.max`` and ``numpy.argmin`` do, and every
other expression keeps NumPy's order of operations. A 5-lap stint's events cost 2–5 ms
of CPU here (a shared machine, load 4–7) against 15 ms for the same definition written
with one NumPy call per lag (the delay's 21 shifted means per event), which also grew
with ticks × events.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["EVENT_KPI_COLUMNS", "event_kpis", "pairwise_sum"]

#: The columns :func:`event_kpis` returns, in order (see
#: :class:`bbw.core.telemetry.BrakingEvent` for their meaning).
EVENT_KPI_COLUMNS = (
    "peak_p_ref_bar", "mse_bar2", "dead_zone_crossing_ms", "overshoot_pct", "delay_ms",
)


@njit(cache=True)
def _block_sum(a: np.ndarray, lo: int, n: int) -> float:
    """The leaf of :func:`pairwise_sum`: ``a[lo:lo + n]``, ``n <= 128``."""
    if n < 8:
        res = -0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = lo + 8
    whole = lo + n - n % 8
    while i < whole:
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < lo + n:
        res += a[i]
        i += 1
    return float(res)


#: Pairwise summation stops splitting at this many values.
_PAIRWISE_BLOCK = 128
_COMBINE = -1  # task marker of pairwise_sum: add the two sums on top of the stack


@njit(cache=True)
def pairwise_sum(a: np.ndarray, lo: int, n: int) -> float:
    """Sum of ``a[lo:lo + n]`` as ``numpy.sum`` computes it on a contiguous float64 array
    (the same additions in the same order).

    A run longer than 128 values is the sum of its halves (the first rounded down to a
    multiple of 8), each summed so; written with explicit stacks, since numba cannot
    cache a recursive function.

    Parameters
    ----------
    a : ndarray of float64, 1-D
        The values.
    lo, n : int
        First index and length of the run summed, ``n >= 0``.

    Returns
    -------
    float
        The sum, bit for bit ``numpy.sum(a[lo:lo + n])``.
    """
    if n <= _PAIRWISE_BLOCK:
        return _block_sum(a, lo, n)
    tasks = np.empty((192, 2), np.int64)  # (lo, n) to sum, or (_COMBINE, 0); depth < 64
    sums = np.empty(64)
    tasks[0, 0], tasks[0, 1] = lo, n
    n_tasks, n_sums = 1, 0
    while n_tasks:
        n_tasks -= 1
        start, length = tasks[n_tasks, 0], tasks[n_tasks, 1]
        if start == _COMBINE:
            n_sums -= 1
            sums[n_sums - 1] = sums[n_sums - 1] + sums[n_sums]
        elif length <= _PAIRWISE_BLOCK:
            sums[n_sums] = _block_sum(a, start, length)
            n_sums += 1
        else:
            half = length // 2
            half -= half % 8
            tasks[n_tasks, 0], tasks[n_tasks, 1] = _COMBINE, 0
            tasks[n_tasks + 1, 0], tasks[n_tasks + 1, 1] = start + half, length - half
            tasks[n_tasks + 2, 0], tasks[n_tasks + 2, 1] = start, half
            n_tasks += 3
    return float(sums[0])


@njit(cache=True)
def _max(a: np.ndarray, lo: int, hi: int) -> float:
    """``numpy.max(a[lo:hi])``: NaN if any value is NaN."""
    best = a[lo]
    for i in range(lo, hi):
        if math.isnan(a[i]):
            return math.nan
        best = max(best, a[i])
    return float(best)


@njit(cache=True)
def _mean_square_difference(ref: np.ndarray, meas: np.ndarray, lo: int, n: int, lag: int,
                            scratch: np.ndarray) -> float:
    """``numpy.mean((ref[lo:lo + n - lag] - meas[lo + lag:lo + n]) ** 2)``."""
    m = n - lag
    for i in range(m):
        d = ref[lo + i] - meas[lo + lag + i]
        scratch[i] = d * d
    return (0.0 + pairwise_sum(scratch, 0, m)) / m


@njit(cache=True)
def _crossing_ms(t_s: np.ndarray, y: np.ndarray, lo: int, hi: int, level: float) -> float:
    """Time from ``t_s[lo]`` until ``y`` first reaches ``level`` (linear interpolation),
    ms; NaN if it never does (:func:`bbw.core.metrics.crossing_time_s`)."""
    for k in range(lo, hi):
        if y[k] >= level:
            if k == lo:
                return 0.0
            y0, y1 = y[k - 1], y[k]
            frac = (level - y0) / (y1 - y0) if y1 != y0 else 0.0
            return float(1e3 * (t_s[k - 1] + frac * (t_s[k] - t_s[k - 1]) - t_s[lo]))
    return math.nan


@njit(cache=True)
def _delay_ms(ref: np.ndarray, meas: np.ndarray, lo: int, n: int, dt_s: float, lag_cap: int,
              scratch: np.ndarray) -> float:
    """Shift of ``meas`` behind ``ref`` over ``[lo, lo + n)`` minimising their mean
    squared difference, at most ``lag_cap`` ticks, ms (parabolic refinement between
    ticks); NaN for an event of fewer than 3 ticks."""
    max_lag = min(lag_cap, n - 2)
    if max_lag < 1:
        return math.nan
    cost = np.empty(max_lag + 1)
    for lag in range(max_lag + 1):
        cost[lag] = _mean_square_difference(ref, meas, lo, n, lag, scratch)
    k = 0  # numpy.argmin: the first minimum, or the first NaN
    for lag in range(1, max_lag + 1):
        if math.isnan(cost[k]):
            break
        if math.isnan(cost[lag]) or cost[lag] < cost[k]:
            k = lag
    shift = float(k)
    if 0 < k < max_lag:
        c0, c1, c2 = cost[k - 1], cost[k], cost[k + 1]
        curvature = c0 - 2 * c1 + c2
        if curvature > 0:
            shift += 0.5 * (c0 - c2) / curvature
    return 1e3 * shift * dt_s


@njit(cache=True)
def event_kpis(t_s: np.ndarray, ref: np.ndarray, meas: np.ndarray, bounds: np.ndarray,
               dt_s: float, level_bar: float, lag_cap: int) -> np.ndarray:
    """KPIs of consecutive events, the columns of :data:`EVENT_KPI_COLUMNS`.

    Parameters
    ----------
    t_s, ref, meas : ndarray, shape (n,)
        Times (s), reference and measured pressure (bar) of the events' ticks, event
        after event (contiguous float64).
    bounds : ndarray of int64, shape (m + 1,)
        Event ``j`` is ``[bounds[j], bounds[j + 1])``.
    dt_s : float
        Tick period, s.
    level_bar : float
        Measured pressure that counts as the dead zone crossed, bar.
    lag_cap : int
        Largest delay searched, ticks.

    Returns
    -------
    ndarray, shape (m, 5)
    """
    m = bounds.shape[0] - 1
    out = np.empty((m, 5))
    scratch = np.empty(t_s.shape[0])
    for j in range(m):
        lo, hi = bounds[j], bounds[j + 1]
        n = hi - lo
        peak = _max(ref, lo, hi)
        overshoot = 0.0
        if peak > 0:
            excess = 100 * (_max(meas, lo, hi) - peak) / peak
            overshoot = excess if excess > 0.0 else 0.0  # max(0.0, excess), NaN -> 0
        out[j, 0] = peak
        out[j, 1] = _mean_square_difference(ref, meas, lo, n, 0, scratch)
        out[j, 2] = _crossing_ms(t_s, meas, lo, hi, level_bar)
        out[j, 3] = overshoot
        out[j, 4] = _delay_ms(ref, meas, lo, n, dt_s, lag_cap, scratch)
    return out
