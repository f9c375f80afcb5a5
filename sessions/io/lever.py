"""Lever-reference files (docs/design.md §4.3): the brake-pressure request that a replay follows.

A lever reference is MCAP (topic ``/bbw/lever``, message encoding ``json``, schema
``bbw.LeverReference``, one ``{"t_s", "p_ref_bar"}`` message per sample with an optional
``distance_m``, optional ``bbw.lap`` metadata and optional measured ``/bbw/telemetry``
from a real bike) or CSV with the header ``t_s,p_ref_bar`` (more columns may follow; a
``distance_m`` column is read). The format is told by the content (the MCAP magic
bytes), not by the file name.

MCAP is read in one streaming pass (:class:`bbw.sessions.io.mcap_scan.McapStream`),
validating every chunk CRC and the data-section CRC, each chunk's messages decoded in
bulk and checked against the lap limits as they come (:class:`LapLimits`: at most
``max_lap_s`` and :data:`MAX_SAMPLES`), so that a small file that decompresses into
millions of messages is refused at the first chunk that crosses a limit. A file that
breaks part-way raises
:class:`~bbw.sessions.errors.TruncatedFileError` naming the byte offset and the number of
readable samples; ``salvage=True`` returns that readable prefix instead, including the
complete messages of a chunk cut short by the end of the file (those cannot be CRC
checked: their chunk's CRC covers the lost part too).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bbw.sessions.errors import LeverFileError, TruncatedFileError
from bbw.sessions.io.channel_table import read_channel_table
from bbw.sessions.io.lap_checks import (
    MAX_LAP_S,
    MAX_SAMPLES,
    MIN_DURATION_S,
    MIN_RATE_HZ,
    MIN_SAMPLES,
    P_REF_MAX_BAR,
    LapLimits,
    distance_problem,
    first_index,
    pressure_problem,
    sample_problem,
    time_problem,
)
from bbw.sessions.io.lap_columns import FlatColumns, PayloadError
from bbw.sessions.io.lever_csv import CSV_HEADER, DISTANCE, csv_samples
from bbw.sessions.io.lever_fast import LEVER_KEYS, LeverChunkState, clean_lever_rows
from bbw.sessions.io.mcap_chunk import KIND_MISSING, KIND_NULL, KIND_NUMBER, KIND_OTHER
from bbw.sessions.io.mcap_scan import MCAP_MAGIC, McapLimitError, McapStream, MessageBatch
from bbw.sessions.io.mcap_writer import ChunkedMcapWriter
from bbw.sessions.io.telemetry_mcap import (
    FLOAT_FORMAT,
    LAP_METADATA_NAME,
    TELEMETRY_TOPIC,
    encode_json_rows,
    log_time_ns,
    telemetry_schema,
)

__all__ = [
    "LAP_METADATA_NAME",
    "LEVER_SCHEMA_NAME",
    "LEVER_TOPIC",
    "MAX_LAP_S",
    "MAX_SAMPLES",
    "MIN_DURATION_S",
    "MIN_RATE_HZ",
    "MIN_SAMPLES",
    "P_REF_MAX_BAR",
    "LapLimits",
    "LeverReference",
    "read_lever",
    "resample",
    "write_lever_csv",
    "write_lever_mcap",
]

LEVER_TOPIC = "/bbw/lever"
LEVER_SCHEMA_NAME = "bbw.LeverReference"
_CSV_HEADER = CSV_HEADER
_DISTANCE = DISTANCE
_KIND_WORDS = {KIND_MISSING: "missing", KIND_NULL: "null", KIND_OTHER: "a string or a boolean"}
#: Small chunks keep what a cut-short lever file loses small (~1500 samples at most).
_CHUNK_SIZE_BYTES = 64 * 1024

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
            "maximum": P_REF_MAX_BAR,
            "description": "brake pressure requested by the lever [bar]",
        },
        _DISTANCE: {
            "type": "number",
            "minimum": 0,
            "description": "optional: distance along the lap, non-decreasing [m]",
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
        Requested brake pressure at ``t_s`` [bar], finite, in [0, :data:`P_REF_MAX_BAR`]
        (read-only).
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
    distance_m : ndarray or None
        Distance along the lap at ``t_s`` [m], finite, >= 0 and non-decreasing
        (read-only), if the file has it.
    """

    t_s: np.ndarray
    p_ref_bar: np.ndarray
    metadata: dict[str, str] = field(default_factory=dict)
    measured: dict[str, np.ndarray] | None = None
    salvaged: bool = False
    source: str = ""
    distance_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("t_s", "p_ref_bar", "distance_m"):
            if getattr(self, name) is None:
                continue
            values = np.array(getattr(self, name), dtype=np.float64)  # a copy we own
            values.setflags(write=False)
            object.__setattr__(self, name, values)
        problem = sample_problem(self.t_s, self.p_ref_bar, self.distance_m)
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


