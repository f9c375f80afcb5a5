"""Rows of JSON (or CSV) text from numpy columns: JSON a column at a time (compiled,
:mod:`bbw.sessions.io.text_columns`), CSV one printf per row; no dicts.

The writers of lever and session files (docs/files.md) encode their messages here;
floats are written with :data:`FLOAT_FORMAT` (12 significant digits), NaN and
infinities as ``null`` (or an empty CSV field).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from bbw.sessions.io.text_columns import (
    FLOAT_FORMAT,
    KIND_CHOICE,
    KIND_FLOAT,
    KIND_INT,
    RowLayout,
    format_rows,
    text_column,
)

__all__ = [
    "FLOAT_FORMAT", "ColumnField", "as_fields", "encode_json_block", "encode_json_rows",
    "fill_rows", "log_time_ns",
]



@dataclass(frozen=True)
class ColumnField:
    """How one column goes into a row template: a printf spec and its values.

    ``values`` is None when ``spec`` is a literal (a column that is entirely null).
    """

    spec: str
    values: list[Any] | None


def _float_field(values: np.ndarray, null: str) -> ColumnField:
    finite = np.isfinite(values)
    if finite.all():
        unique, inverse = np.unique(values, return_inverse=True)
        if 8 * len(unique) < len(values):  # a piecewise-constant column: format each once
            once = np.array([FLOAT_FORMAT % v for v in unique.tolist()], dtype=object)
            return ColumnField("%s", once[inverse].tolist())
        return ColumnField(FLOAT_FORMAT, values.tolist())
    if not finite.any():
        return ColumnField(null.replace("%", "%%"), None)
    pairs = zip(values.tolist(), finite.tolist(), strict=True)
    text = [FLOAT_FORMAT % v if ok else null for v, ok in pairs]
    return ColumnField("%s", text)


def _field(values: np.ndarray, *, null: str, quote: bool) -> ColumnField:
    """Template field of a column: floats by :data:`FLOAT_FORMAT`, NaN/inf as ``null``."""
    kind = values.dtype.kind
    if kind == "f":
        return _float_field(values.astype(np.float64, copy=False), null)
    if kind in "iu":
        return ColumnField("%d", values.tolist())
    if kind == "b":
        return ColumnField("%s", ["true" if v else "false" for v in values.tolist()])
    if kind in "UO":
        items = values.tolist()
        lookup = {v: (json.dumps(v) if quote else str(v)) for v in set(items)}
        return ColumnField("%s", [lookup[v] for v in items])
    raise ValueError(f"cannot encode a column of dtype {values.dtype}")


def fill_rows(template: str, fields: list[ColumnField], n_rows: int) -> list[str]:
    """``template`` filled with each row of ``fields`` (``n_rows`` rows)."""
    value_lists = [f.values for f in fields if f.values is not None]
    if not value_lists:
        return [template % ()] * n_rows
    return [template % row for row in zip(*value_lists, strict=True)]


def _arrays(columns: Mapping[str, np.ndarray]) -> tuple[dict[str, np.ndarray], int]:
    """The columns as arrays, and their common length."""
    arrays = {name: np.asarray(values) for name, values in columns.items()}
    if not arrays:
        raise ValueError("no columns to encode")
    lengths = {name: len(values) for name, values in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"columns have different lengths: {lengths}")
    return arrays, next(iter(lengths.values()))


def as_fields(  # the columns as template fields, and their common length
    columns: Mapping[str, np.ndarray], *, null: str, quote: bool
) -> tuple[list[ColumnField], int]:
    arrays, n_rows = _arrays(columns)
    return [_field(a, null=null, quote=quote) for a in arrays.values()], n_rows


def _choice(values: np.ndarray) -> tuple[list[str], np.ndarray]:
    """The JSON texts a column takes (booleans, strings) and each row's index into them."""
    if values.dtype.kind == "b":
        return ["false", "true"], values.astype(np.int64)
    if values.dtype.kind not in "UO":
        raise ValueError(f"cannot encode a column of dtype {values.dtype}")
    # piecewise-constant labels (zones, faults): the texts of the runs
    starts = np.flatnonzero(np.concatenate([[True], values[1:] != values[:-1]]))
    unique, run_index = np.unique(values[starts], return_inverse=True)
    index = np.repeat(run_index.ravel(), np.diff(np.append(starts, len(values))))
    return [json.dumps(v) for v in unique.tolist()], index.astype(np.int64)


