"""``bbw analyze robustness``: the Monte-Carlo robustness campaign of
:mod:`bbw.sessions.robustness` on the batch engine.

``bbw analyze robustness [--plants N] [--seed N] [--scenario NAME]... [--workers N]
[--scheduler tcp://HOST:PORT] [--dask] [--out DIR] [--worst K] [--set NAME=VALUE]...
[--set-range NAME=LO:HI]... [--json]``

(With ``--uncertainty U`` the command is the worst-case campaign over a named set,
:mod:`bbw.sessions.cli.worst_case`.)

Draws ``N`` plants (default 1000) and runs every ``--scenario`` (default
``sharp-braking`` and ``adaptation``) on each, one job per run through
:func:`bbw.sessions.batch.run_batch` (a local pool, a Dask ``LocalCluster`` with
``--dask`` or a running scheduler). ``--set`` changes the base tree the spreads start
from (the map and ``K_damp`` are scaled from it; the lag, play and current limit are
drawn and cannot be set); ``--set-range NAME=LO:HI`` changes a spread of
:data:`bbw.sessions.robustness.SPREADS` (in its unit). Per scenario it reports the runs
inside and outside the sector the sampled-data certificate covers, the runs the
continuous certificate covers, and the ``K`` worst runs (``--worst``, default 5); with
``--out DIR`` those are run again and saved as session telemetry
(``DIR/<scenario>__plant<NNNN>.mcap``, the parameter tree in the ``bbw.session``
metadata). A progress bar shows on a terminal.

Exit status 0 when every job ran and every run inside the sampled certificate is
bounded, 1 otherwise, 2 on bad usage (one line on stderr naming the option).
Registered under ``bbw analyze`` by :func:`bbw.sessions.cli.analyze.add_parser`.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import bbw.sessions.boundedness as bnd
import bbw.sessions.robustness as rob
from bbw.core.errors import ParameterError
from bbw.core.params import Params, PlantParams, with_overrides
from bbw.sessions.batch import LapJob, run_batch
from bbw.sessions.cli import common
from bbw.sessions.cli import worst_case as wcli
from bbw.sessions.cli.replay import run_with_progress
from bbw.sessions.io.json_safe import dumps
from bbw.sessions.scenarios import SCENARIOS, scenario_names
from bbw.sessions.uncertainty import UNCERTAINTY_SETS

__all__ = ["Plan", "add_parser", "campaign_document", "campaign_text", "cmd_robustness",
           "plan_campaign", "session_name"]

#: Defaults of ``--plants`` and ``--worst``.
DEFAULT_PLANTS = 1000
DEFAULT_WORST = 5


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``robustness`` to the subcommands of ``bbw analyze``."""
    r = subparsers.add_parser(
        "robustness", help="Monte-Carlo campaign over plant spreads, against the certificates",
        description="Run scenarios on random plants (map scale, lag, damping, play, current "
                    "limit) and check that every run the sampled certificate covers is bounded.",
    )
    r.add_argument("--plants", metavar="N",
                   help=f"plants to draw (default {DEFAULT_PLANTS}; with --uncertainty "
                        f"{wcli.DEFAULT_PLANTS}, plus the nominal plant and the corners)")
    r.add_argument("--uncertainty", choices=sorted(UNCERTAINTY_SETS), metavar="SET",
                   help="campaign over a named uncertainty set (U: docs/design.md §3.1): "
                        "step, sweep and knock-off on every plant, the worst case of every "
                        "racing figure against its target")
    r.add_argument("--set-range", action="append", default=[], metavar="NAME=LO:HI",
                   help="change a range of the campaign, in its unit, e.g. "
                        "--set-range pressure_lag_s=0.002:0.012")
    r.add_argument("--markdown", action="store_true",
                   help="with --uncertainty: print only the worst-case table (markdown)")
    r.add_argument("--plot", type=Path, metavar="FILE.png",
                   help="with --uncertainty: draw every plant's figures against its lag and "
                        "play, with the targets (PNG)")
    r.add_argument("--seed", default="0", metavar="N", help="seed of the draw (default 0)")
    r.add_argument("--scenario", action="append", metavar="NAME",
                   help="scenario to run on every plant (repeatable; default "
                        + " and ".join(rob.DEFAULT_SCENARIOS) + ")")
    r.add_argument("--workers", metavar="N",
                   help="worker processes (default: all cores); with --dask, LocalCluster size")
    r.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run on the workers of this Dask scheduler (--out must be valid there)")
    r.add_argument("--dask", action="store_true",
                   help="run on a local Dask cluster (distributed.LocalCluster)")
    r.add_argument("--out", type=Path, metavar="DIR",
                   help="save the worst runs of each scenario here as telemetry MCAPs")
    r.add_argument("--worst", default=str(DEFAULT_WORST), metavar="K",
                   help=f"worst runs to list (and save) per scenario (default {DEFAULT_WORST})")
    common.add_set_option(r, "override the base parameters, e.g. --set plant.x_dz_mm=2.2")
    r.add_argument("--json", action="store_true", help="print one JSON document")
    r.set_defaults(func=cmd_robustness)
    return r


