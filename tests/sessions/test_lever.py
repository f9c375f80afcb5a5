"""Lever-reference files: round trips, the file contract, and every way a file is bad.

Files are checked with the real mcap reader (``validate_crcs=True``). Values written by
our writers carry 12 significant digits (``FLOAT_FORMAT``), so round trips are compared
with ``rtol=1e-11``: the relative rounding error of ``%.12g`` is at most 5e-12.
"""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

import bbw.sessions.io.lever as lever_module
from bbw.sessions.errors import (
    LeverFileError,
    SessionsError,
    TelemetryFileError,
    TruncatedFileError,
)
from bbw.sessions.io import mcap_scan
from bbw.sessions.io.lever import (
    P_REF_MAX_BAR,
    LeverReference,
    read_lever,
    resample,
    write_lever_csv,
    write_lever_mcap,
)

RTOL_FORMAT = 1e-11  # %.12g keeps 12 significant digits: error <= 5e-12


def _samples(n: int = 2000, rate_hz: float = 200.0) -> tuple[np.ndarray, np.ndarray]:
    """A braking-like request: 0 bar, a ramp to ~12 bar, modulation, release."""
    t_s = np.arange(n) / rate_hz
    p_ref_bar = 12.0 * np.clip(np.sin(np.pi * t_s / t_s[-1]), 0.0, None) ** 2
    p_ref_bar += 0.3 * np.sin(2 * np.pi * 3.0 * t_s) ** 2
    return t_s, p_ref_bar


def _raw_mcap(
    path: Path,
    rows: list[bytes],
    *,
    topic: str = "/bbw/lever",
    encoding: str = "json",
    chunk_size: int = 1024 * 1024,
) -> Path:
    """An MCAP written with the plain mcap writer (to build files our writer refuses)."""
    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        writer.start()
        schema_id = writer.register_schema("bbw.LeverReference", "jsonschema", b"{}")
        channel_id = writer.register_channel(topic, encoding, schema_id)
        for k, data in enumerate(rows):
            writer.add_message(channel_id, log_time=k * 5_000_000, data=data, publish_time=0)
        writer.finish()
    return path


def _rows(t_s: np.ndarray, p_ref_bar: np.ndarray) -> list[bytes]:
    return [
        json.dumps({"t_s": t, "p_ref_bar": p}).encode()
        for t, p in zip(t_s.tolist(), p_ref_bar.tolist(), strict=True)
    ]


def _csv_text(t_s: np.ndarray, p_ref_bar: np.ndarray) -> str:
    """CSV written by hand, with Python's ``repr`` (``nan`` for NaN)."""
    rows = zip(t_s.tolist(), p_ref_bar.tolist(), strict=True)
    return "t_s,p_ref_bar\n" + "".join(f"{t!r},{p!r}\n" for t, p in rows)


@pytest.fixture
def lap_mcap(tmp_path: Path) -> tuple[Path, np.ndarray, np.ndarray]:
    t_s, p_ref_bar = _samples(4000)
    path = tmp_path / "lap.mcap"
    write_lever_mcap(path, t_s, p_ref_bar)
    return path, t_s, p_ref_bar


# --- round trips and the file contract ------------------------------------------------


def test_mcap_round_trip_with_metadata_and_measured(tmp_path: Path) -> None:
    t_s, p_ref_bar = _samples()
    t_meas_s = np.arange(1000) / 100.0
    measured = {
        "t_s": t_meas_s,
        "p_bar": 0.9 * np.interp(t_meas_s, t_s, p_ref_bar),
        "x_mm": np.linspace(0.0, 3.0, 1000),
        "i_a": np.where(t_meas_s > 5.0, np.nan, 1.5),  # a sensor drop-out
        "zone": np.array(["dead_zone"] * 1000),  # not numeric: not a measured column
    }
    lap = {"track": "Mugello", "lap": 7, "rider": "R. Test", "date": "2024-05-31"}
    path = tmp_path / "lap7.mcap"
    write_lever_mcap(path, t_s, p_ref_bar, metadata=lap, measured=measured)

    ref = read_lever(path)

    assert isinstance(ref, LeverReference)
    np.testing.assert_allclose(ref.t_s, t_s, rtol=RTOL_FORMAT, atol=0)
    np.testing.assert_allclose(ref.p_ref_bar, p_ref_bar, rtol=RTOL_FORMAT, atol=0)
    assert ref.metadata == {
        "track": "Mugello",
        "lap": "7",
        "rider": "R. Test",
        "date": "2024-05-31",
    }
    assert ref.measured is not None
    assert set(ref.measured) == {"t_s", "p_bar", "x_mm", "i_a"}
    for name in ("t_s", "p_bar", "x_mm", "i_a"):
        np.testing.assert_allclose(ref.measured[name], measured[name], rtol=RTOL_FORMAT)
    assert np.isnan(ref.measured["i_a"][-1])
    assert not ref.salvaged
    assert ref.source == "lap7.mcap"
    assert len(ref) == 2000
    assert ref.rate_hz == pytest.approx(200.0, rel=1e-9)
    assert ref.duration_s == pytest.approx(1999 / 200.0, rel=1e-11)


