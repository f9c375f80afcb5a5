"""CSV lever files (docs/files.md §1.2): the header ``t_s,p_ref_bar``, more columns
ignored but an optional ``distance_m``; their samples read line by line."""

from __future__ import annotations

import os

import numpy as np

from bbw.sessions.errors import LeverFileError
from bbw.sessions.io.lap_checks import MIN_SAMPLES, LapLimits

__all__ = ["CSV_HEADER", "DISTANCE", "csv_samples"]

CSV_HEADER = ("t_s", "p_ref_bar")
DISTANCE = "distance_m"

PathLike = str | os.PathLike[str]


def _csv_lines(path: PathLike, raw: bytes, limits: LapLimits) -> tuple[list[str], int | None]:
    """The data lines of a CSV lever file and the column of ``distance_m`` (or None)."""
    if raw.count(b"\n") > limits.max_samples + 1:
        raise LeverFileError(
            path, f"has over {limits.max_samples} lines; a lap has at most"
            f" {limits.max_samples} samples"
        )
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise LeverFileError(
            path, f"is neither MCAP (no magic bytes) nor UTF-8 CSV text ({exc.reason})"
        ) from exc
    lines = text.splitlines()
    header = [name.strip() for name in lines[0].split(",")] if lines else []
    if tuple(header[:2]) != CSV_HEADER:
        first = lines[0][:60] if lines else ""
        raise LeverFileError(path, f"CSV header {first!r} must start with 't_s,p_ref_bar'")
    return lines[1:], header.index(DISTANCE) if DISTANCE in header else None


def csv_samples(
    path: PathLike, raw: bytes, *, salvage: bool, limits: LapLimits
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, bool]:
    """``t_s``, ``p_ref_bar``, ``distance_m`` (or None) of a CSV lever file and whether it
    was salvaged (cut at its first unreadable line)."""
    lines, distance_at = _csv_lines(path, raw, limits)
    columns = [0, 1] if distance_at is None else [0, 1, distance_at]
    names = ",".join([*CSV_HEADER, *([DISTANCE] if distance_at is not None else [])])
    rows: list[tuple[float, ...]] = []
    broken = False
    for line_number, line in enumerate(lines, start=2):
        if not line.strip():
            continue
        try:
            fields = line.split(",")
            rows.append(tuple(float(fields[j]) for j in columns))
        except (IndexError, ValueError) as exc:
            if salvage and len(rows) >= MIN_SAMPLES:
                broken = True
                break
            raise LeverFileError(
                path, f"line {line_number} ({line[:60]!r}) is not {names} numbers"
            ) from exc
    samples = np.array(rows, dtype=np.float64).reshape(-1, len(columns))
    distance = samples[:, 2] if distance_at is not None else None
    return samples[:, 0], samples[:, 1], distance, broken
