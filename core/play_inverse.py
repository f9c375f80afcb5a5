"""The play inverse of the tuned preset.

The plant's pressure follows the map side of the play, which moves only once the piston
has crossed the play's full width ``2 h`` after a reversal. The inverse has two parts:

- up to the model's play, the position reference leads the plan by the play in the
  direction of motion, taken up at ``play_rate`` times the plan's speed
  (:func:`play_lead_m`): the lead the preset is tuned with on the plays near the model's;
- the play in use beyond the model's (the on-line estimate,
  :mod:`bbw.core.play_estimate`) is planned: the planner
  (:func:`bbw.core.planner.plan_step`) takes the piston to the pressure loop's target
  plus that part of the play in the target's direction (:func:`planned_target_m`), so
  at each reversal of the target it crosses it rest to rest at the drive's limit, with
  its feed-forward current. Taken up at a multiple of the plan's speed instead, a
  reversal smaller than the play crosses it only in part, and the pressure's response
  then depends on the size of every reversal: with 0.03-0.05 mm of play the sweep lost
  its coherence at 1-3 Hz.

The target's direction changes only once the target has come back by
:data:`REVERSAL_DEADBAND_M` from its extreme, so that the pressure loop's correction does
not cross the play back and forth on the sensor's noise. The model's pressure
(``S_PEXP``) follows the plan's map side through the planned part of the play
(:func:`map_side_m`).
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

__all__ = ["REVERSAL_DEADBAND_M", "map_side_m", "planned_target_m", "play_lead_m"]

#: Retreat of the target from its extreme that reverses the planned play, m.
REVERSAL_DEADBAND_M = 0.006e-3


@njit(cache=True, inline="always")
def _planned_play_m(state: np.ndarray, model_play_m: float) -> float:
    """The play the planner crosses, m: the estimate in full (the play in use plus the
    accuracy it was reduced by) once the play in use is wider than twice the model's,
    else none."""
    h = state[S_PLAY_M]
    return h + PLAY_MARGIN_M if h > 2.0 * model_play_m else 0.0


@njit(cache=True, inline="always")
def planned_target_m(state: np.ndarray, target_m: float, model_play_m: float) -> float:
    """Where the planner takes the piston for the map-side ``target_m``, m: the target
    plus the planned part of the play in the target's direction."""
    direction = state[S_TARGET_DIR]
    extreme = state[S_TARGET_EXT]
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
    return target_m + direction * _planned_play_m(state, model_play_m)


@njit(cache=True, inline="always")
def map_side_m(state: np.ndarray, x_plan_m: float, model_play_m: float) -> float:
    """The map side of the plan ``x_plan_m`` through the planned part of the play, m."""
    h = _planned_play_m(state, model_play_m)
    xh = state[S_PLAN_XH]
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
    h = 0.0 if _planned_play_m(state, model_play_m) > 0.0 else state[S_PLAY_M]
    lead = min(max(state[S_PLAY] + rate * step_m, -h), h)
    state[S_PLAY] = lead
    return lead