def test_mcap_file_contract_with_real_reader(tmp_path: Path) -> None:
    t_s, p_ref_bar = _samples()
    path = tmp_path / "lap.mcap"
    write_lever_mcap(path, t_s, p_ref_bar, metadata={"track": "Misano"})

    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        messages = list(reader.iter_messages(topics=["/bbw/lever"]))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}

    assert summary is not None
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    (channel,) = summary.channels.values()
    assert channel.topic == "/bbw/lever"
    assert channel.message_encoding == "json"
    schema = summary.schemas[channel.schema_id]
    assert schema.name == "bbw.LeverReference"
    assert schema.encoding == "jsonschema"
    document = json.loads(schema.data)
    assert document["type"] == "object"
    # distance_m is the optional field added with issue 13 (a compatible extension)
    assert set(document["properties"]) == {"t_s", "p_ref_bar", "distance_m"}
    assert document["required"] == ["t_s", "p_ref_bar"]
    for prop in document["properties"].values():
        assert prop["type"] == "number"
        assert "[" in prop["description"]  # the unit
    assert len(messages) == len(t_s)
    log_times = [message.log_time for _, _, message in messages]
    assert log_times == np.round(t_s * 1e9).astype(np.int64).tolist()
    first = json.loads(messages[1][2].data)
    assert set(first) == {"t_s", "p_ref_bar"}
    assert metadata == {"bbw.lap": {"track": "Misano"}}
    # The whole-file pass validates chunk CRCs and the data-section CRC.
    with open(path, "rb") as stream:
        assert len(list(NonSeekingReader(stream, validate_crcs=True).iter_messages())) == 2000


def test_csv_round_trip_and_extra_columns(tmp_path: Path) -> None:
    t_s, p_ref_bar = _samples()
    path = tmp_path / "lap.csv"
    write_lever_csv(path, t_s, p_ref_bar)
    assert path.read_text().splitlines()[0] == "t_s,p_ref_bar"

    ref = read_lever(path)
    np.testing.assert_allclose(ref.t_s, t_s, rtol=RTOL_FORMAT, atol=0)
    np.testing.assert_allclose(ref.p_ref_bar, p_ref_bar, rtol=RTOL_FORMAT, atol=0)
    assert ref.metadata == {}
    assert ref.measured is None

    extra = tmp_path / "extra.csv"
    extra.write_text("t_s,p_ref_bar,gear\n" + "".join(f"{k / 100},{k / 4},3\n" for k in range(101)))
    np.testing.assert_array_equal(read_lever(extra).p_ref_bar, np.arange(101) / 4)


def test_format_is_told_by_content_not_extension(tmp_path: Path) -> None:
    t_s, p_ref_bar = _samples(400)
    mcap_named_csv = tmp_path / "lap.csv"
    write_lever_mcap(mcap_named_csv, t_s, p_ref_bar)
    assert len(read_lever(mcap_named_csv)) == 400
    csv_named_txt = tmp_path / "lap.txt"
    write_lever_csv(csv_named_txt, t_s, p_ref_bar)
    assert len(read_lever(csv_named_txt)) == 400


def test_reference_arrays_are_read_only(lap_mcap: tuple[Path, np.ndarray, np.ndarray]) -> None:
    ref = read_lever(lap_mcap[0])
    with pytest.raises(ValueError):
        ref.p_ref_bar[0] = 1.0


