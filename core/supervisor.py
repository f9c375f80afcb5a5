"""Fault detection of the supervisor: plausibility checks on the lever reference, the
pressure and position sensors, the current and the map, and the fault state they set.

The finite-state machine of Fig. 8 (DEAD ZONE / OPERATIVE ZONE) lives in
:mod:`bbw.core.kernel`; this module adds what a brake-by-wire supervisor needs to fail safe.
Every check compares a measurement with what physics allows or with a second,
independent view of the same quantity:

* **lever reference** (200 Hz): a sample that is not finite, below ``ref_min_pa`` or
  above ``ref_max_pa`` is replaced by the last good one; after ``ref_timeout_ticks`` of
  bad samples the held request ramps down to zero (a lost lever releases the brake);
* **pressure sensor** (1 kHz): a reading that is not finite, outside
  ``[p_min_pa, p_max_pa]`` or that moves more than ``p_step_pa`` in one sample (more
  than the hydraulics can) is rejected; a reading frozen bit for bit over
  ``stuck_samples`` while the piston travels ``stuck_travel_m`` in the operative range
  is stuck; and a *force-balance observer* infers the pressure from the motor current
  and the piston motion, ``A p = Q i - M a - c v - K x`` (the controller's model, all
  four signals through one low-pass filter so that the derivatives are clean), whose
  disagreement with the filtered reading beyond ``force_thr_pa + force_rel * p`` plus
  the model's uncertainty (``force_damping_tol`` of the damping force,
  ``force_mass_tol`` of the inertial force, ``force_gain_tol`` of the motor force and
  the encoder noise's share, below) flags an offset or drift that no single reading
  shows. The filter's acceleration passes the reading through with gain ``w^2``, so an
  encoder noise of RMS ``s`` reaches the inferred pressure as ``M w^2 s / A`` RMS
  (0.4 bar at 2 µm on the nominal model). ``s`` (m) is read from the second
  difference's mean square over 0.5 s (``SUP_XNOISE_SLOW``: six times ``s`` squared for
  white noise), which a hard stop's acceleration raises only for its tens of ms; the
  tolerance carries ``force_noise_pa_per_m * sqrt(SUP_XNOISE_SLOW)``, a number of RMS of
  that share. The mean starts at zero, and the check runs only past the dead zone: a run
  starts at rest, and its first approach gives the mean tens of ms of readings;
* **position sensor** (1 kHz): a reading outside the stroke or not finite is rejected;
  the second difference of the readings is the piston's acceleration times dt^2,
  physically below ~4e-6 m at 10 A, so its running RMS above ``x_noise_m`` is noise and
  a single innovation above ``x_jump_m`` is an offset step, which is measured and
  subtracted from then on (undone if it turns out to be the start of noise);
* **current** (1 kHz): the measured current flat for ``i_samples`` while the command is
  ``i_err_a`` beyond it means the drive delivers less than the controller's limit; the
  limit actually reached is adopted (anti-windup and planning then use it) until the
  next release, and reported as a fault only below ``i_fault_fraction`` of the model's
  limit (a drive within its tolerance is not a fault);
* **map** (200 Hz): with both sensors plausible, a prediction error of the estimated
  map beyond ``map_thr_pa + map_rel * p`` for ``map_ticks`` is a map change larger than
  the estimator follows; its information is reset so that it re-learns quickly, and at
  the release the estimates from before the change come back if the new map is softer
  (the pads knocked back, undone by the next application).

Each fault stays active ``hold_ticks`` after its last evidence. The fallbacks (in the
kernel): a pressure-sensor fault runs position control on the last good map estimate
with the estimator frozen; a position-sensor fault freezes the estimator and closes the
position loop on the reading low-passed at ``x_filter_alpha`` (``SUP_XFILT``), and a
reading outside the stroke releases (zero current); a lever fault holds then releases.

State: a float slice of the kernel state, laid out by the ``SUP_*`` indices.
"""

from __future__ import annotations

from typing import NamedTuple, TypedDict

import numpy as np
from numba import njit

