"""Experiments on the simulated plant: the paper's identification runs (Section IV).

The two frequency-response experiments are compiled with numba and drive the kernel's
plant (:func:`bbw.core.kernel._plant_substeps`: 10 kHz, current loop, play, hydraulic lag)
from a loop of their own at 1 kHz, recording at 1 kHz:

- :func:`current_position_experiment` (Fig. 4): a slow (~1 Hz) PI holds the working
  point and a multisine current is added as a load disturbance; records ``i``, ``x``;
- :func:`position_pressure_experiment` (Fig. 6): the real position controller
  (``position_step`` with :func:`bbw.core.simulation.kernel_config`'s coefficients) tracks
  a multisine reference around the working point; records ``x_ref``, ``x``, ``p``.

The experimenter knows what the controller knows: the model (``controller.model``) and
the measurements. Each run starts with the piston at rest, retracted, and approaches
its working point in :data:`APPROACH_S`; the hold loop is designed on the model's map
and the model's equilibrium current is its feed-forward, so a plant unlike the model
costs settling (absorbed by the settling periods that are dropped), not a wrong
working point. The plant (``plant``) is only simulated.

The multisines excite odd multiples of ``1/period_s`` with Schroeder phases: the
quadratic map folds products of odd lines onto even ones, away from the estimate.
:func:`ramp_experiment` is Fig. 2's current ramp through
:func:`bbw.core.simulation.simulate`. All are pure functions of the parameters and the
seed (sensor noise from the plant's ``position_noise_mm`` and ``pressure_noise_bar``);
no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from bbw.core.kernel import _plant_substeps
from bbw.core.kernel_state import S_I, S_P, S_X, S_XH, STATE_SIZE, KernelConfig
from bbw.core.params import Params, PlantParams
from bbw.core.position_loop import POSITION_DT_S, position_step
from bbw.core.pressure_map import map_slope_pa_per_m, static_pressure_pa
from bbw.core.simulation import PRESSURE_RATE_HZ, Inputs, kernel_config, simulate

__all__ = [
    "APPROACH_S",
    "DEFAULT_WORKING_POINTS_MM",
    "EXPERIMENT_RATE_HZ",
    "ExperimentRecord",
    "current_position_experiment",
    "equilibrium_current_a",
    "multisine",
    "position_pressure_experiment",
    "ramp_experiment",
]

#: Sample rate of both experiments (the position-loop rate), Hz.
EXPERIMENT_RATE_HZ = 1.0 / POSITION_DT_S
#: Working points of the default experiments, mm: 1, 1.75 and 2.5 mm past the 2 mm
#: dead zone (4, 9.6 and 17.5 bar, map slopes 6, 9 and 12 bar/mm at the default map).
DEFAULT_WORKING_POINTS_MM = (3.0, 3.75, 4.5)
#: Time a run takes to bring the piston from rest to its working point, s.
APPROACH_S = 0.5


@dataclass(frozen=True)
class ExperimentRecord:
    """One identification run around one working point, sampled at ``fs_hz``.

    Attributes
    ----------
    kind : str
        ``"current-position"`` (input ``i_a``, output ``x_mm``) or
        ``"position-pressure"`` (input ``x_ref_mm``, output ``p_bar``).
    working_point_mm : float
        Position the run is held around, mm.
    fs_hz : float
        Sample rate, Hz.
    period_s : float
        Period of the multisine, s; the records hold whole periods (the settling periods
        are dropped), so a Welch segment of one period sees no leakage.
    lines_hz : ndarray
        Excited frequencies, Hz.
    t_s, i_a, x_ref_mm, x_mm, p_bar : ndarray
        Time from the first kept sample (s), measured current (A), position reference
        (mm; the working point in the current-position run), measured position (mm) and
        measured pressure (bar).
    """

    kind: str
    working_point_mm: float
    fs_hz: float
    period_s: float
    lines_hz: np.ndarray
    t_s: np.ndarray
    i_a: np.ndarray
    x_ref_mm: np.ndarray
    x_mm: np.ndarray
    p_bar: np.ndarray

    @property
    def input(self) -> np.ndarray:
        """The experiment's input: ``i_a`` or ``x_ref_mm``."""
        return self.i_a if self.kind == "current-position" else self.x_ref_mm

    @property
    def output(self) -> np.ndarray:
        """The experiment's output: ``x_mm`` or ``p_bar``."""
        return self.x_mm if self.kind == "current-position" else self.p_bar