# --- truncated and corrupt MCAP -------------------------------------------------------


def test_mcap_cut_in_half_reports_count_and_offset(
    lap_mcap: tuple[Path, np.ndarray, np.ndarray], tmp_path: Path
) -> None:
    path, t_s, p_ref_bar = lap_mcap
    raw = path.read_bytes()
    half = tmp_path / "half.mcap"
    half.write_bytes(raw[: len(raw) // 2])

    with pytest.raises(TruncatedFileError) as caught:
        read_lever(half)
    error = caught.value
    assert 0 < error.messages_read < len(t_s)
    assert 8 < error.byte_offset < len(raw) // 2
    assert raw[error.byte_offset] in {int(op) for op in Opcode}  # a record starts there
    text = str(error)
    assert text.startswith("half.mcap: ")
    assert "truncated" in text
    assert f"byte {error.byte_offset}" in text
    assert f"after {error.messages_read} /bbw/lever messages" in text
    assert "\n" not in text

    ref = read_lever(half, salvage=True)
    assert ref.salvaged
    assert len(ref) == error.messages_read
    n = len(ref)
    np.testing.assert_allclose(ref.t_s, t_s[:n], rtol=RTOL_FORMAT, atol=0)
    np.testing.assert_allclose(ref.p_ref_bar, p_ref_bar[:n], rtol=RTOL_FORMAT, atol=0)


def test_salvage_recovers_the_whole_messages_of_a_cut_chunk(tmp_path: Path) -> None:
    # One 1 MiB chunk holds everything: without in-chunk recovery nothing would survive.
    t_s, p_ref_bar = _samples(12000, rate_hz=1000.0)
    path = _raw_mcap(tmp_path / "logger.mcap", _rows(t_s, p_ref_bar))
    with open(path, "rb") as stream:
        (chunk,) = make_reader(stream).get_summary().chunk_indexes
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: chunk.chunk_start_offset + chunk.chunk_length * 7 // 10])

    with pytest.raises(TruncatedFileError, match="file ends inside a Chunk record") as caught:
        read_lever(cut)
    assert caught.value.byte_offset == chunk.chunk_start_offset
    assert 1000 < caught.value.messages_read < len(t_s)  # zstd blocks of 128 KiB survive

    ref = read_lever(cut, salvage=True)
    n = len(ref)
    assert n == caught.value.messages_read
    np.testing.assert_array_equal(ref.t_s, t_s[:n])  # json.dumps writes repr: exact
    np.testing.assert_array_equal(ref.p_ref_bar, p_ref_bar[:n])


def _chunk_offsets(path: Path) -> list[tuple[int, int]]:
    """(start offset, last log time) of every chunk."""
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    return [(c.chunk_start_offset, c.message_end_time) for c in summary.chunk_indexes]


def test_corrupt_chunk_is_reported_and_salvage_stops_before_it(
    lap_mcap: tuple[Path, np.ndarray, np.ndarray], tmp_path: Path
) -> None:
    path, t_s, _ = lap_mcap
    chunks = _chunk_offsets(path)
    assert len(chunks) >= 3
    second_start, _ = chunks[1]
    first_end_ns = chunks[0][1]
    corrupt = bytearray(path.read_bytes())
    for k in range(200, 216):  # inside the compressed records of the second chunk
        corrupt[second_start + k] ^= 0x5A
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(corrupt))

    with pytest.raises(TruncatedFileError) as caught:
        read_lever(bad)
    expected = int(np.count_nonzero(np.round(t_s * 1e9) <= first_end_ns))
    assert caught.value.byte_offset == second_start
    assert caught.value.messages_read == expected
    assert "corrupt Chunk record" in str(caught.value)

    ref = read_lever(bad, salvage=True)
    assert ref.salvaged
    assert len(ref) == expected


def test_data_section_crc_catches_corruption_outside_chunks(
    lap_mcap: tuple[Path, np.ndarray, np.ndarray], tmp_path: Path
) -> None:
    path, t_s, _ = lap_mcap
    with open(path, "rb") as stream:
        chunk = make_reader(stream).get_summary().chunk_indexes[0]
    (index_offset,) = chunk.message_index_offsets.values()
    corrupt = bytearray(path.read_bytes())
    corrupt[index_offset + 9 + 2 + 4 + 3] ^= 0xFF  # a timestamp of a MessageIndex entry
    bad = tmp_path / "index.mcap"
    bad.write_bytes(bytes(corrupt))

    with pytest.raises(TruncatedFileError, match="crc validation failed in DataEnd"):
        read_lever(bad)
    ref = read_lever(bad, salvage=True)  # every message is intact
    assert len(ref) == len(t_s)
    assert ref.salvaged


def test_no_raw_exception_escapes_from_any_cut_or_flip(
    lap_mcap: tuple[Path, np.ndarray, np.ndarray], tmp_path: Path
) -> None:
    raw = lap_mcap[0].read_bytes()
    rng = np.random.default_rng(2024)
    bad = tmp_path / "bad.mcap"
    cuts = [bytes(raw[:n]) for n in rng.integers(1, len(raw), 40)]
    flips = []
    for offset in rng.integers(8, len(raw) - 8, 40):
        damaged = bytearray(raw)
        damaged[offset] ^= 0xFF
        flips.append(bytes(damaged))
    for content in cuts + flips:
        bad.write_bytes(content)
        for salvage in (False, True):
            try:
                ref = read_lever(bad, salvage=salvage)
            except LeverFileError:
                continue
            assert len(ref) >= 2


def _chunk_data_offset(raw: bytes, chunk_start: int) -> int:
    """Offset of a Chunk record's compressed data: after its fixed fields and its name."""
    (name_length,) = struct.unpack_from("<I", raw, chunk_start + 9 + 8 + 8 + 8 + 4)
    return chunk_start + 9 + 8 + 8 + 8 + 4 + 4 + name_length + 8


@pytest.mark.parametrize(
    ("field", "expected"),
    [("zstd_content_size", "corrupt Chunk record (zstd data"),
     ("uncompressed_size", "uncompressed size 1099511627776 bytes is over the limit")],
)
def test_a_chunk_declaring_a_terabyte_is_corrupt_not_allocated(
    lap_mcap: tuple[Path, np.ndarray, np.ndarray], tmp_path: Path, field: str, expected: str
) -> None:
    # Found by tests/sessions/test_fuzz_lap_loader.py: the mcap library's one-shot zstd
    # decompression allocated the size a damaged header declared (MemoryError).
    path, _, _ = lap_mcap
    raw = bytearray(path.read_bytes())
    start, _ = _chunk_offsets(path)[1]
    huge = (1 << 40).to_bytes(8, "little")
    if field == "zstd_content_size":  # frame header: single segment, 8-byte content size
        frame = _chunk_data_offset(bytes(raw), start)
        raw[frame + 4 : frame + 13] = b"\xe0" + huge
    else:
        raw[start + 9 + 8 + 8 : start + 9 + 8 + 8 + 8] = huge
    bad = tmp_path / "huge.mcap"
    bad.write_bytes(bytes(raw))

    with pytest.raises(TruncatedFileError, match=re.escape(expected)) as caught:
        read_lever(bad)
    assert caught.value.byte_offset == start
    assert read_lever(bad, salvage=True).salvaged  # the first chunk is intact


def test_the_chunks_of_a_file_decompress_to_a_bounded_total(
    lap_mcap: tuple[Path, np.ndarray, np.ndarray], monkeypatch: pytest.MonkeyPatch
) -> None:
    # A small file of highly compressible chunks must not expand into gigabytes: here
    # the budget is lowered to 1.5 chunks of 64 KiB, so the second chunk is refused.
    path, _, _ = lap_mcap
    monkeypatch.setattr(mcap_scan, "MAX_DECOMPRESSED_BYTES", 96 * 1024)
    with pytest.raises(TruncatedFileError, match="decompresses to over 98304 bytes") as caught:
        read_lever(path)
    assert caught.value.byte_offset == _chunk_offsets(path)[1][0]


def test_corrupt_lz4_chunk_is_reported(tmp_path: Path) -> None:
    # lz4 raises RuntimeError on bad data; found by the fuzz test.
    t_s, p_ref_bar = _samples(400)
    path = tmp_path / "lz4.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=4096, compression=CompressionType.LZ4)
        writer.start()
        schema_id = writer.register_schema("bbw.LeverReference", "jsonschema", b"{}")
        channel_id = writer.register_channel("/bbw/lever", "json", schema_id)
        for k, data in enumerate(_rows(t_s, p_ref_bar)):
            writer.add_message(channel_id, log_time=k * 5_000_000, data=data, publish_time=0)
        writer.finish()
    assert len(read_lever(path)) == len(t_s)
    raw = bytearray(path.read_bytes())
    start, _ = _chunk_offsets(path)[0]
    frame = _chunk_data_offset(bytes(raw), start)
    raw[frame : frame + 4] = b"\x00" * 4  # no lz4 frame magic
    path.write_bytes(bytes(raw))
    with pytest.raises(TruncatedFileError, match=r"corrupt Chunk record \(lz4 data"):
        read_lever(path)


# --- bad content ----------------------------------------------------------------------


def _message_of(error: pytest.ExceptionInfo[LeverFileError]) -> str:
    return str(error.value)


def test_missing_lever_topic(tmp_path: Path) -> None:
    t_s, p_ref_bar = _samples(200)
    path = _raw_mcap(tmp_path / "other.mcap", _rows(t_s, p_ref_bar), topic="/bbw/throttle")
    with pytest.raises(LeverFileError, match=r"no /bbw/lever channel.*/bbw/throttle") as caught:
        read_lever(path)
    assert not isinstance(caught.value, TruncatedFileError)
    assert _message_of(caught).startswith("other.mcap: ")


@pytest.mark.parametrize("suffix", [".mcap", ".csv"])
def test_nan_sample(tmp_path: Path, suffix: str) -> None:
    t_s, p_ref_bar = _samples(200)
    p_ref_bar[17] = np.nan
    path = tmp_path / f"nan{suffix}"
    if suffix == ".mcap":
        _raw_mcap(path, _rows(t_s, p_ref_bar))  # json.dumps writes the NaN literal
    else:
        path.write_text(_csv_text(t_s, p_ref_bar))
    with pytest.raises(LeverFileError, match=r"p_ref_bar\[17\]=nan is not finite"):
        read_lever(path)


def test_time_going_backwards(tmp_path: Path) -> None:
    t_s, p_ref_bar = _samples(200)
    t_s[[50, 51]] = t_s[[51, 50]]
    path = _raw_mcap(tmp_path / "back.mcap", _rows(t_s, p_ref_bar))
    with pytest.raises(LeverFileError, match="time does not increase at sample 51"):
        read_lever(path)


def test_repeated_time_is_not_increasing(tmp_path: Path) -> None:
    path = tmp_path / "repeat.csv"
    t_s = np.arange(200) / 100.0
    t_s[2] = t_s[1]
    path.write_text(_csv_text(t_s, np.ones(200)))
    with pytest.raises(LeverFileError, match="time does not increase at sample 2"):
        read_lever(path)


def test_10_hz_file_is_too_slow(tmp_path: Path) -> None:
    t_s, p_ref_bar = _samples(100, rate_hz=10.0)
    path = _raw_mcap(tmp_path / "slow.mcap", _rows(t_s, p_ref_bar))
    with pytest.raises(LeverFileError, match="median sample rate 10 Hz is below 50 Hz"):
        read_lever(path)


def test_50_hz_is_accepted(tmp_path: Path) -> None:
    t_s, p_ref_bar = _samples(500, rate_hz=50.0)
    path = tmp_path / "fifty.csv"
    write_lever_csv(path, t_s, p_ref_bar)
    assert read_lever(path).rate_hz == pytest.approx(50.0, rel=1e-9)


@pytest.mark.parametrize("name", ["empty.mcap", "empty.csv"])
def test_empty_file(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    path.write_bytes(b"")
    with pytest.raises(LeverFileError, match=f"^{name}: file is empty$"):
        read_lever(path)


@pytest.mark.parametrize(
    "header",
    ["time,pressure", "p_ref_bar,t_s", "t_s", "t_s;p_ref_bar", "", "t [s],p_ref [bar]"],
)
def test_csv_with_wrong_header(tmp_path: Path, header: str) -> None:
    path = tmp_path / "wrong.csv"
    path.write_text(f"{header}\n0.0,0.0\n0.01,1.0\n")
    with pytest.raises(LeverFileError, match="must start with 't_s,p_ref_bar'"):
        read_lever(path)


@pytest.mark.parametrize("suffix", [".mcap", ".csv"])
@pytest.mark.parametrize("p_bad_bar", [-0.25, 500.0])
def test_pressure_outside_the_physical_range(
    tmp_path: Path, suffix: str, p_bad_bar: float
) -> None:
    """A lever request below 0 bar or above the highest the supervisor can be set to
    accept (``supervisor.max_reference_bar`` <= 200 bar) is refused, naming the sample,
    its time and the range (issue 13: a 500 bar sample was accepted)."""
    t_s, p_ref_bar = _samples(400)
    p_ref_bar[120] = p_bad_bar
    path = tmp_path / f"bad{suffix}"
    if suffix == ".mcap":
        _raw_mcap(path, _rows(t_s, p_ref_bar))
    else:
        path.write_text(_csv_text(t_s, p_ref_bar))
    expected = (
        rf"p_ref_bar\[120\]={p_bad_bar!r} bar at t_s=0.6 s is outside the physical range"
        rf" \[0, {P_REF_MAX_BAR:g}\] bar"
    )
    with pytest.raises(LeverFileError, match=expected):
        read_lever(path)


def test_a_lap_longer_than_the_limit_is_refused_while_read(tmp_path: Path) -> None:
    """Issue 14 finding 4: a 4.7 MB CSV of 8000 s at 50 Hz was accepted. The default
    limit is an hour (``BBW_MAX_LAP_S``); the caller may pass its own, and the refusal
    names the first sample past it and its time."""
    t_s = np.arange(8000 * 50) / 50.0
    csv = tmp_path / "long.csv"
    write_lever_csv(csv, t_s, np.ones_like(t_s))
    assert csv.stat().st_size > 3_000_000  # megabytes, as in the finding
    with pytest.raises(LeverFileError, match=r"lap lasts over 3600 s .*sample 180001 is at"
                                             r" t_s=3600.02 s"):
        read_lever(csv)
    mcap = tmp_path / "long.mcap"
    write_lever_mcap(mcap, t_s[:6000], np.ones(6000))  # 120 s
    assert read_lever(mcap, max_lap_s=120.0).duration_s == pytest.approx(119.98)
    with pytest.raises(LeverFileError, match=r"lap lasts over 100 s .*sample 5001 is at"
                                             r" t_s=100.02 s"):
        read_lever(mcap, max_lap_s=100.0)


def test_a_lap_shorter_than_a_second_is_refused(tmp_path: Path) -> None:
    """Issue 13: a 3-sample, 0.02 s CSV was accepted as a lap."""
    path = tmp_path / "short.csv"
    path.write_text(_csv_text(np.arange(60) / 100.0, np.ones(60)))
    with pytest.raises(LeverFileError, match="lasts 0.59 s; a lap needs at least 1 s"):
        read_lever(path)
    path.write_text("t_s,p_ref_bar\n0,1\n0.01,1\n0.02,1\n")
    with pytest.raises(LeverFileError, match="has 3 samples; a lap needs at least 50"):
        read_lever(path)


def test_distance_is_read_from_mcap_and_csv(tmp_path: Path) -> None:
    """The optional ``distance_m`` of issue 13: written and read back in both formats,
    and checked (non-decreasing, in every sample or none)."""
    t_s, p_ref_bar = _samples(4000)
    distance_m = 42.0 * t_s + 3.0
    for path in (tmp_path / "d.mcap", tmp_path / "d.csv"):
        writer = write_lever_mcap if path.suffix == ".mcap" else write_lever_csv
        writer(path, t_s, p_ref_bar, distance_m=distance_m)
        ref = read_lever(path)
        assert ref.distance_m is not None
        np.testing.assert_allclose(ref.distance_m, distance_m, rtol=RTOL_FORMAT, atol=0)
    write_lever_mcap(tmp_path / "none.mcap", t_s, p_ref_bar)
    assert read_lever(tmp_path / "none.mcap").distance_m is None
    rows = [json.dumps({"t_s": t, "p_ref_bar": 1.0, "distance_m": 5.0 - t}).encode()
            for t in t_s[:400].tolist()]
    with pytest.raises(LeverFileError, match="distance_m decreases at sample 1"):
        read_lever(_raw_mcap(tmp_path / "back.mcap", rows))
    rows = [json.dumps({"t_s": t, "p_ref_bar": 1.0, "distance_m": t}).encode()
            for t in t_s[:400].tolist()]
    rows[300] = json.dumps({"t_s": float(t_s[300]), "p_ref_bar": 1.0}).encode()
    with pytest.raises(LeverFileError, match="message 300: distance_m is missing"):
        read_lever(_raw_mcap(tmp_path / "gap.mcap", rows))


def test_single_sample(tmp_path: Path) -> None:
    path = tmp_path / "one.csv"
    path.write_text("t_s,p_ref_bar\n0.0,1.0\n")
    with pytest.raises(LeverFileError, match="has 1 samples; a lap needs at least 50"):
        read_lever(path)


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (b"{not json", "message 3 is not JSON"),
        (b'{"t_s": 0.015}', "message 3: p_ref_bar is missing, not a number"),
        (b'{"t_s": 0.015, "p_ref_bar": "high"}',
         "message 3: p_ref_bar is a string or a boolean, not a number"),
        (b'{"t_s": true, "p_ref_bar": 1.0}', "message 3: t_s is a string or a boolean"),
        (b'{"t_s": null, "p_ref_bar": 1.0}', "message 3: t_s is null, not a number"),
        (b"[0.015, 1.0]", "message 3 is not a JSON object"),
        (b'{"t_s": 0.015, "p_ref_bar": 1.0, "bad": "\xff"}', "message 3 is not JSON"),
        # refused before decoding: nested values never become Python objects
        (b"[" * 100_000 + b"]" * 100_000, "message 3 is not a JSON object"),
        (b'{"t_s": 0.015, "p_ref_bar": {"a": 1}}', "message 3 is not a flat JSON object"),
        (b'{"t\\u005fs": 0.015, "p_ref_bar": [1]}', "message 3 is not a flat JSON object"),
    ],
)
def test_malformed_lever_message(tmp_path: Path, data: bytes, expected: str) -> None:
    t_s, p_ref_bar = _samples(400)
    rows = _rows(t_s, p_ref_bar)
    rows[3] = data
    path = _raw_mcap(tmp_path / "malformed.mcap", rows)
    with pytest.raises(LeverFileError, match=expected):
        read_lever(path)


