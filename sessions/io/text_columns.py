"""Rows of text from numpy columns in one compiled pass: the bytes ``"%.12g" % v`` and
``"%d" % v`` give, written straight into one buffer, row after row, with literals
between the fields and optionally a gap of reserved bytes before each row (where a
caller frames the row, e.g. an MCAP Message header).

Floats are formatted with integer arithmetic on their 12 leading decimal digits
(``rint(|v| * 10**(11 - e))``). When ``10**(11 - e)`` is an exact double (exponents 0 to
22, all values from 1e-11 to 1e12) the product's rounding error is recovered exactly
(Dekker's two-product), so a value next to a rounding tie is rounded as printf rounds
its exact binary value. Outside that range a product within :data:`_TIE_MARGIN` of a tie,
an exact tie, and huge or tiny magnitudes are formatted by Python's ``%`` instead (a
second pass copies those texts in), so every text is byte-identical to the printf
format.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = ["FLOAT_FORMAT", "KIND_CHOICE", "KIND_FLOAT", "KIND_INT", "RowLayout", "TextColumn",
           "format_rows", "text_column"]

#: printf format of floats in files: 12 significant digits (relative error <= 5e-12,
#: far below any sensor or model resolution).
FLOAT_FORMAT = "%.12g"
#: Field kinds of a :class:`RowLayout`: a float (``floats`` column), an integer (``ints``
#: column), a choice among texts (``ints`` column indexing the field's ``choices``).
KIND_FLOAT, KIND_INT, KIND_CHOICE = 0, 1, 2
#: Width of the text of a float: sign, "0.000" and 12 digits, or 12 digits, a point and
#: an exponent "e-308".
_FLOAT_WIDTH = 24
#: Width of the text of an int64: sign and 19 digits.
_INT_WIDTH = 20
#: Bound on the absolute error of ``|v| * 10.0**k`` at 1e11..1e12 when ``10.0**k`` is
#: not exact (3 roundings of 2**-53 relative each, about 3.3e-4) with a margin: closer
#: to a half-integer than this, the rounding is left to printf.
_TIE_MARGIN = 1e-3
#: Magnitudes handled by the compiled path (10**k stays a normal float for them).
_MIN_ABS, _MAX_ABS = 1e-280, 1e280
#: 10.0**k for k = 0..300 (exact to k = 22, the nearest float beyond: within the margin)
_POW10 = np.array([10.0**k for k in range(301)])
#: 10**k as integers, k = 0..18
_IPOW10 = np.array([10**k for k in range(19)], dtype=np.int64)
#: The two characters of 00..99, pair after pair.
_DIGIT_PAIRS = np.frombuffer("".join(f"{k:02d}" for k in range(100)).encode(), dtype=np.uint8)
#: Largest k with 10.0**k exact.
_EXACT_POW10 = 22
#: Dekker's splitter for doubles: 2**27 + 1.
_SPLIT = 134217729.0
_INT64_MIN_TEXT = np.frombuffer(str(np.iinfo(np.int64).min).encode(), dtype=np.uint8)
#: Positions of unforeseen fallback texts recorded per pass before they are counted again.
_SLOW_CAPACITY = 4096
#: Magnitudes 1e-11..1e12 (with a margin) where 10**(11 - e) is exact: every value
#: formatted there is exact, the fallbacks left are exact ties.
_EXACT_LOW, _EXACT_HIGH = 1.0000001e-11, 0.9999999e12


@dataclass(frozen=True)
class TextColumn:
    """Texts: ``chars[k, :lengths[k]]`` is text ``k``'s (ASCII bytes)."""

    chars: np.ndarray
    lengths: np.ndarray


def text_column(texts: Sequence[str]) -> TextColumn:
    """The given texts as a :class:`TextColumn` (one row each)."""
    fixed = np.array([t.encode() for t in texts], dtype=bytes)
    width = max(fixed.dtype.itemsize, 1)
    chars = np.frombuffer(fixed.tobytes(), dtype=np.uint8).reshape(len(texts), width)
    return TextColumn(chars.copy(), np.char.str_len(fixed).astype(np.int64))


