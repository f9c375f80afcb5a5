"""``bbw analyze identify``: identification as in the paper's Sections III-IV
(docs/design.md §4.6), registered by :func:`bbw.sessions.cli.analyze.add_parser`.

``bbw analyze identify [ramp|frf-position|frf-pressure|design|all] [--from FILE.mcap]
[--seed N] [--set NAME=VALUE]... [--json]``

On the simulated plant (its experiments, :mod:`bbw.core.analysis.experiments`) or
``--from`` a session telemetry MCAP or a lever file that carries measured
``/bbw/telemetry`` (``x_mm``, ``p_bar``, ``i_a``; ``x_ref_mm`` for the pressure
responses, ``t_s``). The fits know what the controller knows: the model
(``controller.model.*``, from ``--set`` or the session's parameter tree) and the
measurements; the position -> pressure part runs first, so that the gray-box damping
fit takes the measured hydraulic lag. On the simulated plant the document also carries
the plant's true values beside the fits (``plant``, ``*_error_pct``), for comparison.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

import bbw.core.analysis.experiments as exps
import bbw.core.analysis.identification as ident
from bbw.core.analysis.design import design_from_identification, identified_plant
from bbw.core.errors import ParameterError
from bbw.core.params import Params, with_overrides
from bbw.sessions.cli import common
from bbw.sessions.errors import SessionsError
from bbw.sessions.io.json_safe import dumps

__all__ = [
    "IDENTIFY_PARTS", "LogColumnsError", "cmd_identify", "identify_from_log",
    "identify_simulated", "load_log_columns", "params_from", "usage",
]

#: What ``bbw analyze identify`` can do.
IDENTIFY_PARTS = ("ramp", "frf-position", "frf-pressure", "design", "all")
#: Columns each part needs from a log.
NEEDED_COLUMNS = {
    "ramp": ("x_mm", "p_bar"),
    "frf-position": ("t_s", "i_a", "x_mm"),
    "frf-pressure": ("t_s", "p_bar"),
}


class LogColumnsError(SessionsError, ValueError):
    """A log that lacks a column an analysis needs."""


def usage(message: str) -> int:
    """Print ``bbw: error: message`` on stderr; the usage exit status."""
    print(f"bbw: error: {message}", file=sys.stderr)
    return common.EXIT_USAGE


def params_from(overrides: list[str], base: Params | None = None) -> Params:
    """``base`` (default the defaults) with the ``--set`` overrides."""
    return with_overrides(base or Params(), common.parse_overrides(overrides))


def load_log_columns(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Numeric columns of the measured telemetry in ``path`` and the session's flat
    parameters (empty for a lever file).

    A session telemetry file (:func:`bbw.sessions.io.telemetry_mcap.read_telemetry_mcap`) is
    tried first, then a lever file carrying measured ``/bbw/telemetry``
    (:func:`bbw.sessions.io.lever.read_lever`), which may hold any subset of the columns.
    """
    from bbw.sessions.errors import LeverFileError, TelemetryFileError
    from bbw.sessions.io.lever import read_lever
    from bbw.sessions.io.telemetry_mcap import read_telemetry_mcap

    try:
        tf = read_telemetry_mcap(path)
    except TelemetryFileError as first:
        try:
            ref = read_lever(path)
        except (LeverFileError, ValueError):
            raise first from None
        if ref.measured is None:
            raise first from None
        return dict(ref.measured), {}
    columns = {k: v for k, v in tf.columns.items() if v.dtype.kind == "f"}
    params = tf.session.get("params")
    return columns, params if isinstance(params, dict) else {}


def _require(columns: dict[str, np.ndarray], names: tuple[str, ...], part: str, src: str) -> None:
    missing = [n for n in names if n not in columns]
    if missing:
        raise LogColumnsError(
            f"{src}: identify {part} needs the column(s) {', '.join(missing)}, which the "
            f"log does not carry (it has {', '.join(sorted(columns)) or 'none'})"
        )
    for n in names:
        bad = ~np.isfinite(columns[n])
        if bad.all():
            raise LogColumnsError(f"{src}: column {n} holds no numbers (all null)")


def _map_truth(params: Params) -> dict[str, float]:
    plant = params.plant
    return {"x_dz_mm": plant.x_dz_mm, "a_bar_per_mm2": plant.a_bar_per_mm2,
            "b_bar_per_mm": plant.b_bar_per_mm, "hysteresis_width_mm": 2 * plant.hysteresis_mm}


