"""``bbw analyze robustness --uncertainty U``: the worst case of the racing figures over
an uncertainty set (:mod:`bbw.sessions.worst_case`, :mod:`bbw.sessions.uncertainty`).

``bbw analyze robustness --uncertainty U [--plants N] [--seed N] [--set-range
NAME=LO:HI]... [--set NAME=VALUE]... [--workers N] [--scheduler tcp://HOST:PORT]
[--dask] [--out DIR] [--plot FILE.png] [--markdown | --json]``

Runs the nominal plant, the corners of the set and ``N`` random plants (default 300)
through ``step``, ``sweep`` and ``knock-off`` on the batch engine and prints the worst
plant of every figure beside its target (``--markdown``: the README table). ``--set``
changes the base tree (the controller, or plant values the set does not draw);
``--set-range`` changes a range of the set. ``--out DIR`` runs the worst plant of every
figure again and saves its telemetry (``DIR/<scenario>__plant<NNNN>.mcap``; the
``--json`` figures name it as ``session``). ``--plot FILE.png`` draws every plant's figures
against its lag and play (:mod:`bbw.sessions.figures.campaign`). Exit 0 when every target is met, 1
otherwise (or when a run failed), 2 on bad usage.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import bbw.sessions.uncertainty as unc
import bbw.sessions.worst_case as wc
from bbw.core.errors import ParameterError
from bbw.core.params import Params, PlantParams, with_overrides
from bbw.sessions.batch import LapJob, run_batch
from bbw.sessions.cli import common
from bbw.sessions.cli.replay import batch_mode, check_mode, run_with_progress
from bbw.sessions.io.atomic import write_atomically
from bbw.sessions.io.json_safe import dumps

__all__ = ["DEFAULT_PLANTS", "WorstCasePlan", "campaign_mode", "cmd_worst_case",
           "plan_worst_case", "range_changes"]

#: Default ``--plants`` of a campaign over a set.
DEFAULT_PLANTS = 300


@dataclass(frozen=True)
class WorstCasePlan:
    """Everything the campaign will run, checked before anything runs."""

    uset: unc.UncertaintySet
    plants: tuple[unc.CampaignPlant, ...]
    overrides: dict[str, str]
    base: PlantParams
    seed: int
    mode: dict[str, Any]
    out_dir: Path | None
    plot: Path | None = None

    def job(self, plant: unc.CampaignPlant, scenario: str, out_path: str | None = None
            ) -> LapJob:
        overrides: dict[str, str | float | bool] = dict(self.overrides)
        grid_point: dict[str, str | float | bool] = dict(plant.overrides(self.uset, self.base))
        return LapJob(scenario=scenario, overrides=overrides, grid_point=grid_point,
                      out_path=out_path)

    def describe(self, index: int) -> str:
        """``#3 corner: T_i 10 ms, play 0.05 mm, ...`` (the values off the model's)."""
        plant = self.plants[index]
        parts = []
        for r in self.uset.ranges:
            value = plant.values.get(r.name, r.model)
            if plant.kind == "nominal" or math.isclose(value, r.model, rel_tol=1e-9):
                continue
            parts.append(_range_text(r, value))
        return f"#{index} {plant.kind}" + (": " + ", ".join(parts) if parts else "")


def _range_text(r: unc.UncertainRange, value: float) -> str:
    if r.factor:
        return f"{r.symbol} ×{value:.2f}"
    if r.spread.unit == "s":
        return f"{r.symbol} {1e3 * value:.3g} ms"
    if r.spread.unit == "mm" and r.spread.hi <= 0.01:  # a sensor's noise: micrometres
        return f"{r.symbol} {1e3 * value:.2g} µm"
    return f"{r.symbol} {value:.2g} {r.spread.unit}"


def range_changes(items: list[str]) -> dict[str, tuple[float, float]]:
    """``--set-range`` values as name -> (lo, hi); UsageError naming a bad one."""
    out = {}
    for item in items:
        try:
            name, lo, hi = unc.parse_range(item)
        except ValueError as exc:
            raise common.UsageError(f"--set-range {exc}") from None
        out[name] = (lo, hi)
    return out


def campaign_mode(args: argparse.Namespace) -> dict[str, Any]:
    """The :func:`bbw.sessions.batch.run_batch` keywords of ``--workers``, ``--scheduler``
    and ``--dask`` (checked; UsageError otherwise)."""
    check_mode(args)
    workers = (
        None if args.workers is None else common.parse_int("--workers", args.workers, minimum=1)
    )
    return batch_mode(workers=workers, scheduler=args.scheduler, dask=args.dask)


