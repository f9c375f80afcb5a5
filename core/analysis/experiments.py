"""Experiments on the simulated plant: the paper's identification runs (Section IV)
and the Monte-Carlo cross-check of the stability certificates (Section V).

The two frequency-response experiments are compiled with numba and drive the kernel's
plant (:func:`bbw.core.kernel._plant_substeps`: 10 kHz, current loop, play, hydraulic lag)
from a loop of their own at 1 kHz, recording at 1 kHz:

- :func:`current_position_experiment` (Fig. 4): a slow (~1 Hz) PI holds the working
  point and a multisine current is added as a load disturbance; records ``i``, ``x``;
- :func:`position_pressure_experiment` (Fig. 6): the real position controller
  (``position_step`` with :func:`bbw.core.simulation.kernel_config`'s coefficients) tracks
  a multisine reference around the working point; records ``x_ref``, ``x``, ``p``.

The multisines excite odd multiples of ``1/period_s`` with Schroeder phases: the
quadratic map folds products of odd lines onto even ones, away from the estimate.
:func:`ramp_experiment` is Fig. 2's current ramp and :func:`monte_carlo` runs the
paper's closed loop through :func:`bbw.core.simulation.simulate`. All are pure functions of
the parameters and the seed (sensor noise from the plant's ``position_noise_mm`` and
``pressure_noise_bar``); no I/O.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from bbw.core.kernel import S_I, S_P, S_X, S_XH, STATE_SIZE, KernelConfig, _plant_substeps
from bbw.core.params import Params, PlantParams
from bbw.core.position_loop import POSITION_DT_S, position_step
from bbw.core.pressure_map import map_slope_pa_per_m, static_pressure_pa
from bbw.core.simulation import kernel_config

__all__ = [
    "DEFAULT_WORKING_POINTS_MM",
    "EXPERIMENT_RATE_HZ",
    "ExperimentRecord",
    "MonteCarloResult",
    "MonteCarloRun",
    "current_position_experiment",
    "equilibrium_current_a",
    "monte_carlo",
    "multisine",
    "position_pressure_experiment",
    "ramp_experiment",
    "step_reference_bar",
]

#: Sample rate of both experiments (the position-loop rate), Hz.
EXPERIMENT_RATE_HZ = 1.0 / POSITION_DT_S
#: Working points of the default experiments, mm: 1, 1.75 and 2.5 mm past the 2 mm
#: dead zone (4, 9.6 and 17.5 bar, map slopes 6, 9 and 12 bar/mm at the default map).
DEFAULT_WORKING_POINTS_MM = (3.0, 3.75, 4.5)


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
    return np.cos(2 * np.pi * np.outer(t_s, lines_hz) + phases) @ np.asarray(amplitudes, float)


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


def equilibrium_current_a(params: Params, x_mm: float) -> float:
    """Current that holds the plant at rest at ``x_mm``: ``(K_spring x + A p(x)) / Q``."""
    plant = params.plant
    x = x_mm * 1e-3
    p = static_pressure_pa(x - plant.x_dz_mm * 1e-3, plant.a_bar_per_mm2 * 1e11,
                           plant.b_bar_per_mm * 1e8)
    force = plant.spring_n_per_m * x + plant.master_cylinder_area_m2 * p
    return force / plant.force_per_amp_n_per_a


def _check_working_points(params: Params, working_points_mm: Sequence[float]) -> None:
    plant = params.plant
    if len(working_points_mm) == 0:
        raise ValueError("working_points_mm is empty")
    for x in working_points_mm:
        if not (plant.x_dz_mm < x < plant.stroke_mm):
            raise ValueError(
                f"working point {x} mm must lie in the operative zone "
                f"({plant.x_dz_mm:g}, {plant.stroke_mm:g}) mm"
            )
        i0 = equilibrium_current_a(params, x)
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
    x_hold_m: float,
    i_hold_a: float,
    kp_a_per_m: float,
    ki_a_per_m_s: float,
    excitation_a: np.ndarray,
    noise_x_m: np.ndarray,
    out: np.ndarray,
) -> None:
    """Hold ``x_hold_m`` with a slow PI plus ``i_hold_a``; add ``excitation_a`` (1 kHz).

    ``out[k] = (i, x_measured, p)`` at the start of tick k (A, m, Pa).
    """
    integ = 0.0
    dt = 1e-3
    for k in range(excitation_a.shape[0]):
        x_meas = state[S_X] + noise_x_m[k]
        err = x_hold_m - x_meas
        integ += ki_a_per_m_s * err * dt
        i_ref = i_hold_a + kp_a_per_m * err + integ + excitation_a[k]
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
    _check_working_points(params, working_points_mm)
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
        d = x_mm * 1e-3 - plant.x_dz_mm * 1e-3
        stiffness = plant.spring_n_per_m + plant.master_cylinder_area_m2 * map_slope_pa_per_m(
            d, a_si, b_si
        )
        # I action crossing 1 at hold_bandwidth_hz on the static gain Q / stiffness; a
        # little P adds damping below the mechanical resonance
        ki = 2 * math.pi * hold_bandwidth_hz * stiffness / plant.force_per_amp_n_per_a
        kp = 0.25 * stiffness / plant.force_per_amp_n_per_a
        state = _rest_state(params, x_mm)
        raw = np.empty((n, 3))
        _run_current_position(
            state, cfg, a_si, b_si, x_mm * 1e-3, state[S_I], kp, ki, excitation, noise_x, raw
        )
        keep = slice(settle_periods * n_per, n)
        records.append(
            _record("current-position", x_mm, lines, period_s, raw, np.full(n, x_mm * 1e-3),
                    keep, noise_p)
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
    _check_working_points(params, working_points_mm)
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
        state = _rest_state(params, x_mm)
        mem = np.zeros(6)
        mem[3] = state[S_I]  # the integrator holds the equilibrium current
        x_ref = x_mm * 1e-3 + wave
        raw = np.empty((n, 3))
        _run_position_pressure(state, cfg, coef, mem, a_si, b_si, x_ref, noise_x, raw)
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
    10 A and the current limit.
    """
    from bbw.core.simulation import PRESSURE_RATE_HZ, Inputs, simulate

    params = params or Params()
    peak = min(10.0, params.plant.current_limit_a) if peak_a is None else float(peak_a)
    if not (0 < peak <= params.plant.current_limit_a):
        raise ValueError(
            f"peak_a={peak} must lie in (0, {params.plant.current_limit_a:g}] A (the current limit)"
        )
    if not (duration_s > 0):
        raise ValueError(f"duration_s={duration_s} must be positive")
    t = np.arange(int(round(duration_s * PRESSURE_RATE_HZ))) / PRESSURE_RATE_HZ
    half = 0.5 * duration_s
    i = peak * (1 - np.abs(t - half) / half)
    tel = simulate(params, Inputs(np.zeros_like(t), i_open_loop_a=i))
    return {name: tel[name].copy() for name in ("t_s", "x_mm", "p_bar", "i_a")}


