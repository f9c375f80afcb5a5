"""A multipart upload streamed to a file: ``POST /laps`` without the body on the event loop.

The request body is read as it arrives (``request.stream()``, one network read at a time)
and fed to python-multipart's streaming :class:`~python_multipart.MultipartParser`, whose
work per chunk is a boundary search in that chunk. The bytes of the file part are gathered
into blocks of :data:`WRITE_BLOCK_BYTES`; each block is written and hashed (SHA-256) in a
thread while the next one is read, so neither the disk nor the hash ever runs on the loop
and at most two blocks are held in memory. The size limit is checked as the bytes come:
past it the rest of the body (which :class:`bbw.server.security.BodyLimitMiddleware`
bounds) is read and dropped and the upload ends with 413. The small text fields
(``channel``, ``unit``) are gathered as they are, at most :data:`MAX_FIELDS` of at most
:data:`MAX_FIELD_BYTES` each.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import Request

from bbw.server.errors import InvalidInputError, PayloadTooLargeError

if TYPE_CHECKING:
    from python_multipart.multipart import MultipartCallbacks

__all__ = ["MAX_FIELDS", "MAX_FIELD_BYTES", "WRITE_BLOCK_BYTES", "Upload", "receive_upload"]

#: Bytes of the file part written (and hashed) at a time, in a thread.
WRITE_BLOCK_BYTES = 256 * 1024
#: Text fields accepted besides the file ...
MAX_FIELDS = 64
#: ... each at most this long (a channel map item names a column: a few dozen bytes).
MAX_FIELD_BYTES = 1024


@dataclass(frozen=True)
class Upload:
    """What :func:`receive_upload` received.

    Attributes
    ----------
    path : Path
        Where the file part's content is.
    filename : str or None
        The name the client gave the file part.
    size_bytes : int
        Its size.
    sha256 : str
        Hex SHA-256 of its content.
    fields : dict of str to list of str
        The text fields, each name with its values in the order they came.
    """

    path: Path
    filename: str | None
    size_bytes: int
    sha256: str
    fields: dict[str, list[str]]


def _too_large(limit: int) -> PayloadTooLargeError:
    return PayloadTooLargeError(
        f"the file is larger than the upload limit of {limit / 2**20:g} MiB (BBW_MAX_UPLOAD_MB)"
    )


def _missing(file_field: str) -> InvalidInputError:
    return InvalidInputError(
        ("body", file_field),
        f"Field required (a multipart/form-data body with a file part {file_field!r})",
        kind="missing",
    )


def _unparsable(reason: str) -> InvalidInputError:
    return InvalidInputError(("body",), f"cannot be parsed ({reason})", kind="body_unparsable")


@dataclass
class _Sink:
    """The file part's bytes on their way to disk, a block at a time, in a thread."""

    path: Path
    limit: int
    size: int = 0
    digest: hashlib._Hash = field(default_factory=hashlib.sha256)
    buffer: bytearray = field(default_factory=bytearray)
    _file: BinaryIO | None = None
    _pending: asyncio.Future[None] | None = None

    def add(self, data: bytes) -> None:
        self.size += len(data)
        if self.size <= self.limit:
            self.buffer += data

    @property
    def over_limit(self) -> bool:
        return self.size > self.limit

    def _write(self, block: bytes) -> None:
        if self._file is None:
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed by close()
        self.digest.update(block)
        self._file.write(block)

    async def flush(self, *, every: bool = False) -> None:
        """Hand the buffer to the writer thread once a block is full (``every``: whatever
        is there), after the previous block is written."""
        if len(self.buffer) < (1 if every else WRITE_BLOCK_BYTES):
            if every:
                await self.wait()
                if self._file is None:  # an empty file part: an empty file
                    await asyncio.to_thread(self._write, b"")
            return
        block, self.buffer = bytes(self.buffer), bytearray()
        await self.wait()
        self._pending = asyncio.ensure_future(asyncio.to_thread(self._write, block))
        if every:
            await self.wait()

    async def wait(self) -> None:
        if self._pending is not None:
            pending, self._pending = self._pending, None
            await pending

    async def close(self) -> None:
        """Wait for the writer and close the file (even after an error)."""
        with contextlib.suppress(Exception):
            await self.wait()
        if self._file is not None:
            await asyncio.to_thread(self._file.close)
            self._file = None


