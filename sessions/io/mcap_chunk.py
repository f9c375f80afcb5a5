"""Bulk decoding of a decompressed MCAP chunk: compiled loops over its bytes, so that a
chunk of a thousand messages costs one call, not a thousand.

:func:`walk_records` finds the Channel and Message records of a chunk's data (the
record framing of the MCAP specification: opcode, little-endian u64 length, content);
:func:`parse_flat_objects` reads named numeric fields out of the messages' JSON payloads
when each is a flat object (no nested object or array), marking every payload it does
not read itself so that the caller can give it to :func:`json.loads` or name it in an
error. Numbers are converted exactly: a decimal with at most 15 significant digits and a
power of ten within 1e+-22 is one correctly rounded multiplication or division (both
operands are exact doubles; Clinger's fast path), which is what ``float()`` returns;
any other number is left to Python.
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = [
    "KIND_MISSING",
    "KIND_NULL",
    "KIND_NUMBER",
    "KIND_OTHER",
    "PAYLOAD_NESTED",
    "PAYLOAD_NOT_OBJECT",
    "PAYLOAD_OK",
    "PAYLOAD_PYTHON",
    "WALK_CUT",
    "WALK_OK",
    "WALK_SHORT_MESSAGE",
    "WALK_TOO_MANY",
    "POW10",
    "json_number",
    "parse_flat_objects",
    "walk_records",
]

OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
#: channel id (u16), sequence (u32), log time (u64), publish time (u64)
_MESSAGE_HEADER_BYTES = 2 + 4 + 8 + 8

WALK_OK = 0
WALK_CUT = 1  # the data ends inside a record (its header or its content)
WALK_SHORT_MESSAGE = 2  # a Message record shorter than its fixed header
WALK_TOO_MANY = 3  # more messages than the caller allows

PAYLOAD_OK = 0
PAYLOAD_NOT_OBJECT = 1
PAYLOAD_NESTED = 2  # a value is an object or an array
PAYLOAD_PYTHON = 3  # valid or not, left to json.loads (escapes, non-ASCII, long numbers)

KIND_MISSING = 0
KIND_NUMBER = 1
KIND_NULL = 2
KIND_OTHER = 3  # a string or a boolean

#: The powers of ten :func:`json_number` multiplies or divides by (all exact doubles).
POW10 = np.array([10.0**k for k in range(23)])
_TRUE = np.frombuffer(b"true", dtype=np.uint8)
_FALSE = np.frombuffer(b"false", dtype=np.uint8)
_NULL = np.frombuffer(b"null", dtype=np.uint8)


@nb.njit(cache=True)
def _u64(data: np.ndarray, pos: int) -> int:
    value = 0
    for k in range(7, -1, -1):
        value = (value << 8) | int(data[pos + k])
    return value  # a length >= 2**63 reads negative: the caller treats it as too long


@nb.njit(cache=True)
def _walk(
    data: np.ndarray, max_messages: int, msg_channel: np.ndarray,
    msg_log_time: np.ndarray, msg_start: np.ndarray, msg_end: np.ndarray,
    chan_start: np.ndarray, chan_end: np.ndarray,
) -> tuple[int, int, int, int]:
    n = data.shape[0]
    pos = 0
    n_msg = 0
    n_chan = 0
    while pos < n:
        if pos + 9 > n:
            return WALK_CUT, pos, n_msg, n_chan
        opcode = data[pos]
        length = _u64(data, pos + 1)
        if length < 0 or length > n - pos - 9:
            return WALK_CUT, pos, n_msg, n_chan
        content = pos + 9
        end = content + length
        if opcode == OP_MESSAGE:
            if length < _MESSAGE_HEADER_BYTES:
                return WALK_SHORT_MESSAGE, pos, n_msg, n_chan
            if n_msg >= max_messages:
                return WALK_TOO_MANY, pos, n_msg, n_chan
            msg_channel[n_msg] = np.int64(data[content]) | (np.int64(data[content + 1]) << 8)
            msg_log_time[n_msg] = _u64(data, content + 6)
            msg_start[n_msg] = content + _MESSAGE_HEADER_BYTES
            msg_end[n_msg] = end
            n_msg += 1
        elif opcode == OP_CHANNEL:
            chan_start[n_chan] = content
            chan_end[n_chan] = end
            n_chan += 1
        pos = end
    return WALK_OK, pos, n_msg, n_chan


def walk_records(data: np.ndarray, max_messages: int) -> tuple[int, int, dict[str, np.ndarray]]:
    """The Channel and Message records of decompressed chunk ``data``.

    Parameters
    ----------
    data : ndarray of uint8
        The chunk's records.
    max_messages : int
        Stop with :data:`WALK_TOO_MANY` at the message after this many.

    Returns
    -------
    status : int
        :data:`WALK_OK`, or why the walk stopped early.
    stop_byte : int
        Where it stopped (the end of the data if it did not).
    records : dict of str to ndarray
        ``channel``, ``log_time_ns``, ``start``, ``end`` (payload bytes) of each whole
        message before the stop, and ``channel_start``/``channel_end`` (content bytes)
        of each Channel record, all int64.
    """
    # one pass into arrays as long as the data allows: every record is at least 9 bytes,
    # a message at least 9 + its header (a shorter one stops the walk), so no more fit.
    # That reserves about 2.8x the chunk's bytes (at most mcap_scan.MAX_CHUNK_BYTES): with
    # Linux's default overcommit only the pages of the entries written become resident
    message_bound = min(len(data) // (9 + _MESSAGE_HEADER_BYTES), max(max_messages, 0))
    messages = [np.empty(message_bound, dtype=np.int64) for _ in range(4)]
    channels = [np.empty(len(data) // 9, dtype=np.int64) for _ in range(2)]
    status, stop, n_msg, n_chan = _walk(data, max_messages, *messages, *channels)
    records = dict(zip(("channel", "log_time_ns", "start", "end"),
                       (a[:n_msg] for a in messages), strict=True))
    records["channel_start"], records["channel_end"] = (a[:n_chan] for a in channels)
    return int(status), int(stop), records


@nb.njit(cache=True)
def _skip_ws(data: np.ndarray, p: int, e: int) -> int:
    while p < e and (data[p] == 32 or data[p] == 9 or data[p] == 10 or data[p] == 13):
        p += 1
    return p


@nb.njit(cache=True)
def json_number(data: np.ndarray, p: int, e: int, pow10: np.ndarray) -> tuple[float, int, bool]:
    """(value, next byte, ok) of the JSON number at ``p``; ok False: leave it to Python."""
    negative = False
    if p < e and data[p] == 45:  # '-'
        negative = True
        p += 1
    if p >= e or data[p] < 48 or data[p] > 57:
        return 0.0, p, False
    mantissa = 0
    digits = 0
    exponent = 0
    fractional = False
    if data[p] == 48:  # a leading 0 stands alone
        p += 1
    else:
        while p < e and 48 <= data[p] <= 57:
            if digits < 16:
                mantissa = mantissa * 10 + (data[p] - 48)
                digits += 1
            else:
                return 0.0, p, False
            p += 1
    if p < e and data[p] == 46:  # '.'
        fractional = True
        p += 1
        if p >= e or data[p] < 48 or data[p] > 57:
            return 0.0, p, False
        while p < e and 48 <= data[p] <= 57:
            d = data[p] - 48
            if mantissa > 0 or d > 0:
                if digits >= 16:
                    return 0.0, p, False
                digits += 1
            mantissa = mantissa * 10 + d
            exponent -= 1
            p += 1
    if p < e and (data[p] == 101 or data[p] == 69):  # 'e' 'E'
        fractional = True
        p += 1
        sign = 1
        if p < e and (data[p] == 43 or data[p] == 45):
            sign = -1 if data[p] == 45 else 1
            p += 1
        if p >= e or data[p] < 48 or data[p] > 57:
            return 0.0, p, False
        power = 0
        while p < e and 48 <= data[p] <= 57:
            if power < 100000:
                power = power * 10 + (data[p] - 48)
            p += 1
        exponent += sign * power
    if digits > 15:
        return 0.0, p, False
    if mantissa == 0:  # JSON -0 is the integer 0; -0.0 and -0e0 are the float -0.0
        return (-0.0 if negative and fractional else 0.0), p, True
    if exponent < -22 or exponent > 22:
        return 0.0, p, False
    if exponent >= 0:
        value = float(mantissa) * pow10[exponent]
    else:
        value = float(mantissa) / pow10[-exponent]
    return (-value if negative else value), p, True


@nb.njit(cache=True)
def _literal(data: np.ndarray, p: int, e: int, word: np.ndarray) -> bool:
    if p + word.shape[0] > e:
        return False
    for k in range(word.shape[0]):  # noqa: SIM110 - numba compiles loops, not all()
        if data[p + k] != word[k]:
            return False
    return True


@nb.njit(cache=True)
def _key_index(
    data: np.ndarray, ks: int, ke: int, keys: np.ndarray, key_offsets: np.ndarray
) -> int:
    for j in range(key_offsets.shape[0] - 1):
        a, b = key_offsets[j], key_offsets[j + 1]
        if b - a == ke - ks:
            same = True
            for k in range(b - a):
                if data[ks + k] != keys[a + k]:
                    same = False
                    break
            if same:
                return j
    return -1


@nb.njit(cache=True)
def _string_end(data: np.ndarray, p: int, e: int) -> int:
    """Index of the closing quote of the string opening at ``p``; -1: leave it to Python."""
    p += 1
    while p < e:
        c = data[p]
        if c == 34:
            return p
        if c == 92 or c < 32 or c >= 128:  # escapes, control bytes, UTF-8: json.loads
            return -1
        p += 1
    return -1


@nb.njit(cache=True)
def _parse_one(
    data: np.ndarray, p: int, e: int, keys: np.ndarray, key_offsets: np.ndarray,
    values: np.ndarray, kinds: np.ndarray, row: int, pow10: np.ndarray, only_keys: bool,
) -> int:
    p = _skip_ws(data, p, e)
    if p >= e or data[p] != 123:  # '{'
        return PAYLOAD_NOT_OBJECT
    p = _skip_ws(data, p + 1, e)
    if p < e and data[p] == 125:  # '}'
        return PAYLOAD_OK if _skip_ws(data, p + 1, e) == e else PAYLOAD_PYTHON
    while True:
        if p >= e or data[p] != 34:
            return PAYLOAD_PYTHON
        ke = _string_end(data, p, e)
        if ke < 0:
            return PAYLOAD_PYTHON
        j = _key_index(data, p + 1, ke, keys, key_offsets)
        if j < 0 and only_keys:
            return PAYLOAD_PYTHON
        p = _skip_ws(data, ke + 1, e)
        if p >= e or data[p] != 58:  # ':'
            return PAYLOAD_PYTHON
        p = _skip_ws(data, p + 1, e)
        if p >= e:
            return PAYLOAD_PYTHON
        c = data[p]
        kind = KIND_OTHER
        value = np.nan
        if c == 123 or c == 91:  # '{' '['
            return PAYLOAD_NESTED
        if c == 34:
            end = _string_end(data, p, e)
            if end < 0:
                return PAYLOAD_PYTHON
            p = end + 1
        elif _literal(data, p, e, _TRUE) or _literal(data, p, e, _NULL):
            kind = KIND_NULL if c == 110 else KIND_OTHER
            p += 4
        elif _literal(data, p, e, _FALSE):
            p += 5
        else:
            value, p, ok = json_number(data, p, e, pow10)
            if not ok:
                return PAYLOAD_PYTHON
            kind = KIND_NUMBER
        if j >= 0:
            values[row, j] = value
            kinds[row, j] = kind
        p = _skip_ws(data, p, e)
        if p < e and data[p] == 44:  # ','
            p = _skip_ws(data, p + 1, e)
            continue
        if p < e and data[p] == 125:
            return PAYLOAD_OK if _skip_ws(data, p + 1, e) == e else PAYLOAD_PYTHON
        return PAYLOAD_PYTHON


@nb.njit(cache=True)
def _parse_all(
    data: np.ndarray, starts: np.ndarray, ends: np.ndarray, keys: np.ndarray,
    key_offsets: np.ndarray, values: np.ndarray, kinds: np.ndarray, status: np.ndarray,
    pow10: np.ndarray, only_keys: bool,
) -> None:
    for row in range(starts.shape[0]):
        status[row] = _parse_one(data, starts[row], ends[row], keys, key_offsets, values,
                                 kinds, row, pow10, only_keys)


def parse_flat_objects(
    data: np.ndarray,
    starts: np.ndarray,
    ends: np.ndarray,
    keys: tuple[str, ...],
    *,
    only_keys: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The numeric fields ``keys`` of the JSON objects ``data[starts[i]:ends[i]]``.

    Parameters
    ----------
    data : ndarray of uint8
        The bytes the payloads are in.
    starts, ends : ndarray of int64
        Payload bounds.
    keys : tuple of str
        ASCII field names to read.
    only_keys : bool, default False
        Mark a payload with another field :data:`PAYLOAD_PYTHON` (instead of skipping
        that field).

    Returns
    -------
    values : ndarray of float64, shape (n, len(keys))
        The number of each field, NaN where the field is not a number.
    kinds : ndarray of int8, shape (n, len(keys))
        :data:`KIND_MISSING`, :data:`KIND_NUMBER`, :data:`KIND_NULL` or :data:`KIND_OTHER`.
    status : ndarray of int8, shape (n,)
        :data:`PAYLOAD_OK`, :data:`PAYLOAD_NOT_OBJECT`, :data:`PAYLOAD_NESTED`, or
        :data:`PAYLOAD_PYTHON` for a payload whose row above is not to be trusted (it
        may be valid JSON this parser does not read, or not JSON at all).
    """
    encoded = [key.encode("ascii") for key in keys]
    key_bytes = np.frombuffer(b"".join(encoded), dtype=np.uint8)
    key_offsets = np.cumsum([0, *map(len, encoded)]).astype(np.int64)
    n = len(starts)
    values = np.full((n, len(keys)), np.nan)
    kinds = np.zeros((n, len(keys)), dtype=np.int8)
    status = np.zeros(n, dtype=np.int8)
    if n:
        _parse_all(data, starts, ends, key_bytes, key_offsets, values, kinds, status, POW10,
                   only_keys)
    return values, kinds, status
