"""``bbw replay``: replay logged laps in parallel (docs/design.md §4.6).

``bbw replay FILE|DIR... [--out DIR] [--telemetry all|worst:N|none] [--table FILE]
[--workers N] [--scheduler tcp://HOST:PORT] [--dask]
[--grid NAME=v1,v2,...]... [--set NAME=VALUE]... [--salvage] [--json]``

A DIR stands for its ``*.mcap`` and ``*.csv`` files, sorted by name. Every input is run
once per grid point (the cartesian product of the ``--grid`` values, on top of the
``--set`` values). Everything that can be checked before the first lap runs is checked
first (parameter names and values, inputs, output names): bad usage exits with 2 and
starts nothing. A bad input fails alone (exit 1) and the others are still replayed.
With ``--out``, the KPI table of every run is written as ``DIR/kpis.parquet`` (or to
``--table``) and the telemetry MCAP of the runs ``--telemetry`` chooses (default: the
worst 10 and every salvaged one, :mod:`bbw.sessions.batch_output`).

Wired into the ``bbw`` parser by ``bbw.sessions.cli.main`` through :func:`add_parser`.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import time
from pathlib import Path
from typing import IO, Any

from bbw.core.errors import ParameterError
from bbw.core.params import Params, with_overrides
from bbw.core.telemetry import Telemetry
from bbw.sessions.batch import LapJob, LapOutcome, expand_grid, grid_label
from bbw.sessions.batch_output import DEFAULT_TELEMETRY, TelemetryChoice, run_batch_keeping
from bbw.sessions.batch_summary import RUN_KPIS, summarize
from bbw.sessions.cli import common
from bbw.sessions.corners import CornerError, CornerTableJson, reference_label
from bbw.sessions.io.channel_table import parse_channel_map
from bbw.sessions.io.json_safe import dumps

__all__ = [
    "ProgressBar", "add_parser", "batch_mode", "check_mode", "collect_inputs", "output_name",
    "run_with_progress",
    "parse_grid",
]

INPUT_SUFFIXES = (".mcap", ".csv")
_SCHEDULER = re.compile(r"^tcp://[^\s/:]+:\d{1,5}$")
_UNSAFE_NAME_CHARS = re.compile(r"[^A-Za-z0-9._=+-]")


# --- arguments ------------------------------------------------------------------------


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive integer")
    return value


def _telemetry_choice(text: str) -> TelemetryChoice:
    try:
        return TelemetryChoice.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def table_path(args: argparse.Namespace) -> Path | None:
    """``--table``, else ``kpis.parquet`` in ``--out``, else None."""
    if args.table is not None:
        return Path(args.table).expanduser().absolute()
    return None if args.out is None else args.out.expanduser().absolute() / "kpis.parquet"


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``replay`` command to ``subparsers`` (from ``add_subparsers``)."""
    p = subparsers.add_parser(
        "replay",
        help="replay logged laps (lever-reference MCAP/CSV files) in parallel",
        description="Replay logged laps through the closed loop on all cores or on Dask.",
    )
    p.add_argument("inputs", nargs="+", metavar="FILE|DIR",
                   help="lever-reference files; a directory stands for its *.mcap and *.csv")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="write one telemetry MCAP per input and grid point here")
    p.add_argument("--telemetry", type=_telemetry_choice, metavar="all|worst:N|none",
                   help="which runs write their telemetry MCAP in --out (default "
                        f"{DEFAULT_TELEMETRY}: the worst {DEFAULT_TELEMETRY.worst} by mse_bar2"
                        " and every salvaged run)")
    p.add_argument("--table", type=Path, metavar="FILE",
                   help="write the per-event KPI table of every run here as Parquet "
                        "(default with --out: DIR/kpis.parquet)")
    p.add_argument("--workers", type=_positive_int, metavar="N",
                   help="worker processes (default: all cores); with --dask, LocalCluster size")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run on the workers of this Dask scheduler (paths must be valid there)")
    p.add_argument("--dask", action="store_true",
                   help="run on a local Dask cluster (distributed.LocalCluster)")
    p.add_argument("--grid", action="append", default=[], metavar="NAME=v1,v2,...",
                   help="run every input for each value (repeatable: all combinations)")
    common.add_set_option(p, "override a parameter, e.g. --set plant.x_dz_mm=2.2 (repeatable)")
    p.add_argument("--rrd", type=Path, metavar="FILE",
                   help="write one Rerun recording with every replayed lap overlaid on lap_time")
    p.add_argument("--connect", metavar="URL",
                   help="stream the laps to a running Rerun viewer "
                        "(e.g. rerun+http://127.0.0.1:9876/proxy)")
    p.add_argument("--channel", action="append", default=[], metavar="NAME=COLUMN",
                   help="read the inputs as logger channel tables, taking bbw channel NAME "
                        "(p_ref_bar, t_s, p_bar, x_mm, i_a, distance_m) from COLUMN, e.g. "
                        "--channel p_ref_bar='Brake Press F' (repeatable)")
    p.add_argument("--reference-lap", metavar="FILE|N",
                   help="lap the per-corner table compares against: a file name (with or "
                        "without its suffix) or a 0-based index (default: the first lap)")
    p.add_argument("--salvage", action="store_true",
                   help="replay the readable prefix of a truncated or corrupt file")
    p.add_argument("--json", action="store_true",
                   help="print one JSON list with a document per input and grid point")
    p.set_defaults(func=cmd_replay)
    return p


