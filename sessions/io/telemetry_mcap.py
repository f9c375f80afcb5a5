"""Session telemetry files (docs/design.md §4.4): MCAP with zstd chunks, JSON messages.

A session file holds

- ``/bbw/telemetry`` (schema ``bbw.Telemetry``): one message per pressure-loop tick with
  the fields of :data:`TELEMETRY_FIELDS`; NaN (e.g. the plant truth of real data) is
  written as JSON ``null``;
- ``/bbw/events`` (schema ``bbw.BrakingEvent``): one message per braking event;
- ``/bbw/faults`` (schema ``bbw.FaultEvent``): one message per interval during which
  the supervisor reported a fault (``fault``, ``t_start_s``, ``t_end_s``,
  ``active_at_end``); the telemetry's ``fault`` field says which faults each tick;
- ``/bbw/parameter_changes`` (schema ``bbw.ParameterChange``, optional):
  ``{t_s, name, old, new}`` for every parameter changed during the session;
- the metadata record ``bbw.session``: ``scenario``, ``params`` (the parameter tree as
  JSON) and ``version``.

Message times (``log_time``, ``publish_time``) are integer nanoseconds of ``t_s``
(``t_start_s`` for events). Floats are written with :data:`FLOAT_FORMAT` (12 significant
digits), so a round trip agrees to a relative 5e-12.
"""

from __future__ import annotations

import io
import json
import os
import struct
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, cast

import numpy as np
from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from bbw.core.supervisor import fault_intervals, fault_label
from bbw.core.telemetry import ZONE_NAMES, BrakingEvent, FieldKind, Telemetry
from bbw.sessions.errors import TelemetryFileError
from bbw.sessions.io.mcap_scan import MCAP_MAGIC, MCAP_READ_ERRORS, McapScan, chunk_records
from bbw.sessions.io.message_schemas import (
    EVENT_SCHEMA,
    FAULT_EVENT_SCHEMA,
    FILE_FIELDS,
    PARAMETER_CHANGE_KEYS,
    PARAMETER_CHANGE_SCHEMA,
    TELEMETRY_FIELDS,
    telemetry_schema,
)

__all__ = [
    "EVENTS_TOPIC",
    "FAULTS_TOPIC",
    "FLOAT_FORMAT",
    "PARAMETER_CHANGES_TOPIC",
    "SESSION_METADATA_NAME",
    "TELEMETRY_FIELDS",
    "TELEMETRY_TOPIC",
    "TelemetryFile",
    "encode_json_rows",
    "finish_mcap_writer",
    "log_time_ns",
    "open_mcap_writer",
    "read_telemetry_mcap",
    "telemetry_csv",
    "telemetry_schema",
    "write_telemetry_mcap",
]

TELEMETRY_TOPIC = "/bbw/telemetry"
EVENTS_TOPIC = "/bbw/events"
FAULTS_TOPIC = "/bbw/faults"
PARAMETER_CHANGES_TOPIC = "/bbw/parameter_changes"
SESSION_METADATA_NAME = "bbw.session"
#: The topics of a session file, all JSON-encoded.
_TOPICS = (TELEMETRY_TOPIC, EVENTS_TOPIC, FAULTS_TOPIC, PARAMETER_CHANGES_TOPIC)

#: printf format of floats in files: 12 significant digits (relative error <= 5e-12,
#: far below any sensor or model resolution; twice as fast to write as ``repr``).
FLOAT_FORMAT = "%.12g"


@dataclass(frozen=True)
class _Field:
    """How one column goes into a row template: a printf spec and its values.

    ``values`` is None when ``spec`` is a literal (a column that is entirely null).
    """

    spec: str
    values: list[Any] | None


def _float_field(values: np.ndarray, null: str) -> _Field:
    finite = np.isfinite(values)
    if finite.all():
        return _Field(FLOAT_FORMAT, values.tolist())
    if not finite.any():
        return _Field(null.replace("%", "%%"), None)
    pairs = zip(values.tolist(), finite.tolist(), strict=True)
    text = [FLOAT_FORMAT % v if ok else null for v, ok in pairs]
    return _Field("%s", text)


def _field(values: np.ndarray, *, null: str, quote: bool) -> _Field:
    """Template field of a column: floats by :data:`FLOAT_FORMAT`, NaN/inf as ``null``."""
    kind = values.dtype.kind
    if kind == "f":
        return _float_field(values.astype(np.float64, copy=False), null)
    if kind in "iu":
        return _Field("%d", values.tolist())
    if kind == "b":
        return _Field("%s", ["true" if v else "false" for v in values.tolist()])
    if kind in "UO":
        items = values.tolist()
        lookup = {v: (json.dumps(v) if quote else str(v)) for v in set(items)}
        return _Field("%s", [lookup[v] for v in items])
    raise ValueError(f"cannot encode a column of dtype {values.dtype}")