def _reference(
    path: PathLike,
    t_s: np.ndarray,
    p_ref_bar: np.ndarray,
    limits: LapLimits,
    distance_m: np.ndarray | None = None,
    **extra: Any,
) -> LeverReference:
    problem = sample_problem(t_s, p_ref_bar, distance_m)
    if problem is None and len(t_s):
        problem = limits.problem(t_s, 0, float(t_s[0]))
    if problem is not None:
        raise LeverFileError(path, problem)
    return LeverReference(t_s=t_s, p_ref_bar=p_ref_bar, source=Path(path).name,
                          distance_m=distance_m, **extra)


# --- reading MCAP ---------------------------------------------------------------------


@dataclass
class _LeverRead:
    """The lever and measured columns of an MCAP file, read chunk by chunk (the lever's
    by :mod:`bbw.sessions.io.lever_fast` where it can, unless ``fast`` is False)."""

    path: PathLike
    limits: LapLimits
    fast: bool = True
    lever: FlatColumns = field(default_factory=lambda: FlatColumns(LEVER_TOPIC, [*LEVER_KEYS]))
    measured: FlatColumns | None = None
    measured_log_ns: list[np.ndarray] = field(default_factory=list)
    _t_first_s: float = 0.0
    _t_last_s: float | None = None
    _d_last_m: float | None = None

    def _check_lever(
        self, columns: dict[str, np.ndarray], kinds: dict[str, np.ndarray], first: int
    ) -> None:
        for name in _CSV_HEADER:
            k = first_index(kinds[name] != KIND_NUMBER)
            if k is not None:
                got = _KIND_WORDS[int(kinds[name][k])]
                raise LeverFileError(
                    self.path, f"{LEVER_TOPIC} message {first + k}: {name} is {got}, not a number"
                )
        t_s = columns["t_s"]
        if first == 0:
            self._t_first_s = float(t_s[0])
        problem = (
            self.limits.problem(t_s, first, self._t_first_s)
            or time_problem(t_s, first, self._t_last_s)
            or pressure_problem(t_s, columns["p_ref_bar"], first)
        )
        d_kinds = kinds[_DISTANCE]
        if problem is None and (d_kinds != KIND_MISSING).any():
            if (d_kinds != KIND_NUMBER).any() or (first and self._d_last_m is None):
                k = first_index(d_kinds != KIND_NUMBER)
                problem = (
                    f"{LEVER_TOPIC} message {first + (k or 0)}: {_DISTANCE} is missing or not a"
                    " number (it is optional, but then in every message)"
                )
            else:
                problem = distance_problem(columns[_DISTANCE], first, self._d_last_m)
                self._d_last_m = float(columns[_DISTANCE][-1])
        elif problem is None and self._d_last_m is not None:
            problem = (
                f"{LEVER_TOPIC} message {first}: {_DISTANCE} is missing (it is optional,"
                " but then in every message)"
            )
        if problem is not None:
            raise LeverFileError(self.path, problem)
        self._t_last_s = float(t_s[-1])

    def _check_measured(
        self, columns: dict[str, np.ndarray], kinds: dict[str, np.ndarray], first: int
    ) -> None:
        if first + len(next(iter(columns.values()), [])) > self.limits.max_samples:
            raise LeverFileError(
                self.path, f"{TELEMETRY_TOPIC} holds over {self.limits.max_samples} rows"
            )

    def _add_clean(self, values: np.ndarray, present: int) -> None:
        """Append a chunk that took the fast path (its checks passed there)."""
        if self.lever.n_rows == 0:
            self._t_first_s = float(values[0, 0])
        self._t_last_s = float(values[-1, 0])
        if present == len(LEVER_KEYS):
            self._d_last_m = float(values[-1, 2])
        self.lever.append_numbers(values, present)

    def add(self, batch: MessageBatch) -> None:
        if batch.channel.topic == LEVER_TOPIC:
            state = LeverChunkState(self.lever.n_rows, self._t_first_s, self._t_last_s,
                                    self._d_last_m, self.limits)
            clean = clean_lever_rows(batch, state) if self.fast else None
            if clean is None:
                self.lever.add(batch, self._check_lever)
            else:
                self._add_clean(*clean)
        elif batch.channel.topic == TELEMETRY_TOPIC:
            if self.measured is None:
                self.measured = FlatColumns(TELEMETRY_TOPIC, [], open_keys=True)
            self.measured.add(batch, self._check_measured)
            self.measured_log_ns.append(batch.log_time_ns)

    def samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        lever = self.lever
        has_distance = self._d_last_m is not None
        return (lever.column("t_s"), lever.column("p_ref_bar"),
                lever.column(_DISTANCE) if has_distance else None)

    def measured_columns(self) -> dict[str, np.ndarray] | None:
        if self.measured is None:
            return None
        columns = {
            name: self.measured.column(name)
            for name in self.measured.keys
            if KIND_OTHER not in self.measured.kinds[name]
        }
        if "t_s" not in columns:
            columns["t_s"] = np.concatenate(self.measured_log_ns).astype(np.float64) * 1e-9
        return columns


