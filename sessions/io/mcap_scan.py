"""Robust reading of an MCAP file's records: a single pass that stops where the file is
cut short or corrupt and remembers where (byte offset, messages read), and, for salvage,
recovers the whole records of a chunk cut by the end of the file.

Chunks are decompressed here, not by the mcap library: its one-shot decompression
allocates whatever size a (possibly damaged) zstd frame header or Chunk record declares,
gigabytes for one flipped byte. Here a chunk is decompressed in bounded steps, at most
:data:`MAX_CHUNK_BYTES`, and must give exactly the size its record declares; all chunks
of a file decompress to at most :data:`MAX_DECOMPRESSED_BYTES` (a small file cannot
expand into gigabytes of messages). A zstd or lz4 error, a size or CRC mismatch or a
record running past the chunk's end marks the chunk corrupt (as :class:`ChunkError`) at
the chunk's byte offset.
"""

from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass, field

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, McapRecord, Message, Metadata
from mcap.stream_reader import StreamReader

__all__ = [
    "MAX_CHUNK_BYTES",
    "MAX_DECOMPRESSED_BYTES",
    "MCAP_MAGIC",
    "MCAP_READ_ERRORS",
    "ChunkError",
    "McapScan",
    "chunk_records",
    "scan_mcap",
]

#: The eight bytes every MCAP file starts (and ends) with.
MCAP_MAGIC = b"\x89MCAP0\r\n"

#: What the mcap reader (with zstd, struct and json below it) raises on a damaged file.
MCAP_READ_ERRORS: tuple[type[Exception], ...] = (
    McapError,
    struct.error,
    ValueError,  # also CRCValidationError, UnicodeDecodeError, JSONDecodeError
    KeyError,
    IndexError,
    TypeError,
    OverflowError,
    EOFError,
    zstandard.ZstdError,
)

#: Largest uncompressed Chunk accepted [bytes]. Writers close chunks at about 1 MiB (ours
#: at 64 KiB); a larger size is damage, or a file this reader will not hold in memory.
MAX_CHUNK_BYTES = 64 * 2**20
#: Largest total of the uncompressed chunks of one file [bytes] (a 30-lap race with
#: measured telemetry at 200 Hz is ~200 MB).
MAX_DECOMPRESSED_BYTES = 512 * 2**20
_STEP_BYTES = 2**20  # decompressed per step


class ChunkError(McapError):
    """A Chunk record whose content cannot be read (its message says why)."""


@dataclass
class McapScan:
    """What a linear read of an MCAP file got before it ended or broke."""

    channels: dict[int, Channel] = field(default_factory=dict)
    messages: dict[str, list[Message]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    break_offset: int = -1  # where reading broke; -1 if it reached the end
    break_reason: str = ""

    @property
    def broken(self) -> bool:
        return self.break_offset >= 0

    def add(self, record: McapRecord) -> None:
        if isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Message):
            channel = self.channels.get(record.channel_id)
            if channel is None:
                raise McapError(f"message on undeclared channel id {record.channel_id}")
            self.messages.setdefault(channel.topic, []).append(record)
        elif isinstance(record, Metadata):
            self.metadata[record.name] = dict(record.metadata)

    def topic(self, name: str) -> list[Message]:
        return self.messages.get(name, [])


def _record_name(opcode: int) -> str:
    try:
        return f"{Opcode(opcode).name.title().replace('_', '')} record"
    except ValueError:
        return f"record of unknown opcode 0x{opcode:02x}"


def _break_reason(raw: bytes, offset: int, exc: Exception) -> tuple[str, bool]:
    """Why reading stopped at ``offset``, and whether the file is cut short there."""
    if offset >= len(raw):
        return "file ends after the last complete record (truncated)", True
    name = _record_name(raw[offset])
    if offset + 9 > len(raw):
        return f"file ends inside the length field of a {name} (truncated)", True
    (length,) = struct.unpack_from("<Q", raw, offset + 1)
    if offset + 9 + length > len(raw):
        return f"file ends inside a {name} (truncated)", True
    detail = str(exc) or type(exc).__name__
    return f"corrupt {name} ({detail})", False


def _decompressed(compression: str, body: bytes, limit: int) -> bytes:
    """``body`` decompressed, at most ``limit`` bytes of it; a cut-short body gives the
    part before the cut. :class:`ChunkError` if it cannot be decompressed."""
    if compression == "":
        return body[:limit]
    if compression == "zstd":
        parts = []
        reader = zstandard.ZstdDecompressor().stream_reader(body)
        try:
            while limit > 0 and (part := reader.read(min(_STEP_BYTES, limit))):
                parts.append(part)
                limit -= len(part)
        except zstandard.ZstdError as exc:
            raise ChunkError(f"zstd data cannot be decompressed ({exc})") from exc
        return b"".join(parts)
    if compression == "lz4":
        try:
            data: bytes = lz4.frame.LZ4FrameDecompressor().decompress(body, max_length=limit)
            return data
        except RuntimeError as exc:  # all lz4 raises
            raise ChunkError(f"lz4 data cannot be decompressed ({exc})") from exc
    raise ChunkError(f"unknown compression {compression[:40]!r}")


