"""The steps of the control strategies (:data:`bbw.core.strategies.STRATEGIES`).

Each step is a compiled function of the kernel state (:mod:`bbw.core.kernel_state`) and
the configuration, testable alone. At 200 Hz, in OPERATIVE ZONE, :func:`pressure_step`
calls the strategy's pressure step (:func:`cascade_pressure_step`,
:func:`direct_pid_step`, :func:`hybrid_step`), or :func:`position_on_map_step` while
the pressure sensor is faulty, and :func:`rest_step` in DEAD ZONE. At 1 kHz the
position loop of :func:`bbw.core.kernel.advance` runs the cascade's planner and PID, or
:func:`direct_position_step` while the direct PID drives the current. The cascade's
path is the same operations in the same order as before the baselines existed, bit for
bit.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from bbw.core.caution import correction_scale
from bbw.core.kernel_state import (
    S_CORR,
    S_CORR_INT,
    S_DPID_D,
    S_DPID_E,
    S_DPID_I,
    S_DPID_SAT,
    S_DPID_U,
    S_LAG_S,
    S_LEAD,
    S_MODE,
    S_OVERDRIVE,
    S_PEXP,
    S_PLAY,
    S_PREF_PREV,
    S_SAT,
    S_SAT_FRAC,
    S_XREF,
    S_XTARGET,
    KernelConfig,
)
from bbw.core.planner import lag_overdrive_pa
from bbw.core.pressure_map import invert_map_m
from bbw.core.rates import PRESSURE_DT_S
from bbw.core.strategies import STRATEGY_CASCADE, STRATEGY_DIRECT_PID, STRATEGY_HYBRID

__all__ = [
    "cascade_pressure_step",
    "direct_pid_step",
    "direct_position_step",
    "hybrid_step",
    "position_on_map_step",
    "pressure_step",
    "rest_step",
]


@njit(cache=True)
def cascade_pressure_step(
    state: np.ndarray,
    cfg: KernelConfig,
    p_ref_pa: float,
    p_meas_pa: float,
    x_meas_m: float,
    a_si: float,
    b_si: float,
) -> float:
    """The cascade's pressure loop at 200 Hz (adaptive-cascade, no-retract, and hybrid
    in pressure control): the position target, m. The integrator holds until the dead
    zone is crossed (Section VI: the pressure loop acts once the piston is past the
    reservoir holes) and, on saturation, for the paper's PI the whole tick, for the
    tuned correction the saturated part of it."""
    if cfg.tuned > 0.0:
        # Model-following correction: the error is the measured pressure against what
        # the model expects from the planned trajectory, not against the request. The
        # integrator runs for the part of the tick the current was not saturated, so a
        # 1 ms saturation (encoder noise) no longer freezes it for the whole 5 ms.
        # Its bandwidth is scheduled on the estimator's confidence (bbw.core.caution).
        error = state[S_PEXP] - state[S_CORR] - p_meas_pa
        scale = correction_scale(state, cfg)
        if x_meas_m > cfg.m_x_dz_m:
            state[S_CORR_INT] += (
                scale * cfg.corr_ki * error * PRESSURE_DT_S * (1.0 - state[S_SAT_FRAC])
            )
        corr = scale * cfg.corr_kp * error + state[S_CORR_INT]
        corr = max(corr, -p_ref_pa)
        state[S_CORR] = corr
        # Lead (1 + T_i s) / (1 + T_f s) on the request cancels the hydraulic lag (its
        # on-line estimate) for small signals; bounded so that it cannot push a large
        # step further.
        lead_gain = cfg.lead_gain * state[S_LAG_S] / cfg.m_lag_s
        lead = cfg.lead_alpha * state[S_LEAD] + lead_gain * (p_ref_pa - state[S_PREF_PREV])
        lead = min(max(lead, -cfg.lead_max_pa), cfg.lead_max_pa)
        state[S_LEAD] = lead
        u = p_ref_pa + corr + lead
        u += lag_overdrive_pa(state, u, p_ref_pa - state[S_PREF_PREV], cfg.m_lag_s,
                              cfg.m_x_dz_m, a_si, b_si)
    else:
        error = p_ref_pa - p_meas_pa
        frozen = state[S_SAT] > 0.0 or x_meas_m <= cfg.m_x_dz_m
        if not frozen:
            state[S_CORR_INT] += cfg.pi_ki * error * PRESSURE_DT_S
        u = max(cfg.pi_kp * error + state[S_CORR_INT], 0.0)
        state[S_CORR] = u - p_ref_pa
    state[S_PREF_PREV] = p_ref_pa
    return cfg.m_x_dz_m + invert_map_m(u, a_si, b_si)


@njit(cache=True)
def direct_pid_step(
    state: np.ndarray, cfg: KernelConfig, p_ref_pa: float, p_meas_pa: float, x_meas_m: float
) -> float:
    """Direct PID (ref. [19]) at 200 Hz: the current reference, A.

    Parallel form on the pressure error with a filtered derivative; the integrator
    holds while the piston is in the dead zone and, conditionally, on saturation (the
    same anti-windup as the cascade's pressure loop). Switched on bumplessly: no
    derivative kick from the DEAD -> OPERATIVE transition itself.
    """
    error = p_ref_pa - p_meas_pa
    if state[S_MODE] == 0.0:
        state[S_MODE] = 1.0
        state[S_DPID_E] = error
    deriv: float = cfg.dpid_alpha * state[S_DPID_D] + cfg.dpid_kd_gain * (error - state[S_DPID_E])
    state[S_DPID_D] = deriv
    state[S_DPID_E] = error
    integral: float = state[S_DPID_I]
    increment = 0.0 if x_meas_m <= cfg.m_x_dz_m else cfg.dpid_ki_dt * error
    u = cfg.dpid_kp * error + integral + increment + deriv
    limit = cfg.m_current_limit_a
    saturated = 0.0
    if u > limit:
        saturated = 1.0
        if increment > 0.0:
            increment = 0.0
        u = limit
    elif u < -limit:
        saturated = 1.0
        if increment < 0.0:
            increment = 0.0
        u = -limit
    state[S_DPID_I] = integral + increment
    state[S_DPID_SAT] = saturated
    return u


@njit(cache=True)
def hybrid_step(
    state: np.ndarray,
    cfg: KernelConfig,
    p_ref_pa: float,
    p_meas_pa: float,
    x_meas_m: float,
    a_si: float,
    b_si: float,
) -> float:
    """Hybrid position/pressure switching (refs. [18], [19]) at 200 Hz: the position
    target, m. Position control on the model map until the pressure passes the switch
    threshold, then the cascade's pressure loop, started bumplessly (up to one
    integrator increment); position control again once the request falls below the
    release threshold."""
    if state[S_MODE] == 0.0:
        threshold = max(cfg.hyb_switch_fraction * p_ref_pa, cfg.hyb_switch_min_pa)
        if p_meas_pa > threshold and p_ref_pa >= cfg.hyb_release_pa:
            state[S_MODE] = 1.0
            if cfg.tuned > 0.0:
                state[S_CORR_INT] = -cfg.corr_kp * (state[S_PEXP] - p_meas_pa)
            else:
                state[S_CORR_INT] = p_ref_pa - cfg.pi_kp * (p_ref_pa - p_meas_pa)
    elif p_ref_pa < cfg.hyb_release_pa:
        state[S_MODE] = 0.0
    if state[S_MODE] > 0.0:
        return cascade_pressure_step(state, cfg, p_ref_pa, p_meas_pa, x_meas_m, a_si, b_si)
    return position_on_map_step(state, cfg, p_ref_pa, a_si, b_si)


@njit(cache=True, inline="always")
def _rest_correction(state: np.ndarray) -> None:
    """The pressure loop's correction at rest: its integrator, its output and a running
    lag overdrive (:func:`bbw.core.planner.lag_overdrive_pa`) cleared."""
    state[S_CORR_INT] = 0.0
    state[S_CORR] = 0.0
    state[S_OVERDRIVE] = 0.0


@njit(cache=True)
def position_on_map_step(
    state: np.ndarray, cfg: KernelConfig, p_ref_pa: float, a_si: float, b_si: float
) -> float:
    """Position control on the map estimate: the target where the map gives ``p_ref``,
    m; the pressure correction rests (hybrid's first phase, the pressure-fault mode)."""
    _rest_correction(state)
    state[S_LEAD] = 0.0
    state[S_PREF_PREV] = p_ref_pa
    return cfg.m_x_dz_m + invert_map_m(p_ref_pa, a_si, b_si)


@njit(cache=True, inline="always")
def rest_step(state: np.ndarray, cfg: KernelConfig) -> None:
    """DEAD ZONE at 200 Hz: the position target at rest, the loops' memories cleared.

    The cascade retracts to 0; the baselines rest at ``cfg.rest_position_m`` (past the
    reservoir holes for no-retract, 0 for the others) with their own memories cleared.
    """
    state[S_XTARGET] = 0.0
    _rest_correction(state)
    if cfg.strategy != STRATEGY_CASCADE:
        state[S_XTARGET] = cfg.rest_position_m
        state[S_MODE] = 0.0
        state[S_DPID_I] = 0.0
        state[S_DPID_D] = 0.0
        state[S_DPID_U] = 0.0
        state[S_DPID_SAT] = 0.0


@njit(cache=True, inline="always")
def pressure_step(
    state: np.ndarray,
    cfg: KernelConfig,
    operative: bool,
    pressure_fault: bool,
    p_ref_pa: float,
    p_meas_pa: float,
    x_meas_m: float,
    a_si: float,
    b_si: float,
) -> bool:
    """The 200 Hz step of ``cfg.strategy``: sets the position target (``S_XTARGET``) or,
    for the direct PID, its current (``S_DPID_U``); True when the direct PID drives the
    current this tick (the position loop then idles)."""
    direct = operative and cfg.strategy == STRATEGY_DIRECT_PID and not pressure_fault
    if direct:
        # no position loop in the pressure path: the PID drives the current and the
        # position loop idles on the piston, ready to retract it at release
        state[S_DPID_U] = direct_pid_step(state, cfg, p_ref_pa, p_meas_pa, x_meas_m)
        state[S_XTARGET] = x_meas_m
    elif operative and pressure_fault:
        # no trusted pressure: position control on the last good map
        state[S_MODE] = 0.0
        state[S_XTARGET] = position_on_map_step(state, cfg, p_ref_pa, a_si, b_si)
    elif operative and cfg.strategy == STRATEGY_HYBRID:
        state[S_XTARGET] = hybrid_step(state, cfg, p_ref_pa, p_meas_pa, x_meas_m, a_si, b_si)
    elif operative:
        state[S_XTARGET] = cascade_pressure_step(
            state, cfg, p_ref_pa, p_meas_pa, x_meas_m, a_si, b_si
        )
    else:
        rest_step(state, cfg)
    return direct


@njit(cache=True, inline="always")
def direct_position_step(
    state: np.ndarray, plan: np.ndarray, pid_mem: np.ndarray, x_meas_m: float, p_meas_pa: float
) -> tuple[float, float]:
    """One 1 kHz tick while the direct PID drives the current: ``(x_ref, i_ref)``.

    The position loop idles: plan and memory follow the piston so that the retraction
    at release starts from where the piston is.
    """
    plan[0] = x_meas_m
    plan[1] = 0.0
    plan[2] = 0.0
    state[S_XREF] = x_meas_m
    state[S_XREF + 1] = x_meas_m
    state[S_PLAY] = 0.0
    state[S_PEXP] = p_meas_pa
    pid_mem[:] = 0.0
    return x_meas_m, state[S_DPID_U]