__all__ = [
    "COMPARE_TRAVEL_MM",
    "FAULT_BITS",
    "FAULT_CURRENT",
    "FAULT_LEVER",
    "FAULT_MAP",
    "FAULT_POSITION",
    "FAULT_PRESSURE",
    "FaultInterval",
    "SUP_STATE_SIZE",
    "SupervisorConfig",
    "fault_intervals",
    "fault_label",
    "fault_mask",
    "fault_names",
]

#: Fault bits of the telemetry's ``fault`` column, and their names in files and APIs.
FAULT_LEVER = 1
FAULT_PRESSURE = 2
FAULT_POSITION = 4
FAULT_CURRENT = 8
FAULT_MAP = 16
FAULT_BITS: dict[int, str] = {
    FAULT_LEVER: "lever_reference",
    FAULT_PRESSURE: "pressure_sensor",
    FAULT_POSITION: "position_sensor",
    FAULT_CURRENT: "current_limit",
    FAULT_MAP: "map_change",
}
_N_FAULTS = len(FAULT_BITS)


def fault_names(mask: int) -> list[str]:
    """Names of the faults set in ``mask``, in bit order (``[]`` for none)."""
    return [name for bit, name in FAULT_BITS.items() if mask & bit]


def fault_label(mask: int) -> str:
    """``mask`` as written in files: the names joined by ``+``, or ``"none"``."""
    return "+".join(fault_names(mask)) or "none"


def fault_mask(label: str) -> int:
    """Inverse of :func:`fault_label`; ``ValueError`` for an unknown name."""
    if label == "none":
        return 0
    bits = {name: bit for bit, name in FAULT_BITS.items()}
    try:
        return sum(bits[name] for name in set(label.split("+")))
    except KeyError as exc:
        raise ValueError(f"unknown fault {exc.args[0]!r} in {label!r}") from None


class FaultInterval(TypedDict):
    """One interval during which a fault is reported (the ``bbw.FaultEvent`` message)."""

    fault: str
    t_start_s: float
    t_end_s: float
    active_at_end: bool


def fault_intervals(t_s: np.ndarray, mask: np.ndarray) -> list[FaultInterval]:
    """The intervals during which each fault is reported, in order of their start.

    Parameters
    ----------
    t_s : ndarray, shape (n,)
        Tick times, s.
    mask : ndarray, shape (n,)
        The ``fault`` column (masks of :data:`FAULT_BITS`).

    Returns
    -------
    list of FaultInterval
        ``{fault, t_start_s, t_end_s, active_at_end}`` (the ``bbw.FaultEvent`` message);
        ``t_end_s`` is the first tick without the fault, or the last tick.
    """
    bits = np.asarray(mask).astype(np.int64)
    out: list[FaultInterval] = []
    for bit, name in FAULT_BITS.items():
        on = np.concatenate([[False], (bits & bit) != 0, [False]])
        edges = np.flatnonzero(np.diff(on.astype(np.int8)))
        for start, stop in zip(edges[::2], edges[1::2], strict=True):
            at_end = stop >= len(bits)
            out.append(FaultInterval(
                fault=name,
                t_start_s=float(t_s[start]),
                t_end_s=float(t_s[min(stop, len(bits) - 1)]),
                active_at_end=bool(at_end),
            ))
    out.sort(key=lambda e: e["t_start_s"])
    return out


class SupervisorConfig(NamedTuple):
    """Thresholds of the plausibility checks (SI units); see the module docstring."""

    enabled: float
    ref_min_pa: float
    ref_max_pa: float
    ref_timeout_ticks: float
    ref_release_pa_per_tick: float
    p_min_pa: float
    p_max_pa: float
    p_step_pa: float
    stuck_samples: float
    stuck_travel_m: float
    obs_w_rad_per_s: float
    obs_zeta: float
    force_thr_pa: float
    force_rel: float
    force_damping_tol: float
    force_mass_tol: float
    force_gain_tol: float
    force_noise_pa_per_m: float
    x_min_m: float
    x_max_m: float
    x_jump_m: float
    x_noise_m: float
    x_noise_alpha: float
    x_filter_alpha: float
    i_err_a: float
    i_flat_a: float
    i_samples: float
    i_fault_a: float
    map_thr_pa: float
    map_rel: float
    map_ticks: float
    hold_ticks: float


