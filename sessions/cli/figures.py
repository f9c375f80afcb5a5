"""``bbw figures``: the paper's figures from our own runs, and a report beside its claims.

``bbw figures --out DIR [--only fig02,fig13,...] [--set NAME=VALUE]... [--json]``

Writes ``DIR/figNN_<name>.png`` for Figs. 2, 4, 5, 6, 10, 11, 12, 13, 14, 15 and 16
(drawn and written by :func:`bbw.sessions.figures.make_figures`) and ``DIR/report.md``
(:mod:`bbw.sessions.figures.report`), which puts our numbers beside the paper's claims
and says where they differ. ``--json``
prints ``{"out": DIR, "report": PATH, "figures": [{"id", "path", "title", "numbers"}]}``.

Exit status: 0, 1 when a run or a file failed, 2 on bad usage (an unknown figure id, a
bad ``--set``). Wired into the ``bbw`` parser by ``bbw.sessions.cli.main`` through
:func:`add_parser`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from bbw.core.errors import CoreError
from bbw.sessions.cli import common
from bbw.sessions.errors import SessionsError
from bbw.sessions.figures import FIGURES, make_figures
from bbw.sessions.figures.report import write_report
from bbw.sessions.io.json_safe import dumps

__all__ = ["add_parser", "cmd_figures"]


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``figures`` command to ``subparsers`` (from ``add_subparsers``)."""
    p = subparsers.add_parser(
        "figures",
        help="the paper's figures (PNG) from our own runs, with a report beside its claims",
        description="Make Figs. 2, 4, 5, 6, 10-16 of the paper from simulated runs and write "
        "report.md with our numbers beside the paper's.",
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory")
    p.add_argument("--only", default=None, metavar="IDS",
                   help=f"comma-separated subset of {','.join(FIGURES)}")
    common.add_set_option(p, "override a parameter for every run (repeatable)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=cmd_figures)
    return p


def cmd_figures(args: argparse.Namespace) -> int:
    """Run ``bbw figures``; returns the exit status (0 ok, 1 failed, 2 usage)."""
    try:
        overrides = common.checked_overrides(args.set)
        ids = None
        if args.only is not None:
            ids = common.parse_subset("--only", args.only, FIGURES, "figure(s)")
    except common.UsageError as exc:
        print(f"bbw: error: {exc}", file=sys.stderr)
        return common.EXIT_USAGE
    progress = None
    if sys.stderr.isatty():
        def progress(line: str) -> None:
            sys.stderr.write("\r\033[K" + line)
            sys.stderr.flush()
    try:
        outputs = make_figures(args.out, ids=ids, overrides=overrides, progress=progress)
        report = write_report(outputs, args.out, overrides)
    except (CoreError, SessionsError, ValueError, OSError) as exc:
        print(f"bbw: error: {exc}", file=sys.stderr)
        return common.EXIT_FAILED
    finally:
        if progress is not None:
            sys.stderr.write("\r\033[K")
    if args.json:
        print(dumps({"out": str(args.out), "report": str(report), "figures": [
            {"id": o.id, "path": str(o.path), "title": o.title, "numbers": o.numbers}
            for o in outputs]}))
    else:
        for o in outputs:
            print(f"{o.path}  {o.title}")
        print(f"{report}  report")
    return common.EXIT_OK