def _fill(template: str, fields: list[_Field], n_rows: int) -> list[str]:
    value_lists = [f.values for f in fields if f.values is not None]
    if not value_lists:
        return [template % ()] * n_rows
    return [template % row for row in zip(*value_lists, strict=True)]


def _as_fields(
    columns: Mapping[str, np.ndarray], *, null: str, quote: bool
) -> tuple[list[_Field], int]:
    arrays = {name: np.asarray(values) for name, values in columns.items()}
    if not arrays:
        raise ValueError("no columns to encode")
    lengths = {name: len(values) for name, values in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"columns have different lengths: {lengths}")
    fields = [_field(a, null=null, quote=quote) for a in arrays.values()]
    return fields, next(iter(lengths.values()))


def encode_json_rows(columns: Mapping[str, np.ndarray]) -> list[bytes]:
    """One compact JSON object per row of ``columns`` (one printf per row, no dicts).

    Parameters
    ----------
    columns : mapping of str to 1-D ndarray
        Equal-length columns. Floats are written with :data:`FLOAT_FORMAT`, NaN and
        infinities as ``null``; integers as integers; booleans as ``true``/``false``;
        strings quoted.

    Returns
    -------
    list of bytes
        UTF-8 JSON objects with the keys in the order of ``columns``.

    Raises
    ------
    ValueError
        If there are no columns, their lengths differ, or a dtype cannot be encoded.
    """
    fields, n_rows = _as_fields(columns, null="null", quote=True)
    keys = [json.dumps(name).replace("%", "%%") for name in columns]
    template = "{" + ",".join(f"{k}:{f.spec}" for k, f in zip(keys, fields, strict=True)) + "}"
    return [row.encode() for row in _fill(template, fields, n_rows)]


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


def open_mcap_writer(stream: IO[bytes], *, chunk_size_bytes: int = 1024 * 1024) -> Writer:
    """A started MCAP writer with zstd chunks, chunk CRCs and the data-section CRC.

    ``chunk_size_bytes`` is the uncompressed size at which a chunk is closed.
    """
    writer = Writer(
        stream,
        chunk_size=chunk_size_bytes,
        compression=CompressionType.ZSTD,
        enable_data_crcs=True,
    )
    writer.start()
    return writer


def finish_mcap_writer(writer: Writer) -> None:
    """Write the summary and footer of ``writer`` (mcap's ``Writer.finish``, which has no
    annotations, called through a typed reference)."""
    finish = cast("Callable[[], None]", writer.finish)
    finish()


def _add_channel(writer: Writer, topic: str, schema: dict[str, Any]) -> int:
    schema_id = writer.register_schema(
        name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
    )
    return writer.register_channel(topic=topic, message_encoding="json", schema_id=schema_id)


def _add_messages(writer: Writer, channel_id: int, rows: list[bytes], t_ns: np.ndarray) -> None:
    for sequence, (data, t) in enumerate(zip(rows, t_ns.tolist(), strict=True)):
        writer.add_message(channel_id, log_time=t, data=data, publish_time=t, sequence=sequence)


def _zone_strings(codes: np.ndarray) -> np.ndarray:
    keys = np.array(sorted(ZONE_NAMES), dtype=np.float64)
    known = np.isin(codes, keys)
    if not known.all():
        k = int(np.flatnonzero(~known)[0])
        raise ValueError(f"zone[{k}]={float(codes[k])!r} is not a zone code {sorted(ZONE_NAMES)}")
    names = np.array([ZONE_NAMES[int(key)] for key in keys])
    return names[np.searchsorted(keys, codes)]


def _fault_strings(masks: np.ndarray) -> np.ndarray:
    codes, inverse = np.unique(masks.astype(np.int64), return_inverse=True)
    return np.array([fault_label(int(c)) for c in codes], dtype=object)[inverse]


def _file_column(kind: FieldKind, values: np.ndarray) -> np.ndarray:
    """A telemetry column as it goes into files (by its :class:`FieldKind`)."""
    if kind is FieldKind.ZONE:
        return _zone_strings(values)
    if kind is FieldKind.INDEX:
        return values.astype(np.int64)
    if kind is FieldKind.FAULTS:
        return _fault_strings(values)
    return values