# Layout of the supervisor state.
SUP_PREF_GOOD, SUP_REF_BAD = 0, 1  # last good request (Pa), bad request ticks in a row
SUP_PRAW, SUP_PACC = 2, 3  # last raw and last accepted pressure readings, Pa
SUP_STUCK_N, SUP_STUCK_X = 4, 5  # identical readings in a row, position at the first, m
SUP_OBS = 6  # 6 slots: filtered x (m), its rate; filtered Q i (N), its rate; p (Pa), rate
SUP_X1, SUP_X2 = 12, 13  # last two position readings (offset-corrected), m
SUP_XNOISE = 14  # running mean square of the position's second difference, m^2
SUP_XOFF, SUP_XOFF_CALM = 15, 16  # offset subtracted from readings; its last calm value
SUP_XACC = 17  # last accepted position, m
SUP_ICOUNT, SUP_IPREV, SUP_ILIM = 18, 19, 20  # flat-current count, last current, limit A
SUP_MAPN = 21  # map-residual ticks in a row
SUP_FAULT = 22  # active fault mask
SUP_HOLD = 23  # _N_FAULTS slots: ticks each fault stays active
SUP_EVID = SUP_HOLD + _N_FAULTS  # evidence mask gathered since the last pressure tick
SUP_GOOD = SUP_EVID + 1  # 2 slots: last good estimates b, a
SUP_CAND = SUP_GOOD + 2  # 2 slots: candidate good estimates b, a
SUP_CALM = SUP_CAND + 2  # ticks without sensor evidence in the current window
SUP_PFORCE = SUP_CALM + 1  # last force-balance pressure, Pa
SUP_READY = SUP_PFORCE + 1  # 1.0 once the position history is initialised
SUP_XBAD = SUP_READY + 1  # 1.0 while the position reading is rejected (not finite, off-stroke)
SUP_FTOL = SUP_XBAD + 1  # tolerance of the force balance for the model's uncertainty, Pa
SUP_MAPSEEN = SUP_FTOL + 1  # 1.0 once a map change was seen in this braking event
SUP_PRE_MAP = SUP_MAPSEEN + 1  # 2 slots: estimates b, a from before that change
SUP_XFILT = SUP_PRE_MAP + 2  # low-passed position, what the position loop uses on noise, m
SUP_XNOISE_SLOW = SUP_XFILT + 1  # SUP_XNOISE over _NOISE_MEMORY_TICKS, m^2
#: Length of the supervisor state.
SUP_STATE_SIZE = SUP_XNOISE_SLOW + 1
#: Travel at which two maps are compared (which one is softer), mm.
COMPARE_TRAVEL_MM = 2.0
# Ticks of the last-good-estimates pipeline (a candidate is promoted after a calm window).
_GOOD_WINDOW_TICKS = 10.0
# Memory of the encoder-noise level the force balance budgets for, position ticks (0.5 s:
# a noisy encoder stays noisy, while a hard stop's acceleration, which also raises the
# second difference, lasts some tens of ms).
_NOISE_MEMORY_TICKS = 500.0


def initial_supervisor_state(
    b0_bar_per_mm: float, a0_bar_per_mm2: float, current_limit_a: float
) -> np.ndarray:
    """Supervisor state at rest: no fault, the model's map as the last good estimate."""
    sup = np.zeros(SUP_STATE_SIZE)
    sup[SUP_GOOD] = sup[SUP_CAND] = b0_bar_per_mm
    sup[SUP_GOOD + 1] = sup[SUP_CAND + 1] = a0_bar_per_mm2
    sup[SUP_ILIM] = current_limit_a
    return sup


@njit(cache=True)
def _evidence(sup: np.ndarray, bit: int) -> None:
    """Record evidence of fault ``bit`` for this pressure tick."""
    sup[SUP_EVID] = float(int(sup[SUP_EVID]) | bit)