def multisine(
    lines_hz: np.ndarray, amplitudes: np.ndarray, t_s: np.ndarray
) -> np.ndarray:
    """Sum of cosines at ``lines_hz`` with Schroeder phases (low crest factor).

    Parameters
    ----------
    lines_hz : ndarray
        Frequencies, Hz.
    amplitudes : ndarray
        Amplitude of each line, in the unit of the signal.
    t_s : ndarray
        Sample times, s.
    """
    n = len(lines_hz)
    k = np.arange(1, n + 1)
    phases = -np.pi * k * (k - 1) / n
    return np.asarray(
        np.cos(2 * np.pi * np.outer(t_s, lines_hz) + phases) @ np.asarray(amplitudes, float)
    )


def _odd_lines(period_s: float, f_min_hz: float, f_max_hz: float) -> np.ndarray:
    if not (period_s > 0):
        raise ValueError(f"period_s={period_s} must be positive")
    if not (0 < f_min_hz < f_max_hz < EXPERIMENT_RATE_HZ / 2):
        raise ValueError(
            f"band [{f_min_hz}, {f_max_hz}] Hz must satisfy 0 < f_min < f_max < "
            f"{EXPERIMENT_RATE_HZ / 2:g} Hz"
        )
    f0 = 1.0 / period_s
    m = np.arange(1, int(f_max_hz / f0) + 2, 2)
    lines = m * f0
    lines = lines[(lines >= f_min_hz - 1e-9) & (lines <= f_max_hz + 1e-9)]
    if lines.size < 2:
        raise ValueError(f"band [{f_min_hz}, {f_max_hz}] Hz holds fewer than 2 odd lines")
    return lines


def equilibrium_current_a(plant: Params | PlantParams, x_mm: float) -> float:
    """Current that holds ``plant`` (a tree's ``plant``, or a model) at rest at ``x_mm``:
    ``(K_spring x + A p(x)) / Q``."""
    plant = plant.plant if isinstance(plant, Params) else plant
    x = x_mm * 1e-3
    p = static_pressure_pa(x - plant.x_dz_mm * 1e-3, plant.a_bar_per_mm2 * 1e11,
                           plant.b_bar_per_mm * 1e8)
    force = plant.spring_n_per_m * x + plant.master_cylinder_area_m2 * p
    return force / plant.force_per_amp_n_per_a


def _check_working_points(model: PlantParams, working_points_mm: Sequence[float]) -> None:
    """Against the model: the experimenter cannot check against the plant."""
    plant = model
    if len(working_points_mm) == 0:
        raise ValueError("working_points_mm is empty")
    for x in working_points_mm:
        if not (plant.x_dz_mm < x < plant.stroke_mm):
            raise ValueError(
                f"working point {x} mm must lie in the operative zone "
                f"({plant.x_dz_mm:g}, {plant.stroke_mm:g}) mm"
            )
        i0 = equilibrium_current_a(model, x)
        if not (abs(i0) < plant.current_limit_a):
            raise ValueError(
                f"working point {x} mm needs {i0:.3g} A, beyond the {plant.current_limit_a:g} A "
                "current limit"
            )


def _rest_state(params: Params, x_mm: float) -> np.ndarray:
    plant = params.plant
    state = np.zeros(STATE_SIZE)
    x = x_mm * 1e-3
    state[S_X] = x
    state[S_XH] = x
    state[S_I] = equilibrium_current_a(params, x_mm)
    state[S_P] = static_pressure_pa(
        x - plant.x_dz_mm * 1e-3, plant.a_bar_per_mm2 * 1e11, plant.b_bar_per_mm * 1e8
    )
    return state