def _json_layout(arrays: Mapping[str, np.ndarray], n_rows: int) -> RowLayout:
    """Fields of compact JSON objects with the keys of ``arrays`` in their order."""
    kinds, slots, starts = [], [], []
    floats: list[np.ndarray] = []
    ints: list[np.ndarray] = []
    texts: list[str] = []
    for values in arrays.values():
        kind = values.dtype.kind
        starts.append(len(texts))
        if kind == "f":
            kinds.append(KIND_FLOAT)
            slots.append(len(floats))
            floats.append(values)
            continue
        if kind in "iu":
            kinds.append(KIND_INT)
            index = values
        else:
            kinds.append(KIND_CHOICE)
            choices, index = _choice(values)
            texts += choices
        slots.append(len(ints))
        ints.append(index)
    keys = [json.dumps(name) + ":" for name in arrays]
    return RowLayout(
        kinds=np.array(kinds, dtype=np.int8), slots=np.array(slots, dtype=np.int64),
        floats=np.column_stack([*floats, np.empty((n_rows, 0))]).astype(np.float64),
        ints=np.column_stack([*ints, np.empty((n_rows, 0), dtype=np.int64)]).astype(np.int64),
        choice_starts=np.array(starts, dtype=np.int64), choices=text_column(texts),
        literals=text_column(["{" + keys[0], *("," + key for key in keys[1:]), "}"]),
        null=b"null",
    )


def encode_json_block(columns: Mapping[str, np.ndarray], *, gap: int = 0
                      ) -> tuple[np.ndarray, np.ndarray]:
    """One compact JSON object per row of ``columns``, encoded in one compiled pass.

    Parameters
    ----------
    columns : mapping of str to 1-D ndarray
        Equal-length columns. Floats are written with :data:`FLOAT_FORMAT`, NaN and
        infinities as ``null``; integers as integers; booleans as ``true``/``false``;
        strings quoted.
    gap : int, default 0
        Bytes left before each object, for the caller's framing (an MCAP Message
        record's header).

    Returns
    -------
    data : ndarray of uint8
        The UTF-8 JSON objects end to end, each after ``gap`` bytes, with the keys in
        the order of ``columns`` (the bytes the printf format gives, see
        :mod:`bbw.sessions.io.text_columns`).
    ends : ndarray of int64
        Where each row's object ends in ``data``.

    Raises
    ------
    ValueError
        If there are no columns, their lengths differ, or a dtype cannot be encoded.
    """
    arrays, n_rows = _arrays(columns)
    return format_rows(_json_layout(arrays, n_rows), n_rows, gap=gap)


def encode_json_rows(columns: Mapping[str, np.ndarray]) -> list[bytes]:
    """:func:`encode_json_block` as one bytes object per row."""
    block, ends = encode_json_block(columns)
    data = block.tobytes()
    starts = [0, *ends[:-1].tolist()]
    return [data[a:b] for a, b in zip(starts, ends.tolist(), strict=True)]


def log_time_ns(t_s: np.ndarray) -> np.ndarray:
    """MCAP log times: integer nanoseconds of ``t_s``.

    Raises
    ------
    ValueError
        If a time is not finite or negative (MCAP times are unsigned).
    """
    t = np.asarray(t_s, dtype=np.float64)
    bad = np.flatnonzero(~(np.isfinite(t) & (t >= 0.0)))
    if bad.size:
        k = int(bad[0])
        raise ValueError(f"t_s[{k}]={float(t[k])!r} s cannot be an MCAP time (finite, >= 0)")
    return np.round(t * 1e9).astype(np.int64)