def _file_columns(telemetry: Telemetry) -> dict[str, np.ndarray]:
    """The §4.4 fields of ``telemetry``: zone and faults as strings, event as integers."""
    return {f.name: _file_column(f.kind, telemetry[f.name]) for f in FILE_FIELDS}


def _json_plain(value: object) -> object:
    """``json.dumps`` fallback for numpy scalars and arrays."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _dumps(obj: object) -> bytes:
    return json.dumps(obj, allow_nan=False, default=_json_plain).encode()


def _nan_to_none(value: object) -> object:
    """Plain Python value for JSON: numpy scalars unwrapped, NaN/inf -> None."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def _encode_events(events: Sequence[BrakingEvent]) -> tuple[list[bytes], np.ndarray]:
    rows = [{k: _nan_to_none(v) for k, v in e.as_dict().items()} for e in events]
    t_ns = log_time_ns(np.array([e.t_start_s for e in events], dtype=np.float64))
    return [_dumps(row) for row in rows], t_ns


def _encode_parameter_changes(
    changes: Sequence[Mapping[str, Any]],
) -> tuple[list[bytes], np.ndarray]:
    rows: list[dict[str, Any]] = []
    for k, change in enumerate(changes):
        if set(change) != set(PARAMETER_CHANGE_KEYS):
            raise ValueError(
                f"parameter_changes[{k}] has keys {sorted(change)}; expected"
                f" {list(PARAMETER_CHANGE_KEYS)}"
            )
        rows.append({key: _nan_to_none(change[key]) for key in PARAMETER_CHANGE_KEYS})
    t_ns = log_time_ns(np.array([float(row["t_s"]) for row in rows], dtype=np.float64))
    return [_dumps(row) for row in rows], t_ns


def _session_metadata(scenario: str, params: dict[str, Any], version: str) -> dict[str, str]:
    try:
        params_json = json.dumps(params, allow_nan=False, default=_json_plain)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"params cannot be stored as JSON: {exc}") from exc
    return {"scenario": str(scenario), "params": params_json, "version": str(version)}


def write_telemetry_mcap(
    path: str | os.PathLike[str],
    telemetry: Telemetry,
    events: Sequence[BrakingEvent],
    *,
    scenario: str,
    params: dict[str, Any],
    version: str,
    parameter_changes: Sequence[Mapping[str, Any]] | None = None,
) -> None:
    """Write a session telemetry MCAP file (docs/design.md §4.4).

    Parameters
    ----------
    path : str or os.PathLike
        File to create (overwritten if it exists).
    telemetry : Telemetry
        One row per pressure-loop tick; ``t_s`` finite and >= 0.
    events : sequence of BrakingEvent
        The braking events of the session, written to ``/bbw/events``.
    scenario : str
        Scenario name, stored in the ``bbw.session`` metadata.
    params : dict
        The full parameter tree; stored as JSON in ``bbw.session["params"]``.
    version : str
        Version of the software that produced the session.
    parameter_changes : sequence of dict, optional
        ``{"t_s", "name", "old", "new"}`` records; written to ``/bbw/parameter_changes``
        when given (even if empty).

    Raises
    ------
    TelemetryFileError
        If the inputs cannot be stored (bad zone code, negative or NaN time, params not
        JSON-serialisable, malformed parameter change). Nothing is written then.
    OSError
        If the file cannot be created.
    """
    try:
        rows = encode_json_rows(_file_columns(telemetry))
        rows_ns = log_time_ns(telemetry["t_s"])
        event_rows, event_ns = _encode_events(events)
        faults = fault_intervals(telemetry["t_s"], telemetry["fault"])
        fault_rows = [_dumps(f) for f in faults]
        fault_ns = log_time_ns(np.array([f["t_start_s"] for f in faults], dtype=float))
        changes = None
        if parameter_changes is not None:
            changes = _encode_parameter_changes(parameter_changes)
        session = _session_metadata(scenario, params, version)
    except (ValueError, TypeError) as exc:
        raise TelemetryFileError(path, f"cannot write session: {exc}") from exc
    with open(path, "wb") as stream:
        writer = open_mcap_writer(stream)
        writer.add_metadata(SESSION_METADATA_NAME, session)
        telemetry_id = _add_channel(writer, TELEMETRY_TOPIC, telemetry_schema())
        _add_messages(writer, telemetry_id, rows, rows_ns)
        events_id = _add_channel(writer, EVENTS_TOPIC, EVENT_SCHEMA)
        _add_messages(writer, events_id, event_rows, event_ns)
        faults_id = _add_channel(writer, FAULTS_TOPIC, FAULT_EVENT_SCHEMA)
        _add_messages(writer, faults_id, fault_rows, fault_ns)
        if changes is not None:
            channel_id = _add_channel(writer, PARAMETER_CHANGES_TOPIC, PARAMETER_CHANGE_SCHEMA)
            _add_messages(writer, channel_id, *changes)
        finish_mcap_writer(writer)