# --- the plan -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Plan:
    """Everything the campaign will run, checked before anything runs."""

    plants: tuple[rob.PlantDraw, ...]
    spreads: tuple[rob.Spread, ...]
    scenarios: tuple[str, ...]
    overrides: dict[str, str]
    base: PlantParams
    seed: int
    worst: int
    out_dir: Path | None
    mode: dict[str, Any]

    def job(self, plant: rob.PlantDraw, scenario: str, out_path: str | None = None) -> LapJob:
        """The job of ``plant`` in ``scenario``: the draw is its grid point."""
        overrides: dict[str, str | float | bool] = dict(self.overrides)
        grid_point: dict[str, str | float | bool] = dict(plant.overrides(self.base))
        return LapJob(scenario=scenario, overrides=overrides, grid_point=grid_point,
                      out_path=out_path)


def _base(overrides: dict[str, str]) -> Params:
    drawn = sorted(set(overrides) & set(rob.DRAWN_PARAMETERS))
    if drawn:
        raise common.UsageError(f"--set {drawn[0]}: the campaign draws it; it cannot be set")
    try:
        params = with_overrides(Params(), overrides)
    except ParameterError as exc:
        raise common.UsageError(f"--set {exc}") from None
    if params.controller.strategy != "adaptive-cascade":
        raise common.UsageError(
            f"--set controller.strategy={params.controller.strategy}: the certificates "
            "cover the adaptive cascade only"
        )
    return params


def plan_campaign(args: argparse.Namespace) -> Plan:
    """The checked plan of the command; :class:`bbw.sessions.cli.main.UsageError` on bad usage."""
    mode = wcli.campaign_mode(args)
    n = common.parse_int("--plants", args.plants or str(DEFAULT_PLANTS), minimum=1)
    seed = common.parse_int("--seed", args.seed, minimum=0)
    worst = common.parse_int("--worst", args.worst, minimum=0)
    scenarios = tuple(dict.fromkeys(args.scenario or rob.DEFAULT_SCENARIOS))
    for name in scenarios:
        if name not in SCENARIOS:
            raise common.UsageError(
                f"--scenario {name!r}: unknown; known: {', '.join(scenario_names())}")
    overrides = common.parse_overrides(args.set)
    base = _base(overrides).plant
    for option, given in (("--markdown", args.markdown), ("--plot", args.plot is not None)):
        if given:
            raise common.UsageError(f"{option}: only with --uncertainty")
    spreads = _spreads(args.set_range)
    plants = rob.sample_plants(n, seed, spreads)
    for plant in plants:  # a --set base may push a scaled map or damping off its bounds
        try:
            with_overrides(Params(), {**overrides, **plant.overrides(base)})
        except ParameterError as exc:
            raise common.UsageError(
                f"--set: plant {plant.index} of the draw has {exc}") from None
    out_dir = None if args.out is None else common.created_dir("--out", args.out)
    return Plan(plants, spreads, scenarios, overrides, base, seed, worst, out_dir, mode)