def plan_worst_case(args: argparse.Namespace) -> WorstCasePlan:
    """The checked plan; :class:`bbw.sessions.cli.common.UsageError` on bad usage."""
    mode = campaign_mode(args)
    n = common.parse_int("--plants", args.plants or str(DEFAULT_PLANTS), minimum=0)
    seed = common.parse_int("--seed", args.seed, minimum=0)
    if args.scenario:
        raise common.UsageError(
            "--scenario: a campaign over a set runs " + ", ".join(wc.SCENARIOS))
    uset = unc.UNCERTAINTY_SETS[args.uncertainty]
    try:
        uset = unc.with_ranges(uset, range_changes(args.set_range))
    except (KeyError, ValueError) as exc:
        raise common.UsageError(f"--set-range {exc.args[0]}") from None
    overrides = common.parse_overrides(args.set)
    drawn = sorted({f"plant.{leaf}" for r in uset.ranges for leaf in r.targets}
                   | set(uset.fixed))
    clash = sorted(set(overrides) & set(drawn))
    if clash:
        raise common.UsageError(f"--set {clash[0]}: the set {uset.name} draws it; "
                                 "change its range with --set-range")
    try:
        base = with_overrides(Params(), overrides)
    except ParameterError as exc:
        raise common.UsageError(f"--set {exc}") from None
    plants = unc.campaign_plants(uset, n, seed)
    for plant in plants:  # a range or a --set base may push a plant off its bounds
        try:
            with_overrides(base, plant.overrides(uset, base.plant))
        except ParameterError as exc:
            raise common.UsageError(f"plant {plant.index} of the set has {exc}") from None
    out_dir = None if args.out is None else common.created_dir("--out", args.out)
    return WorstCasePlan(uset, plants, overrides, base.plant, seed, mode, out_dir,
                         _plot_path(args.plot))


def _plot_path(path: Path | None) -> Path | None:
    """The ``--plot`` file, absolute; UsageError unless a ``.png`` in a folder that exists."""
    if path is None:
        return None
    if path.suffix.lower() != ".png":
        raise common.UsageError(f"--plot {path}: the plot is a PNG file (name it *.png)")
    path = path.expanduser().absolute()
    if not path.parent.is_dir():
        raise common.UsageError(f"--plot {path}: the folder {path.parent} does not exist")
    return path


def _write_plot(plan: WorstCasePlan, figures: dict[int, dict[str, float]],
                play_mm: dict[int, float], path: Path) -> None:
    """Draw :func:`bbw.sessions.figures.campaign.campaign_figure` of the campaign's plants
    into ``path`` (atomically)."""
    # matplotlib and the figures load only when a plot is asked for
    from bbw.sessions.figures.base import DPI
    from bbw.sessions.figures.campaign import CampaignPoint, campaign_figure

    lag = plan.uset.range("pressure_lag_s")
    points = [CampaignPoint(1e3 * plan.plants[k].values.get(lag.name, lag.model),
                            play_mm[k], figures[k]) for k in sorted(figures)]
    fig = campaign_figure(points, f"{len(points)} plants of {plan.uset.name} (seed "
                                  f"{plan.seed}): each point one plant, dashed the targets")
    write_atomically(path, lambda tmp: fig.savefig(tmp, format="png", dpi=DPI))


Saved = dict[tuple[int, str], str]


def _save_worst(plan: WorstCasePlan, rows: list[wc.WorstRow]
                ) -> tuple[Saved, list[dict[str, Any]]]:
    """Run the worst plant of every figure again (one batch, each (plant, scenario) once)
    with its telemetry written to ``--out``: the files by (plant, scenario), and the
    failures."""
    assert plan.out_dir is not None
    pairs = sorted({(r.plant, r.figure.scenario) for r in rows if r.plant is not None})
    jobs = [plan.job(plan.plants[k], s, str(plan.out_dir / f"{s}__plant{k:04d}.mcap"))
            for k, s in pairs]
    files: Saved = {}
    failures = []
    for (k, s), outcome in zip(pairs, run_batch(jobs, **plan.mode), strict=True):
        if outcome.ok and outcome.out_path is not None:
            files[(k, s)] = outcome.out_path
        else:
            failures.append({"plant": k, "scenario": s,
                             "error": f"saving the session: {outcome.error}"})
    return files, failures


def _document(plan: WorstCasePlan, rows: list[wc.WorstRow], faults: dict[str, list[int]],
              map_changes: list[int], no_coherent: dict[str, int],
              failures: list[dict[str, Any]], elapsed_s: float) -> dict[str, Any]:
    return {
        "set": plan.uset.name, "plants": len(plan.plants), "seed": plan.seed,
        "corners": sum(p.kind == "corner" for p in plan.plants),
        "scenarios_run": list(wc.SCENARIOS), "base": plan.overrides, "elapsed_s": elapsed_s,
        "ranges": [{"name": r.name, "lo": r.spread.lo, "hi": r.spread.hi,
                    "unit": r.spread.unit, "law": "log-uniform" if r.spread.log else "uniform",
                    "model": r.model, "sets": [f"plant.{t}" for t in r.targets],
                    "factor": r.factor} for r in plan.uset.ranges],
        "fixed": dict(plan.uset.fixed),
        "figures": [{"key": r.figure.key, "label": r.figure.label, "unit": r.figure.unit,
                     "target": r.figure.target, "worst": r.value, "plant": r.plant,
                     "worst_plant": None if r.plant is None else plan.describe(r.plant),
                     "nominal": r.nominal, "best": r.best, "plants": r.plants,
                     "missed": r.missed, "met": r.met} for r in rows],
        "faults_reported_on_plants": faults,
        "map_changes_detected_on_plants": map_changes,
        "no_coherent_bandwidth_plants": no_coherent,
        "targets_met": all(r.met for r in rows) and not failures,
        "failures": failures,
    }


