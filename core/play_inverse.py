"""The play inverse of the tuned preset.

The plant's pressure follows the map side of the play, which moves only once the piston
has crossed the play's full width ``2 h`` after a reversal. The inverse has two parts:

- while the play in use is near the model's (up to :data:`PLANNED_FROM_MODEL_PLAYS`
  times it), the position reference leads the plan by the play in the direction of
  motion, taken up at ``play_rate`` times the plan's speed (:func:`play_lead_m`): the
  lead the preset is tuned with;
- a wider play in use (the on-line estimate, :mod:`bbw.core.play_estimate`) is
  planned: the planner
  (:func:`bbw.core.planner.plan_step`) takes the piston to the pressure loop's target
  plus the estimated play in the target's direction (:func:`planned_target_m`), so
  at each reversal of the target it crosses it rest to rest at the drive's limit, with
  its feed-forward current. Taken up at a multiple of the plan's speed instead, a
  reversal smaller than the play crosses it only in part, and the pressure's response
  then depends on the size of every reversal: with 0.03-0.05 mm of play the sweep lost
  its coherence at 1-3 Hz.

The target's direction changes only once the target has come back by
:data:`REVERSAL_DEADBAND_M` from its extreme, so that the pressure loop's correction does
not cross the play back and forth on the sensor's noise. The model's pressure
(``S_PEXP``) follows the plan's map side through the planned part of the play
(:func:`map_side_m`). Both parts are off with the rate lead (``play_rate`` 0).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from bbw.core.kernel_state import (
    S_PLAN_DIR,
    S_PLAN_XH,
    S_PLAY,
    S_PLAY_M,
    S_TARGET_DIR,
    S_TARGET_EXT,
)
from bbw.core.play_estimate import PLAY_MARGIN_M, play_in_use

__all__ = [
    "PLANNED_FROM_MODEL_PLAYS", "REVERSAL_DEADBAND_M", "map_side_m", "planned_target_m",
    "play_lead_m",
]

#: Retreat of the target from its extreme that reverses the planned play, m: 4 um
#: crossed the play on the correction's small retreats hard enough for the force balance
#: to report the pressure sensor on a healthy plant of U (#67: play 0.044 mm, 1.9 um
#: encoder); 0.5 um cost 20 plants of U the sweep target.
REVERSAL_DEADBAND_M = 0.006e-3
#: The play in use, in model plays, beyond which the planner crosses it: the rate lead
#: gave the plays of 0.01-0.02 mm 16-20 Hz where the planned crossing gave 11-14 Hz.
PLANNED_FROM_MODEL_PLAYS = 2.0


@njit(cache=True, inline="always")
def _planned_play_m(state: np.ndarray, model_play_m: float, rate: float) -> float:
    """The play the planner crosses, m: the estimate in full (the play in use plus the
    accuracy it was reduced by) once the play in use is wider than
    :data:`PLANNED_FROM_MODEL_PLAYS` times the model's, else (or with the inverse off,
    ``rate`` 0) none."""
    h = state[S_PLAY_M]
    planned = rate > 0.0 and h > PLANNED_FROM_MODEL_PLAYS * model_play_m
    return h + PLAY_MARGIN_M if planned else 0.0


@njit(cache=True, inline="always")
def planned_target_m(
    state: np.ndarray, target_m: float, model_play_m: float, rate: float
) -> float:
    """Where the planner takes the piston for the map-side ``target_m``, m: the target
    plus the planned part of the play in the target's direction."""
    direction: float = state[S_TARGET_DIR]
    extreme: float = state[S_TARGET_EXT]
    if direction >= 0.0:
        if target_m >= extreme:
            extreme = target_m
            direction = 1.0
        elif target_m < extreme - REVERSAL_DEADBAND_M:
            direction, extreme = -1.0, target_m
    elif target_m <= extreme:
        extreme = target_m
    elif target_m > extreme + REVERSAL_DEADBAND_M:
        direction, extreme = 1.0, target_m
    state[S_TARGET_DIR] = direction
    state[S_TARGET_EXT] = extreme
    return target_m + direction * _planned_play_m(state, model_play_m, rate)


@njit(cache=True, inline="always")
def map_side_m(state: np.ndarray, x_plan_m: float, model_play_m: float, rate: float) -> float:
    """The map side of the plan ``x_plan_m`` through the planned part of the play, m."""
    h = _planned_play_m(state, model_play_m, rate)
    xh: float = state[S_PLAN_XH]
    if x_plan_m > xh + h:
        xh = x_plan_m - h
    elif x_plan_m < xh - h:
        xh = x_plan_m + h
    state[S_PLAN_XH] = xh
    return xh


@njit(cache=True, inline="always")
def play_lead_m(
    state: np.ndarray, play: np.ndarray, step_m: float, rate: float, model_play_m: float,
    estimating: bool,
) -> float:
    """The lead of the position reference on the plan, m: the plan's move ``step_m``
    times ``rate``, within the play in use while it is not planned. When the plan
    reverses, the play in use becomes the fitted estimate of the on-line play estimate
    ``play`` (``estimating``: it runs; :func:`bbw.core.play_estimate.play_in_use`)."""
    if estimating:
        state[S_PLAY_M], state[S_PLAN_DIR] = play_in_use(
            play, state[S_PLAY_M], state[S_PLAN_DIR], step_m, model_play_m
        )
    h: float = 0.0 if _planned_play_m(state, model_play_m, rate) > 0.0 else state[S_PLAY_M]
    lead: float = min(max(state[S_PLAY] + rate * step_m, -h), h)
    state[S_PLAY] = lead
    return lead
