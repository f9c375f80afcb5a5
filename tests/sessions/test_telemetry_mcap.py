"""Session telemetry files: round trip, the §4.4 contract, bad files, CSV export.

Files are checked with the real mcap reader (``validate_crcs=True``). Floats are written
with 12 significant digits (``FLOAT_FORMAT = "%.12g"``), so round trips are compared
with ``rtol=1e-11``: the relative rounding error of ``%.12g`` is at most 5e-12.
"""

from __future__ import annotations

import contextlib
import json
import struct
from pathlib import Path
from typing import BinaryIO

import numpy as np
import pytest
import zstandard
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

import bbw.sessions.io.telemetry_mcap as telemetry_module
from bbw.core.supervisor import FAULT_MAP, FAULT_PRESSURE, fault_mask
from bbw.core.telemetry import (
    COLUMN_INDEX,
    COLUMNS,
    ZONE_DEAD,
    ZONE_OPERATIVE,
    BrakingEvent,
    Telemetry,
)
from bbw.sessions.errors import TelemetryFileError
from bbw.sessions.io.message_schemas import OPTIONAL_TELEMETRY_FIELDS
from bbw.sessions.io.telemetry_mcap import (
    EVENTS_TOPIC,
    FAULTS_TOPIC,
    PARAMETER_CHANGES_TOPIC,
    TELEMETRY_FIELDS,
    TELEMETRY_TOPIC,
    encode_json_rows,
    read_telemetry_mcap,
    telemetry_csv,
    write_telemetry_mcap,
)


def _mcap_writer(stream: BinaryIO) -> Writer:
    """The mcap package's own writer (files as other tools write them)."""
    writer = Writer(stream, compression=CompressionType.ZSTD, enable_data_crcs=True)
    writer.start()
    return writer


RTOL_FORMAT = 1e-11  # %.12g keeps 12 significant digits: error <= 5e-12
FLOAT_FIELDS = [
    n for n in TELEMETRY_FIELDS if n not in ("zone", "event", "fault", "fault_injected")
]


def _telemetry(n: int = 2000, *, real_data: bool = False) -> Telemetry:
    """A 200 Hz run with two braking events (filled column by column)."""
    data = np.zeros((n, len(COLUMNS)))
    t_s = np.arange(n) * 0.005
    p_ref_bar = 10.0 * np.clip(np.sin(2 * np.pi * 0.2 * t_s), 0.0, None)
    braking = p_ref_bar > 0.0
    column = {name: data[:, k] for k, name in enumerate(COLUMNS)}
    column["t_s"][:] = t_s
    column["p_ref_bar"][:] = p_ref_bar
    column["p_bar"][:] = 0.95 * p_ref_bar
    column["x_ref_mm"][:] = 2.0 + 0.1 * p_ref_bar
    column["x_mm"][:] = 2.0 + 0.099 * p_ref_bar
    column["i_ref_a"][:] = 3.0 * np.cos(t_s)
    column["i_a"][:] = 2.9 * np.cos(t_s)
    column["zone"][:] = np.where(braking, ZONE_OPERATIVE, ZONE_DEAD)
    column["a_hat_bar_per_mm2"][:] = 1.2 + 0.01 * np.exp(-t_s)
    column["b_hat_bar_per_mm"][:] = 0.8 - 0.01 * np.exp(-t_s)
    column["a_true_bar_per_mm2"][:] = np.nan if real_data else 1.2
    column["b_true_bar_per_mm"][:] = np.nan if real_data else 0.8
    starts = np.flatnonzero(np.diff(braking.astype(int)) == 1) + 1
    column["event"][:] = np.where(braking, np.searchsorted(starts, np.arange(n), "right") - 1, -1)
    column["current_saturated"][:] = 0.0
    column["p_true_bar"][:] = np.nan if real_data else 0.96 * p_ref_bar
    column["force_residual_bar"][:] = 0.1 * np.sin(t_s)
    # a pressure-sensor fault injected at 2 s for 1 s, reported from 2.02 s to 3.1 s, with
    # a map change reported at the same time for 0.1 s
    column["fault_injected"][:] = np.where((t_s >= 2.0) & (t_s < 3.0), FAULT_PRESSURE, 0)
    column["fault"][:] = np.where((t_s >= 2.02) & (t_s < 3.1), FAULT_PRESSURE, 0)
    column["fault"][(t_s >= 2.5) & (t_s < 2.6)] += FAULT_MAP
    return Telemetry(data)


