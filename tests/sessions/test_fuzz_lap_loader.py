"""Property-based fuzz of the lap loader: mutated lever files never escape its contract.

Valid files are made first: MCAP from our own writer (zstd chunks with CRCs, ``bbw.lap``
metadata, measured ``/bbw/telemetry``), the same content from the plain mcap writer with
lz4 chunks and without chunks or CRCs (so that mutations reach the JSON messages), and
CSV from our writer and by hand (BOM, CRLF, an extra column). Hypothesis then mutates
their bytes: bit flips, overwrites, big integers written over record lengths, Chunk
sizes and zstd frame content sizes, truncation, insertion and deletion of byte runs,
splices of two files, duplicated byte ranges and records, appended garbage, and
(in the unchunked file) Message records re-framed around odd JSON or deep nesting.

Each mutated file goes to :func:`bbw.sessions.io.lever.read_lever` (``salvage=False`` and
``True``) and to :func:`bbw.server.worker.inspect_lap` (what ``POST /laps`` runs). The
contract (``read_lever``'s docstring):

- a rejection is a :class:`~bbw.sessions.errors.LeverFileError` (or its subclass
  :class:`~bbw.sessions.errors.TruncatedFileError`) whose message is one line naming the
  file; nothing else (``struct.error``, ``KeyError``, ``UnicodeDecodeError``, zstd or
  lz4 errors, ``RecursionError``, ``MemoryError``...) may escape;
- a read gives at least ``MIN_SAMPLES`` finite samples over at least a second, time
  strictly increasing, at least 50 Hz, ``0 <= p_ref_bar <= P_REF_MAX_BAR``; ``salvaged``
  only with ``salvage=True``, and a salvage of a file that reads whole gives the same
  samples;
- no hang: every example has a 2 s deadline (a 10 s alarm stops a real hang);
- bounded memory: the address space is limited to 1 GiB above what the process uses, so
  a length field that makes the loader allocate gigabytes fails as a ``MemoryError``.

Raw exceptions are collected over the whole run and reported together.
"""

from __future__ import annotations

import contextlib
import json
import resource
import signal
import struct
import traceback
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from mcap.opcode import Opcode
from mcap.writer import CompressionType, Writer

import bbw.server.worker
from bbw.sessions.errors import LeverFileError, TruncatedFileError
from bbw.sessions.io.lever import (
    LAP_METADATA_NAME,
    LEVER_SCHEMA_NAME,
    LEVER_TOPIC,
    MIN_DURATION_S,
    MIN_RATE_HZ,
    MIN_SAMPLES,
    P_REF_MAX_BAR,
    LeverReference,
    read_lever,
    write_lever_csv,
    write_lever_mcap,
)
from bbw.sessions.io.mcap_scan import MCAP_MAGIC

#: long-running: `make test-slow` (and CI) runs it, not the quick `make test`
pytestmark = pytest.mark.slow

#: Mutated files per valid file (7 of them): 2800 in all.
EXAMPLES_PER_BASE = 400
#: Fewest mutated files the run must read: enough to call it a fuzz test.
MIN_FILES = 2000
DEADLINE_MS = 2000
HANG_ALARM_S = 10
#: Address space allowed above what the process has mapped when the test starts [bytes].
MEMORY_HEADROOM_BYTES = 1 << 30
_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
#: Frame header descriptor: single segment, 8-byte frame content size.
_ZSTD_HUGE_HEADER = b"\xe0"


def _samples(n: int = 500, rate_hz: float = 200.0) -> tuple[np.ndarray, np.ndarray]:
    """A braking event: 0 bar, a rise to ~12 bar, release."""
    t_s = np.arange(n) / rate_hz
    return t_s, 12.0 * np.sin(np.pi * t_s / t_s[-1]) ** 2


def _plain_mcap(path: Path, t_s: np.ndarray, p_ref_bar: np.ndarray, **options: Any) -> bytes:
    """The same lever topic written by the plain mcap writer with other ``options``."""
    with open(path, "wb") as stream:
        writer = Writer(stream, **options)
        writer.start()
        writer.add_metadata(LAP_METADATA_NAME, {"track": "valle", "lap": "3"})
        schema_id = writer.register_schema(LEVER_SCHEMA_NAME, "jsonschema", b"{}")
        channel_id = writer.register_channel(LEVER_TOPIC, "json", schema_id)
        for t, p in zip(t_s.tolist(), p_ref_bar.tolist(), strict=True):
            data = json.dumps({"t_s": t, "p_ref_bar": p}).encode()
            writer.add_message(channel_id, log_time=round(t * 1e9), data=data,
                               publish_time=round(t * 1e9))
        writer.finish()
    return path.read_bytes()


