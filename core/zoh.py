"""Zero-order-hold discretisation of a continuous linear model.

``x' = A x + B u`` with ``u`` held over each sample of ``dt`` is exactly
``x[k+1] = A_d x[k] + B_d u[k]``, ``[[A_d, B_d], [0, I]] = exp([[A, B], [0, 0]] dt)``:
what ``control.c2d(..., method="zoh")`` computes, without python-control's polynomial
round trip (a run designs its position controller with it and must not import
python-control, which loads scipy.signal and matplotlib: 1-2 s of a fresh process).
"""

from __future__ import annotations

import numpy as np

__all__ = ["zoh"]


def zoh(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``(A_d, B_d)``: the zero-order-hold equivalent of ``x' = A x + B u`` at ``dt_s``.

    Parameters
    ----------
    a : ndarray, shape (n, n)
        State matrix, 1/s.
    b : ndarray, shape (n, m)
        Input matrix.
    dt_s : float
        Sample time, s.

    Returns
    -------
    a_d : ndarray, shape (n, n)
        The discrete state matrix.
    b_d : ndarray, shape (n, m)
        The discrete input matrix (the input held over each sample).
    """
    # loaded on first use, as numba's first compiled call loads it anyway
    from scipy.linalg import expm

    n, m = a.shape[0], b.shape[1]
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = a * dt_s, b * dt_s
    e = expm(block)
    return e[:n, :n], e[:n, n:]