@njit(cache=True)
def check_reference(sup: np.ndarray, scfg: SupervisorConfig, p_ref_raw_pa: float) -> float:
    """The request to act on, Pa; sets ``FAULT_LEVER`` evidence for a bad sample."""
    if scfg.enabled == 0.0:
        return p_ref_raw_pa
    if np.isfinite(p_ref_raw_pa) and scfg.ref_min_pa <= p_ref_raw_pa <= scfg.ref_max_pa:
        p_ref = max(p_ref_raw_pa, 0.0)
        sup[SUP_PREF_GOOD] = p_ref
        sup[SUP_REF_BAD] = 0.0
        return p_ref
    _evidence(sup, FAULT_LEVER)
    sup[SUP_REF_BAD] += 1.0
    if sup[SUP_REF_BAD] > scfg.ref_timeout_ticks:
        sup[SUP_PREF_GOOD] = max(sup[SUP_PREF_GOOD] - scfg.ref_release_pa_per_tick, 0.0)
    return float(sup[SUP_PREF_GOOD])


@njit(cache=True)
def read_pressure(
    sup: np.ndarray, p_true_pa: float, noise_pa: float, offset_pa: float, stuck: float,
    quantum_pa: float,
) -> float:
    """The raw sensor reading, Pa: noise, injected offset (NaN: dropout), stuck output."""
    if stuck > 0.0:
        return float(sup[SUP_PRAW])
    raw = p_true_pa + noise_pa + offset_pa
    if quantum_pa > 0.0 and np.isfinite(raw):
        raw = quantum_pa * np.floor(raw / quantum_pa + 0.5)
    return raw


@njit(cache=True)
def check_pressure(
    sup: np.ndarray, scfg: SupervisorConfig, raw_pa: float, x_m: float, x_dz_m: float
) -> float:
    """Accepted pressure reading, Pa (the last accepted one for a rejected sample)."""
    accepted: float = sup[SUP_PACC]
    if scfg.enabled == 0.0:
        sup[SUP_PRAW] = raw_pa
        sup[SUP_PACC] = raw_pa
        return raw_pa
    evidence = False
    if not (np.isfinite(raw_pa) and scfg.p_min_pa <= raw_pa <= scfg.p_max_pa):
        evidence = True
    elif abs(raw_pa - accepted) > scfg.p_step_pa and abs(raw_pa - sup[SUP_PRAW]) > scfg.p_step_pa:
        # a jump away from both the last accepted and the last raw reading: a spike (a
        # lasting step is accepted from its second sample on, for the observer to judge)
        evidence = True
    else:
        accepted = raw_pa
    # stuck: bit-identical readings while the piston travels in the operative range
    if raw_pa == sup[SUP_PRAW] and x_m > x_dz_m + scfg.stuck_travel_m:
        sup[SUP_STUCK_N] += 1.0
        if (
            sup[SUP_STUCK_N] >= scfg.stuck_samples
            and abs(x_m - sup[SUP_STUCK_X]) > scfg.stuck_travel_m
        ):
            evidence = True
    else:
        sup[SUP_STUCK_N] = 0.0
        sup[SUP_STUCK_X] = x_m
    if evidence:
        _evidence(sup, FAULT_PRESSURE)
    sup[SUP_PRAW] = raw_pa
    sup[SUP_PACC] = accepted
    return accepted


@njit(cache=True)
def check_position(sup: np.ndarray, scfg: SupervisorConfig, raw_m: float) -> float:
    """Position to act on, m: offset-corrected, the last accepted one if rejected."""
    if scfg.enabled == 0.0:
        return raw_m
    if not (np.isfinite(raw_m) and scfg.x_min_m <= raw_m - sup[SUP_XOFF] <= scfg.x_max_m):
        _evidence(sup, FAULT_POSITION)
        sup[SUP_XBAD] = 1.0
        return float(sup[SUP_XACC])
    sup[SUP_XBAD] = 0.0
    x: float = raw_m - sup[SUP_XOFF]
    if sup[SUP_READY] == 0.0:
        sup[SUP_X1] = sup[SUP_X2] = x
        sup[SUP_READY] = 1.0
    innovation = x - (2.0 * sup[SUP_X1] - sup[SUP_X2])
    quiet = sup[SUP_XNOISE] < 0.25 * scfg.x_noise_m * scfg.x_noise_m
    if quiet:
        sup[SUP_XOFF_CALM] = sup[SUP_XOFF]
    if abs(innovation) > scfg.x_jump_m and quiet:
        # an offset step: measure it and take it out of this and later readings
        sup[SUP_XOFF] += innovation
        x -= innovation
        innovation = 0.0
        _evidence(sup, FAULT_POSITION)
    a = scfg.x_noise_alpha
    sup[SUP_XNOISE] = (1.0 - a) * sup[SUP_XNOISE] + a * innovation * innovation
    sup[SUP_XNOISE_SLOW] += (sup[SUP_XNOISE] - sup[SUP_XNOISE_SLOW]) / _NOISE_MEMORY_TICKS
    if sup[SUP_XNOISE] > scfg.x_noise_m * scfg.x_noise_m:
        _evidence(sup, FAULT_POSITION)
        if sup[SUP_XOFF] != sup[SUP_XOFF_CALM]:
            # the "offset steps" since the last calm sample were the onset of noise
            x += sup[SUP_XOFF] - sup[SUP_XOFF_CALM]
            sup[SUP_XOFF] = sup[SUP_XOFF_CALM]
    sup[SUP_X2] = sup[SUP_X1]
    sup[SUP_X1] = x
    sup[SUP_XACC] = x
    sup[SUP_XFILT] += scfg.x_filter_alpha * (x - sup[SUP_XFILT])
    return x