@dataclass(frozen=True)
class RowLayout:
    """What each row's text is made of: ``literals[0]``, field 0, ``literals[1]``,
    field 1, ..., field m-1, ``literals[m]``.

    Attributes
    ----------
    kinds : ndarray of int8, shape (m,)
        :data:`KIND_FLOAT`, :data:`KIND_INT` or :data:`KIND_CHOICE` of each field.
    slots : ndarray of int64, shape (m,)
        The field's column in ``floats`` (a float) or ``ints`` (the others).
    floats : ndarray of float64, shape (n, n_float)
    ints : ndarray of int64, shape (n, n_int)
        Values; a choice field's value indexes its texts.
    choice_starts : ndarray of int64, shape (m,)
        Where a choice field's texts begin in ``choices``.
    choices : TextColumn
        The texts of every choice field, end to end.
    literals : TextColumn
        The m + 1 literals.
    null : bytes
        Text of a float that is not finite.
    """

    kinds: np.ndarray
    slots: np.ndarray
    floats: np.ndarray
    ints: np.ndarray
    choice_starts: np.ndarray
    choices: TextColumn
    literals: TextColumn
    null: bytes


@njit(cache=True, error_model="numpy")
def _copy(out: np.ndarray, at: int, chars: np.ndarray, row: int, length: int
          ) -> int:  # pragma: no cover - compiled
    for j in range(length):
        out[at + j] = chars[row, j]
    return at + length


@njit(cache=True, error_model="numpy")
def _write_digits(out: np.ndarray, at: int, value: int, min_digits: int
                  ) -> int:  # pragma: no cover - compiled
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


@njit(cache=True, error_model="numpy")
def _write_int(out: np.ndarray, at: int, x: int, min_text: np.ndarray
               ) -> int:  # pragma: no cover - compiled
    """``"%d" % x`` at ``out[at:]``; ``min_text``: the text of the int64 minimum."""
    if x < 0:
        if x == -x:  # the int64 minimum has no positive counterpart
            for j in range(min_text.shape[0]):
                out[at + j] = min_text[j]
            return at + int(min_text.shape[0])
        out[at] = 45
        return _write_digits(out, at + 1, -x, 1)
    return _write_digits(out, at, x, 1)


@njit(cache=True, error_model="numpy")
def _split(a: float) -> tuple[float, float]:  # pragma: no cover - compiled
    c = _SPLIT * a
    hi = c - (c - a)
    return hi, a - hi


@njit(cache=True, error_model="numpy")
def _product_error(a: float, b: float, p: float) -> float:  # pragma: no cover - compiled
    """``a * b - p`` exactly, for ``p`` the rounded product (Dekker)."""
    ah, al = _split(a)
    bh, bl = _split(b)
    return ((ah * bh - p) + ah * bl + al * bh) + al * bl


@njit(cache=True, error_model="numpy")
def _write_float(out: np.ndarray, at: int, x: float) -> int:  # pragma: no cover - compiled
    """``"%.12g" % x`` for a finite ``x`` at ``out[at:]``; returns the position after it,
    or -1 where the text is left to Python (nothing useful written then)."""
    if x < 0 or (x == 0 and math.copysign(1.0, x) < 0):
        out[at] = 45  # "-"
        at += 1
    a = abs(x)
    if a == 0:
        out[at] = 48
        return at + 1
    if not (a >= _MIN_ABS and a <= _MAX_ABS):
        return -1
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
    if not (1e11 <= scaled < 1e12):
        return -1
    below = math.floor(scaled)
    above_half = scaled - below - 0.5  # exact: scaled has no bits below 2**-16
    if 0 <= k <= _EXACT_POW10:
        above_half += _product_error(a, _POW10[k], scaled)  # sign of the exact value's
        if above_half == 0:
            return -1  # an exact tie: printf rounds it to even
    elif abs(above_half) <= _TIE_MARGIN:
        return -1
    m = int(below) + (1 if above_half > 0 else 0)
    if m >= 10**12:
        m = 10**11
        e += 1
    sig = 12  # significant digits once the trailing zeros are dropped
    while m % 10 == 0:
        m //= 10
        sig -= 1
    if -4 <= e < 0:  # 0.000ddd
        out[at] = 48
        out[at + 1] = 46
        at += 2
        for _ in range(-e - 1):
            out[at] = 48
            at += 1
        return _put_digits(out, at, m, sig)
    if 0 <= e < 12:  # ddd.ddd
        if sig <= e + 1:
            at = _put_digits(out, at, m, sig)
            for _ in range(e + 1 - sig):
                out[at] = 48
                at += 1
            return at
        scale = _IPOW10[sig - e - 1]
        whole = m // scale
        at = _put_digits(out, at, whole, e + 1)
        out[at] = 46
        return _put_digits(out, at + 1, m - whole * scale, sig - e - 1)
    scale = _IPOW10[sig - 1]  # d.ddde+XX
    lead = m // scale
    out[at] = 48 + lead
    at += 1
    if sig > 1:
        out[at] = 46
        at = _put_digits(out, at + 1, m - lead * scale, sig - 1)
    out[at] = 101
    out[at + 1] = 45 if e < 0 else 43
    return _write_digits(out, at + 2, abs(e), 2)