def test_non_json_encoding(tmp_path: Path) -> None:
    path = _raw_mcap(tmp_path / "cdr.mcap", [b"\x00\x01"] * 10, encoding="cdr")
    with pytest.raises(LeverFileError, match="message encoding 'cdr'; expected 'json'"):
        read_lever(path)


def test_mcap_name_without_magic_and_binary_csv(tmp_path: Path) -> None:
    fake = tmp_path / "fake.mcap"
    fake.write_text("t_s,p_ref_bar\n0,0\n0.01,1\n")
    with pytest.raises(LeverFileError, match="is not an MCAP file"):
        read_lever(fake)
    binary = tmp_path / "binary.dat"
    binary.write_bytes(b"\xff\xfe\x00garbage" * 10)
    with pytest.raises(LeverFileError, match="neither MCAP .* nor UTF-8 CSV"):
        read_lever(binary)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(LeverFileError, match="^absent.csv: cannot be read"):
        read_lever(tmp_path / "absent.csv")


def test_csv_with_a_bad_line_and_salvage(tmp_path: Path) -> None:
    path = tmp_path / "cut.csv"
    t_s = np.arange(150) / 100.0
    path.write_text(_csv_text(t_s, t_s) + "1.5")
    with pytest.raises(LeverFileError, match=r"line 152 \('1.5'\) is not t_s,p_ref_bar numbers"):
        read_lever(path)
    ref = read_lever(path, salvage=True)
    assert ref.salvaged
    np.testing.assert_array_equal(ref.p_ref_bar, t_s)


