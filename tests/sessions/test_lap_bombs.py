"""Decompression bombs (issue 14, finding 1): small lap files that expand into millions of
messages are refused within 2 s, with the reading process under 300 MB above its idle
level, measured in a child process (its peak resident set, ``VmHWM``, against its RSS
once warm).

The family is built here, record by record as the MCAP specification lays them out:
8 zstd chunks of 64 MiB each (the most a chunk may declare) of a repeated
``{"t_s":0,"p_ref_bar":0}`` (the 46 KB upload that took 178 s and 4.45 GB), of messages
``[{},{},...]`` (the 11.6 KB file that reached 3.6 GB), of nested arrays, and of a
repeated valid message on a topic the reader does not decode.
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import zlib
from pathlib import Path
from typing import Any

import pytest
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, McapRecord, Schema

from bbw.sessions.io.mcap_scan import MAX_CHUNK_BYTES, MCAP_MAGIC

#: Issue 14's bounds for one bomb: the time to the refusal and the memory above idle.
DEADLINE_S = 2.0
MEMORY_MB = 300.0
_CHUNKS = 8


def _record(record: McapRecord) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    data: bytes = builder.end()
    return data


def _message(payload: bytes, channel_id: int = 1) -> bytes:
    body = struct.pack("<HIQQ", channel_id, 0, 0, 0) + payload
    return struct.pack("<BQ", Opcode.MESSAGE, len(body)) + body


def _bomb(path: Path, payload: bytes, *, topic: str = "/bbw/lever") -> int:
    """A file of :data:`_CHUNKS` chunks, each ``payload`` messages up to 64 MiB; returns
    the bytes it decompresses to."""
    message = _message(payload)
    data = message * (MAX_CHUNK_BYTES // len(message))
    compressed = zstandard.ZstdCompressor(level=19).compress(data)
    chunk = _record(Chunk(message_start_time=0, message_end_time=0,
                          uncompressed_size=len(data), uncompressed_crc=zlib.crc32(data),
                          compression="zstd", data=compressed))
    head = MCAP_MAGIC + _record(Header(profile="", library="bomb"))
    head += _record(Schema(id=1, name="bbw.LeverReference", encoding="jsonschema", data=b"{}"))
    head += _record(Channel(id=1, schema_id=1, topic=topic, message_encoding="json",
                            metadata={}))
    body = head + chunk * _CHUNKS
    tail = _record(DataEnd(data_section_crc=0))
    tail += _record(Footer(summary_start=0, summary_offset_start=0, summary_crc=0))
    path.write_bytes(body + tail + MCAP_MAGIC)
    return len(data) * _CHUNKS


_CHILD = """
import json, resource, sys, time
from pathlib import Path
from typing import Any
from bbw.sessions.errors import LeverFileError
from bbw.sessions.io.lever import read_lever, write_lever_mcap
import numpy as np

def rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20

warm = Path(sys.argv[2])
t = np.arange(2000) / 200.0
write_lever_mcap(warm, t, np.ones_like(t))
read_lever(warm)  # the compiled decoders loaded, the numpy buffers in use
idle_mb = rss_mb()
t0 = time.perf_counter()
try:
    read_lever(sys.argv[1])
    outcome = "accepted"
except LeverFileError as exc:
    outcome = str(exc)
elapsed_s = time.perf_counter() - t0
# the peak of this process's own memory (VmHWM; ru_maxrss would keep the parent's peak
# across the exec of this interpreter)
with open("/proc/self/status") as f:
    peak_mb = next(int(l.split()[1]) for l in f if l.startswith("VmHWM")) / 1024
print(json.dumps({"outcome": outcome, "elapsed_s": elapsed_s, "idle_mb": idle_mb,
                  "peak_mb": peak_mb}))
"""


def _read_in_child(path: Path, tmp_path: Path) -> dict[str, Any]:
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(path), str(tmp_path / "warm.mcap")],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    report: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return report


@pytest.mark.parametrize(
    ("name", "payload", "topic", "expected"),
    [
        ("repeated", b'{"t_s":0,"p_ref_bar":0}', "/bbw/lever", "a decompression bomb"),
        ("empty-objects", b"[" + b"{}," * 200_000 + b"{}]", "/bbw/lever",
         "message 0 is not a JSON object"),
        ("nested-arrays", b"[" * 100_000 + b"]" * 100_000, "/bbw/lever",
         "message 0 is not a JSON object"),
        ("nested-in-object", b'{"t_s":' + b"[" * 100_000 + b"]" * 100_000 + b"}",
         "/bbw/lever", "message 0 is not a flat JSON object"),
        ("other-topic", b'{"t_s":0,"p_ref_bar":0}', "/camera", "a decompression bomb"),
    ],
)
def test_bombs_are_refused_fast_in_bounded_memory(
    tmp_path: Path, name: str, payload: bytes, topic: str, expected: str
) -> None:
    path = tmp_path / f"{name}.mcap"
    decompressed_bytes = _bomb(path, payload, topic=topic)
    assert path.stat().st_size < 200_000  # a small upload...
    assert decompressed_bytes > 500 * 2**20  # ...of over 500 MiB of messages
    report = _read_in_child(path, tmp_path)
    assert expected in str(report["outcome"]), report
    assert float(report["elapsed_s"]) < DEADLINE_S, report
    above_mb = float(report["peak_mb"]) - float(report["idle_mb"])
    assert above_mb < MEMORY_MB, report
