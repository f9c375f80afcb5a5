"""The first-order recursive filter ``y[k] = decay y[k-1] + gain x[k]``, compiled.

What ``scipy.signal.lfilter([gain], [1, -decay], x, zi=[decay y0])`` computes, to the
bit (the same multiplications and additions in the same order), without importing
``scipy.signal``: that import costs about a second of a fresh process, and the map's
heating (:mod:`bbw.core.map_drift`) and the synthetic laps' lever noise run it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["first_order_filter"]


@njit(cache=True)
def _recursion(x: np.ndarray, decay: float, gain: float, y0: float) -> np.ndarray:
    y = np.empty(x.shape[0])
    state = decay * y0
    for k in range(x.shape[0]):
        value = gain * x[k] + state
        y[k] = value
        state = decay * value
    return y


def first_order_filter(x: np.ndarray, decay: float, *, gain: float = 1.0,
                       y0: float = 0.0) -> np.ndarray:
    """Filter ``x`` through ``y[k] = decay y[k-1] + gain x[k]``.

    Parameters
    ----------
    x : ndarray
        Input samples (1-D, converted to float).
    decay : float
        Pole of the filter, per sample.
    gain : float
        Input gain.
    y0 : float
        Output before the first sample, ``y[-1]``.

    Returns
    -------
    ndarray
        ``y``, as long as ``x``.
    """
    return _recursion(np.ascontiguousarray(x, dtype=np.float64), float(decay), float(gain),
                      float(y0))
