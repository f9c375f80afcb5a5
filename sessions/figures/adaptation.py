"""The adaptation figures: Fig. 14 (adaptation from wrong estimates) and Figs. 15, 16
(knock-off against nominal tracking, and its position-pressure curve)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from bbw.sessions.figures.base import COLORS, FigureContext, event_slice, grid, inset, new_figure
from bbw.sessions.scenarios import KNOCK_OFF_DILATION

if TYPE_CHECKING:  # matplotlib loads when a figure is drawn, not on import
    from matplotlib.figure import Figure

__all__ = ["fig14", "fig15", "fig16"]


# --- Fig. 14: adaptation ------------------------------------------------------------------


def fig14(ctx: FigureContext) -> tuple[Figure, dict[str, Any]]:
    adaptive = ctx.run("adaptation")
    fixed = ctx.run("adaptation", **{"estimator.enabled": False})
    tel = adaptive.telemetry
    t = tel["t_s"]
    fig = new_figure("Fig. 14 - Adaptation from wrong initial estimates (a* = 0.4 a, b* = 2.5 b)")
    axm, axk = fig.subplots(2, 1, height_ratios=[1, 1.2])
    idx = np.arange(len(adaptive.events))
    mse_a = [e.mse_bar2 for e in adaptive.events]
    mse_f = [e.mse_bar2 for e in fixed.events]
    axm.bar(idx - 0.18, mse_a, width=0.36, color=COLORS["meas"], label="adaptive (RLS, mu = 0.995)")
    axm.bar(idx + 0.18, mse_f, width=0.36, color=COLORS["grey"], label="estimator off (same start)")
    axm.set(xlabel="braking event [-]", ylabel="pressure MSE [bar^2]", xticks=idx)
    axm.set_title("pressure MSE per braking event, eq. (31)", fontsize=10)
    axm.legend(fontsize=8, loc="lower right")
    k1 = tel["a_hat_bar_per_mm2"] / tel["a_true_bar_per_mm2"]
    k2 = tel["b_hat_bar_per_mm"] / tel["b_true_bar_per_mm"]
    axk.plot(t, k1, color=COLORS["meas"], lw=1.3, label="k1 = a*/a")
    axk.plot(t, k2, color=COLORS["alt"], lw=1.3, label="k2 = b*/b")
    axk.axhline(1.0, color=COLORS["ref"], ls=":", lw=1)
    for e in adaptive.events:
        axk.axvspan(e.t_start_s, e.t_end_s, color=COLORS["ideal"], alpha=0.08)
    axk.set(xlabel="time [s] (shaded: braking events)", ylabel="estimate / true [-]")
    axk.legend(fontsize=8, loc="lower right")
    ins = axk.inset_axes((0.45, 0.45, 0.5, 0.45))
    m = t >= adaptive.events[0].t_start_s
    ins.plot(t[m], 100 * (k1[m] - 1), color=COLORS["meas"], lw=1)
    ins.plot(t[m], 100 * (k2[m] - 1), color=COLORS["alt"], lw=1)
    ins.set(ylim=(-5, 5))
    ins.set_title("zoom: estimate errors", fontsize=7)
    inset(ins, "time [s]", "error [%]")
    grid(axm, axk)
    return fig, {"mse_adaptive_bar2": mse_a, "mse_fixed_bar2": mse_f,
                 "estimates_at_event_end": adaptive.kpis["estimates_at_event_end"]}


# --- Figs. 15, 16: knock-off --------------------------------------------------------------


_KNOCK = (("nominal (before)", COLORS["ideal"]), ("knock-off", COLORS["alt"]),
          ("nominal (after)", COLORS["meas"]))


def fig15(ctx: FigureContext) -> tuple[Figure, dict[str, Any]]:
    r = ctx.run("knock-off")
    off = ctx.run("knock-off", **{"estimator.enabled": False})
    tel, tel_off = r.telemetry, off.telemetry
    fig = new_figure("Fig. 15 - Pressure tracking in a knock-off event (map dilated 1.4x) and in "
                  "nominal events", size=(10.0, 5.0))
    axes = fig.subplots(1, 3, sharey=True)
    estimates = []
    for k, (ax, (label, color)) in enumerate(zip(axes, _KNOCK, strict=True)):
        sl = event_slice(r, k)
        t0 = r.events[k].t_start_s
        tt = tel["t_s"][sl] - t0
        ax.plot(tt, tel["p_ref_bar"][sl], color=COLORS["ref"], lw=1.2, label="reference p_ref")
        ax.plot(tt, tel["p_bar"][sl], color=color, lw=1.4, label="measured p (adaptive)")
        ax.plot(tt, tel_off["p_bar"][sl], "--", color=COLORS["grey"], lw=1.2,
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
                bbox={"boxstyle": "round", "fc": "white", "ec": COLORS["grey"], "alpha": 0.9})
        ax.set(xlabel="time since the request [s]")
        ax.legend(fontsize=7, loc="lower center")
        grid(ax)
    axes[0].set_ylabel("pressure [bar]")
    return fig, {**{k: r.kpis[k] for k in ("knock_off_mse_bar2", "following_nominal_mse_bar2",
                                           "mse_ratio", "knock_off_peak_excess_pct")},
                 "mse_per_event_bar2": [e.mse_bar2 for e in r.events],
                 "mse_per_event_estimator_off_bar2": [e.mse_bar2 for e in off.events],
                 "overshoot_per_event_pct": [e.overshoot_pct for e in r.events],
                 "estimates_at_event_end": estimates}


def fig16(ctx: FigureContext) -> tuple[Figure, dict[str, Any]]:
    r = ctx.run("knock-off")
    tel = r.telemetry
    plant = r.params.plant
    fig = new_figure("Fig. 16 - Position-pressure curve in the knock-off event and in the nominal "
                  "events")
    ax = fig.subplots()
    x_dz = plant.x_dz_mm
    d = np.linspace(0.0, 2.8, 200)
    for lam, ls in ((1.0, "-"), (KNOCK_OFF_DILATION, "--")):
        ax.plot(x_dz + d, plant.a_bar_per_mm2 * (d / lam) ** 2 + plant.b_bar_per_mm * d / lam,
                ls, color=COLORS["grey"], lw=0.9,
                label=f"plant map, {'nominal' if lam == 1 else f'dilated {lam:g}x (knock-off)'}")
    travel = []
    for k, (label, color) in enumerate(_KNOCK):
        m = tel.event_index == k
        ax.plot(tel["x_mm"][m], tel["p_bar"][m], ".", ms=3, color=color,
                label=f"event {k}: {label} (measured, 200 Hz)")
        travel.append(float(np.interp(9.0, np.sort(tel["p_bar"][m]),
                                      np.sort(tel["x_mm"][m]))))
    ax.axvline(x_dz, color=COLORS["grey"], ls=":", lw=1)
    ax.set(xlabel="master-cylinder position x [mm]", ylabel="pressure p [bar]", xlim=(1.5, 5.0),
           ylim=(-0.5, 12.0),
           title=f"travel past x_dz at 9 bar: {travel[0] - x_dz:.2f} mm nominal, "
                 f"{travel[1] - x_dz:.2f} mm knock-off")
    ax.legend(fontsize=8, markerscale=3, loc="upper left")
    grid(ax)
    return fig, {"position_at_9_bar_mm": travel[:2], "x_dz_mm": x_dz,
                 "dilation": KNOCK_OFF_DILATION}

