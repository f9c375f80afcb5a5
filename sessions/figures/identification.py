"""The identification figures: Fig. 2 (quasi-static map), Figs. 4 and 6 (frequency
responses) and Fig. 5 (position-loop steps), from the experiments of
:mod:`bbw.core.analysis.experiments` and the fits of
:mod:`bbw.core.analysis.identification`."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

import bbw.core.analysis.experiments as exps
import bbw.core.analysis.identification as ident
from bbw.core.analysis.design import design_from_identification
from bbw.core.kernel_state import S_I
from bbw.core.metrics import step_metrics
from bbw.core.params import Params, with_overrides
from bbw.core.position_loop import position_step
from bbw.core.simulation import PRESSURE_RATE_HZ, kernel_config
from bbw.sessions.figures.base import (
    COLORS,
    FigureContext,
    current_limits,
    grid,
    inset,
    new_figure,
)
from bbw.sessions.runner import SessionResult, run_reference

if TYPE_CHECKING:  # matplotlib loads when a figure is drawn, not on import
    from matplotlib.figure import Figure

__all__ = ["fig02", "fig04", "fig05", "fig06"]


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
    fig = new_figure("Fig. 2 - Quasi-static map from a current ramp 0 -> 10 -> 0 A (30 s + 30 s)")
    ax, axr = fig.subplots(1, 2, width_ratios=[1.4, 1])
    half = len(rec["t_s"]) // 2
    ax.plot(rec["x_mm"][:half], rec["p_bar"][:half], color=COLORS["meas"], lw=1.2,
            label="up branch (current rising)")
    ax.plot(rec["x_mm"][half:], rec["p_bar"][half:], color=COLORS["alt"], lw=1.2,
            label="down branch (current falling)")
    ax.plot(fit.x_avg_mm, fit.levels_p_bar, "o", ms=3.5, color=COLORS["ref"],
            label="average of the branches")
    xs = np.linspace(fit.x_dz_mm, rec["x_mm"].max(), 200)
    d = xs - fit.x_dz_mm
    ax.plot(xs, fit.a_bar_per_mm2 * d**2 + fit.b_bar_per_mm * d, "--", color=COLORS["ideal"],
            label=f"eq. (11) fit: x_dz={fit.x_dz_mm:.3f} mm, a={fit.a_bar_per_mm2:.3f}, "
                  f"b={fit.b_bar_per_mm:.3f}")
    ax.plot(worn["x_mm"], worn["p_bar"], color=COLORS["grey"], lw=1.0,
            label=f"worn pads ({worn_lam:g}x travel past x_dz)")
    ax.axvline(fit.x_dz_mm, color=COLORS["grey"], ls=":", lw=1)
    ax.text(fit.x_dz_mm - 0.05, 8.0, "<- dead zone", ha="right", fontsize=8, color=COLORS["grey"])
    ax.text(fit.x_dz_mm + 0.05, 8.0, "operative ->", ha="left", fontsize=8, color=COLORS["grey"])
    ax.set(xlabel="master-cylinder position x [mm]", ylabel="pressure p [bar]",
           title="map: branches, average and fit")
    ax.legend(fontsize=7.5, loc="upper left")
    ins = ax.inset_axes((0.1, 0.3, 0.34, 0.34))
    for sl, color in ((slice(0, half), COLORS["meas"]), (slice(half, None), COLORS["alt"])):
        ins.plot(rec["x_mm"][sl], rec["p_bar"][sl], color=color, lw=1.2)
    x10 = float(np.interp(10.0, fit.levels_p_bar, fit.x_avg_mm))
    ins.set(xlim=(x10 - 0.05, x10 + 0.05), ylim=(9.0, 11.0))
    ins.set_title(f"zoom: hysteresis {fit.hysteresis_width_mm * 1e3:.0f} um wide", fontsize=7)
    inset(ins, "x [mm]", "p [bar]")
    axr.plot(rec["t_s"], rec["i_a"], color=COLORS["aux"], label="motor current i")
    axr.set(xlabel="time [s]", ylabel="current i [A]", title="the ramp")
    axp = axr.twinx()
    axp.plot(rec["t_s"], rec["p_bar"], color=COLORS["meas"], ls="--",
             label="pressure p (right axis)")
    axp.set_ylabel("pressure p [bar]")
    lines = axr.get_lines() + axp.get_lines()
    axr.legend(lines, [ln.get_label() for ln in lines], fontsize=8, loc="lower center")
    grid(ax, axr)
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
    colors = (COLORS["meas"], COLORS["alt"], COLORS["ideal"], COLORS["aux"])
    for r, m, color in zip(frfs, models, colors, strict=False):
        axm.semilogx(r.f_hz, r.response.magnitude_db, "o-", ms=2.5, lw=1, color=color,
                     label=f"measured at x = {r.working_point_mm:g} mm")
        axm.semilogx(r.f_hz, 20 * np.log10(np.abs(m)), "--", lw=1, color=color)
        axp.semilogx(r.f_hz, r.response.phase_deg, "o-", ms=2.5, lw=1, color=color)
        axp.semilogx(r.f_hz, np.degrees(np.unwrap(np.angle(m))), "--", lw=1, color=color)
    axm.plot([], [], "--", color=COLORS["grey"], label=model_label)
    axm.set_ylabel(f"magnitude [dB re 1 {unit}]")
    axp.set(xlabel="frequency [Hz]", ylabel="phase [deg]")
    axm.legend(fontsize=8)
    grid(axm, axp)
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
    fig = new_figure("Fig. 4 - Identified current -> position responses at three working points")
    axm, axp = _bode(fig, frfs, models, "mm/A",
                     f"gray-box eq. (4) fit, K_damp = {fit.damping_n_s_per_m:.0f} N s/m")
    axm.axvspan(15, 100, color=COLORS["ideal"], alpha=0.08)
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
    fig = new_figure("Fig. 6 - Identified reference-position -> pressure responses and the "
                  "Hammerstein fit")
    axm, axp = _bode(fig, frfs, models, "bar/mm",
                     f"Hammerstein: map slope x 1/(T_i s + 1), T_i = {1e3 * fit.lag_s:.2f} ms "
                     "(fit 1-20 Hz)")
    for ax in (axm, axp):
        ax.axvline(20, color=COLORS["grey"], ls=":", lw=1)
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
    fig = new_figure("Fig. 5 - Position-loop validation: a series of position-target steps")
    axx, axi = fig.subplots(2, 1, sharex=True, height_ratios=[2, 1])
    axx.plot(t_raw, target, color=COLORS["ref"], lw=1.2, label="position target (steps)")
    axx.plot(tel["t_s"], tel["x_mm"], color=COLORS["meas"], lw=1.4,
             label="x: planner + feed-forward + PID (tuned)")
    axx.plot(t_raw, raw[:, 1] * 1e3, color=COLORS["alt"], lw=1.1,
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
    axi.plot(tel["t_s"], tel["i_a"], color=COLORS["meas"], lw=1.1, label="tuned")
    axi.plot(t_raw, raw[:, 0], color=COLORS["alt"], lw=0.8,
             label="PID alone (its reference clips at +-10 A)")
    current_limits(axi, params.plant.current_limit_a)
    axi.set(xlabel="time [s]", ylabel="measured current i [A]")
    axi.legend(fontsize=8, loc="lower right", ncols=2)
    grid(axx, axi)
    return fig, {"tuned_steps": m_tuned, "pid_alone_steps": m_raw,
                 **{k: [getattr(m, k) for m in pos] for k in (
                     "crossover_hz", "phase_margin_deg", "gain_margin_db", "bandwidth_hz")},
                 "tuned_max_abs_current_a": float(np.max(np.abs(tel["i_a"]))),
                 "pid_alone_max_abs_current_a": float(np.max(np.abs(raw[:, 0])))}