def _first(plants: list[int], n: int = 5) -> str:
    return ", ".join(f"#{k}" for k in plants[:n]) + (", ..." if len(plants) > n else "")


def _text(doc: dict[str, Any], table: str) -> str:
    ranges = ", ".join(f"{r['name']} {r['lo']:g}-{r['hi']:g}"
                       f"{'' if r['unit'] == '1' else ' ' + r['unit']}" for r in doc["ranges"])
    lines = [
        f"worst case over {doc['set']}: {doc['plants']} plants (nominal, {doc['corners']} "
        f"corners, {doc['plants'] - 1 - doc['corners']} drawn, seed {doc['seed']}) x "
        f"{len(doc['scenarios_run'])} scenarios in {doc['elapsed_s']:.1f} s",
        f"ranges: {ranges}", "", table, "",
        "sweeps without a coherent bandwidth: " + ", ".join(
            f"{n} plants (play {k})" for k, n in doc["no_coherent_bandwidth_plants"].items()),
        "faults the supervisor reported: " + (", ".join(
            f"{k} on {len(v)} plants ({_first(v)})"
            for k, v in doc["faults_reported_on_plants"].items()) or "none"),
        "real map changes it flagged (knock-offs detected): " + (
            f"{len(doc['map_changes_detected_on_plants'])} plant(s) "
            f"({_first(doc['map_changes_detected_on_plants'])})"
            if doc["map_changes_detected_on_plants"] else "none"),
    ]
    lines += [f"failed: plant #{f['plant']} {f['scenario']}: {f['error']}"
              for f in doc["failures"]]
    lines.append("targets: " + ("MET" if doc["targets_met"] else "NOT MET"))
    return "\n".join(lines)


def cmd_worst_case(args: argparse.Namespace) -> int:
    """The campaign over a set; returns the exit status."""
    try:
        plan = plan_worst_case(args)
    except (common.UsageError, ParameterError) as exc:
        print(f"bbw: error: {exc}", file=sys.stderr)
        return common.EXIT_USAGE
    pairs = [(plant, name) for plant in plan.plants for name in wc.SCENARIOS]
    try:
        outcomes, elapsed_s = run_with_progress(
            [plan.job(p, s) for p, s in pairs], unit="runs", _task=wc.worst_case_task,
            **plan.mode)
    except (OSError, TimeoutError) as exc:  # the Dask scheduler cannot be reached
        print(f"bbw: error: cannot run the campaign: {exc}", file=sys.stderr)
        return common.EXIT_FAILED
    records, failures = [], []
    for (plant, name), o in zip(pairs, outcomes, strict=True):
        doc = None if o.result_json is None else o.result_json.get("worst_case")
        if o.ok and doc is not None:
            records.append((plant.index, doc))
        else:
            failures.append({"plant": plant.index, "scenario": name,
                             "error": o.error or "no figures"})
    figures, play, masks = wc.merge_runs(records)
    rows = wc.worst_rows(figures, play)
    sessions: Saved = {}
    if plan.out_dir is not None:
        try:
            sessions, saving = _save_worst(plan, rows)
        except (OSError, TimeoutError) as exc:
            print(f"bbw: error: cannot run the campaign: {exc}", file=sys.stderr)
            return common.EXIT_FAILED
        failures += saving
    plot_error = None
    if plan.plot is not None:
        try:
            _write_plot(plan, figures, play, plan.plot)
        except OSError as exc:  # the results are printed all the same
            plot_error = f"bbw: error: --plot {plan.plot}: cannot be written ({exc})"
    doc = _document(plan, rows, wc.fault_plants(masks), wc.map_change_plants(records),
                    wc.no_coherent_counts(figures, play), failures, elapsed_s)
    for row, fig in zip(rows, doc["figures"], strict=True):
        fig["session"] = sessions.get((row.plant, row.figure.scenario)) \
            if row.plant is not None else None
    table = wc.markdown_table(rows, plan.describe)
    if args.json:
        print(dumps(doc))
    elif args.markdown:
        print(table)
    else:
        print(_text(doc, table))
    if plot_error is not None:
        print(plot_error, file=sys.stderr)
        return common.EXIT_FAILED
    return common.EXIT_OK if doc["targets_met"] else common.EXIT_FAILED
