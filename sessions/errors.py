"""Exception tree of the ``sessions`` package.

Every error raised on purpose by ``sessions`` derives from :class:`SessionsError`, so a
caller can catch the whole family in one place (the CLI maps it to an exit status, the
API to an HTTP status). File errors carry the path and the reason; their message is one
line, ``"<file name>: <reason>"``.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = [
    "LeverFileError",
    "SessionsError",
    "TelemetryFileError",
    "TruncatedFileError",
    "one_line",
]


def one_line(exc: BaseException) -> str:
    """The exception's message on one line (its type's name if it has none)."""
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


class SessionsError(Exception):
    """Root of every error raised on purpose by :mod:`bbw.sessions`."""


def _file_message(path: str | os.PathLike[str], reason: str) -> str:
    return f"{Path(path).name}: {reason}"


class LeverFileError(SessionsError, ValueError):
    """A lever-reference file (MCAP or CSV) that cannot be used as replay input.

    Parameters
    ----------
    path : str or os.PathLike
        The file that was rejected.
    reason : str
        What was wrong with it, e.g. ``"median sample rate 10 Hz is below 50 Hz"``.
    """

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(_file_message(path, reason))


class TruncatedFileError(LeverFileError):
    """An MCAP lever file that cannot be read past ``byte_offset``.

    The file was cut short (no footer, a record running past the end of the file) or its
    bytes are corrupt from ``byte_offset`` on (CRC mismatch, undecodable chunk); the
    reason says which. ``read_lever(path, salvage=True)`` returns the readable prefix.

    Parameters
    ----------
    path : str or os.PathLike
        The file that was rejected.
    reason : str
        What broke, e.g. ``"file ends inside a Chunk record"``. The message adds the
        offset and the message count: ``"lap.mcap: file ends inside a Chunk record;
        reading broke at byte 4096 after 1200 /bbw/lever messages"``.
    messages_read : int
        Number of ``/bbw/lever`` messages readable before the break (what a salvage
        returns).
    byte_offset : int
        Offset from the start of the file of the first record that could not be read.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        reason: str,
        *,
        messages_read: int,
        byte_offset: int,
    ) -> None:
        self.messages_read = messages_read
        self.byte_offset = byte_offset
        super().__init__(
            path,
            f"{reason}; reading broke at byte {byte_offset}"
            f" after {messages_read} /bbw/lever messages",
        )


class TelemetryFileError(SessionsError):
    """A session telemetry MCAP file that cannot be written or read back.

    Parameters
    ----------
    path : str or os.PathLike
        The file concerned.
    reason : str
        What was wrong, e.g. ``"has no /bbw/telemetry channel"``.
    """

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(_file_message(path, reason))