def _errors_pct(found: dict[str, Any], truth: dict[str, float]) -> dict[str, float]:
    return {f"{k}_error_pct": 100 * (found[k] / v - 1) for k, v in truth.items() if v != 0}


def _frfs(records: list[exps.ExperimentRecord], *, inp: str, out: str, unit: str,
          f_max_hz: float) -> list[ident.WorkingPointFrf]:
    result = []
    for r in records:
        resp = ident.estimate_frf(getattr(r, inp), getattr(r, out), fs_hz=r.fs_hz, f_min_hz=0.5,
                            f_max_hz=f_max_hz, segment_s=r.period_s, lines_hz=r.lines_hz,
                            periodic=True)
        result.append(ident.WorkingPointFrf(r.working_point_mm, resp, unit))
    return result


def _position_doc(
    frfs: list[ident.WorkingPointFrf], params: Params, fits: dict[str, Any], *, truth: bool
) -> dict[str, Any]:
    """The gray-box fit on the model (``controller.model``) with the measured hydraulic
    lag when the pressure part ran (the model's otherwise); ``truth`` adds the simulated
    plant's values beside it, for comparison only."""
    hydraulic = fits.get("hydraulic")
    lag_s = None if hydraulic is None else hydraulic.lag_s
    damping = ident.fit_damping(frfs, params.controller.model, lag_s=lag_s)
    doc: dict[str, Any] = {"damping": damping.as_dict(), "frfs": [f.as_dict() for f in frfs],
                           "lag_source": "model" if lag_s is None else "measured"}
    if len(frfs) >= 2:
        hi, f_hi = ident.frf_spread_db(frfs, 15.0, 100.0)
        lo, f_lo = ident.frf_spread_db(frfs, 0.5, 5.0)
        doc.update(spread_15_100_hz_db=hi, spread_15_100_hz_at_hz=f_hi,
                   spread_below_5_hz_db=lo, spread_below_5_hz_at_hz=f_lo)
    if truth:
        p = params.plant
        doc["plant"] = {
            "damping_n_s_per_m": p.damping_n_s_per_m, "mass_kg": p.equivalent_mass_kg,
            "slope_bar_per_mm": [2 * p.a_bar_per_mm2 * (x - p.x_dz_mm) + p.b_bar_per_mm
                                 for x in damping.working_points_mm],
        }
        doc["damping_error_pct"] = 100 * (damping.damping_n_s_per_m / p.damping_n_s_per_m - 1)
    return doc


def identify_simulated(params: Params, part: str, *, seed: int = 0) -> dict[str, Any]:
    """Run the identification experiments on the simulated plant and fit the models."""
    want = {part} if part != "all" else set(IDENTIFY_PARTS)
    if part == "design":
        want |= {"ramp", "frf-position", "frf-pressure"}
    doc: dict[str, Any] = {"source": "simulation", "part": part}
    fits: dict[str, Any] = {}
    if "ramp" in want:
        rec = exps.ramp_experiment(with_overrides(params, {"scenario.seed": seed}))
        mf = ident.fit_quasi_static_map(rec["x_mm"], rec["p_bar"], rec["i_a"])
        fits["map"] = mf
        d = mf.as_dict()
        doc["ramp"] = {**d, "plant": _map_truth(params), **_errors_pct(d, _map_truth(params))}
    if "frf-pressure" in want:  # first: the damping fit takes its measured lag
        recs = exps.position_pressure_experiment(params, seed=seed)
        ref = ident.fit_hammerstein(_frfs(recs, inp="x_ref_mm", out="p_bar", unit="bar/mm",
                                    f_max_hz=100.0))
        hyd = ident.fit_hammerstein(_frfs(recs, inp="x_mm", out="p_bar", unit="bar/mm",
                                    f_max_hz=100.0))
        fits["hammerstein"], fits["hydraulic"] = ref, hyd
        p = params.plant
        doc["frf_pressure"] = {
            "hammerstein": ref.as_dict(),
            "hydraulic": hyd.as_dict(),
            "plant": {"lag_ms": 1e3 * p.pressure_lag_s,
                      "slope_bar_per_mm": [2 * p.a_bar_per_mm2 * (x - p.x_dz_mm)
                                           + p.b_bar_per_mm for x in ref.working_points_mm]},
        }
    if "frf-position" in want:
        recs = exps.current_position_experiment(params, seed=seed)
        frfs = _frfs(recs, inp="i_a", out="x_mm", unit="mm/A", f_max_hz=200.0)
        doc["frf_position"] = _position_doc(frfs, params, fits, truth=True)
        fits["damping"] = doc["frf_position"]["damping"]["damping_n_s_per_m"]
    if part in ("design", "all"):
        doc["design"] = _design(params, fits)
    return doc