@dataclass
class _Form:
    """The parser's callbacks: the parts, their headers, where their bytes go."""

    sink: _Sink
    file_field: str
    filename: str | None = None
    has_file: bool = False
    ended: bool = False
    fields: dict[str, list[str]] = field(default_factory=dict)
    error: InvalidInputError | None = None
    _headers: dict[bytes, bytes] = field(default_factory=dict)
    _header_name: bytearray = field(default_factory=bytearray)
    _header_value: bytearray = field(default_factory=bytearray)
    _target: str | None = None  # "file", a field's name, or None (ignored)
    _value: bytearray = field(default_factory=bytearray)

    def callbacks(self) -> MultipartCallbacks:
        return {
            "on_part_begin": self._part_begin, "on_header_field": self._header_field,
            "on_header_value": self._header_val, "on_header_end": self._header_end,
            "on_headers_finished": self._headers_finished, "on_part_data": self._part_data,
            "on_part_end": self._part_end, "on_end": self._end,
        }

    def _part_begin(self) -> None:
        self._headers.clear()
        self._target = None
        self._value.clear()

    def _header_field(self, data: bytes, start: int, end: int) -> None:
        self._header_name += data[start:end]

    def _header_val(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]

    def _header_end(self) -> None:
        self._headers[bytes(self._header_name).lower()] = bytes(self._header_value)
        self._header_name.clear()
        self._header_value.clear()

    def _headers_finished(self) -> None:
        _, options = parse_options_header(self._headers.get(b"content-disposition"))
        name = options.get(b"name", b"").decode("latin-1")
        if name == self.file_field and b"filename" in options and not self.has_file:
            self.has_file = True
            self.filename = options[b"filename"].decode("utf-8", "replace")
            self._target = "file"
        elif name and b"filename" not in options:
            if sum(len(v) for v in self.fields.values()) >= MAX_FIELDS:
                self._fail(("body", name), f"more than {MAX_FIELDS} form fields")
            self._target = name

    def _part_data(self, data: bytes, start: int, end: int) -> None:
        if self._target == "file":
            self.sink.add(data[start:end])
        elif self._target is not None:
            self._value += data[start:end]
            if len(self._value) > MAX_FIELD_BYTES:
                self._fail(("body", self._target), f"is longer than {MAX_FIELD_BYTES} bytes")
                self._target = None

    def _part_end(self) -> None:
        if self._target not in (None, "file"):
            try:
                value = self._value.decode()
            except UnicodeDecodeError:
                self._fail(("body", self._target), "is not UTF-8 text")
                return
            self.fields.setdefault(self._target, []).append(value)

    def _end(self) -> None:
        self.ended = True

    def _fail(self, loc: tuple[str, ...], msg: str) -> None:
        if self.error is None:
            self.error = InvalidInputError(loc, msg)


async def receive_upload(
    request: Request, path: Path, *, limit: int, file_field: str = "file"
) -> Upload:
    """Read a ``multipart/form-data`` body: its file part ``file_field`` to ``path``
    (hashed on the way), its text fields into memory.

    Raises
    ------
    PayloadTooLargeError
        The file part is longer than ``limit`` bytes (the body is read to its end first,
        so that the client gets the answer).
    InvalidInputError
        The body cannot be parsed (``loc`` ``body``), it is not multipart or has no file
        part ``file_field`` (``loc`` ``body``, ``file_field``) or a text field is too long
        or not UTF-8 (``loc`` ``body``, its name).
    """
    content_type, options = parse_options_header(request.headers.get("content-type"))
    if content_type != b"multipart/form-data":
        raise _missing(file_field)
    if not options.get(b"boundary"):
        raise _unparsable("multipart/form-data without a boundary")
    sink = _Sink(path, limit)
    form = _Form(sink, file_field)
    try:
        parser = MultipartParser(options[b"boundary"], form.callbacks())
    except ValueError as exc:  # a boundary over python-multipart's length limit
        raise _unparsable(str(exc)) from None
    try:
        async for chunk in request.stream():
            if form.error is not None or sink.over_limit:
                continue  # read and drop the rest, then answer
            try:
                parser.write(chunk)
            except MultipartParseError as exc:
                form.error = _unparsable(str(exc).rstrip("."))
            await sink.flush()
        await sink.flush(every=True)
    finally:
        await sink.close()
    if sink.over_limit:
        raise _too_large(limit)
    if form.error is not None:
        raise form.error
    if not form.ended:
        raise _unparsable("the body ends before the closing boundary")
    if not form.has_file:
        raise _missing(file_field)
    return Upload(path=path, filename=form.filename, size_bytes=sink.size,
                  sha256=sink.digest.hexdigest(), fields=form.fields)