@njit(cache=True, error_model="numpy")
def _put_digits(out: np.ndarray, at: int, value: int, width: int
                ) -> int:  # pragma: no cover - compiled
    """Exactly ``width`` decimal digits of ``0 <= value < 10**width`` (leading zeros
    included) at ``out[at:]``, two at a time; returns the position after them."""
    p = at + width
    while p - at >= 2:
        q = value // 100
        r = 2 * (value - 100 * q)
        out[p - 2] = _DIGIT_PAIRS[r]
        out[p - 1] = _DIGIT_PAIRS[r + 1]
        value = q
        p -= 2
    if p > at:
        out[at] = 48 + value
    return at + width


@njit(cache=True, error_model="numpy")
def _format_rows(
    kinds: np.ndarray, slots: np.ndarray, floats: np.ndarray, bits: np.ndarray, ints: np.ndarray,
    choice_starts: np.ndarray, choice_chars: np.ndarray, choice_lengths: np.ndarray,
    literal_chars: np.ndarray, literal_lengths: np.ndarray, null: np.ndarray, gap: int,
    fallback_chars: np.ndarray, fallback_lengths: np.ndarray, min_text: np.ndarray,
    out: np.ndarray, ends: np.ndarray, slow_at: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """Every row into ``out`` (``ends[i]``: where row ``i`` ends); a float equal (bit for
    bit) to the row before's copies that row's text; the texts of the other floats left
    to Python are taken in order from ``fallback``, and their positions
    (``row * m + field``) recorded in ``slow_at`` as room allows. Returns their count."""
    m = kinds.shape[0]
    at = 0
    n_slow = 0
    last_at = np.zeros(m, dtype=np.int64)  # where the field's text of the row before is
    last_length = np.zeros(m, dtype=np.int64)
    for i in range(ends.shape[0]):
        at += gap
        for c in range(m):
            at = _copy(out, at, literal_chars, c, literal_lengths[c])
            kind, s = kinds[c], slots[c]
            if kind == KIND_FLOAT:
                x = floats[i, s]
                if i > 0 and bits[i, s] == bits[i - 1, s]:  # the same text again
                    for j in range(last_length[c]):
                        out[at + j] = out[last_at[c] + j]
                    last_at[c] = at
                    at += last_length[c]
                    continue
                last_at[c] = at
                if not math.isfinite(x):
                    for j in range(null.shape[0]):
                        out[at + j] = null[j]
                    last_length[c] = null.shape[0]
                    at += null.shape[0]
                    continue
                written = _write_float(out, at, x)
                if written < 0:
                    if n_slow < fallback_lengths.shape[0]:
                        written = _copy(out, at, fallback_chars, n_slow,
                                        fallback_lengths[n_slow])
                    else:
                        written = at
                    if n_slow < slow_at.shape[0]:
                        slow_at[n_slow] = i * m + c
                    n_slow += 1
                last_length[c] = written - at
                at = written
            elif kind == KIND_INT:
                at = _write_int(out, at, ints[i, s], min_text)
            else:
                r = choice_starts[c] + ints[i, s]
                at = _copy(out, at, choice_chars, r, choice_lengths[r])
        at = _copy(out, at, literal_chars, m, int(literal_lengths[m]))
        ends[i] = at
    return n_slow


def _row_bound(layout: RowLayout) -> int:
    """Bytes a row can take at most."""
    widths = {KIND_FLOAT: max(_FLOAT_WIDTH, len(layout.null)), KIND_INT: _INT_WIDTH,
              KIND_CHOICE: int(layout.choices.lengths.max(initial=0))}
    return int(layout.literals.lengths.sum()) + sum(widths[k] for k in layout.kinds.tolist())


def format_rows(layout: RowLayout, n_rows: int, *, gap: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The rows of ``layout`` end to end in one buffer, ``gap`` bytes before each.

    Parameters
    ----------
    layout : RowLayout
        Fields and literals of the rows.
    n_rows : int
        Rows of ``layout``'s columns.
    gap : int, default 0
        Bytes left unwritten before each row (for the caller's framing).

    Returns
    -------
    data : ndarray of uint8
        Row ``i`` is ``data[ends[i - 1] + gap:ends[i]]`` (``ends[-1]`` taken as 0),
        byte-identical to the printf formats field by field.
    ends : ndarray of int64, shape (n_rows,)
        Where each row ends in ``data``.
    """
    floats = np.ascontiguousarray(layout.floats, dtype=np.float64)
    bound = n_rows * (gap + _row_bound(layout))
    out = np.empty(bound, dtype=np.uint8)
    ends = np.empty(n_rows, dtype=np.int64)
    null = np.frombuffer(layout.null, dtype=np.uint8)
    none = TextColumn(np.zeros((0, 1), dtype=np.uint8), np.zeros(0, dtype=np.int64))

    def run(fallback: TextColumn, slow_at: np.ndarray) -> int:
        return int(_format_rows(
            layout.kinds, layout.slots, floats, floats.view(np.int64), layout.ints,
            layout.choice_starts,
            layout.choices.chars, layout.choices.lengths, layout.literals.chars,
            layout.literals.lengths, null, gap, fallback.chars, fallback.lengths,
            _INT64_MIN_TEXT, out, ends, slow_at))

    # the values outside 1e-11..1e12 (where 10**k is not exact) that Python formats,
    # in the order of the pass; a surprise (an exact tie) costs a pass more
    repeated = np.zeros(floats.shape, dtype=np.bool_)  # copied from the row before
    repeated[1:] = floats[1:].view(np.int64) == floats[:-1].view(np.int64)
    flat = floats.ravel()
    size = np.abs(flat)
    outside = np.flatnonzero((size != 0) & np.isfinite(flat) & ~repeated.ravel()
                             & ((size < _EXACT_LOW) | (size >= _EXACT_HIGH)))
    values = flat[outside[_left_to_python(flat[outside])]]
    slow_at = np.empty(len(values) + _SLOW_CAPACITY, dtype=np.int64)
    n_slow = run(_printf(values), slow_at)
    if n_slow > len(values):
        if n_slow > len(slow_at):
            slow_at = np.empty(n_slow, dtype=np.int64)
            run(none, slow_at)
        rows, fields = np.divmod(slow_at[:n_slow], len(layout.kinds))
        run(_printf(floats[rows, layout.slots[fields]]), slow_at)
    return out[: int(ends[-1]) if n_rows else 0], ends


def _printf(values: np.ndarray) -> TextColumn:
    return text_column([FLOAT_FORMAT % v for v in values.tolist()])


@njit(cache=True, error_model="numpy")
def _left_to_python(values: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """Which of the finite ``values`` :func:`_write_float` leaves to Python."""
    scratch = np.empty(_FLOAT_WIDTH, dtype=np.uint8)
    slow = np.zeros(values.shape[0], dtype=np.bool_)
    for i in range(values.shape[0]):
        slow[i] = _write_float(scratch, 0, values[i]) < 0
    return slow
