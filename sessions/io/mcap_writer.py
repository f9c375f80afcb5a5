"""An MCAP writer that builds each chunk's bytes in bulk: zstd chunks with their CRC,
message indexes, chunk indexes, a summary (schemas, channels, statistics, chunk and
metadata indexes, summary offsets) and the data-section and summary CRCs, laid out as
the MCAP specification says. Message records are assembled in bulk (one call per batch
of messages, not per message): payloads encoded with room for their headers
(:meth:`ChunkedMcapWriter.add_framed`) get the headers written in place, others are
interleaved with theirs in one compiled pass; the few other records are serialised with
the ``mcap`` package's record classes. Chunks go to the file as soon as they are full, so
a long run is written in constant memory.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import IO, Any, cast

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from numba import njit

from bbw.sessions.io.mcap_scan import MCAP_MAGIC
from bbw.sessions.version import package_version

__all__ = ["CHUNK_BYTES", "MESSAGE_HEADER_BYTES", "ChunkedMcapWriter"]

#: Uncompressed size at which a chunk is closed [bytes] (the mcap writer's default).
CHUNK_BYTES = 1024 * 1024
_MESSAGE_HEADER = np.dtype(
    [("opcode", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"),
     ("log_time", "<u8"), ("publish_time", "<u8")]
)
#: Bytes of a Message record before its payload (opcode, length, fixed fields).
MESSAGE_HEADER_BYTES = _MESSAGE_HEADER.itemsize
_INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])
#: zstd level 1, the cheapest that keeps files small: on a 100 s lap's telemetry (7.9 MB of
#: JSON rows) 11.6 ms and 1.32 MB, against 15.9 ms and 1.38 MB at level 2, 25.1 ms and
#: 1.44 MB at 3 (the default); level -1 saves 2 ms for 32 % more bytes (issue 12)
_ZSTD = zstandard.ZstdCompressor(level=1)


def _record_bytes(record: McapRecord) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    end = cast("Callable[[], bytes]", builder.end)  # the mcap package has no annotations
    return end()


@dataclass(frozen=True)
class _Pending:
    """Message records waiting for their chunk, in file order."""

    channel: np.ndarray
    records: np.ndarray  # uint8: the records end to end
    sizes: np.ndarray  # bytes of each record
    t_ns: np.ndarray


class ChunkedMcapWriter:
    """Write an MCAP file chunk by chunk (JSON messages, jsonschema schemas).

    Parameters
    ----------
    stream : binary file
        Where the file goes, from its first byte.
    chunk_size_bytes : int
        Uncompressed size at which a chunk is closed.

    Notes
    -----
    Schemas and channels are written in the data section before the first chunk that
    needs them, and again in the summary; every chunk carries a CRC of its
    uncompressed bytes and a message index per channel.
    """

    def __init__(self, stream: IO[bytes], *, chunk_size_bytes: int = CHUNK_BYTES) -> None:
        self._stream = stream
        self._chunk_size = chunk_size_bytes
        self._offset = 0
        self._crc = 0
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = defaultdict(int)
        self._first_ns: int | None = None
        self._last_ns = 0
        self._pending: list[_Pending] = []
        self._pending_bytes = 0
        self._write(MCAP_MAGIC)
        self._write(_record_bytes(Header(profile="", library=f"bbw {package_version()}")))

    def _write(self, data: bytes) -> None:
        self._stream.write(data)
        self._crc = zlib.crc32(data, self._crc)
        self._offset += len(data)

    def add_channel(self, topic: str, schema: dict[str, Any]) -> int:
        """Register a JSON channel on ``topic`` whose schema (jsonschema) is ``schema``
        (its ``title`` names it); returns the channel id."""
        schema_record = Schema(
            id=len(self._schemas) + 1, name=schema["title"], encoding="jsonschema",
            data=json.dumps(schema).encode(),
        )
        channel = Channel(
            id=len(self._channels) + 1, topic=topic, message_encoding="json",
            schema_id=schema_record.id, metadata={},
        )
        self._schemas.append(schema_record)
        self._channels.append(channel)
        self._write(_record_bytes(schema_record) + _record_bytes(channel))
        return channel.id

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """A Metadata record (written at once, between chunks)."""
        self.flush()
        data = _record_bytes(Metadata(name=name, metadata=values))
        self._metadata_indexes.append(MetadataIndex(offset=self._offset, length=len(data),
                                                    name=name))
        self._write(data)

    def add_messages(self, channel_id: int, payloads: list[bytes], t_ns: np.ndarray) -> None:
        """Queue messages of one channel (log time = publish time = ``t_ns``; sequence
        numbers continue the channel's); full chunks are written."""
        lengths = np.fromiter(map(len, payloads), dtype=np.int64, count=len(payloads))
        self._queue_payloads(np.full(len(payloads), channel_id), b"".join(payloads), lengths,
                             np.asarray(t_ns))

    def add_framed(self, channel_id: int, data: np.ndarray, ends: np.ndarray,
                   t_ns: np.ndarray) -> None:
        """:meth:`add_messages` of payloads already laid out as records: message ``k``'s
        payload is ``data[ends[k - 1] + MESSAGE_HEADER_BYTES:ends[k]]`` (``ends[-1]``
        taken as 0); the headers are written into the bytes before each payload, so the
        records are not copied until their chunk is compressed."""
        sizes = np.diff(np.asarray(ends, dtype=np.int64), prepend=0)
        n = len(sizes)
        if n == 0:
            return
        channel = np.full(n, channel_id)
        t_ns = np.asarray(t_ns).astype(np.int64)
        header = self._headers(channel, sizes - MESSAGE_HEADER_BYTES, t_ns)
        records = np.asarray(data, dtype=np.uint8)
        _place_headers(header.view(np.uint8).reshape(n, MESSAGE_HEADER_BYTES),
                       np.asarray(ends, dtype=np.int64) - sizes, records)
        self._queue(channel, records, sizes, t_ns)

    def add_merged(self, streams: Sequence[tuple[int, list[bytes], np.ndarray]]) -> None:
        """Messages of several channels ``(channel_id, payloads, t_ns)``, written merged
        by log time (ties keep the order of ``streams``)."""
        channel = np.concatenate([np.full(len(p), c) for c, p, _ in streams])
        t_ns = np.concatenate([np.asarray(t, dtype=np.int64) for _, _, t in streams])
        payloads = [p for _, rows, _ in streams for p in rows]
        order = np.lexsort((np.arange(len(t_ns)), t_ns))
        merged = [payloads[k] for k in order.tolist()]
        self._queue_payloads(channel[order], b"".join(merged),
                             np.fromiter(map(len, merged), dtype=np.int64, count=len(merged)),
                             t_ns[order])

    def _headers(self, channel: np.ndarray, lengths: np.ndarray, t_ns: np.ndarray
                 ) -> np.ndarray:
        """Message headers of payloads of ``lengths`` bytes: sequence numbers continue
        each channel's, the counts and the time range take the messages in."""
        sequence = np.empty(len(channel), dtype=np.int64)
        for c in np.unique(channel).tolist():
            mine = channel == c
            sequence[mine] = self._counts[c] + np.arange(int(mine.sum()))
            self._counts[c] += int(mine.sum())
        first, last = int(t_ns.min()), int(t_ns.max())
        self._first_ns = first if self._first_ns is None else min(first, self._first_ns)
        self._last_ns = max(last, self._last_ns)
        header = np.zeros(len(channel), dtype=_MESSAGE_HEADER)
        header["opcode"] = Opcode.MESSAGE
        header["length"] = lengths + (MESSAGE_HEADER_BYTES - 9)
        header["channel"] = channel
        header["sequence"] = sequence
        header["log_time"] = t_ns
        header["publish_time"] = t_ns
        return header

    def _queue_payloads(self, channel: np.ndarray, payloads: bytes, lengths: np.ndarray,
                        t_ns: np.ndarray) -> None:
        n = len(lengths)
        if n == 0:
            return
        t_ns = t_ns.astype(np.int64)
        header = self._headers(channel, lengths, t_ns)
        records = np.empty(int(lengths.sum()) + n * MESSAGE_HEADER_BYTES, dtype=np.uint8)
        _interleave(header.view(np.uint8).reshape(n, MESSAGE_HEADER_BYTES),
                    np.frombuffer(payloads, dtype=np.uint8), lengths, records)
        self._queue(channel, records, lengths + MESSAGE_HEADER_BYTES, t_ns)

    def _queue(self, channel: np.ndarray, records: np.ndarray, sizes: np.ndarray,
               t_ns: np.ndarray) -> None:
        """Records (``sizes`` bytes each) into chunks: cut where the chunk in progress
        reaches the chunk size."""
        n = len(sizes)
        ends = np.cumsum(sizes)
        filled = self._pending_bytes + ends
        cuts = np.searchsorted(filled, np.arange(1, int(filled[-1] // self._chunk_size) + 1)
                               * self._chunk_size, side="left") + 1
        begin = 0
        for cut in [*np.unique(cuts[cuts < n]).tolist(), n]:
            part = slice(begin, cut)
            first_byte = int(ends[begin - 1]) if begin else 0
            self._pending.append(_Pending(channel[part], records[first_byte:int(ends[cut - 1])],
                                          sizes[part], t_ns[part]))
            self._pending_bytes += int(sizes[part].sum())
            if self._pending_bytes >= self._chunk_size:
                self.flush()
            begin = cut

    def flush(self) -> None:
        """Close the chunk in progress (if it has messages) and write it."""
        if not self._pending:
            return
        pending, self._pending, self._pending_bytes = self._pending, [], 0
        data = (pending[0].records if len(pending) == 1
                else np.concatenate([p.records for p in pending]))
        sizes = np.concatenate([p.sizes for p in pending])
        starts = np.cumsum(sizes) - sizes
        times = np.concatenate([p.t_ns for p in pending])
        ids = np.concatenate([p.channel for p in pending])
        compressed = _ZSTD.compress(data.data)
        chunk = Chunk(
            message_start_time=int(times.min()), message_end_time=int(times.max()),
            uncompressed_size=len(data), uncompressed_crc=zlib.crc32(data.data),
            compression="zstd", data=compressed,
        )
        chunk_bytes = _record_bytes(chunk)
        chunk_start = self._offset
        self._write(chunk_bytes)
        index_start = self._offset
        offsets: dict[int, int] = {}
        index_bytes: list[bytes] = []
        for c in sorted(set(ids.tolist())):
            mine = ids == c
            offsets[c] = index_start + sum(map(len, index_bytes))
            index_bytes.append(_message_index(c, times[mine], starts[mine]))
        self._write(b"".join(index_bytes))
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=chunk.message_start_time,
            message_end_time=chunk.message_end_time, chunk_start_offset=chunk_start,
            chunk_length=len(chunk_bytes), message_index_offsets=offsets,
            message_index_length=sum(map(len, index_bytes)), compression="zstd",
            compressed_size=len(compressed), uncompressed_size=len(data),
        ))

    def finish(self) -> None:
        """Write the last chunk, the summary and the footer (the stream stays open)."""
        self.flush()
        self._write(_record_bytes(DataEnd(data_section_crc=self._crc)))
        summary_start = self._offset
        groups: list[tuple[Opcode, list[McapRecord]]] = [
            (Opcode.SCHEMA, list(self._schemas)),
            (Opcode.CHANNEL, list(self._channels)),
            (Opcode.STATISTICS, [self._statistics()]),
            (Opcode.CHUNK_INDEX, list(self._chunk_indexes)),
            (Opcode.METADATA_INDEX, list(self._metadata_indexes)),
        ]
        summary, summary_offsets = b"", []
        for opcode, records in groups:
            if not records:
                continue
            data = b"".join(map(_record_bytes, records))
            summary_offsets.append(SummaryOffset(group_opcode=opcode,
                                                 group_start=summary_start + len(summary),
                                                 group_length=len(data)))
            summary += data
        offset_start = summary_start + len(summary)
        summary += b"".join(map(_record_bytes, summary_offsets))
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start),
                         zlib.crc32(summary))
        footer = Footer(summary_start=summary_start, summary_offset_start=offset_start,
                        summary_crc=crc)
        self._stream.write(summary + _record_bytes(footer) + MCAP_MAGIC)

    def _statistics(self) -> Statistics:
        first, last = (self._first_ns or 0), self._last_ns
        return Statistics(
            message_count=sum(self._counts.values()), schema_count=len(self._schemas),
            channel_count=len(self._channels), attachment_count=0,
            metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
            message_start_time=first, message_end_time=last,
            channel_message_counts=dict(self._counts),
        )


