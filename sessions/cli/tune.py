"""``bbw tune``: search the pressure-loop gains for a bandwidth / overshoot target.

``bbw tune [--bandwidth-hz F] [--max-overshoot-pct P] [--current-limit-a A]
[--preset tuned|paper] [--out FILE] [--json] [--max-simulations N] [--sector LO HI]
[--headroom H] [--set NAME=VALUE]...``

Searches the knobs of :mod:`bbw.core.analysis.autotune` on the simulation kernel (the
sampled-data model, :mod:`bbw.sessions.tuning`), judging each candidate by the ``sweep``
bandwidth and the overshoot of every step of ``step``; verifies the result by re-running
both from the written parameter set; checks the sampled-data circle criterion over
``--sector`` (default ``0.5 2``) with a simulation at its corners. ``--out FILE`` writes
``{"set": {...}, "achieved": {...}}``: ``bbw run SCENARIO --params FILE`` reads ``set``,
and the same ``set`` object is the body the REST API takes (``PUT /parameters``,
``POST /sessions``). ``--json`` prints that document on stdout.

Exit status: 0 when the verified result meets the target, 1 when it cannot be met (the
best found is printed, and written, with its shortfall), 2 on bad usage (a bandwidth
outside (0, 40) Hz, a negative overshoot, a non-positive current limit, a bad
``--set``...). With a terminal on stderr a progress line is kept there.

Wired into the ``bbw`` parser by ``bbw.sessions.cli.main`` through :func:`add_parser`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from bbw.core.analysis.autotune import (
    DEFAULT_HEADROOM,
    DEFAULT_SECTOR,
    TuneError,
    TuneResult,
    TuneTarget,
    parameter_document,
)
from bbw.core.analysis.stability import StabilityError, check_sector
from bbw.core.errors import CoreError, ParameterError
from bbw.sessions.cli import common
from bbw.sessions.errors import SessionsError
from bbw.sessions.io.json_safe import dumps
from bbw.sessions.tuning import run_tune

__all__ = ["add_parser", "cmd_tune", "tune_text"]


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``tune`` command to ``subparsers`` (from ``add_subparsers``)."""
    p = subparsers.add_parser(
        "tune",
        help="search the pressure-loop gains for a bandwidth / overshoot target",
        description="Search the pressure-loop knobs on the simulated sampled-data loop, "
        "verify on `step` and `sweep`, check the stability certificate, write a "
        "parameter file for `bbw run --params`.",
    )
    p.add_argument("--bandwidth-hz", default="15", metavar="F",
                   help="lowest -3 dB bandwidth on `sweep`, Hz, in (0, 40) (default 15)")
    p.add_argument("--max-overshoot-pct", default="1", metavar="P",
                   help="highest overshoot on any step of `step`, %% (default 1)")
    p.add_argument("--current-limit-a", default=None, metavar="A",
                   help="clamp the controller's current there and keep the runs within it")
    p.add_argument("--preset", default="tuned", metavar="tuned|paper",
                   help="controller design to tune (default tuned)")
    p.add_argument("--out", type=Path, metavar="FILE",
                   help="write {\"set\": ..., \"achieved\": ...} here")
    p.add_argument("--max-simulations", default="60", metavar="N",
                   help="budget of the search and its verification, 2 per candidate "
                        "(default 60)")
    p.add_argument("--sector", nargs=2, metavar=("LO", "HI"),
                   help="mismatch range of the stability certificate (default 0.5 2)")
    p.add_argument("--headroom", default=str(DEFAULT_HEADROOM), metavar="H",
                   help="aim this fraction above the target bandwidth (default 0.05)")
    common.add_set_option(
        p, "the plant or controller to start from (repeatable; written to "
        "the parameter file too)")
    p.add_argument("--json", action="store_true", help="print the parameter document")
    p.set_defaults(func=cmd_tune)
    return p


# --- output ---------------------------------------------------------------------------------


def _g(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.{digits}g}"
    return str(value)


