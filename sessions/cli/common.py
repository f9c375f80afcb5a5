"""What every ``bbw`` command shares: exit statuses, usage errors, option parsers."""

from __future__ import annotations

import argparse
import json
from collections.abc import Collection
from pathlib import Path
from typing import Any

from bbw.core.errors import ParameterError
from bbw.core.params import Params, with_overrides

__all__ = [
    "EXIT_FAILED", "EXIT_OK", "EXIT_USAGE", "UsageError", "add_set_option", "checked_overrides",
    "created_dir", "parse_int", "parse_overrides", "parse_subset", "read_params_file",
]

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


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


def add_set_option(parser: argparse.ArgumentParser, help: str) -> None:
    """Add the repeatable ``--set NAME=VALUE`` option (read by :func:`parse_overrides`)."""
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help=help)


def checked_overrides(items: list[str]) -> dict[str, str]:
    """:func:`parse_overrides` of ``items``, checked against the parameter tree: a
    :class:`UsageError` naming the first bad name or value."""
    overrides = parse_overrides(items)
    try:
        with_overrides(Params(), overrides)
    except ParameterError as exc:
        raise UsageError(str(exc)) from None
    return overrides


def parse_subset(option: str, text: str, known: Collection[str], what: str) -> list[str]:
    """The comma-separated names ``text`` of ``option``, each one of ``known``; a
    :class:`UsageError` naming the unknown ones (``what``: e.g. ``"figure(s)"``)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise UsageError(f"{option} {text!r}: unknown {what} {', '.join(unknown) or '(none)'};"
                         f" known: {', '.join(known)}")
    return names


def created_dir(option: str, path: Path) -> Path:
    """``path`` (of ``option``) made absolute and created with its parents; a
    :class:`UsageError` if it cannot be."""
    out_dir = path.expanduser().absolute()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{option} {path}: cannot be created ({exc})") from None
    return out_dir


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
