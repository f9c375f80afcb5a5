"""The paper's figures from our own runs (``bbw figures``).

Each ``fig*`` function runs what its figure needs (scenarios, the experiments of
:mod:`bbw.core.analysis.experiments`, the loop models of
:mod:`bbw.core.analysis.stability`), draws it on a bare
matplotlib :class:`Figure` (the Agg canvas, no pyplot state) and returns the numbers the
report puts beside the paper's claims; :data:`FIGURES` lists them (``figNN_<name>.png``;
:func:`bbw.sessions.cli.figures.make_figures` writes them).
Runs use the default parameters (the ``tuned`` preset) unless a figure says otherwise.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import control
import numpy as np
from matplotlib.figure import Figure
from scipy import signal

import bbw.core.analysis.experiments as exps
import bbw.core.analysis.identification as ident
import bbw.core.analysis.stability as stab
from bbw.core.analysis.design import design_from_identification
from bbw.core.kernel import S_I
from bbw.core.metrics import step_metrics
from bbw.core.params import Params, with_overrides
from bbw.core.position_loop import design_position_controller, position_step
from bbw.core.simulation import PRESSURE_RATE_HZ, kernel_config
from bbw.sessions.runner import SessionResult, run_reference

if TYPE_CHECKING:
    from bbw.sessions.cli.figures import FigureContext

__all__ = ["DPI", "FIGURES", "FigureSpec"]

_DT = 1.0 / PRESSURE_RATE_HZ
_SIZE = (9.0, 5.6)
#: Resolution of the PNG files, dots per inch.
DPI = 110
_C = {"ref": "#222222", "meas": "#1f77b4", "alt": "#d62728", "ideal": "#2ca02c",
      "aux": "#ff7f0e", "grey": "#888888"}


@dataclass(frozen=True)
class FigureSpec:
    """How to make one figure: ``make(ctx) -> (Figure, numbers)``."""

    id: str
    stem: str
    title: str
    make: Callable[[FigureContext], tuple[Figure, dict[str, Any]]]


def _figure(title: str, size: tuple[float, float] = _SIZE) -> Figure:
    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    fig.suptitle(title, fontsize=12, fontweight="bold")
    return fig


def _grid(*axes: Any) -> None:
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)


def _limits(ax: Any, limit_a: float) -> None:
    for v in (limit_a, -limit_a):
        ax.axhline(v, color=_C["grey"], ls=":", lw=1)


def _inset(ax: Any, xlabel: str, ylabel: str) -> None:
    ax.tick_params(labelsize=6)
    ax.locator_params(nbins=4)
    ax.set_xlabel(xlabel, fontsize=6)
    ax.set_ylabel(ylabel, fontsize=6)
    ax.grid(True, alpha=0.3)


def _event_slice(result: SessionResult, index: int, pad_s: float = 0.05) -> slice:
    e, t = result.events[index], result.telemetry["t_s"]
    return slice(*np.searchsorted(t, [e.t_start_s - pad_s, e.t_end_s + pad_s]))


# --- Fig. 2: quasi-static map -------------------------------------------------------------


def fig02(ctx: FigureContext) -> tuple[Figure, dict[str, Any]]:
    params = ctx.params
    plant = params.plant
    rec = exps.ramp_experiment(params)
    fit = ident.fit_quasi_static_map(rec["x_mm"], rec["p_bar"], rec["i_a"])
    worn_lam = 1.25
    worn = exps.ramp_experiment(with_overrides(params, {
        "plant.a_bar_per_mm2": plant.a_bar_per_mm2 / worn_lam**2,
        "plant.b_bar_per_mm": plant.b_bar_per_mm / worn_lam}))
    fig = _figure("Fig. 2 - Quasi-static map from a current ramp 0 -> 10 -> 0 A (30 s + 30 s)")
    ax, axr = fig.subplots(1, 2, width_ratios=[1.4, 1])
    half = len(rec["t_s"]) // 2
    ax.plot(rec["x_mm"][:half], rec["p_bar"][:half], color=_C["meas"], lw=1.2,
            label="up branch (current rising)")
    ax.plot(rec["x_mm"][half:], rec["p_bar"][half:], color=_C["alt"], lw=1.2,
            label="down branch (current falling)")
    ax.plot(fit.x_avg_mm, fit.levels_p_bar, "o", ms=3.5, color=_C["ref"],
            label="average of the branches")
    xs = np.linspace(fit.x_dz_mm, rec["x_mm"].max(), 200)
    d = xs - fit.x_dz_mm
    ax.plot(xs, fit.a_bar_per_mm2 * d**2 + fit.b_bar_per_mm * d, "--", color=_C["ideal"],
            label=f"eq. (11) fit: x_dz={fit.x_dz_mm:.3f} mm, a={fit.a_bar_per_mm2:.3f}, "
                  f"b={fit.b_bar_per_mm:.3f}")
    ax.plot(worn["x_mm"], worn["p_bar"], color=_C["grey"], lw=1.0,
            label=f"worn pads ({worn_lam:g}x travel past x_dz)")
    ax.axvline(fit.x_dz_mm, color=_C["grey"], ls=":", lw=1)
    ax.text(fit.x_dz_mm - 0.05, 8.0, "<- dead zone", ha="right", fontsize=8, color=_C["grey"])
    ax.text(fit.x_dz_mm + 0.05, 8.0, "operative ->", ha="left", fontsize=8, color=_C["grey"])
    ax.set(xlabel="master-cylinder position x [mm]", ylabel="pressure p [bar]",
           title="map: branches, average and fit")
    ax.legend(fontsize=7.5, loc="upper left")
    ins = ax.inset_axes((0.1, 0.3, 0.34, 0.34))
    for sl, color in ((slice(0, half), _C["meas"]), (slice(half, None), _C["alt"])):
        ins.plot(rec["x_mm"][sl], rec["p_bar"][sl], color=color, lw=1.2)
    x10 = float(np.interp(10.0, fit.levels_p_bar, fit.x_avg_mm))
    ins.set(xlim=(x10 - 0.05, x10 + 0.05), ylim=(9.0, 11.0))
    ins.set_title(f"zoom: hysteresis {fit.hysteresis_width_mm * 1e3:.0f} um wide", fontsize=7)
    _inset(ins, "x [mm]", "p [bar]")
    axr.plot(rec["t_s"], rec["i_a"], color=_C["aux"], label="motor current i")
    axr.set(xlabel="time [s]", ylabel="current i [A]", title="the ramp")
    axp = axr.twinx()
    axp.plot(rec["t_s"], rec["p_bar"], color=_C["meas"], ls="--", label="pressure p (right axis)")
    axp.set_ylabel("pressure p [bar]")
    lines = axr.get_lines() + axp.get_lines()
    axr.legend(lines, [ln.get_label() for ln in lines], fontsize=8, loc="lower center")
    _grid(ax, axr)
    truth = {"x_dz_mm": plant.x_dz_mm, "a_bar_per_mm2": plant.a_bar_per_mm2,
             "b_bar_per_mm": plant.b_bar_per_mm, "hysteresis_width_mm": 2 * plant.hysteresis_mm}
    found = {k: float(getattr(fit, k)) for k in truth}
    return fig, {"fit": found, "plant": truth,
                 "error_pct": {k: 100 * (found[k] / v - 1) for k, v in truth.items() if v},
                 "rms_residual_bar": fit.rms_residual_bar}


# --- Figs. 4 and 6: frequency responses ---------------------------------------------------


def _frfs(records: list[exps.ExperimentRecord], inp: str, out: str, unit: str,
          f_max_hz: float) -> list[ident.WorkingPointFrf]:
    return [ident.WorkingPointFrf(r.working_point_mm, ident.estimate_frf(
        getattr(r, inp), getattr(r, out), fs_hz=r.fs_hz, f_min_hz=0.5, f_max_hz=f_max_hz,
        segment_s=r.period_s, lines_hz=r.lines_hz, periodic=True), unit) for r in records]


def _bode(fig: Figure, frfs: list[ident.WorkingPointFrf], models: list[np.ndarray],
          unit: str, model_label: str) -> tuple[Any, Any]:
    axm, axp = fig.subplots(2, 1, sharex=True)
    colors = (_C["meas"], _C["alt"], _C["ideal"], _C["aux"])
    for r, m, color in zip(frfs, models, colors, strict=False):
        axm.semilogx(r.f_hz, r.response.magnitude_db, "o-", ms=2.5, lw=1, color=color,
                     label=f"measured at x = {r.working_point_mm:g} mm")
        axm.semilogx(r.f_hz, 20 * np.log10(np.abs(m)), "--", lw=1, color=color)
        axp.semilogx(r.f_hz, r.response.phase_deg, "o-", ms=2.5, lw=1, color=color)
        axp.semilogx(r.f_hz, np.degrees(np.unwrap(np.angle(m))), "--", lw=1, color=color)
    axm.plot([], [], "--", color=_C["grey"], label=model_label)
    axm.set_ylabel(f"magnitude [dB re 1 {unit}]")
    axp.set(xlabel="frequency [Hz]", ylabel="phase [deg]")
    axm.legend(fontsize=8)
    _grid(axm, axp)
    return axm, axp


def fig04(ctx: FigureContext) -> tuple[Figure, dict[str, Any]]:
    plant = ctx.params.plant
    frfs = _frfs(exps.current_position_experiment(ctx.params), "i_a", "x_mm", "mm/A", 200.0)
    model = ctx.params.controller.model  # the fit knows the model, not the plant
    fit = ident.fit_damping(frfs, model)
    models = [1e3 * ident.position_response_model(r.f_hz, model, damping_n_s_per_m=(
        fit.damping_n_s_per_m), slope_bar_per_mm=s, lag_s=fit.lag_s, mass_kg=fit.mass_kg)
        for r, s in zip(frfs, fit.slope_bar_per_mm, strict=True)]
    hi, f_hi = ident.frf_spread_db(frfs, 15.0, 100.0)
    lo, f_lo = ident.frf_spread_db(frfs, 0.5, 5.0)
    fig = _figure("Fig. 4 - Identified current -> position responses at three working points")
    axm, axp = _bode(fig, frfs, models, "mm/A",
                     f"gray-box eq. (4) fit, K_damp = {fit.damping_n_s_per_m:.0f} N s/m")
    axm.axvspan(15, 100, color=_C["ideal"], alpha=0.08)
    axm.text(38, axm.get_ylim()[1] - 4, f"15-100 Hz: spread {hi:.2f} dB", ha="center",
             fontsize=8)
    axm.text(1.6, axm.get_ylim()[0] + 4, f"< 5 Hz: spread {lo:.1f} dB", fontsize=8)
    axm.set_title("G = T_yx / T_xx, eq. (10): 1 Hz hold loop, multisine current as load "
                  "disturbance; the responses converge above ~10 Hz, eq. (6)", fontsize=9)
    return fig, {"spread_15_100_hz_db": hi, "spread_15_100_hz_at_hz": f_hi,
                 "spread_below_5_hz_db": lo, "spread_below_5_hz_at_hz": f_lo,
                 "damping_fit_n_s_per_m": fit.damping_n_s_per_m,
                 "damping_plant_n_s_per_m": plant.damping_n_s_per_m,
                 "damping_error_pct": 100 * (fit.damping_n_s_per_m / plant.damping_n_s_per_m - 1),
                 "working_points_mm": [r.working_point_mm for r in frfs]}


def fig06(ctx: FigureContext) -> tuple[Figure, dict[str, Any]]:
    plant = ctx.params.plant
    recs = exps.position_pressure_experiment(ctx.params)
    frfs = _frfs(recs, "x_ref_mm", "p_bar", "bar/mm", 40.0)
    fit = ident.fit_hammerstein(frfs)
    hydraulic = ident.fit_hammerstein(_frfs(recs, "x_mm", "p_bar", "bar/mm", 40.0))
    models = [k / (fit.lag_s * 2j * np.pi * r.f_hz + 1.0)
              for r, k in zip(frfs, fit.slope_bar_per_mm, strict=True)]
    fig = _figure("Fig. 6 - Identified reference-position -> pressure responses and the "
                  "Hammerstein fit")
    axm, axp = _bode(fig, frfs, models, "bar/mm",
                     f"Hammerstein: map slope x 1/(T_i s + 1), T_i = {1e3 * fit.lag_s:.2f} ms "
                     "(fit 1-20 Hz)")
    for ax in (axm, axp):
        ax.axvline(20, color=_C["grey"], ls=":", lw=1)
    axm.text(20.5, axm.get_ylim()[1] - 1.2, "paper: data\nreliable to 20 Hz", fontsize=8,
             va="top")
    axm.set_title("static gain = slope of the map at the working point, the same dynamics "
                  "everywhere;\nfrom x_ref the lag includes the position loop (from the "
                  f"measured x: {1e3 * hydraulic.lag_s:.2f} ms)", fontsize=9)
    slopes = [2 * plant.a_bar_per_mm2 * (x - plant.x_dz_mm) + plant.b_bar_per_mm
              for x in fit.working_points_mm]
    return fig, {"lag_fit_ms": 1e3 * fit.lag_s, "lag_plant_ms": 1e3 * plant.pressure_lag_s,
                 "lag_from_measured_x_ms": 1e3 * hydraulic.lag_s,
                 "slope_from_measured_x_bar_per_mm": list(hydraulic.slope_bar_per_mm),
                 "lag_per_point_ms": [1e3 * v for v in fit.lag_s_per_point],
                 "slope_fit_bar_per_mm": list(fit.slope_bar_per_mm),
                 "slope_plant_bar_per_mm": slopes, "rms_error_db": fit.rms_error_db,
                 "working_points_mm": list(fit.working_points_mm)}


# --- Fig. 5: position-loop steps ----------------------------------------------------------


def _position_levels_run(ctx: FigureContext, levels: Sequence[float], hold_s: float,
                         lead_s: float) -> SessionResult:
    """The tuned preset as a position servo: pressure requests whose map inverse is the
    wanted position target, with the correction and the lead off (estimator off), so
    that the target is ``x_dz + inverse(p_ref)`` of the exact model."""
    plant = ctx.params.plant
    d = np.maximum(np.asarray(levels) - plant.x_dz_mm, 0.0)
    p_levels = plant.a_bar_per_mm2 * d**2 + plant.b_bar_per_mm * d
    n = int(round(hold_s * PRESSURE_RATE_HZ))
    p_ref = np.concatenate([np.zeros(int(round(lead_s * PRESSURE_RATE_HZ)))]
                           + [np.full(n, v) for v in p_levels])
    return run_reference(p_ref, source="fig05", overrides={
        **ctx.overrides, "controller.preset": "tuned", "estimator.enabled": False,
        "controller.correction_bandwidth_hz": 0.5, "controller.lead_time_factor": 0.0})


def _raw_pid_steps(params: Params, x_ref_mm: np.ndarray) -> np.ndarray:
    """The position PID alone on raw reference steps (1 kHz): rows ``(i, x, p)``."""
    (cfg, coef), plant = kernel_config(params), params.plant
    state, mem = exps._rest_state(params, float(x_ref_mm[0])), np.zeros(6)
    mem[3] = state[S_I]  # the integrator holds the equilibrium current
    raw = np.empty((len(x_ref_mm), 3))
    exps._run_position_pressure(state, cfg, coef, mem, plant.a_bar_per_mm2 * 1e11,
                                plant.b_bar_per_mm * 1e8, x_ref_mm * 1e-3,
                                np.zeros(len(x_ref_mm)), raw)
    return raw


def _steps_metrics(t: np.ndarray, x: np.ndarray, levels: Sequence[float], lead_s: float,
                   hold_s: float) -> list[dict[str, float]]:
    out = []
    for k in range(1, len(levels)):
        t0 = lead_s + k * hold_s
        m = step_metrics(t, x, t_step_s=t0, t_end_s=t0 + hold_s, p0_bar=levels[k - 1],
                         p1_bar=levels[k], band_pct=2.0)
        win = (t >= t0) & (t < t0 + hold_s)
        frac = (x[win] - levels[k - 1]) / (levels[k] - levels[k - 1])
        t50 = float(t[win][np.argmax(frac >= 0.5)] - t0) if np.any(frac >= 0.5) else math.nan
        out.append({"from_mm": levels[k - 1], "to_mm": levels[k], "rise_ms": m.rise_ms,
                    "t50_ms": 1e3 * t50, "overshoot_pct": m.overshoot_pct})
    return out


def fig05(ctx: FigureContext) -> tuple[Figure, dict[str, Any]]:
    params = ctx.params
    levels = (2.5, 3.0, 3.5, 4.0, 3.5, 3.0, 2.5)
    hold, lead = 0.2, 0.1
    tuned = _position_levels_run(ctx, levels, hold, lead)
    tel = tuned.telemetry
    fs = exps.EXPERIMENT_RATE_HZ
    t_raw = np.arange(int(round((lead + hold * len(levels)) * fs))) / fs
    idx = np.clip(((t_raw - lead) // hold).astype(int), 0, len(levels) - 1)
    target = np.where(t_raw < lead, levels[0], np.asarray(levels)[idx])
    raw = _raw_pid_steps(params, target)
    m_tuned = _steps_metrics(tel["t_s"], tel["x_mm"], levels, lead, hold)
    m_raw = _steps_metrics(t_raw, raw[:, 1] * 1e3, levels, lead, hold)
    design = design_from_identification(
        params.plant, working_points_mm=(2.5, 3.25, 4.0),
        position_crossover_hz=params.controller.position_crossover_hz)
    pos = design.position
    fig = _figure("Fig. 5 - Position-loop validation: a series of position-target steps")
    axx, axi = fig.subplots(2, 1, sharex=True, height_ratios=[2, 1])
    axx.plot(t_raw, target, color=_C["ref"], lw=1.2, label="position target (steps)")
    axx.plot(tel["t_s"], tel["x_mm"], color=_C["meas"], lw=1.4,
             label="x: planner + feed-forward + PID (tuned)")
    axx.plot(t_raw, raw[:, 1] * 1e3, color=_C["alt"], lw=1.1,
             label="x: PID alone on the raw step")
    rises = [m["rise_ms"] for m in m_tuned]
    t50 = [m["t50_ms"] for m in m_raw]
    coef_kick = 1e-3 * float(position_step(kernel_config(params)[1], np.zeros(6), 1e-3, 0.0,
                                           1e9))  # first output for a 1 mm step, kA
    axx.set(ylabel="position [mm]")
    axx.set_title(f"PID at 1 kHz: crossover {pos[0].crossover_hz:.0f} Hz, phase margin "
                  f"{min(m.phase_margin_deg for m in pos):.0f} deg. Tuned: 10-90 % rise "
                  f"{min(rises):.0f}-{max(rises):.0f} ms, overshoot <= "
                  f"{max(m['overshoot_pct'] for m in m_tuned):.1f} %.\nPID alone on the raw step: "
                  f"its derivative kick ({coef_kick:.1f} kA per mm) saturates the current; 50 % "
                  f"after {min(t50):.0f}-{max(t50):.0f} ms",
                  fontsize=9)
    axx.legend(fontsize=8, loc="upper right")
    axx.set(xlim=(lead + 0.75 * hold, t_raw[-1]), ylim=(2.35, 4.15))
    axi.plot(tel["t_s"], tel["i_a"], color=_C["meas"], lw=1.1, label="tuned")
    axi.plot(t_raw, raw[:, 0], color=_C["alt"], lw=0.8,
             label="PID alone (its reference clips at +-10 A)")
    _limits(axi, params.plant.current_limit_a)
    axi.set(xlabel="time [s]", ylabel="measured current i [A]")
    axi.legend(fontsize=8, loc="lower right", ncols=2)
    _grid(axx, axi)
    return fig, {"tuned_steps": m_tuned, "pid_alone_steps": m_raw,
                 **{k: [getattr(m, k) for m in pos] for k in (
                     "crossover_hz", "phase_margin_deg", "gain_margin_db", "bandwidth_hz")},
                 "tuned_max_abs_current_a": float(np.max(np.abs(tel["i_a"]))),
                 "pid_alone_max_abs_current_a": float(np.max(np.abs(raw[:, 0])))}


# --- Fig. 10: Nyquist and the circles -----------------------------------------------------


def _circle(lower: float, upper: float) -> tuple[np.ndarray, np.ndarray]:
    c, r = -0.5 * (1 / lower + 1 / upper), 0.5 * (1 / lower - 1 / upper)
    th = np.linspace(0, 2 * np.pi, 300)
    return c + r * np.cos(th), r * np.sin(th)


def _sampled_response(params: Params, slope: float, k3: float, w: np.ndarray) -> np.ndarray:
    ctrl = design_position_controller(params.controller.model,
                                      crossover_hz=params.controller.position_crossover_hz)
    sys = stab.sampled_loop(params.plant, ctrl, slope_bar_per_mm=slope,
                            kp_rad_per_s=2 * math.pi * params.controller.pressure_bandwidth_hz,
                            ti_star_s=k3 * params.plant.pressure_lag_s)
    return np.asarray(control.frequency_response(sys, w).complex).ravel()


def fig10(ctx: FigureContext) -> tuple[Figure, dict[str, Any]]:
    params = ctx.params
    lo, hi = stab.DEFAULT_SECTOR
    kp = 2 * math.pi * params.controller.pressure_bandwidth_hz
    lag = params.plant.pressure_lag_s
    k3s = np.geomspace(lo, hi, 7)
    cont = stab.certificate(params, (lo, hi), mode="continuous")
    samp = stab.certificate(params, (lo, hi), mode="sampled")
    largest, best = stab.largest_certified_sector(params, mode="sampled")
    fig = _figure("Fig. 10 - Circle criterion: Nyquist plots of L for k3 in [0.25, 4] (dotted) "
                  "and the circles of k1, k2", size=(10.0, 5.0))
    axc, axs = fig.subplots(1, 2)
    w = np.logspace(-1, 5, 4000)
    ks = (0.25, 0.5, 1.0, 2.0, 4.0)
    for ax in (axc, axs):
        for k1, k2 in ((k1, k2) for k1 in ks for k2 in ks if k1 != k2):
            ax.plot(*_circle(*stab.sector_bounds(k1, k2)), color=_C["alt"], lw=0.6, alpha=0.35)
        ax.plot(*_circle(1 / hi, 1 / lo), color=_C["alt"], lw=1.6,
                label="circle of k1, k2 in [0.25, 4]")
        ax.axhline(0, color=_C["grey"], lw=0.6)
        ax.axvline(0, color=_C["grey"], lw=0.6)
        ax.set(xlim=(-4.6, 1.2), ylim=(-3.2, 2.0), aspect="equal")
    cmap = [_C["meas"], "#3f8fd0", "#6aa7dc", "#444444", "#9b59b6", "#b07cc6", "#c9a0dc"]
    for k3, color in zip(k3s, cmap, strict=True):
        s = 1j * w
        val = kp * (1 + k3 * lag * s) / (s * (1 + lag * s))
        axc.plot(val.real, val.imag, ":", color=color, lw=1.4, label=f"k3 = {k3:.2g}")
    axc.set(xlabel=r"Re $L(j\omega)$ [-]", ylabel=r"Im $L(j\omega)$ [-]")
    axc.set_title(f"continuous, eq. (20), as in the paper:\n[0.25, 4] "
                  f"{'CERTIFIED' if cont.certified else 'NOT certified'}, margin "
                  f"{cont.margin:.3f}", fontsize=10)
    axc.legend(fontsize=7, loc="lower left")
    wd = np.linspace(0.5, math.pi / stab.PRESSURE_DT_S * 0.999, 3000)
    slope = samp.worst_slope_bar_per_mm
    for k3, color in zip(k3s, cmap, strict=True):
        val = _sampled_response(params, slope, float(k3), wd)
        axs.plot(val.real, val.imag, ":", color=color, lw=1.4)
    if best is not None:
        axs.plot(*_circle(1 / largest[1], 1 / largest[0]), color=_C["ideal"], lw=1.6,
                 label=f"largest certified [{largest[0]:.2f}, {largest[1]:.2f}]")
    axs.set(xlabel=r"Re $L(e^{j\omega T})$ [-]", ylabel=r"Im $L(e^{j\omega T})$ [-]")
    axs.set_title(f"sampled loop as it runs (200 Hz, slope {slope:.0f} bar/mm):\n[0.25, 4] "
                  f"{'CERTIFIED' if samp.certified else 'NOT certified'} (margin "
                  f"{samp.margin:.2f}); largest certified [{largest[0]:.2f}, {largest[1]:.2f}]",
                  fontsize=9)
    axs.legend(fontsize=7, loc="lower left", title="same k3 colours", title_fontsize=7)
    _grid(axc, axs)
    return fig, {"continuous_certified": cont.certified, "continuous_margin": cont.margin,
                 "sampled_certified": samp.certified, "sampled_margin": samp.margin,
                 "sampled_largest_sector": list(largest),
                 "sampled_worst_f_hz": samp.worst_f_hz,
                 "kp_rad_per_s": kp, "pressure_bandwidth_hz":
                 params.controller.pressure_bandwidth_hz}


# --- Figs. 11, 12: braking runs ---------------------------------------------------------


def _braking(result: SessionResult, title: str, window: tuple[float, float]) -> Figure:
    tel = result.telemetry
    t = tel["t_s"]
    m = (t >= window[0]) & (t <= window[1])
    fig = _figure(title)
    axp, axx, axz = fig.subplots(3, 1, sharex=True, height_ratios=[2.2, 2, 0.8])
    axp.plot(t[m], tel["p_ref_bar"][m], color=_C["ref"], lw=1.3, label="reference p_ref")
    axp.plot(t[m], tel["p_bar"][m], color=_C["meas"], lw=1.3, label="measured p")
    axp.set(ylabel="pressure [bar]")
    axp.legend(fontsize=8)
    axx.plot(t[m], tel["x_mm"][m], color=_C["meas"], lw=1.6, label="measured x")
    axx.plot(t[m], tel["x_ref_mm"][m], "--", color=_C["aux"], lw=1.2,
             label="reference x_ref (planned)")
    x_dz = result.params.plant.x_dz_mm
    axx.axhline(x_dz, color=_C["grey"], ls=":", lw=1, label=f"x_dz = {x_dz:g} mm")
    axx.set(ylabel="position [mm]")
    axx.legend(fontsize=8)
    axz.step(t[m], tel["zone"][m], where="post", color=_C["alt"], lw=1.2)
    axz.set(yticks=[0, 1], yticklabels=["DEAD", "OPERATIVE"], ylim=(-0.3, 1.3),
            xlabel="time [s]", ylabel="FSM zone [-]")
    _grid(axp, axx, axz)
    return fig


def _event_numbers(result: SessionResult) -> dict[str, Any]:
    keys = ("mse_bar2", "max_overshoot_pct", "max_dead_zone_crossing_ms", "mean_delay_ms",
            "current_saturated_pct")
    return {"events": [e.as_dict() for e in result.events],
            **{k: result.kpis[k] for k in keys}}


def fig11(ctx: FigureContext) -> tuple[Figure, dict[str, Any]]:
    r = ctx.run("sharp-braking")
    e = r.events[0]
    fig = _braking(r, "Fig. 11 - Sharp braking at the end of a straight (first event: 0 -> "
                      f"{e.peak_p_ref_bar:g} bar in 0.12 s)",
                   (e.t_start_s - 0.05, e.t_start_s + 0.35))
    fig.axes[0].set_title(f"dead zone crossed in {e.dead_zone_crossing_ms:.0f} ms, overshoot "
                          f"{e.overshoot_pct:.2f} %, delay {e.delay_ms:.0f} ms", fontsize=10)
    return fig, _event_numbers(r)


def fig12(ctx: FigureContext) -> tuple[Figure, dict[str, Any]]:
    r = ctx.run("fine-modulation")
    e = r.events[0]
    fig = _braking(r, "Fig. 12 - Fine pressure modulation in a fast corner (1.7-3.3 bar)",
                   (0.1, 3.9))
    fig.axes[0].set_title(f"MSE {e.mse_bar2:.4f} bar^2, delay {e.delay_ms:.0f} ms, dead zone "
                          f"crossed in {e.dead_zone_crossing_ms:.0f} ms", fontsize=10)
    return fig, _event_numbers(r)


# --- Fig. 13: step response ---------------------------------------------------------------


def _first_order(u: np.ndarray, bandwidth_hz: float) -> np.ndarray:
    """``u`` through ``1 / (s / (2 pi f) + 1)``, held over each tick (exact at 200 Hz)."""
    alpha = 1 - math.exp(-2 * math.pi * bandwidth_hz * _DT)
    return signal.lfilter([0.0, alpha], [1.0, alpha - 1.0], u)


_STEPS = ((0.2, 0.0, 10.0), (1.2, 10.0, 5.0), (2.2, 5.0, 10.0))


def fig13(ctx: FigureContext) -> tuple[Figure, dict[str, Any]]:
    from bbw.core.analysis.autotune import TuneTarget
    from bbw.sessions.cli.tune import run_tune

    tuned15 = run_tune(TuneTarget(15.0, 1.0), overrides=ctx.overrides)
    variants = {
        "tuned": {},
        "tuned for 15 Hz (bbw tune)": {k: v for k, v in tuned15.overrides.items()
                                       if k not in ctx.overrides},
        "paper": {"controller.preset": "paper"},
    }
    colors = {"tuned": _C["meas"], "tuned for 15 Hz (bbw tune)": "#9b59b6", "paper": _C["alt"]}
    runs = {name: ctx.run("step", **ov) for name, ov in variants.items()}
    sweeps = {name: ctx.run("sweep", **ov) for name, ov in variants.items()}
    tel = runs["tuned"].telemetry
    t = tel["t_s"]
    ideal = _first_order(tel["p_ref_bar"], 15.0)
    fig = _figure("Fig. 13 - Pressure reference steps with the ideal 15 Hz first-order "
                  "response superimposed", size=(10.0, 6.0))
    axes = fig.subplots(2, 3, sharey="row", height_ratios=[2, 1])
    numbers: dict[str, Any] = {"tune_set": dict(tuned15.overrides)}
    for name, r in runs.items():
        sw = sweeps[name].kpis
        numbers[name] = {**{f"sweep_{k}": sw[k] for k in ("bandwidth_hz", "peak_db")},
                         **{k: r.kpis[k] for k in ("max_abs_current_a", "current_saturated_pct")},
                         "steps": {k: v for k, v in r.kpis.items() if k.startswith("step_")}}
    ideal_m = [step_metrics(t, ideal, t_step_s=t0, t_end_s=t0 + 1.0, p0_bar=p0, p1_bar=p1)
               for t0, p0, p1 in _STEPS]
    numbers["ideal_15_hz"] = {"rise_ms": [m.rise_ms for m in ideal_m]}
    for col, (t0, p0, p1) in enumerate(_STEPS):
        m = (t >= t0 - 0.03) & (t <= t0 + 0.3)
        ax, axi = axes[0, col], axes[1, col]
        ax.plot(t[m], tel["p_ref_bar"][m], color=_C["ref"], lw=1.2, label="reference p_ref")
        ax.plot(t[m], ideal[m], "--", color=_C["ideal"], lw=1.6, label="ideal 15 Hz 1st order")
        key = f"step_{p0:g}_to_{p1:g}_bar"
        rise = []
        for name, r in runs.items():
            tl = r.telemetry
            ax.plot(t[m], tl["p_bar"][m], color=colors[name], lw=1.3, label=f"p: {name}")
            axi.plot(t[m], tl["i_a"][m], color=colors[name], lw=1.0, label=name)
            rise.append(f"{r.kpis[key]['rise_ms']:.0f}")
        ax.set_title(f"{p0:g} -> {p1:g} bar; 10-90 % rise [ms]:\n"
                     f"{' / '.join(rise)} (tuned / for 15 Hz / paper), ideal "
                     f"{ideal_m[col].rise_ms:.0f}", fontsize=8.5)
        _limits(axi, ctx.params.plant.current_limit_a)
        axi.set(xlabel="time [s]")
        _grid(ax, axi)
    axes[0, 0].set_ylabel("pressure [bar]")
    axes[1, 0].set_ylabel("current i [A]")
    axes[0, 0].legend(fontsize=7, loc="center right")
    return fig, numbers


# --- Fig. 14: adaptation ------------------------------------------------------------------


def fig14(ctx: FigureContext) -> tuple[Figure, dict[str, Any]]:
    adaptive = ctx.run("adaptation")
    fixed = ctx.run("adaptation", **{"estimator.enabled": False})
    tel = adaptive.telemetry
    t = tel["t_s"]
    fig = _figure("Fig. 14 - Adaptation from wrong initial estimates (a* = 0.4 a, b* = 2.5 b)")
    axm, axk = fig.subplots(2, 1, height_ratios=[1, 1.2])
    idx = np.arange(len(adaptive.events))
    mse_a = [e.mse_bar2 for e in adaptive.events]
    mse_f = [e.mse_bar2 for e in fixed.events]
    axm.bar(idx - 0.18, mse_a, width=0.36, color=_C["meas"], label="adaptive (RLS, mu = 0.995)")
    axm.bar(idx + 0.18, mse_f, width=0.36, color=_C["grey"], label="estimator off (same start)")
    axm.set(xlabel="braking event [-]", ylabel="pressure MSE [bar^2]", xticks=idx)
    axm.set_title("pressure MSE per braking event, eq. (31)", fontsize=10)
    axm.legend(fontsize=8, loc="lower right")
    k1 = tel["a_hat_bar_per_mm2"] / tel["a_true_bar_per_mm2"]
    k2 = tel["b_hat_bar_per_mm"] / tel["b_true_bar_per_mm"]
    axk.plot(t, k1, color=_C["meas"], lw=1.3, label="k1 = a*/a")
    axk.plot(t, k2, color=_C["alt"], lw=1.3, label="k2 = b*/b")
    axk.axhline(1.0, color=_C["ref"], ls=":", lw=1)
    for e in adaptive.events:
        axk.axvspan(e.t_start_s, e.t_end_s, color=_C["ideal"], alpha=0.08)
    axk.set(xlabel="time [s] (shaded: braking events)", ylabel="estimate / true [-]")
    axk.legend(fontsize=8, loc="lower right")
    ins = axk.inset_axes((0.45, 0.45, 0.5, 0.45))
    m = t >= adaptive.events[0].t_start_s
    ins.plot(t[m], 100 * (k1[m] - 1), color=_C["meas"], lw=1)
    ins.plot(t[m], 100 * (k2[m] - 1), color=_C["alt"], lw=1)
    ins.set(ylim=(-5, 5))
    ins.set_title("zoom: estimate errors", fontsize=7)
    _inset(ins, "time [s]", "error [%]")
    _grid(axm, axk)
    return fig, {"mse_adaptive_bar2": mse_a, "mse_fixed_bar2": mse_f,
                 "estimates_at_event_end": adaptive.kpis["estimates_at_event_end"]}


# --- Figs. 15, 16: knock-off --------------------------------------------------------------


_KNOCK = (("nominal (before)", _C["ideal"]), ("knock-off", _C["alt"]),
          ("nominal (after)", _C["meas"]))


def fig15(ctx: FigureContext) -> tuple[Figure, dict[str, Any]]:
    r = ctx.run("knock-off")
    off = ctx.run("knock-off", **{"estimator.enabled": False})
    tel, tel_off = r.telemetry, off.telemetry
    fig = _figure("Fig. 15 - Pressure tracking in a knock-off event (map dilated 1.4x) and in "
                  "nominal events", size=(10.0, 5.0))
    axes = fig.subplots(1, 3, sharey=True)
    estimates = []
    for k, (ax, (label, color)) in enumerate(zip(axes, _KNOCK, strict=True)):
        sl = _event_slice(r, k)
        t0 = r.events[k].t_start_s
        tt = tel["t_s"][sl] - t0
        ax.plot(tt, tel["p_ref_bar"][sl], color=_C["ref"], lw=1.2, label="reference p_ref")
        ax.plot(tt, tel["p_bar"][sl], color=color, lw=1.4, label="measured p (adaptive)")
        ax.plot(tt, tel_off["p_bar"][sl], "--", color=_C["grey"], lw=1.2,
                label="measured p (estimator off)")
        e, e_off = r.events[k], off.events[k]
        last = int(np.flatnonzero(tel.event_index == k)[-1])
        estimates.append({k: float(tel[c][last]) for k, c in (
            ("a_hat", "a_hat_bar_per_mm2"), ("b_hat", "b_hat_bar_per_mm"),
            ("a_true", "a_true_bar_per_mm2"), ("b_true", "b_true_bar_per_mm"))})
        ax.set_title(f"event {k}: {label}\nMSE {e.mse_bar2:.2f} bar^2 (estimator off "
                     f"{e_off.mse_bar2:.2f})\npeak {e.overshoot_pct:+.1f} % over the request",
                     fontsize=9)
        est = estimates[-1]
        ax.text(0.5, 0.36, f"estimates at the event end:\na* = {est['a_hat']:.2f} bar/mm^2, "
                f"b* = {est['b_hat']:.2f} bar/mm\n(plant: {est['a_true']:.2f}, "
                f"{est['b_true']:.2f})", transform=ax.transAxes, ha="center", fontsize=7.5,
                bbox={"boxstyle": "round", "fc": "white", "ec": _C["grey"], "alpha": 0.9})
        ax.set(xlabel="time since the request [s]")
        ax.legend(fontsize=7, loc="lower center")
        _grid(ax)
    axes[0].set_ylabel("pressure [bar]")
    return fig, {**{k: r.kpis[k] for k in ("knock_off_mse_bar2", "following_nominal_mse_bar2",
                                           "mse_ratio", "knock_off_peak_excess_pct")},
                 "mse_per_event_bar2": [e.mse_bar2 for e in r.events],
                 "mse_per_event_estimator_off_bar2": [e.mse_bar2 for e in off.events],
                 "overshoot_per_event_pct": [e.overshoot_pct for e in r.events],
                 "estimates_at_event_end": estimates}


def fig16(ctx: FigureContext) -> tuple[Figure, dict[str, Any]]:
    from bbw.sessions.scenarios import KNOCK_OFF_DILATION

    r = ctx.run("knock-off")
    tel = r.telemetry
    plant = r.params.plant
    fig = _figure("Fig. 16 - Position-pressure curve in the knock-off event and in the nominal "
                  "events")
    ax = fig.subplots()
    x_dz = plant.x_dz_mm
    d = np.linspace(0.0, 2.8, 200)
    for lam, ls in ((1.0, "-"), (KNOCK_OFF_DILATION, "--")):
        ax.plot(x_dz + d, plant.a_bar_per_mm2 * (d / lam) ** 2 + plant.b_bar_per_mm * d / lam,
                ls, color=_C["grey"], lw=0.9,
                label=f"plant map, {'nominal' if lam == 1 else f'dilated {lam:g}x (knock-off)'}")
    travel = []
    for k, (label, color) in enumerate(_KNOCK):
        m = tel.event_index == k
        ax.plot(tel["x_mm"][m], tel["p_bar"][m], ".", ms=3, color=color,
                label=f"event {k}: {label} (measured, 200 Hz)")
        travel.append(float(np.interp(9.0, np.sort(tel["p_bar"][m]),
                                      np.sort(tel["x_mm"][m]))))
    ax.axvline(x_dz, color=_C["grey"], ls=":", lw=1)
    ax.set(xlabel="master-cylinder position x [mm]", ylabel="pressure p [bar]", xlim=(1.5, 5.0),
           ylim=(-0.5, 12.0),
           title=f"travel past x_dz at 9 bar: {travel[0] - x_dz:.2f} mm nominal, "
                 f"{travel[1] - x_dz:.2f} mm knock-off")
    ax.legend(fontsize=8, markerscale=3, loc="upper left")
    _grid(ax)
    return fig, {"position_at_9_bar_mm": travel[:2], "x_dz_mm": x_dz,
                 "dilation": KNOCK_OFF_DILATION}


FIGURES: dict[str, FigureSpec] = {s.id: s for s in (
    FigureSpec("fig02", "fig02_quasi_static_map", "Quasi-static map (ramp)", fig02),
    FigureSpec("fig04", "fig04_current_position_frf", "Current -> position FRFs", fig04),
    FigureSpec("fig05", "fig05_position_steps", "Position-loop validation", fig05),
    FigureSpec("fig06", "fig06_position_pressure_frf", "x_ref -> p FRFs, Hammerstein", fig06),
    FigureSpec("fig10", "fig10_circle_criterion", "Nyquist and the circle criterion", fig10),
    FigureSpec("fig11", "fig11_sharp_braking", "Sharp braking", fig11),
    FigureSpec("fig12", "fig12_fine_modulation", "Fine modulation", fig12),
    FigureSpec("fig13", "fig13_step_response", "Step response vs 15 Hz ideal", fig13),
    FigureSpec("fig14", "fig14_adaptation", "Adaptation: MSE and estimates", fig14),
    FigureSpec("fig15", "fig15_knock_off_tracking", "Knock-off vs nominal tracking", fig15),
    FigureSpec("fig16", "fig16_knock_off_map", "Knock-off position-pressure curve", fig16),
)}
