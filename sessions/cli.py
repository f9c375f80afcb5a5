"""The ``bbw`` command line (DESIGN.md §4.6).

Exit status: 0 on success, 1 when a run or an input failed, 2 on bad usage (unknown
scenario, unknown parameter, a value out of range), with one line on stderr that names
what was wrong.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from core.errors import CoreError, ParameterError
from core.params import describe, flatten
from sessions.errors import SessionsError
from sessions.runner import SessionResult, run_scenario
from sessions.scenarios import SCENARIOS, UnknownScenarioError

__all__ = [
    "build_parser", "main", "parse_int", "parse_overrides", "read_params_file", "run_command",
]

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def package_version() -> str:
    """Installed version of bbw (``"0+unknown"`` when run from a source tree)."""
    try:
        return version("bbw")
    except PackageNotFoundError:
        return "0+unknown"


class UsageError(Exception):
    """Bad command-line usage: exit status 2."""


def parse_overrides(items: list[str]) -> dict[str, str]:
    """``["plant.x_dz_mm=2.2", ...]`` -> ``{"plant.x_dz_mm": "2.2"}``."""
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise UsageError(f"--set {item!r}: expected NAME=VALUE, e.g. plant.x_dz_mm=2.2")
        out[name.strip()] = value.strip()
    return out


def parse_int(option: str, text: str, *, minimum: int = 0) -> int:
    """The integer value ``text`` of ``option``; :class:`UsageError` naming the option if
    it is not an integer or below ``minimum``."""
    try:
        value = int(text)
    except ValueError:
        raise UsageError(f"{option} {text!r} is not an integer") from None
    if value < minimum:
        raise UsageError(f"{option} {value} must be >= {minimum}")
    return value


def read_params_file(path: Path | None) -> dict[str, Any]:
    """Overrides from a JSON parameter file: ``{"plant.x_dz_mm": 2.2, ...}`` (or the
    same under a ``"set"`` key, as the REST API takes it); ``{}`` for None."""
    if path is None:
        return {}
    try:
        doc = json.loads(Path(path).read_text())
    except OSError as exc:
        raise UsageError(f"--params {path}: cannot be read ({exc.strerror})") from None
    except ValueError as exc:
        raise UsageError(f"--params {path}: not JSON ({exc})") from None
    if isinstance(doc, dict) and isinstance(doc.get("set"), dict):
        doc = doc["set"]
    if not isinstance(doc, dict) or not all(isinstance(k, str) for k in doc):
        raise UsageError(f"--params {path}: expected a JSON object of NAME: VALUE")
    return doc


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4g}"
    return str(value)


def kpi_table(result: SessionResult) -> str:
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
        lines.append("")
        lines.append("  " + "  ".join(f"{c:>12}" if i else f"{c:>5}" for i, c in enumerate(cols)))
        for e in result.events:
            d = e.as_dict()
            lines.append(
                "  " + "  ".join(
                    f"{_fmt(d[c]):>12}" if i else f"{d[c]:>5}" for i, c in enumerate(cols)
                )
            )
    return "\n".join(lines)


def _json_default(value: Any) -> Any:
    if hasattr(value, "item"):
        return value.item()
    raise TypeError(f"cannot serialise {type(value).__name__}")


def _clean(value: Any) -> Any:
    """NaN and infinity as JSON null (strict JSON)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_clean(v) for v in value]
    if hasattr(value, "item"):
        return _clean(value.item())
    return value


def dumps(document: Any) -> str:
    """Strict JSON (NaN -> null) of a result document."""
    return json.dumps(_clean(document), default=_json_default, allow_nan=False)


def write_outputs(
    result: SessionResult, *, mcap: Path | None, rrd: Path | None, connect: str | None,
    session_id: str,
) -> None:
    """Write the telemetry MCAP and/or Rerun recording of a finished run."""
    if mcap is not None:
        from sessions.telemetry_mcap import write_telemetry_mcap

        write_telemetry_mcap(
            mcap, result.telemetry, result.events, scenario=result.scenario,
            params=flatten(result.params), version=package_version(),
            parameter_changes=result.parameter_changes,
        )
    if rrd is not None or connect is not None:
        from sessions import rerun_output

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
    result = run_scenario(args.scenario, overrides)
    write_outputs(
        result, mcap=args.mcap, rrd=args.rrd, connect=args.connect, session_id=str(uuid.uuid4())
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
    from sessions.circuit import load_track
    from sessions.lapgen import generate_stint, get_rider
    from sessions.lever import write_lever_mcap

    track = load_track(args.track)
    traces = generate_stint(track, laps=args.laps, rider=get_rider(args.rider), seed=args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    for trace in traces:
        path = args.out / f"{track.name}_{str(trace.rider).lower()}_lap{trace.lap_index:03d}.mcap"
        write_lever_mcap(path, trace.t_s, trace.p_ref_bar, metadata=trace.metadata())
        print(f"{path}  {trace.lap_time_s:.2f} s  {len(trace.braking_events)} braking events")
    return EXIT_OK


def build_parser(
    extensions: tuple[Callable[[Any], Any], ...] = (),
) -> argparse.ArgumentParser:
    """The argument parser of ``bbw``; each of ``extensions`` is called with the
    subparsers action to add commands of other packages (``server`` adds ``serve``)."""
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
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a parameter, e.g. --set plant.x_dz_mm=2.2 (repeatable)")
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

    from sessions.analyze_cli import add_parser as add_analyze_parser
    from sessions.compare_cli import add_parser as add_compare_parser
    from sessions.figures_cli import add_parser as add_figures_parser
    from sessions.replay_cli import add_parser as add_replay_parser
    from sessions.tune_cli import add_parser as add_tune_parser

    add_replay_parser(sub)
    add_compare_parser(sub)
    add_analyze_parser(sub)
    add_tune_parser(sub)
    add_figures_parser(sub)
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
    """The commands of this package (``bbw`` adds ``serve`` in :mod:`server.cli`)."""
    return run_command(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