# --- Monte-Carlo cross-check of the stability certificates -------------------------------

_STEPS = ((0.2, 1.2, 0.0, 10.0), (1.2, 2.2, 10.0, 5.0), (2.2, 3.2, 5.0, 10.0))


def step_reference_bar(*, hold_s: float = 0.0) -> np.ndarray:
    """The Fig. 13 test at 200 Hz (the ``step`` scenario: 0 -> 10 bar at 0.2 s, -> 5 at
    1.2 s, -> 10 at 2.2 s, end at 3.2 s), then ``hold_s`` more at 10 bar."""
    t = np.arange(int(round((3.2 + hold_s) * 200))) / 200
    return np.where(t < 0.2, 0.0, np.where(t < 1.2, 10.0, np.where(t < 2.2, 5.0, 10.0)))


@dataclass(frozen=True)
class MonteCarloRun:
    """One run of the paper's loop. ``k3 = T_i* / T_i`` of this run's plant; ``stable``
    is ``bounded`` (finite, below the bound) and ``settled`` at the end of the final
    hold; stable but not ``settled_in_steps`` means it converges slowly."""

    k1: float
    k2: float
    k3: float
    lag_s: float
    damping_n_s_per_m: float
    hysteresis_mm: float
    inside_certified: bool
    bounded: bool
    settled: bool
    settled_in_steps: bool
    overshoot_pct: float
    max_p_bar: float
    final_error_bar: float

    @property
    def stable(self) -> bool:
        return self.bounded and self.settled

    def as_dict(self) -> dict[str, object]:
        return {**dataclasses.asdict(self), "stable": self.stable}


