"""What every ``bbw`` command shares: exit statuses, usage errors, option parsers."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

__all__ = [
    "EXIT_FAILED", "EXIT_OK", "EXIT_USAGE", "UsageError", "parse_int", "parse_overrides",
    "read_params_file",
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
