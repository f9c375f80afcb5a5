"""On-line estimate of the play (half-width of the map's hysteresis) of the tuned preset.

The play inverse leads the piston by the play in the direction of motion, and the
estimator's regressors follow the map side of the play; both used the model's play,
so a plant with more play than the model swept inside its play and one with less was
over-compensated. A bank of candidate plays (:data:`PLAY_CANDIDATES_MM`) follows the
measured position, each through its own play, and filters the regressors ``d, d^2``
through the lag estimate; while the piston is past the dead zone each candidate's pair
is fitted to the measured pressure by least squares with its own map
(:mod:`bbw.core.candidate_fit`) while the request moves, and at 200 Hz the estimate
moves towards the candidate that fits best. The controller takes the estimate, less
its accuracy, when the plan reverses (the play inverse, :mod:`bbw.core.play_inverse`,
plans the crossing of a wide play with the estimate in full). A play shows in the
pressure at every reversal of the piston: the pressure holds while the piston crosses the
play.

The estimate's state is a block of :data:`PLAY_STATE_SIZE` slots of the kernel state
(``S_PLAY_EST`` in :mod:`bbw.core.kernel_state`), laid out here: the map side of each
candidate's play (``PLAY_XH``, mm), the filtered regressors (``PLAY_F``, two per
candidate), the fit statistics (``PLAY_M``), the weight seen (``PLAY_W``) and the
estimate, m (``PLAY_H``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from bbw.core.candidate_fit import FIT_SUMS, accumulate_fit, best_candidate

__all__ = [
    "PLAY_CANDIDATES_MM",
    "PLAY_H",
    "PLAY_MARGIN_M",
    "PLAY_REQUEST_STEP_PA",
    "PLAY_STATE_SIZE",
    "compensated_play_m",
    "play_bank_step",
    "play_estimate_step",
    "play_fitted",
    "play_in_use",
    "play_new_event",
]

#: Plays the on-line play estimate compares (the uncertainty set's 0-0.05 mm with
#: margin, on an even grid), mm.
PLAY_CANDIDATES_MM = tuple(0.01 * k for k in range(7))  # 0 ... 0.06 mm
#: The estimate's accuracy (half the grid's step), m (:func:`compensated_play_m`).
PLAY_MARGIN_M = 0.005e-3
#: Change of the request per pressure tick (Pa, 2 bar/s) above which the kernel lets the
#: bank fit: in a hold the widest candidate fits best, its play filtering the encoder's
#: noise away, so only a moving request tells plays apart.
PLAY_REQUEST_STEP_PA = 0.01e5
# Forgetting of the fit statistics per counted position tick (memory ~ 0.5 s).
_PLAY_FORGETTING = 0.998
# Counted ticks before the estimate moves, and the fraction it moves per pressure tick.
_PLAY_MIN_WEIGHT = 50.0
_PLAY_RATE = 0.05

# Layout of the block.
PLAY_XH = 0  # 1 slot per candidate: map side of its play, mm
PLAY_F = PLAY_XH + len(PLAY_CANDIDATES_MM)  # 2 slots per candidate: d, d^2 through the lag
PLAY_M = PLAY_F + 2 * len(PLAY_CANDIDATES_MM)  # FIT_SUMS slots per candidate
PLAY_W = PLAY_M + FIT_SUMS * len(PLAY_CANDIDATES_MM)  # weight of the statistics
#: Slot of the estimate (half-width, m) in the block.
PLAY_H = PLAY_W + 1
#: Length of the play estimate's block of the kernel state.
PLAY_STATE_SIZE = PLAY_H + 1


@njit(cache=True)
def play_new_event(play: np.ndarray, x_meas_mm: float, x_dz_mm: float) -> None:
    """At the start of a braking event: each event's fit is its own (one map per fit),
    the estimate carries on. The bank runs only in braking events (the kernel skips it
    at rest), so each candidate starts at rest from the measured position ``x_meas_mm``:
    its play side there, its regressors at their steady state."""
    for k in range(len(PLAY_CANDIDATES_MM)):
        play[PLAY_XH + k] = x_meas_mm
        d = max(x_meas_mm - x_dz_mm, 0.0)
        play[PLAY_F + 2 * k] = d
        play[PLAY_F + 2 * k + 1] = d * d
    play[PLAY_M : PLAY_W + 1] = 0.0


@njit(cache=True)
def play_bank_step(
    play: np.ndarray, x_meas_mm: float, x_dz_mm: float, lag_alpha: float, p_meas_bar: float,
    use: bool,
) -> None:
    """One 1 kHz step of the play estimate: each candidate's map side of its play from
    the measured position, its regressors ``d, d^2`` through the lag (``lag_alpha``, of
    the position tick) and, when ``use``, the statistics of its fit to the measurement."""
    n = len(PLAY_CANDIDATES_MM)
    # a tick tells plays apart once the piston has reversed: the widest candidate is
    # then inside its play (in a travel one way each candidate is only shifted, which
    # a lag the estimate has not found yet reads as play)
    widest = PLAY_CANDIDATES_MM[n - 1]
    use = use and abs(x_meas_mm - play[PLAY_XH + n - 1]) < widest
    for k in range(n):
        h = PLAY_CANDIDATES_MM[k]
        xh = play[PLAY_XH + k]
        if x_meas_mm > xh + h:
            xh = x_meas_mm - h
        elif x_meas_mm < xh - h:
            xh = x_meas_mm + h
        play[PLAY_XH + k] = xh
        d = max(xh - x_dz_mm, 0.0)
        f = PLAY_F + 2 * k
        play[f] += (d - play[f]) * lag_alpha
        play[f + 1] += (d * d - play[f + 1]) * lag_alpha
        if use:
            accumulate_fit(
                play, PLAY_M + FIT_SUMS * k, play[f], play[f + 1], p_meas_bar, _PLAY_FORGETTING
            )
    if use:
        play[PLAY_W] = _PLAY_FORGETTING * play[PLAY_W] + 1.0


@njit(cache=True, inline="always")
def compensated_play_m(estimate_m: float, model_m: float) -> float:
    """The play the inverse compensates, m: the estimate up to the model's play (a plant
    with less play than the model is not kicked), beyond it the estimate less its
    accuracy :data:`PLAY_MARGIN_M`, never below the model's. A play inverse that leads
    by more than the plant's play rings (+2 to +3.4 dB in the sweep for plays of
    0.012-0.02 mm compensated in full); one that leads by less costs bandwidth (the
    nominal plant: 31.7 Hz with its 0.01 mm compensated, 21 Hz with 0.005 mm)."""
    if estimate_m <= model_m:
        return estimate_m
    return max(estimate_m - PLAY_MARGIN_M, model_m)


@njit(cache=True, inline="always")
def play_fitted(play: np.ndarray) -> bool:
    """Has the estimate been fitted in this event (enough counted ticks to move)?"""
    return bool(play[PLAY_W] >= _PLAY_MIN_WEIGHT)


@njit(cache=True, inline="always")
def play_in_use(
    play: np.ndarray, used_m: float, direction: float, step_m: float, model_m: float
) -> tuple[float, float]:
    """The play the controller uses and the direction of the plan after its move
    ``step_m``: ``(used_m, direction)``. When the plan reverses and the estimate has been
    fitted in this event, the estimate (:func:`compensated_play_m`) becomes the one used;
    within a travel one way a growing play would push the piston on."""
    if step_m * direction < 0.0 and play_fitted(play):
        used_m = compensated_play_m(play[PLAY_H], model_m)
    if step_m != 0.0:
        direction = 1.0 if step_m > 0.0 else -1.0
    return used_m, direction


@njit(cache=True)
def play_estimate_step(play: np.ndarray) -> None:
    """At 200 Hz: move the play estimate towards the candidate that fits best (parabolic
    interpolation of the residuals on the even grid)."""
    if not play_fitted(play):
        return
    best, shift = best_candidate(play, PLAY_M, len(PLAY_CANDIDATES_MM))
    step_mm = PLAY_CANDIDATES_MM[1] - PLAY_CANDIDATES_MM[0]
    estimate_m = (PLAY_CANDIDATES_MM[best] + step_mm * shift) * 1e-3
    play[PLAY_H] += (estimate_m - play[PLAY_H]) * _PLAY_RATE
