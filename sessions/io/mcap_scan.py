"""Robust streaming read of an MCAP file: a single pass that yields each chunk's messages
in bulk, stops where the file is cut short or corrupt and remembers where (byte offset),
and, for salvage, recovers the whole records of a chunk cut by the end of the file.

Chunks are decompressed here, not by the mcap library: its one-shot decompression
allocates whatever size a (possibly damaged) zstd frame header or Chunk record declares,
gigabytes for one flipped byte. Here a chunk is decompressed in bounded steps, at most
:data:`MAX_CHUNK_BYTES`, and must give exactly the size its record declares; all chunks
of a file decompress to at most the caller's budget (default
:data:`MAX_DECOMPRESSED_BYTES`), and the messages are counted while a chunk is walked
(:func:`bbw.sessions.io.mcap_chunk.walk_records`), so that a small file that expands into
millions of messages is refused (:class:`McapLimitError`) before they are decoded. A zstd
or lz4 error, a size or CRC mismatch or a record running past the chunk's end marks the
chunk corrupt (as :class:`ChunkError`) at the chunk's byte offset. Nothing is kept per
message: a :class:`MessageBatch` is a view of one chunk's bytes with the offsets of its
messages, for the caller to decode and drop.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, McapRecord, Message, Metadata
from mcap.stream_reader import CRCValidationError

from bbw.sessions.io.mcap_chunk import WALK_CUT, WALK_OK, WALK_TOO_MANY, walk_records

__all__ = [
    "MAX_CHUNK_BYTES",
    "MAX_DECOMPRESSED_BYTES",
    "MCAP_MAGIC",
    "MCAP_READ_ERRORS",
    "ChunkError",
    "McapLimitError",
    "McapStream",
    "MessageBatch",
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


class McapLimitError(Exception):
    """The file holds more than the reader was allowed to decode (not damage: a refusal)."""


@dataclass(frozen=True, eq=False)
class MessageBatch:
    """Messages of one channel from one chunk: offsets into the chunk's bytes.

    Attributes
    ----------
    channel : Channel
        Their channel.
    data : ndarray of uint8
        The decompressed chunk (shared by the batches of the chunk; read-only).
    log_time_ns : ndarray of int64
        Each message's log time [ns].
    start, end : ndarray of int64
        Each message's payload is ``data[start[k]:end[k]]``.
    """

    channel: Channel
    data: np.ndarray
    log_time_ns: np.ndarray
    start: np.ndarray
    end: np.ndarray

    def __len__(self) -> int:
        return len(self.start)

    def payload(self, k: int) -> bytes:
        """The payload of message ``k`` of the batch."""
        return self.data[self.start[k] : self.end[k]].tobytes()

    def payloads(self) -> list[bytes]:
        """Every payload of the batch, in order."""
        raw = self.data.tobytes() if len(self) else b""
        return [raw[a:b] for a, b in zip(self.start.tolist(), self.end.tolist(), strict=True)]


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


def _decompressed(compression: str, body: bytes, limit: int) -> bytes | bytearray:
    """``body`` decompressed, at most ``limit`` bytes of it; a cut-short body gives the
    part before the cut. :class:`ChunkError` if it cannot be decompressed."""
    if compression == "":
        return body[:limit]
    if compression == "zstd":
        out = bytearray(limit)  # one buffer of the size the caller allows, filled in steps
        view = memoryview(out)
        reader = zstandard.ZstdDecompressor().stream_reader(body)
        filled = 0
        try:
            while filled < limit and (n := reader.readinto(view[filled : filled + _STEP_BYTES])):
                filled += n
        except zstandard.ZstdError as exc:
            raise ChunkError(f"zstd data cannot be decompressed ({exc})") from exc
        finally:
            view.release()
        del out[filled:]
        return out
    if compression == "lz4":
        try:
            data: bytes = lz4.frame.LZ4FrameDecompressor().decompress(body, max_length=limit)
            return data
        except RuntimeError as exc:  # all lz4 raises
            raise ChunkError(f"lz4 data cannot be decompressed ({exc})") from exc
    raise ChunkError(f"unknown compression {compression[:40]!r}")


_CHUNK_HEAD = struct.Struct("<QQQII")  # times, uncompressed size and CRC, name length


def _chunk_record(raw: bytes, pos: int, end: int) -> Chunk | None:
    """The Chunk record whose content is ``raw[pos:end]``, read as ``Chunk.read`` reads
    it but without a stream over a copy; None where a field would not fit in the record
    or the compression's name is not UTF-8 (``Chunk.read`` then says what is wrong)."""
    if pos + _CHUNK_HEAD.size > end:
        return None
    start_ns, end_ns, size, crc, name_length = _CHUNK_HEAD.unpack_from(raw, pos)
    pos += _CHUNK_HEAD.size
    if pos + name_length + 8 > end:
        return None
    try:
        compression = str(raw[pos : pos + name_length], "utf-8")
    except UnicodeDecodeError:
        return None
    (data_length,) = struct.unpack_from("<Q", raw, pos + name_length)
    pos += name_length + 8
    if pos + data_length > end:
        return None
    return Chunk(compression=compression, data=raw[pos : pos + data_length],
                 message_end_time=end_ns, message_start_time=start_ns,
                 uncompressed_crc=crc, uncompressed_size=size)


