"""Lever-reference files (docs/design.md §4.3): the brake-pressure request that a replay follows.

A lever reference is MCAP (topic ``/bbw/lever``, message encoding ``json``, schema
``bbw.LeverReference``, one ``{"t_s", "p_ref_bar"}`` message per sample, optional
``bbw.lap`` metadata and optional measured ``/bbw/telemetry`` from a real bike) or CSV
with the header ``t_s,p_ref_bar`` (more columns may follow). The format is told by the
content (the MCAP magic bytes), not by the file name.

MCAP is read in one pass with the mcap stream reader, validating every chunk CRC and the
data-section CRC (the seeking reader checks neither the data-section CRC nor, in files
without a summary, the chunk CRCs). A file that breaks part-way raises
:class:`~bbw.sessions.errors.TruncatedFileError` naming the byte offset and the number of
readable samples; ``salvage=True`` returns that readable prefix instead, including the
complete messages of a chunk cut short by the end of the file (those cannot be CRC
checked: their chunk's CRC covers the lost part too).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Channel, Message
from mcap.writer import Writer

from bbw.sessions.errors import LeverFileError, TruncatedFileError
from bbw.sessions.io.channel_table import read_channel_table
from bbw.sessions.io.mcap_scan import MCAP_MAGIC, McapScan, scan_mcap
from bbw.sessions.io.telemetry_mcap import (
    FLOAT_FORMAT,
    TELEMETRY_TOPIC,
    encode_json_rows,
    finish_mcap_writer,
    log_time_ns,
    open_mcap_writer,
    telemetry_schema,
)

__all__ = [
    "LAP_METADATA_NAME",
    "LEVER_SCHEMA_NAME",
    "LEVER_TOPIC",
    "MIN_RATE_HZ",
    "MIN_SAMPLES",
    "LeverReference",
    "read_lever",
    "resample",
    "write_lever_csv",
    "write_lever_mcap",
]

LEVER_TOPIC = "/bbw/lever"
LEVER_SCHEMA_NAME = "bbw.LeverReference"
LAP_METADATA_NAME = "bbw.lap"
#: Lowest accepted median sample rate of a lever reference [Hz].
MIN_RATE_HZ = 50.0
#: Fewest samples a lever reference can have.
MIN_SAMPLES = 2

_CSV_HEADER = ("t_s", "p_ref_bar")
#: Small chunks keep what a cut-short lever file loses small (~1500 samples at most).
_CHUNK_SIZE_BYTES = 64 * 1024
_RATE_TOLERANCE = 1e-6  # relative: 50 Hz sampled with float jitter is still 50 Hz

_LEVER_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": LEVER_SCHEMA_NAME,
    "description": "One sample of the brake-lever pressure request of a logged lap.",
    "type": "object",
    "properties": {
        "t_s": {"type": "number", "description": "time from lap start [s]"},
        "p_ref_bar": {
            "type": "number",
            "minimum": 0,
            "description": "brake pressure requested by the lever [bar]",
        },
    },
    "required": list(_CSV_HEADER),
}

PathLike = str | os.PathLike[str]


@dataclass(frozen=True, eq=False)
class LeverReference:
    """A validated lever reference: the input of a replay.

    Construction checks the samples as :func:`read_lever` does (``ValueError`` if they
    fail) and keeps read-only float64 copies of the arrays.

    Attributes
    ----------
    t_s : ndarray
        Sample times [s], finite and strictly increasing (read-only).
    p_ref_bar : ndarray
        Requested brake pressure at ``t_s`` [bar], finite and >= 0 (read-only).
    metadata : dict of str to str
        The ``bbw.lap`` metadata record (``track``, ``lap``, ``rider``, ``date``); empty
        if the file has none (always empty for CSV).
    measured : dict of str to ndarray or None
        Numeric fields of a ``/bbw/telemetry`` channel in the same file (e.g. ``t_s``,
        ``p_bar``, ``x_mm``, ``i_a``; ``null`` read as NaN), or None if there is none.
    salvaged : bool
        True if the file was broken and this is its readable prefix.
    source : str
        Name of the file it was read from.
    """

    t_s: np.ndarray
    p_ref_bar: np.ndarray
    metadata: dict[str, str] = field(default_factory=dict)
    measured: dict[str, np.ndarray] | None = None
    salvaged: bool = False
    source: str = ""

    def __post_init__(self) -> None:
        for name in ("t_s", "p_ref_bar"):
            values = np.array(getattr(self, name), dtype=np.float64)  # a copy we own
            values.setflags(write=False)
            object.__setattr__(self, name, values)
        problem = _sample_problem(self.t_s, self.p_ref_bar)
        if problem is not None:
            raise ValueError(f"lever reference: {problem}")

    def __len__(self) -> int:
        """Number of samples."""
        return len(self.t_s)

    @property
    def duration_s(self) -> float:
        """Time from the first to the last sample [s]."""
        return float(self.t_s[-1] - self.t_s[0])

    @property
    def rate_hz(self) -> float:
        """Median sample rate [Hz]."""
        return float(1.0 / np.median(np.diff(self.t_s)))


# --- validation -----------------------------------------------------------------------


def _first(mask: np.ndarray) -> int | None:
    hits = np.flatnonzero(mask)
    return int(hits[0]) if hits.size else None


def _sample_problem(t_s: np.ndarray, p_ref_bar: np.ndarray) -> str | None:
    """What makes these samples unusable as a lever reference, or None if nothing."""
    if t_s.ndim != 1 or t_s.shape != p_ref_bar.shape:
        return f"t_s {t_s.shape} and p_ref_bar {p_ref_bar.shape} must be 1-D of the same length"
    if len(t_s) < MIN_SAMPLES:
        return f"has {len(t_s)} samples; at least {MIN_SAMPLES} are needed"
    for name, values in (("t_s", t_s), ("p_ref_bar", p_ref_bar)):
        k = _first(~np.isfinite(values))
        if k is not None:
            return f"{name}[{k}]={float(values[k])!r} is not finite"
    dt_s = np.diff(t_s)
    k = _first(dt_s <= 0.0)
    if k is not None:
        after_s, before_s = float(t_s[k + 1]), float(t_s[k])
        return f"time does not increase at sample {k + 1}: t_s={after_s!r} after {before_s!r}"
    rate_hz = 1.0 / float(np.median(dt_s))
    if rate_hz < MIN_RATE_HZ * (1.0 - _RATE_TOLERANCE):
        return f"median sample rate {rate_hz:.4g} Hz is below {MIN_RATE_HZ:g} Hz"
    k = _first(p_ref_bar < 0.0)
    if k is not None:
        return f"p_ref_bar[{k}]={float(p_ref_bar[k])!r} bar is negative"
    return None


def _reference(
    path: PathLike,
    t_s: np.ndarray,
    p_ref_bar: np.ndarray,
    **extra: Any,
) -> LeverReference:
    problem = _sample_problem(t_s, p_ref_bar)
    if problem is not None:
        raise LeverFileError(path, problem)
    return LeverReference(t_s=t_s, p_ref_bar=p_ref_bar, source=Path(path).name, **extra)


def _json_object(path: PathLike, topic: str, k: int, data: bytes) -> dict[str, Any]:
    try:
        row = json.loads(data)
    except ValueError as exc:  # JSONDecodeError and UnicodeDecodeError
        raise LeverFileError(path, f"{topic} message {k} is not JSON ({exc})") from exc
    except RecursionError as exc:
        raise LeverFileError(path, f"{topic} message {k} is JSON nested too deeply") from exc
    if not isinstance(row, dict):
        raise LeverFileError(path, f"{topic} message {k} is not a JSON object")
    return row


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _as_float(value: float | int | None) -> float:
    """JSON number as float: null -> NaN, integers beyond float range -> +-inf."""
    if value is None:
        return float("nan")
    try:
        return float(value)
    except OverflowError:
        return float("inf") if value > 0 else float("-inf")


def _lever_samples_fast(messages: list[Message]) -> tuple[np.ndarray, np.ndarray] | None:
    """All messages decoded in one ``json.loads`` call; None if any message is unusual
    (the per-message path then names the first bad one)."""
    try:
        rows = json.loads(b"[" + b",".join(m.data for m in messages) + b"]")
        t_s = [row["t_s"] for row in rows]
        p_ref = [row["p_ref_bar"] for row in rows]
    except (ValueError, TypeError, KeyError, RecursionError):
        return None
    if len(rows) != len(messages) or not all(map(_is_number, t_s + p_ref)):
        return None
    try:
        return np.array(t_s, dtype=np.float64), np.array(p_ref, dtype=np.float64)
    except OverflowError:  # integers beyond float range: the slow path maps them to +-inf
        return None


def _lever_samples(path: PathLike, messages: list[Message]) -> tuple[np.ndarray, np.ndarray]:
    fast = _lever_samples_fast(messages)
    if fast is not None:
        return fast
    samples = np.empty((len(messages), 2))
    for k, message in enumerate(messages):
        row = _json_object(path, LEVER_TOPIC, k, message.data)
        for j, name in enumerate(_CSV_HEADER):
            value = row.get(name)
            if not _is_number(value):
                got = "missing" if name not in row else repr(value)
                raise LeverFileError(
                    path, f"{LEVER_TOPIC} message {k}: {name} is {got}, not a number"
                )
            samples[k, j] = _as_float(value)
    return samples[:, 0], samples[:, 1]


def _measured(path: PathLike, messages: list[Message]) -> dict[str, np.ndarray] | None:
    """Numeric columns of measured ``/bbw/telemetry`` (non-numeric fields are skipped)."""
    if not messages:
        return None
    rows = [_json_object(path, TELEMETRY_TOPIC, k, m.data) for k, m in enumerate(messages)]
    names = list(dict.fromkeys(name for row in rows for name in row))
    columns = {}
    for name in names:
        values = [row.get(name) for row in rows]
        if all(v is None or _is_number(v) for v in values):
            columns[name] = np.array([_as_float(v) for v in values])
    if "t_s" not in columns:
        columns["t_s"] = np.array([m.log_time for m in messages], dtype=np.float64) * 1e-9
    return columns


def _lever_channel(path: PathLike, scan: McapScan) -> Channel | None:
    channels = [c for c in scan.channels.values() if c.topic == LEVER_TOPIC]
    for channel in channels:
        if channel.message_encoding != "json":
            raise LeverFileError(
                path,
                f"{LEVER_TOPIC} has message encoding {channel.message_encoding!r}; expected 'json'",
            )
    return channels[0] if channels else None


def _truncated_error(path: PathLike, scan: McapScan, extra: str = "") -> TruncatedFileError:
    return TruncatedFileError(
        path,
        scan.break_reason + extra,
        messages_read=len(scan.topic(LEVER_TOPIC)),
        byte_offset=scan.break_offset,
    )


def _lever_from_mcap(path: PathLike, raw: bytes, *, salvage: bool) -> LeverReference:
    scan = scan_mcap(raw)
    if scan.broken and not salvage:
        raise _truncated_error(path, scan)
    channel = _lever_channel(path, scan)
    if channel is None:
        if scan.broken:
            raise _truncated_error(path, scan, f"; no {LEVER_TOPIC} samples before the break")
        topics = sorted({c.topic for c in scan.channels.values()})
        raise LeverFileError(path, f"has no {LEVER_TOPIC} channel (topics: {topics})")
    t_s, p_ref_bar = _lever_samples(path, scan.topic(LEVER_TOPIC))
    if scan.broken and len(t_s) < MIN_SAMPLES:
        raise _truncated_error(path, scan, f"; salvage needs at least {MIN_SAMPLES} samples")
    return _reference(
        path,
        t_s,
        p_ref_bar,
        metadata=scan.metadata.get(LAP_METADATA_NAME, {}),
        measured=_measured(path, scan.topic(TELEMETRY_TOPIC)),
        salvaged=scan.broken,
    )


# --- reading CSV ----------------------------------------------------------------------


def _csv_lines(path: PathLike, raw: bytes) -> list[str]:
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise LeverFileError(
            path, f"is neither MCAP (no magic bytes) nor UTF-8 CSV text ({exc.reason})"
        ) from exc
    lines = text.splitlines()
    header = [name.strip() for name in lines[0].split(",")] if lines else []
    if tuple(header[:2]) != _CSV_HEADER:
        first = lines[0][:60] if lines else ""
        raise LeverFileError(path, f"CSV header {first!r} must start with 't_s,p_ref_bar'")
    return lines[1:]


def _lever_from_csv(path: PathLike, raw: bytes, *, salvage: bool) -> LeverReference:
    rows: list[tuple[float, float]] = []
    broken = False
    for line_number, line in enumerate(_csv_lines(path, raw), start=2):
        if not line.strip():
            continue
        try:
            fields = line.split(",")
            rows.append((float(fields[0]), float(fields[1])))
        except (IndexError, ValueError) as exc:
            if salvage and len(rows) >= MIN_SAMPLES:
                broken = True
                break
            raise LeverFileError(
                path, f"line {line_number} ({line[:60]!r}) is not t_s,p_ref_bar numbers"
            ) from exc
    samples = np.array(rows, dtype=np.float64).reshape(-1, 2)
    return _reference(path, samples[:, 0], samples[:, 1], salvaged=broken)


# --- public API -----------------------------------------------------------------------


def read_lever(
    path: PathLike, *, salvage: bool = False, channels: Mapping[str, str] | None = None
) -> LeverReference:
    """Read and validate a lever-reference file (MCAP or CSV, told by its content).

    Parameters
    ----------
    path : str or os.PathLike
        The file. MCAP if it starts with the MCAP magic bytes, else CSV with the header
        ``t_s,p_ref_bar``; a ``.mcap`` file without the magic is rejected.
    salvage : bool, default False
        For a file broken part-way (MCAP cut short or corrupt, CSV with an unreadable
        line), return its readable prefix (at least :data:`MIN_SAMPLES` samples) with
        ``salvaged=True`` instead of raising.
    channels : mapping of str to str, optional
        Read the file as a logger's channel table with this channel map
        (:func:`bbw.sessions.io.channel_table.read_channel_table`) instead.

    Returns
    -------
    LeverReference
        At least :data:`MIN_SAMPLES` finite samples, time strictly increasing, median
        rate >= :data:`MIN_RATE_HZ`, ``p_ref_bar >= 0``.

    Raises
    ------
    TruncatedFileError
        The MCAP file breaks at ``byte_offset`` after ``messages_read`` readable
        samples (and ``salvage`` is False, or fewer than two samples are readable): cut
        short, or a record there is corrupt (a CRC mismatch, a chunk that does not
        decompress, decompresses to another size than it declares or declares more than
        :data:`bbw.sessions.io.mcap_scan.MAX_CHUNK_BYTES`, a record that does not parse). The
        reason says which.
    LeverFileError
        Anything else: unreadable or empty file, no ``/bbw/lever`` channel, a message
        that is not ``{"t_s": number, "p_ref_bar": number}`` (or is JSON nested too
        deeply to decode), wrong CSV header, text that is not UTF-8, or samples that
        fail the checks above.

    Notes
    -----
    No other exception escapes for any content of the file, and what a damaged size
    field declares is never allocated: memory is bounded by the file's size and
    :data:`~bbw.sessions.io.mcap_scan.MAX_CHUNK_BYTES` per chunk
    (``tests/sessions/test_fuzz_lap_loader.py`` checks both).
    """
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise LeverFileError(path, f"cannot be read ({exc.strerror or exc})") from exc
    if not raw:
        raise LeverFileError(path, "file is empty")
    if channels:
        table = read_channel_table(path, raw, channels)
        return _reference(path, table.t_s, table.p_ref_bar, metadata=table.metadata,
                          measured=table.measured)
    if raw.startswith(MCAP_MAGIC):
        return _lever_from_mcap(path, raw, salvage=salvage)
    if Path(path).suffix.lower() == ".mcap":
        raise LeverFileError(path, "is not an MCAP file (it does not start with the magic)")
    return _lever_from_csv(path, raw, salvage=salvage)


def _checked_samples(path: PathLike, t_s: Any, p_ref_bar: Any) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t_s, dtype=np.float64)
    p = np.asarray(p_ref_bar, dtype=np.float64)
    problem = _sample_problem(t, p)
    if problem is not None:
        raise LeverFileError(path, f"refusing to write: {problem}")
    return t, p


@dataclass(frozen=True)
class _Stream:
    """Encoded messages of one channel of a file being written."""

    topic: str
    schema: dict[str, Any]
    rows: list[bytes]
    t_ns: list[int]


def _lever_stream(path: PathLike, t_s: np.ndarray, p_ref_bar: np.ndarray) -> _Stream:
    try:
        rows = encode_json_rows({"t_s": t_s, "p_ref_bar": p_ref_bar})
        t_ns = log_time_ns(t_s).tolist()
    except ValueError as exc:  # a negative time
        raise LeverFileError(path, f"refusing to write: {exc}") from exc
    return _Stream(LEVER_TOPIC, _LEVER_SCHEMA, rows, t_ns)


def _measured_stream(path: PathLike, measured: dict[str, Any]) -> _Stream:
    columns = {name: np.asarray(values) for name, values in measured.items()}
    if "t_s" not in columns:
        raise LeverFileError(path, "measured telemetry needs a t_s column")
    try:
        rows = encode_json_rows(columns)
        t_ns = log_time_ns(columns["t_s"]).tolist()
    except ValueError as exc:
        raise LeverFileError(path, f"measured telemetry: {exc}") from exc
    return _Stream(TELEMETRY_TOPIC, telemetry_schema(columns), rows, t_ns)


def _write_in_time_order(writer: Writer, streams: list[_Stream]) -> None:
    """Register the channels and add their messages merged by log time."""
    channel_ids = []
    for stream in streams:
        data = json.dumps(stream.schema).encode()
        schema_id = writer.register_schema(stream.schema["title"], "jsonschema", data)
        channel_ids.append(writer.register_channel(stream.topic, "json", schema_id))
    merged = sorted(  # stable: ties keep the channel order
        (t, j, k) for j, stream in enumerate(streams) for k, t in enumerate(stream.t_ns)
    )
    for t, j, k in merged:
        writer.add_message(channel_ids[j], log_time=t, data=streams[j].rows[k], publish_time=t)


def write_lever_mcap(
    path: PathLike,
    t_s: np.ndarray,
    p_ref_bar: np.ndarray,
    *,
    metadata: dict[str, str] | None = None,
    measured: dict[str, np.ndarray] | None = None,
) -> None:
    """Write a lever reference as MCAP (zstd chunks, jsonschema schema, JSON messages).

    Parameters
    ----------
    path : str or os.PathLike
        File to create (overwritten if it exists).
    t_s, p_ref_bar : array_like
        Sample times [s] (>= 0, they become integer-nanosecond log times) and requested
        pressures [bar]; they must pass the checks of :func:`read_lever`. Floats are
        written with :data:`bbw.sessions.io.telemetry_mcap.FLOAT_FORMAT` (12 significant digits).
    metadata : dict of str to str, optional
        The ``bbw.lap`` metadata record (``track``, ``lap``, ``rider``, ``date``);
        values are stored as strings.
    measured : dict of str to array_like, optional
        Measured ``/bbw/telemetry`` columns (must include ``t_s``), one message per row,
        NaN as ``null``; the messages of both topics are written in time order.

    Raises
    ------
    LeverFileError
        If the samples or the measured columns cannot make a valid file (nothing is
        written then).
    OSError
        If the file cannot be created.
    """
    t, p = _checked_samples(path, t_s, p_ref_bar)
    streams = [_lever_stream(path, t, p)]
    if measured is not None:
        streams.append(_measured_stream(path, measured))
    with open(path, "wb") as file:
        writer = open_mcap_writer(file, chunk_size_bytes=_CHUNK_SIZE_BYTES)
        if metadata is not None:
            lap = {str(key): str(value) for key, value in metadata.items()}
            writer.add_metadata(LAP_METADATA_NAME, lap)
        _write_in_time_order(writer, streams)
        finish_mcap_writer(writer)


def write_lever_csv(path: PathLike, t_s: np.ndarray, p_ref_bar: np.ndarray) -> None:
    """Write a lever reference as CSV with the header ``t_s,p_ref_bar``.

    Values are written with :data:`bbw.sessions.io.telemetry_mcap.FLOAT_FORMAT` (12 significant
    digits). Raises :class:`LeverFileError` if the samples fail the checks of
    :func:`read_lever` (nothing is written then).
    """
    t, p = _checked_samples(path, t_s, p_ref_bar)
    row = f"{FLOAT_FORMAT},{FLOAT_FORMAT}"
    pairs = zip(t.tolist(), p.tolist(), strict=True)
    lines = [",".join(_CSV_HEADER), *(row % pair for pair in pairs)]
    Path(path).write_bytes(("\n".join(lines) + "\n").encode())


def resample(ref: LeverReference, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """The reference on a uniform grid from 0 s, e.g. at the pressure-loop rate.

    Parameters
    ----------
    ref : LeverReference
        The reference to resample.
    rate_hz : float
        Rate of the grid [Hz], finite and > 0.

    Returns
    -------
    t_s : ndarray
        ``k / rate_hz`` for ``k = 0, 1, ...`` up to the last sample time [s].
    p_ref_bar : ndarray
        ``ref.p_ref_bar`` linearly interpolated at ``t_s`` [bar]; held at the first
        sample's value before the first sample.

    Raises
    ------
    ValueError
        If ``rate_hz`` is not finite and positive, or the reference ends before 0 s.
    """
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz={rate_hz} must be finite and positive")
    t_last_s = float(ref.t_s[-1])
    if t_last_s < 0.0:
        raise ValueError(f"reference ends at t_s={t_last_s} s, before 0 s")
    n = int(np.floor(t_last_s * rate_hz + 1e-6)) + 1  # the last sample counts despite rounding
    t_s = np.arange(n) / rate_hz
    return t_s, np.interp(t_s, ref.t_s, ref.p_ref_bar)