def telemetry_csv(telemetry: Telemetry) -> str:
    """The §4.4 telemetry fields as CSV text.

    The header row is :data:`TELEMETRY_FIELDS`; ``zone`` is written as
    ``dead_zone``/``operative_zone``, ``event`` as an integer, floats with
    :data:`FLOAT_FORMAT`, NaN as an empty field. Lines end with ``\\n``.

    Raises
    ------
    ValueError
        If a zone code is not one of :data:`bbw.core.telemetry.ZONE_NAMES`.
    """
    columns = _file_columns(telemetry)
    fields, n_rows = _as_fields(columns, null="", quote=False)
    template = ",".join(f.spec for f in fields)
    return "\n".join([",".join(TELEMETRY_FIELDS), *_fill(template, fields, n_rows)]) + "\n"


# --- reading --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TelemetryFile:
    """Contents of a session telemetry file.

    Attributes
    ----------
    columns : dict of str to ndarray
        One array per :data:`TELEMETRY_FIELDS` name, one element per tick. Floats are
        float64 with NaN where the file has ``null``; ``zone`` is an array of the strings
        ``"dead_zone"``/``"operative_zone"``; ``event`` is int64; ``fault`` and
        ``fault_injected`` are the file's strings (``"none"``, ``"pressure_sensor"``,
        ``"pressure_sensor+map_change"``...). A file from before the supervisor's fields
        (:data:`bbw.sessions.io.message_schemas.OPTIONAL_TELEMETRY_FIELDS`) reads them as
        NaN and ``"none"``.
    events : list of dict
        The ``bbw.BrakingEvent`` messages in file order, ``null`` read back as NaN (the
        same keys and values as :meth:`BrakingEvent.as_dict`).
    session : dict
        ``scenario`` and ``version`` (str) and ``params`` (the parameter tree, parsed
        from its JSON).
    parameter_changes : list of dict
        The ``{t_s, name, old, new}`` records; empty if the file has none.
    faults : list of dict
        The ``bbw.FaultEvent`` messages; empty if the file has none.
    """

    columns: dict[str, np.ndarray]
    events: list[dict[str, Any]]
    session: dict[str, Any]
    parameter_changes: list[dict[str, Any]] = field(default_factory=list)
    faults: list[dict[str, Any]] = field(default_factory=list)

    def __len__(self) -> int:
        """Number of telemetry ticks."""
        return len(self.columns["t_s"])


def _read_records(raw: bytes) -> McapScan:
    """All channels, messages (by topic, file order) and metadata; CRCs validated.

    Chunks are expanded by :func:`bbw.sessions.io.mcap_scan.chunk_records`, which checks the
    size a chunk declares before allocating it (the mcap reader would allocate whatever
    a damaged size field says). No limit on the whole file: long stints are big.
    """
    out = McapScan()
    reader = StreamReader(
        io.BytesIO(raw), emit_chunks=True, validate_crcs=True, record_size_limit=len(raw)
    )
    for record in reader.records:
        if isinstance(record, Chunk):
            for inner in chunk_records(record, budget_bytes=sys.maxsize):
                out.add(inner)
        else:
            out.add(record)
    return out


def _check_encodings(path: str | os.PathLike[str], records: McapScan) -> None:
    for channel in records.channels.values():
        if channel.topic in _TOPICS and channel.message_encoding != "json":
            raise TelemetryFileError(
                path,
                f"{channel.topic} has message encoding {channel.message_encoding!r};"
                " expected 'json'",
            )


def _decode_objects(
    path: str | os.PathLike[str], topic: str, messages: list[Message]
) -> list[dict[str, Any]]:
    rows = []
    for k, message in enumerate(messages):
        try:
            row = json.loads(message.data)
        except ValueError as exc:
            raise TelemetryFileError(path, f"{topic} message {k} is not JSON: {exc}") from exc
        if not isinstance(row, dict):
            raise TelemetryFileError(path, f"{topic} message {k} is not a JSON object")
        rows.append(row)
    return rows


