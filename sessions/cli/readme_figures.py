"""``bbw readme-figures``: the README's measured tables, regenerated from the commands behind them.

``bbw readme-figures [--readme FILE] [--only NAME,...] [--check]``

Each table of :data:`TABLES` is the output of ``bbw`` commands (each run with ``--json``
in a process of its own) rendered as Markdown. In the README it sits between two marker comments::

    <!-- readme-figures: NAME -->
    | ... |
    <!-- /readme-figures -->

Without ``--check`` the tables between the markers are rewritten in place; with it nothing
is written and every table whose text differs from what the commands print now is named,
with the changed lines. The benchmarks and the 1000-plant robustness campaign are not
here: they say by hand how and where they were measured.

Exit status: 0 when the tables were written (or, with ``--check``, are current), 1 when a
table drifted, a command failed or the README lacks a table's markers, 2 on bad usage (an
unknown table name).
"""

from __future__ import annotations

import argparse
import difflib
import json
import re
import subprocess
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bbw.core.params import Params
from bbw.sessions.cli import common

__all__ = ["TABLES", "Table", "add_parser", "cmd_readme_figures", "render_tables",
           "rewrite"]

Command = tuple[str, ...]
Documents = dict[Command, Any]

_MARKERS = re.compile(
    r"(?P<open><!-- readme-figures: (?P<name>[\w-]+) -->\n)(?P<body>.*?)"
    r"(?P<close><!-- /readme-figures -->)", re.DOTALL)


@dataclass(frozen=True)
class Table:
    """A README table: the ``bbw`` commands it is measured with (``--json`` is added) and
    how their JSON documents become its Markdown lines."""

    name: str
    commands: tuple[Command, ...]
    render: Callable[[Documents], list[str]]


# --- number formats -------------------------------------------------------------------------


