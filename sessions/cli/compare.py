"""``bbw compare``: every control strategy on the same reference, one table.

``bbw compare SCENARIO [--set NAME=VALUE]... [--json]``

Runs ``SCENARIO`` once per ``controller.strategy`` (the paper's ``adaptive-cascade`` and
the baselines it argues against, see :mod:`bbw.core.baselines`) with the same ``--set``
overrides, and prints per strategy:

- ``mse_bar2``: mean squared pressure error over the braking events, bar^2;
- ``max_overshoot_pct``: worst event overshoot over its peak request, %;
- ``mean_delay_ms``: mean event delay (the shift minimising the squared error), ms;
- ``max_dead_zone_crossing_ms``: worst time from request to 0.5 bar, ms;
- ``residual_pressure_bar``: mean measured pressure at rest (DEAD ZONE with
  ``p_ref = 0``) after the first braking event, bar;
- ``retracted_behind_reservoir``: whether the piston went back behind the reservoir
  holes (``x < plant.x_dz_mm``) at rest after the first event, which is what lets the
  fluid volume be compensated;
- for ``step`` also the 5 -> 10 bar rise time and overshoot; for ``sweep`` the
  closed-loop bandwidth and resonant peak.

The rest figures are ``null`` (``-`` in the table) when the scenario never comes to rest
after its first event (``step`` holds the lever to the end). ``--json`` prints one list
with a document per strategy. Exit status 0, 1 when a run failed, 2 on bad usage.

Wired into the ``bbw`` parser by ``bbw.sessions.cli.main`` through :func:`add_parser`.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

import numpy as np

from bbw.core.errors import CoreError, ParameterError
from bbw.core.params import Params, with_overrides
from bbw.core.strategies import STRATEGY_NAMES
from bbw.core.telemetry import Telemetry
from bbw.sessions.cli import common
from bbw.sessions.errors import SessionsError
from bbw.sessions.io.json_safe import dumps
from bbw.sessions.runner import SessionResult, run_scenario
from bbw.sessions.scenarios import UnknownScenarioError, get_scenario

__all__ = ["STRATEGIES", "add_parser", "cmd_compare", "compare", "compare_table", "rest_kpis"]

#: The strategies compared, in the order of :data:`bbw.core.strategies.STRATEGIES`
#: (the paper's first).
STRATEGIES: tuple[str, ...] = STRATEGY_NAMES

# (key, header, unit) of the table columns after the strategy name.
_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("mse_bar2", "MSE", "bar^2"),
    ("max_overshoot_pct", "overshoot", "%"),
    ("mean_delay_ms", "delay", "ms"),
    ("max_dead_zone_crossing_ms", "dz crossing", "ms"),
    ("residual_pressure_bar", "p at rest", "bar"),
    ("retracted_behind_reservoir", "retracted", ""),
)
_STEP_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("step_5_to_10_rise_ms", "5->10 rise", "ms"),
    ("step_5_to_10_overshoot_pct", "5->10 overshoot", "%"),
)
_SWEEP_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("bandwidth_hz", "bandwidth", "Hz"),
    ("peak_db", "peak", "dB"),
)


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``compare`` command to ``subparsers`` (from ``add_subparsers``)."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "compare",
        help="run every control strategy on a scenario and compare them in one table",
        description="Run the adaptive cascade and the baselines of the paper (direct-pid, "
        "hybrid, no-retract) on the same reference.",
    )
    p.add_argument("scenario", help="scenario name (see `bbw scenarios`)")
    common.add_set_option(p, "override a parameter for every strategy (repeatable)")
    p.add_argument("--json", action="store_true", help="print one JSON list, one per strategy")
    p.set_defaults(func=cmd_compare)
    return p


def rest_kpis(telemetry: Telemetry, x_dz_mm: float) -> dict[str, Any]:
    """Residual pressure and retraction at rest after the first braking event.

    Rest is DEAD ZONE (``event == -1``) after the first event has ended. Returns
    ``residual_pressure_bar`` (mean measured pressure there while ``p_ref = 0``) and
    ``retracted_behind_reservoir`` (its lowest position is below ``x_dz_mm``), both None
    when there is no such rest.
    """
    event = telemetry.event_index
    started = np.flatnonzero(event >= 0)
    none: dict[str, Any] = {"residual_pressure_bar": None, "retracted_behind_reservoir": None}
    if started.size == 0:
        return none
    after = np.arange(len(event)) > started[0]
    rest = after & (event == -1)
    if not rest.any():
        return none
    idle = rest & (telemetry["p_ref_bar"] == 0.0)
    residual = float(np.mean(telemetry["p_bar"][idle])) if idle.any() else None
    return {
        "residual_pressure_bar": residual,
        "retracted_behind_reservoir": bool(np.min(telemetry["x_mm"][rest]) < x_dz_mm),
    }


def _row(strategy: str, result: SessionResult) -> dict[str, Any]:
    kpis = result.kpis
    row: dict[str, Any] = {
        "strategy": strategy,
        "scenario": result.scenario,
        "braking_events": kpis["braking_events"],
        "mse_bar2": kpis["mse_bar2"],
        "max_overshoot_pct": kpis["max_overshoot_pct"],
        "mean_delay_ms": kpis["mean_delay_ms"],
        "max_dead_zone_crossing_ms": kpis["max_dead_zone_crossing_ms"],
        "max_abs_current_a": kpis["max_abs_current_a"],
        "current_saturated_pct": kpis["current_saturated_pct"],
    }
    row.update(rest_kpis(result.telemetry, result.params.plant.x_dz_mm))
    if "step_5_to_10_bar" in kpis:
        row["step_5_to_10_rise_ms"] = kpis["step_5_to_10_bar"]["rise_ms"]
        row["step_5_to_10_overshoot_pct"] = kpis["step_5_to_10_bar"]["overshoot_pct"]
    for key in ("bandwidth_hz", "peak_db"):
        if key in kpis:
            row[key] = kpis[key]
    return row


def _check(scenario: str, overrides: dict[str, str]) -> None:
    """UnknownScenarioError / UsageError / ParameterError before anything runs."""
    get_scenario(scenario)
    if "controller.strategy" in overrides:
        raise common.UsageError(
            "--set controller.strategy: compare runs every strategy; leave it out"
        )
    for strategy in STRATEGIES:
        with_overrides(Params(), {**overrides, "controller.strategy": strategy})


def compare(scenario: str, overrides: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Run ``scenario`` with every strategy of :data:`STRATEGIES`; one row each.

    Raises :class:`bbw.sessions.scenarios.UnknownScenarioError`,
    :class:`bbw.core.errors.ParameterError` or
    :class:`bbw.sessions.cli.common.UsageError` (an override of ``controller.strategy``)
    before running anything.
    """
    overrides = dict(overrides or {})
    _check(scenario, overrides)
    return [
        _row(s, run_scenario(scenario, {**overrides, "controller.strategy": s}))
        for s in STRATEGIES
    ]


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return f"{value:.3f}" if abs(value) < 10 else f"{value:.1f}"
    return str(value)


