"""Atomic, durable file writes: the one way bbw writes a session or batch output file."""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from pathlib import Path

__all__ = ["write_atomically"]


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomically(path: str | os.PathLike[str], write: Callable[[Path], None]) -> None:
    """Write through a temporary file in the same directory, then ``os.replace`` it.

    Parameters
    ----------
    path : str or os.PathLike
        The file to produce. Readers see either the old file or the whole new one.
    write : callable
        ``write(tmp_path)`` writes the content to the temporary path it is given.

    Notes
    -----
    The file's data and then the directory entry are flushed to disk before this
    returns, so a run recorded as done afterwards has its files even after a power cut,
    not only after a crash of the processes. The temporary file (``.<name>.<pid>.<hex>.tmp``)
    is removed if ``write`` fails.
    """
    out = Path(path)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        write(tmp)
        _fsync(tmp)
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync(out.parent)
