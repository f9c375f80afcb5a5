"""The core of the store: one SQLite connection per thread, serialised writes with
version counters, the folders of the data directory and the compare-and-set status
transition (:class:`StoreCore`); :class:`bbw.server.store.Store` builds on it."""

from __future__ import annotations

import errno
import os
import sqlite3
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from bbw.server.db import (
    SCHEMA,
    SCHEMA_VERSION,
    check_id,
    new_id,
)
from bbw.server.errors import NotFoundError
from bbw.server.records import (
    ACTIVE_STATUSES,
    ENDED_STATUSES,
    BatchRow,
    BatchRunRow,
    LapRow,
    SessionFile,
    SessionRow,
    Status,
    sql_list,
)
from bbw.server.settings import DB_BUSY_TIMEOUT_S

__all__ = ["StoreCore"]

_R = TypeVar("_R", SessionRow, LapRow, BatchRow, BatchRunRow)
_ACTIVE = sql_list(ACTIVE_STATUSES)
_ENDED = sql_list(ENDED_STATUSES)

#: Folder of the files of each kind of item (see the layout in :mod:`bbw.server.store`).
_FOLDERS = {"session": "sessions", "lap": "laps", "batch": "batches"}
#: Where uploads and files being written wait, on the file system of the data.
_TMP = "tmp"
#: The kinds whose folders hold a folder per item, with files written atomically.
_WRITTEN = ("session", "batch")