EVENTS = [
    BrakingEvent(0, 0.005, 2.5, 10.0, 0.04, 12.5, 0.0, 7.5),
    BrakingEvent(1, 5.005, 7.5, 10.0, 0.05, float("nan"), 1.25, 8.0),
]
PARAMS = {"plant": {"x_dz_mm": 2.2, "a_bar_per_mm2": 1.2}, "controller": {"preset": "tuned"}}
CHANGES = [{"t_s": 4.0, "name": "plant.x_dz_mm", "old": 2.0, "new": 2.2}]


@pytest.fixture
def session_file(tmp_path: Path) -> Path:
    path = tmp_path / "session.mcap"
    write_telemetry_mcap(
        path,
        _telemetry(),
        EVENTS,
        scenario="straight-end",
        params=PARAMS,
        version="0.1.0",
        parameter_changes=CHANGES,
    )
    return path


def _assert_events_equal(read: list[dict], written: list[BrakingEvent]) -> None:
    assert len(read) == len(written)
    for got, event in zip(read, written, strict=True):
        expected = event.as_dict()
        assert list(got) == list(expected)
        for key, value in expected.items():
            np.testing.assert_allclose(got[key], value, rtol=RTOL_FORMAT, equal_nan=True)


# --- round trip and contract ----------------------------------------------------------


@pytest.mark.parametrize("real_data", [False, True])
def test_round_trip(tmp_path: Path, real_data: bool) -> None:
    telemetry = _telemetry(real_data=real_data)
    path = tmp_path / "run.mcap"
    write_telemetry_mcap(
        path,
        telemetry,
        EVENTS,
        scenario="straight-end",
        params=PARAMS,
        version="0.1.0",
        parameter_changes=CHANGES,
    )

    file = read_telemetry_mcap(path)

    assert list(file.columns) == list(TELEMETRY_FIELDS)
    assert len(file) == len(telemetry)
    for name in FLOAT_FIELDS:
        np.testing.assert_allclose(
            file.columns[name], telemetry[name], rtol=RTOL_FORMAT, atol=0, equal_nan=True
        )
    assert file.columns["zone"].tolist() == telemetry.zone_names
    np.testing.assert_array_equal(file.columns["event"], telemetry.event_index)
    assert file.columns["event"].dtype == np.int64
    assert np.isnan(file.columns["a_true_bar_per_mm2"]).all() == real_data
    _assert_events_equal(file.events, EVENTS)
    assert file.session == {"scenario": "straight-end", "params": PARAMS, "version": "0.1.0"}
    assert file.parameter_changes == CHANGES
    # the supervisor's fields (issue 6): names joined by "+", and one event per interval
    assert [fault_mask(v) for v in file.columns["fault"]] == telemetry["fault"].tolist()
    assert set(file.columns["fault"]) == {"none", "pressure_sensor", "pressure_sensor+map_change"}
    assert [(f["fault"], f["t_start_s"], f["t_end_s"]) for f in file.faults] == [
        ("pressure_sensor", pytest.approx(2.02), pytest.approx(3.1)),
        ("map_change", pytest.approx(2.5), pytest.approx(2.6)),
    ]


def test_files_from_before_the_fault_fields_stay_readable(tmp_path: Path) -> None:
    """docs/design.md §4.4 extended compatibly: a file without the supervisor's fields reads,
    with them as NaN and "none"."""
    telemetry = _telemetry()
    path = tmp_path / "old.mcap"
    write_telemetry_mcap(path, telemetry, EVENTS, scenario="s", params=PARAMS, version="0")
    with open(path, "rb") as stream:
        messages = make_reader(stream, validate_crcs=True).iter_messages([TELEMETRY_TOPIC])
        rows = [json.loads(message.data) for _, _, message in messages]
    old = [{k: v for k, v in row.items() if k not in OPTIONAL_TELEMETRY_FIELDS} for row in rows]
    old_path = tmp_path / "written-before.mcap"
    with open(old_path, "wb") as stream:
        writer = _mcap_writer(stream)
        writer.add_metadata("bbw.session", {"scenario": "s", "params": "{}", "version": "0"})
        schema_id = writer.register_schema(
            name="bbw.Telemetry", encoding="jsonschema", data=b"{}"
        )
        channel = writer.register_channel(
            topic=TELEMETRY_TOPIC, message_encoding="json", schema_id=schema_id
        )
        for k, row in enumerate(old):
            t_ns = int(round(row["t_s"] * 1e9))
            writer.add_message(channel, log_time=t_ns, publish_time=t_ns,
                               data=json.dumps(row).encode(), sequence=k)
        writer.finish()
    file = read_telemetry_mcap(old_path)
    assert set(file.columns["fault"]) == {"none"}
    assert np.isnan(file.columns["p_true_bar"]).all()
    np.testing.assert_allclose(file.columns["p_bar"], telemetry["p_bar"], rtol=RTOL_FORMAT)