def _design(params: Params, fits: dict[str, Any]) -> dict[str, Any]:
    model = identified_plant(
        params.controller.model, map_fit=fits["map"], damping_n_s_per_m=fits["damping"],
        lag_s=fits["hydraulic"].lag_s,
    )
    report = design_from_identification(
        model, working_points_mm=fits["hammerstein"].working_points_mm,
        ti_star_s=fits["hammerstein"].lag_s,
        position_crossover_hz=params.controller.position_crossover_hz,
        pressure_bandwidth_hz=params.controller.pressure_bandwidth_hz,
    )
    return report.as_dict()


def _rate_hz(t_s: np.ndarray, src: str) -> float:
    dt = np.diff(t_s)
    if dt.size == 0 or not np.all(dt > 0):
        raise LogColumnsError(f"{src}: t_s must increase")
    return float(1.0 / np.median(dt))


#: Share of the input's variance that must lie in the band of a response from a log.
_MIN_BAND_POWER = 0.01


def _log_frf(u: np.ndarray, y: np.ndarray, fs: float, f_max_hz: float) -> Any:
    from scipy import signal

    duration = len(u) / fs
    segment = min(2.0, duration / 4)
    if segment * fs < 16:
        raise ident.IdentificationError(f"the log is too short ({duration:.3g} s) for a response")
    f_lo, f_hi = max(1.0 / segment, 0.5), min(f_max_hz, 0.45 * fs)
    # in-band power left after removing each segment's trend, against the variance:
    # a slow ramp or a held value carries none however clean the record is
    f, pxx = signal.welch(u, fs=fs, nperseg=int(segment * fs), detrend="linear")
    band = (f >= f_lo) & (f <= f_hi)
    share = float(pxx[band].sum() * (f[1] - f[0]) / max(float(np.var(u)), 1e-300))
    if share < _MIN_BAND_POWER:
        raise ident.IdentificationError(
            f"the input carries {100 * share:.2g} % of its power in {f_lo:.3g}-{f_hi:.3g} Hz: "
            "no excitation to estimate a response from (a sweep or multisine is needed)"
        )
    return ident.estimate_frf(u, y, fs_hz=fs, f_min_hz=f_lo, f_max_hz=f_hi, segment_s=segment,
                        min_coherence=0.5)


def identify_from_log(
    columns: dict[str, np.ndarray], params: Params, part: str, *, source: str
) -> dict[str, Any]:
    """Fit the models to measured columns (mm, bar, A, s).

    ``ramp`` needs ``x_mm, p_bar`` (``i_a`` splits the branches if present);
    ``frf-position`` needs ``t_s, i_a, x_mm`` (one working point: the log's mean
    position); ``frf-pressure`` needs ``t_s, p_bar`` and ``x_ref_mm`` or ``x_mm``;
    ``design`` needs all three. With ``all``, each part is tried on its own and one that
    the log cannot give is reported as ``{"error": ...}`` (an error is raised only if
    none can be done).
    """
    doc: dict[str, Any] = {"source": source, "part": part}
    fits: dict[str, Any] = {}
    steps = (("ramp", "ramp", _log_ramp), ("frf-pressure", "frf_pressure", _log_pressure),
             ("frf-position", "frf_position", _log_position))
    wanted = [s for s in steps if part in (s[0], "all", "design")]
    errors: list[Exception] = []
    for name, key, run in wanted:
        try:
            _require(columns, NEEDED_COLUMNS[name], name, source)
            try:
                doc[key] = run(columns, params, fits, source)
            except ident.IdentificationError as exc:
                raise ident.IdentificationError(f"{source}: identify {name}: {exc}") from exc
        except (LogColumnsError, ident.IdentificationError) as exc:
            if part != "all":
                raise
            errors.append(exc)
            doc[key] = {"error": str(exc)}
    if len(errors) == len(wanted):
        raise errors[0]
    if part in ("design", "all") and {"map", "damping", "hammerstein"} <= fits.keys():
        doc["design"] = _design(params, fits)
    elif part == "all":
        doc["design"] = {"error": "needs the ramp, frf-position and frf-pressure parts"}
    return doc


