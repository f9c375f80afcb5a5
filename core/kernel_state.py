"""The kernel's state vector and configuration: every slot declared by name and size.

The state of a run is one float64 vector (so that a chunk boundary is a copy of it);
:class:`_Layout` hands out its slots in declaration order, each with its length, and
:data:`STATE_SIZE` is what they add up to. The supervisor's own slots are laid out
inside ``S_SUP`` by :mod:`bbw.core.supervisor`. :class:`KernelConfig` holds the numbers
the kernel needs, in SI units.
"""

from __future__ import annotations

from typing import NamedTuple

from bbw.core.damping_estimate import DAMPING_STATE_SIZE
from bbw.core.estimator import RLS_STATE_SIZE
from bbw.core.lag_estimate import LAG_S, LAG_STATE_SIZE
from bbw.core.play_estimate import PLAY_H, PLAY_STATE_SIZE
from bbw.core.supervisor import SUP_STATE_SIZE

__all__ = ["STATE_SIZE", "KernelConfig"]


class _Layout:
    """Consecutive slots of a state vector, handed out in declaration order."""

    def __init__(self) -> None:
        self.size = 0

    def slot(self, n: int = 1) -> int:
        """The index of the next ``n`` slots."""
        index = self.size
        self.size += n
        return index


_state = _Layout()
# plant
S_X = _state.slot()  # piston position, m
S_V = _state.slot()  # piston speed, m/s
S_I = _state.slot()  # motor current, A
S_P = _state.slot()  # caliper pressure, Pa
S_XH = _state.slot()  # map side of the play, m
# supervisor FSM
S_TICK = _state.slot()  # pressure ticks done
S_ZONE = _state.slot()  # FSM zone (bbw.core.telemetry.ZONE_NAMES)
S_EVENT = _state.slot()  # index of the last braking event
# controller
S_PLAN = _state.slot(3)  # planned x (m), v (m/s), a (m/s^2)
S_PEXP = _state.slot()  # model-expected pressure, Pa
S_CORR_INT = _state.slot()  # pressure-loop integrator, Pa
S_CORR = _state.slot()  # pressure-loop output correction, Pa
S_XTARGET = _state.slot()  # position target set by the pressure loop, m
S_PID = _state.slot(6)  # position controller memory (bbw.core.position_loop)
S_RLS = _state.slot(RLS_STATE_SIZE)  # estimator: b, a, R00, R01, R11
S_PHI = _state.slot(2)  # lagged regressors d (mm), d^2 (mm^2)
S_SAT = _state.slot()  # current saturated during the last pressure tick
S_XREF = _state.slot(2)  # planned positions of the last two position ticks, m
S_XTARGET_PREV = _state.slot()  # position target of the previous pressure tick, m
S_LEAD = _state.slot()  # lag-compensating lead, Pa
S_PREF_PREV = _state.slot()  # request of the previous pressure tick, Pa
S_DMEAN = _state.slot()  # running mean of d, mm
S_DVAR = _state.slot()  # running variance of d, mm^2
S_PLAY = _state.slot()  # play compensation offset of the position reference, m
S_XH_MODEL = _state.slot()  # map side of the model's play, from the measured position, m
# baselines
S_DPID_I = _state.slot()  # direct PID: integrator, A
S_DPID_D = _state.slot()  # direct PID: filtered derivative, A
S_DPID_E = _state.slot()  # direct PID: last error, Pa
S_DPID_U = _state.slot()  # direct PID: output, A
S_DPID_SAT = _state.slot()  # direct PID: output saturated
S_MODE = _state.slot()  # direct-pid running / hybrid in pressure control
# fault supervisor
S_SUP = _state.slot(SUP_STATE_SIZE)  # bbw.core.supervisor's state
# robust design (tuned preset)
S_SAT_FRAC = _state.slot()  # fraction of the last pressure tick's position ticks saturated
S_CONFIDENCE = _state.slot()  # estimator's confidence in [0, 1] (0: plan on the cautious map)
S_P_EVENT_START = _state.slot()  # estimated pressure at COMPARE_TRAVEL_MM as the event began, bar
S_MAP_EVENT_START = _state.slot(3)  # b, a and the confidence as the last event began (caution)
S_LAG = _state.slot(LAG_STATE_SIZE)  # on-line lag estimate (bbw.core.lag_estimate)
S_LAG_S = S_LAG + LAG_S  # the lag estimate T_i the controller uses in place of T_i*, s
S_PLAY_EST = _state.slot(PLAY_STATE_SIZE)  # on-line play estimate (bbw.core.play_estimate)
S_PLAY_H = S_PLAY_EST + PLAY_H  # the play estimate, m
S_PLAY_M = _state.slot()  # the play the controller uses (the estimate, adopted at reversals), m
S_PLAN_DIR = _state.slot()  # direction of the plan's last move: +1, -1 (0 before any)
S_TARGET_DIR = _state.slot()  # direction of the target's last move: +1, -1 (0 before any)
S_TARGET_EXT = _state.slot()  # extreme of the target since its last reversal, m
S_PLAN_XH = _state.slot()  # map side of the plan through the play it crosses, m
S_DAMP_EST = _state.slot(DAMPING_STATE_SIZE)  # on-line damping estimate (bbw.core.damping_estimate)
S_OVERDRIVE = _state.slot()  # 1.0 while the lag overdrive of a request step runs (bbw.core.planner)
#: Length of the state vector.
STATE_SIZE = _state.size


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
    play_estimation: float  # 1.0: estimate the play on line (tuned preset)
    m_current_limit_a: float
    m_hysteresis_m: float  # the model's play (the play estimate starts from it)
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
    strategy: float  # a code of bbw.core.strategies.STRATEGY_CODES
    dpid_kp: float  # direct PID: proportional gain, A/Pa
    dpid_ki_dt: float  # direct PID: integral gain times the tick, A/Pa
    dpid_kd_gain: float  # direct PID: k_d / (T_F + dt), A/Pa
    dpid_alpha: float  # direct PID: T_F / (T_F + dt) of the derivative filter
    hyb_switch_fraction: float  # hybrid: pressure control once p > this fraction of p_ref
    hyb_switch_min_pa: float  # hybrid: ... and p > this
    hyb_release_pa: float  # hybrid: position control again once p_ref < this
    rest_position_m: float  # position target in DEAD ZONE (0: retracted; no-retract: > x_dz)
