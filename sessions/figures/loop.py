"""The closed-loop figures: Fig. 10 (Nyquist and the circle criterion, from
:mod:`bbw.core.analysis.stability`), Figs. 11 and 12 (braking runs) and Fig. 13 (step
response against the 15 Hz ideal, with the design of ``bbw tune``)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

import bbw.core.analysis.stability as stab
from bbw.core.analysis.autotune import TuneTarget
from bbw.core.metrics import step_metrics
from bbw.core.params import Params
from bbw.core.position_loop import design_position_controller
from bbw.core.rates import PRESSURE_DT_S
from bbw.sessions.figures.base import (
    COLORS,
    DT_S,
    FigureContext,
    current_limits,
    grid,
    new_figure,
)
from bbw.sessions.runner import SessionResult
from bbw.sessions.tuning import run_tune

if TYPE_CHECKING:  # matplotlib loads when a figure is drawn, not on import
    from matplotlib.figure import Figure

__all__ = ["fig10", "fig11", "fig12", "fig13"]


# --- Fig. 10: Nyquist and the circles -----------------------------------------------------


def _circle(lower: float, upper: float) -> tuple[np.ndarray, np.ndarray]:
    c, r = -0.5 * (1 / lower + 1 / upper), 0.5 * (1 / lower - 1 / upper)
    th = np.linspace(0, 2 * np.pi, 300)
    return c + r * np.cos(th), r * np.sin(th)


def _sampled_response(params: Params, slope: float, k3: float, w: np.ndarray) -> np.ndarray:
    import control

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
    fig = new_figure("Fig. 10 - Circle criterion: Nyquist plots of L for k3 in [0.25, 4] (dotted) "
                  "and the circles of k1, k2", size=(10.0, 5.0))
    axc, axs = fig.subplots(1, 2)
    w = np.logspace(-1, 5, 4000)
    ks = (0.25, 0.5, 1.0, 2.0, 4.0)
    for ax in (axc, axs):
        for k1, k2 in ((k1, k2) for k1 in ks for k2 in ks if k1 != k2):
            ax.plot(*_circle(*stab.sector_bounds(k1, k2)), color=COLORS["alt"], lw=0.6, alpha=0.35)
        ax.plot(*_circle(1 / hi, 1 / lo), color=COLORS["alt"], lw=1.6,
                label="circle of k1, k2 in [0.25, 4]")
        ax.axhline(0, color=COLORS["grey"], lw=0.6)
        ax.axvline(0, color=COLORS["grey"], lw=0.6)
        ax.set(xlim=(-4.6, 1.2), ylim=(-3.2, 2.0), aspect="equal")
    cmap = [COLORS["meas"], "#3f8fd0", "#6aa7dc", "#444444", "#9b59b6", "#b07cc6", "#c9a0dc"]
    for k3, color in zip(k3s, cmap, strict=True):
        s = 1j * w
        val = kp * (1 + k3 * lag * s) / (s * (1 + lag * s))
        axc.plot(val.real, val.imag, ":", color=color, lw=1.4, label=f"k3 = {k3:.2g}")
    axc.set(xlabel=r"Re $L(j\omega)$ [-]", ylabel=r"Im $L(j\omega)$ [-]")
    axc.set_title(f"continuous, eq. (20), as in the paper:\n[0.25, 4] "
                  f"{'CERTIFIED' if cont.certified else 'NOT certified'}, margin "
                  f"{cont.margin:.3f}", fontsize=10)
    axc.legend(fontsize=7, loc="lower left")
    wd = np.linspace(0.5, math.pi / PRESSURE_DT_S * 0.999, 3000)
    slope = samp.worst_slope_bar_per_mm
    for k3, color in zip(k3s, cmap, strict=True):
        val = _sampled_response(params, slope, float(k3), wd)
        axs.plot(val.real, val.imag, ":", color=color, lw=1.4)
    if best is not None:
        axs.plot(*_circle(1 / largest[1], 1 / largest[0]), color=COLORS["ideal"], lw=1.6,
                 label=f"largest certified [{largest[0]:.2f}, {largest[1]:.2f}]")
    axs.set(xlabel=r"Re $L(e^{j\omega T})$ [-]", ylabel=r"Im $L(e^{j\omega T})$ [-]")
    axs.set_title(f"sampled loop as it runs (200 Hz, slope {slope:.0f} bar/mm):\n[0.25, 4] "
                  f"{'CERTIFIED' if samp.certified else 'NOT certified'} (margin "
                  f"{samp.margin:.2f}); largest certified [{largest[0]:.2f}, {largest[1]:.2f}]",
                  fontsize=9)
    axs.legend(fontsize=7, loc="lower left", title="same k3 colours", title_fontsize=7)
    grid(axc, axs)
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
    fig = new_figure(title)
    axp, axx, axz = fig.subplots(3, 1, sharex=True, height_ratios=[2.2, 2, 0.8])
    axp.plot(t[m], tel["p_ref_bar"][m], color=COLORS["ref"], lw=1.3, label="reference p_ref")
    axp.plot(t[m], tel["p_bar"][m], color=COLORS["meas"], lw=1.3, label="measured p")
    axp.set(ylabel="pressure [bar]")
    axp.legend(fontsize=8)
    axx.plot(t[m], tel["x_mm"][m], color=COLORS["meas"], lw=1.6, label="measured x")
    axx.plot(t[m], tel["x_ref_mm"][m], "--", color=COLORS["aux"], lw=1.2,
             label="reference x_ref (planned)")
    x_dz = result.params.plant.x_dz_mm
    axx.axhline(x_dz, color=COLORS["grey"], ls=":", lw=1, label=f"x_dz = {x_dz:g} mm")
    axx.set(ylabel="position [mm]")
    axx.legend(fontsize=8)
    axz.step(t[m], tel["zone"][m], where="post", color=COLORS["alt"], lw=1.2)
    axz.set(yticks=[0, 1], yticklabels=["DEAD", "OPERATIVE"], ylim=(-0.3, 1.3),
            xlabel="time [s]", ylabel="FSM zone [-]")
    grid(axp, axx, axz)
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
    from scipy import signal

    alpha = 1 - math.exp(-2 * math.pi * bandwidth_hz * DT_S)
    return signal.lfilter([0.0, alpha], [1.0, alpha - 1.0], u)


_STEPS = ((0.2, 0.0, 10.0), (1.2, 10.0, 5.0), (2.2, 5.0, 10.0))


def fig13(ctx: FigureContext) -> tuple[Figure, dict[str, Any]]:
    tuned15 = run_tune(TuneTarget(15.0, 1.0), overrides=ctx.overrides)
    variants = {
        "tuned": {},
        "tuned for 15 Hz (bbw tune)": {k: v for k, v in tuned15.overrides.items()
                                       if k not in ctx.overrides},
        "paper": {"controller.preset": "paper"},
    }
    colors = {"tuned": COLORS["meas"], "tuned for 15 Hz (bbw tune)": "#9b59b6",
              "paper": COLORS["alt"]}
    runs = {name: ctx.run("step", **ov) for name, ov in variants.items()}
    sweeps = {name: ctx.run("sweep", **ov) for name, ov in variants.items()}
    tel = runs["tuned"].telemetry
    t = tel["t_s"]
    ideal = _first_order(tel["p_ref_bar"], 15.0)
    fig = new_figure("Fig. 13 - Pressure reference steps with the ideal 15 Hz first-order "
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
        ax.plot(t[m], tel["p_ref_bar"][m], color=COLORS["ref"], lw=1.2, label="reference p_ref")
        ax.plot(t[m], ideal[m], "--", color=COLORS["ideal"], lw=1.6, label="ideal 15 Hz 1st order")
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
        current_limits(axi, ctx.params.plant.current_limit_a)
        axi.set(xlabel="time [s]")
        grid(ax, axi)
    axes[0, 0].set_ylabel("pressure [bar]")
    axes[1, 0].set_ylabel("current i [A]")
    axes[0, 0].legend(fontsize=7, loc="center right")
    return fig, numbers