def test_file_contract_with_real_reader(session_file: Path) -> None:
    with open(session_file, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        by_topic = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append(message)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}

    assert summary is not None
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    channels = {c.topic: c for c in summary.channels.values()}
    expected = {
        "/bbw/telemetry": "bbw.Telemetry",
        "/bbw/events": "bbw.BrakingEvent",
        "/bbw/faults": "bbw.FaultEvent",
        "/bbw/parameter_changes": "bbw.ParameterChange",
    }
    assert set(channels) == set(expected)
    for topic, schema_name in expected.items():
        assert channels[topic].message_encoding == "json"
        schema = summary.schemas[channels[topic].schema_id]
        assert (schema.name, schema.encoding) == (schema_name, "jsonschema")

    telemetry = _telemetry()
    messages = by_topic["/bbw/telemetry"]
    assert len(messages) == len(telemetry)
    expected_ns = np.round(telemetry["t_s"] * 1e9).astype(np.int64).tolist()
    assert [m.log_time for m in messages] == expected_ns
    assert [m.publish_time for m in messages] == expected_ns
    row = json.loads(messages[600].data)
    assert list(row) == list(TELEMETRY_FIELDS)
    assert row["zone"] in ("dead_zone", "operative_zone")
    assert isinstance(row["event"], int)

    events = [json.loads(m.data) for m in by_topic["/bbw/events"]]
    assert events[1]["dead_zone_crossing_ms"] is None  # NaN is written as null
    assert [m.log_time for m in by_topic["/bbw/events"]] == [5_000_000, 5_005_000_000]
    change = json.loads(by_topic["/bbw/parameter_changes"][0].data)
    assert change == CHANGES[0]
    assert by_topic["/bbw/parameter_changes"][0].log_time == 4_000_000_000

    session = metadata["bbw.session"]
    assert all(isinstance(value, str) for value in session.values())
    assert session["scenario"] == "straight-end"
    assert session["version"] == "0.1.0"
    assert json.loads(session["params"]) == PARAMS
    # A whole-file pass validates the chunk CRCs and the data-section CRC.
    with open(session_file, "rb") as stream:
        assert sum(1 for _ in NonSeekingReader(stream, validate_crcs=True).iter_messages()) > 0


def test_real_data_has_null_truth(tmp_path: Path) -> None:
    path = tmp_path / "real.mcap"
    write_telemetry_mcap(
        path, _telemetry(50, real_data=True), [], scenario="lap", params={}, version="0"
    )
    with open(path, "rb") as stream:
        (_, _, message), *_ = make_reader(stream, validate_crcs=True).iter_messages()
    row = json.loads(message.data)
    assert row["a_true_bar_per_mm2"] is None
    assert row["b_true_bar_per_mm"] is None


def test_schemas_are_jsonschema_documents_with_units(session_file: Path) -> None:
    with open(session_file, "rb") as stream:
        summary = make_reader(stream, validate_crcs=True).get_summary()
    documents = {s.name: json.loads(s.data) for s in summary.schemas.values()}
    assert list(documents["bbw.Telemetry"]["properties"]) == list(TELEMETRY_FIELDS)
    assert set(documents["bbw.BrakingEvent"]["properties"]) == set(EVENTS[0].as_dict())
    assert set(documents["bbw.ParameterChange"]["properties"]) == {"t_s", "name", "old", "new"}
    for name, document in documents.items():
        assert document["type"] == "object", name
        assert document["title"] == name
        # the supervisor's telemetry fields are optional: older files lack them
        optional = set(OPTIONAL_TELEMETRY_FIELDS) if name == "bbw.Telemetry" else set()
        assert set(document["required"]) == set(document["properties"]) - optional
        for field, prop in document["properties"].items():
            assert "type" in prop, (name, field)
            assert "[" in prop["description"], (name, field)  # the unit, "[-]" if none
    telemetry = documents["bbw.Telemetry"]["properties"]
    assert telemetry["zone"]["enum"] == ["dead_zone", "operative_zone"]
    assert telemetry["event"]["type"] == "integer"
    assert "null" in telemetry["a_true_bar_per_mm2"]["type"]