def test_salvage_of_an_intact_file_is_not_salvaged(
    lap_mcap: tuple[Path, np.ndarray, np.ndarray],
) -> None:
    assert not read_lever(lap_mcap[0], salvage=True).salvaged


# --- writers --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("t_s", "p_ref_bar", "expected"),
    [
        (np.arange(100) / 10.0, np.ones(100), "below 50 Hz"),
        (np.arange(200) / 100.0, -np.ones(200), "outside the physical range"),
        (np.arange(200) / 100.0, np.ones(199), "same length"),
        (np.arange(200) / 100.0 - 0.5, np.ones(200), "cannot be an MCAP time"),
        (np.arange(60) / 100.0, np.ones(60), "a lap needs at least 1 s"),
    ],
)
def test_writers_refuse_invalid_samples(
    tmp_path: Path, t_s: np.ndarray, p_ref_bar: np.ndarray, expected: str
) -> None:
    path = tmp_path / "refused.mcap"
    with pytest.raises(LeverFileError, match=expected):
        write_lever_mcap(path, t_s, p_ref_bar)
    assert not path.exists()
    if expected != "cannot be an MCAP time":  # CSV can hold negative times
        with pytest.raises(LeverFileError, match=expected):
            write_lever_csv(tmp_path / "refused.csv", t_s, p_ref_bar)