@njit(cache=True)
def observe_force(
    sup: np.ndarray, scfg: SupervisorConfig, x_m: float, force_n: float, p_pa: float,
    mass_kg: float, damping_n_s_per_m: float, spring_n_per_m: float, area_m2: float,
    dt_s: float,
) -> None:
    """One 1 kHz step of the force-balance observer (second-order low-pass of each of
    position, motor force and pressure); stores the inferred pressure in ``SUP_PFORCE``.
    """
    w = scfg.obs_w_rad_per_s
    zw2 = 2.0 * scfg.obs_zeta * w
    acc_x = 0.0
    for m, u in ((0, x_m), (2, force_n), (4, p_pa)):
        # semi-implicit Euler; the acceleration is the one the step applies (recomputing
        # it from the new states cancels two large terms badly)
        acc = w * w * (u - sup[SUP_OBS + m]) - zw2 * sup[SUP_OBS + m + 1]
        sup[SUP_OBS + m + 1] += acc * dt_s
        sup[SUP_OBS + m] += sup[SUP_OBS + m + 1] * dt_s
        if m == 0:
            acc_x = acc
    sup[SUP_FTOL] = (
        scfg.force_damping_tol * damping_n_s_per_m * abs(sup[SUP_OBS + 1])
        + scfg.force_mass_tol * mass_kg * abs(acc_x)
        + scfg.force_gain_tol * abs(sup[SUP_OBS + 2])
    ) / area_m2
    sup[SUP_PFORCE] = (
        sup[SUP_OBS + 2]
        - mass_kg * acc_x
        - damping_n_s_per_m * sup[SUP_OBS + 1]
        - spring_n_per_m * sup[SUP_OBS]
    ) / area_m2


@njit(cache=True)
def check_current(sup: np.ndarray, scfg: SupervisorConfig, i_ref_a: float, i_meas_a: float) -> None:
    """Flag a current the drive cannot deliver and adopt the limit it reaches."""
    if scfg.enabled == 0.0:
        return
    flat = abs(i_meas_a - sup[SUP_IPREV]) < scfg.i_flat_a
    short = (i_ref_a - i_meas_a) * np.sign(i_meas_a) > scfg.i_err_a
    sup[SUP_IPREV] = i_meas_a
    if flat and short and abs(i_meas_a) < sup[SUP_ILIM]:
        sup[SUP_ICOUNT] += 1.0
        if sup[SUP_ICOUNT] >= scfg.i_samples:
            sup[SUP_ILIM] = abs(i_meas_a)
            if abs(i_meas_a) < scfg.i_fault_a:
                _evidence(sup, FAULT_CURRENT)
    else:
        sup[SUP_ICOUNT] = 0.0


