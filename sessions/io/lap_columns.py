"""The columns of a lap file's MCAP messages, decoded chunk by chunk as they are read.

:class:`FlatColumns` turns the :class:`~bbw.sessions.io.mcap_scan.MessageBatch` es of one
topic into float64 columns: the compiled parser
(:func:`bbw.sessions.io.mcap_chunk.parse_flat_objects`) reads the numbers of flat JSON
objects; a payload it leaves aside goes, with the others of its chunk, to one
:func:`json.loads` call, but only once it is known to hold no nested object or array
(any ``[`` or a second ``{``, even inside a string, is refused before decoding: a
payload of ``[{},{},...]`` would otherwise become millions of Python objects). Nothing
is kept per message but its numbers.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bbw.sessions.io.mcap_chunk import (
    KIND_MISSING,
    KIND_NULL,
    KIND_NUMBER,
    KIND_OTHER,
    PAYLOAD_NESTED,
    PAYLOAD_NOT_OBJECT,
    PAYLOAD_OK,
    parse_flat_objects,
)
from bbw.sessions.io.mcap_scan import MessageBatch

__all__ = ["FlatColumns", "PayloadError", "as_float", "is_number"]


class PayloadError(ValueError):
    """A message payload that is not a flat JSON object (the message says which)."""


def is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def as_float(value: object) -> float:
    """A JSON value as float: numbers (integers beyond float range -> +-inf), else NaN."""
    if not is_number(value):
        return float("nan")
    try:
        return float(value)  # type: ignore[arg-type]  # is_number checked it is int | float
    except OverflowError:
        return float("inf") if value > 0 else float("-inf")  # type: ignore[operator]  # int


def _kind(value: object) -> int:
    if value is None:
        return KIND_NULL
    return KIND_NUMBER if is_number(value) else KIND_OTHER


def _python_rows(topic: str, first: int, batch: MessageBatch, rows: np.ndarray) -> list[Any]:
    """The payloads ``rows`` of ``batch`` decoded by :func:`json.loads` in one call,
    after the check that none is nested (``first`` numbers the batch's first message)."""
    payloads = [batch.payload(int(k)) for k in rows]
    for k, payload in zip(rows.tolist(), payloads, strict=True):
        if not payload.lstrip().startswith(b"{"):
            raise PayloadError(f"{topic} message {first + k} is not a JSON object")
        if b"[" in payload or payload.count(b"{") > 1:
            raise PayloadError(f"{topic} message {first + k} is not a flat JSON object")
    try:
        decoded: list[Any] = json.loads(b"[" + b",".join(payloads) + b"]")
        if len(decoded) == len(payloads):
            return decoded
    except (ValueError, RecursionError):
        pass
    for k, payload in zip(rows.tolist(), payloads, strict=True):  # name the first bad one
        try:
            json.loads(payload)
        except ValueError as exc:  # JSONDecodeError and UnicodeDecodeError
            raise PayloadError(f"{topic} message {first + k} is not JSON ({exc})") from exc
    raise PayloadError(f"{topic} messages {first}..{first + len(batch) - 1} are not JSON")


@dataclass
class FlatColumns:
    """Numeric fields of a topic's flat JSON messages, gathered batch by batch.

    Parameters
    ----------
    topic : str
        For the error messages.
    keys : list of str
        Fields to read. With ``open_keys``, a field met in a later message is added
        (NaN in the rows before it).
    open_keys : bool
        Whether other fields become columns too (else they are ignored).

    Attributes
    ----------
    kinds : dict of str to set of int
        The JSON kinds (:data:`~bbw.sessions.io.mcap_chunk.KIND_NUMBER`...) each field
        had, :data:`KIND_MISSING` included where a message lacked it.
    """

    topic: str
    keys: list[str]
    open_keys: bool = False
    n_rows: int = 0
    kinds: dict[str, set[int]] = field(default_factory=dict)
    _parts: dict[str, list[np.ndarray]] = field(default_factory=dict)
    _kind_parts: dict[str, list[np.ndarray]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for key in self.keys:
            self._new_key(key)

    def _new_key(self, key: str) -> None:
        self.kinds[key] = set()
        self._parts[key] = [np.full(self.n_rows, np.nan)] if self.n_rows else []
        self._kind_parts[key] = (
            [np.zeros(self.n_rows, dtype=np.int8)] if self.n_rows else []
        )
        if self.n_rows:
            self.kinds[key].add(KIND_MISSING)

    def add(
        self,
        batch: MessageBatch,
        check: Callable[[dict[str, np.ndarray], dict[str, np.ndarray], int], None] | None,
    ) -> None:
        """Decode ``batch`` and append its rows.

        ``check(values, kinds, first_row)`` sees the batch's columns (by field) before
        they are kept and may raise to stop the read (a lap limit).

        Raises
        ------
        PayloadError
            A payload is not a JSON object, is nested, or is not JSON.
        """
        keys = tuple(self.keys)
        values, kinds, status = parse_flat_objects(
            batch.data, batch.start, batch.end, keys, only_keys=self.open_keys
        )
        bad = np.flatnonzero(status != PAYLOAD_OK)
        if bad.size:
            k = int(bad[0])
            if status[k] == PAYLOAD_NOT_OBJECT:
                raise PayloadError(f"{self.topic} message {self.n_rows + k} is not a JSON object")
            if status[k] == PAYLOAD_NESTED:
                raise PayloadError(
                    f"{self.topic} message {self.n_rows + k} is not a flat JSON object"
                )
            values, kinds = self._fill_from_python(batch, bad, values, kinds)
        if check is not None:
            check({key: values[:, j] for j, key in enumerate(self.keys)},
                  {key: kinds[:, j] for j, key in enumerate(self.keys)}, self.n_rows)
        for j, key in enumerate(self.keys):
            self._parts[key].append(values[:, j])
            self._kind_parts[key].append(kinds[:, j])
            self.kinds[key].update(np.unique(kinds[:, j]).tolist())
        self.n_rows += len(batch)

    def append_numbers(self, values: np.ndarray, present: int) -> None:
        """Append rows decoded elsewhere (:mod:`bbw.sessions.io.lever_fast`): column ``j``
        of ``values`` is field ``keys[j]``, a number in every row for the first
        ``present`` fields, missing in every row for the others."""
        n = len(values)
        for j, key in enumerate(self.keys):
            kind = KIND_NUMBER if j < present else KIND_MISSING
            self._parts[key].append(values[:, j])
            self._kind_parts[key].append(np.full(n, kind, dtype=np.int8))
            self.kinds[key].add(kind)
        self.n_rows += n

    def _fill_from_python(
        self, batch: MessageBatch, rows: np.ndarray, values: np.ndarray, kinds: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        decoded = _python_rows(self.topic, self.n_rows, batch, rows)
        for k, row in zip(rows.tolist(), decoded, strict=True):
            if not isinstance(row, dict):
                raise PayloadError(f"{self.topic} message {self.n_rows + k} is not a JSON object")
            if self.open_keys:
                for key in row:
                    if key not in self.kinds:
                        self.keys.append(key)
                        self._new_key(key)
            if len(self.keys) > values.shape[1]:
                grow = len(self.keys) - values.shape[1]
                values = np.hstack([values, np.full((len(values), grow), np.nan)])
                kinds = np.hstack([kinds, np.zeros((len(kinds), grow), dtype=np.int8)])
            for j, key in enumerate(self.keys):
                value = row.get(key)
                values[k, j] = as_float(value)
                kinds[k, j] = _kind(value) if key in row else KIND_MISSING
        return values, kinds

    def column(self, key: str) -> np.ndarray:
        """All rows of field ``key`` (NaN where it is not a number)."""
        parts = self._parts[key]
        return np.concatenate(parts) if parts else np.empty(0)

    def kind_column(self, key: str) -> np.ndarray:
        """The JSON kind of field ``key`` in every row."""
        parts = self._kind_parts[key]
        return np.concatenate(parts) if parts else np.empty(0, dtype=np.int8)
