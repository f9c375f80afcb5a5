"""Whole columns of numbers as text at once: the bytes ``"%.12g" % v`` and ``"%d" % v``
give, for arrays, in compiled loops.

A :class:`TextColumn` is a matrix of characters (one row per value, padded) and the
length of each row's text; :func:`join_rows` concatenates columns and literals row by
row into one buffer. Floats are formatted with integer arithmetic on their 12 leading
decimal digits (``rint(|v| * 10**(11 - e))``); where that product lies too close to a
rounding boundary for its floating-point error to be ruled out (and for NaN,
infinities, huge or tiny magnitudes), the value is formatted by Python's ``%`` instead,
so every text is byte-identical to the printf format.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = [
    "FLOAT_FORMAT", "TextColumn", "float_column", "int_column", "join_rows", "literal",
    "text_column",
]

#: printf format of floats in files: 12 significant digits (relative error <= 5e-12,
#: far below any sensor or model resolution).
FLOAT_FORMAT = "%.12g"
#: Width of the text of a float: sign, "0.000" and 12 digits, or 12 digits, a point and
#: an exponent "e-308".
_FLOAT_WIDTH = 24
#: Width of the text of an int64: sign and 19 digits.
_INT_WIDTH = 20
#: Bound on the absolute error of ``|v| * 10.0**k`` at 1e11..1e12 (3 roundings of
#: 2**-53 relative each, about 3.3e-4) with a margin: closer to a half-integer than this,
#: the rounding is left to printf.
_TIE_MARGIN = 1e-3
#: Magnitudes handled by the compiled path (10**k stays a normal float for them).
_MIN_ABS, _MAX_ABS = 1e-280, 1e280
#: 10.0**k for k = 0..300 (exact to k = 22, the nearest float beyond: within the margin)
_POW10 = np.array([10.0**k for k in range(301)])


@dataclass(frozen=True)
class TextColumn:
    """Texts of a column: ``chars[k, :lengths[k]]`` is row ``k``'s (ASCII bytes).

    A literal has one row of ``chars`` and one length, for every row.
    """

    chars: np.ndarray
    lengths: np.ndarray


def literal(text: str) -> TextColumn:
    """The same ``text`` in every row."""
    data = np.frombuffer(text.encode(), dtype=np.uint8)
    return TextColumn(data[None, :].copy(), np.array([len(data)], dtype=np.int64))


def text_column(texts: Sequence[str]) -> TextColumn:
    """A column of given texts (one per row)."""
    fixed = np.array([t.encode() for t in texts], dtype=bytes)
    width = max(fixed.dtype.itemsize, 1)
    chars = np.frombuffer(fixed.tobytes(), dtype=np.uint8).reshape(len(texts), width)
    return TextColumn(chars.copy(), np.char.str_len(fixed).astype(np.int64))


@njit(cache=True)
def _write_int(out: np.ndarray, at: int, value: int, min_digits: int) -> int:
    """Decimal digits of ``value`` >= 0 (at least ``min_digits``) at ``out[at:]``;
    returns the position after them."""
    n = 1
    while n < 19 and value >= 10**n:
        n += 1
    n = max(n, min_digits)
    for d in range(n - 1, -1, -1):
        out[at + d] = 48 + value % 10
        value //= 10
    return at + n


@njit(cache=True)
def _format_floats(v: np.ndarray, chars: np.ndarray, lengths: np.ndarray,
                   slow: np.ndarray) -> None:  # pragma: no cover - compiled
    digits = np.empty(12, dtype=np.int64)
    for i in range(len(v)):
        x = v[i]
        row = chars[i]
        at = 0
        if x < 0 or (x == 0 and math.copysign(1.0, x) < 0):
            row[0] = 45  # "-"
            at = 1
        a = abs(x)
        if a == 0:
            row[at] = 48
            lengths[i] = at + 1
            continue
        if not (a >= _MIN_ABS and a <= _MAX_ABS):  # NaN too
            slow[i] = True
            continue
        e = int(math.floor(math.log10(a)))
        for _ in range(2):
            k = 11 - e
            scaled = a * _POW10[k] if k >= 0 else a / _POW10[-k]
            if scaled >= 1e12:
                e += 1
            elif scaled < 1e11:
                e -= 1
            else:
                break
        k = 11 - e
        scaled = a * _POW10[k] if k >= 0 else a / _POW10[-k]
        if not (1e11 <= scaled < 1e12) or abs(scaled - math.floor(scaled) - 0.5) <= _TIE_MARGIN:
            slow[i] = True
            continue
        m = int(math.floor(scaled + 0.5))
        if m >= 10**12:
            m = 10**11
            e += 1
        for d in range(11, -1, -1):
            digits[d] = m % 10
            m //= 10
        sig = 12
        while digits[sig - 1] == 0:
            sig -= 1
        if -4 <= e < 0:  # 0.000ddd
            row[at] = 48
            row[at + 1] = 46
            at += 2
            for _ in range(-e - 1):
                row[at] = 48
                at += 1
            for d in range(sig):
                row[at] = 48 + digits[d]
                at += 1
        elif 0 <= e < 12:  # ddd.ddd
            for d in range(max(sig, e + 1)):
                if d == e + 1:
                    row[at] = 46
                    at += 1
                row[at] = 48 + digits[d]
                at += 1
        else:  # d.ddde+XX
            row[at] = 48 + digits[0]
            at += 1
            if sig > 1:
                row[at] = 46
                at += 1
                for d in range(1, sig):
                    row[at] = 48 + digits[d]
                    at += 1
            row[at] = 101
            row[at + 1] = 45 if e < 0 else 43
            at = _write_int(row, at + 2, abs(e), 2)
        lengths[i] = at


@njit(cache=True)
def _format_ints(v: np.ndarray, chars: np.ndarray, lengths: np.ndarray
                 ) -> None:  # pragma: no cover - compiled
    for i in range(len(v)):
        x = v[i]
        at = 0
        if x < 0:
            chars[i, 0] = 45
            at = 1
        lengths[i] = _write_int(chars[i], at, abs(x), 1)


@njit(cache=True)
def _scatter(chars: np.ndarray, lengths: np.ndarray, at: np.ndarray,
             out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Row ``i``'s text of a column to ``out[at[i]:]``; ``at`` moves past it."""
    one = chars.shape[0] == 1
    for i in range(len(at)):
        row = 0 if one else i
        a = at[i]
        for j in range(lengths[row]):
            out[a + j] = chars[row, j]
        at[i] = a + lengths[row]


