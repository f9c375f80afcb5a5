"""The simulation kernel: plant, position loop, pressure loop, supervisor and estimator
advanced together by a chunk of pressure-loop ticks.

Rates: the plant is integrated at 10 kHz with a fixed step, the position loop runs at
1 kHz, the pressure loop, the supervisor and the estimator at 200 Hz. The kernel is a
pure function of the state it is handed: calling it once for N ticks or several times
for chunks that add up to N gives the same telemetry, which is what live sessions and
parameter changes mid-run are built on.

Units are SI inside (m, m/s, A, Pa, s); the telemetry rows it writes use the units of
:data:`bbw.core.telemetry.COLUMNS` (mm, bar, A, s).

``KernelConfig.strategy`` selects the architecture (:data:`STRATEGY_CODES`, designs in
:mod:`bbw.core.baselines`): the adaptive cascade, or one of the baselines the paper argues
against, branched inside the 200 Hz and 1 kHz loops. The cascade's path is untouched by
the branches: the same operations in the same order, bit for bit.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from bbw.core.estimator import RLS_STATE_SIZE, rls_update
from bbw.core.planner import plan_step
from bbw.core.position_loop import position_step
from bbw.core.pressure_map import invert_map_m, static_pressure_pa
from bbw.core.supervisor import (
    COMPARE_TRAVEL_MM,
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
    "PLANT_SUBSTEPS",
    "POSITION_SUBSTEPS",
    "PRESSURE_DT_S",
    "STATE_SIZE",
    "STRATEGY_CODES",
    "KernelConfig",
    "advance",
]

#: Pressure-loop tick, s (200 Hz).
PRESSURE_DT_S = 5e-3
#: Position-loop ticks per pressure-loop tick (1 kHz).
POSITION_SUBSTEPS = 5
#: Plant integration steps per position-loop tick (10 kHz).
PLANT_SUBSTEPS = 10
_DT_POS = PRESSURE_DT_S / POSITION_SUBSTEPS
# Forgetting of the estimator's excitation statistics (memory ~ 50 ticks = 0.25 s).
_EXCITATION_FORGETTING = 0.98
_DT_PLANT = _DT_POS / PLANT_SUBSTEPS
#: Hydraulic lags the on-line lag estimate compares (geometric, the range of the
#: uncertainty set with margin), s.
LAG_CANDIDATES_S = tuple(0.0025 * 6.0 ** (k / 5) for k in range(6))  # 2.5 ... 15 ms
_LAG_ALPHAS = tuple(1.0 - np.exp(-_DT_POS / t) for t in LAG_CANDIDATES_S)
# A position tick counts for the lag estimate while the fastest and slowest candidates
# disagree by more than this (a transient), bar; its statistics forget per counted tick.
_LAG_TRANSIENT_BAR = 0.3
_LAG_FORGETTING = 0.998
# Counted ticks before the estimate moves, and the fraction it moves per pressure tick.
_LAG_MIN_WEIGHT = 20.0
_LAG_RATE = 0.1
# Statistics of each candidate's fit: [phi1^2, phi1 phi2, phi2^2, phi1 p, phi2 p].
_LAG_SUMS = 5

# Codes of controller.strategy in KernelConfig.strategy.
STRATEGY_CASCADE = 0.0  # adaptive-cascade: the paper's design
STRATEGY_DIRECT_PID = 1.0  # direct-pid, ref. [19]: pressure PID straight on the current
STRATEGY_HYBRID = 2.0  # hybrid, refs. [18], [19]: position on the map, then pressure
STRATEGY_NO_RETRACT = 3.0  # no-retract, ref. [17]: the cascade resting past the dead zone
#: ``controller.strategy`` name -> code of :attr:`KernelConfig.strategy`.
STRATEGY_CODES: dict[str, float] = {
    "adaptive-cascade": STRATEGY_CASCADE,
    "direct-pid": STRATEGY_DIRECT_PID,
    "hybrid": STRATEGY_HYBRID,
    "no-retract": STRATEGY_NO_RETRACT,
}

# Layout of the state vector (float64).
S_X, S_V, S_I, S_P, S_XH = 0, 1, 2, 3, 4  # plant: m, m/s, A, Pa, m (map side of the play)
S_TICK, S_ZONE, S_EVENT = 5, 6, 7  # pressure ticks done, FSM zone, last event index
S_PLAN = 8  # 3 slots: planned x (m), v (m/s), a (m/s^2)
S_PEXP = 11  # model-expected pressure, Pa
S_CORR_INT, S_CORR = 12, 13  # pressure-loop integrator and output correction, Pa
S_XTARGET = 14  # position target set by the pressure loop, m
S_PID = 15  # 6 slots: position controller memory
S_RLS = 21  # RLS_STATE_SIZE slots: b, a, R00, R01, R11
S_PHI = S_RLS + RLS_STATE_SIZE  # 2 slots: lagged regressors d (mm), d^2 (mm^2)
S_SAT = S_PHI + 2  # current saturated during the last pressure tick
S_XREF = S_SAT + 1  # 2 slots: planned positions of the last two position ticks, m
S_XTARGET_PREV = S_XREF + 2  # position target of the previous pressure tick, m
S_LEAD, S_PREF_PREV = S_XTARGET_PREV + 1, S_XTARGET_PREV + 2  # lag-compensating lead, Pa
S_DMEAN, S_DVAR = S_PREF_PREV + 1, S_PREF_PREV + 2  # running mean/variance of d, mm, mm^2
S_PLAY = S_DVAR + 1  # play compensation offset of the position reference, m
S_XH_MODEL = S_PLAY + 1  # map side of the model's play, driven by the measured position, m
# baselines: direct PID integrator (A), filtered derivative (A), last error (Pa), output
# (A) and its saturation flag; S_MODE: direct-pid running / hybrid in pressure control
S_DPID_I = S_XH_MODEL + 1
S_DPID_D, S_DPID_E = S_DPID_I + 1, S_DPID_I + 2
S_DPID_U, S_DPID_SAT = S_DPID_I + 3, S_DPID_I + 4
S_MODE = S_DPID_SAT + 1
S_SUP = S_MODE + 1  # SUP_STATE_SIZE slots: the fault supervisor (bbw.core.supervisor)
# robust design (tuned preset): fraction of the last pressure tick's position ticks with
# the current saturated; the estimator's confidence in [0, 1] (0: plan against the
# cautious map); the estimated pressure at COMPARE_TRAVEL_MM when the event began, bar
S_SAT_FRAC = S_SUP + SUP_STATE_SIZE
S_CONFIDENCE = S_SAT_FRAC + 1
S_P_EVENT_START = S_SAT_FRAC + 2
# on-line lag estimate: the regressors d, d^2 through each candidate lag (2 slots each),
# the statistics of each candidate's least-squares map fit (_LAG_SUMS slots each), the
# weight seen, and the estimate T_i (s) the controller uses in place of the model's
S_LAG_F = S_P_EVENT_START + 1
S_LAG_M = S_LAG_F + 2 * len(LAG_CANDIDATES_S)
S_LAG_W = S_LAG_M + _LAG_SUMS * len(LAG_CANDIDATES_S)
S_LAG_S = S_LAG_W + 1
#: Length of the state vector.
STATE_SIZE = S_LAG_S + 1
# Telemetry columns written beyond the first fourteen.
_C_P_TRUE = COLUMN_INDEX["p_true_bar"]
_C_RESIDUAL = COLUMN_INDEX["force_residual_bar"]
_C_FAULT = COLUMN_INDEX["fault"]


class KernelConfig(NamedTuple):
    """Numbers the kernel needs, derived from :class:`bbw.core.params.Params` (SI units).

    Fields prefixed ``m_`` belong to the controller's model of the plant; the others
    are the plant's truth.
    """

    mass_kg: float
    force_per_amp_n_per_a: float
    damping_n_s_per_m: float
    spring_n_per_m: float
    area_m2: float
    x_dz_m: float
    stroke_m: float
    hysteresis_m: float
    lag_alpha: float  # 1 - exp(-dt_plant / T_i)
    current_alpha: float  # 1 - exp(-dt_plant * w_i)
    current_limit_a: float  # the drive's limit (the kernel takes it per tick, for faults)
    p_quantum_pa: float
    x_quantum_m: float
    m_mass_kg: float
    m_force_per_amp_n_per_a: float
    m_damping_n_s_per_m: float
    m_spring_n_per_m: float
    m_area_m2: float
    m_x_dz_m: float
    m_lag_s: float  # T_i*, the model's hydraulic lag (the lag estimate starts from it)
    lag_estimation: float  # 1.0: estimate T_i on line (tuned preset)
    m_current_limit_a: float
    m_hysteresis_m: float
    play_rate: float  # how fast the play compensation follows the plan (1)
    tuned: float  # 1.0 for the tuned preset, 0.0 for the paper's
    caution_stiffness: float  # map the controller plans against at zero confidence, x estimate
    confidence_rate: float  # confidence gained per estimator update (fraction of what is left)
    caution_softening: float  # estimate softening over an event that restores full caution
    pi_kp: float  # paper PI: k_p T_i* (1)
    pi_ki: float  # paper PI: k_p (1/s)
    corr_kp: float  # tuned correction PI, proportional (1)
    corr_ki: float  # tuned correction PI, integral (1/s)
    corr_caution_ratio: float  # its bandwidth at zero confidence, x the confident one
    corr_handover: float  # factor on the correction integrator per estimator update
    lead_alpha: float  # exp(-dt_pressure / T_f) of the request's lead filter
    lead_gain: float  # (T_i* / dt_pressure) (1 - lead_alpha)
    lead_max_pa: float
    planning_force_n: float
    approach_time_s: float
    p_on_pa: float
    p_off_pa: float
    est_enabled: float
    est_information0: float  # information the estimator restarts from on a map change
    est_mu: float
    est_floor: float
    est_deadband_bar: float
    est_error_scale_bar: float  # e_0 of the error-driven forgetting (0: off)
    est_min_p_bar: float
    est_min_spread_mm2: float  # variance of d below which the estimator holds
    est_b_min: float
    est_b_max: float
    est_a_min: float
    est_a_max: float
    open_loop: float  # 1.0: the current reference comes from the input, not the loops
    strategy: float  # one of STRATEGY_CODES
    dpid_kp: float  # direct PID: proportional gain, A/Pa
    dpid_ki_dt: float  # direct PID: integral gain times the tick, A/Pa
    dpid_kd_gain: float  # direct PID: k_d / (T_F + dt), A/Pa
    dpid_alpha: float  # direct PID: T_F / (T_F + dt) of the derivative filter
    hyb_switch_fraction: float  # hybrid: pressure control once p > this fraction of p_ref
    hyb_switch_min_pa: float  # hybrid: ... and p > this
    hyb_release_pa: float  # hybrid: position control again once p_ref < this
    rest_position_m: float  # position target in DEAD ZONE (0: retracted; no-retract: > x_dz)


@njit(cache=True)
def _quantise(value: float, quantum: float) -> float:
    if quantum > 0.0:
        return quantum * np.floor(value / quantum + 0.5)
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
    inv_mass = 1.0 / cfg.mass_kg
    h = cfg.hysteresis_m
    for _ in range(PLANT_SUBSTEPS):
        i += (i_cmd - i) * cfg.current_alpha
        if x > xh + h:
            xh = x - h
        elif x < xh - h:
            xh = x + h
        p_static = static_pressure_pa(xh - cfg.x_dz_m, a_pa_per_m2, b_pa_per_m)
        p += (p_static - p) * cfg.lag_alpha
        force = (
            cfg.force_per_amp_n_per_a * i
            - cfg.damping_n_s_per_m * v
            - cfg.spring_n_per_m * x
            - cfg.area_m2 * p
        )
        v += force * inv_mass * _DT_PLANT
        x += v * _DT_PLANT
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


@njit(cache=True)
def _supervise(state: np.ndarray, cfg: KernelConfig, p_ref_pa: float) -> float:
    """The finite-state machine of Fig. 8; returns the zone after this tick."""
    zone = state[S_ZONE]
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
def _pressure_loop(
    state: np.ndarray,
    cfg: KernelConfig,
    p_ref_pa: float,
    p_meas_pa: float,
    x_meas_m: float,
    a_si: float,
    b_si: float,
) -> float:
    """Outer loop at 200 Hz: the position target, m. Integrators freeze on saturation."""
    # integrators hold while the current saturates and until the dead zone is crossed
    # (Section VI: the pressure loop acts once the piston is past the reservoir holes)
    frozen = state[S_SAT] > 0.0 or x_meas_m <= cfg.m_x_dz_m
    if cfg.tuned > 0.0:
        # Model-following correction: the error is the measured pressure against what
        # the model expects from the planned trajectory, not against the request. The
        # integrator runs for the part of the tick the current was not saturated, so a
        # 1 ms saturation (encoder noise) no longer freezes it for the whole 5 ms.
        error = state[S_PEXP] - state[S_CORR] - p_meas_pa
        scale = _correction_scale(state, cfg)
        if x_meas_m > cfg.m_x_dz_m:
            state[S_CORR_INT] += (
                scale * cfg.corr_ki * error * PRESSURE_DT_S * (1.0 - state[S_SAT_FRAC])
            )
        corr = scale * cfg.corr_kp * error + state[S_CORR_INT]
        corr = max(corr, -p_ref_pa)
        state[S_CORR] = corr
        # Lead (1 + T_i* s) / (1 + T_f s) on the request cancels the hydraulic lag for
        # small signals; bounded so that it cannot push a large step further.
        lead_gain = cfg.lead_gain * state[S_LAG_S] / cfg.m_lag_s
        lead = cfg.lead_alpha * state[S_LEAD] + lead_gain * (p_ref_pa - state[S_PREF_PREV])
        lead = min(max(lead, -cfg.lead_max_pa), cfg.lead_max_pa)
        state[S_LEAD] = lead
        u = p_ref_pa + corr + lead
    else:
        error = p_ref_pa - p_meas_pa
        if not frozen:
            state[S_CORR_INT] += cfg.pi_ki * error * PRESSURE_DT_S
        u = max(cfg.pi_kp * error + state[S_CORR_INT], 0.0)
        state[S_CORR] = u - p_ref_pa
    state[S_PREF_PREV] = p_ref_pa
    return cfg.m_x_dz_m + invert_map_m(u, a_si, b_si)


@njit(cache=True)
def _direct_pid(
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
    deriv = cfg.dpid_alpha * state[S_DPID_D] + cfg.dpid_kd_gain * (error - state[S_DPID_E])
    state[S_DPID_D] = deriv
    state[S_DPID_E] = error
    integral = state[S_DPID_I]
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
def _hybrid(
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
        return _pressure_loop(state, cfg, p_ref_pa, p_meas_pa, x_meas_m, a_si, b_si)
    return _position_on_map(state, cfg, p_ref_pa, a_si, b_si)


@njit(cache=True)
def _position_on_map(
    state: np.ndarray, cfg: KernelConfig, p_ref_pa: float, a_si: float, b_si: float
) -> float:
    """Position control on the map estimate: the target where the map gives ``p_ref``,
    m; the pressure correction rests (hybrid's first phase, the pressure-fault mode)."""
    state[S_CORR_INT] = 0.0
    state[S_CORR] = 0.0
    state[S_LEAD] = 0.0
    state[S_PREF_PREV] = p_ref_pa
    return cfg.m_x_dz_m + invert_map_m(p_ref_pa, a_si, b_si)


@njit(cache=True)
def _forget_information(rls: np.ndarray, information0: float) -> None:
    """Restart the estimator's information matrix at ``information0 * I``: it then
    re-learns the map at the rate of a fresh start."""
    rls[2] = information0
    rls[3] = 0.0
    rls[4] = information0


@njit(cache=True)
def _begin_event_caution(state: np.ndarray, cfg: KernelConfig, rls: np.ndarray) -> None:
    """At the start of a braking event: if the estimate softened during the last one
    (a knock-off the estimator followed, which the next application undoes), lose
    confidence in proportion, so that this event is planned against a stiffer map."""
    d = COMPARE_TRAVEL_MM
    p_now = rls[0] * d + rls[1] * d * d
    p_start = state[S_P_EVENT_START]
    if p_start > p_now > 0.0:
        drop = 1.0 - p_now / p_start
        state[S_CONFIDENCE] *= 1.0 - min(drop / cfg.caution_softening, 1.0)
    state[S_P_EVENT_START] = p_now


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


@njit(cache=True)
def _correction_scale(state: np.ndarray, cfg: KernelConfig) -> float:
    """Factor on the correction PI's gains (its bandwidth): ``corr_caution_ratio`` at
    zero confidence, where the mismatch the estimator cannot exclude is widest and the
    sampled-data certificate needs the lower bandwidth, rising to 1 with the confidence."""
    return cfg.corr_caution_ratio + (1.0 - cfg.corr_caution_ratio) * state[S_CONFIDENCE]


@njit(cache=True)
def _caution_factor(state: np.ndarray, cfg: KernelConfig) -> float:
    """Factor on the estimated map the controller plans, inverts and feeds forward with:
    ``caution_stiffness`` at zero confidence, relaxing to 1 as the estimator gains it."""
    return 1.0 + (cfg.caution_stiffness - 1.0) * (1.0 - state[S_CONFIDENCE])


@njit(cache=True)
def _lag_bank_step(
    state: np.ndarray, d_mm: float, b: float, a: float, p_meas_bar: float, use: bool
) -> None:
    """One 1 kHz step of the lag estimate: the regressors ``d, d^2`` through each
    candidate lag and, in a transient (the estimated map through the fastest and the
    slowest candidate disagree) when ``use``, the statistics of a least-squares fit of
    the measurement on each candidate's pair. Each candidate fits its own map, so a map
    the estimator has not learnt yet (first contact, knock-off) does not read as lag."""
    n = len(LAG_CANDIDATES_S)
    for k in range(n):
        f = S_LAG_F + 2 * k
        state[f] += (d_mm - state[f]) * _LAG_ALPHAS[k]
        state[f + 1] += (d_mm * d_mm - state[f + 1]) * _LAG_ALPHAS[k]
    last = S_LAG_F + 2 * (n - 1)
    spread = b * (state[S_LAG_F] - state[last]) + a * (state[S_LAG_F + 1] - state[last + 1])
    if not use or abs(spread) < _LAG_TRANSIENT_BAR:
        return
    for k in range(n):
        f1, f2 = state[S_LAG_F + 2 * k], state[S_LAG_F + 2 * k + 1]
        m = S_LAG_M + _LAG_SUMS * k
        state[m] = _LAG_FORGETTING * state[m] + f1 * f1
        state[m + 1] = _LAG_FORGETTING * state[m + 1] + f1 * f2
        state[m + 2] = _LAG_FORGETTING * state[m + 2] + f2 * f2
        state[m + 3] = _LAG_FORGETTING * state[m + 3] + f1 * p_meas_bar
        state[m + 4] = _LAG_FORGETTING * state[m + 4] + f2 * p_meas_bar
    state[S_LAG_W] = _LAG_FORGETTING * state[S_LAG_W] + 1.0


@njit(cache=True)
def _lag_estimate(state: np.ndarray) -> None:
    """Move the lag estimate towards the candidate that fits best (parabolic
    interpolation of the residuals on the geometric grid)."""
    if state[S_LAG_W] < _LAG_MIN_WEIGHT:
        return
    n = len(LAG_CANDIDATES_S)
    # residual up to the common sum of p^2: -c^T M^-1 c, M = Phi^T Phi, c = Phi^T p
    best = 0
    r = np.empty(n)
    for k in range(n):
        m = S_LAG_M + _LAG_SUMS * k
        m00, m01, m11, c0, c1 = state[m], state[m + 1], state[m + 2], state[m + 3], state[m + 4]
        det = m00 * m11 - m01 * m01
        if det > 1e-9 * max(m00 * m11, 1e-300):
            r[k] = -(m11 * c0 * c0 - 2.0 * m01 * c0 * c1 + m00 * c1 * c1) / det
        else:  # d and d^2 not told apart yet: the slope alone
            r[k] = -c0 * c0 / max(m00, 1e-12)
        if r[k] < r[best]:
            best = k
    shift = 0.0
    if 0 < best < n - 1:
        curv = r[best - 1] - 2.0 * r[best] + r[best + 1]
        if curv > 0.0:
            shift = 0.5 * (r[best - 1] - r[best + 1]) / curv
    ratio = LAG_CANDIDATES_S[1] / LAG_CANDIDATES_S[0]
    lag = LAG_CANDIDATES_S[best] * ratio**shift
    state[S_LAG_S] += (lag - state[S_LAG_S]) * _LAG_RATE


@njit(cache=True)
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
    for k in range(n):
        p_ref = check_reference(sup, scfg, p_ref_pa[k])
        p_true0 = state[S_P]
        i_meas = state[S_I]
        x_meas0 = check_position(
            sup, scfg, _quantise(state[S_X] + noise_x_m[k * POSITION_SUBSTEPS], cfg.x_quantum_m)
        )
        p_raw = read_pressure(
            sup, state[S_P], noise_p_pa[k], p_offset_pa[k], p_stuck[k], cfg.p_quantum_pa
        )
        p_meas = check_pressure(sup, scfg, p_raw, x_meas0, cfg.m_x_dz_m)
        was_operative = state[S_ZONE] == ZONE_OPERATIVE
        zone = _supervise(state, cfg, p_ref)
        operative = zone == ZONE_OPERATIVE
        if was_operative and not operative and release_map_change(sup, rls):
            # the estimates from before the change are back: no caution on top of them
            _forget_information(rls, cfg.est_information0)
        if operative and not was_operative:
            _begin_event_caution(state, cfg, rls)
            # each event's lag fit is its own: one map per fit (a knock-off changes it)
            state[S_LAG_M : S_LAG_W + 1] = 0.0
        p_map = (rls[0] * state[S_PHI] + rls[1] * state[S_PHI + 1]) * 1e5
        check_consistency(sup, scfg, p_meas, p_map, operative and x_meas0 > cfg.m_x_dz_m)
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
        sensors_ok = (faults & (FAULT_PRESSURE | FAULT_POSITION)) == 0
        if not operative:
            sup[SUP_ILIM] = cfg.m_current_limit_a
        limit = min(cfg.m_current_limit_a, sup[SUP_ILIM])
        drive = min(cfg.planning_force_n, 0.9 * limit * cfg.m_force_per_amp_n_per_a)
        if (
            operative
            and sensors_ok
            and cfg.est_enabled > 0.0
            and p_meas * 1e-5 > cfg.est_min_p_bar
            and x_meas0 > cfg.m_x_dz_m
        ):
            # excitation test: adapt only while the travel has recently spread enough
            # to tell a from b (a sweep around one point leaves them collinear)
            d_mm = state[S_PHI]
            dev = d_mm - state[S_DMEAN]
            state[S_DMEAN] += (1.0 - _EXCITATION_FORGETTING) * dev
            state[S_DVAR] = _EXCITATION_FORGETTING * (
                state[S_DVAR] + (1.0 - _EXCITATION_FORGETTING) * dev * dev
            )
        if (
            operative
            and sensors_ok
            and cfg.est_enabled > 0.0
            and p_meas * 1e-5 > cfg.est_min_p_bar
            and x_meas0 > cfg.m_x_dz_m
            and state[S_DVAR] >= cfg.est_min_spread_mm2
        ):
            p_map_before = rls[0] * state[S_PHI] + rls[1] * state[S_PHI + 1]
            rls_update(
                rls, state[S_PHI], state[S_PHI + 1], p_meas * 1e-5, cfg.est_mu, cfg.est_floor,
                cfg.est_deadband_bar, cfg.est_b_min, cfg.est_b_max, cfg.est_a_min, cfg.est_a_max,
                cfg.est_error_scale_bar,
            )
            # the adapted map takes over what the correction integrator had learnt
            state[S_CORR_INT] *= cfg.corr_handover
            if cfg.tuned > 0.0:
                _hand_over_map_change(
                    state, (p_map_before - rls[0] * state[S_PHI] - rls[1] * state[S_PHI + 1]) * 1e5
                )
            state[S_CONFIDENCE] += (1.0 - state[S_CONFIDENCE]) * cfg.confidence_rate
        track_good_estimates(sup, rls[0], rls[1])
        if cfg.lag_estimation > 0.0:
            _lag_estimate(state)
        lag_alpha = 1.0 - np.exp(-_DT_POS / state[S_LAG_S])
        caution = _caution_factor(state, cfg)
        b_si = rls[0] * 1e8 * caution
        a_si = rls[1] * 1e11 * caution
        pressure_fault = (faults & FAULT_PRESSURE) != 0
        direct = operative and cfg.strategy == STRATEGY_DIRECT_PID and not pressure_fault
        if direct:
            # no position loop in the pressure path: the PID drives the current and the
            # position loop idles on the piston, ready to retract it at release
            state[S_DPID_U] = _direct_pid(state, cfg, p_ref, p_meas, x_meas0)
            state[S_XTARGET] = x_meas0
        elif operative and pressure_fault:
            # no trusted pressure: position control on the last good map
            state[S_MODE] = 0.0
            state[S_XTARGET] = _position_on_map(state, cfg, p_ref, a_si, b_si)
        elif operative and cfg.strategy == STRATEGY_HYBRID:
            state[S_XTARGET] = _hybrid(state, cfg, p_ref, p_meas, x_meas0, a_si, b_si)
        elif operative:
            state[S_XTARGET] = _pressure_loop(state, cfg, p_ref, p_meas, x_meas0, a_si, b_si)
        else:
            state[S_XTARGET] = 0.0
            state[S_CORR_INT] = 0.0
            state[S_CORR] = 0.0
            if cfg.strategy != STRATEGY_CASCADE:
                # no-retract rests past the reservoir holes; the others at 0 (retracted)
                state[S_XTARGET] = cfg.rest_position_m
                state[S_MODE] = 0.0
                state[S_DPID_I] = 0.0
                state[S_DPID_D] = 0.0
                state[S_DPID_U] = 0.0
                state[S_DPID_SAT] = 0.0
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
                x_meas = check_position(sup, scfg, _quantise(
                    state[S_X] + noise_x_m[k * POSITION_SUBSTEPS + j], cfg.x_quantum_m
                ))
                p_sample = check_pressure(sup, scfg, read_pressure(
                    sup, state[S_P], noise_p_pa[k], p_offset_pa[k], p_stuck[k], cfg.p_quantum_pa
                ), x_meas, cfg.m_x_dz_m)
            observe_force(
                sup, scfg, x_meas, cfg.m_force_per_amp_n_per_a * state[S_I], p_sample,
                cfg.m_mass_kg, cfg.m_damping_n_s_per_m, cfg.m_spring_n_per_m, cfg.m_area_m2,
                _DT_POS,
            )
            # the estimator's regressors use the map side of the model's play
            if x_meas > state[S_XH_MODEL] + cfg.m_hysteresis_m:
                state[S_XH_MODEL] = x_meas - cfg.m_hysteresis_m
            elif x_meas < state[S_XH_MODEL] - cfg.m_hysteresis_m:
                state[S_XH_MODEL] = x_meas + cfg.m_hysteresis_m
            d_mm = max(state[S_XH_MODEL] - cfg.m_x_dz_m, 0.0) * 1e3
            state[S_PHI] += (d_mm - state[S_PHI]) * lag_alpha
            state[S_PHI + 1] += (d_mm * d_mm - state[S_PHI + 1]) * lag_alpha
            if cfg.lag_estimation > 0.0:
                _lag_bank_step(
                    state, d_mm, rls[0], rls[1], p_sample * 1e-5,
                    operative and sensors_ok and x_meas > cfg.m_x_dz_m,
                )
            if direct:
                # the position loop idles: plan and memory follow the piston so that
                # the retraction at release starts from where the piston is
                plan[0] = x_meas
                plan[1] = 0.0
                plan[2] = 0.0
                state[S_XREF] = x_meas
                state[S_XREF + 1] = x_meas
                state[S_PLAY] = 0.0
                state[S_PEXP] = p_meas
                pid_mem[:] = 0.0
                x_ref = x_meas
                i_ref = state[S_DPID_U]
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
                    p_model = static_pressure_pa(x_ref - cfg.m_x_dz_m, a_si, b_si)
                    # inverse of the play: lead the piston by the model's half-play in the
                    # direction of motion, taken up at play_rate times the plan's speed
                    play = state[S_PLAY] + cfg.play_rate * step_m
                    play = min(max(play, -cfg.m_hysteresis_m), cfg.m_hysteresis_m)
                    state[S_PLAY] = play
                    state[S_PEXP] += (p_model - state[S_PEXP]) * lag_alpha
                    load = cfg.m_spring_n_per_m * plan[0] + cfg.m_area_m2 * state[S_PEXP]
                    plan_step(
                        plan, target, drive, cfg.m_mass_kg, cfg.m_damping_n_s_per_m, load,
                        cfg.approach_time_s, _DT_POS,
                    )
                    i_ff = (
                        cfg.m_mass_kg * plan[2]
                        + cfg.m_damping_n_s_per_m * plan[1]
                        + cfg.m_spring_n_per_m * plan[0]
                        + cfg.m_area_m2 * state[S_PEXP]
                    ) / cfg.m_force_per_amp_n_per_a
                    x_ref += play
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
        row = out[k]
        row[0] = state[S_TICK] * PRESSURE_DT_S
        row[1] = p_ref * 1e-5
        row[2] = p_meas * 1e-5
        row[3] = x_ref0 * 1e3
        row[4] = x_meas0 * 1e3
        row[5] = i_ref0
        row[6] = i_meas
        row[7] = zone
        row[8] = rls[1]
        row[9] = rls[0]
        row[10] = a_true_pa_per_m2[k] * 1e-11
        row[11] = b_true_pa_per_m[k] * 1e-8
        row[12] = state[S_EVENT] if operative else -1.0
        row[13] = state[S_SAT]
        row[_C_P_TRUE] = p_true0 * 1e-5
        row[_C_RESIDUAL] = (sup[SUP_OBS + 4] - sup[SUP_PFORCE]) * 1e-5
        row[_C_FAULT] = faults
        state[S_TICK] += 1.0
        # flush decaying lags to zero before they turn subnormal (10x slower arithmetic)
        for m in range(state.shape[0]):
            if abs(state[m]) < 1e-200:
                state[m] = 0.0