@dataclass(frozen=True)
class MonteCarloResult:
    """Summary of :func:`monte_carlo`: fractions over all runs, over the ``n_inside``
    runs with every factor inside ``certified_sector``, the worst overshoot of the
    0 -> 10 and 5 -> 10 bar steps, and ``diverged_inside``: runs inside the certified
    sector that did not stay stable (there must be none; ``consistent`` says so)."""

    n_runs: int
    sector: tuple[float, float]
    certified_sector: tuple[float, float] | None
    fraction_bounded: float
    fraction_stable: float
    fraction_settled_in_steps: float
    n_inside: int
    fraction_stable_inside: float
    worst_overshoot_pct: float
    worst_overshoot_inside_pct: float
    diverged_inside: tuple[MonteCarloRun, ...]
    runs: tuple[MonteCarloRun, ...]

    @property
    def consistent(self) -> bool:
        return not self.diverged_inside

    @property
    def message(self) -> str:
        if self.certified_sector is None:
            return "no certified sector to compare with"
        sec = f"[{self.certified_sector[0]:.3g}, {self.certified_sector[1]:.3g}]"
        if self.consistent:
            return f"no run inside the certified sector {sec} diverged ({self.n_inside} inside)"
        return (f"{len(self.diverged_inside)} of {self.n_inside} runs inside the certified "
                f"sector {sec} DIVERGED: simulation contradicts the certificate")

    def as_dict(self, *, runs: bool = False) -> dict[str, object]:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
               if f.name not in ("runs", "diverged_inside")}
        out.update(sector=list(self.sector), consistent=self.consistent, message=self.message,
                   certified_sector=None if self.certified_sector is None
                   else list(self.certified_sector),
                   diverged_inside=[r.as_dict() for r in self.diverged_inside],
                   diverged=[r.as_dict() for r in self.runs if not r.stable])
        if runs:
            out["runs"] = [r.as_dict() for r in self.runs]
        return out


def _mc_draws(n_random: int, sector: tuple[float, float], cert: tuple[float, float] | None,
              rng: np.random.Generator, grid: bool, spreads: tuple, plant: PlantParams) -> list:
    lag_spread, damping_spread, hysteresis_mm = spreads
    nominal = (plant.pressure_lag_s, plant.damping_n_s_per_m, plant.hysteresis_mm)
    pts: list[tuple[float, ...]] = []
    if grid:
        lo, hi = sector
        mid = math.sqrt(lo * hi)
        pts = [(k1, k2, k3) for k1 in (lo, hi, mid) for k2 in (lo, hi, mid) for k3 in (lo, hi, mid)]
        pts.sort(key=lambda k: -sum(v != mid for v in k))  # corners first
        if cert is not None:
            pts += [(a, b, c) for a in cert for b in cert for c in cert]
    draws = [(*k, *nominal) for k in pts]
    for n in range(n_random):
        lo, hi = cert if (cert is not None and n % 2 == 0) else sector  # half inside
        ks = np.exp(rng.uniform(math.log(lo), math.log(hi), 3))
        lag = plant.pressure_lag_s * math.exp(rng.uniform(*np.log(lag_spread)))
        damp = plant.damping_n_s_per_m * math.exp(rng.uniform(*np.log(damping_spread)))
        draws.append((*ks, lag, damp, rng.uniform(*hysteresis_mm)))
    return draws


def _within(p: np.ndarray, t: np.ndarray, t_end: float, target: float, window: float,
            tol_bar: float, tol_pct: float) -> tuple[bool, float]:
    err = float(np.max(np.abs(p[(t >= t_end - window) & (t < t_end)] - target)))
    return err <= max(tol_bar, tol_pct / 100 * target), err