def _valid_files(folder: Path) -> dict[str, bytes]:
    """Name (with the suffix the file is fuzzed under) -> content of a valid lever file."""
    t_s, p_ref_bar = _samples()
    ours = folder / "ours.mcap"
    measured = {"t_s": t_s, "p_bar": 0.98 * p_ref_bar, "x_mm": 2.0 + 0.1 * p_ref_bar,
                "i_a": np.full_like(t_s, np.nan)}
    write_lever_mcap(ours, t_s, p_ref_bar, metadata={"track": "porto", "rider": "R"},
                     measured=measured)
    csv = folder / "ours.csv"
    write_lever_csv(csv, t_s[:201], p_ref_bar[:201])
    by_hand = "\ufefft_s,p_ref_bar,note\r\n" + "".join(
        f"{t!r},{p!r},x\r\n" for t, p in zip(t_s[:201].tolist(), p_ref_bar[:201].tolist(),
                                            strict=True))
    files = {
        "ours.mcap": ours.read_bytes(),
        "lz4.mcap": _plain_mcap(folder / "lz4.mcap", t_s[:300], p_ref_bar[:300],
                                compression=CompressionType.LZ4, chunk_size=4096),
        "plain.mcap": _plain_mcap(folder / "plain.mcap", t_s[:201], p_ref_bar[:201],
                                  use_chunking=False, enable_crcs=False),
        "plain.bin": _plain_mcap(folder / "plain.bin", t_s[:201], p_ref_bar[:201],
                                 compression=CompressionType.NONE, enable_crcs=False,
                                 chunk_size=2048),
        "ours.csv": csv.read_bytes(),
        "hand.csv": by_hand.encode(),
        "ours.txt": csv.read_bytes(),
    }
    for name, raw in files.items():  # they are valid before they are mutated
        assert len(read_lever(_written(folder / name, raw))) >= MIN_SAMPLES, name
    return files


def _written(path: Path, raw: bytes) -> Path:
    path.write_bytes(raw)
    return path


# --------------------------------------------------------------------------- mutations


def _record_starts(raw: bytes) -> list[int]:
    """Offsets of the top-level MCAP records that fit in ``raw`` (none for CSV)."""
    if not raw.startswith(MCAP_MAGIC):
        return []
    starts, pos = [], len(MCAP_MAGIC)
    while pos + 9 <= len(raw):
        starts.append(pos)
        (length,) = struct.unpack_from("<Q", raw, pos + 1)
        pos += 9 + length
    return starts


def _size_fields(raw: bytes) -> list[int]:
    """Where a record stores a length or size: every record length, Chunk sizes."""
    fields = []
    for start in _record_starts(raw):
        fields.append(start + 1)
        if raw[start] == Opcode.CHUNK:  # start time, end time, then the uncompressed size
            fields.append(start + 9 + 8 + 8)
    return [f for f in fields if f + 8 <= len(raw)]


def _zstd_frames(raw: bytes) -> list[int]:
    """Offsets of what looks like a zstd frame (its magic number)."""
    frames, pos = [], raw.find(_ZSTD_MAGIC)
    while pos >= 0:
        frames.append(pos)
        pos = raw.find(_ZSTD_MAGIC, pos + 1)
    return frames


#: Bytes of a Message record before its data: channel id, sequence, log and publish time.
_MESSAGE_HEADER_BYTES = 2 + 4 + 8 + 8
_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                max_size=4),
    max_leaves=8,
)
#: Message payloads: JSON objects with odd values, deep nesting, any bytes.
_PAYLOADS = st.one_of(
    st.fixed_dictionaries({"t_s": _JSON, "p_ref_bar": _JSON}).map(
        lambda row: json.dumps(row).encode()),
    _JSON.map(lambda value: json.dumps(value).encode()),
    st.integers(1, 100_000).map(lambda depth: b"[" * depth + b"]" * depth),
    st.binary(max_size=64),
)


def _with_payload(raw: bytes, start: int, payload: bytes) -> bytes:
    """``raw`` with the data of the Message record at ``start`` replaced by ``payload``."""
    (length,) = struct.unpack_from("<Q", raw, start + 1)
    header = raw[start + 9 : start + 9 + _MESSAGE_HEADER_BYTES]
    record = struct.pack("<BQ", Opcode.MESSAGE, len(header) + len(payload)) + header + payload
    return raw[:start] + record + raw[start + 9 + length :]