def test_measured_needs_time(tmp_path: Path) -> None:
    t_s, p_ref_bar = _samples(400)
    with pytest.raises(LeverFileError, match="measured telemetry needs a t_s column"):
        write_lever_mcap(tmp_path / "m.mcap", t_s, p_ref_bar, measured={"p_bar": p_ref_bar})


# --- resampling -----------------------------------------------------------------------


def test_resample_to_the_controller_rate(tmp_path: Path) -> None:
    path = tmp_path / "ramp.csv"
    t_s = np.arange(0.0, 2.0001, 0.01)  # 100 Hz, 0..2 s
    write_lever_csv(path, t_s, 5.0 * t_s)  # a 5 bar/s ramp
    grid_s, p_bar = resample(read_lever(path), 1000.0)
    assert grid_s[0] == 0.0
    assert len(grid_s) == 2001  # 0 .. 2 s at 1 ms, the last sample included
    np.testing.assert_allclose(np.diff(grid_s), 1e-3, rtol=1e-9)
    np.testing.assert_allclose(p_bar, 5.0 * grid_s, rtol=1e-9, atol=1e-9)  # linear is exact


def test_resample_holds_the_first_value_before_the_first_sample() -> None:
    t_s = 0.5 + np.arange(101) / 100.0
    ref = LeverReference(t_s=t_s, p_ref_bar=3.0 + t_s - 0.5)
    grid_s, p_bar = resample(ref, 100.0)
    np.testing.assert_allclose(grid_s, np.arange(151) / 100.0)
    assert p_bar[0] == 3.0
    assert p_bar[-1] == pytest.approx(4.0)