def parse_grid(items: list[str]) -> dict[str, list[str]]:
    """``["plant.x_dz_mm=2,2.2"]`` -> ``{"plant.x_dz_mm": ["2", "2.2"]}``.

    Raises :class:`bbw.sessions.cli.main.UsageError` for a malformed item, an empty value or a
    name given twice.
    """
    grid: dict[str, list[str]] = {}
    for item in items:
        name, sep, values = item.partition("=")
        name = name.strip()
        choices = [v.strip() for v in values.split(",")]
        if not sep or not name or not all(choices):
            raise common.UsageError(
                f"--grid {item!r}: expected NAME=v1,v2,..., e.g. plant.x_dz_mm=1.8,2.0,2.2"
            )
        if name in grid:
            raise common.UsageError(f"--grid {name} is given twice; list all values in one")
        if len(set(choices)) != len(choices):
            raise common.UsageError(f"--grid {item!r} repeats a value")
        grid[name] = choices
    return grid


def collect_inputs(items: list[str]) -> list[Path]:
    """The input files: files as given, directories expanded to their sorted inputs.

    Paths are made absolute (Dask workers may run elsewhere) and duplicates dropped. A
    path that does not exist is kept: it fails as an input, not as usage.
    """
    found: list[Path] = []
    for item in items:
        path = Path(item).expanduser()
        if path.is_dir():
            found.extend(
                sorted(p for p in path.iterdir()
                       if p.is_file() and p.suffix.lower() in INPUT_SUFFIXES)
            )
        else:
            found.append(path)
    return list(dict.fromkeys(p.absolute() for p in found))


def output_name(stem: str, grid_point: dict[str, Any]) -> str:
    """``lap03.mcap``, or ``lap03__plant.x_dz_mm=2.2__estimator.enabled=false.mcap``."""
    parts = [stem, *(f"{k}={v}" for k, v in grid_point.items())]
    return _UNSAFE_NAME_CHARS.sub("_", "__".join(parts)) + ".mcap"


def _check_parameters(overrides: dict[str, str], grid: dict[str, list[str]]) -> None:
    both = sorted(set(overrides) & set(grid))
    if both:
        raise common.UsageError(f"{both[0]} is given in both --set and --grid")
    with_overrides(Params(), overrides)  # names the bad --set before any grid value
    for name, values in grid.items():
        for value in values:
            with_overrides(Params(), {**overrides, name: value})
    for point in expand_grid(grid):  # combinations (e.g. a dead zone past the stroke)
        with_overrides(Params(), {**overrides, **point})