def _n(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def _signed(value: float, fmt: str) -> str:
    """``+1.6`` / ``−1.0`` (a minus sign, as the README prints it)."""
    return format(value, "+" + fmt).replace("-", "\u2212")


def _pct(value: float) -> str:
    """An overshoot: two decimals below 10 %, one above."""
    return format(value, ".2f" if abs(value) < 10 else ".1f")


# --- the tables -----------------------------------------------------------------------------


def _corners() -> tuple[Command, ...]:
    """The nominal plant and its corners (``tests/sessions/test_scenarios.py`` asserts the
    step targets on each): damping +-30 %, motor inertia (the equivalent mass) +-10 %,
    torque constant (the force constant) +-10 %, one at a time."""
    plant = Params().plant
    spreads = (("damping_n_s_per_m", 0.3), ("motor_inertia_kg_m2", 0.1),
               ("torque_constant_nm_per_a", 0.1))
    return ((), *(("--set", f"plant.{name}={getattr(plant, name) * (1 + sign * spread):.6g}")
                  for name, spread in spreads for sign in (1, -1)))


CORNERS = _corners()
_STEP = tuple(("run", "step", *c) for c in CORNERS)
_SCENARIO_RUNS = (*_STEP, ("run", "sweep"), ("run", "adaptation"),
                  ("run", "adaptation", "--set", "estimator.enabled=false"),
                  ("run", "knock-off"), ("run", "ramp"))


def _scenarios(docs: Documents) -> list[str]:
    steps = [docs[c]["kpis"] for c in _STEP]

    def step(key: str, field: str, fmt: str, unit: str, worst: str = "worst corner") -> str:
        values = [s[key][field] for s in steps]
        return f"{format(values[0], fmt)} {unit} ({worst} {format(max(values), fmt)} {unit})"

    sweep = docs[("run", "sweep")]["kpis"]
    adapt = docs[("run", "adaptation")]
    off = docs[("run", "adaptation", "--set", "estimator.enabled=false")]["kpis"]
    knock = docs[("run", "knock-off")]["kpis"]
    ramp = docs[("run", "ramp")]["kpis"]
    second = adapt["kpis"]["estimates_at_event_end"][1]
    mse = [e["mse_bar2"] for e in adapt["events"]]
    drift = max(abs(sweep["a_drift_pct"]), abs(sweep["b_drift_pct"]))
    bw = sweep["bandwidth_hz"]
    rows = [
        ("5→10 bar step, 10–90 % rise", "≤ 22 ms",
         step("step_5_to_10_bar", "rise_ms", ".1f", "ms", "worst of 7 plant corners:"),
         "bbw run step"),
        ("5→10 bar step, overshoot", "≤ 2 %",
         step("step_5_to_10_bar", "overshoot_pct", ".2f", "%"), "bbw run step"),
        ("5→10 bar step, within ±2 % from", "≤ 60 ms",
         step("step_5_to_10_bar", "settling_ms", ".0f", "ms"), "bbw run step"),
        ("0→10 bar from rest, 0.5 bar reached", "≤ 50 ms",
         step("step_0_to_10_bar", "reach_0_5_bar_ms", ".1f", "ms")
         + "; open-loop optimum ≈ 43 ms", "bbw run step"),
        ("0→10 bar from rest, overshoot", "≤ 2 %",
         step("step_0_to_10_bar", "overshoot_pct", ".2f", "%"), "bbw run step"),
        ("small-signal bandwidth, peak", "≥ 20 Hz, ≤ 1 dB",
         f"{'> 40' if bw is None else format(bw, '.1f')} Hz, "
         f"{_signed(sweep['peak_db'], '.2f')} dB", "bbw run sweep"),
        ("estimate drift after the sweep", "≤ 15 %", f"{drift:.1f} %", "bbw run sweep"),
        ("adaptation from a* = 0.4a, b* = 2.5b, error at end of 2nd event", "≤ 5 %",
         f"a {_signed(second['a_err_pct'], '.1f')} %, b {_signed(second['b_err_pct'], '.1f')} %",
         "bbw run adaptation"),
        ("adaptation MSE, events 2–6 vs event 1", "≤",
         f"{sum(mse[1:]) / len(mse[1:]):.2f} vs {mse[0]:.2f} bar²", "bbw run adaptation"),
        ("same run, estimator off", "higher MSE",
         f"{off['mse_bar2']:.2f} vs {adapt['kpis']['mse_bar2']:.2f} bar² (whole run, off vs on)",
         "bbw run adaptation --set estimator.enabled=false"),
        ("knock-off MSE / next nominal MSE", "≤ 2",
         f"{knock['knock_off_mse_bar2']:.2f} / {knock['following_nominal_mse_bar2']:.2f} = "
         f"{knock['mse_ratio']:.2f}", "bbw run knock-off"),
        ("knock-off pressure above peak reference", "≤ 10 %",
         f"{knock['knock_off_peak_excess_pct']:.1f} %", "bbw run knock-off"),
        ("ramp: pressure at 10 A, branch gap", "40–50 bar, = play",
         f"{ramp['p_at_max_current_bar']:.1f} bar, {ramp['branch_gap_mm']:.4f} mm "
         f"(2 × {Params().plant.hysteresis_mm:g} mm)", "bbw run ramp"),
    ]
    return ["| figure | target | measured | command |", "|---|---|---|---|",
            *(f"| {f} | {t} | {m} | `{c}` |" for f, t, m, c in rows)]


_PAPER = (("run", "step", "--set", "controller.preset=paper"),
          ("run", "sweep", "--set", "controller.preset=paper"))


def _paper_preset(docs: Documents) -> list[str]:
    step, sweep = (docs[c]["kpis"] for c in _PAPER)
    up, first = step["step_5_to_10_bar"], step["step_0_to_10_bar"]
    bw = sweep["bandwidth_hz"]
    return [
        "| | paper | measured here |", "|---|---|---|",
        f"| small-signal bandwidth | 15 Hz | {'> 40' if bw is None else format(bw, '.0f')} Hz, "
        f"but with a {_signed(sweep['peak_db'], '.1f')} dB resonant peak |",
        f"| 5→10 bar step | no overshoot | {up['overshoot_pct']:.1f} % overshoot, "
        f"{up['rise_ms']:.0f} ms 10–90 % rise (current saturated) |",
        f"| 0→10 bar from rest | — | 0.5 bar after {first['reach_0_5_bar_ms']:.1f} ms, "
        f"{first['overshoot_pct']:.1f} % overshoot |",
    ]


_COMPARE = ("compare", "sharp-braking")


def _compare(docs: Documents) -> list[str]:
    rows = docs[_COMPARE]
    return [
        "| strategy | MSE [bar²] | overshoot [%] | delay [ms] | dead-zone crossing [ms] "
        "| p at rest [bar] | retracted |", "|---|---|---|---|---|---|---|",
        *(f"| {r['strategy']} | {r['mse_bar2']:.3f} | {_pct(r['max_overshoot_pct'])} "
          f"| {r['mean_delay_ms']:.1f} | {r['max_dead_zone_crossing_ms']:.1f} "
          f"| {_n(r['residual_pressure_bar'], '.3f')} "
          f"| {'yes' if r['retracted_behind_reservoir'] else '**no**'} |" for r in rows),
    ]


_FAULTS = ("analyze", "faults")


def _faults(docs: Documents) -> list[str]:
    rows = docs[_FAULTS]["faults"]
    return [
        "| fault | reported | finite | detected after | max p over peak request "
        "| MSE in the fault's event | MSE next event / fault-free |",
        "|---|---|---|---|---|---|---|",
        *(f"| {r['kind']} | {'+'.join(r['faults_reported']) or 'none'} "
          f"| {'yes' if r['outputs_finite'] else '**no**'} "
          f"| {_n(r['detection_ms'], '.0f')} ms "
          f"| {_signed(r['max_excess_over_peak_bar'], '.2f')} bar "
          f"| {r['fault_event_mse_bar2']:.2f} bar² | {r['recovery_mse_ratio']:.2f} |"
          for r in rows),
    ]


#: Every generated table of the README, by the name in its markers.
TABLES: dict[str, Table] = {t.name: t for t in (
    Table("scenarios", _SCENARIO_RUNS, _scenarios),
    Table("paper-preset", _PAPER, _paper_preset),
    Table("compare-sharp-braking", (_COMPARE,), _compare),
    Table("faults", (_FAULTS,), _faults),
)}


# --- running and rewriting -----------------------------------------------------------------


class ReadmeFiguresError(Exception):
    """A command behind a table failed, or the README lacks a table's markers."""


def _run_json(command: Command) -> Any:
    """The JSON document ``bbw COMMAND --json`` prints (run as a user runs it, in a process
    of its own; ``bbw analyze faults`` prints its table also when it exits 1)."""
    argv = [sys.executable, "-m", "bbw.sessions.cli.main", *command, "--json"]
    proc = subprocess.run(argv, capture_output=True, text=True, check=False)
    try:
        return json.loads(proc.stdout)
    except ValueError:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise ReadmeFiguresError(
            f"`bbw {' '.join(command)} --json` exited {proc.returncode}: {last}") from None


def render_tables(names: Sequence[str],
                  progress: Callable[[str], None] | None = None) -> dict[str, str]:
    """The Markdown of the tables ``names``, each command run once."""
    docs: Documents = {}
    out = {}
    for name in names:
        table = TABLES[name]
        for command in table.commands:
            if command not in docs:
                if progress is not None:
                    progress(f"readme-figures: bbw {' '.join(command)}")
                docs[command] = _run_json(command)
        out[name] = "\n".join(table.render(docs)) + "\n"
    return out


def rewrite(text: str, tables: dict[str, str]) -> tuple[str, list[str]]:
    """``text`` with the body between each table's markers replaced, and the names of the
    tables whose body changed; :class:`ReadmeFiguresError` if a table has no markers."""
    seen = {m["name"] for m in _MARKERS.finditer(text)}
    missing = sorted(set(tables) - seen)
    if missing:
        raise ReadmeFiguresError(
            f"no markers <!-- readme-figures: NAME --> ... <!-- /readme-figures --> for "
            f"{', '.join(missing)}")
    changed: list[str] = []

    def replace(m: re.Match[str]) -> str:
        name = m["name"]
        if name not in tables:
            return m[0]
        if m["body"] != tables[name]:
            changed.append(name)
        return m["open"] + tables[name] + m["close"]

    return _MARKERS.sub(replace, text), changed


def _changed_lines(old: str, new: str) -> list[str]:
    return [line for line in difflib.unified_diff(old.splitlines(), new.splitlines(),
                                                  lineterm="", n=0)
            if line[:1] in "+-" and not line.startswith(("+++", "---"))]


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``readme-figures`` command to ``subparsers`` (from ``add_subparsers``)."""
    p = subparsers.add_parser(
        "readme-figures",
        help="rerun the commands behind the README's measured tables and rewrite them",
        description="Rewrite the tables between <!-- readme-figures: NAME --> markers of the "
        "README from the bbw commands that measure them; --check only reports drift.",
    )
    p.add_argument("--readme", type=Path, default=Path("README.md"), metavar="FILE",
                   help="the README to rewrite (default ./README.md)")
    p.add_argument("--only", default=None, metavar="NAMES",
                   help=f"comma-separated subset of {','.join(TABLES)}")
    p.add_argument("--check", action="store_true",
                   help="write nothing; exit 1 naming every table that drifted")
    p.set_defaults(func=cmd_readme_figures)
    return p


def cmd_readme_figures(args: argparse.Namespace) -> int:
    """Run ``bbw readme-figures``; returns the exit status (0, 1 drift or failure, 2 usage)."""
    names = list(TABLES)
    if args.only is not None:
        try:
            names = common.parse_subset("--only", args.only, TABLES, "table(s)")
        except common.UsageError as exc:
            print(f"bbw: error: {exc}", file=sys.stderr)
            return common.EXIT_USAGE
    try:
        text = args.readme.read_text()
        tables = render_tables(names)
        new, changed = rewrite(text, tables)
    except OSError as exc:
        print(f"bbw: error: {args.readme}: cannot be read ({exc.strerror})", file=sys.stderr)
        return common.EXIT_FAILED
    except ReadmeFiguresError as exc:
        print(f"bbw: error: {args.readme}: {exc}", file=sys.stderr)
        return common.EXIT_FAILED
    if args.check:
        old = {m["name"]: m["body"] for m in _MARKERS.finditer(text)}
        for name in changed:
            print(f"{args.readme}: table {name} drifted (`make readme-figures` rewrites it):")
            print("\n".join("  " + line for line in _changed_lines(old[name], tables[name])))
        if changed:
            return common.EXIT_FAILED
        print(f"{args.readme}: {', '.join(names)} current")
        return common.EXIT_OK
    if changed:
        args.readme.write_text(new)
    print(f"{args.readme}: rewrote {', '.join(changed) or 'nothing (all current)'}")
    return common.EXIT_OK
