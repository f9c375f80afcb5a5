"""The simulation kernel: plant, position loop, pressure loop, supervisor and estimator
advanced together by a chunk of pressure-loop ticks.

Rates (:mod:`bbw.core.rates`): the plant is integrated at 10 kHz with a fixed step, the
position loop runs at 1 kHz, the pressure loop, the supervisor and the estimator at
200 Hz. The kernel is a pure function of the state it is handed: calling it once for N
ticks or several times for chunks that add up to N gives the same telemetry, which is
what live sessions and parameter changes mid-run are built on.

Units are SI inside (m, m/s, A, Pa, s); the telemetry rows it writes use the units of
:data:`bbw.core.telemetry.COLUMNS` (mm, bar, A, s). The state vector and the
configuration are laid out in :mod:`bbw.core.kernel_state`.

One tick of :func:`advance` is: the sensors (:func:`read_sensors`), the supervisor
(:func:`supervisor_step`), the estimator (:func:`estimator_step`), the strategy's
200 Hz step (:func:`bbw.core.strategy_steps.pressure_step`), then five position-loop
ticks, each integrating the plant (:func:`_plant_substeps`), and the telemetry row
(:func:`write_row`). ``KernelConfig.strategy`` selects the architecture
(:data:`bbw.core.strategies.STRATEGIES`). For the tuned preset, the on-line estimates of
lag, play and damping (:mod:`bbw.core.lag_estimate`, :mod:`bbw.core.play_estimate`,
:mod:`bbw.core.damping_estimate`) take their statistics in the position ticks; the steps
use them and the map scaled by the caution (:mod:`bbw.core.caution`). The cascade's 1 kHz
step (planner, play inverse, feed-forward, position PID) is written inside the position-
tick loop (a function of its own runs 10 to 40 % slower). :func:`advance` allocates
nothing and is compiled without reference counting (``_nrt=False``): each slice of the
state it hands on cost two atomic operations, 15 % of the kernel's time on the lap.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from bbw.core.caution import begin_event_caution, caution_factor, gain_confidence
from bbw.core.damping_estimate import DAMPING_STATE_SIZE, damping_in_use, damping_step
from bbw.core.estimator import RLS_STATE_SIZE, rls_update
from bbw.core.kernel_state import (
    S_CONFIDENCE,
    S_CORR,
    S_CORR_INT,
    S_DAMP_EST,
    S_DMEAN,
    S_DPID_SAT,
    S_DVAR,
    S_EVENT,
    S_I,
    S_LAG,
    S_LAG_S,
    S_P,
    S_PEXP,
    S_PHI,
    S_PID,
    S_PLAN,
    S_PLAY_EST,
    S_PLAY_H,
    S_PREF_PREV,
    S_RLS,
    S_SAT,
    S_SAT_FRAC,
    S_SUP,
    S_TICK,
    S_V,
    S_X,
    S_XH,
    S_XH_MODEL,
    S_XREF,
    S_XTARGET,
    S_XTARGET_PREV,
    S_ZONE,
    STATE_SIZE,
    KernelConfig,
)
from bbw.core.lag_estimate import LAG_STATE_SIZE, lag_bank_step, lag_estimate_step, lag_new_event
from bbw.core.planner import plan_step
from bbw.core.play_estimate import (
    PLAY_REQUEST_STEP_PA,
    PLAY_STATE_SIZE,
    play_bank_step,
    play_estimate_step,
    play_new_event,
)
from bbw.core.play_inverse import map_side_m, planned_target_m, play_lead_m
from bbw.core.position_loop import position_step
from bbw.core.pressure_map import static_pressure_pa
from bbw.core.rates import (
    PLANT_DT_S,
    PLANT_SUBSTEPS,
    POSITION_DT_S,
    POSITION_SUBSTEPS,
    PRESSURE_DT_S,
)
from bbw.core.strategy_steps import direct_position_step, pressure_step
from bbw.core.supervisor import (
    FAULT_MAP,
    FAULT_POSITION,
    FAULT_PRESSURE,
    SUP_FAULT,
    SUP_GOOD,
    SUP_ILIM,
    SUP_OBS,
    SUP_PFORCE,
    SUP_STATE_SIZE,
    SUP_XBAD,
    SUP_XFILT,
    SupervisorConfig,
    check_consistency,
    check_current,
    check_position,
    check_pressure,
    check_reference,
    note_map_change,
    observe_force,
    read_pressure,
    release_map_change,
    track_good_estimates,
    update_faults,
)
from bbw.core.telemetry import COLUMN_INDEX, ZONE_DEAD, ZONE_OPERATIVE

__all__ = [
    "STATE_SIZE",
    "KernelConfig",
    "advance",
    "estimator_step",
    "read_sensors",
    "supervisor_step",
    "write_row",
]

# Forgetting of the estimator's excitation statistics (memory ~ 50 ticks = 0.25 s).
_EXCITATION_FORGETTING = 0.98
_NO_REFCOUNT = {"_nrt": False}  # numba's (private) option: see the module docstring
# Telemetry columns (numba reads them as constants).
_C_T = COLUMN_INDEX["t_s"]
_C_P_REF = COLUMN_INDEX["p_ref_bar"]
_C_P = COLUMN_INDEX["p_bar"]
_C_X_REF = COLUMN_INDEX["x_ref_mm"]
_C_X = COLUMN_INDEX["x_mm"]
_C_I_REF = COLUMN_INDEX["i_ref_a"]
_C_I = COLUMN_INDEX["i_a"]
_C_ZONE = COLUMN_INDEX["zone"]
_C_A_HAT = COLUMN_INDEX["a_hat_bar_per_mm2"]
_C_B_HAT = COLUMN_INDEX["b_hat_bar_per_mm"]
_C_A_TRUE = COLUMN_INDEX["a_true_bar_per_mm2"]
_C_B_TRUE = COLUMN_INDEX["b_true_bar_per_mm"]
_C_EVENT = COLUMN_INDEX["event"]
_C_SATURATED = COLUMN_INDEX["current_saturated"]
_C_P_TRUE = COLUMN_INDEX["p_true_bar"]
_C_RESIDUAL = COLUMN_INDEX["force_residual_bar"]
_C_FAULT = COLUMN_INDEX["fault"]


@njit(cache=True)
def _quantise(value: float, quantum: float) -> float:
    if quantum > 0.0:
        return float(quantum * np.floor(value / quantum + 0.5))
    return value


@njit(cache=True)
def _plant_substeps(
    state: np.ndarray,
    cfg: KernelConfig,
    i_ref_a: float,
    limit: float,
    a_pa_per_m2: float,
    b_pa_per_m: float,
) -> None:
    """Integrate eq. (1) with the current loop (limited to ``limit``, A), play and
    hydraulic lag, in place."""
    i_cmd = min(max(i_ref_a, -limit), limit)
    x = state[S_X]
    v = state[S_V]
    i = state[S_I]
    p = state[S_P]
    xh = state[S_XH]
    # eq. (1) per step: v' = v + (K i - D v - S x - A p) dt / m, with dt / m folded in
    dt_over_mass_s_per_kg = PLANT_DT_S / cfg.mass_kg
    v_kept = 1.0 - dt_over_mass_s_per_kg * cfg.damping_n_s_per_m  # of v per step, 1
    dv_per_a = dt_over_mass_s_per_kg * cfg.force_per_amp_n_per_a  # m/s per A
    dv_per_x = dt_over_mass_s_per_kg * cfg.spring_n_per_m  # m/s per m of travel, 1/s
    dv_per_pa = dt_over_mass_s_per_kg * cfg.area_m2  # m/s per Pa
    h = cfg.hysteresis_m
    for _ in range(PLANT_SUBSTEPS):
        i += (i_cmd - i) * cfg.current_alpha
        if x > xh + h:
            xh = x - h
        elif x < xh - h:
            xh = x + h
        p += (static_pressure_pa(xh - cfg.x_dz_m, a_pa_per_m2, b_pa_per_m) - p) * cfg.lag_alpha
        v = v_kept * v + dv_per_a * i - dv_per_x * x - dv_per_pa * p
        x += v * PLANT_DT_S
        if x < 0.0:
            x = 0.0
            v = max(v, 0.0)
        elif x > cfg.stroke_m:
            x = cfg.stroke_m
            v = min(v, 0.0)
    state[S_X] = x
    state[S_V] = v
    state[S_I] = i
    state[S_P] = p
    state[S_XH] = xh


@njit(cache=True, inline="always")
def read_sensors(
    state: np.ndarray,
    cfg: KernelConfig,
    sup: np.ndarray,
    scfg: SupervisorConfig,
    noise_x_m: float,
    noise_p_pa: float,
    p_offset_pa: float,
    p_stuck: float,
) -> tuple[float, float]:
    """The position and pressure readings the controller accepts, ``(x_m, p_pa)``:
    quantised, with noise and injected errors, checked by the supervisor."""
    x_m = check_position(sup, scfg, _quantise(state[S_X] + noise_x_m, cfg.x_quantum_m))
    p_raw = read_pressure(sup, state[S_P], noise_p_pa, p_offset_pa, p_stuck, cfg.p_quantum_pa)
    return x_m, check_pressure(sup, scfg, p_raw, x_m, cfg.m_x_dz_m)


@njit(cache=True, inline="always")
def _zone_step(state: np.ndarray, cfg: KernelConfig, p_ref_pa: float) -> float:
    """The finite-state machine of Fig. 8; returns the zone after this tick."""
    zone: float = state[S_ZONE]
    if zone == ZONE_DEAD and p_ref_pa > cfg.p_on_pa:
        zone = ZONE_OPERATIVE
        state[S_EVENT] += 1.0
        state[S_CORR_INT] = 0.0
        state[S_CORR] = 0.0
    elif zone == ZONE_OPERATIVE and p_ref_pa <= cfg.p_off_pa:
        zone = ZONE_DEAD
    state[S_ZONE] = zone
    return zone


@njit(cache=True)
def _forget_information(rls: np.ndarray, information0: float) -> None:
    """Restart the estimator's information matrix at ``information0 * I``: it then
    re-learns the map at the rate of a fresh start."""
    rls[2] = information0
    rls[3] = 0.0
    rls[4] = information0


@njit(cache=True, inline="always")
def supervisor_step(
    state: np.ndarray,
    rls: np.ndarray,
    sup: np.ndarray,
    cfg: KernelConfig,
    scfg: SupervisorConfig,
    p_ref_raw_pa: float,
    x_meas_m: float,
    p_meas_pa: float,
) -> tuple[float, float, int]:
    """The supervisor at 200 Hz, after the sensor checks: ``(p_ref_pa, zone, faults)``.

    Checks the lever request, advances the FSM (Fig. 8), checks the map against the
    reading, updates the fault mask and applies the fallbacks on the estimates: those
    of the last calm window on a new sensor fault, a quick re-learning on a map change
    (and, at the release after one, the estimates from before it if they fit better);
    at the start of an event, the tuned preset's caution (:mod:`bbw.core.caution`) and
    a fresh fit of the lag estimate (:mod:`bbw.core.lag_estimate`).
    ``rls`` and ``sup`` are the estimator's and the supervisor's slots of ``state``.
    """
    p_ref = check_reference(sup, scfg, p_ref_raw_pa)
    was_operative = state[S_ZONE] == ZONE_OPERATIVE
    zone = _zone_step(state, cfg, p_ref)
    operative = zone == ZONE_OPERATIVE
    if was_operative and not operative and release_map_change(sup, rls):
        # the estimates from before the change are back: no caution on top of them
        _forget_information(rls, cfg.est_information0)
    if operative and not was_operative:
        begin_event_caution(state, cfg, rls)
        lag_new_event(state[S_LAG : S_LAG + LAG_STATE_SIZE])
        play_new_event(
            state[S_PLAY_EST : S_PLAY_EST + PLAY_STATE_SIZE], x_meas_m * 1e3, cfg.m_x_dz_m * 1e3
        )
    p_map = (rls[0] * state[S_PHI] + rls[1] * state[S_PHI + 1]) * 1e5
    check_consistency(sup, scfg, p_meas_pa, p_map, operative and x_meas_m > cfg.m_x_dz_m)
    new_faults = update_faults(sup, scfg)
    faults = int(sup[SUP_FAULT])
    if new_faults & (FAULT_PRESSURE | FAULT_POSITION):
        # fall back on the estimates of the last calm window, before the detection
        rls[0] = sup[SUP_GOOD]
        rls[1] = sup[SUP_GOOD + 1]
    if new_faults & FAULT_MAP:
        # a map change beyond what the estimator follows: let it re-learn quickly
        note_map_change(sup)
        _forget_information(rls, cfg.est_information0)
        state[S_CONFIDENCE] = 0.0
    if not operative:
        sup[SUP_ILIM] = cfg.m_current_limit_a
    return p_ref, zone, faults


@njit(cache=True)
def _hand_over_map_change(state: np.ndarray, softening_pa: float) -> None:
    """An estimator update that makes the map at the current travel ``softening_pa``
    softer already asks for that much more pressure through the inversion: take it out
    of a positive correction integrator (down to zero, never past it), so that a softer
    map learnt within a rise is not counted twice (the over-braking side; a stiffer map
    leaves the integrator's negative correction to the usual handover)."""
    c = state[S_CORR_INT]
    if c > 0.0 and softening_pa > 0.0:
        state[S_CORR_INT] = max(c - softening_pa, 0.0)


@njit(cache=True, inline="always")
def estimator_step(
    state: np.ndarray,
    rls: np.ndarray,
    cfg: KernelConfig,
    active: bool,
    p_meas_pa: float,
    x_meas_m: float,
) -> None:
    """The map estimator at 200 Hz, while ``active`` (operative, sensors plausible).

    Adapts only above ``est_min_p_bar``, past the dead zone and while the travel has
    recently spread enough to tell a from b (a sweep around one point leaves them
    collinear); the adapted map then takes over part of the correction integrator (for
    the tuned preset, all of a softening: :func:`_hand_over_map_change`) and the
    estimator gains confidence (:func:`bbw.core.caution.gain_confidence`).
    ``rls`` is the estimator's slots of ``state``.
    """
    if (
        active
        and cfg.est_enabled > 0.0
        and p_meas_pa * 1e-5 > cfg.est_min_p_bar
        and x_meas_m > cfg.m_x_dz_m
    ):
        # excitation test
        d_mm = state[S_PHI]
        dev = d_mm - state[S_DMEAN]
        state[S_DMEAN] += (1.0 - _EXCITATION_FORGETTING) * dev
        state[S_DVAR] = _EXCITATION_FORGETTING * (
            state[S_DVAR] + (1.0 - _EXCITATION_FORGETTING) * dev * dev
        )
        if state[S_DVAR] >= cfg.est_min_spread_mm2:
            p_map_before = rls[0] * state[S_PHI] + rls[1] * state[S_PHI + 1]
            rls_update(
                rls, state[S_PHI], state[S_PHI + 1], p_meas_pa * 1e-5, cfg.est_mu,
                cfg.est_floor, cfg.est_deadband_bar, cfg.est_b_min, cfg.est_b_max,
                cfg.est_a_min, cfg.est_a_max, cfg.est_error_scale_bar,
            )
            # the adapted map takes over what the correction integrator had learnt
            state[S_CORR_INT] *= cfg.corr_handover
            if cfg.tuned > 0.0:
                _hand_over_map_change(
                    state, (p_map_before - rls[0] * state[S_PHI] - rls[1] * state[S_PHI + 1]) * 1e5
                )
            gain_confidence(state, cfg)


@njit(cache=True, inline="always")
def _track_regressors(
    state: np.ndarray, cfg: KernelConfig, x_meas_m: float, lag_alpha: float
) -> float:
    """The estimator's regressors d, d^2 through the play (the model's, or its on-line
    estimate ``S_PLAY_H`` in full) and the hydraulic lag (``lag_alpha = 1 - exp(-dt_position /
    T_i)``); returns d, mm."""
    h = state[S_PLAY_H]
    if x_meas_m > state[S_XH_MODEL] + h:
        state[S_XH_MODEL] = x_meas_m - h
    elif x_meas_m < state[S_XH_MODEL] - h:
        state[S_XH_MODEL] = x_meas_m + h
    d_mm = max(state[S_XH_MODEL] - cfg.m_x_dz_m, 0.0) * 1e3
    state[S_PHI] += (d_mm - state[S_PHI]) * lag_alpha
    state[S_PHI + 1] += (d_mm * d_mm - state[S_PHI + 1]) * lag_alpha
    return d_mm


@njit(cache=True, inline="always")
def write_row(
    row: np.ndarray,
    state: np.ndarray,
    p_ref_pa: float,
    p_meas_pa: float,
    x_ref_m: float,
    x_meas_m: float,
    i_ref_a: float,
    i_meas_a: float,
    zone: float,
    a_true_pa_per_m2: float,
    b_true_pa_per_m: float,
    p_true_pa: float,
    faults: int,
) -> None:
    """The telemetry row of a tick, in the units of :data:`bbw.core.telemetry.COLUMNS`."""
    row[_C_T] = state[S_TICK] * PRESSURE_DT_S
    row[_C_P_REF] = p_ref_pa * 1e-5
    row[_C_P] = p_meas_pa * 1e-5
    row[_C_X_REF] = x_ref_m * 1e3
    row[_C_X] = x_meas_m * 1e3
    row[_C_I_REF] = i_ref_a
    row[_C_I] = i_meas_a
    row[_C_ZONE] = zone
    row[_C_A_HAT] = state[S_RLS + 1]
    row[_C_B_HAT] = state[S_RLS]
    row[_C_A_TRUE] = a_true_pa_per_m2 * 1e-11
    row[_C_B_TRUE] = b_true_pa_per_m * 1e-8
    row[_C_EVENT] = state[S_EVENT] if zone == ZONE_OPERATIVE else -1.0
    row[_C_SATURATED] = state[S_SAT]
    row[_C_P_TRUE] = p_true_pa * 1e-5
    row[_C_RESIDUAL] = (state[S_SUP + SUP_OBS + 4] - state[S_SUP + SUP_PFORCE]) * 1e-5
    row[_C_FAULT] = faults


@njit(cache=True, **_NO_REFCOUNT)  # type: ignore[call-overload, untyped-decorator]  # _nrt: no stub
def advance(
    state: np.ndarray,
    cfg: KernelConfig,
    scfg: SupervisorConfig,
    pid_coef: np.ndarray,
    p_ref_pa: np.ndarray,
    i_open_loop_a: np.ndarray,
    a_true_pa_per_m2: np.ndarray,
    b_true_pa_per_m: np.ndarray,
    noise_p_pa: np.ndarray,
    noise_x_m: np.ndarray,
    p_offset_pa: np.ndarray,
    p_stuck: np.ndarray,
    i_limit_a: np.ndarray,
    out: np.ndarray,
) -> None:
    """Advance the closed loop by ``len(p_ref_pa)`` pressure-loop ticks, in place.

    Parameters
    ----------
    state : ndarray, shape (STATE_SIZE,)
        Plant and controller state; updated in place.
    cfg : KernelConfig
        Plant truth, controller model and gains.
    scfg : SupervisorConfig
        Thresholds of the fault supervisor (:mod:`bbw.core.supervisor`).
    pid_coef : ndarray
        :meth:`bbw.core.position_loop.PositionController.coefficients`.
    p_ref_pa : ndarray, shape (n,)
        Lever pressure reference per tick, Pa.
    i_open_loop_a : ndarray, shape (n,)
        Current reference per tick when ``cfg.open_loop`` is set, A.
    a_true_pa_per_m2, b_true_pa_per_m : ndarray, shape (n,)
        The plant's map per tick (drift, wear, knock-off).
    noise_p_pa : ndarray, shape (n,)
        Pressure-sensor noise per pressure tick, Pa.
    noise_x_m : ndarray, shape (n * POSITION_SUBSTEPS,)
        Position-sensor noise (and injected offset) per position tick, m.
    p_offset_pa : ndarray, shape (n,)
        Injected pressure-sensor error per pressure tick, Pa (NaN: no reading).
    p_stuck : ndarray, shape (n,)
        1.0 where the pressure sensor's output is frozen.
    i_limit_a : ndarray, shape (n,)
        The drive's current limit per pressure tick, A (the plant's, or a fault's).
    out : ndarray, shape (n, len(COLUMNS))
        Telemetry rows, written in the units of :data:`bbw.core.telemetry.COLUMNS`.
    """
    n = p_ref_pa.shape[0]
    plan = state[S_PLAN : S_PLAN + 3]
    pid_mem = state[S_PID : S_PID + 6]
    rls = state[S_RLS : S_RLS + RLS_STATE_SIZE]
    sup = state[S_SUP : S_SUP + SUP_STATE_SIZE]
    lag = state[S_LAG : S_LAG + LAG_STATE_SIZE]
    play_est = state[S_PLAY_EST : S_PLAY_EST + PLAY_STATE_SIZE]
    damp_est = state[S_DAMP_EST : S_DAMP_EST + DAMPING_STATE_SIZE]
    lag_s = np.nan
    lag_alpha = np.nan
    for k in range(n):
        p_true0 = state[S_P]
        i_meas = state[S_I]
        x_meas0, p_meas = read_sensors(
            state, cfg, sup, scfg, noise_x_m[k * POSITION_SUBSTEPS], noise_p_pa[k],
            p_offset_pa[k], p_stuck[k],
        )
        p_ref, zone, faults = supervisor_step(
            state, rls, sup, cfg, scfg, p_ref_pa[k], x_meas0, p_meas
        )
        operative = zone == ZONE_OPERATIVE
        sensors_ok = (faults & (FAULT_PRESSURE | FAULT_POSITION)) == 0
        limit = min(cfg.m_current_limit_a, sup[SUP_ILIM])
        drive = min(cfg.planning_force_n, 0.9 * limit * cfg.m_force_per_amp_n_per_a)
        estimator_step(state, rls, cfg, operative and sensors_ok, p_meas, x_meas0)
        track_good_estimates(sup, rls[0], rls[1])
        if cfg.lag_estimation > 0.0:
            lag_estimate_step(lag)
        if cfg.play_estimation > 0.0:
            play_estimate_step(play_est)
        if state[S_LAG_S] != lag_s:  # one exp per change of the lag in use
            lag_s = state[S_LAG_S]
            lag_alpha = 1.0 - np.exp(-POSITION_DT_S / lag_s)
        damping = damping_in_use(damp_est, cfg.m_damping_n_s_per_m)
        caution = caution_factor(state, cfg)
        b_si = rls[0] * 1e8 * caution
        a_si = rls[1] * 1e11 * caution
        # the play is fitted while the request moves (in a hold the widest one fits best)
        request_moving = abs(p_ref - state[S_PREF_PREV]) > PLAY_REQUEST_STEP_PA
        direct = pressure_step(
            state, cfg, operative, (faults & FAULT_PRESSURE) != 0, p_ref, p_meas, x_meas0,
            a_si, b_si,
        )
        target_prev = state[S_XTARGET_PREV]
        target_step = state[S_XTARGET] - target_prev
        state[S_XTARGET_PREV] = state[S_XTARGET]
        saturated = 0.0
        saturated_ticks = 0.0
        x_ref0 = 0.0
        i_ref0 = 0.0
        for j in range(POSITION_SUBSTEPS):
            if j == 0:
                x_meas = x_meas0
                p_sample = p_meas
            else:
                x_meas, p_sample = read_sensors(
                    state, cfg, sup, scfg, noise_x_m[k * POSITION_SUBSTEPS + j], noise_p_pa[k],
                    p_offset_pa[k], p_stuck[k],
                )
            observe_force(
                sup, scfg, x_meas, cfg.m_force_per_amp_n_per_a * state[S_I], p_sample,
                cfg.m_mass_kg, cfg.m_damping_n_s_per_m, cfg.m_spring_n_per_m, cfg.m_area_m2,
                POSITION_DT_S,
            )
            d_mm = _track_regressors(state, cfg, x_meas, lag_alpha)
            fitting = operative and sensors_ok and x_meas > cfg.m_x_dz_m
            if fitting and cfg.tuned > 0.0:
                damping_step(damp_est, sup, cfg.m_spring_n_per_m, cfg.m_area_m2)
            if cfg.lag_estimation > 0.0:
                lag_bank_step(lag, d_mm, rls[0], rls[1], p_sample * 1e-5, fitting)
            if cfg.play_estimation > 0.0 and operative:
                play_bank_step(
                    play_est, x_meas * 1e3, cfg.m_x_dz_m * 1e3, lag_alpha, p_sample * 1e-5,
                    fitting and request_moving,
                )
            if direct:
                x_ref, i_ref = direct_position_step(state, plan, pid_mem, x_meas, p_meas)
            else:
                # first-order hold of the 200 Hz target over the position ticks
                target = target_prev + target_step * (j + 1) / POSITION_SUBSTEPS
                if cfg.tuned > 0.0:
                    # The position reference trails the plan by two ticks while the
                    # feed-forward current uses the plan itself: 2 ms of lead make up for
                    # the current loop (1.6 ms) and the hold (0.5 ms).
                    x_ref = state[S_XREF + 1]
                    step_m = state[S_XREF] - x_ref
                    state[S_XREF + 1] = state[S_XREF]
                    state[S_XREF] = plan[0]
                    # the play inverse and the model's pressure on the plan's map side
                    # (bbw.core.play_inverse)
                    p_model = static_pressure_pa(
                        map_side_m(state, x_ref, cfg.m_hysteresis_m, cfg.play_rate) - cfg.m_x_dz_m,
                        a_si, b_si,
                    )
                    state[S_PEXP] += (p_model - state[S_PEXP]) * lag_alpha
                    load = cfg.m_spring_n_per_m * plan[0] + cfg.m_area_m2 * state[S_PEXP]
                    target = planned_target_m(state, target, cfg.m_hysteresis_m, cfg.play_rate)
                    plan_step(plan, target, drive, cfg.m_mass_kg, damping, load,
                              cfg.approach_time_s, POSITION_DT_S)
                    i_ff = (
                        cfg.m_mass_kg * plan[2] + damping * plan[1]
                        + cfg.m_spring_n_per_m * plan[0] + cfg.m_area_m2 * state[S_PEXP]
                    ) / cfg.m_force_per_amp_n_per_a
                    x_ref += play_lead_m(state, play_est, step_m, cfg.play_rate,
                                         cfg.m_hysteresis_m, cfg.play_estimation > 0.0)
                else:
                    x_ref = target
                    i_ff = 0.0
                # on a position-sensor fault the loop closes on the low-passed reading
                x_loop = sup[SUP_XFILT] if faults & FAULT_POSITION else x_meas
                i_ref = position_step(pid_coef, pid_mem, x_ref - x_loop, i_ff, limit)
            if sup[SUP_XBAD] > 0.0 or not np.isfinite(i_ref):
                # no usable position: release (the return spring retracts the piston)
                i_ref = 0.0
                pid_mem[:] = 0.0
            if cfg.open_loop > 0.0:
                i_ref = i_open_loop_a[k]
                x_ref = x_meas
            saturated = max(saturated, state[S_DPID_SAT] if direct else pid_mem[4])
            saturated_ticks += pid_mem[4]
            if j == 0:
                x_ref0 = x_ref
                i_ref0 = i_ref
            _plant_substeps(
                state, cfg, i_ref, i_limit_a[k], a_true_pa_per_m2[k], b_true_pa_per_m[k]
            )
            check_current(sup, scfg, i_ref, state[S_I])
        state[S_SAT] = saturated if cfg.open_loop == 0.0 else 0.0
        state[S_SAT_FRAC] = saturated_ticks / POSITION_SUBSTEPS if cfg.open_loop == 0.0 else 0.0
        write_row(
            out[k], state, p_ref, p_meas, x_ref0, x_meas0, i_ref0, i_meas, zone,
            a_true_pa_per_m2[k], b_true_pa_per_m[k], p_true0, faults,
        )
        state[S_TICK] += 1.0
        # flush decaying lags to zero before they turn subnormal (10x slower arithmetic)
        for m in range(state.shape[0]):
            v = state[m]
            state[m] = 0.0 if abs(v) < 1e-200 else v