def _mutate(data: st.DataObject, raw: bytes, others: list[bytes]) -> tuple[bytes, list[str]]:
    """``raw`` after 1 to 4 mutations drawn by ``data``; also what was done."""
    out = bytearray(raw)
    done: list[str] = []

    def position(end: int) -> int:
        return data.draw(st.integers(0, max(end, 0)))

    for _ in range(data.draw(st.integers(1, 4))):
        kind = data.draw(st.sampled_from(MUTATIONS))
        n = len(out)
        if kind == "flip" and n:
            k = position(n - 1)
            out[k] ^= 1 << data.draw(st.integers(0, 7))
        elif kind == "overwrite" and n:
            k = position(n - 1)
            out[k:k + 8] = data.draw(st.binary(min_size=1, max_size=8))
        elif kind == "size_field":
            fields = _size_fields(bytes(out))
            if fields:
                k = data.draw(st.sampled_from(fields))
                width = data.draw(st.sampled_from([4, 8]))
                value = data.draw(st.integers(1 << (8 * width - 8), (1 << (8 * width)) - 1))
                out[k:k + width] = value.to_bytes(width, "little")
        elif kind == "zstd_size":
            frames = _zstd_frames(bytes(out))
            if frames:  # a single-segment frame header with an 8-byte content size
                k = data.draw(st.sampled_from(frames)) + len(_ZSTD_MAGIC)
                value = data.draw(st.integers(1 << 24, (1 << 64) - 1))
                out[k:k + 9] = _ZSTD_HUGE_HEADER + value.to_bytes(8, "little")
        elif kind == "truncate":
            del out[position(n):]
        elif kind == "insert":
            k = position(n)
            run = data.draw(st.binary(min_size=1, max_size=64) | st.builds(
                lambda byte, count: bytes([byte]) * count, st.integers(0, 255),
                st.integers(1, 4096)))
            out[k:k] = run
        elif kind == "delete" and n:
            k = position(n - 1)
            del out[k:k + data.draw(st.integers(1, max(n - k, 1)))]
        elif kind == "splice":
            other = data.draw(st.sampled_from(others))
            out = out[:position(n)] + other[position(len(other)):]
        elif kind == "duplicate" and n:
            starts = _record_starts(bytes(out))
            if starts and data.draw(st.booleans()):
                j = data.draw(st.integers(0, len(starts) - 1))
                begin = starts[j]
                end = starts[j + 1] if j + 1 < len(starts) else n
            else:
                begin = position(n - 1)
                end = begin + data.draw(st.integers(1, 4096))
            copy = out[begin:end]
            k = position(n)
            out[k:k] = copy
        elif kind == "message":  # a well-framed record whose JSON is odd (unchunked files)
            starts = [k for k in _record_starts(bytes(out)) if out[k] == Opcode.MESSAGE]
            if starts:
                k = data.draw(st.sampled_from(starts))
                out = bytearray(_with_payload(bytes(out), k, data.draw(_PAYLOADS)))
        elif kind == "append":
            out += data.draw(st.binary(min_size=1, max_size=256))
        done.append(kind)
    return bytes(out), done


MUTATIONS = ("flip", "overwrite", "size_field", "zstd_size", "truncate", "insert", "delete",
             "splice", "duplicate", "message", "append")


# --------------------------------------------------------------------------- contract


@dataclass
class FuzzLog:
    files: int = 0
    read: int = 0
    rejected: int = 0
    escapes: dict[str, str] = field(default_factory=dict)  # where it was raised -> report

    def escaped(self, exc: BaseException, name: str, done: list[str], raw: bytes) -> None:
        frame = traceback.extract_tb(exc.__traceback__)[-1]
        key = f"{type(exc).__name__} at {Path(frame.filename).name}:{frame.lineno}"
        self.escapes.setdefault(
            key, f"{key} ({exc!s:.200}) from {name} after {done}, {len(raw)} bytes"
        )


def _check_reference(ref: LeverReference, *, salvage: bool) -> None:
    """What ``read_lever`` promises of what it returns."""
    assert len(ref) >= MIN_SAMPLES
    assert np.all(np.isfinite(ref.t_s)) and np.all(np.isfinite(ref.p_ref_bar))
    assert np.all(np.diff(ref.t_s) > 0), "time must increase strictly"
    assert ref.rate_hz >= MIN_RATE_HZ * (1 - 1e-6)
    assert np.all(ref.p_ref_bar >= 0) and np.all(ref.p_ref_bar <= P_REF_MAX_BAR)
    assert ref.duration_s >= MIN_DURATION_S
    assert salvage or not ref.salvaged, "only a salvage is salvaged"