def check_mode(args: argparse.Namespace) -> None:
    """:class:`bbw.sessions.cli.main.UsageError` for ``--scheduler`` with ``--dask`` or
    ``--workers``, or a scheduler address that is not ``tcp://HOST:PORT``."""
    if args.scheduler is not None:
        if args.dask:
            raise common.UsageError("--scheduler and --dask exclude each other")
        if args.workers is not None:
            raise common.UsageError("--workers has no effect with --scheduler")
        if not _SCHEDULER.match(args.scheduler):
            raise common.UsageError(
                f"--scheduler {args.scheduler!r}: expected tcp://HOST:PORT, "
                "e.g. tcp://10.0.0.5:8786"
            )


def _plan(args: argparse.Namespace) -> list[LapJob]:
    """Every job of the command, or UsageError / ParameterError before anything runs."""
    check_mode(args)
    overrides = common.parse_overrides(args.set)
    grid = parse_grid(args.grid)
    _check_parameters(overrides, grid)
    try:
        channels = parse_channel_map(args.channel) if args.channel else {}
    except ValueError as exc:
        raise common.UsageError(f"--channel: {exc}") from None
    inputs = collect_inputs(args.inputs)
    if not inputs:
        raise common.UsageError(
            f"no input files found in {' '.join(args.inputs)} (expected *.mcap or *.csv)"
        )
    if args.reference_lap is not None:
        try:  # to its file name: an index counts the inputs, not only the laps that ran
            args.reference_lap = reference_label([p.name for p in inputs], args.reference_lap)
        except CornerError as exc:
            raise common.UsageError(f"--reference-lap: {exc}") from None
    points = expand_grid(grid)
    out_dir = None
    if args.out is not None:
        out_dir = args.out.expanduser().absolute()
        if out_dir.exists() and not out_dir.is_dir():
            raise common.UsageError(f"--out {args.out}: exists and is not a directory")
    jobs: list[LapJob] = []
    targets: dict[Path, Path] = {}
    for path in inputs:
        for point in points:
            out_path = None
            if out_dir is not None:
                out = out_dir / output_name(path.stem, point)
                if out in targets:
                    raise common.UsageError(
                        f"{targets[out]} and {path} would both write {out.name} in --out;"
                        " rename one of them"
                    )
                if out in inputs:
                    raise common.UsageError(f"--out would overwrite the input {out}")
                targets[out] = path
                out_path = str(out)
            jobs.append(
                LapJob(
                    str(path), overrides, point, out_path, args.salvage,
                    keep_telemetry=args.rrd is not None or args.connect is not None,
                    channels=channels,
                )
            )
    if args.telemetry is not None and out_dir is None:
        raise common.UsageError("--telemetry chooses the files of --out: give --out DIR")
    table = table_path(args)
    if table is not None and (table in targets or table in inputs):
        raise common.UsageError(f"--table {table} would overwrite a telemetry file or input")
    if out_dir is not None:
        common.created_dir("--out", args.out)
    return jobs


# --- progress -------------------------------------------------------------------------


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--"
    seconds = int(round(seconds))
    return f"{seconds // 60}:{seconds % 60:02d}" if seconds >= 60 else f"{seconds} s"