def _column(kind: FieldKind, values: list[Any]) -> np.ndarray:
    """A telemetry column read from a file (by its :class:`FieldKind`)."""
    if kind is FieldKind.ZONE:
        unknown = set(values) - set(ZONE_NAMES.values())
        if unknown:
            raise ValueError(f"unknown zone {sorted(map(str, unknown))[0]!r}")
        return np.array(values, dtype=str)
    if kind is FieldKind.INDEX:
        return np.array(values, dtype=np.int64)
    if kind is FieldKind.FAULTS:
        # null (real data: nothing was injected, or unknown) reads as "none"
        return np.array(["none" if v is None else str(v) for v in values], dtype=object)
    return np.array(values, dtype=np.float64)


def _telemetry_columns(
    path: str | os.PathLike[str], rows: list[dict[str, Any]]
) -> dict[str, np.ndarray]:
    columns = {}
    for f in FILE_FIELDS:
        name = f.name
        missing = next((k for k, row in enumerate(rows) if name not in row), None)
        if missing is not None and f.optional and (
            not rows or all(name not in row for row in rows)
        ):
            # a file from before the field: what it did not record reads as null
            rows = [{**row, name: None} for row in rows]
        elif missing is not None:
            raise TelemetryFileError(path, f"{TELEMETRY_TOPIC} message {missing} has no {name!r}")
        try:
            columns[name] = _column(f.kind, [row[name] for row in rows])
        except (TypeError, ValueError, OverflowError) as exc:
            raise TelemetryFileError(path, f"{TELEMETRY_TOPIC} field {name!r}: {exc}") from exc
    return columns


def _session(path: str | os.PathLike[str], records: McapScan) -> dict[str, Any]:
    record = records.metadata.get(SESSION_METADATA_NAME)
    if record is None:
        raise TelemetryFileError(path, f"has no {SESSION_METADATA_NAME!r} metadata record")
    missing = [key for key in ("scenario", "params", "version") if key not in record]
    if missing:
        raise TelemetryFileError(path, f"{SESSION_METADATA_NAME!r} metadata lacks {missing}")
    try:
        params = json.loads(record["params"])
    except ValueError as exc:
        raise TelemetryFileError(path, f"session params are not JSON: {exc}") from exc
    return {"scenario": record["scenario"], "params": params, "version": record["version"]}


def _none_to_nan(row: dict[str, Any]) -> dict[str, Any]:
    return {key: (float("nan") if value is None else value) for key, value in row.items()}


def _read_bytes(path: str | os.PathLike[str]) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise TelemetryFileError(path, f"cannot be read: {exc.strerror or exc}") from exc


def read_telemetry_mcap(path: str | os.PathLike[str]) -> TelemetryFile:
    """Read a session telemetry file written by :func:`write_telemetry_mcap`.

    The whole file is read with the mcap stream reader, validating every chunk CRC and
    the data-section CRC.

    Parameters
    ----------
    path : str or os.PathLike
        The MCAP file.

    Returns
    -------
    TelemetryFile

    Raises
    ------
    TelemetryFileError
        If the file cannot be read, is not MCAP, is truncated or corrupt, or lacks the
        ``/bbw/telemetry`` channel, a telemetry field or the ``bbw.session`` metadata.
    """
    raw = _read_bytes(path)
    if not raw:
        raise TelemetryFileError(path, "file is empty")
    if not raw.startswith(MCAP_MAGIC):
        raise TelemetryFileError(path, "is not an MCAP file (bad magic bytes)")
    try:
        records = _read_records(raw)
    except (EndOfFile, struct.error, RecordLengthLimitExceeded) as exc:  # runs past the end
        raise TelemetryFileError(path, "file ends before its footer (truncated)") from exc
    except MCAP_READ_ERRORS as exc:
        reason = str(exc) or type(exc).__name__
        raise TelemetryFileError(path, f"is corrupt ({reason})") from exc
    _check_encodings(path, records)
    if not any(c.topic == TELEMETRY_TOPIC for c in records.channels.values()):
        raise TelemetryFileError(path, f"has no {TELEMETRY_TOPIC} channel")
    rows = _decode_objects(path, TELEMETRY_TOPIC, records.messages.get(TELEMETRY_TOPIC, []))
    events = _decode_objects(path, EVENTS_TOPIC, records.messages.get(EVENTS_TOPIC, []))
    changes = records.messages.get(PARAMETER_CHANGES_TOPIC, [])
    return TelemetryFile(
        columns=_telemetry_columns(path, rows),
        events=[_none_to_nan(row) for row in events],
        faults=_decode_objects(path, FAULTS_TOPIC, records.messages.get(FAULTS_TOPIC, [])),
        session=_session(path, records),
        parameter_changes=_decode_objects(path, PARAMETER_CHANGES_TOPIC, changes),
    )