@njit(cache=True)
def _interleave(headers: np.ndarray, payloads: np.ndarray, lengths: np.ndarray,
                out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Each message's header row, then its ``lengths[i]`` payload bytes, into ``out``."""
    at, src = 0, 0
    width = headers.shape[1]
    for i in range(headers.shape[0]):
        for j in range(width):
            out[at + j] = headers[i, j]
        at += width
        for j in range(lengths[i]):
            out[at + j] = payloads[src + j]
        at += lengths[i]
        src += lengths[i]


@njit(cache=True)
def _place_headers(headers: np.ndarray, starts: np.ndarray, out: np.ndarray
                   ) -> None:  # pragma: no cover - compiled
    """Each message's header row into ``out`` at ``starts[i]``."""
    width = headers.shape[1]
    for i in range(headers.shape[0]):
        for j in range(width):
            out[starts[i] + j] = headers[i, j]


def _message_index(channel_id: int, t_ns: np.ndarray, offsets: np.ndarray) -> bytes:
    entries = np.empty(len(t_ns), dtype=_INDEX_ENTRY)
    entries["log_time"] = t_ns
    entries["offset"] = offsets
    body = struct.pack("<HI", channel_id, entries.nbytes) + entries.tobytes()
    return struct.pack("<BQ", Opcode.MESSAGE_INDEX, len(body)) + body
