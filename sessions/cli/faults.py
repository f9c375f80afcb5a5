"""``bbw analyze faults``: every injectable fault against its fault-free run.

``bbw analyze faults [--set NAME=VALUE]... [--json]``

Prints the table of :func:`bbw.sessions.fault_report.fault_table` (Markdown, the README's)
or, with ``--json``, ``{"bounds": {...}, "faults": [row, ...]}``. Exit status 0 when
every fault meets every bound, 1 when one does not (the table says which), 2 on bad
usage. Registered under ``bbw analyze`` by :func:`bbw.sessions.cli.analyze.add_parser`.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from bbw.sessions.cli import common
from bbw.sessions.fault_report import BOUNDS, fault_table, format_fault_table
from bbw.sessions.io.json_safe import dumps

__all__ = ["add_parser", "cmd_faults"]


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``faults`` to the subcommands of ``bbw analyze``."""
    f = subparsers.add_parser(
        "faults", help="fault injection: detection, safety and recovery per fault",
        description="Run every fault-* scenario and its fault-free twin; report detection "
                    "time, pressure over the request, finiteness and recovery.",
    )
    common.add_set_option(
        f, "override a parameter in every run, e.g. --set supervisor.enabled=false")
    f.add_argument("--json", action="store_true", help="print one JSON document")
    f.set_defaults(func=cmd_faults)
    return f


def cmd_faults(args: argparse.Namespace) -> int:
    """``bbw analyze faults``."""
    try:
        overrides = common.checked_overrides(args.set)
    except common.UsageError as exc:
        print(f"bbw analyze faults: {exc}", file=sys.stderr)
        return common.EXIT_USAGE
    rows = fault_table(overrides)
    if args.json:
        print(dumps({"bounds": BOUNDS, "faults": rows}))
    else:
        print(format_fault_table(rows))
    failed = [r["kind"] for r in rows if not all(r["meets"].values())]
    if failed and not args.json:
        print(f"outside a bound: {', '.join(failed)}", file=sys.stderr)
    return common.EXIT_FAILED if failed else common.EXIT_OK