def _lever_channel_problem(stream: McapStream) -> str | None:
    for channel in stream.channels.values():
        if channel.topic == LEVER_TOPIC and channel.message_encoding != "json":
            return (
                f"{LEVER_TOPIC} has message encoding {channel.message_encoding!r};"
                " expected 'json'"
            )
    return None


def _truncated_error(
    path: PathLike, stream: McapStream, read: _LeverRead, extra: str = ""
) -> TruncatedFileError:
    return TruncatedFileError(
        path,
        stream.break_reason + extra,
        messages_read=read.lever.n_rows,
        byte_offset=stream.break_offset,
    )


def _lever_from_mcap(
    path: PathLike, raw: bytes, *, salvage: bool, limits: LapLimits, fast: bool = True
) -> LeverReference:
    # lever samples and measured rows; and never more messages than the file has bytes
    # (a message record is >= 31 bytes; real files hold one per >= 6 bytes compressed)
    by_size = len(raw) < 2 * limits.max_samples
    stream = McapStream(raw, max_messages=min(2 * limits.max_samples, len(raw)))
    read = _LeverRead(path, limits, fast)
    try:
        for batch in stream.batches():
            problem = _lever_channel_problem(stream)
            if problem is not None:
                raise LeverFileError(path, problem)
            read.add(batch)
            del batch  # the chunk's bytes go before the next chunk is decompressed
    except McapLimitError as exc:
        why = (
            f"more messages than the file has bytes ({len(raw)}): a decompression bomb"
            if by_size else f"a lap has at most {limits.max_samples} samples"
        )
        raise LeverFileError(path, f"{exc} ({why})") from exc
    except PayloadError as exc:
        raise LeverFileError(path, str(exc)) from exc
    if stream.broken and not salvage:
        raise _truncated_error(path, stream, read)
    problem = _lever_channel_problem(stream)
    if problem is not None:
        raise LeverFileError(path, problem)
    if not any(c.topic == LEVER_TOPIC for c in stream.channels.values()):
        if stream.broken:
            raise _truncated_error(path, stream, read, f"; no {LEVER_TOPIC} samples before"
                                   " the break")
        topics = sorted({c.topic for c in stream.channels.values()})
        raise LeverFileError(path, f"has no {LEVER_TOPIC} channel (topics: {topics})")
    t_s, p_ref_bar, distance_m = read.samples()
    if stream.broken and len(t_s) < MIN_SAMPLES:
        raise _truncated_error(path, stream, read,
                               f"; salvage needs at least {MIN_SAMPLES} samples")
    return _reference(
        path,
        t_s,
        p_ref_bar,
        limits,
        distance_m,
        metadata=stream.metadata.get(LAP_METADATA_NAME, {}),
        measured=read.measured_columns(),
        salvaged=stream.broken,
    )


