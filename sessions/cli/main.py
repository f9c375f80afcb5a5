"""The ``bbw`` command line (docs/design.md §4.6).

Exit status: 0 on success, 1 when a run or an input failed, 2 on bad usage (unknown
scenario, unknown parameter, a value out of range), with one line on stderr that names
what was wrong.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bbw.core.errors import CoreError, ParameterError
from bbw.core.params import describe, flatten
from bbw.sessions.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_USAGE,
    UsageError,
    add_set_option,
    parse_overrides,
    read_params_file,
)
from bbw.sessions.errors import SessionsError
from bbw.sessions.io.json_safe import dumps
from bbw.sessions.runner import SessionResult, StreamedResult, run_scenario, stream_to_mcap
from bbw.sessions.scenarios import SCENARIOS, UnknownScenarioError
from bbw.sessions.version import package_version

__all__ = [
    "build_parser", "kpi_table", "main", "requested_command", "run_command", "write_outputs",
]

def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4g}"
    return str(value)


def kpi_table(result: SessionResult | StreamedResult) -> str:
    """A readable table of the run's KPIs and braking events."""
    lines = [f"scenario: {result.scenario}"]
    flat: list[tuple[str, Any]] = []
    for key, value in result.kpis.items():
        if isinstance(value, dict):
            flat.extend((f"{key}.{k}", v) for k, v in value.items())
        elif isinstance(value, list):
            for index, row in enumerate(value):
                if isinstance(row, dict):
                    label = f"{key}[{row.get('event', index)}]"
                    flat.append((label, ", ".join(f"{k}={_fmt(v)}" for k, v in row.items())))
                else:
                    flat.append((f"{key}[{index}]", row))
        else:
            flat.append((key, value))
    width = max((len(k) for k, _ in flat), default=0)
    lines += [f"  {k:<{width}}  {_fmt(v)}" for k, v in flat]
    if result.events:
        cols = ("event", "t_start_s", "peak_p_ref_bar", "mse_bar2", "dead_zone_crossing_ms",
                "overshoot_pct", "delay_ms")
        widths = [max(len(c), 5 if i == 0 else 12) for i, c in enumerate(cols)]
        rows = [cols, *([_fmt(e.as_dict()[c]) for c in cols] for e in result.events)]
        lines.append("")
        lines += ["  " + "  ".join(f"{v:>{w}}" for v, w in zip(row, widths, strict=True))
                  for row in rows]
    return "\n".join(lines)


def write_outputs(
    result: SessionResult, *, mcap: Path | None, rrd: Path | None, connect: str | None,
    session_id: str,
) -> None:
    """Write the telemetry MCAP and/or Rerun recording of a finished run."""
    if mcap is not None:
        from bbw.sessions.io.telemetry_mcap import write_telemetry_mcap

        write_telemetry_mcap(
            mcap, result.telemetry, result.events, scenario=result.scenario,
            params=flatten(result.params), version=package_version(),
            parameter_changes=result.parameter_changes,
        )
    if rrd is not None or connect is not None:
        from bbw.sessions.io import rerun_output

        if rrd is not None:
            rerun_output.write_rrd(
                rrd, result.telemetry, result.events, session_id=session_id,
                parameter_changes=result.parameter_changes,
            )
        if connect is not None:
            live = rerun_output.LiveRecording(session_id=session_id, url=connect)
            try:
                live.send_chunk(result.telemetry)
                live.send_events(result.events, parameter_changes=result.parameter_changes)
            finally:
                live.close()


def _cmd_scenarios(args: argparse.Namespace) -> int:
    if args.json:
        print(dumps([{"name": s.name, "description": s.description} for s in SCENARIOS.values()]))
    else:
        width = max(len(n) for n in SCENARIOS)
        for s in SCENARIOS.values():
            print(f"{s.name:<{width}}  {s.description}")
    return EXIT_OK


def _cmd_params(args: argparse.Namespace) -> int:
    rows = describe()
    if args.json:
        print(dumps(rows))
        return EXIT_OK
    for r in rows:
        allowed = (
            "|".join(r["choices"]) if "choices" in r
            else f"[{r['min']:g}, {r['max']:g}] {r['unit']}" if "min" in r else "true|false"
        )
        print(f"{r['name']:<42} {_fmt(r['value']):>10}  {allowed:<28} {r['doc']}")
    return EXIT_OK


def _cmd_run(args: argparse.Namespace) -> int:
    import uuid

    overrides = {**read_params_file(args.params), **parse_overrides(args.set)}
    result: SessionResult | StreamedResult
    if args.mcap is not None and args.rrd is None and args.connect is None:
        result = stream_to_mcap(args.scenario, overrides, args.mcap)  # constant memory
    else:
        result = run_scenario(args.scenario, overrides)
        write_outputs(
            result, mcap=args.mcap, rrd=args.rrd, connect=args.connect,
            session_id=str(uuid.uuid4()),
        )
    if args.json:
        print(dumps(result.as_json()))
    else:
        print(kpi_table(result))
        if args.mcap:
            print(f"\ntelemetry written to {args.mcap}")
        if args.rrd:
            print(f"recording written to {args.rrd}")
    return EXIT_OK