def test_without_parameter_changes_there_is_no_channel(tmp_path: Path) -> None:
    path = tmp_path / "plain.mcap"
    write_telemetry_mcap(path, _telemetry(100), [], scenario="s", params={}, version="v")
    with open(path, "rb") as stream:
        topics = {c.topic for c in make_reader(stream).get_summary().channels.values()}
    assert topics == {"/bbw/telemetry", "/bbw/events", "/bbw/faults"}
    file = read_telemetry_mcap(path)
    assert file.parameter_changes == []
    assert file.events == []


def test_empty_run_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "empty_run.mcap"
    write_telemetry_mcap(path, _telemetry(0), [], scenario="s", params={}, version="v")
    file = read_telemetry_mcap(path)
    assert len(file) == 0
    assert set(file.columns) == set(TELEMETRY_FIELDS)


# --- writing errors -------------------------------------------------------------------


def _bad_telemetry(column: str, value: float) -> Telemetry:
    telemetry = _telemetry(100)
    data = telemetry.data.copy()
    data[40, COLUMN_INDEX[column]] = value
    return Telemetry(data)


@pytest.mark.parametrize(
    ("kwargs", "expected"),
    [
        ({"telemetry": _bad_telemetry("zone", 7.0)}, r"zone\[40\]=7.0 is not a zone code"),
        ({"telemetry": _bad_telemetry("t_s", -1.0)}, r"t_s\[40\]=-1.0 s cannot be an MCAP time"),
        ({"telemetry": _bad_telemetry("t_s", np.nan)}, r"t_s\[40\]=nan s cannot be"),
        ({"params": {"f": object()}}, "params cannot be stored as JSON"),
        ({"params": {"x": float("nan")}}, "params cannot be stored as JSON"),
        ({"parameter_changes": [{"t_s": 1.0, "name": "x"}]}, r"parameter_changes\[0\] has keys"),
    ],
)
def test_write_errors_name_the_problem_and_write_nothing(
    tmp_path: Path, kwargs: dict, expected: str
) -> None:
    arguments = {"telemetry": _telemetry(100), "params": {}, "parameter_changes": None} | kwargs
    path = tmp_path / "refused.mcap"
    with pytest.raises(
        TelemetryFileError, match=f"^refused.mcap: cannot write session: {expected}"
    ):
        write_telemetry_mcap(path, events=[], scenario="s", version="v", **arguments)
    assert not path.exists()


def test_numpy_values_are_written_as_plain_json(tmp_path: Path) -> None:
    path = tmp_path / "numpy.mcap"
    params = {"plant": {"x_dz_mm": np.float64(2.2), "laps": np.int64(3)}}
    changes = [{"t_s": np.float64(1.0), "name": "scenario.laps", "old": np.int64(2), "new": 3}]
    write_telemetry_mcap(
        path,
        _telemetry(10),
        [],
        scenario="s",
        params=params,
        version="v",
        parameter_changes=changes,
    )
    file = read_telemetry_mcap(path)
    assert file.session["params"] == {"plant": {"x_dz_mm": 2.2, "laps": 3}}
    assert file.parameter_changes == [{"t_s": 1.0, "name": "scenario.laps", "old": 2, "new": 3}]


# --- reading errors -------------------------------------------------------------------


def test_empty_and_non_mcap_files(tmp_path: Path) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(TelemetryFileError, match="^empty.mcap: file is empty$"):
        read_telemetry_mcap(empty)
    text = tmp_path / "text.mcap"
    text.write_text("t_s,p_bar\n")
    with pytest.raises(TelemetryFileError, match="not an MCAP file"):
        read_telemetry_mcap(text)
    with pytest.raises(TelemetryFileError, match="cannot be read"):
        read_telemetry_mcap(tmp_path / "absent.mcap")


def test_truncated_file(session_file: Path, tmp_path: Path) -> None:
    raw = session_file.read_bytes()
    half = tmp_path / "half.mcap"
    half.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(TelemetryFileError, match=r"^half.mcap: file ends before its footer"):
        read_telemetry_mcap(half)