def _checked_chunk_data(chunk: Chunk, budget_bytes: int, total_bytes: int) -> bytes | bytearray:
    """The decompressed content of ``chunk``, its sizes and CRC checked."""
    size = chunk.uncompressed_size
    if size > MAX_CHUNK_BYTES:
        raise ChunkError(
            f"uncompressed size {size} bytes is over the limit of {MAX_CHUNK_BYTES} bytes"
            " per chunk"
        )
    if size > budget_bytes:
        raise ChunkError(
            f"with the chunks before it, the file decompresses to over {total_bytes} bytes"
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
    return data


@dataclass
class McapStream:
    """A linear read of an MCAP file, yielding its messages chunk by chunk.

    Iterate :meth:`batches`; afterwards :attr:`broken` tells whether it ended before the
    footer, :attr:`break_offset` and :attr:`break_reason` where and why. Channel and
    Metadata records are collected as they come.

    Parameters
    ----------
    raw : bytes
        The file (its magic already checked by the caller).
    max_messages : int
        Most messages (of all channels) to decode; the next raises
        :class:`McapLimitError` while its chunk is walked, before it is decoded.
    budget_bytes : int, optional
        Most bytes the file's chunks may decompress to (default
        :data:`MAX_DECOMPRESSED_BYTES`); a chunk declaring more is corrupt
        (:class:`ChunkError`, a break).
    """

    raw: bytes
    max_messages: int
    budget_bytes: int | None = None
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    messages_read: int = 0
    break_offset: int = -1  # where reading broke; -1 if it reached the end
    break_reason: str = ""

    @property
    def broken(self) -> bool:
        return self.break_offset >= 0

    def _chunk_batches(self, data: bytes | bytearray, *, whole: bool) -> list[MessageBatch]:
        """The messages of decompressed chunk ``data`` by channel, in file order.

        With ``whole``, every record must fit and parse (:class:`ChunkError`); without
        (a chunk cut by the end of the file), the records before the cut are used.
        """
        array = np.frombuffer(data, dtype=np.uint8)
        array.setflags(write=False)
        left = self.max_messages - self.messages_read
        status, stop, rec = walk_records(array, max(left, 0))
        if status == WALK_TOO_MANY:
            raise McapLimitError(
                f"holds over {self.max_messages} messages; refusing to decode more"
            )
        if status != WALK_OK and whole:
            what = _record_name(data[stop])
            raise ChunkError(
                f"{what} at chunk byte {stop} runs past the chunk" if status == WALK_CUT
                else f"{what} at chunk byte {stop} is too short for a message"
            )
        for a, b in zip(rec["channel_start"].tolist(), rec["channel_end"].tolist(), strict=True):
            try:
                channel = Channel.read(ReadDataStream(io.BytesIO(data[a:b])))
            except MCAP_READ_ERRORS as exc:
                detail = str(exc) or type(exc).__name__
                raise ChunkError(f"Channel record at chunk byte {a - 9} is unreadable"
                                 f" ({detail})") from exc
            self.channels[channel.id] = channel
        return self._by_channel(array, rec)

    def _by_channel(self, array: np.ndarray, rec: dict[str, np.ndarray]) -> list[MessageBatch]:
        ids = rec["channel"]
        groups: list[tuple[int, slice | np.ndarray]]
        if len(ids) and bool((ids == ids[0]).all()):  # most chunks hold one channel
            groups = [(int(ids[0]), slice(None))]
        else:
            groups = [(c, ids == c) for c in np.unique(ids).tolist()]
        batches = []
        for channel_id, mine in groups:
            channel = self.channels.get(channel_id)
            if channel is None:
                raise ChunkError(f"message on undeclared channel id {channel_id}")
            batches.append(MessageBatch(channel, array, rec["log_time_ns"][mine],
                                        rec["start"][mine], rec["end"][mine]))
        self.messages_read += len(ids)
        return batches

    def _loose_message(self, message: Message) -> MessageBatch:
        """A Message record outside any chunk, as a batch of one."""
        data = np.frombuffer(message.data, dtype=np.uint8)
        rec = {"channel": np.array([message.channel_id]),
               "log_time_ns": np.array([message.log_time], dtype=np.int64),
               "start": np.array([0]), "end": np.array([len(data)])}
        if self.messages_read >= self.max_messages:
            raise McapLimitError(
                f"holds over {self.max_messages} messages; refusing to decode more"
            )
        return self._by_channel(data, rec)[0]

    def _cut_chunk(self, offset: int) -> list[MessageBatch]:
        """Messages of the Chunk at ``offset`` that survive the end of the file (no CRC)."""
        raw = self.raw
        try:
            pos = offset + 9 + 8 + 8 + 8 + 4  # opcode, length, start, end, size, crc
            (name_length,) = struct.unpack_from("<I", raw, pos)
            compression = raw[pos + 4 : pos + 4 + name_length].decode("ascii")
            body = raw[pos + 4 + name_length + 8 :]
            limit = MAX_CHUNK_BYTES
            return self._chunk_batches(_decompressed(compression, body, limit), whole=False)
        except MCAP_READ_ERRORS:
            return []

    def _stop(self, offset: int, exc: Exception, *, in_chunk: bool) -> list[MessageBatch]:
        self.break_offset = offset
        self.break_reason, truncated = _break_reason(self.raw, offset, exc)
        if truncated and not in_chunk and self.raw[offset : offset + 1] == bytes([Opcode.CHUNK]):
            return self._cut_chunk(offset)
        return []

    def _record_batches(
        self, record: McapRecord | None, left_bytes: int, total_bytes: int
    ) -> tuple[list[MessageBatch], int]:
        """The messages of one record of the file (and the bytes its chunk decompressed to)."""
        if isinstance(record, Chunk):
            data = _checked_chunk_data(record, left_bytes, total_bytes)
            return self._chunk_batches(data, whole=True), len(data)
        if isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Message):
            return [self._loose_message(record)], 0
        elif isinstance(record, Metadata):
            self.metadata[record.name] = dict(record.metadata)
        return [], 0

    def _outer_record(self, opcode: int, start: int, end: int) -> McapRecord | None:
        """The record at ``start`` of the data section if it is one this reader uses
        (indexes and the summary are skipped unparsed); checks the data-section CRC."""
        raw = self.raw

        def content() -> ReadDataStream:
            return ReadDataStream(io.BytesIO(raw[start + 9 : end]))

        record: McapRecord | None = None
        if opcode == Opcode.CHUNK:
            record = _chunk_record(raw, start + 9, end) or Chunk.read(content())
        elif opcode == Opcode.CHANNEL:
            record = Channel.read(content())
        elif opcode == Opcode.MESSAGE:
            record = Message.read(content(), end - start - 9)
        elif opcode == Opcode.METADATA:
            record = Metadata.read(content())
        elif opcode == Opcode.DATA_END:
            data_end: DataEnd = DataEnd.read(content())
            crc = zlib.crc32(memoryview(raw)[:start])  # no copy of the file
            if data_end.data_section_crc not in (0, crc):
                raise CRCValidationError(data_end.data_section_crc, crc, data_end)
        elif opcode == Opcode.FOOTER:
            record = Footer.read(content())
            if raw[end : end + len(MCAP_MAGIC)] != MCAP_MAGIC:
                raise McapError("the footer is not followed by the closing magic")
        return record

    def batches(self) -> Iterator[MessageBatch]:
        """The messages of the file, one batch per channel and chunk, in file order.

        The records outside chunks are walked here, not by the mcap stream reader: it
        parses every message index (two Python calls per message of the file)."""
        total_bytes = MAX_DECOMPRESSED_BYTES if self.budget_bytes is None else self.budget_bytes
        left_bytes = total_bytes
        raw, offset = self.raw, len(MCAP_MAGIC)  # the magic was checked by the caller
        while True:
            try:
                if offset + 9 > len(raw):
                    raise EndOfFile()
                opcode, length = struct.unpack_from("<BQ", raw, offset)
                end = offset + 9 + length
                if end > len(raw):
                    raise EndOfFile()
            except MCAP_READ_ERRORS as exc:
                yield from self._stop(offset, exc, in_chunk=False)
                return
            try:
                record = self._outer_record(opcode, offset, end)
                if isinstance(record, Footer):
                    return
                batches, used_bytes = self._record_batches(record, left_bytes, total_bytes)
                left_bytes -= used_bytes
            except MCAP_READ_ERRORS as exc:
                yield from self._stop(offset, exc, in_chunk=True)
                return
            while batches:  # handed over one by one, none kept here once yielded
                yield batches.pop(0)
            offset = end