def _cmd_laps_generate(args: argparse.Namespace) -> int:
    from bbw.sessions.circuit import load_track
    from bbw.sessions.io.lever import write_lever_mcap
    from bbw.sessions.lapgen import generate_stint, get_rider

    track = load_track(args.track)
    traces = generate_stint(track, laps=args.laps, rider=get_rider(args.rider), seed=args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    for trace in traces:
        path = args.out / f"{track.name}_{str(trace.rider).lower()}_lap{trace.lap_index:03d}.mcap"
        write_lever_mcap(path, trace.t_s, trace.p_ref_bar, metadata=trace.metadata())
        print(f"{path}  {trace.lap_time_s:.2f} s  {len(trace.braking_events)} braking events")
    return EXIT_OK


def requested_command(argv: list[str] | None = None) -> str | None:
    """The first word of the command line (``sys.argv[1:]`` when ``argv`` is None)."""
    words = sys.argv[1:] if argv is None else argv
    return words[0] if words else None


def build_parser(
    extensions: tuple[Callable[[Any], Any], ...] = (), *, command: str | None = None,
) -> argparse.ArgumentParser:
    """The argument parser of ``bbw``; each of ``extensions`` is called with the
    subparsers action to add commands of other packages (``server`` adds ``serve``).

    With ``command`` one of the commands defined here (``run``, ``laps``, ...), the
    parser has only those: the modules of the others are not imported (0.4 s of a fresh
    process, most of it their libraries')."""
    parser = argparse.ArgumentParser(
        prog="bbw", description="Adaptive cascade brake-by-wire controller: runs and replays."
    )
    parser.add_argument("--version", action="version", version=f"bbw {package_version()}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("scenarios", help="list the built-in scenarios")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_scenarios)

    p = sub.add_parser("params", help="list every parameter with its unit and bounds")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_params)

    p = sub.add_parser("run", help="run a scenario through the closed loop")
    p.add_argument("scenario", help="scenario name (see `bbw scenarios`)")
    add_set_option(p, "override a parameter, e.g. --set plant.x_dz_mm=2.2 (repeatable)")
    p.add_argument("--params", type=Path, metavar="FILE",
                   help="a JSON object of NAME: VALUE overrides (e.g. from `bbw tune`); "
                        "--set wins over it")
    p.add_argument("--mcap", type=Path, help="write the session telemetry MCAP here")
    p.add_argument("--rrd", type=Path, help="write a Rerun recording here")
    p.add_argument("--connect", metavar="URL",
                   help="stream to a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=_cmd_run)

    laps = sub.add_parser("laps", help="synthetic lap lever references")
    laps_sub = laps.add_subparsers(dest="laps_command", required=True)
    p = laps_sub.add_parser("generate", help="write laps of a track as /bbw/lever MCAP files")
    p.add_argument("--track", default="valle", help="track name (valle, porto)")
    p.add_argument("--laps", type=int, default=5, help="number of laps")
    p.add_argument("--rider", default="Marchetti", help="rider profile")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.set_defaults(func=_cmd_laps_generate)
    if command in sub.choices:
        return parser

    from bbw.sessions.cli.analyze import add_parser as add_analyze_parser
    from bbw.sessions.cli.compare import add_parser as add_compare_parser
    from bbw.sessions.cli.figures import add_parser as add_figures_parser
    from bbw.sessions.cli.readme_figures import add_parser as add_readme_figures_parser
    from bbw.sessions.cli.replay import add_parser as add_replay_parser
    from bbw.sessions.cli.tune import add_parser as add_tune_parser

    add_replay_parser(sub)
    add_compare_parser(sub)
    add_analyze_parser(sub)
    add_tune_parser(sub)
    add_figures_parser(sub)
    add_readme_figures_parser(sub)
    for extend in extensions:
        extend(sub)
    return parser


def run_command(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> int:
    """Parse ``argv`` with ``parser`` and run the chosen command, mapping our errors to
    exit statuses (2 for usage, 1 for a failed run) with one line on stderr."""
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (UsageError, ParameterError, UnknownScenarioError) as exc:
        print(f"bbw: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (CoreError, SessionsError, ValueError, OSError) as exc:
        print(f"bbw: error: {exc}", file=sys.stderr)
        return EXIT_FAILED


def main(argv: list[str] | None = None) -> int:
    """The commands of this package (``bbw`` adds ``serve`` in :mod:`bbw.server.cli`)."""
    return run_command(build_parser(command=requested_command(argv)), argv)


if __name__ == "__main__":
    sys.exit(main())
