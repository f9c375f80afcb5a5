"""Reference trajectory planner of the tuned preset (1 kHz).

A step of the pressure request becomes a step of the target position; sending that
step straight to the position loop saturates the current, overshoots by tens of per
cent and still cannot cross the dead zone faster than the current allows. The planner
instead moves a planned position ``x_plan`` towards the target with a velocity that is
never larger than the one from which the model can still stop at the target:

    v_des(e) = e / tau                              for |e| <= a_brake tau^2
    v_des(e) = sign(e) sqrt(2 a_brake (|e| - a_brake tau^2 / 2))   otherwise

(a braking curve that blends into a linear approach with time constant ``tau``), and
with an acceleration bounded by what the model says a planning current below the limit
can give against damping, spring and pressure. The feedback current then only corrects
model error.

A plan that comes to rest at the target leaves the pressure to follow the hydraulic lag
from there: on a slow lag (T_i 7-10 ms) 2.2 T_i more, where the plant's time-optimal rise
drives the piston past the target and back. :func:`lag_overdrive_pa` does that against
the lag estimate (:mod:`bbw.core.lag_estimate`): after a step of the request it raises the
target pressure by a lag inverse of the model's expected pressure, which the plan then
gives back as that pressure arrives.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from bbw.core.kernel_state import S_LAG, S_LAG_S, S_OVERDRIVE, S_PEXP, S_PLAN, S_PLAY_M
from bbw.core.lag_estimate import LAG_STATE_SIZE, lag_settled_spread_s
from bbw.core.pressure_map import static_pressure_pa

__all__ = [
    "OVERDRIVE_ARM_PA",
    "OVERDRIVE_MAX_LAG_S",
    "OVERDRIVE_MAX_PLAY_M",
    "OVERDRIVE_MAX_SPREAD_S",
    "OVERDRIVE_MIN_LAG_S",
    "approach_velocity_m_per_s",
    "lag_overdrive_pa",
    "plan_step",
]

#: Rise of the request over one pressure tick that starts the lag overdrive, Pa: a step,
#: or a lever faster than 200 bar/s (the sweep's +-0.5 bar multisine moves by less).
OVERDRIVE_ARM_PA = 1.0e5
#: The overdrive trusts the lag estimate only up to this lag, s: U's slowest (10 ms) with
#: margin; an estimate beyond it has been a play read as lag.
OVERDRIVE_MAX_LAG_S = 10.5e-3
#: ... and only while the estimates settled after the transients seen agree within this,
#: s (:func:`bbw.core.lag_estimate.lag_settled_spread_s`): over U's step runs, 0.24 ms
#: median with no play and 1.9 ms with 0.04-0.05 mm.
OVERDRIVE_MAX_SPREAD_S = 0.5e-3
#: ... and from this lag on, s: below it a lag estimate cannot be told from a play read as
#: lag (U's #34: T_i 5.4 ms with 0.05 mm of play reads 7.4 ms in every transient, and
#: overshot 5.2 % overdriven).
OVERDRIVE_MIN_LAG_S = 7.5e-3
#: ... and while the play the controller uses is at most this, m: the overdrive's
#: return crosses the play, and a play wider than the one in use holds the pressure up
#: (in the step runs the play estimate is not fitted and the one in use is the model's).
OVERDRIVE_MAX_PLAY_M = 0.02e-3
# g = _OVERDRIVE_GAIN (T_hat / T_i* - 1); the horizon H of the expected pressure; the bound.
# Over U's step runs: gain 1 or a 3 bar bound put plants with play at 5-15 % overshoot,
# 1.25 bar one at 4.7 %; 0.8 bar left U's corner T_i 10 ms, map x2 at 1.5.
_OVERDRIVE_GAIN = 0.4
_OVERDRIVE_HORIZON_S = 0.010
_OVERDRIVE_MAX_PA = 1.0e5


@njit(cache=True)
def approach_velocity_m_per_s(error_m: float, brake_m_per_s2: float, tau_s: float) -> float:
    """Desired velocity towards a target ``error_m`` away (signed), m/s."""
    knee = brake_m_per_s2 * tau_s * tau_s
    magnitude = abs(error_m)
    if magnitude <= knee:
        return error_m / tau_s
    v = math.sqrt(2.0 * brake_m_per_s2 * (magnitude - 0.5 * knee))
    return v if error_m > 0 else -v


@njit(cache=True)
def plan_step(
    plan: np.ndarray,
    target_m: float,
    drive_n: float,
    mass_kg: float,
    damping_n_s_per_m: float,
    load_n: float,
    tau_s: float,
    dt_s: float,
) -> None:
    """Advance the planned trajectory by one tick, in place.

    Parameters
    ----------
    plan : ndarray, shape (3,)
        ``[x_m, v_m_per_s, a_m_per_s2]`` of the plan, updated in place.
    target_m : float
        Where the plan must come to rest, m.
    drive_n : float
        Force the planning current gives, N (``Q_eq * i_plan``).
    mass_kg, damping_n_s_per_m : float
        Model mass and damping.
    load_n : float
        Spring plus pressure force on the piston at the planned position, N (>= 0).
    tau_s : float
        Time constant of the final linear approach, s.
    dt_s : float
        Tick, s.
    """
    x = plan[0]
    v = plan[1]
    damping_force = damping_n_s_per_m * v
    a_max = (drive_n - load_n - damping_force) / mass_kg
    a_min = (-drive_n - load_n - damping_force) / mass_kg
    error = target_m - x
    if error >= 0.0:
        brake = (drive_n + load_n) / mass_kg
    else:
        brake = max(drive_n - load_n, 0.1 * drive_n) / mass_kg
    v_des = approach_velocity_m_per_s(error, brake, tau_s)
    a = (v_des - v) / dt_s
    a = min(max(a, a_min), a_max)
    v_new = v + a * dt_s
    plan[0] = x + 0.5 * (v + v_new) * dt_s
    plan[1] = v_new
    plan[2] = a


@njit(cache=True)
def lag_overdrive_pa(
    state: np.ndarray,
    u_pa: float,
    request_step_pa: float,
    model_lag_s: float,
    x_dz_m: float,
    a_si: float,
    b_si: float,
) -> float:
    """The lag overdrive of a request step, Pa (>= 0), added to the pressure the plan
    targets.

    After a rise of the request by more than :data:`OVERDRIVE_ARM_PA` in one tick, and
    while the lag estimate is trusted (from :data:`OVERDRIVE_MIN_LAG_S` to
    :data:`OVERDRIVE_MAX_LAG_S`, settled estimates within :data:`OVERDRIVE_MAX_SPREAD_S`,
    the play in use at most :data:`OVERDRIVE_MAX_PLAY_M`),
    the target pressure ``u`` is raised by ``g (u - p_pred)``, ``g = G (T_hat / T_i* - 1)``
    (a lag inverse that brings the response towards the model's lag), bounded by
    ``_OVERDRIVE_MAX_PA``. ``p_pred`` is the model's expected pressure (``S_PEXP``)
    extrapolated linearly a horizon ``H`` ahead at its present rate towards the plan's
    pressure, ``p_exp + H / T_hat (p_static(x_plan) - p_exp)`` (with ``H / T_hat`` of
    0.95-1.33 it runs past the first-order value ``1 - exp(-H / T_hat)``: an early end
    errs on the side of less overdrive), so that the
    overdrive is given back while the plan still has to come back to the target. It ends
    for the step once ``p_pred`` reaches ``u`` or the request falls. Called at 200 Hz
    only (no work at 1 kHz); the flag ``S_OVERDRIVE`` holds whether a step's overdrive
    runs.

    Parameters
    ----------
    state : ndarray
        The kernel state (lag estimate, play in use, plan, expected pressure, the
        flag), updated.
    u_pa : float
        The pressure the plan targets before the overdrive, Pa.
    request_step_pa : float
        The request's change since the last pressure tick, Pa.
    model_lag_s : float
        The model's lag ``T_i*``, s.
    x_dz_m : float
        The model's dead zone, m.
    a_si, b_si : float
        The map the controller plans with, Pa/m^2 and Pa/m.
    """
    if request_step_pa > OVERDRIVE_ARM_PA:
        state[S_OVERDRIVE] = 1.0
    elif request_step_pa < 0.0:
        state[S_OVERDRIVE] = 0.0
    if state[S_OVERDRIVE] == 0.0:
        return 0.0
    lag_s: float = state[S_LAG_S]
    spread_s = lag_settled_spread_s(state[S_LAG : S_LAG + LAG_STATE_SIZE])
    trusted = OVERDRIVE_MIN_LAG_S <= lag_s <= OVERDRIVE_MAX_LAG_S
    trusted = trusted and state[S_PLAY_M] <= OVERDRIVE_MAX_PLAY_M
    gain = _OVERDRIVE_GAIN * (lag_s / model_lag_s - 1.0)
    if not trusted or spread_s > OVERDRIVE_MAX_SPREAD_S or gain <= 0.0:
        return 0.0
    p_exp: float = state[S_PEXP]
    p_plan = static_pressure_pa(state[S_PLAN] - x_dz_m, a_si, b_si)
    p_pred = p_exp + _OVERDRIVE_HORIZON_S / lag_s * (p_plan - p_exp)
    if p_pred >= u_pa:
        state[S_OVERDRIVE] = 0.0
        return 0.0
    return float(min(gain * (u_pa - p_pred), _OVERDRIVE_MAX_PA))