def _finite(columns: dict[str, np.ndarray], *names: str) -> list[np.ndarray]:
    keep = np.all([np.isfinite(columns[n]) for n in names], axis=0)
    return [columns[n][keep] for n in names]


def _log_ramp(columns: dict[str, np.ndarray], params: Params, fits: dict[str, Any],
              source: str) -> dict[str, Any]:
    if "i_a" in columns:
        x, p, i = _finite(columns, "x_mm", "p_bar", "i_a")
    else:
        (x, p), i = _finite(columns, "x_mm", "p_bar"), None
    fits["map"] = ident.fit_quasi_static_map(x, p, i)
    return fits["map"].as_dict()


#: Below this log rate the current moves too much between samples for the
#: current -> position response (the position loop runs at 1 kHz).
_MIN_POSITION_RATE_HZ = 500.0


def _log_position(columns: dict[str, np.ndarray], params: Params, fits: dict[str, Any],
                  source: str) -> dict[str, Any]:
    t, i, x = _finite(columns, "t_s", "i_a", "x_mm")
    fs = _rate_hz(t, source)
    frf = ident.WorkingPointFrf(float(np.mean(x)), _log_frf(i, x, fs, 100.0), "mm/A")
    doc = _position_doc([frf], params, fits, truth=False)
    doc["rate_hz"] = fs
    if fs < _MIN_POSITION_RATE_HZ:
        doc["warning"] = (
            f"the log is sampled at {fs:.3g} Hz: the current changes within a sample "
            "(position loop at 1 kHz), which biases the response and K_damp; log current "
            f"and position at {_MIN_POSITION_RATE_HZ:g} Hz or more"
        )
    fits["damping"] = doc["damping"]["damping_n_s_per_m"]
    return doc


def _log_pressure(columns: dict[str, np.ndarray], params: Params, fits: dict[str, Any],
                  source: str) -> dict[str, Any]:
    x_name = "x_ref_mm" if "x_ref_mm" in columns else "x_mm"
    if x_name not in columns:
        raise LogColumnsError(f"{source}: identify frf-pressure needs x_ref_mm or x_mm")
    t, xr, p = _finite(columns, "t_s", x_name, "p_bar")
    fs = _rate_hz(t, source)
    ref = ident.fit_hammerstein(
        [ident.WorkingPointFrf(float(np.mean(xr)), _log_frf(xr, p, fs, 40.0), "bar/mm")])
    fits["hammerstein"] = fits["hydraulic"] = ref
    doc: dict[str, Any] = {"input": x_name, "rate_hz": fs, "hammerstein": ref.as_dict()}
    if x_name != "x_mm" and "x_mm" in columns:
        t, x, p = _finite(columns, "t_s", "x_mm", "p_bar")
        hyd = ident.fit_hammerstein(
            [ident.WorkingPointFrf(float(np.mean(x)), _log_frf(x, p, fs, 40.0), "bar/mm")])
        fits["hydraulic"] = hyd
        doc["hydraulic"] = hyd.as_dict()
    return doc


def _session_params(flat: dict[str, Any]) -> Params:
    """What a session's parameter tree says a priori: the controller's model of the plant
    and the loops' targets (its ``plant.*``, the simulated truth, is not used; unknown or
    bad entries are skipped)."""
    params = Params()
    for name, value in flat.items():
        if name.startswith(("controller.model.", "controller.position_crossover",
                            "controller.pressure_bandwidth")):
            try:
                params = with_overrides(params, {name: value})
            except ParameterError:
                continue
    return params


def _g(value: Any) -> str:
    return "nan" if value is None or (isinstance(value, float) and math.isnan(value)) \
        else f"{value:.4g}"