class ProgressBar:
    """A one-line ``\\r`` progress bar: count, rate, ETA and failures so far.

    Parameters
    ----------
    stream : text stream
        Where to draw (stderr); the bar is only drawn if the caller decides it is a TTY.
    total : int
        Number of laps.
    width : int
        Characters of the bar itself.
    unit : str
        What is counted (``"laps"``, ``"runs"``).
    """

    def __init__(self, stream: IO[str], total: int, *, width: int = 28,
                 unit: str = "laps") -> None:
        self.stream = stream
        self.total = total
        self.width = width
        self.unit = unit
        self.failed = 0
        self.start_s = time.perf_counter()

    def render(self, done: int, elapsed_s: float) -> str:
        """The bar text after ``done`` laps in ``elapsed_s`` seconds."""
        filled = int(self.width * done / self.total) if self.total else self.width
        rate = done / elapsed_s if elapsed_s > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else math.inf
        failed = f"  {self.failed} failed" if self.failed else ""
        return (
            f"[{'#' * filled}{'.' * (self.width - filled)}] {done}/{self.total} {self.unit}"
            f"  {rate:.1f} {self.unit}/s  ETA {_duration(eta)}{failed}"
        )

    def draw(self, done: int) -> None:
        """Redraw the line after ``done`` laps (a newline once all are done)."""
        text = self.render(done, time.perf_counter() - self.start_s)
        self.stream.write(f"\r{text}\x1b[K")  # \x1b[K: erase what a longer line left
        if done >= self.total:
            self.stream.write("\n")
        self.stream.flush()

    def __call__(self, done: int, total: int, outcome: LapOutcome) -> None:
        """The :func:`bbw.sessions.batch.run_batch` progress callback."""
        self.total = total
        self.failed += 0 if outcome.ok else 1
        self.draw(done)


# --- output ---------------------------------------------------------------------------


def _document(outcome: LapOutcome) -> dict[str, Any]:
    """The ``--json`` document of one input and grid point."""
    result: dict[str, Any] = dict(outcome.result_json or {})
    doc = {
        "source": outcome.path,
        "grid_point": outcome.grid_point,
        "ok": outcome.ok,
        "error": outcome.error,
        "scenario": result.get("scenario", f"replay:{Path(outcome.path).name}"),
        "kpis": result.get("kpis"),
        "events": result.get("events", []),
        "salvaged": result.get("salvaged", False),
        "telemetry": outcome.out_path if outcome.ok else None,
    }
    if "measured" in result:
        doc["measured"] = result["measured"]
    return doc


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4g}"
    return str(value)


def _table(header: list[str], rows: list[list[str]], *, text_columns: int = 1) -> list[str]:
    """Aligned rows: the first ``text_columns`` left-aligned, the numbers right-aligned."""
    widths = [max(len(r[k]) for r in [header, *rows]) for k in range(len(header))]
    lines = []
    for row in [header, *rows]:
        pairs = enumerate(zip(row, widths, strict=True))
        cells = [c.ljust(w) if k < text_columns else c.rjust(w) for k, (c, w) in pairs]
        lines.append("  " + "  ".join(cells).rstrip())
    return lines


def _reason(outcome_path: str, error: str | None) -> str:
    """The error without a leading ``"<file name>: "`` already shown next to it."""
    text = error or "unknown error"
    prefix = f"{Path(outcome_path).name}: "
    return text[len(prefix):] if text.startswith(prefix) else text


def _corner_lines(table: CornerTableJson, label: str) -> list[str]:
    """The per-corner table of one grid point: mean, worst and reference per corner, then
    each lap against the reference."""
    if not table["corners"]:
        return []
    ref = table["reference_lap"]
    lines = ["", f"per corner{label}: {table['kpi']} of the worst event at each corner,"
             f" reference lap {ref}"]
    header = ["corner", "at [m]", "laps", "mean", "worst", "worst lap", "reference"]
    rows = [
        [c["corner"], _fmt(c["distance_m"]), str(c["laps"]), _fmt(c["mean"]),
         _fmt(c["worst"]), c["worst_lap"] or "-", _fmt(c["reference"])]
        for c in table["corners"]
    ]
    lines += _table(header, rows)
    lines += ["", f"per corner{label}: each lap against {ref} (difference of {table['kpi']};"
              " + is worse)"]
    header = ["lap", *(c["corner"] for c in table["corners"])]
    rows = []
    for lap in table["laps"]:
        if lap == ref:
            cells = [_fmt(c["reference"]) for c in table["corners"]]
            rows.append([f"{lap} (reference)", *cells])
            continue
        deltas = [c["delta"][lap] for c in table["corners"]]
        rows.append([lap, *("-" if d is None else f"{d:+.3g}" for d in deltas)])
    return lines + _table(header, rows)