def tune_text(result: TuneResult, out: Path | None) -> str:
    """The human-readable report of a tuning run."""
    a = result.achieved()
    t = a["target"]
    lim = f", |i| <= {_g(t['current_limit_a'])} A" if t["current_limit_a"] is not None else ""
    lines = [
        f"tune: preset {result.preset}, target bandwidth >= {_g(t['bandwidth_hz'])} Hz "
        f"(aiming at {_g(t['goal_bandwidth_hz'])} Hz), overshoot <= "
        f"{_g(t['max_overshoot_pct'])} %{lim}",
        f"search: {a['n_candidates']} candidates, {a['n_simulations']} simulations",
        "parameters:",
    ]
    width = max(len(k) for k in result.overrides)
    lines += [f"  {k:<{width}}  {_g(v, 4)}" for k, v in result.overrides.items()]
    bw = ("> 40 Hz (never 3 dB down in the sweep band)" if a["bandwidth_above_sweep_band"]
          else f"{a['bandwidth_hz']:.2f} Hz")
    steps = ", ".join(f"{k.removeprefix('step_').removesuffix('_bar').replace('_to_', '->')}"
                      f" {v:.2f} %" for k, v in a["overshoot_pct"].items())
    lines += [
        "verified by simulation:",
        f"  sweep: bandwidth {bw}, resonant peak {a['peak_db']:.2f} dB",
        f"  step:  overshoot {steps}; largest |i| {a['max_abs_current_a']:.2f} A",
    ]
    s = a["stability"]
    if s is not None:
        sim = s["simulation"]
        lines += [
            f"stability (sampled-data circle criterion, k_i in [{_g(s['sector'][0])}, "
            f"{_g(s['sector'][1])}]): " + ("CERTIFIED" if s["certified"] else "NOT certified")
            + f", margin {s['margin']:.3g}; largest certified sector "
            f"[{_g(s['largest_certified_sector'][0])}, {_g(s['largest_certified_sector'][1])}]",
            f"  model: {s['model']}",
            f"  simulation at the {sim['n_runs']} corners (estimator off): "
            f"{sum(r['bounded'] for r in sim['runs'])} bounded, "
            f"{sum(r['settled'] for r in sim['runs'])} settled by the end, worst overshoot "
            f"{sim['worst_overshoot_pct']:.2f} %",
        ]
    if result.met:
        lines.append("target MET")
    else:
        short = a["shortfall"]
        parts = [f"bandwidth by {short['bandwidth_hz']:.2f} Hz" if short["bandwidth_hz"] else "",
                 f"overshoot by {short['overshoot_pct']:.2f} points" if short["overshoot_pct"]
                 else "",
                 f"current by {short['current_a']:.2f} A" if short.get("current_a") else ""]
        lines.append("target NOT met: the best found misses it: "
                     + ", ".join(p for p in parts if p))
    if out is not None:
        lines.append(f"parameters written to {out} (bbw run step --params {out})")
    return "\n".join(lines)


# --- the command ------------------------------------------------------------------------------


def _number(name: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise common.UsageError(f"{name} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise common.UsageError(f"{name} {text!r} must be finite")
    return value


def _arguments(args: argparse.Namespace) -> tuple[TuneTarget, dict[str, Any], int, tuple]:
    if args.preset not in ("tuned", "paper"):
        raise common.UsageError(f"--preset {args.preset!r}: expected tuned or paper")
    bandwidth = _number("--bandwidth-hz", args.bandwidth_hz)
    overshoot = _number("--max-overshoot-pct", args.max_overshoot_pct)
    limit = (None if args.current_limit_a is None
             else _number("--current-limit-a", args.current_limit_a))
    headroom = _number("--headroom", args.headroom)
    budget = common.parse_int("--max-simulations", args.max_simulations, minimum=6)
    sector = DEFAULT_SECTOR
    if args.sector is not None:
        lo, hi = (_number("--sector", v) for v in args.sector)
        sector = check_sector((lo, hi))
    target = TuneTarget(bandwidth, overshoot, limit, headroom)  # TuneError: usage
    return target, common.parse_overrides(args.set), budget, sector


def _progress() -> Any:
    if not sys.stderr.isatty():
        return None

    def show(line: str) -> None:
        sys.stderr.write("\r\033[K" + line)
        sys.stderr.flush()

    return show


def cmd_tune(args: argparse.Namespace) -> int:
    """Run ``bbw tune``; returns the exit status (0 met, 1 not met or failed, 2 usage)."""
    try:
        target, overrides, budget, sector = _arguments(args)
        progress = _progress()
        result = run_tune(target, preset=args.preset, overrides=overrides,
                          max_simulations=budget, sector=sector, progress=progress)
    except (common.UsageError, TuneError, ParameterError, StabilityError) as exc:
        print(f"bbw: error: {exc}", file=sys.stderr)
        return common.EXIT_USAGE
    except (CoreError, SessionsError, ValueError) as exc:
        print(f"bbw: error: {exc}", file=sys.stderr)
        return common.EXIT_FAILED
    if progress is not None:
        sys.stderr.write("\r\033[K")
        sys.stderr.flush()
    doc = parameter_document(result)
    if args.out is not None:
        try:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(json.loads(dumps(doc)), indent=2) + "\n")
        except OSError as exc:
            print(f"bbw: error: --out {args.out}: cannot be written ({exc.strerror})",
                  file=sys.stderr)
            return common.EXIT_FAILED
    print(dumps(doc) if args.json else tune_text(result, args.out))
    return common.EXIT_OK if result.met else common.EXIT_FAILED