def test_corrupt_chunk(session_file: Path, tmp_path: Path) -> None:
    with open(session_file, "rb") as stream:
        chunk = make_reader(stream).get_summary().chunk_indexes[0]
    raw = bytearray(session_file.read_bytes())
    for k in range(300, 320):
        raw[chunk.chunk_start_offset + k] ^= 0x3C
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(raw))
    with pytest.raises(TelemetryFileError, match=r"^corrupt.mcap: is corrupt \("):
        read_telemetry_mcap(bad)


def test_no_raw_exception_escapes(session_file: Path, tmp_path: Path) -> None:
    raw = session_file.read_bytes()
    rng = np.random.default_rng(7)
    bad = tmp_path / "bad.mcap"
    for offset in rng.integers(8, len(raw), 30):
        damaged = bytearray(raw)
        damaged[offset] ^= 0xFF
        bad.write_bytes(bytes(damaged))
        with contextlib.suppress(TelemetryFileError):  # the summary is not CRC-checked
            read_telemetry_mcap(bad)
    for size in rng.integers(1, len(raw), 30):
        bad.write_bytes(raw[:size])
        with pytest.raises(TelemetryFileError):
            read_telemetry_mcap(bad)


def test_lever_file_is_not_a_session(tmp_path: Path) -> None:
    from bbw.sessions.io.lever import write_lever_mcap

    path = tmp_path / "lap.mcap"
    write_lever_mcap(path, np.arange(101) / 100.0, np.ones(101))
    with pytest.raises(TelemetryFileError, match="has no /bbw/telemetry channel"):
        read_telemetry_mcap(path)


def test_missing_session_metadata(tmp_path: Path) -> None:
    from bbw.sessions.io.lever import write_lever_mcap

    path = tmp_path / "measured.mcap"
    telemetry = _telemetry(400)
    measured = {name: np.asarray(values) for name, values in telemetry.columns().items()}
    measured = {name: measured[name] for name in FLOAT_FIELDS} | {
        "zone": np.array(telemetry.zone_names),
        "event": telemetry.event_index,
    }
    write_lever_mcap(path, telemetry["t_s"], telemetry["p_ref_bar"], measured=measured)
    with pytest.raises(TelemetryFileError, match="has no 'bbw.session' metadata record"):
        read_telemetry_mcap(path)


# --- CSV and the row encoder ----------------------------------------------------------


def test_telemetry_csv(tmp_path: Path) -> None:
    telemetry = _telemetry(300, real_data=True)
    text = telemetry_csv(telemetry)
    lines = text.splitlines()
    assert lines[0] == ",".join(TELEMETRY_FIELDS)
    assert len(lines) == 1 + len(telemetry)
    assert text.endswith("\n")
    cells = [line.split(",") for line in lines[1:]]
    zone = TELEMETRY_FIELDS.index("zone")
    assert [row[zone] for row in cells] == telemetry.zone_names
    assert all(row[TELEMETRY_FIELDS.index("a_true_bar_per_mm2")] == "" for row in cells)
    for name in ("t_s", "p_bar", "x_mm", "i_a"):
        k = TELEMETRY_FIELDS.index(name)
        values = np.array([float(row[k]) for row in cells])
        np.testing.assert_allclose(values, telemetry[name], rtol=RTOL_FORMAT, atol=0)
    events = [int(row[TELEMETRY_FIELDS.index("event")]) for row in cells]
    assert events == telemetry.event_index.tolist()


def test_encode_json_rows() -> None:
    rows = encode_json_rows(
        {
            "t_s": np.array([0.0, 0.005, 1e-7]),
            "x": np.array([np.nan, np.inf, -2.5]),
            "n": np.array([-1, 0, 3]),
            "ok": np.array([True, False, True]),
            'we"ird%': np.array(["a", 'b"c', "%s"]),
            "none": np.full(3, np.nan),
        }
    )
    decoded = [json.loads(row) for row in rows]
    assert decoded[0] == {"t_s": 0.0, "x": None, "n": -1, "ok": True, 'we"ird%': "a", "none": None}
    assert decoded[1]["x"] is None  # inf is not JSON either
    assert decoded[1]['we"ird%'] == 'b"c'
    assert decoded[2] == {"t_s": 1e-7, "x": -2.5, "n": 3, "ok": True, 'we"ird%': "%s", "none": None}
    with pytest.raises(ValueError, match="different lengths"):
        encode_json_rows({"a": np.zeros(2), "b": np.zeros(3)})


def test_exported_members() -> None:
    for name in telemetry_module.__all__:
        assert hasattr(telemetry_module, name), name