def _check_rejection(exc: LeverFileError, path: Path, raw: bytes) -> None:
    """A rejection names the file in one line; a break is inside the file."""
    text = str(exc)
    assert text.startswith(f"{path.name}: ") and "\n" not in text, text
    if isinstance(exc, TruncatedFileError):
        assert 0 <= exc.byte_offset <= len(raw), text
        assert exc.messages_read >= 0, text


def _read(path: Path, raw: bytes, *, salvage: bool) -> LeverReference | None:
    try:
        ref = read_lever(path, salvage=salvage)
    except LeverFileError as exc:
        _check_rejection(exc, path, raw)
        return None
    _check_reference(ref, salvage=salvage)
    return ref


def _check_file(path: Path, raw: bytes) -> bool:
    """Both reads and the upload check agree with the contract; True if it was read."""
    strict = _read(path, raw, salvage=False)
    salvaged = _read(path, raw, salvage=True)
    if strict is not None:  # an intact file: a salvage changes nothing
        assert salvaged is not None and not salvaged.salvaged
        np.testing.assert_array_equal(salvaged.t_s, strict.t_s)
        np.testing.assert_array_equal(salvaged.p_ref_bar, strict.p_ref_bar)
    info = bbw.server.worker.inspect_lap(str(path))
    rejected = isinstance(info, bbw.server.worker.LapRejected)
    assert rejected == (strict is None), info
    if isinstance(info, bbw.server.worker.LapRejected):
        assert info.error and "\n" not in info.error, info
    return strict is not None


# --------------------------------------------------------------------------- guards


@contextlib.contextmanager
def _bounded_memory(headroom_bytes: int) -> Iterator[None]:
    """Limit the address space to what is mapped now plus ``headroom_bytes``."""
    status = Path("/proc/self/status").read_text()
    mapped = int(status.split("VmSize:")[1].split()[0]) * 1024
    old = resource.getrlimit(resource.RLIMIT_AS)
    resource.setrlimit(resource.RLIMIT_AS, (mapped + headroom_bytes, old[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, old)


class _HangError(Exception):
    pass


@contextlib.contextmanager
def _alarm(seconds: int) -> Iterator[None]:
    """Raise :class:`_HangError` if the block runs longer than ``seconds``."""

    def ring(signum: int, frame: Any) -> None:
        raise _HangError(f"still reading after {seconds} s")

    previous = signal.signal(signal.SIGALRM, ring)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


# --------------------------------------------------------------------------- the test


def _fuzz(name: str, raw: bytes, others: list[bytes], folder: Path, log: FuzzLog) -> None:
    path = folder / f"mutated-{name}"

    @settings(max_examples=EXAMPLES_PER_BASE, deadline=DEADLINE_MS, database=None,
              derandomize=True, phases=[Phase.generate],
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(data=st.data())
    def run(data: st.DataObject) -> None:
        mutated, done = _mutate(data, raw, others)
        path.write_bytes(mutated)
        log.files += 1
        try:
            with _alarm(HANG_ALARM_S):
                ok = _check_file(path, mutated)
        except AssertionError:
            raise
        except Exception as exc:  # every other exception is a finding: collect them all
            log.escaped(exc, name, done, mutated)
            return
        log.read += ok
        log.rejected += not ok

    run()


def test_mutated_lever_files_are_read_or_rejected_as_documented(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # inspect_lap would renice this process and start a parent watchdog: a pool's job
    monkeypatch.setattr(bbw.server.worker, "init_worker", lambda: None)
    files = _valid_files(tmp_path)
    log = FuzzLog()
    with _bounded_memory(MEMORY_HEADROOM_BYTES):
        for name, raw in files.items():
            others = [other for other_name, other in files.items() if other_name != name]
            _fuzz(name, raw, others, tmp_path, log)
    print(f"{log.files} mutated files: {log.read} read, {log.rejected} rejected")
    assert not log.escapes, "raw exceptions escaped:\n" + "\n".join(log.escapes.values())
    assert log.files >= MIN_FILES, "too few files to call this a fuzz run"
    assert log.read > 0 and log.rejected > 0, "the mutations must both keep and break files"