def summary_text(
    outcomes: list[LapOutcome], elapsed_s: float, out_dir: Path | None,
    *, reference_lap: str | None = None,
) -> str:
    """The human-readable report: per lap, per grid point, per corner, worst events,
    failures."""
    summary = summarize(outcomes, reference_lap=reference_lap)
    with_grid = any(o.grid_point for o in outcomes)
    rate = len(outcomes) / elapsed_s if elapsed_s > 0 else 0.0
    lines = [
        f"replayed {summary['laps']} lap runs: {summary['ok']} ok, {summary['failed']} failed"
        f" in {elapsed_s:.1f} s ({rate:.2f} laps/s)",
        "",
        "per lap",
    ]
    header = ["source", *(["grid point"] if with_grid else []), "events", *RUN_KPIS]
    rows = []
    for o in outcomes:
        name = Path(o.path).name
        if o.ok and o.result_json is not None:
            k = o.result_json["kpis"]
            flag = " (salvaged)" if o.result_json.get("salvaged") else ""
            cells = [_fmt(k.get("braking_events")), *(_fmt(k.get(n)) for n in RUN_KPIS)]
            name += flag
        else:
            cells = ["FAILED", *("" for _ in RUN_KPIS)]
        rows.append([name, *([grid_label(o.grid_point)] if with_grid else []), *cells])
    lines += _table(header, rows, text_columns=2 if with_grid else 1)

    lines += ["", "per grid point (mean / worst over the laps that ran)"]
    header = ["grid point", "laps ok", *RUN_KPIS]
    rows = []
    for point in summary["grid_points"]:
        stats = point["kpis"]
        cells = [f"{_fmt(stats[n]['mean'])} / {_fmt(stats[n]['worst'])}" for n in RUN_KPIS]
        rows.append([point["label"], f"{point['ok']}/{point['laps']}", *cells])
    lines += _table(header, rows)
    for point in summary["grid_points"]:
        if "corners" in point:
            label = f" ({point['label']})" if with_grid else ""
            lines += _corner_lines(point["corners"], label)

    if summary["worst_events"]:
        lines += ["", "worst braking events (by mse_bar2)"]
        header = ["source", *(["grid point"] if with_grid else []), "event", "mse_bar2",
                  "t_start_s", "peak_p_ref_bar"]
        rows = [
            [Path(e["source"]).name, *([grid_label(e["grid_point"])] if with_grid else []),
             str(e["event"]), _fmt(e["mse_bar2"]), _fmt(e["t_start_s"]),
             _fmt(e["peak_p_ref_bar"])]
            for e in summary["worst_events"]
        ]
        lines += _table(header, rows, text_columns=2 if with_grid else 1)

    if summary["failures"]:
        lines += ["", "failures"]
        for f in summary["failures"]:
            where = f" [{grid_label(f['grid_point'])}]" if with_grid else ""
            lines.append(f"  {Path(f['source']).name}{where}: {_reason(f['source'], f['error'])}")
    written = sum(1 for o in outcomes if o.ok and o.out_path)
    if out_dir is not None:
        lines += ["", f"telemetry written to {out_dir} ({written} files)"]
    return "\n".join(lines)


# --- the command ----------------------------------------------------------------------


def batch_mode(*, workers: int | None, scheduler: str | None, dask: bool) -> dict[str, Any]:
    """The keyword arguments of :func:`bbw.sessions.batch.run_batch` for ``--workers``,
    ``--scheduler`` and ``--dask`` (checked by :func:`check_mode`)."""
    if scheduler is not None:
        return {"scheduler": scheduler}
    if dask:
        return {"dask_local_workers": workers or os.cpu_count() or 1}
    return {"workers": workers}


def _error(message: object) -> None:
    print(f"bbw: error: {message}", file=sys.stderr)