def compare_table(rows: list[dict[str, Any]]) -> str:
    """The rows of :func:`compare` as an aligned table with units in the header."""
    columns = list(_COLUMNS)
    if rows and "step_5_to_10_rise_ms" in rows[0]:
        columns += _STEP_COLUMNS
    if rows and "bandwidth_hz" in rows[0]:
        columns += _SWEEP_COLUMNS
    header = ["strategy", *(f"{h} ({u})" if u else h for _, h, u in columns)]
    body = [[r["strategy"], *(_fmt(r.get(k)) for k, _, _ in columns)] for r in rows]
    widths = [max(len(line[k]) for line in [header, *body]) for k in range(len(header))]
    lines = [f"scenario: {rows[0]['scenario']}" if rows else "scenario: -"]
    for line in [header, *body]:
        cells = [c.ljust(w) if k == 0 else c.rjust(w) for k, (c, w) in
                 enumerate(zip(line, widths, strict=True))]
        lines.append("  " + "  ".join(cells))
    if rows and all(r.get("retracted_behind_reservoir") is None for r in rows):
        lines.append("  (p at rest, retracted: no rest after the first braking event)")
    return "\n".join(lines)


def cmd_compare(args: argparse.Namespace) -> int:
    """Run ``bbw compare``; returns the exit status (0 ok, 1 a run failed, 2 usage)."""
    try:
        overrides = common.parse_overrides(args.set)
        _check(args.scenario, overrides)
    except (common.UsageError, ParameterError, UnknownScenarioError) as exc:
        print(f"bbw: error: {exc}", file=sys.stderr)
        return common.EXIT_USAGE
    try:
        rows = compare(args.scenario, overrides)
    except ParameterError as exc:  # one the tree accepts but a design cannot meet
        print(f"bbw: error: {exc}", file=sys.stderr)
        return common.EXIT_USAGE
    except (CoreError, SessionsError, ValueError) as exc:
        print(f"bbw: error: {exc}", file=sys.stderr)
        return common.EXIT_FAILED
    print(dumps(rows) if args.json else compare_table(rows))
    return common.EXIT_OK