@njit(cache=True)
def check_consistency(
    sup: np.ndarray, scfg: SupervisorConfig, p_meas_pa: float, p_map_pa: float,
    operative: bool,
) -> None:
    """200 Hz checks of the pressure reading against the force balance (past the dead
    zone: at the end stop an unmodelled reaction force acts) and the map."""
    if scfg.enabled == 0.0:
        return
    p_filtered = sup[SUP_OBS + 4]
    tolerance = (
        scfg.force_thr_pa + scfg.force_rel * abs(p_filtered) + sup[SUP_FTOL]
        + scfg.force_noise_pa_per_m * np.sqrt(sup[SUP_XNOISE_SLOW])
    )
    position_doubtful = (int(sup[SUP_EVID]) | int(sup[SUP_FAULT])) & FAULT_POSITION
    if operative and position_doubtful == 0 and abs(p_filtered - sup[SUP_PFORCE]) > tolerance:
        # (a bad position reading spoils the observer: it says nothing about the pressure)
        _evidence(sup, FAULT_PRESSURE)
    sensors = (int(sup[SUP_EVID]) | int(sup[SUP_FAULT])) & (FAULT_PRESSURE | FAULT_POSITION)
    if (
        operative
        and sensors == 0
        and abs(p_meas_pa - p_map_pa) > scfg.map_thr_pa + scfg.map_rel * p_meas_pa
    ):
        sup[SUP_MAPN] += 1.0
        if sup[SUP_MAPN] >= scfg.map_ticks:
            _evidence(sup, FAULT_MAP)
    else:
        sup[SUP_MAPN] = 0.0


@njit(cache=True)
def update_faults(sup: np.ndarray, scfg: SupervisorConfig) -> int:
    """Fold this tick's evidence into the active fault mask; returns the newly set bits."""
    evidence = int(sup[SUP_EVID])
    sup[SUP_EVID] = 0.0
    before = int(sup[SUP_FAULT])
    mask = 0
    for n in range(_N_FAULTS):
        bit = 1 << n
        if evidence & bit:
            sup[SUP_HOLD + n] = scfg.hold_ticks
        elif sup[SUP_HOLD + n] > 0.0:
            sup[SUP_HOLD + n] -= 1.0
        if sup[SUP_HOLD + n] > 0.0:
            mask |= bit
    sup[SUP_FAULT] = float(mask)
    return mask & ~before


@njit(cache=True)
def note_map_change(sup: np.ndarray) -> None:
    """Remember the estimates from before the first map change of this braking event."""
    if sup[SUP_MAPSEEN] == 0.0:
        sup[SUP_MAPSEEN] = 1.0
        sup[SUP_PRE_MAP] = sup[SUP_GOOD]
        sup[SUP_PRE_MAP + 1] = sup[SUP_GOOD + 1]


@njit(cache=True)
def release_map_change(sup: np.ndarray, rls: np.ndarray) -> bool:
    """At the release of an event with a map change: go back to the estimates from
    before it if the re-learnt map is the softer one, and say whether it did so.

    A much softer map is most often the pads knocked back, which the next application
    undoes; starting the next event on the softer map would overshoot. A stiffer map
    is kept: trusting it errs towards too little pressure.
    """
    if sup[SUP_MAPSEEN] == 0.0:
        return False
    sup[SUP_MAPSEEN] = 0.0
    d = COMPARE_TRAVEL_MM
    p_now = rls[0] * d + rls[1] * d * d
    p_before = sup[SUP_PRE_MAP] * d + sup[SUP_PRE_MAP + 1] * d * d
    if p_now >= p_before:
        return False
    rls[0] = sup[SUP_PRE_MAP]
    rls[1] = sup[SUP_PRE_MAP + 1]
    return True


@njit(cache=True)
def track_good_estimates(sup: np.ndarray, b: float, a: float) -> None:
    """Keep the estimates of the last calm window (no sensor fault or evidence): what
    a pressure-sensor fault falls back on, from before its detection started."""
    if int(sup[SUP_FAULT]) & (FAULT_PRESSURE | FAULT_POSITION):
        sup[SUP_CALM] = 0.0
        return
    sup[SUP_CALM] += 1.0
    if sup[SUP_CALM] >= _GOOD_WINDOW_TICKS:
        sup[SUP_GOOD] = sup[SUP_CAND]
        sup[SUP_GOOD + 1] = sup[SUP_CAND + 1]
        sup[SUP_CAND] = b
        sup[SUP_CAND + 1] = a
        sup[SUP_CALM] = 0.0
