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

import json
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np

from bbw.core.supervisor import FaultInterval, fault_intervals, fault_label
from bbw.core.telemetry import ZONE_NAMES, BrakingEvent, FieldKind, Telemetry
from bbw.sessions.errors import TelemetryFileError
from bbw.sessions.io.json_rows import (
    FLOAT_FORMAT,
    as_fields,
    encode_json_block,
    encode_json_rows,
    fill_rows,
    log_time_ns,
)
from bbw.sessions.io.mcap_chunk import PAYLOAD_NESTED, PAYLOAD_NOT_OBJECT, parse_flat_objects
from bbw.sessions.io.mcap_scan import MCAP_MAGIC, MCAP_READ_ERRORS, McapStream, MessageBatch
from bbw.sessions.io.mcap_writer import MESSAGE_HEADER_BYTES, ChunkedMcapWriter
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
    "LAP_METADATA_NAME",
    "PARAMETER_CHANGES_TOPIC",
    "SESSION_METADATA_NAME",
    "TELEMETRY_FIELDS",
    "TELEMETRY_TOPIC",
    "SessionMcapWriter",
    "TelemetryFile",
    "encode_json_rows",
    "lap_record",
    "log_time_ns",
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
#: Metadata record of a lap's provenance: in a lever file ``track``, ``lap``, ``rider``,
#: ``date``; in the telemetry of a replay also ``file`` and ``salvaged`` (:func:`lap_record`).
LAP_METADATA_NAME = "bbw.lap"
#: The topics of a session file, all JSON-encoded.
_TOPICS = (TELEMETRY_TOPIC, EVENTS_TOPIC, FAULTS_TOPIC, PARAMETER_CHANGES_TOPIC)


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
    """Plain Python value for JSON: numpy scalars unwrapped, NaN/inf -> None, floats
    rounded to :data:`FLOAT_FORMAT` like the telemetry (0.205, not 0.20500000000000002)."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return float(FLOAT_FORMAT % value) if np.isfinite(value) else None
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


def lap_record(file: str, metadata: Mapping[str, str], *, salvaged: bool) -> dict[str, str]:
    """The ``bbw.lap`` record of a replay's telemetry: the lap's file name (as uploaded),
    its own ``bbw.lap`` metadata and ``salvaged`` (``"true"`` for the readable prefix of
    a file broken part-way)."""
    return {**{str(k): str(v) for k, v in metadata.items()}, "file": str(file),
            "salvaged": "true" if salvaged else "false"}


class SessionMcapWriter:
    """A session telemetry file written as the run goes (docs/design.md §4.4).

    Telemetry is added chunk by chunk (:meth:`add_telemetry`) and goes to the file in
    zstd chunks as they fill, so a run of any length is written in constant memory;
    :meth:`finish` adds the events, fault intervals and parameter changes and the
    summary. Used as a context manager, a file left unfinished by an exception is
    removed.

    Parameters
    ----------
    path : str or os.PathLike
        File to create (overwritten if it exists).
    scenario, params, version, lap
        As for :func:`write_telemetry_mcap`.

    Raises
    ------
    TelemetryFileError
        If ``params`` cannot be stored as JSON, or (from :meth:`add_telemetry` and
        :meth:`finish`) a row cannot be encoded.
    """

    def __init__(
        self, path: str | os.PathLike[str], *, scenario: str, params: dict[str, Any],
        version: str, lap: Mapping[str, str] | None = None,
    ) -> None:
        self.path = path
        try:
            session = _session_metadata(scenario, params, version)
        except ValueError as exc:
            raise TelemetryFileError(path, f"cannot write session: {exc}") from exc
        self._file: IO[bytes] = open(path, "wb")  # noqa: SIM115 - closed by finish/__exit__
        self._writer = ChunkedMcapWriter(self._file)
        self._writer.add_metadata(SESSION_METADATA_NAME, session)
        if lap is not None:
            self._writer.add_metadata(LAP_METADATA_NAME, dict(lap))
        self._telemetry_id = self._writer.add_channel(TELEMETRY_TOPIC, telemetry_schema())
        self.rows = 0

    def add_telemetry(self, telemetry: Telemetry) -> None:
        """Append the rows of ``telemetry`` (one per pressure-loop tick)."""
        if len(telemetry) == 0:
            return
        try:
            data, ends = encode_json_block(_file_columns(telemetry), gap=MESSAGE_HEADER_BYTES)
            t_ns = log_time_ns(telemetry["t_s"])
        except (ValueError, TypeError) as exc:
            raise TelemetryFileError(self.path, f"cannot write session: {exc}") from exc
        self._writer.add_framed(self._telemetry_id, data, ends, t_ns)
        self.rows += len(ends)

    def finish(
        self,
        events: Sequence[BrakingEvent],
        faults: Sequence[FaultInterval],
        parameter_changes: Sequence[Mapping[str, Any]] | None = None,
    ) -> None:
        """Write the events, the fault intervals, the parameter changes (a channel even
        if empty, when not None) and the summary, and close the file."""
        try:
            event_rows, event_ns = _encode_events(events)
            fault_rows = [_dumps(f) for f in faults]
            fault_ns = log_time_ns(np.array([f["t_start_s"] for f in faults], dtype=float))
            changes = None
            if parameter_changes is not None:
                changes = _encode_parameter_changes(parameter_changes)
        except (ValueError, TypeError) as exc:
            raise TelemetryFileError(self.path, f"cannot write session: {exc}") from exc
        writer = self._writer
        writer.add_messages(writer.add_channel(EVENTS_TOPIC, EVENT_SCHEMA), event_rows, event_ns)
        writer.add_messages(writer.add_channel(FAULTS_TOPIC, FAULT_EVENT_SCHEMA), fault_rows,
                            fault_ns)
        if changes is not None:
            channel_id = writer.add_channel(PARAMETER_CHANGES_TOPIC, PARAMETER_CHANGE_SCHEMA)
            writer.add_messages(channel_id, *changes)
        writer.finish()
        self._file.close()

    def __enter__(self) -> SessionMcapWriter:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if not self._file.closed:
            self._file.close()
            if kind is not None:
                Path(self.path).unlink(missing_ok=True)


def write_telemetry_mcap(
    path: str | os.PathLike[str],
    telemetry: Telemetry,
    events: Sequence[BrakingEvent],
    *,
    scenario: str,
    params: dict[str, Any],
    version: str,
    parameter_changes: Sequence[Mapping[str, Any]] | None = None,
    lap: Mapping[str, str] | None = None,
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
    lap : dict of str to str, optional
        The provenance of a replayed lap (:func:`lap_record`), stored as the ``bbw.lap``
        metadata record.

    Raises
    ------
    TelemetryFileError
        If the inputs cannot be stored (bad zone code, negative or NaN time, params not
        JSON-serialisable, malformed parameter change). Nothing is written then.
    OSError
        If the file cannot be created.
    """
    try:
        columns = _file_columns(telemetry)
        log_time_ns(telemetry["t_s"])
        _encode_events(events)
        if parameter_changes is not None:
            _encode_parameter_changes(parameter_changes)
        _session_metadata(scenario, params, version)
    except (ValueError, TypeError) as exc:
        raise TelemetryFileError(path, f"cannot write session: {exc}") from exc
    del columns
    faults = fault_intervals(telemetry["t_s"], telemetry["fault"])
    with SessionMcapWriter(path, scenario=scenario, params=params, version=version,
                           lap=lap) as out:
        out.add_telemetry(telemetry)
        out.finish(events, faults, parameter_changes)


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
    fields, n_rows = as_fields(columns, null="", quote=False)
    template = ",".join(f.spec for f in fields)
    return "\n".join([",".join(TELEMETRY_FIELDS), *fill_rows(template, fields, n_rows)]) + "\n"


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
    lap : dict of str to str
        The ``bbw.lap`` record of a replay (:func:`lap_record`); empty if there is none.
    """

    columns: dict[str, np.ndarray]
    events: list[dict[str, Any]]
    session: dict[str, Any]
    parameter_changes: list[dict[str, Any]] = field(default_factory=list)
    faults: list[dict[str, Any]] = field(default_factory=list)
    lap: dict[str, str] = field(default_factory=dict)

    def __len__(self) -> int:
        """Number of telemetry ticks."""
        return len(self.columns["t_s"])


def _read_records(
    path: str | os.PathLike[str], raw: bytes
) -> tuple[McapStream, dict[str, list[dict[str, Any]]]]:
    """The file's channels and metadata, and the JSON objects of our topics (file
    order); CRCs validated, each chunk's payloads decoded in one call.

    No limit on the whole file: long stints are big (each chunk is bounded by
    :data:`bbw.sessions.io.mcap_scan.MAX_CHUNK_BYTES`).
    """
    stream = McapStream(raw, max_messages=sys.maxsize, budget_bytes=sys.maxsize)
    rows: dict[str, list[dict[str, Any]]] = {topic: [] for topic in _TOPICS}
    for batch in stream.batches():
        topic = batch.channel.topic
        if topic in rows:
            _check_encodings(path, stream)
            rows[topic].extend(_decode_objects(path, topic, len(rows[topic]), batch))
    if stream.broken:
        raise TelemetryFileError(
            path, "file ends before its footer (truncated)" if "truncated" in stream.break_reason
            else f"is corrupt ({stream.break_reason})"
        )
    return stream, rows


def _check_encodings(path: str | os.PathLike[str], stream: McapStream) -> None:
    for channel in stream.channels.values():
        if channel.topic in _TOPICS and channel.message_encoding != "json":
            raise TelemetryFileError(
                path,
                f"{channel.topic} has message encoding {channel.message_encoding!r};"
                " expected 'json'",
            )


def _decode_objects(
    path: str | os.PathLike[str], topic: str, first: int, batch: MessageBatch
) -> list[dict[str, Any]]:
    """The messages of ``batch`` as flat JSON objects (``first`` numbers the first)."""
    _, _, status = parse_flat_objects(batch.data, batch.start, batch.end, ())
    bad = np.flatnonzero((status == PAYLOAD_NOT_OBJECT) | (status == PAYLOAD_NESTED))
    if bad.size:
        raise TelemetryFileError(path, f"{topic} message {first + int(bad[0])} is not a flat"
                                       " JSON object")
    payloads = batch.payloads()
    try:
        rows: list[Any] = json.loads(b"[" + b",".join(payloads) + b"]")
    except (ValueError, RecursionError):
        for k, payload in enumerate(payloads):
            try:
                json.loads(payload)
            except ValueError as exc:
                raise TelemetryFileError(
                    path, f"{topic} message {first + k} is not JSON: {exc}"
                ) from exc
        raise TelemetryFileError(path, f"{topic} messages are not JSON") from None
    for k, row in enumerate(rows):
        if not isinstance(row, dict) or len(rows) != len(payloads):
            raise TelemetryFileError(path, f"{topic} message {first + k} is not a JSON object")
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


def _session(path: str | os.PathLike[str], stream: McapStream) -> dict[str, Any]:
    record = stream.metadata.get(SESSION_METADATA_NAME)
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
        stream, rows = _read_records(path, raw)
    except MCAP_READ_ERRORS as exc:
        reason = str(exc) or type(exc).__name__
        raise TelemetryFileError(path, f"is corrupt ({reason})") from exc
    _check_encodings(path, stream)
    if not any(c.topic == TELEMETRY_TOPIC for c in stream.channels.values()):
        raise TelemetryFileError(path, f"has no {TELEMETRY_TOPIC} channel")
    return TelemetryFile(
        columns=_telemetry_columns(path, rows[TELEMETRY_TOPIC]),
        events=[_none_to_nan(row) for row in rows[EVENTS_TOPIC]],
        faults=rows[FAULTS_TOPIC],
        session=_session(path, stream),
        parameter_changes=rows[PARAMETER_CHANGES_TOPIC],
        lap=dict(stream.metadata.get(LAP_METADATA_NAME, {})),
    )