def _identify_text(doc: dict[str, Any]) -> str:
    lines = [f"source: {doc['source']}"]
    for key in ("ramp", "frf_position", "frf_pressure", "design"):
        if isinstance(doc.get(key), dict) and "error" in doc[key]:
            lines.append(f"{key.replace('_', '-')}: not identified: {doc[key]['error']}")
            doc = {k: v for k, v in doc.items() if k != key}
    if "ramp" in doc:
        r = doc["ramp"]
        lines.append(
            f"map: x_dz {_g(r['x_dz_mm'])} mm, a {_g(r['a_bar_per_mm2'])} bar/mm^2, "
            f"b {_g(r['b_bar_per_mm'])} bar/mm, hysteresis width "
            f"{_g(r['hysteresis_width_mm'])} mm, residual {_g(r['rms_residual_bar'])} bar"
        )
        if "plant" in r:
            t = r["plant"]
            lines.append(
                f"     plant: x_dz {_g(t['x_dz_mm'])} mm, a {_g(t['a_bar_per_mm2'])}, "
                f"b {_g(t['b_bar_per_mm'])}, width {_g(t['hysteresis_width_mm'])} mm"
            )
    if "frf_position" in doc:
        f = doc["frf_position"]
        d = f["damping"]
        slopes = ", ".join(_g(v) for v in d["slope_bar_per_mm"])
        line = (f"current->position: K_damp {_g(d['damping_n_s_per_m'])} N s/m, mass "
                f"{_g(d['mass_kg'])} kg ({f['lag_source']} lag {_g(1e3 * d['lag_s'])} ms), "
                f"slopes {slopes} bar/mm at "
                f"{', '.join(_g(v) for v in d['working_points_mm'])} mm")
        if "plant" in f:
            line += (f" (plant K_damp {_g(f['plant']['damping_n_s_per_m'])}, mass "
                     f"{_g(f['plant']['mass_kg'])})")
        lines.append(line)
        if "warning" in f:
            lines.append(f"     warning: {f['warning']}")
        if "spread_15_100_hz_db" in f:
            lines.append(
                f"     responses agree within {_g(f['spread_15_100_hz_db'])} dB over "
                f"15-100 Hz and differ by up to {_g(f['spread_below_5_hz_db'])} dB below 5 Hz"
            )
    if "frf_pressure" in doc:
        h = doc["frf_pressure"]["hammerstein"]
        lines.append(
            f"x_ref->pressure (Hammerstein): T_i {_g(h['lag_ms'])} ms, slopes "
            f"{', '.join(_g(v) for v in h['slope_bar_per_mm'])} bar/mm"
        )
        hyd = doc["frf_pressure"].get("hydraulic")
        if hyd is not None:
            lines.append(f"     position->pressure (hydraulic lag): {_g(hyd['lag_ms'])} ms")
    if "design" in doc:
        d = doc["design"]
        for m in d["position"]:
            lines.append(
                f"position loop @ {_g(m['working_point_mm'])} mm: crossover "
                f"{_g(m['crossover_hz'])} Hz, PM {_g(m['phase_margin_deg'])} deg, GM "
                f"{_g(m['gain_margin_db'])} dB"
            )
        lines.append(
            f"pressure PI: k_p {_g(d['pressure_kp_rad_per_s'])} 1/s, T_i* "
            f"{_g(d['pressure_ti_ms'])} ms; continuous bandwidth "
            f"{_g(d['pressure_bandwidth_hz'])} Hz, PM {_g(d['pressure_phase_margin_deg'])} deg; "
            f"at 200 Hz: PM {_g(d['sampled_phase_margin_deg'])} deg, GM "
            f"{_g(d['sampled_gain_margin_db'])} dB"
        )
    return "\n".join(lines)


def cmd_identify(args: argparse.Namespace) -> int:
    """``bbw analyze identify``."""
    from bbw.sessions.errors import LeverFileError, TelemetryFileError

    try:
        if args.part not in IDENTIFY_PARTS:
            raise common.UsageError(
                f"unknown part {args.part!r}; expected one of {', '.join(IDENTIFY_PARTS)}"
            )
        seed = common.parse_int("--seed", args.seed)
        if args.source is None:
            doc = identify_simulated(params_from(args.set), args.part, seed=seed)
        else:
            columns, flat = load_log_columns(args.source)
            params = params_from(args.set, _session_params(flat))
            doc = identify_from_log(columns, params, args.part, source=args.source.name)
    except (common.UsageError, ParameterError, ident.IdentificationError, LogColumnsError,
            TelemetryFileError, LeverFileError) as exc:
        return usage(str(exc))
    print(dumps(doc) if args.json else _identify_text(doc))
    return common.EXIT_OK

