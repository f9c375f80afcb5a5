"""``report.md`` of ``bbw figures``: our numbers beside the paper's claims (15 Hz
bandwidth, no overshoot, stability for ``k_i in [0.25, 4]``, adaptation convergence,
knock-off robustness), a summary table and a section per figure saying where they differ."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from bbw.sessions.figures.base import FigureOutput
from bbw.sessions.version import package_version

__all__ = ["report_markdown", "write_report"]


def _f(value: Any, fmt: str = ".3g") -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return format(float(value), fmt)


def _step(numbers: dict[str, Any], key: str, field: str) -> float:
    return float(numbers["steps"][key][field])


def _summary(n: dict[str, dict[str, Any]]) -> list[str]:
    rows = []
    if "fig13" in n:
        f = n["fig13"]
        t, p, t15 = f["tuned"], f["paper"], f["tuned for 15 Hz (bbw tune)"]
        os_t = max(_step(t, k, "overshoot_pct") for k in t["steps"])
        os_p = max(_step(p, k, "overshoot_pct") for k in p["steps"])
        os_15 = max(_step(t15, k, "overshoot_pct") for k in t15["steps"])
        rows += [
            f"| 15 Hz closed-loop bandwidth (Sec. IV-B, Fig. 13) | `sweep` (8 +- 0.5 bar): tuned "
            f"preset {_f(t['sweep_bandwidth_hz'])} Hz; the paper's design (k_p = 2 pi 15 Hz) "
            f"{_f(p['sweep_bandwidth_hz'])} Hz with a {_f(p['sweep_peak_db'], '.2g')} dB "
            f"resonant peak; `bbw tune --bandwidth-hz 15` {_f(t15['sweep_bandwidth_hz'])} Hz | "
            "differs: the phase of the 200 Hz hold and of the inner loop turns the paper's "
            "k_p/(s + k_p) into a resonant loop whose -3 dB point is near twice 15 Hz; the "
            "tuner lands on 15 Hz |",
            f"| no overshoot (Sec. VI) | worst step overshoot: tuned {_f(os_t, '.2f')} %, tuned "
            f"for 15 Hz {_f(os_15, '.2f')} %, paper's design {_f(os_p, '.2f')} % | holds for the "
            "tuned preset; the paper's literal design overshoots |",
            f"| the current does not saturate in the step test | saturated ticks: tuned "
            f"{_f(t['current_saturated_pct'], '.2g')} %, paper's design "
            f"{_f(p['current_saturated_pct'], '.2g')} % | the paper's design chatters on the "
            "10 A limit (Fig. 13, current panel) |",
        ]
    if "fig10" in n:
        f = n["fig10"]
        lo, hi = f["sampled_largest_sector"]
        rows.append(
            f"| Proposition 1: stable for all k_i in [0.25, 4] (Fig. 10) | continuous eq. (20): "
            f"{'certified' if f['continuous_certified'] else 'NOT certified'} (margin "
            f"{_f(f['continuous_margin'])}); the sampled 200 Hz loop: "
            f"{'certified' if f['sampled_certified'] else 'NOT certified'} (margin "
            f"{_f(f['sampled_margin'])}), largest certified sector [{_f(lo)}, {_f(hi)}] | the "
            "proof holds for the idealised loop only |")
    if "fig14" in n:
        f = n["fig14"]
        first = f["estimates_at_event_end"][0]
        rows.append(
            f"| adaptation: k1, k2 converge and the MSE falls (Fig. 14) | estimates within "
            f"{_f(abs(first['a_err_pct']), '.2g')} % (a) and {_f(abs(first['b_err_pct']), '.2g')}"
            f" % (b) by the end of the first event; MSE {_f(f['mse_adaptive_bar2'][0])} -> "
            f"{_f(f['mse_adaptive_bar2'][-1])} bar^2 (estimator off: "
            f"{_f(f['mse_fixed_bar2'][-1])}) | holds, and faster than in the paper (one event, "
            "not several) |")
    if "fig15" in n:
        f = n["fig15"]
        m, off = f["mse_per_event_bar2"], f["mse_per_event_estimator_off_bar2"]
        est = f["estimates_at_event_end"]
        rows.append(
            f"| robust to knock-off (Figs. 15-16) | MSE per event (nominal, knock-off, nominal): "
            f"{', '.join(_f(v, '.2f') for v in m)} bar^2 adaptive, "
            f"{', '.join(_f(v, '.2f') for v in off)} with the estimator off; the estimates "
            f"end at a* = {_f(est[1]['a_hat'])}, b* = {_f(est[1]['b_hat'])} after the "
            f"knock-off and a* = {_f(est[2]['a_hat'])}, b* = {_f(est[2]['b_hat'])} after the "
            f"next event | {_knock_off_verdict(m, off)} |")
    return rows


def _knock_off_verdict(mse: list[float], mse_off: list[float]) -> str:
    """Whether adaptation helps across the knock-off, from the per-event MSEs."""
    helps_knock, helps_after = mse[1] < mse_off[1], mse[2] <= mse_off[2]
    if helps_knock and helps_after:
        return "holds: adaptation lowers the MSE of the knock-off and of the next event"
    if helps_knock:
        return ("partly: adaptation lowers the knock-off MSE but the next nominal event is "
                "tracked worse than with the estimator off while it unlearns the dilated map")
    return "**not reproduced**: the estimator makes the knock-off event worse"


def _sections(n: dict[str, dict[str, Any]], files: dict[str, str]) -> list[str]:
    out: list[str] = []

    def head(fid: str, title: str) -> None:
        out.extend(["", f"## {title}", "", f"![{title}]({files[fid]})", ""])

    if "fig02" in n:
        f = n["fig02"]
        fit, err = f["fit"], f["error_pct"]
        head("fig02", "Fig. 2 - quasi-static map")
        out += [
            "Run: the `ramp` experiment, open loop, 0 -> 10 -> 0 A over 60 s; eq. (11) fitted "
            "to the average of the up and down branches (`bbw.core.analysis.identification`).",
            "",
            f"- x_dz = {_f(fit['x_dz_mm'], '.4f')} mm, a = {_f(fit['a_bar_per_mm2'], '.4f')} "
            f"bar/mm^2, b = {_f(fit['b_bar_per_mm'], '.4f')} bar/mm: within "
            f"{_f(max(abs(err[k]) for k in ('x_dz_mm', 'a_bar_per_mm2', 'b_bar_per_mm')), '.2g')}"
            " % of the plant's 2 mm, 2, 2.",
            f"- hysteresis width {_f(1e3 * fit['hysteresis_width_mm'], '.3g')} um against the "
            f"plant's {_f(1e3 * f['plant']['hysteresis_width_mm'], '.3g')} um "
            f"({_f(err['hysteresis_width_mm'], '+.2g')} %).",
            "- Paper: the same shape from a real actuator, with new and worn pads; its numbers "
            "are not given. Worn pads are drawn here as a 1.25x dilation of the operative zone "
            "(the dead zone does not move, Sec. III).",
        ]
    if "fig04" in n:
        f = n["fig04"]
        head("fig04", "Fig. 4 - current -> position frequency responses")
        out += [
            "Run: at x = 3, 3.75, 4.5 mm a 1 Hz PI holds the working point and a multisine "
            "current (1-200 Hz) is added as a load disturbance; G = T_yx / T_xx, eq. (10).",
            "",
            f"- The responses agree within {_f(f['spread_15_100_hz_db'], '.2g')} dB from 15 to "
            f"100 Hz and differ by {_f(f['spread_below_5_hz_db'], '.2g')} dB below 5 Hz, as the "
            "paper's analysis (eqs. (5), (6)) and its Fig. 4 show.",
            f"- Gray-box K_damp = {_f(f['damping_fit_n_s_per_m'], '.4g')} N s/m "
            f"({_f(f['damping_error_pct'], '+.2g')} % from the plant's). The paper gives no value.",
        ]
    if "fig05" in n:
        f = n["fig05"]
        rises = [s["rise_ms"] for s in f["tuned_steps"]]
        t50 = [s["t50_ms"] for s in f["pid_alone_steps"]]
        head("fig05", "Fig. 5 - position-loop validation")
        out += [
            "Run: 0.5 mm steps of the position target between 2.5 and 4 mm, (1) through the "
            "tuned preset's planner, current feed-forward and PID (the kernel, 200 Hz "
            "telemetry), (2) the PID alone on the raw steps (1 kHz).",
            "",
            f"- PID: {_f(f['crossover_hz'][0], '.3g')} Hz crossover, phase margin "
            f"{_f(min(f['phase_margin_deg']), '.3g')} deg, gain margin "
            f"{_f(min(f['gain_margin_db']), '.3g')} dB. The paper: 50 Hz bandwidth with an 85 deg "
            "margin, a continuous-time figure; ours includes the 1 kHz hold and the 100 Hz "
            "current loop (see `bbw.core.position_loop`).",
            f"- With the planner: 10-90 % rise {_f(min(rises), '.3g')}-{_f(max(rises), '.3g')} "
            f"ms, overshoot <= {_f(max(s['overshoot_pct'] for s in f['tuned_steps']), '.2g')} %.",
            f"- The PID alone on a raw step: the derivative kick saturates the current and the "
            f"step is half done after {_f(min(t50), '.3g')}-{_f(max(t50), '.3g')} ms, unlike "
            "the clean steps of the paper's Fig. 5 (which does not say how its references were "
            "shaped). This is why the tuned preset plans the trajectory.",
        ]
    if "fig06" in n:
        f = n["fig06"]
        head("fig06", "Fig. 6 - reference-position -> pressure responses, Hammerstein fit")
        pairs = list(zip(f["slope_fit_bar_per_mm"], f["slope_plant_bar_per_mm"], strict=True))
        slopes = ", ".join(f"{_f(a, '.3g')} (plant {_f(b, '.3g')})" for a, b in pairs)
        gain_err = max(abs(100 * (a / b - 1)) for a, b in pairs)
        out += [
            "Run: the position controller tracks a multisine reference (1-40 Hz) around 3, "
            "3.75 and 4.5 mm; static map slope x 1/(T_i s + 1) fitted from 1 to 20 Hz.",
            "",
            f"- Static gains {slopes} bar/mm: the map's slope as the paper says, within "
            f"{_f(gain_err, '.2g')} % (the joint fit trades the magnitude against the phase "
            "that the position loop adds).",
            f"- T_i = {_f(f['lag_fit_ms'], '.3g')} ms from x_ref, against the plant's "
            f"{_f(f['lag_plant_ms'], '.3g')} ms hydraulic lag: from the reference the lag "
            f"includes the position loop; from the measured x it is "
            f"{_f(f['lag_from_measured_x_ms'], '.3g')} ms. Above ~20 Hz the measured phase "
            "falls well below the first-order model (the position loop), where the paper "
            "stops trusting its data.",
        ]
    if "fig10" in n:
        f = n["fig10"]
        lo, hi = f["sampled_largest_sector"]
        head("fig10", "Fig. 10 - circle criterion")
        out += [
            f"Loop: the paper's PI, k_p = 2 pi {_f(f['pressure_bandwidth_hz'])} Hz, zero on "
            "T_i* = k3 T_i; circles through -1/psi_max, -1/psi_min for k1, k2 in "
            "{0.25, 0.5, 1, 2, 4} (`bbw.core.analysis.stability`).",
            "",
            f"- Continuous L(s), eq. (20): [0.25, 4] is "
            f"{'certified' if f['continuous_certified'] else 'NOT certified'}, margin "
            f"{_f(f['continuous_margin'])} (the paper's Proposition 1).",
            f"- The sampled loop as it runs (200 Hz PI, interpolated target, 1 kHz position "
            f"loop, current loop, hydraulic lag): [0.25, 4] is "
            f"{'certified' if f['sampled_certified'] else 'NOT certified'} (margin "
            f"{_f(f['sampled_margin'])}, closest near {_f(f['sampled_worst_f_hz'], '.3g')} Hz); "
            f"the largest certified symmetric sector is [{_f(lo)}, {_f(hi)}]. The paper's proof "
            "assumes an ideal position loop and continuous time.",
        ]
    for fid, title, what, paper in (
        ("fig11", "Fig. 11 - sharp braking", "the `sharp-braking` scenario, first event",
         "Paper: a small overshoot when the piston crosses the dead zone fast, not perceived "
         "by the rider; ours crosses it on the planned trajectory and shows none to speak of."),
        ("fig12", "Fig. 12 - fine modulation", "the `fine-modulation` scenario",
         "Paper: the modulation is tracked without a delay the rider perceives (no number "
         "given); ours follows it with the delay above and flattens the turning points a "
         "little (the play of the map)."),
    ):
        if fid in n:
            f = n[fid]
            head(fid, title)
            out += [
                f"Run: {what}, tuned preset.",
                "",
                f"- MSE {_f(f['mse_bar2'])} bar^2, worst overshoot "
                f"{_f(f['max_overshoot_pct'], '.2g')} %, mean delay {_f(f['mean_delay_ms'], '.3g')}"
                f" ms, dead zone crossed in <= {_f(f['max_dead_zone_crossing_ms'], '.3g')} ms.",
                f"- {paper}",
            ]
    if "fig13" in n:
        f = n["fig13"]
        head("fig13", "Fig. 13 - step response against the 15 Hz ideal")
        lines = []
        for name in ("tuned", "tuned for 15 Hz (bbw tune)", "paper"):
            v = f[name]
            rise = ", ".join(_f(_step(v, k, "rise_ms"), ".3g") for k in v["steps"])
            over = ", ".join(_f(_step(v, k, "overshoot_pct"), ".2g") for k in v["steps"])
            lines.append(f"- {name}: 10-90 % rise {rise} ms, overshoot {over} %; sweep "
                         f"bandwidth {_f(v['sweep_bandwidth_hz'])} Hz, peak "
                         f"{_f(v['sweep_peak_db'], '.2g')} dB; current saturated "
                         f"{_f(v['current_saturated_pct'], '.2g')} % of the ticks.")
        out += [
            "Run: the `step` scenario (0 -> 10, 10 -> 5, 5 -> 10 bar); the ideal is p_ref "
            "through a 15 Hz first-order low-pass (10-90 % rise "
            f"{_f(f['ideal_15_hz']['rise_ms'][0], '.3g')} ms). Steps listed 0->10, 10->5, 5->10.",
            "",
            *lines,
            "- The 15 Hz design of `bbw tune` meets 15 Hz on the small-signal sweep, yet its "
            "steps rise slower than the ideal: the planner's large-signal motion is "
            "bounded by the planning current, so the loop is not a first-order system. The "
            "default tuned preset is close to the ideal on steps and twice as fast on the "
            "sweep. The paper's design is slower on steps than its nominal 15 Hz because the "
            "current saturates.",
        ]
    if "fig14" in n:
        f = n["fig14"]
        head("fig14", "Fig. 14 - adaptation")
        errs = "; ".join(f"{e['event']}: {_f(e['a_err_pct'], '+.2g')} / "
                         f"{_f(e['b_err_pct'], '+.2g')} %" for e in f["estimates_at_event_end"])
        out += [
            "Run: the `adaptation` scenario, six 10-bar events from a* = 0.4 a, b* = 2.5 b "
            "(k1 = 0.4, k2 = 2.5), with and without the estimator.",
            "",
            f"- MSE per event [bar^2]: adaptive {', '.join(_f(v) for v in f['mse_adaptive_bar2'])}"
            f"; estimator off {', '.join(_f(v) for v in f['mse_fixed_bar2'])}.",
            f"- Estimate errors at each event's end (a / b): {errs}.",
            "- Paper: k1 and k2 converge over several events, passing through negative values. "
            "Ours converge within the first event (with a transient dip of k1), then creep; "
            "the model-following correction keeps even the non-adaptive MSE low.",
        ]
    if "fig15" in n:
        f = n["fig15"]
        head("fig15", "Fig. 15 - knock-off against nominal tracking")
        out += [
            "Run: the `knock-off` scenario: a nominal event, one with the map dilated 1.4x "
            "(k1 = 1.96, k2 = 1.4 for a controller that knew the nominal map), a nominal one "
            "again; tuned preset with and without the estimator.",
            "",
            f"- MSE per event [bar^2]: adaptive "
            f"{', '.join(_f(v, '.3g') for v in f['mse_per_event_bar2'])}; estimator off "
            f"{', '.join(_f(v, '.3g') for v in f['mse_per_event_estimator_off_bar2'])}. Peak "
            f"excess in the knock-off event {_f(f['knock_off_peak_excess_pct'], '.2g')} %.",
            "- **Difference from the paper**: the paper reports good robustness. Ours tracks "
            "the knock-off well *without* adaptation; with it, the RLS estimate runs to its "
            "clamps during the knock-off (b* at its 0.05 floor) and stays wrong into the next "
            "nominal event (a* at its 20 ceiling), which is then the worst tracked. The loop "
            "stays bounded throughout; the estimator, not the loop, is the weak point (its "
            "excitation test, clamps and forgetting need a look).",
        ]
    if "fig16" in n:
        f = n["fig16"]
        x9 = f["position_at_9_bar_mm"]
        head("fig16", "Fig. 16 - position-pressure curve in the knock-off event")
        out += [
            "Run: the same `knock-off` run, measured x against p at 200 Hz.",
            "",
            f"- At 9 bar the piston is {_f(x9[0] - f['x_dz_mm'], '.3g')} mm past x_dz in the "
            f"nominal event and {_f(x9[1] - f['x_dz_mm'], '.3g')} mm in the knock-off one "
            f"({_f((x9[1] - f['x_dz_mm']) / (x9[0] - f['x_dz_mm']), '.3g')}x, the dilation is "
            f"{_f(f['dilation'], '.3g')}x): the curve moves along the position axis as the "
            "paper's Fig. 16 shows.",
        ]
    return out


def report_markdown(outputs: list[FigureOutput], overrides: dict[str, Any] | None = None) -> str:
    """The report: a summary table of the paper's claims beside ours, then a section
    per figure."""
    n = {o.id: o.numbers for o in outputs}
    files = {o.id: o.path.name for o in outputs}
    setting = ("default parameters" if not overrides else
               "overrides " + ", ".join(f"`{k}={v}`" for k, v in overrides.items()))
    lines = [
        "# The paper's figures from our own runs",
        "",
        f"Generated by `bbw figures` (bbw {package_version()}, {setting}): simulated "
        "plant with the paper's Table II, the `tuned` controller preset unless a figure says "
        "otherwise. Every number below comes from the run behind its figure; rerun the "
        "command to regenerate both.",
        "",
        "Figures: " + ", ".join(f"[{o.title}]({files[o.id]})" for o in outputs),
    ]
    rows = _summary(n)
    if rows:
        lines += ["", "## The paper's claims beside ours", "",
                  "| paper | ours | verdict |", "|---|---|---|", *rows]
    lines += _sections(n, files)
    return "\n".join(lines) + "\n"


def write_report(outputs: list[FigureOutput], out_dir: Path,
                 overrides: dict[str, Any] | None = None) -> Path:
    """Write ``out_dir/report.md``; returns its path."""
    path = Path(out_dir) / "report.md"
    path.write_text(report_markdown(outputs, overrides))
    return path

