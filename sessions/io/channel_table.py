"""Channel tables exported by logger software, read as a lever reference.

A logger export is text: optional metadata rows on top (``Venue,Valle``,
``"Driver";"Rossi"``), a names row, an optional units row (``s;bar;mm``), then one row
per sample. The separator is a tab, ``;`` or ``,`` (the first of them that gives a row
naming every mapped column); with ``;`` or a tab a decimal comma (``12,5``) is read as a point.
A channel map names the columns: ``{"p_ref_bar": "Brake Press F", "t_s": "Time"}``
(``t_s`` defaults to a column named ``Time``, ``t`` or ``t_s``). The names row is the
first row that holds every mapped name. Each mapped channel is converted to bbw's unit
from the unit of its column (:data:`UNITS`); a column without a unit is taken to be in
bbw's unit already; a unit map (:func:`parse_unit_map`, ``{"p_ref_bar": "psi"}``) gives the
unit of a channel instead of the units row, for a table without one.

Channels: ``p_ref_bar`` (required) is the lever request; ``p_bar``, ``x_mm`` and ``i_a``
are measured channels (they go to the measured-vs-simulated comparison of a replay);
``distance_m`` is the lap distance. Metadata rows whose first cell is a known key
(:data:`METADATA_KEYS`) fill the ``bbw.lap`` record (``track``, ``rider``, ``lap``,
``date``).
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from bbw.sessions.errors import LeverFileError

__all__ = [
    "CHANNELS",
    "METADATA_KEYS",
    "UNITS",
    "ChannelTable",
    "parse_channel_map",
    "parse_unit_map",
    "read_channel_table",
]

PathLike = str | os.PathLike[str]

#: bbw channel -> what it is (the keys a channel map may use).
CHANNELS: dict[str, str] = {
    "t_s": "time from the lap start [s]",
    "p_ref_bar": "brake pressure requested by the lever [bar]",
    "p_bar": "measured brake pressure [bar]",
    "x_mm": "measured actuator position [mm]",
    "i_a": "measured motor current [A]",
    "distance_m": "distance from the start line [m]",
}
#: bbw channel -> {unit as written by loggers (lower case): factor to bbw's unit}.
UNITS: dict[str, dict[str, float]] = {
    "t_s": {"s": 1.0, "sec": 1.0, "ms": 1e-3, "min": 60.0},
    "p_ref_bar": {"bar": 1.0, "psi": 0.0689475729, "kpa": 0.01, "mpa": 10.0},
    "x_mm": {"mm": 1.0, "m": 1e3, "cm": 10.0},
    "i_a": {"a": 1.0, "ma": 1e-3},
    "distance_m": {"m": 1.0, "km": 1e3},
}
UNITS["p_bar"] = UNITS["p_ref_bar"]
#: First cell of a metadata row (lower case) -> key of the ``bbw.lap`` record.
METADATA_KEYS: dict[str, str] = {
    "track": "track", "venue": "track", "circuit": "track",
    "rider": "rider", "driver": "rider", "racer": "rider",
    "lap": "lap", "date": "date",
}
_TIME_NAMES = ("time", "t", "t_s")
_SEPARATORS = ("\t", ";", ",")


@dataclass(frozen=True, eq=False)
class ChannelTable:
    """The mapped channels of a logger export, in bbw's units.

    Parameters
    ----------
    t_s, p_ref_bar : ndarray
        Sample times (s) and lever request (bar).
    measured : dict of str to ndarray or None
        ``t_s`` with the mapped ones of ``p_bar``, ``x_mm``, ``i_a``; None if none mapped.
    distance_m : ndarray or None
        Lap distance at ``t_s`` (m), if mapped.
    metadata : dict of str to str
        The ``bbw.lap`` record from the metadata rows.
    """

    t_s: np.ndarray
    p_ref_bar: np.ndarray
    measured: dict[str, np.ndarray] | None
    distance_m: np.ndarray | None
    metadata: dict[str, str]


def parse_channel_map(items: list[str] | Mapping[str, str]) -> dict[str, str]:
    """``["p_ref_bar=Brake Press F"]`` (or a mapping) -> ``{"p_ref_bar": "Brake Press F"}``.

    Raises ``ValueError`` naming the item for a malformed item, an unknown bbw channel, a
    channel given twice or a map without ``p_ref_bar``.
    """
    pairs = list(items.items()) if isinstance(items, Mapping) else []
    if not isinstance(items, Mapping):
        for item in items:
            name, sep, column = item.partition("=")
            if not sep or not name.strip() or not column.strip():
                raise ValueError(f"channel {item!r}: expected NAME=COLUMN, e.g. p_ref_bar=BrakeF")
            pairs.append((name, column))
    channels: dict[str, str] = {}
    for name, column in pairs:
        name, column = str(name).strip(), str(column).strip().strip('"')
        if name not in CHANNELS:
            raise ValueError(f"channel {name!r} is not one of {', '.join(CHANNELS)}")
        if name in channels:
            raise ValueError(f"channel {name} is mapped twice")
        channels[name] = column
    if "p_ref_bar" not in channels:
        raise ValueError("the channel map needs p_ref_bar=COLUMN (the lever pressure column)")
    return channels


def parse_unit_map(items: list[str], channels: Mapping[str, str]) -> dict[str, str]:
    """``["p_ref_bar=psi"]`` -> ``{"p_ref_bar": "psi"}``: the unit of mapped channels,
    overriding the units row.

    Raises ``ValueError`` naming the item for a malformed item, a channel that is not in
    ``channels`` (the channel map, ``t_s`` always allowed), a unit given twice or a unit
    that is not one of the channel's (:data:`UNITS`).
    """
    units: dict[str, str] = {}
    for item in items:
        name, sep, unit = (part.strip() for part in item.partition("="))
        if not sep or not name or not unit:
            raise ValueError(f"unit {item!r}: expected NAME=UNIT, e.g. p_ref_bar=psi")
        if name not in channels and name != "t_s":
            mapped = ", ".join(["t_s", *(c for c in channels if c != "t_s")])
            raise ValueError(f"unit {item!r}: {name} is not a mapped channel ({mapped})")
        if name in units:
            raise ValueError(f"unit of {name} is given twice")
        known = UNITS.get(name, {})
        if unit.casefold() not in known:
            raise ValueError(f"unit {item!r}: {unit!r} is not a unit of {name} "
                             f"(known units: {', '.join(known) or 'none'})")
        units[name] = unit
    return units


def _split(text: str, sep: str) -> list[list[str]]:
    lines = [line for line in text.splitlines() if line.strip()]
    return [[cell.strip() for cell in row] for row in csv.reader(lines, delimiter=sep)]


def _header(
    path: PathLike, text: str, channels: Mapping[str, str]
) -> tuple[list[list[str]], str, int, dict[str, str]]:
    """The rows, the separator, the index of the names row and the full channel map
    (``t_s`` found by name when not mapped): the first separator, of tab, ``;`` and
    ``,``, that gives a row naming every mapped column (and a time column)."""
    wanted = [name.casefold() for name in channels.values()]
    for sep in _SEPARATORS:
        rows = _split(text, sep)
        for k, row in enumerate(rows):
            cells = {cell.casefold(): cell for cell in row}
            if not all(name in cells for name in wanted):
                continue
            mapping = dict(channels)
            if "t_s" not in mapping:
                found = next((cells[n] for n in _TIME_NAMES if n in cells), None)
                if found is None:
                    raise LeverFileError(path, "no time column: map one with t_s=COLUMN")
                mapping["t_s"] = found
            return rows, sep, k, mapping
    names = ", ".join(repr(n) for n in channels.values())
    raise LeverFileError(path, f"no row names all the mapped columns ({names})")


def _number(cell: str, decimal_comma: bool) -> float:
    text = cell.replace(",", ".") if decimal_comma else cell
    return float(text) if text else math.nan


def _is_numeric_row(row: list[str], decimal_comma: bool) -> bool:
    try:
        for cell in row:
            _number(cell, decimal_comma)
    except ValueError:
        return False
    return True


def _metadata(rows: list[list[str]]) -> dict[str, str]:
    record: dict[str, str] = {}
    for row in rows:
        values = [cell for cell in row[1:] if cell]
        key = METADATA_KEYS.get(row[0].strip(" :").casefold()) if row else None
        if key is not None and values and key not in record:
            record[key] = values[0]
    return record


def _factor(path: PathLike, channel: str, column: str, unit: str) -> float:
    unit = unit.strip().strip("[]()").strip()
    if not unit:
        return 1.0
    factors = UNITS.get(channel, {})
    if unit.casefold() not in factors:
        known = ", ".join(factors) or "none"
        raise LeverFileError(
            path, f"column {column!r} is in {unit!r}, which bbw cannot convert to "
            f"{CHANNELS[channel]} (known units: {known})"
        )
    return factors[unit.casefold()]


def read_channel_table(
    path: PathLike, raw: bytes, channels: Mapping[str, str],
    units: Mapping[str, str] | None = None,
) -> ChannelTable:
    """Read the mapped channels of a logger export (see the module).

    Parameters
    ----------
    path : str or os.PathLike
        The file, named in errors.
    raw : bytes
        Its content (UTF-8, a BOM allowed, or Latin-1).
    channels : mapping of str to str
        bbw channel -> column name (:func:`parse_channel_map`), ``p_ref_bar`` required.
    units : mapping of str to str, optional
        bbw channel -> unit of its column (:func:`parse_unit_map`), in place of the
        units row.

    Raises
    ------
    LeverFileError
        For a missing column, a unit that cannot be converted, a sample that is not a
        number (the line is named) or fewer than two sample rows.
    """
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    rows, sep, header_k, mapping = _header(path, text, channels)
    header = [cell.casefold() for cell in rows[header_k]]
    index = {ch: header.index(col.casefold()) for ch, col in mapping.items()}
    decimal_comma = sep != ","
    body = rows[header_k + 1:]
    units_row = body[0] if body and not _is_numeric_row(body[0], decimal_comma) else None
    if units_row is not None:
        body = body[1:]
    given = dict(units or {})
    factors = {
        ch: _factor(path, ch, mapping[ch], given[ch] if ch in given
                    else units_row[k] if units_row and k < len(units_row) else "")
        for ch, k in index.items()
    }
    data = np.full((len(body), len(index)), np.nan)
    first_line = header_k + 2 + (units_row is not None)
    for r, row in enumerate(body):
        try:
            data[r] = [_number(row[k], decimal_comma) for k in index.values()]
        except (IndexError, ValueError):
            raise LeverFileError(
                path, f"sample row {first_line + r} ({sep.join(row)[:60]!r}) is not numbers "
                f"in the mapped columns"
            ) from None
    if len(body) < 2:
        raise LeverFileError(path, f"has {len(body)} sample rows; at least 2 are needed")
    columns = {ch: data[:, j] * factors[ch] for j, ch in enumerate(index)}
    measured: dict[str, np.ndarray] = {
        ch: columns[ch] for ch in ("p_bar", "x_mm", "i_a") if ch in columns
    }
    return ChannelTable(
        t_s=columns["t_s"], p_ref_bar=columns["p_ref_bar"],
        measured={"t_s": columns["t_s"], **measured} if measured else None,
        distance_m=columns.get("distance_m"), metadata=_metadata(rows[:header_k]),
    )