@njit(cache=True)
def _run_current_position(
    state: np.ndarray,
    cfg: KernelConfig,
    a_pa_per_m2: float,
    b_pa_per_m: float,
    x_hold_m: np.ndarray,
    i_hold_a: np.ndarray,
    kp_a_per_m: float,
    ki_a_per_m_s: float,
    excitation_a: np.ndarray,
    noise_x_m: np.ndarray,
    out: np.ndarray,
) -> None:
    """Hold ``x_hold_m[k]`` with a slow PI plus ``i_hold_a[k]``; add ``excitation_a``
    (1 kHz).

    ``out[k] = (i, x_measured, p)`` at the start of tick k (A, m, Pa).
    """
    integ = 0.0
    dt = 1e-3
    for k in range(excitation_a.shape[0]):
        x_meas = state[S_X] + noise_x_m[k]
        err = x_hold_m[k] - x_meas
        integ += ki_a_per_m_s * err * dt
        i_ref = i_hold_a[k] + kp_a_per_m * err + integ + excitation_a[k]
        out[k, 0] = state[S_I]
        out[k, 1] = x_meas
        out[k, 2] = state[S_P]
        _plant_substeps(state, cfg, i_ref, cfg.current_limit_a, a_pa_per_m2, b_pa_per_m)


@njit(cache=True)
def _run_position_pressure(
    state: np.ndarray,
    cfg: KernelConfig,
    coef: np.ndarray,
    mem: np.ndarray,
    a_pa_per_m2: float,
    b_pa_per_m: float,
    x_ref_m: np.ndarray,
    noise_x_m: np.ndarray,
    out: np.ndarray,
) -> None:
    """Track ``x_ref_m`` with the position controller (1 kHz).

    ``out[k] = (i, x_measured, p)`` at the start of tick k (A, m, Pa).
    """
    for k in range(x_ref_m.shape[0]):
        x_meas = state[S_X] + noise_x_m[k]
        out[k, 0] = state[S_I]
        out[k, 1] = x_meas
        out[k, 2] = state[S_P]
        i_ref = position_step(coef, mem, x_ref_m[k] - x_meas, 0.0, cfg.m_current_limit_a)
        _plant_substeps(state, cfg, i_ref, cfg.current_limit_a, a_pa_per_m2, b_pa_per_m)


def _approach_m(x_mm: float, n: int) -> np.ndarray:
    """The working point approached from rest: a raised cosine over :data:`APPROACH_S`,
    then held (m, one value per 1 kHz tick)."""
    t = np.arange(n) / EXPERIMENT_RATE_HZ
    shape = 0.5 * (1 - np.cos(np.pi * np.minimum(t / APPROACH_S, 1.0)))
    return x_mm * 1e-3 * shape


def _record(
    kind: str, x_mm: float, lines: np.ndarray, period_s: float, raw: np.ndarray,
    x_ref_m: np.ndarray, keep: slice, noise_p_pa: np.ndarray,
) -> ExperimentRecord:
    n = raw[keep].shape[0]
    return ExperimentRecord(
        kind=kind,
        working_point_mm=float(x_mm),
        fs_hz=EXPERIMENT_RATE_HZ,
        period_s=float(period_s),
        lines_hz=lines,
        t_s=np.arange(n) / EXPERIMENT_RATE_HZ,
        i_a=raw[keep, 0].copy(),
        x_ref_mm=x_ref_m[keep] * 1e3,
        x_mm=raw[keep, 1] * 1e3,
        p_bar=(raw[keep, 2] + noise_p_pa[keep]) * 1e-5,
    )