def _spreads(items: list[str]) -> tuple[rob.Spread, ...]:
    """:data:`bbw.sessions.robustness.SPREADS` with the ``--set-range`` changes."""
    spreads = {s.field: s for s in rob.SPREADS}
    for name, (lo, hi) in wcli.range_changes(items).items():
        if name not in spreads:
            raise common.UsageError(f"--set-range {name!r}: not a spread of the campaign; "
                                     f"its spreads: {', '.join(spreads)}")
        if spreads[name].log and lo <= 0:
            raise common.UsageError(
                f"--set-range {name}={lo:g}:{hi:g}: a log-uniform range must be positive")
        spreads[name] = dataclasses.replace(spreads[name], lo=lo, hi=hi)
    return tuple(spreads.values())


def session_name(scenario: str, plant: rob.PlantDraw) -> str:
    """``sharp-braking__plant0042.mcap``."""
    return f"{scenario}__plant{plant.index:04d}.mcap"


# --- running ------------------------------------------------------------------------------


def _save_worst(
    plan: Plan, worst: dict[str, list[rob.RunRecord]]
) -> tuple[dict[str, list[rob.RunRecord]], list[dict[str, Any]]]:
    """Run the worst runs again (one batch) with ``--out`` files: the records with their
    session files, and the failures of those runs."""
    assert plan.out_dir is not None
    picked = [r for records in worst.values() for r in records]
    jobs = [plan.job(r.plant, r.scenario, str(plan.out_dir / session_name(r.scenario, r.plant)))
            for r in picked]
    saved: dict[str, list[rob.RunRecord]] = {name: [] for name in worst}
    failures = []
    for record, outcome in zip(picked, run_batch(jobs, **plan.mode), strict=True):
        if outcome.ok:
            record = dataclasses.replace(record, session=outcome.out_path)
        else:
            failures.append({"plant": record.plant.index, "scenario": record.scenario,
                             "error": f"saving the session: {outcome.error}"})
        saved[record.scenario].append(record)
    return saved, failures


def campaign_document(plan: Plan, records: list[rob.RunRecord], worst: dict[str, list],
                      failures: list[dict[str, Any]], elapsed_s: float) -> dict[str, Any]:
    """The ``--json`` document: per scenario :func:`bbw.sessions.robustness.scenario_summary`,
    the ``worst`` runs and every run inside the sampled certificate that is not bounded
    (``unbounded_inside``, which the target wants empty), as
    :meth:`bbw.sessions.robustness.RunRecord.as_dict`."""
    scenarios = {}
    for name in plan.scenarios:
        mine = [r for r in records if r.scenario == name]
        scenarios[name] = {
            **rob.scenario_summary(mine),
            "worst": [r.as_dict(plan.base) for r in worst[name]],
            "unbounded_inside": [r.as_dict(plan.base) for r in mine if r.inside and not r.bounded],
        }
    return {
        "plants": len(plan.plants), "seed": plan.seed, "scenarios_run": list(plan.scenarios),
        "set": plan.overrides, "runs": len(records), "elapsed_s": elapsed_s,
        "spreads": [{"field": s.field, "lo": s.lo, "hi": s.hi, "unit": s.unit,
                     "law": "log-uniform" if s.log else "uniform"} for s in plan.spreads],
        "definitions": {
            "pressure_margin_bar": bnd.PRESSURE_MARGIN_BAR,
            "oscillation_bound_bar": bnd.OSCILLATION_BOUND_BAR,
            "limit_fraction": bnd.LIMIT_FRACTION, "min_segment_s": bnd.MIN_SEGMENT_S,
            "end_window_max_s": bnd.END_WINDOW_MAX_S,
            "inside": "the sampled-data certificate holds on the smallest sector holding "
                      "the run's k1, k2, k3 (and 1 with the estimator on)",
        },
        "target_met": rob.target_met(records) and not failures,
        "scenarios": scenarios,
        "failures": [{"plant": r.plant.index, "scenario": r.scenario, "error": r.error}
                     for r in records if not r.ok] + failures,
    }