def float_column(values: np.ndarray, null: str) -> TextColumn:
    """``"%.12g"`` of each of ``values``, ``null`` for NaN and infinities.

    Parameters
    ----------
    values : ndarray of float
        The column.
    null : str
        Text of a value that is not finite.

    Returns
    -------
    TextColumn
        Byte-identical to ``"%.12g" % v`` row by row.
    """
    v = np.ascontiguousarray(values, dtype=np.float64)
    chars = np.zeros((len(v), _FLOAT_WIDTH), dtype=np.uint8)
    lengths = np.zeros(len(v), dtype=np.int64)
    slow = np.zeros(len(v), dtype=np.bool_)
    _format_floats(v, chars, lengths, slow)
    rows = np.flatnonzero(slow)
    if rows.size:
        texts = [FLOAT_FORMAT % x if math.isfinite(x) else null for x in v[rows].tolist()]
        other = text_column(texts)
        if other.chars.shape[1] > _FLOAT_WIDTH:
            chars = np.pad(chars, ((0, 0), (0, other.chars.shape[1] - _FLOAT_WIDTH)))
        chars[rows, :] = 0
        chars[rows, : other.chars.shape[1]] = other.chars
        lengths[rows] = other.lengths
    return TextColumn(chars, lengths)


def int_column(values: np.ndarray) -> TextColumn:
    """``"%d"`` of integer ``values`` (int64 range)."""
    v = np.ascontiguousarray(values, dtype=np.int64)
    if v.size and v.min() == np.iinfo(np.int64).min:  # its magnitude is no int64
        return text_column([str(x) for x in v.tolist()])
    chars = np.zeros((len(v), _INT_WIDTH), dtype=np.uint8)
    lengths = np.zeros(len(v), dtype=np.int64)
    _format_ints(v, chars, lengths)
    return TextColumn(chars, lengths)


def join_rows(columns: Sequence[TextColumn], n_rows: int) -> tuple[bytes, np.ndarray]:
    """The texts of ``columns`` side by side, row after row, in one buffer.

    Returns
    -------
    data : bytes
        Every row's text, concatenated.
    ends : ndarray of int64, shape (n_rows,)
        Where each row ends in ``data``.
    """
    row_lengths = np.zeros(n_rows, dtype=np.int64)
    for c in columns:
        if c.chars.shape[0] not in (1, n_rows) or len(c.lengths) != c.chars.shape[0]:
            raise ValueError(f"a column of {c.chars.shape[0]} texts in rows of {n_rows}")
        row_lengths += c.lengths
    ends = np.cumsum(row_lengths)
    at = ends - row_lengths
    out = np.empty(int(ends[-1]) if n_rows else 0, dtype=np.uint8)
    for c in columns:
        _scatter(np.ascontiguousarray(c.chars, dtype=np.uint8),
                 np.ascontiguousarray(c.lengths, dtype=np.int64), at, out)
    return out.tobytes(), ends