def current_position_experiment(
    params: Params | None = None,
    *,
    working_points_mm: Sequence[float] = DEFAULT_WORKING_POINTS_MM,
    seed: int = 0,
    period_s: float = 1.0,
    periods: int = 12,
    settle_periods: int = 2,
    f_min_hz: float = 1.0,
    f_max_hz: float = 200.0,
    low_band_hz: float = 10.0,
    line_amplitude_a: float = 0.08,
    low_band_amplitude_a: float = 0.3,
    hold_bandwidth_hz: float = 1.0,
) -> list[ExperimentRecord]:
    """Current -> position runs at each working point (Fig. 4), one record each.

    The paper injects 10-200 Hz (``line_amplitude_a`` per line, A); lines from ``f_min_hz``
    to ``low_band_hz`` are added, at ``low_band_amplitude_a`` so that the stroke there
    (~0.2 mm) dwarfs the play, to measure the spread below 10 Hz rather than extrapolate
    it. The hold loop is a PI with a ~``hold_bandwidth_hz`` crossover on the working
    point's static stiffness; being in the loop at the low lines does not bias
    ``T_yx / T_xx``, since ``i`` is the current actually applied. ``periods`` whole
    periods of ``period_s`` are kept after ``settle_periods``; ``seed`` seeds the noise.
    """
    params = params or Params()
    model = params.controller.model
    _check_working_points(model, working_points_mm)
    if not (periods >= 1 and settle_periods >= 0):
        raise ValueError(f"periods={periods} must be >= 1 and settle_periods={settle_periods} >= 0")
    if not (hold_bandwidth_hz > 0):
        raise ValueError(f"hold_bandwidth_hz={hold_bandwidth_hz} must be positive")
    cfg, _ = kernel_config(params)
    plant = params.plant
    a_si, b_si = plant.a_bar_per_mm2 * 1e11, plant.b_bar_per_mm * 1e8
    lines = _odd_lines(period_s, f_min_hz, f_max_hz)
    amps = np.where(lines < low_band_hz, low_band_amplitude_a, line_amplitude_a)
    n_per = int(round(period_s * EXPERIMENT_RATE_HZ))
    n = n_per * (periods + settle_periods)
    t = np.arange(n) / EXPERIMENT_RATE_HZ
    excitation = multisine(lines, amps, t)
    rng = np.random.default_rng(seed)
    records = []
    for x_mm in working_points_mm:
        noise_x = rng.standard_normal(n) * plant.position_noise_mm * 1e-3
        noise_p = rng.standard_normal(n) * plant.pressure_noise_bar * 1e5
        d = (x_mm - model.x_dz_mm) * 1e-3
        stiffness = model.spring_n_per_m + model.master_cylinder_area_m2 * map_slope_pa_per_m(
            d, model.a_bar_per_mm2 * 1e11, model.b_bar_per_mm * 1e8
        )
        # I action crossing 1 at hold_bandwidth_hz on the model's static gain
        # Q / stiffness; a little P adds damping below the mechanical resonance
        ki = 2 * math.pi * hold_bandwidth_hz * stiffness / model.force_per_amp_n_per_a
        kp = 0.25 * stiffness / model.force_per_amp_n_per_a
        x_hold = _approach_m(x_mm, n)
        i_hold = np.array([equilibrium_current_a(model, 1e3 * x) for x in x_hold])
        raw = np.empty((n, 3))
        _run_current_position(np.zeros(STATE_SIZE), cfg, a_si, b_si, x_hold, i_hold, kp, ki,
                              excitation, noise_x, raw)
        keep = slice(settle_periods * n_per, n)
        records.append(
            _record("current-position", x_mm, lines, period_s, raw, x_hold, keep, noise_p)
        )
    return records