# --- text ---------------------------------------------------------------------------------


def _g(value: Any, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value:.{digits}g}"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(r[k]) for r in [header, *rows]) for k in range(len(header))]
    return ["  " + "  ".join(c.ljust(w) if k == 0 else c.rjust(w)
                             for k, (c, w) in enumerate(zip(row, widths, strict=True))).rstrip()
            for row in [header, *rows]]


def _group_row(label: str, stats: dict[str, Any]) -> list[str]:
    def worst(key: str) -> str:
        w = stats[key]
        return "-" if w["value"] is None else f"{_g(w['value'])} (#{w['plant']})"

    fraction = stats["fraction_bounded"]
    return [label, str(stats["runs"]), "-" if fraction is None else f"{100 * fraction:.1f}",
            worst("worst_overshoot_pct"), worst("worst_mse_bar2"),
            worst("worst_dead_zone_crossing_ms")]


def _worst_rows(worst: list[dict[str, Any]]) -> list[str]:
    header = ["plant", "k", "T_i [ms]", "K_damp [N s/m]", "play [mm]", "I_max [A]", "inside",
              "bounded", "MSE [bar^2]", "overshoot [%]", "crossing [ms]", "faults detected",
              "session"]
    rows, why = [], []
    for w in worst:
        d, p, k = w["draw"], w["params"], w["kpis"]
        rows.append([f"#{w['plant']}", _g(d["map_scale"], 3), _g(1e3 * d["pressure_lag_s"], 3),
                     _g(p["plant.damping_n_s_per_m"]), _g(d["hysteresis_mm"], 2),
                     _g(d["current_limit_a"], 3),
                     "yes" if w["certificate"]["inside_sampled"] else "no",
                     "yes" if w["bounded"] else "NO", _g(k["mse_bar2"]),
                     _g(k["max_overshoot_pct"]), _g(k["max_dead_zone_crossing_ms"]),
                     "+".join(w["faults_detected"]) or "-", w["session"] or "-"])
        why += [f"    #{w['plant']}: {reason}" for reason in w["boundedness"]["reasons"]]
    return _table(header, rows) + why


def _unbounded_line(run: dict[str, Any]) -> str:
    d, reasons = run["draw"], run["boundedness"]["reasons"]
    more = f" (+{len(reasons) - 1} more)" if len(reasons) > 1 else ""
    return (f"    #{run['plant']} k={_g(d['map_scale'], 3)} T_i={_g(1e3 * d['pressure_lag_s'], 3)}"
            f" ms K_damp x{_g(d['damping_factor'], 3)}: {reasons[0]}{more}; faults detected: "
            f"{'+'.join(run['faults_detected']) or 'none'}")