# --- public API -----------------------------------------------------------------------


def read_lever(
    path: PathLike,
    *,
    salvage: bool = False,
    max_lap_s: float = MAX_LAP_S,
    channels: Mapping[str, str] | None = None,
    units: Mapping[str, str] | None = None,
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
    max_lap_s : float, default :data:`MAX_LAP_S`
        Longest lap accepted [s], from the first sample (the service passes
        ``BBW_MAX_LAP_S``); checked while the file is read.
    channels : mapping of str to str, optional
        Read the file as a logger's channel table with this channel map
        (:func:`bbw.sessions.io.channel_table.read_channel_table`) instead.
    units : mapping of str to str, optional
        With ``channels``: the unit of some of them, in place of the table's units row.

    Returns
    -------
    LeverReference
        At least :data:`MIN_SAMPLES` finite samples over at least
        :data:`MIN_DURATION_S` and at most ``max_lap_s`` (and at most
        :data:`MAX_SAMPLES`), time strictly increasing, median rate >=
        :data:`MIN_RATE_HZ`, ``p_ref_bar`` in [0, :data:`P_REF_MAX_BAR`], and
        ``distance_m`` (finite, >= 0, non-decreasing) if every sample has it.

    Raises
    ------
    TruncatedFileError
        The MCAP file breaks at ``byte_offset`` after ``messages_read`` readable
        samples (and ``salvage`` is False, or too few samples are readable): cut
        short, or a record there is corrupt (a CRC mismatch, a chunk that does not
        decompress, decompresses to another size than it declares or declares more than
        :data:`bbw.sessions.io.mcap_scan.MAX_CHUNK_BYTES`, a record that does not parse). The
        reason says which.
    LeverFileError
        Anything else: unreadable or empty file, no ``/bbw/lever`` channel, a message
        that is not a flat JSON object ``{"t_s": number, "p_ref_bar": number}`` (nested
        objects or arrays, even inside a string, are refused before decoding), wrong CSV
        header, text that is not UTF-8, more samples or a longer lap than the limits
        (named with the sample and its time), or samples that fail the checks above.

    Notes
    -----
    No other exception escapes for any content of the file, and what a damaged size
    field declares is never allocated: memory is bounded by the file's size,
    :data:`~bbw.sessions.io.mcap_scan.MAX_CHUNK_BYTES` per chunk and the columns of at
    most :data:`MAX_SAMPLES` samples (``tests/sessions/test_fuzz_lap_loader.py`` checks
    this, with a family of decompression bombs).
    """
    limits = LapLimits(max_lap_s=max_lap_s)
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise LeverFileError(path, f"cannot be read ({exc.strerror or exc})") from exc
    if not raw:
        raise LeverFileError(path, "file is empty")
    if channels:
        table = read_channel_table(path, raw, channels, units)
        return _reference(path, table.t_s, table.p_ref_bar, limits, table.distance_m,
                          metadata=table.metadata, measured=table.measured)
    if raw.startswith(MCAP_MAGIC):
        return _lever_from_mcap(path, raw, salvage=salvage, limits=limits)
    if Path(path).suffix.lower() == ".mcap":
        raise LeverFileError(path, "is not an MCAP file (it does not start with the magic)")
    t_s, p_ref_bar, distance_m, broken = csv_samples(path, raw, salvage=salvage, limits=limits)
    return _reference(path, t_s, p_ref_bar, limits, distance_m, salvaged=broken)


def _checked_samples(
    path: PathLike, t_s: Any, p_ref_bar: Any, distance_m: Any = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    t = np.asarray(t_s, dtype=np.float64)
    p = np.asarray(p_ref_bar, dtype=np.float64)
    d = None if distance_m is None else np.asarray(distance_m, dtype=np.float64)
    problem = sample_problem(t, p, d)
    if problem is not None:
        raise LeverFileError(path, f"refusing to write: {problem}")
    return t, p, d


def _lever_rows(path: PathLike, t_s: np.ndarray, p_ref_bar: np.ndarray,
                distance_m: np.ndarray | None) -> tuple[list[bytes], np.ndarray]:
    columns = {"t_s": t_s, "p_ref_bar": p_ref_bar}
    if distance_m is not None:
        columns[_DISTANCE] = distance_m
    try:
        return encode_json_rows(columns), log_time_ns(t_s)
    except ValueError as exc:  # a negative time
        raise LeverFileError(path, f"refusing to write: {exc}") from exc


def _measured_rows(path: PathLike, measured: dict[str, Any]) -> tuple[list[bytes], np.ndarray]:
    columns = {name: np.asarray(values) for name, values in measured.items()}
    if "t_s" not in columns:
        raise LeverFileError(path, "measured telemetry needs a t_s column")
    try:
        return encode_json_rows(columns), log_time_ns(columns["t_s"])
    except ValueError as exc:
        raise LeverFileError(path, f"measured telemetry: {exc}") from exc


def write_lever_mcap(
    path: PathLike,
    t_s: np.ndarray,
    p_ref_bar: np.ndarray,
    *,
    metadata: dict[str, str] | None = None,
    measured: dict[str, np.ndarray] | None = None,
    distance_m: np.ndarray | None = None,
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
    distance_m : array_like, optional
        Distance along the lap at each sample [m] (finite, >= 0, non-decreasing),
        written as the ``distance_m`` field of every ``/bbw/lever`` message.

    Raises
    ------
    LeverFileError
        If the samples or the measured columns cannot make a valid file (nothing is
        written then).
    OSError
        If the file cannot be created.
    """
    t, p, d = _checked_samples(path, t_s, p_ref_bar, distance_m)
    lever = _lever_rows(path, t, p, d)
    extra = _measured_rows(path, measured) if measured is not None else None
    with open(path, "wb") as file:
        writer = ChunkedMcapWriter(file, chunk_size_bytes=_CHUNK_SIZE_BYTES)
        if metadata is not None:
            lap = {str(key): str(value) for key, value in metadata.items()}
            writer.add_metadata(LAP_METADATA_NAME, lap)
        streams = [(writer.add_channel(LEVER_TOPIC, _LEVER_SCHEMA), *lever)]
        if extra is not None:
            schema = telemetry_schema(list(measured or {}))
            streams.append((writer.add_channel(TELEMETRY_TOPIC, schema), *extra))
        writer.add_merged(streams)
        writer.finish()


def write_lever_csv(
    path: PathLike, t_s: np.ndarray, p_ref_bar: np.ndarray, *, distance_m: Any = None
) -> None:
    """Write a lever reference as CSV with the header ``t_s,p_ref_bar`` (and
    ``distance_m`` when given).

    Values are written with :data:`bbw.sessions.io.telemetry_mcap.FLOAT_FORMAT` (12 significant
    digits). Raises :class:`LeverFileError` if the samples fail the checks of
    :func:`read_lever` (nothing is written then).
    """
    t, p, d = _checked_samples(path, t_s, p_ref_bar, distance_m)
    columns = [t, p] if d is None else [t, p, d]
    header = [*_CSV_HEADER] if d is None else [*_CSV_HEADER, _DISTANCE]
    row = ",".join([FLOAT_FORMAT] * len(columns))
    lines = [",".join(header), *(row % values for values in zip(*(c.tolist() for c in columns),
                                                                strict=True))]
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