def position_pressure_experiment(
    params: Params | None = None,
    *,
    working_points_mm: Sequence[float] = DEFAULT_WORKING_POINTS_MM,
    seed: int = 0,
    period_s: float = 1.0,
    periods: int = 12,
    settle_periods: int = 2,
    f_min_hz: float = 1.0,
    f_max_hz: float = 40.0,
    amplitude_rms_mm: float = 0.15,
    corner_hz: float = 10.0,
) -> list[ExperimentRecord]:
    """Reference-position -> pressure runs at each working point (Fig. 6).

    The position loop is the controller's (designed on ``controller.model``), without
    current feed-forward (the paper's loop); its reference is the working point plus a
    multisine of ``amplitude_rms_mm`` RMS whose lines fall as
    ``1 / (1 + (f / corner_hz)^2)``: the current the loop needs grows as ``f^2``, and a
    flat spectrum to 40 Hz hits the 10 A limit long before the stroke dwarfs the play.
    Other arguments as in :func:`current_position_experiment`.
    """
    params = params or Params()
    _check_working_points(params.controller.model, working_points_mm)
    if not (periods >= 1 and settle_periods >= 0):
        raise ValueError(f"periods={periods} must be >= 1 and settle_periods={settle_periods} >= 0")
    if not (amplitude_rms_mm > 0):
        raise ValueError(f"amplitude_rms_mm={amplitude_rms_mm} must be positive")
    cfg, coef = kernel_config(params)
    plant = params.plant
    a_si, b_si = plant.a_bar_per_mm2 * 1e11, plant.b_bar_per_mm * 1e8
    lines = _odd_lines(period_s, f_min_hz, f_max_hz)
    shape = 1.0 / (1.0 + (lines / corner_hz) ** 2)
    amps = amplitude_rms_mm * 1e-3 * shape / math.sqrt(0.5 * np.sum(shape**2))
    n_per = int(round(period_s * EXPERIMENT_RATE_HZ))
    n = n_per * (periods + settle_periods)
    t = np.arange(n) / EXPERIMENT_RATE_HZ
    wave = multisine(lines, amps, t)
    rng = np.random.default_rng(seed)
    records = []
    for x_mm in working_points_mm:
        noise_x = rng.standard_normal(n) * plant.position_noise_mm * 1e-3
        noise_p = rng.standard_normal(n) * plant.pressure_noise_bar * 1e5
        x_ref = _approach_m(x_mm, n) + wave
        raw = np.empty((n, 3))
        _run_position_pressure(np.zeros(STATE_SIZE), cfg, coef, np.zeros(6), a_si, b_si, x_ref,
                               noise_x, raw)
        keep = slice(settle_periods * n_per, n)
        records.append(
            _record("position-pressure", x_mm, lines, period_s, raw, x_ref, keep, noise_p)
        )
    return records


def ramp_experiment(
    params: Params | None = None, *, peak_a: float | None = None, duration_s: float = 60.0
) -> dict[str, np.ndarray]:
    """The quasi-static current ramp of Fig. 2 in open loop: ``0 -> peak -> 0`` A over
    ``duration_s`` (the ``ramp`` scenario), through :func:`bbw.core.simulation.simulate`.

    Returns the telemetry columns ``t_s, x_mm, p_bar, i_a`` at 200 Hz (with the plant's
    sensor noise, seeded by ``scenario.seed``). ``peak_a`` defaults to the smaller of
    10 A and the model's current limit (the drive's rating: a weaker drive saturates,
    which the fit sees).
    """
    params = params or Params()
    rated = params.controller.model.current_limit_a  # the drive's rating, a priori
    peak = min(10.0, rated) if peak_a is None else float(peak_a)
    if not (0 < peak <= rated):
        raise ValueError(f"peak_a={peak} must lie in (0, {rated:g}] A (the model's current limit)")
    if not (duration_s > 0):
        raise ValueError(f"duration_s={duration_s} must be positive")
    t = np.arange(int(round(duration_s * PRESSURE_RATE_HZ))) / PRESSURE_RATE_HZ
    half = 0.5 * duration_s
    i = peak * (1 - np.abs(t - half) / half)
    tel = simulate(params, Inputs(np.zeros_like(t), i_open_loop_a=i))
    return {name: tel[name].copy() for name in ("t_s", "x_mm", "p_bar", "i_a")}