def test_a_damaged_zstd_frame_size_is_an_error_not_an_allocation(tmp_path: Path) -> None:
    """A chunk whose zstd frame header declares a terabyte must not be allocated (the
    mcap library's one-shot decompression would try, and fail with MemoryError): the
    reader decompresses in bounded steps and reports the file as corrupt."""
    path = tmp_path / "run.mcap"
    write_telemetry_mcap(path, _telemetry(), EVENTS, scenario="s", params=PARAMS, version="0")
    raw = bytearray(path.read_bytes())
    offset = 8  # after the magic: records are opcode (1 byte), length (8), content
    while raw[offset] != 0x06:  # the first Chunk record
        offset += 9 + int.from_bytes(raw[offset + 1 : offset + 9], "little")
    # content: start and end time, uncompressed size, CRC, compression name, data length
    name_at = offset + 9 + 8 + 8 + 8 + 4
    frame = name_at + 4 + int.from_bytes(raw[name_at : name_at + 4], "little") + 8
    assert raw[frame : frame + 4] == b"\x28\xb5\x2f\xfd"  # the zstd frame magic
    # frame header: single segment with an 8-byte content size of 2**40 bytes
    raw[frame + 4 : frame + 13] = b"\xe0" + (1 << 40).to_bytes(8, "little")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw))
    with pytest.raises(TelemetryFileError, match="corrupt"):
        read_telemetry_mcap(bad)


@pytest.mark.parametrize(
    "topic", [TELEMETRY_TOPIC, EVENTS_TOPIC, FAULTS_TOPIC, PARAMETER_CHANGES_TOPIC]
)
def test_every_topic_of_ours_must_be_json(tmp_path: Path, topic: str) -> None:
    """A channel of one of the session topics with another encoding is named, whichever
    topic it is (the faults topic was once left unchecked)."""
    path = tmp_path / "cbor.mcap"
    with open(path, "wb") as stream:
        writer = _mcap_writer(stream)
        writer.add_metadata("bbw.session", {"scenario": "s", "params": "{}", "version": "0"})
        schema_id = writer.register_schema(name="x", encoding="jsonschema", data=b"{}")
        channels = {
            t: writer.register_channel(
                topic=t, message_encoding="cbor" if t == topic else "json", schema_id=schema_id
            )
            for t in {TELEMETRY_TOPIC, topic}
        }
        writer.add_message(channels[topic], log_time=0, publish_time=0, data=b"\xa0", sequence=0)
        writer.finish()
    with pytest.raises(TelemetryFileError, match=f"{topic} has message encoding 'cbor'"):
        read_telemetry_mcap(path)


def test_chunk_writer_indexes_point_at_their_messages(tmp_path: Path) -> None:
    """The chunks are built without the mcap writer: every message index entry must
    point at a Message record of its channel with its log time, sequences count up per
    channel, and two merged channels come out in time order (the lever-file contract)."""
    from mcap.records import Chunk, MessageIndex
    from mcap.stream_reader import StreamReader

    from bbw.sessions.io.lever import write_lever_mcap

    t_s = np.arange(20_000) / 1000.0  # 1 kHz lever, several 64 KiB chunks
    t_meas_s = np.arange(4000) / 200.0
    path = tmp_path / "merged.mcap"
    write_lever_mcap(path, t_s, np.ones_like(t_s), measured={"t_s": t_meas_s,
                                                            "p_bar": np.zeros(4000)})
    chunk_data = b""
    checked = 0
    with open(path, "rb") as stream:
        for record in StreamReader(stream, emit_chunks=True, validate_crcs=True).records:
            if isinstance(record, Chunk):
                chunk_data = zstandard.ZstdDecompressor().decompress(
                    record.data, max_output_size=record.uncompressed_size)
            elif isinstance(record, MessageIndex):
                for log_time, offset in record.records:
                    opcode, _, channel, _, stamp = struct.unpack_from("<BQHIQ", chunk_data, offset)
                    assert (opcode, channel, stamp) == (0x05, record.channel_id, log_time)
                    checked += 1
    assert checked == len(t_s) + len(t_meas_s)
    with open(path, "rb") as stream:
        messages = list(NonSeekingReader(stream, validate_crcs=True).iter_messages())
    times = [m.log_time for _, _, m in messages]
    assert times == sorted(times)
    for topic in ("/bbw/lever", "/bbw/telemetry"):
        sequence = [m.sequence for _, c, m in messages if c.topic == topic]
        assert sequence == list(range(len(sequence)))
