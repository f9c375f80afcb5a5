"""The lever read's fast path (:mod:`bbw.sessions.io.lever_fast`) against the general
path it stands in for: the same reference from every kind of file, the same error
message for every bad sample, and the fast path taken exactly on our writer's layout;
and the Chunk records the scan reads itself against the ``mcap`` package's reading.

The two paths must agree exactly (``np.array_equal``, no tolerance): the fast path
converts each number with the general parser's own conversion, and a chunk it does not
accept is read by the general path itself.
"""

from __future__ import annotations

import io
import json
import struct
from pathlib import Path

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Chunk
from mcap.writer import CompressionType, Writer

from bbw.sessions.circuit import load_track
from bbw.sessions.errors import LeverFileError
from bbw.sessions.io.lap_checks import LapLimits
from bbw.sessions.io.lever import LEVER_TOPIC, LeverReference, _lever_from_mcap, write_lever_mcap
from bbw.sessions.io.lever_fast import LeverChunkState, clean_lever_rows
from bbw.sessions.io.mcap_scan import MCAP_MAGIC, McapStream, _chunk_record
from bbw.sessions.io.telemetry_mcap import FLOAT_FORMAT
from bbw.sessions.lapgen import generate_stint, riders


def _both(path: Path, max_lap_s: float = 3600.0) -> tuple[LeverReference, LeverReference]:
    raw = path.read_bytes()
    limits = LapLimits(max_lap_s=max_lap_s)
    return (_lever_from_mcap(path, raw, salvage=False, limits=limits, fast=True),
            _lever_from_mcap(path, raw, salvage=False, limits=limits, fast=False))


def _assert_same(fast: LeverReference, general: LeverReference) -> None:
    for name in ("t_s", "p_ref_bar"):
        assert np.array_equal(getattr(fast, name), getattr(general, name)), name
    assert (fast.distance_m is None) == (general.distance_m is None)
    if fast.distance_m is not None:
        assert np.array_equal(fast.distance_m, general.distance_m)
    assert fast.metadata == general.metadata
    assert (fast.measured is None) == (general.measured is None)
    for name, column in (general.measured or {}).items():
        assert np.array_equal((fast.measured or {})[name], column, equal_nan=True), name


def _fast_chunks(path: Path) -> list[bool]:
    """For each lever batch of the file, whether the fast path takes it on its own."""
    stream = McapStream(path.read_bytes(), max_messages=10**6)
    taken: list[bool] = []
    state = LeverChunkState(0, 0.0, None, None, LapLimits())
    for batch in stream.batches():
        if batch.channel.topic != LEVER_TOPIC:
            continue
        clean = clean_lever_rows(batch, state)
        taken.append(clean is not None)
        if clean is None:  # what the general path keeps: the payloads' own times
            values, present = np.full((len(batch), 3), np.nan), 2
            values[:, 0] = [json.loads(p)["t_s"] for p in batch.payloads()]
        else:
            values, present = clean
        state = LeverChunkState(state.first + len(batch), values[0, 0] if not state.first
                                else state.t_first_s, float(values[-1, 0]),
                                float(values[-1, 2]) if present == 3 else None, LapLimits())
    return taken


def _compact_mcap(path: Path, payloads: list[bytes], chunk_size: int = 4096) -> Path:
    """Payloads in small chunks through the mcap package's writer (files our writer
    refuses to make), log times 5 ms apart."""
    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        writer.start()
        schema = writer.register_schema("bbw.LeverReference", "jsonschema", b"{}")
        channel = writer.register_channel(LEVER_TOPIC, "json", schema)
        for k, data in enumerate(payloads):
            writer.add_message(channel, log_time=k * 5_000_000, data=data, publish_time=0)
        writer.finish()
    return path


def _our_layout(t_s: np.ndarray, p_bar: np.ndarray, d_m: np.ndarray | None = None,
                ) -> list[bytes]:
    """Payloads as our writer lays them out (its number format)."""
    number = FLOAT_FORMAT.encode()
    if d_m is None:
        return [b'{"t_s":%s,"p_ref_bar":%s}' % (number % t, number % p)
                for t, p in zip(t_s.tolist(), p_bar.tolist(), strict=True)]
    return [b'{"t_s":%s,"p_ref_bar":%s,"distance_m":%s}' % tuple(number % v for v in row)
            for row in zip(t_s.tolist(), p_bar.tolist(), d_m.tolist(), strict=True)]


def test_generated_1khz_and_distance_files_take_the_fast_path_with_the_same_result(
    tmp_path: Path,
) -> None:
    trace = generate_stint(load_track("valle"), laps=1, rider=riders()[0], seed=3)[0]
    generated = tmp_path / "generated.mcap"  # as `bbw laps generate` writes a lap
    write_lever_mcap(generated, trace.t_s, trace.p_ref_bar, metadata=trace.metadata())
    grid_s = np.arange(20_001) / 1000.0
    khz = tmp_path / "khz.mcap"
    write_lever_mcap(khz, grid_s, np.interp(grid_s, trace.t_s, trace.p_ref_bar),
                     distance_m=40.0 * grid_s,
                     measured={"t_s": grid_s[::5], "p_bar": np.sin(grid_s[::5])})
    for path in (generated, khz):
        taken = _fast_chunks(path)
        assert len(taken) > 5 and all(taken), path.name
        fast, general = _both(path)
        _assert_same(fast, general)
    assert len(_both(khz)[0]) == len(grid_s)