def monte_carlo(
    params: Params | None = None,
    *,
    n_runs: int = 40,
    sector: Sequence[float] = (0.25, 4.0),
    certified_sector: Sequence[float] | None = None,
    grid: bool = True,
    seed: int = 0,
    lag_spread: tuple[float, float] = (0.8, 1.25),
    damping_spread: tuple[float, float] = (0.8, 1.25),
    hysteresis_mm: tuple[float, float] = (0.0, 0.02),
    hold_s: float = 1.0,
    bound_bar: float | None = None,
    settle_window_s: float = 0.2,
    settle_tolerance_bar: float = 0.3,
    settle_tolerance_pct: float = 3.0,
) -> MonteCarloResult:
    """Simulate the paper's loop over the mismatch grid: the Monte-Carlo cross-check of
    :mod:`bbw.core.analysis.stability`.

    With ``grid``, first the 27 points of ``{lo, sqrt(lo hi), hi}^3`` and the 8 corners
    of ``certified_sector`` at the nominal plant; then ``n_runs`` draws of ``k1, k2, k3``
    (log-uniform in ``sector``, every other one in ``certified_sector``) with the plant's
    ``T_i`` and ``K_damp`` times log-uniform factors in ``lag_spread``/``damping_spread``
    and its play uniform in ``hysteresis_mm``. Each run: ``controller.preset = paper``,
    estimator off, ``a* = k1 a``, ``b* = k2 b``, ``T_i* = k3 T_i`` in ``controller.model``,
    on the ``step`` test plus ``hold_s`` at 10 bar. The current limit bounds this
    plant's pressure, so instability shows as a sustained oscillation, not a blow-up: a
    run is stable if bounded (below ``bound_bar``, default twice the largest reference)
    and, in the last ``settle_window_s`` of the hold, within
    ``max(settle_tolerance_bar, settle_tolerance_pct % of 10 bar)``.
    """
    from bbw.core.analysis.stability import StabilityError, check_sector
    from bbw.core.metrics import step_metrics
    from bbw.core.params import with_overrides
    from bbw.core.simulation import Inputs, simulate

    params = params or Params()
    sec = check_sector(sector)
    cert = check_sector(certified_sector) if certified_sector is not None else None
    if not (n_runs >= 0) or (not grid and n_runs == 0):
        raise StabilityError(f"n_runs={n_runs} must be >= 0, and > 0 without the grid")
    if not (hold_s >= settle_window_s):
        raise StabilityError(f"hold_s={hold_s} must be at least settle_window_s={settle_window_s}")
    p_ref = step_reference_bar(hold_s=hold_s)
    bound = 2.0 * float(p_ref.max()) if bound_bar is None else float(bound_bar)
    t = np.arange(len(p_ref)) / 200
    tol = (settle_window_s, settle_tolerance_bar, settle_tolerance_pct)
    plant = params.plant
    base = with_overrides(params, {"controller.preset": "paper", "estimator.enabled": False})
    draws = _mc_draws(n_runs, sec, cert, np.random.default_rng(seed), grid,
                      (lag_spread, damping_spread, hysteresis_mm), plant)
    runs = []
    for k1, k2, k3, lag, damp, hyst in draws:
        p = simulate(with_overrides(base, {
            "plant.pressure_lag_s": lag, "plant.damping_n_s_per_m": damp,
            "plant.hysteresis_mm": hyst, "controller.model.pressure_lag_s": k3 * lag,
            "controller.model.a_bar_per_mm2": k1 * plant.a_bar_per_mm2,
            "controller.model.b_bar_per_mm": k2 * plant.b_bar_per_mm,
        }), Inputs(p_ref))["p_bar"]
        max_p = float(np.max(p)) if np.all(np.isfinite(p)) else float("inf")
        bounded = max_p <= bound
        settled, err = _within(p, t, len(p) / 200, 10.0, *tol) if bounded else (False, math.inf)
        in_steps, overshoot = bounded, 0.0 if bounded else math.inf
        for t0, t1, p0, p1 in _STEPS if bounded else ():
            in_steps &= _within(p, t, t1, p1, *tol)[0]
            if p1 > p0:
                m = step_metrics(t, p, t_step_s=t0, t_end_s=t1, p0_bar=p0, p1_bar=p1)
                overshoot = max(overshoot, m.overshoot_pct)
        inside = cert is not None and all(cert[0] <= k <= cert[1] for k in (k1, k2, k3))
        runs.append(MonteCarloRun(
            k1=float(k1), k2=float(k2), k3=float(k3), lag_s=float(lag),
            damping_n_s_per_m=float(damp), hysteresis_mm=float(hyst), inside_certified=inside,
            bounded=bounded, settled=settled, settled_in_steps=bool(in_steps),
            overshoot_pct=float(overshoot), max_p_bar=max_p, final_error_bar=err))
    inside_runs = [r for r in runs if r.inside_certified]

    def frac(rs: list[MonteCarloRun], attr: str) -> float:
        return sum(getattr(r, attr) for r in rs) / len(rs) if rs else float("nan")

    return MonteCarloResult(
        n_runs=len(runs), sector=sec, certified_sector=cert,
        fraction_bounded=frac(runs, "bounded"), fraction_stable=frac(runs, "stable"),
        fraction_settled_in_steps=frac(runs, "settled_in_steps"), n_inside=len(inside_runs),
        fraction_stable_inside=frac(inside_runs, "stable"),
        worst_overshoot_pct=max(r.overshoot_pct for r in runs),
        worst_overshoot_inside_pct=max((r.overshoot_pct for r in inside_runs),
                                       default=float("nan")),
        diverged_inside=tuple(r for r in inside_runs if not r.stable), runs=tuple(runs))
