"""The fast path of a lever file's read: one compiled pass over a chunk's ``/bbw/lever``
payloads when they have the layout this package's writer and ``bbw laps generate``
produce, with the lap checks of that chunk done in the same pass.

The layout is ``{"t_s":N,"p_ref_bar":N}`` or ``{"t_s":N,"p_ref_bar":N,"distance_m":N}``:
those keys in that order, no whitespace, every value a number that
:func:`bbw.sessions.io.mcap_chunk.json_number` converts itself (the conversion of the
general parser, so each value is the same float), the same keys in every message of the
chunk. :func:`clean_lever_rows` returns the chunk's columns only when every message has
that layout and the samples pass every check the general path makes on them (limits,
times finite and increasing across chunks, pressures in range, the distance either in
every message or in none, finite, >= 0, non-decreasing); for anything else it returns
None and the caller reads the chunk the general way
(:class:`bbw.sessions.io.lap_columns.FlatColumns` and the checks of
:mod:`bbw.sessions.io.lever`), which names what is wrong. The fast path therefore never
accepts what the general path refuses, and gives the same numbers for what it accepts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from bbw.sessions.io.lap_checks import P_REF_MAX_BAR, LapLimits
from bbw.sessions.io.lever_csv import CSV_HEADER, DISTANCE
from bbw.sessions.io.mcap_chunk import POW10, json_number
from bbw.sessions.io.mcap_scan import MessageBatch

__all__ = ["LEVER_KEYS", "LeverChunkState", "clean_lever_rows"]

#: The fields of a lever message in the writer's order (``distance_m`` optional).
LEVER_KEYS = (*CSV_HEADER, DISTANCE)
_ENCODED = [key.encode("ascii") for key in LEVER_KEYS]
_KEY_BYTES = np.frombuffer(b"".join(_ENCODED), dtype=np.uint8)
_KEY_OFFSETS = np.cumsum([0, *map(len, _ENCODED)]).astype(np.int64)
_QUOTE, _COLON, _COMMA, _OPEN, _CLOSE = (ord(c) for c in '":,{}')


@dataclass(frozen=True)
class LeverChunkState:
    """What the checks of the next chunk need from the chunks before it.

    Attributes
    ----------
    first : int
        Samples read before this chunk.
    t_first_s : float
        Time of the lap's first sample [s] (unused while ``first`` is 0).
    t_last_s, d_last_m : float or None
        Time [s] and distance [m] of the last sample before this chunk (None: none
        before, or no distance in the file).
    limits : LapLimits
        The lap's limits.
    """

    first: int
    t_first_s: float
    t_last_s: float | None
    d_last_m: float | None
    limits: LapLimits


@nb.njit(cache=True)
def _parse_layout(
    data: np.ndarray, starts: np.ndarray, ends: np.ndarray, keys: np.ndarray,
    key_offsets: np.ndarray, values: np.ndarray, pow10: np.ndarray,
) -> int:
    """Keys present in every payload (2 or 3) if all have the layout, else -1."""
    n_keys = key_offsets.shape[0] - 1
    present = -1
    for row in range(starts.shape[0]):
        p, e = starts[row], ends[row]
        if e - p < 2 or data[p] != _OPEN or data[e - 1] != _CLOSE:
            return -1
        p += 1
        j = 0
        while True:
            a, b = key_offsets[j], key_offsets[j + 1]
            if p + (b - a) + 3 > e or data[p] != _QUOTE:
                return -1
            for k in range(b - a):
                if data[p + 1 + k] != keys[a + k]:
                    return -1
            p += 1 + b - a
            if data[p] != _QUOTE or data[p + 1] != _COLON:
                return -1
            value, p, ok = json_number(data, p + 2, e - 1, pow10)
            if not ok:
                return -1
            values[row, j] = value
            j += 1
            if p == e - 1:
                break
            if data[p] != _COMMA or j == n_keys:
                return -1
            p += 1
        if j < 2 or (present >= 0 and j != present):
            return -1
        present = j
    return present


@nb.njit(cache=True)
def _samples_clean(
    values: np.ndarray, present: int, first: int, t_first_s: float, t_last_s: float,
    has_t_last: bool, d_last_m: float, has_d_last: bool, max_lap_s: float, p_max_bar: float,
) -> bool:
    """Whether the chunk's samples pass every lap check (see the module docstring)."""
    if present == 3 and first > 0 and not has_d_last:
        return False  # the distance appears after the first chunk
    if present == 2 and has_d_last:
        return False  # the distance stops
    if first == 0:
        t_first_s = values[0, 0]
    t_before, d_before = t_last_s, d_last_m
    for row in range(values.shape[0]):
        t, p = values[row, 0], values[row, 1]
        if not (np.isfinite(t) and np.isfinite(p) and 0.0 <= p <= p_max_bar):
            return False
        if t - t_first_s > max_lap_s:
            return False
        if (row > 0 or has_t_last) and t - t_before <= 0.0:
            return False
        t_before = t
        if present == 3:
            d = values[row, 2]
            if not (np.isfinite(d) and d >= 0.0):
                return False
            if (row > 0 or has_d_last) and d - d_before < 0.0:
                return False
            d_before = d
    return True


def clean_lever_rows(batch: MessageBatch, state: LeverChunkState) -> tuple[np.ndarray, int] | None:
    """The ``/bbw/lever`` columns of ``batch`` if it takes the fast path, else None.

    Parameters
    ----------
    batch : MessageBatch
        One chunk's lever messages.
    state : LeverChunkState
        The chunks before it.

    Returns
    -------
    values : ndarray of float64, shape (n, 3)
        ``t_s``, ``p_ref_bar`` and ``distance_m`` of each message (NaN: no distance).
    present : int
        2 (no distance) or 3.

    None if a payload has another layout or a sample fails a check: the caller reads
    the batch the general way, which says what is wrong.
    """
    n = len(batch)
    if n == 0 or state.first + n > state.limits.max_samples:
        return None
    values = np.full((n, len(LEVER_KEYS)), np.nan)
    present = _parse_layout(batch.data, batch.start, batch.end, _KEY_BYTES, _KEY_OFFSETS,
                            values, POW10)
    if present < 0:
        return None
    clean = _samples_clean(
        values, present, state.first, state.t_first_s,
        np.nan if state.t_last_s is None else state.t_last_s, state.t_last_s is not None,
        np.nan if state.d_last_m is None else state.d_last_m, state.d_last_m is not None,
        state.limits.max_lap_s, P_REF_MAX_BAR,
    )
    return (values, present) if clean else None