def _records_in(data: bytes, *, whole: bool) -> list[McapRecord]:
    """The Channel and Message records of decompressed chunk ``data`` (others skipped).

    With ``whole``, every record must fit and parse (:class:`ChunkError` if one does
    not); without, the complete records before the first that does not are returned.
    """
    records: list[McapRecord] = []
    pos = 0
    while pos < len(data):
        if pos + 9 > len(data):
            if whole:
                raise ChunkError(f"chunk data ends inside a record header at byte {pos}")
            break
        opcode, length = struct.unpack_from("<BQ", data, pos)
        end = pos + 9 + length
        if end > len(data):
            if whole:
                raise ChunkError(f"{_record_name(opcode)} at chunk byte {pos} runs past the chunk")
            break
        stream = ReadDataStream(io.BytesIO(data[pos + 9 : end]))
        try:
            if opcode == Opcode.CHANNEL:
                records.append(Channel.read(stream))
            elif opcode == Opcode.MESSAGE:
                records.append(Message.read(stream, length))
        except MCAP_READ_ERRORS as exc:
            if whole:
                detail = str(exc) or type(exc).__name__
                raise ChunkError(
                    f"{_record_name(opcode)} at chunk byte {pos} is unreadable ({detail})"
                ) from exc
            break
        pos = end
    return records


def chunk_records(
    chunk: Chunk, *, budget_bytes: int = MAX_DECOMPRESSED_BYTES
) -> list[McapRecord]:
    """The Channel and Message records of a whole Chunk, its sizes and CRC checked.

    Parameters
    ----------
    chunk : Chunk
        The record, as the mcap stream reader gives it (still compressed).
    budget_bytes : int
        What is left of :data:`MAX_DECOMPRESSED_BYTES` after the file's earlier chunks.

    Raises
    ------
    ChunkError
        The chunk declares more than :data:`MAX_CHUNK_BYTES` or ``budget_bytes``, does
        not decompress to the size it declares, fails its CRC, or holds a record that
        does not fit or parse.
    """
    size = chunk.uncompressed_size
    if size > MAX_CHUNK_BYTES:
        raise ChunkError(
            f"uncompressed size {size} bytes is over the limit of {MAX_CHUNK_BYTES} bytes"
            " per chunk"
        )
    if size > budget_bytes:
        raise ChunkError(
            f"with the chunks before it, the file decompresses to over"
            f" {MAX_DECOMPRESSED_BYTES} bytes"
        )
    data = _decompressed(chunk.compression, chunk.data, size + 1)
    if len(data) != size:
        shown = f"over {size}" if len(data) > size else str(len(data))
        raise ChunkError(f"decompresses to {shown} bytes; its record says {size}")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ChunkError(
            f"crc validation failed in Chunk, expected: {chunk.uncompressed_crc},"
            f" calculated: {zlib.crc32(data)}"
        )
    return _records_in(data, whole=True)


def _cut_chunk_records(raw: bytes, offset: int) -> list[McapRecord]:
    """Records of the Chunk at ``offset`` that survive the end of the file (no CRC)."""
    try:
        pos = offset + 9 + 8 + 8 + 8 + 4  # opcode, length, start, end, size, crc
        (name_length,) = struct.unpack_from("<I", raw, pos)
        compression = raw[pos + 4 : pos + 4 + name_length].decode("ascii")
        body = raw[pos + 4 + name_length + 8 :]
        return _records_in(_decompressed(compression, body, MAX_CHUNK_BYTES), whole=False)
    except MCAP_READ_ERRORS:
        return []


def _stop(scan: McapScan, raw: bytes, offset: int, exc: Exception, *, in_chunk: bool) -> None:
    scan.break_offset = offset
    scan.break_reason, truncated = _break_reason(raw, offset, exc)
    if truncated and not in_chunk and raw[offset : offset + 1] == bytes([Opcode.CHUNK]):
        for record in _cut_chunk_records(raw, offset):
            try:
                scan.add(record)
            except McapError:
                return


def scan_mcap(raw: bytes) -> McapScan:
    """Read ``raw`` record by record until the footer or the first unreadable record."""
    scan = McapScan()
    remaining_bytes = MAX_DECOMPRESSED_BYTES
    buffer = io.BytesIO(raw)
    reader = StreamReader(buffer, emit_chunks=True, validate_crcs=True, record_size_limit=len(raw))
    records = reader.records
    while True:
        offset = max(buffer.tell(), len(MCAP_MAGIC))  # the magic was checked by the caller
        try:
            record = next(records)
        except StopIteration:
            return scan
        except MCAP_READ_ERRORS as exc:
            _stop(scan, raw, offset, exc, in_chunk=False)
            return scan
        try:
            items = [record]
            if isinstance(record, Chunk):
                items = chunk_records(record, budget_bytes=remaining_bytes)
                remaining_bytes -= record.uncompressed_size
            for item in items:
                scan.add(item)
        except MCAP_READ_ERRORS as exc:
            _stop(scan, raw, offset, exc, in_chunk=True)
            return scan