def _write_recording(
    outcomes: list[LapOutcome], jobs: list[LapJob], *, rrd: Path | None, url: str | None
) -> None:
    """One recording of every lap that replayed, numbered in input order from 0, each
    labelled by its file (and grid point) and placed on its track when it can be."""
    import uuid

    from bbw.sessions.corners import place_lap
    from bbw.sessions.io.lever import read_lever
    from bbw.sessions.io.rerun_output import LapSeries, write_laps_rrd

    with_grid = any(o.grid_point for o in outcomes)
    laps: list[LapSeries] = []
    for outcome, job in zip(outcomes, jobs, strict=True):
        if not outcome.ok or outcome.telemetry is None or outcome.result_json is None:
            continue
        telemetry = Telemetry(outcome.telemetry)
        ref = read_lever(outcome.path, salvage=job.salvage, channels=job.channels or None)
        placement = place_lap(ref)
        distance_m = None if placement is None else placement.distance_m_at(telemetry["t_s"])
        label = Path(outcome.path).name
        if with_grid:
            label += f" [{grid_label(outcome.grid_point)}]"
        laps.append(LapSeries(len(laps), label, telemetry, outcome.result_json["events"],
                              distance_m))
    if not laps:
        raise ValueError("no lap replayed, so there is nothing to record")
    write_laps_rrd(rrd, laps, session_id=str(uuid.uuid4()), url=url)


def run_with_progress(
    jobs: list[LapJob], *, unit: str = "laps", **batch: Any
) -> tuple[list[LapOutcome], float]:
    """:func:`bbw.sessions.batch_output.run_batch_keeping` of ``jobs`` (``batch``: its other
    keywords; ``telemetry`` "all" unless given), with a :class:`ProgressBar` on stderr if
    it is a TTY; the outcomes and the wall time [s]."""
    progress = ProgressBar(sys.stderr, len(jobs), unit=unit) if sys.stderr.isatty() else None
    if progress is not None:
        progress.draw(0)  # workers take a moment to start: show the bar at once
    start_s = time.perf_counter()
    batch.setdefault("telemetry", TelemetryChoice("all"))
    outcomes = run_batch_keeping(jobs, progress=progress, **batch)
    return outcomes, time.perf_counter() - start_s


def cmd_replay(args: argparse.Namespace) -> int:
    """Run ``bbw replay``; returns the exit status (0 all ok, 1 some failed, 2 usage)."""
    try:
        jobs = _plan(args)
    except (common.UsageError, ParameterError) as exc:
        _error(exc)
        return common.EXIT_USAGE
    try:
        outcomes, elapsed_s = run_with_progress(
            jobs, telemetry=args.telemetry or DEFAULT_TELEMETRY, table=table_path(args),
            **batch_mode(workers=args.workers, scheduler=args.scheduler, dask=args.dask))
    except (OSError, TimeoutError) as exc:  # the Dask scheduler cannot be reached
        _error(f"cannot run the batch or write its table: {exc}")
        return common.EXIT_FAILED
    if args.rrd is not None or args.connect is not None:
        try:
            _write_recording(outcomes, jobs, rrd=args.rrd, url=args.connect)
        except (OSError, RuntimeError, ValueError) as exc:
            _error(f"cannot write the Rerun recording: {exc}")
            return common.EXIT_FAILED
    if args.json:
        print(dumps([_document(o) for o in outcomes]))
    else:
        out_dir = args.out.expanduser().absolute() if args.out is not None else None
        try:
            text = summary_text(outcomes, elapsed_s, out_dir, reference_lap=args.reference_lap)
        except CornerError:  # the reference lap failed to replay: the others still compare
            _error(f"--reference-lap {args.reference_lap} did not replay; "
                   "the per-corner table compares against the first lap that did")
            text = summary_text(outcomes, elapsed_s, out_dir)
        print(text)
    return common.EXIT_OK if all(o.ok for o in outcomes) else common.EXIT_FAILED