def test_foreign_layouts_and_awkward_numbers_fall_back_with_the_same_result(
    tmp_path: Path,
) -> None:
    t_s = np.arange(600) / 200.0
    p_bar = 5.0 + 4.0 * np.sin(t_s)
    foreign = _compact_mcap(tmp_path / "foreign.mcap", [  # spaces, keys reordered, extras
        json.dumps({"p_ref_bar": p, "t_s": t, "note": "x"}).encode()
        for t, p in zip(t_s.tolist(), p_bar.tolist(), strict=True)])
    assert not any(_fast_chunks(foreign))
    # our layout, but numbers the fast conversion leaves to Python in some chunks
    payloads = _our_layout(t_s, p_bar)
    for k, p_text in ((100, b"1e-30"), (250, b"%r" % (0.1 + 0.2)), (400, b"-0.0"),
                      (500, b"12.345678901234567")):  # exponent, 17 digits, -0, 17 digits
        payloads[k] = b'{"t_s":%r,"p_ref_bar":%s}' % (float(t_s[k]), p_text)
    odd = _compact_mcap(tmp_path / "odd.mcap", payloads)
    taken = _fast_chunks(odd)
    # the chunks of the exponent and the 17 digits fall back (-0.0 the fast conversion
    # takes), and the fast path takes the chunks after each again
    assert taken.count(False) == 3 and taken[-1], taken
    for path in (foreign, odd):
        _assert_same(*_both(path))
    assert _both(odd)[0].p_ref_bar[250] == 0.1 + 0.2


def _bad(kind: str, t_s: np.ndarray, p_bar: np.ndarray, d_m: np.ndarray) -> list[bytes]:
    """Our layout with one fault past the first chunks (the checks across chunks)."""
    k = 450
    if kind == "time backwards":
        t_s = t_s.copy()
        t_s[k] = t_s[k - 2]
    elif kind == "pressure out of range":
        p_bar = p_bar.copy()
        p_bar[k] = 900.0
    elif kind == "distance decreases":
        d_m = d_m.copy()
        d_m[k] = d_m[k - 1] - 0.5
    elif kind == "distance stops":
        return _our_layout(t_s[:k], p_bar[:k], d_m[:k]) + _our_layout(t_s[k:], p_bar[k:])
    elif kind == "distance starts":
        return _our_layout(t_s[:k], p_bar[:k]) + _our_layout(t_s[k:], p_bar[k:], d_m[k:])
    return _our_layout(t_s, p_bar, d_m)


@pytest.mark.parametrize(("kind", "named"), [
    ("time backwards", "sample 450"), ("pressure out of range", "p_ref_bar[450]"),
    ("distance decreases", "sample 450"), ("distance stops", "message 450"),
    ("distance starts", "message 418"),  # the first of its chunk without the distance
    ("lap too long", "sample 401"),  # the first after 2 s
])
def test_a_bad_sample_gives_the_general_paths_message(tmp_path: Path, kind: str,
                                                      named: str) -> None:
    t_s = np.arange(600) / 200.0
    p_bar, d_m = 5.0 + 4.0 * np.sin(t_s), 30.0 * t_s
    path = _compact_mcap(tmp_path / "bad.mcap", _bad(kind, t_s, p_bar, d_m))
    raw, limits = path.read_bytes(), LapLimits(max_lap_s=2.0 if kind == "lap too long"
                                                else 3600.0)
    messages = []
    for fast in (True, False):
        with pytest.raises(LeverFileError) as error:
            _lever_from_mcap(path, raw, salvage=False, limits=limits, fast=fast)
        messages.append(str(error.value))
    assert messages[0] == messages[1]
    assert named in messages[0], messages[0]


def test_chunk_records_read_without_a_stream_are_those_of_the_mcap_package(
    tmp_path: Path,
) -> None:
    t_s = np.arange(600) / 200.0
    path = _compact_mcap(tmp_path / "lap.mcap", _our_layout(t_s, 5.0 + 0.0 * t_s))
    raw = path.read_bytes()
    offset, chunks = len(MCAP_MAGIC), 0
    while offset + 9 <= len(raw):
        opcode, length = struct.unpack_from("<BQ", raw, offset)
        end = offset + 9 + length
        if opcode == Opcode.CHUNK:
            chunks += 1
            content = raw[offset + 9 : end]
            assert _chunk_record(raw, offset + 9, end) == Chunk.read(
                ReadDataStream(io.BytesIO(content)))
            # a record cut inside each field: left to Chunk.read (which reads a short body
            # without complaint, or fails on a short field)
            for cut in (0, 8, 31, 35, len(content) - 1):
                assert _chunk_record(content[:cut], 0, cut) is None
            named = bytearray(content)
            named[32:36] = b"\xff\xfe\xfd\xfc"  # the compression's name, not UTF-8
            assert _chunk_record(bytes(named), 0, len(named)) is None
        offset = end
    assert chunks > 3