def campaign_text(doc: dict[str, Any]) -> str:
    """The human report of :func:`campaign_document`."""
    spreads = ", ".join(
        f"{s['field']} {s['lo']:g}-{s['hi']:g}{'' if s['unit'] == '1' else ' ' + s['unit']}"
        f" ({s['law']})" for s in doc["spreads"])
    d = doc["definitions"]
    lines = [
        f"robustness: {doc['plants']} plants x {len(doc['scenarios_run'])} scenarios = "
        f"{doc['runs']} runs in {doc['elapsed_s']:.1f} s, seed {doc['seed']}",
        f"spreads: {spreads}",
        f"bounded: finite, p <= peak p_ref + {d['pressure_margin_bar']:g} bar, and at the end "
        f"of every hold/rest no +-{100 * d['limit_fraction']:g} % current-limit cycle and an "
        f"oscillation under {d['oscillation_bound_bar']:g} bar",
        f"inside: {d['inside']}",
    ]
    header = ["group", "runs", "bounded [%]", "worst overshoot [%]", "worst MSE [bar^2]",
              "worst crossing [ms]"]
    for name, s in doc["scenarios"].items():
        lines += [
            "",
            f"{name}: {s['runs']} runs, {s['failed']} failed; inside the sampled certificate "
            f"{_pct(s['fraction_inside_sampled'])}, inside the continuous one "
            f"{_pct(s['fraction_inside_continuous'])}",
            *_table(header, [
                _group_row("inside (sampled)", s["inside"]),
                _group_row("outside (sampled)", s["outside"]),
                _group_row("inside (continuous)", s["inside_continuous"]),
            ]),
        ]
        failed = Counter(s["inside"]["failed_checks"]) + Counter(s["outside"]["failed_checks"])
        if failed:
            lines.append("  checks failed: " + ", ".join(
                f"{check} in {n} runs" for check, n in failed.items()))
        faults = Counter(s["inside"]["faults_detected"]) + Counter(s["outside"]["faults_detected"])
        if faults:
            lines.append("  faults the supervisor detected: " + ", ".join(
                f"{fault} in {n} runs" for fault, n in faults.items()))
        if s["unbounded_inside"]:
            lines.append(f"  UNBOUNDED inside the sampled certificate: {len(s['unbounded_inside'])}"
                         " runs")
            lines += [_unbounded_line(r) for r in s["unbounded_inside"]]
        if s["worst"]:
            lines += ["", f"  worst {len(s['worst'])} (unbounded first, then by MSE)",
                      *_worst_rows(s["worst"])]
    if doc["failures"]:
        lines += ["", "failures"]
        lines += [f"  plant #{f['plant']} {f['scenario']}: {f['error']}" for f in doc["failures"]]
    lines += ["", "target (every run inside the sampled certificate bounded, no job failed): "
              + ("MET" if doc["target_met"] else "NOT MET")]
    return "\n".join(lines)


def _pct(fraction: float | None) -> str:
    return "-" if fraction is None else f"{100 * fraction:.1f} %"


# --- the command --------------------------------------------------------------------------


def cmd_robustness(args: argparse.Namespace) -> int:
    """``bbw analyze robustness``; returns the exit status."""
    if args.uncertainty is not None:
        return wcli.cmd_worst_case(args)
    try:
        plan = plan_campaign(args)
    except (common.UsageError, ParameterError) as exc:
        print(f"bbw: error: {exc}", file=sys.stderr)
        return common.EXIT_USAGE
    pairs = [(plant, name) for plant in plan.plants for name in plan.scenarios]
    jobs = [plan.job(plant, name) for plant, name in pairs]
    try:
        outcomes, elapsed_s = run_with_progress(jobs, unit="runs", _task=rob.campaign_task,
                                                **plan.mode)
        records = [rob.run_record(plant, name, o)
                   for (plant, name), o in zip(pairs, outcomes, strict=True)]
        worst = {name: rob.worst_records([r for r in records if r.scenario == name], plan.worst)
                 for name in plan.scenarios}
        failures: list[dict[str, Any]] = []
        if plan.out_dir is not None:
            worst, failures = _save_worst(plan, worst)
    except (OSError, TimeoutError) as exc:  # the Dask scheduler cannot be reached
        print(f"bbw: error: cannot run the campaign: {exc}", file=sys.stderr)
        return common.EXIT_FAILED
    doc = campaign_document(plan, records, worst, failures, elapsed_s)
    print(dumps(doc) if args.json else campaign_text(doc))
    return common.EXIT_OK if doc["target_met"] else common.EXIT_FAILED
