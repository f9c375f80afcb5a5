"""On-line estimate of the piston's viscous damping K_damp (tuned preset).

The planner brakes and the feed-forward current stops the piston on the model's
damping: on a plant with half of it the braking current leaves the piston past its
reference and the 5 -> 10 bar step overshoots by 3-3.5 % (issue 11, U's plants with
K_damp x0.51-0.53); on a plant with twice it the feed-forward pushes too little and
the rise waits for the position loop's integrator.

The supervisor's force-balance observer (:func:`bbw.core.supervisor.observe_force`)
low-passes position, motor force and pressure alike, so the balance holds between the
filtered signals as it does between the raw ones, provided every term is taken at the
same instant. The observer's own residual is not: its acceleration is the filter's
second difference at the start of the tick, force, position and pressure at its end.
With the equivalent mass of ~149 kg the inertial force one tick late reads as damping,
``m dt omega^2`` = 380 N s/m at 8 Hz: the ~400 N s/m by which the estimate read low
before (issue 11). :func:`damping_step` therefore takes force, position and pressure at
the start of the tick; the speed, half a tick later, errs by ``c a dt / 2``, in
quadrature with the speed (no bias). The residual is then

    r = (c - c_model) v_f + beta

with ``v_f`` the filtered speed and ``beta`` what is static (the force constant's and
the spring's errors at the present pressure). Weighted least squares of ``r`` on
``[v_f, 1]`` with forgetting gives ``c - c_model`` while the piston moves past the dead
zone; the controller uses ``c_model`` plus that, within :data:`DAMPING_RANGE` of the
model, once the fit has seen :data:`MIN_SPEED_INFORMATION` of motion.

The estimate's state is a block of :data:`DAMPING_STATE_SIZE` slots of the kernel
state (``S_DAMP_EST`` in :mod:`bbw.core.kernel_state`): the weighted sums
``[sum v^2, sum v, sum 1, sum r v, sum r]``; all zero is "nothing seen".
"""

from __future__ import annotations

import numpy as np
from numba import njit

from bbw.core.rates import POSITION_DT_S
from bbw.core.supervisor import SUP_OBS, SUP_PFORCE

__all__ = [
    "DAMPING_RANGE",
    "DAMPING_STATE_SIZE",
    "MIN_SPEED_INFORMATION",
    "damping_in_use",
    "damping_step",
]

#: Slots of the estimate's block of the kernel state.
DAMPING_STATE_SIZE = 5
#: Forgetting of the sums per fitted position tick (memory ~ 1 s of motion past the
#: dead zone: the damping does not change within a stint, the static term does with
#: the pressure).
_FORGETTING = 0.999
#: Weighted sum of v_f^2 (m^2/s^2) before the estimate is used: 10 ms at 30 mm/s, a
#: third of one 5 -> 10 bar step's travel on the nominal map.
MIN_SPEED_INFORMATION = 10.0 * 0.03**2
#: The damping the controller may use, as factors of the model's (the a priori bounds:
#: U spans x0.5-2).
DAMPING_RANGE = (0.4, 2.5)


@njit(cache=True, inline="always")
def damping_step(
    est: np.ndarray, sup: np.ndarray, spring_n_per_m: float, area_m2: float
) -> None:
    """One fitted 1 kHz step, after :func:`bbw.core.supervisor.observe_force` with the
    same model spring and area (``sup`` is the supervisor's block of the state): add the
    filtered speed and the force residual with force, position and pressure taken one
    step back, at the instant of the observer's acceleration (module docstring)."""
    v_f_m_per_s = sup[SUP_OBS + 1]
    # each filter's state moved by its rate times the step
    back_n = (
        spring_n_per_m * v_f_m_per_s + area_m2 * sup[SUP_OBS + 5] - sup[SUP_OBS + 3]
    ) * POSITION_DT_S
    residual_n = area_m2 * (sup[SUP_PFORCE] - sup[SUP_OBS + 4]) + back_n
    for k in range(DAMPING_STATE_SIZE):
        est[k] *= _FORGETTING
    est[0] += v_f_m_per_s * v_f_m_per_s
    est[1] += v_f_m_per_s
    est[2] += 1.0
    est[3] += residual_n * v_f_m_per_s
    est[4] += residual_n


@njit(cache=True, inline="always")
def damping_in_use(est: np.ndarray, model_n_s_per_m: float) -> float:
    """The damping the planner and the feed-forward use, N s/m: the model's plus the
    fitted error, within :data:`DAMPING_RANGE`; the model's until the fit has seen
    enough motion."""
    svv, sv, s1, srv, sr = est[0], est[1], est[2], est[3], est[4]
    det = svv * s1 - sv * sv
    # the speed's own spread (sum v^2 less what the mean explains) is the information
    if s1 <= 0.0 or det <= MIN_SPEED_INFORMATION * s1:
        return model_n_s_per_m
    c = model_n_s_per_m + (s1 * srv - sv * sr) / det
    lo, hi = DAMPING_RANGE[0] * model_n_s_per_m, DAMPING_RANGE[1] * model_n_s_per_m
    return float(min(max(c, lo), hi))