@pytest.mark.parametrize("rate_hz", [0.0, -200.0, float("nan"), float("inf")])
def test_resample_rejects_bad_rates(rate_hz: float) -> None:
    ref = LeverReference(t_s=np.arange(101) / 100.0, p_ref_bar=np.ones(101))
    with pytest.raises(ValueError, match="rate_hz"):
        resample(ref, rate_hz)


# --- public surface -------------------------------------------------------------------


def test_exception_tree() -> None:
    assert issubclass(TruncatedFileError, LeverFileError)
    assert issubclass(LeverFileError, SessionsError)
    assert issubclass(LeverFileError, ValueError)
    assert issubclass(TelemetryFileError, SessionsError)
    error = TruncatedFileError("/x/lap.mcap", "file ends", messages_read=3, byte_offset=99)
    assert (error.path.name, error.messages_read, error.byte_offset) == ("lap.mcap", 3, 99)


def test_exported_members() -> None:
    for name in lever_module.__all__:
        assert hasattr(lever_module, name), name
    assert {"read_lever", "write_lever_mcap", "write_lever_csv", "resample"} <= set(
        lever_module.__all__
    )


def test_direct_construction_is_validated_and_copies() -> None:
    t_s = np.arange(101) / 100.0
    ref = LeverReference(t_s=t_s, p_ref_bar=np.ones(101))
    t_s[0] = 5.0  # the caller's array stays theirs, and writable
    assert ref.t_s[0] == 0.0
    p_ref_bar = np.ones(101)
    p_ref_bar[1] = -1.0
    with pytest.raises(ValueError, match=r"lever reference: p_ref_bar\[1\]=-1.0 bar at t_s=0.01 s"):
        LeverReference(t_s=np.arange(101) / 100.0, p_ref_bar=p_ref_bar)