class StoreCore:
    """The database and file layout of one data directory.

    Parameters
    ----------
    data_dir : Path
        Created if missing.
    busy_timeout_s : float
        How long a statement waits for a lock another process holds on the database
        before it fails with "database is locked" [s].
    """

    def __init__(self, data_dir: Path, *, busy_timeout_s: float = DB_BUSY_TIMEOUT_S) -> None:
        self.data_dir = Path(data_dir).resolve()
        self.busy_timeout_s = float(busy_timeout_s)
        for sub in (*_FOLDERS.values(), _TMP):
            (self.data_dir / sub).mkdir(parents=True, exist_ok=True)
        self.db_path = self.data_dir / "bbw.sqlite3"
        #: What every write needs to be able to write (the database files once they exist).
        self._must_write = (
            self.data_dir, *(self.data_dir / sub for sub in (*_FOLDERS.values(), _TMP)),
            *(self.db_path.with_name(self.db_path.name + end) for end in ("", "-wal", "-shm")),
        )
        self.version = 0
        self._versions: dict[str, int] = {}
        self._local = threading.local()
        self._connections: dict[threading.Thread, sqlite3.Connection] = {}
        self._lock = threading.Lock()
        self._write_lock = threading.RLock()
        with self._write_lock:
            db = self._db()
            db.executescript(SCHEMA)  # commits by itself
            db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")

    # --- connections ------------------------------------------------------------------

    def _db(self) -> sqlite3.Connection:
        db = getattr(self._local, "db", None)
        if db is None:
            # SQLite opens a file it cannot write read-only, and the connection stays so
            # after the folder is writable again: one opened then is replaced by the next
            # write that finds the folder writable (see :meth:`write`).
            writable_before = self._writable_now()
            db = sqlite3.connect(
                self.db_path, timeout=self.busy_timeout_s, isolation_level=None,
                check_same_thread=False,
            )
            db.row_factory = sqlite3.Row
            db.execute("PRAGMA journal_mode = WAL")
            db.execute("PRAGMA synchronous = FULL")
            db.execute("PRAGMA foreign_keys = ON")
            self._local.db = db
            self._local.opened_writable = writable_before and self._writable_now()
            with self._lock:
                ended = [t for t in self._connections if not t.is_alive()]
                for thread in ended:
                    self._connections.pop(thread).close()  # nobody else uses it
                self._connections[threading.current_thread()] = db
        return db

    def release_connection(self) -> None:
        """Close the calling thread's connection (a thread that is about to end)."""
        db = getattr(self._local, "db", None)
        if db is not None:
            self._local.db = None
            with self._lock:
                self._connections.pop(threading.current_thread(), None)
            db.close()

    def connection_count(self) -> int:
        """Connections open now (one per thread that has used the store and not ended)."""
        return len(self._connections)

    @contextmanager
    def write(self, *tables: str, ongoing: bool = False) -> Iterator[sqlite3.Connection]:
        """One write transaction (``BEGIN IMMEDIATE`` ... ``COMMIT``), serialised.

        ``tables`` names what it changes (``"sessions"``, ``"laps"``, ``"batches"``,
        ``"parameters"``): their :meth:`table_version` moves on after the commit.
        :meth:`check_writable` first, unless ``ongoing``: a record of work already under
        way (its progress, how it ended) is made whenever SQLite still can, so that a
        run does not stay ``running`` because its folder was made read-only meanwhile.
        """
        with self._write_lock:
            if not ongoing:
                self.check_writable()
            if not getattr(self._local, "opened_writable", True) and self._writable_now():
                self.release_connection()  # opened read-only while the folder was
            db = self._db()
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
                db.execute("COMMIT")  # may fail too (disk full): then rolled back
            except BaseException:
                if db.in_transaction:
                    db.execute("ROLLBACK")
                raise
            self.version += 1
            for table in tables:
                self._versions[table] = self._versions.get(table, 0) + 1

    def check_writable(self) -> None:
        """Raise :class:`OSError` (``EROFS``, ``EACCES``) if the data folder, one of its
        folders or a file of the database cannot be written now.

        A connection opened before the folder became read-only still writes the database
        through its open file, while the files of the same request could not be created:
        every write checks first, so none is half done.
        """
        if os.statvfs(self.data_dir).f_flag & os.ST_RDONLY:
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self.data_dir))
        for path in self._must_write:
            if not os.access(path, os.W_OK, effective_ids=True) and path.exists():
                raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))

    def _writable_now(self) -> bool:
        """Whether :meth:`check_writable` passes now."""
        try:
            self.check_writable()
        except OSError:
            return False
        return True

    def table_version(self, table: str) -> int:
        """A counter that changes after every committed write to ``table``."""
        return self._versions.get(table, 0)

    def _found(self, record: type[_R], kind: str, item_id: str, sql: str) -> _R:
        """The row ``sql`` selects for the checked id; :class:`NotFoundError` if none."""
        row = self._db().execute(sql, (check_id(kind, item_id),)).fetchone()
        if row is None:
            raise NotFoundError(kind, item_id)
        return record.from_row(row)

    def _all(self, record: type[_R], sql: str, args: Sequence[Any] = ()) -> list[_R]:
        return [record.from_row(r) for r in self._db().execute(sql, args).fetchall()]

    def close(self) -> None:
        """Close every connection (at shutdown)."""
        with self._lock:
            for db in self._connections.values():
                db.close()
            self._connections.clear()
        self._local = threading.local()

    def integrity_check(self) -> str:
        """``PRAGMA integrity_check``: ``"ok"`` for a sound database."""
        return str(self._db().execute("PRAGMA integrity_check").fetchone()[0])

    # --- paths ------------------------------------------------------------------------

    def _item(self, kind: str, item_id: str) -> Path:
        """``<folder of kind>/<id>`` for a checked id."""
        return self.data_dir / _FOLDERS[kind] / check_id(kind, item_id)

    def session_dir(self, session_id: str) -> Path:
        """``sessions/<id>`` (created)."""
        path = self._item("session", session_id)
        path.mkdir(exist_ok=True)
        return path

    def session_file(self, session_id: str, name: SessionFile) -> Path:
        """A file of a session (:class:`SessionFile`)."""
        return self._item("session", session_id) / SessionFile(name)

    def lap_file(self, lap_id: str, fmt: str) -> Path:
        """``laps/<id>.mcap`` or ``laps/<id>.csv``."""
        if fmt not in ("mcap", "csv"):
            raise ValueError(f"fmt={fmt!r} must be 'mcap' or 'csv'")
        return self._item("lap", lap_id).with_suffix(f".{fmt}")

    def batch_run_file(self, batch_id: str, index: int) -> Path:
        """``batches/<id>/<index>.mcap`` (the directory is created)."""
        folder = self._item("batch", batch_id)
        folder.mkdir(exist_ok=True)
        return folder / f"{int(index)}.mcap"

    def remove_partial_files(self, kind: str, item_id: str = "*") -> None:
        """Delete what killed writers left half-written (``.<name>.<pid>.<hex>.tmp`` beside
        the final name, renamed into place once whole) in the folder of one session or
        batch, or of all (``"*"``). Only while nothing writes there."""
        folder = item_id if item_id == "*" else check_id(kind, item_id)
        for partial in (self.data_dir / _FOLDERS[kind]).glob(f"{folder}/.*.tmp"):
            partial.unlink(missing_ok=True)

    def clear_tmp(self) -> None:
        """Delete what ``tmp/`` holds (at start-up: no upload is in progress then)."""
        for path in (self.data_dir / _TMP).iterdir():
            if path.is_file():
                path.unlink(missing_ok=True)

    def tmp_path(self, suffix: str = "") -> Path:
        """A fresh name in ``tmp/`` (same file system as the data, for ``os.replace``)."""
        return self.data_dir / _TMP / f"{new_id()}{suffix}"

    def transition(
        self, table: str, item_id: str, *, allowed: frozenset[Status], to: Status,
        assign: str = "", args: Sequence[Any] = (),
    ) -> bool:
        """Compare and set: move one session or batch to ``to`` if its status is one of
        ``allowed`` now, in one statement; True if this call made the change.

        Of concurrent requests for the same change exactly one wins (the others find the
        status moved on). ``assign`` adds ``column = expression`` pairs (with ``?``
        bound to ``args``) to the same ``UPDATE``.
        """
        if table not in ("sessions", "batches"):
            raise ValueError(f"no status in table {table!r}")
        extra = f", {assign}" if assign else ""
        with self.write(table) as db:
            changed = db.execute(
                f"UPDATE {table} SET status = ?{extra} WHERE id = ?"  # table, assign: constants
                f" AND status IN ({sql_list(allowed)})",
                (to, *args, item_id),
            ).rowcount
        return bool(changed == 1)
