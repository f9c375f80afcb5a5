"""Persistence: SQLite (WAL) for sessions, laps, batches and parameter defaults, with the
session files beside it.

Layout of the data directory::

    bbw.sqlite3                     the database (WAL mode, synchronous=FULL)
    sessions/<id>/telemetry.mcap    session telemetry (docs/design.md §4.4)
    sessions/<id>/telemetry.csv     the same as CSV
    sessions/<id>/recording.rrd     the Rerun recording
    laps/<id>.mcap | laps/<id>.csv  uploaded lever references (format told by content)
    batches/<id>/<index>.mcap       telemetry of each run of a batch (the runs kept)
    batches/<id>/kpis.parquet       the batch's per-event KPI table
    tmp/                            uploads and files being written

Ids are generated (``uuid4().hex``) and checked (:func:`~bbw.server.db.check_id`) before any path
is built from them, so no request can name a path. Each thread has its own connection
(WAL lets readers run beside the writer), closed once the thread has ended (threads come
and go: one per live session or batch, and the server's thread pools retire idle ones);
writes are serialised by one lock. Every write
bumps :attr:`Store.version` and the :meth:`Store.table_version` of what it changed, which
the API uses to cache responses.
"""

from __future__ import annotations

import json
import shutil
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from bbw.server.db import (
    INTERRUPTED_REASON,
    SCHEMA,
    SCHEMA_VERSION,
    check_id,
    dumps,
    is_id,
    new_id,
)
from bbw.server.errors import ConflictError, NotFoundError
from bbw.server.records import (
    ACTIVE_STATUSES,
    ENDED_STATUSES,
    RESUBMITTABLE_STATUSES,
    BatchRow,
    BatchRunRow,
    LapInfo,
    LapRow,
    RunResult,
    SessionFile,
    SessionLabels,
    SessionOutcome,
    SessionRow,
    Status,
    sql_list,
)

__all__ = ["INTERRUPTED_REASON", "Store", "check_id", "new_id"]

_R = TypeVar("_R", SessionRow, LapRow, BatchRow, BatchRunRow)
_ACTIVE = sql_list(ACTIVE_STATUSES)
_ENDED = sql_list(ENDED_STATUSES)
#: The counts of a batch's runs that :class:`BatchRow` carries.
_BATCH_COUNTS = (
    f"(SELECT COUNT(*) FROM batch_runs r WHERE r.batch_id = b.id AND r.status IN ({_ENDED}))"
    " AS done, (SELECT COUNT(*) FROM batch_runs r WHERE r.batch_id = b.id"
    f" AND r.status = '{Status.FAILED.value}') AS failed"
)

#: Folder of the files of each kind of item (see the layout above).
_FOLDERS = {"session": "sessions", "lap": "laps", "batch": "batches"}
#: Where uploads and files being written wait, on the file system of the data.
_TMP = "tmp"
#: The kinds whose folders hold a folder per item, with files written atomically.
_WRITTEN = ("session", "batch")


class Store:
    """The database and file layout of one data directory.

    Parameters
    ----------
    data_dir : Path
        Created if missing.
    """

    def __init__(self, data_dir: Path) -> None:
        self.data_dir = Path(data_dir).resolve()
        for sub in (*_FOLDERS.values(), _TMP):
            (self.data_dir / sub).mkdir(parents=True, exist_ok=True)
        self.db_path = self.data_dir / "bbw.sqlite3"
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
            db = sqlite3.connect(
                self.db_path, timeout=30.0, isolation_level=None, check_same_thread=False
            )
            db.row_factory = sqlite3.Row
            db.execute("PRAGMA journal_mode = WAL")
            db.execute("PRAGMA synchronous = FULL")
            db.execute("PRAGMA foreign_keys = ON")
            self._local.db = db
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
    def write(self, *tables: str) -> Iterator[sqlite3.Connection]:
        """One write transaction (``BEGIN IMMEDIATE`` ... ``COMMIT``), serialised.

        ``tables`` names what it changes (``"sessions"``, ``"laps"``, ``"batches"``,
        ``"parameters"``): their :meth:`table_version` moves on after the commit.
        """
        with self._write_lock:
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

    # --- sessions ---------------------------------------------------------------------

    def create_session(
        self,
        *,
        scenario: str | None,
        lap_id: str | None,
        live: bool,
        request_set: dict[str, Any],
        overrides: dict[str, Any],
    ) -> SessionRow:
        """Insert a ``queued`` session; returns its row."""
        session_id = new_id()
        with self.write("sessions") as db:
            db.execute(
                "INSERT INTO sessions (id, created_at, status, scenario, lap_id, live,"
                " request_set, overrides) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (session_id, time.time(), Status.QUEUED, scenario, lap_id, int(live),
                 dumps(request_set), dumps(overrides)),
            )
        return self.get_session(session_id)

    def get_session(self, session_id: str) -> SessionRow:
        """The session's row; :class:`NotFoundError` if there is none."""
        return self._found(SessionRow, "session", session_id,
                           "SELECT * FROM sessions WHERE id = ?")

    def list_sessions(
        self, *, status: Status | None = None, limit: int = 100, offset: int = 0
    ) -> list[SessionRow]:
        """Sessions, newest first, without their events."""
        columns = (
            "id, created_at, started_at, finished_at, status, scenario, lap_id, live,"
            " request_set, overrides, progress_t_s, duration_s, kpis, error, stopped, viewer,"
            " attempts"
        )
        where, args = ("WHERE status = ?", (status,)) if status else ("", ())
        return self._all(
            SessionRow,
            f"SELECT {columns} FROM sessions {where} ORDER BY created_at DESC, id"
            " LIMIT ? OFFSET ?",
            (*args, int(limit), int(offset)),
        )

    def count_sessions(self, status: Status) -> int:
        """Number of sessions in ``status``."""
        row = self._db().execute("SELECT COUNT(*) FROM sessions WHERE status = ?", (status,))
        return int(row.fetchone()[0])

    def mark_session_running(self, session_id: str) -> None:
        """``queued`` -> ``running`` with the start time."""
        with self.write("sessions") as db:
            db.execute(
                "UPDATE sessions SET status = ?, started_at = ?, progress_t_s = 0"
                " WHERE id = ? AND status = ?",
                (Status.RUNNING, time.time(), session_id, Status.QUEUED),
            )

    def set_session_progress(self, session_id: str, t_s: float) -> None:
        """Simulated time reached by a running session [s]."""
        with self.write("sessions") as db:
            db.execute(
                "UPDATE sessions SET progress_t_s = ? WHERE id = ? AND status = ?",
                (float(t_s), session_id, Status.RUNNING),
            )

    def finish_session(
        self, session_id: str, status: Status, *, error: str | None = None
    ) -> None:
        """End a session that produced nothing: ``failed`` or ``interrupted``, with why."""
        with self.write("sessions") as db:
            db.execute(
                "UPDATE sessions SET status = ?, finished_at = ?, error = ? WHERE id = ?",
                (status, time.time(), error, session_id),
            )

    def session_done(self, session_id: str, outcome: SessionOutcome) -> None:
        """End a session ``done``, with what it produced."""
        with self.write("sessions") as db:
            db.execute(
                "UPDATE sessions SET status = ?, finished_at = ?, kpis = ?, events = ?,"
                " parameter_changes = ?, duration_s = ?, progress_t_s = ?, error = NULL,"
                " stopped = ?, viewer = ? WHERE id = ?",
                (Status.DONE, time.time(), dumps(outcome.kpis), dumps(outcome.events),
                 dumps(outcome.parameter_changes), outcome.duration_s, outcome.duration_s,
                 int(outcome.stopped), dumps(outcome.viewer), session_id),
            )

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

    def requeue_session(self, session_id: str) -> SessionRow:
        """Reset an ``interrupted`` or ``failed`` session to ``queued`` (for a resubmit);
        returns its row. :class:`ConflictError` if it is in another status by then
        (a concurrent resubmit won)."""
        requeued = self.transition(
            "sessions", session_id, allowed=RESUBMITTABLE_STATUSES, to=Status.QUEUED,
            assign="started_at = NULL, finished_at = NULL, progress_t_s = NULL,"
            " duration_s = NULL, kpis = NULL, events = NULL, parameter_changes = NULL,"
            " error = NULL, stopped = 0, viewer = NULL, attempts = attempts + 1",
        )
        row = self.get_session(session_id)
        if not requeued:
            raise ConflictError(
                f"session is {row.status}; only interrupted or failed sessions are resubmitted"
            )
        return row

    # --- laps -------------------------------------------------------------------------

    def create_lap(
        self, lap_id: str, info: LapInfo, *, filename: str, size_bytes: int,
        sha256: str | None = None,
    ) -> LapRow:
        """Insert an uploaded lap (its file is already in place); returns its row.

        With ``sha256`` (of the file's content), a lap with the same content that was
        stored meanwhile wins: its row is returned and nothing is inserted (the caller
        removes its own file when the id is not ``lap_id``).
        """
        with self.write("laps") as db:
            if sha256 is not None:
                found = db.execute(
                    "SELECT lap_id FROM lap_hashes WHERE sha256 = ?", (sha256,)).fetchone()
                if found is not None:
                    return self.get_lap(found[0])
            db.execute(
                "INSERT INTO laps (id, created_at, filename, format, size_bytes, samples,"
                " duration_s, rate_hz, metadata, has_measured) VALUES (?,?,?,?,?,?,?,?,?,?)",
                (check_id("lap", lap_id), time.time(), filename, info.format, size_bytes,
                 info.samples, info.duration_s, info.rate_hz, dumps(info.metadata),
                 int(info.has_measured)),
            )
            if sha256 is not None:
                db.execute("INSERT INTO lap_hashes (sha256, lap_id) VALUES (?, ?)",
                           (sha256, lap_id))
        return self.get_lap(lap_id)

    def lap_by_content(self, sha256: str) -> LapRow | None:
        """The stored lap whose file has this SHA-256, if any."""
        rows = self._all(LapRow, "SELECT l.* FROM laps l JOIN lap_hashes h ON h.lap_id = l.id"
                                 " WHERE h.sha256 = ?", (sha256,))
        return rows[0] if rows else None

    def delete_lap(self, lap_id: str) -> None:
        """Delete a lap and its file; :class:`ConflictError` while a queued or running
        session or batch uses it (finished ones keep its id as their provenance)."""
        row = self.get_lap(lap_id)
        with self.write("laps") as db:
            used = db.execute(
                f"SELECT COUNT(*) FROM sessions WHERE lap_id = ? AND status IN ({_ACTIVE})",
                (lap_id,)).fetchone()[0]
            used += db.execute(
                f"SELECT COUNT(*) FROM batches WHERE status IN ({_ACTIVE})"
                " AND lap_ids LIKE ?", (f'%"{lap_id}"%',)).fetchone()[0]
            if used:
                raise ConflictError(
                    f"lap {lap_id} is used by {used} queued or running session(s) or batch(es)")
            db.execute("DELETE FROM lap_hashes WHERE lap_id = ?", (lap_id,))
            db.execute("DELETE FROM laps WHERE id = ?", (lap_id,))
        self.lap_file(lap_id, row.format).unlink(missing_ok=True)

    def set_session_labels(self, session_id: str, labels: SessionLabels) -> SessionLabels:
        """Store the name, tags and notes of a session (replacing them); returns them."""
        self.get_session(session_id)
        with self.write("sessions") as db:
            db.execute(
                "INSERT INTO session_labels (session_id, name, tags, notes) VALUES (?,?,?,?)"
                " ON CONFLICT (session_id) DO UPDATE SET name = excluded.name,"
                " tags = excluded.tags, notes = excluded.notes",
                (session_id, labels.name, dumps(list(labels.tags)), labels.notes),
            )
        return labels

    def session_labels(self, session_ids: Sequence[str]) -> dict[str, SessionLabels]:
        """The labels of those of ``session_ids`` that have any."""
        ids = [i for i in session_ids if is_id(i)]
        if not ids:
            return {}
        marks = ",".join("?" * len(ids))
        rows = self._db().execute(
            f"SELECT session_id, name, tags, notes FROM session_labels"
            f" WHERE session_id IN ({marks})", ids).fetchall()
        return {r[0]: SessionLabels(name=r[1], tags=tuple(json.loads(r[2])), notes=r[3])
                for r in rows}

    def delete_session(self, session_id: str) -> None:
        """Delete a session and its files; :class:`ConflictError` while it is queued or
        running."""
        self.get_session(session_id)
        with self.write("sessions") as db:
            gone = db.execute(
                f"DELETE FROM sessions WHERE id = ? AND status NOT IN ({_ACTIVE})",
                (session_id,)).rowcount
            if gone:
                db.execute("DELETE FROM session_labels WHERE session_id = ?", (session_id,))
        if not gone:
            raise ConflictError(
                f"session {session_id} is {self.get_session(session_id).status}:"
                " stop it or let it end first")
        shutil.rmtree(self._item("session", session_id), ignore_errors=True)

    def get_lap(self, lap_id: str) -> LapRow:
        """The lap's row; :class:`NotFoundError` if there is none."""
        return self._found(LapRow, "lap", lap_id, "SELECT * FROM laps WHERE id = ?")

    def find_laps(self, lap_ids: Sequence[str]) -> dict[str, LapRow]:
        """Rows of those of ``lap_ids`` that exist (malformed ids are just absent)."""
        ids = [i for i in lap_ids if is_id(i)]
        if not ids:
            return {}
        marks = ",".join("?" * len(ids))
        rows = self._all(LapRow, f"SELECT * FROM laps WHERE id IN ({marks})", ids)
        return {r.id: r for r in rows}

    def list_laps(self, *, limit: int = 100, offset: int = 0) -> list[LapRow]:
        """Laps, newest first."""
        return self._all(
            LapRow, "SELECT * FROM laps ORDER BY created_at DESC, id LIMIT ? OFFSET ?",
            (int(limit), int(offset)),
        )

    # --- batches ----------------------------------------------------------------------

    def create_batch(
        self,
        *,
        lap_ids: list[str],
        request_set: dict[str, Any],
        overrides: dict[str, Any],
        grid: dict[str, list[Any]],
        runs: list[tuple[str, dict[str, Any]]],
    ) -> BatchRow:
        """Insert a ``queued`` batch and its runs ``(lap_id, grid_point)``; returns its row."""
        batch_id = new_id()
        with self.write("batches") as db:
            db.execute(
                "INSERT INTO batches (id, created_at, status, lap_ids, request_set, overrides,"
                " grid, total) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (batch_id, time.time(), Status.QUEUED, dumps(lap_ids), dumps(request_set),
                 dumps(overrides), dumps(grid), len(runs)),
            )
            db.executemany(
                "INSERT INTO batch_runs (batch_id, idx, lap_id, grid_point, status)"
                " VALUES (?, ?, ?, ?, ?)",
                [(batch_id, k, lap, dumps(point), Status.QUEUED)
                 for k, (lap, point) in enumerate(runs)],
            )
        return self.get_batch(batch_id)

    def get_batch(self, batch_id: str) -> BatchRow:
        """The batch's row with ``done``/``failed`` counts; :class:`NotFoundError` if none."""
        return self._found(
            BatchRow, "batch", batch_id,
            f"SELECT b.*, {_BATCH_COUNTS} FROM batches b WHERE b.id = ?",
        )

    def list_batches(self, *, limit: int = 100, offset: int = 0) -> list[BatchRow]:
        """Batches, newest first, with their counts."""
        return self._all(
            BatchRow,
            f"SELECT b.*, {_BATCH_COUNTS} FROM batches b"
            " ORDER BY b.created_at DESC, b.id LIMIT ? OFFSET ?",
            (int(limit), int(offset)),
        )

    def batch_runs(self, batch_id: str) -> list[BatchRunRow]:
        """The runs of a batch in index order."""
        return self._all(
            BatchRunRow, "SELECT * FROM batch_runs WHERE batch_id = ? ORDER BY idx",
            (check_id("batch", batch_id),),
        )

    def batch_runs_page(self, batch_id: str, *, offset: int, limit: int) -> list[BatchRunRow]:
        """Runs ``offset`` to ``offset + limit - 1`` of a batch, in index order."""
        return self._all(
            BatchRunRow,
            "SELECT * FROM batch_runs WHERE batch_id = ? AND idx >= ? ORDER BY idx LIMIT ?",
            (check_id("batch", batch_id), int(offset), int(limit)),
        )

    def start_batch(self, batch_id: str) -> bool:
        """``queued`` -> ``running`` with the start time, only if it is still queued (a
        batch cancelled meanwhile stays ended); True if it started."""
        with self.write("batches") as db:
            changed = db.execute(
                "UPDATE batches SET status = ?, started_at = ? WHERE id = ? AND status = ?",
                (Status.RUNNING, time.time(), batch_id, Status.QUEUED),
            ).rowcount
        return bool(changed)

    def batch_table_file(self, batch_id: str) -> Path:
        """``batches/<id>/kpis.parquet``, the batch's KPI table (the directory is created)."""
        folder = self._item("batch", batch_id)
        folder.mkdir(exist_ok=True)
        return folder / "kpis.parquet"

    def set_batch_running(self, batch_id: str) -> None:
        """``queued`` -> ``running`` with the start time."""
        with self.write("batches") as db:
            db.execute(
                "UPDATE batches SET status = ?, started_at = ? WHERE id = ?",
                (Status.RUNNING, time.time(), batch_id),
            )

    def end_batch(self, batch_id: str, status: Status, *, error: str | None = None) -> bool:
        """End a batch that is still queued or running (the first end wins).

        Runs that did not finish are marked ``interrupted`` with ``error`` as their
        reason. Returns False if the batch had already ended.
        """
        with self.write("batches") as db:
            changed = db.execute(
                "UPDATE batches SET status = ?, finished_at = ?, error = ? WHERE id = ?"
                f" AND status IN ({_ACTIVE})",
                (status, time.time(), error, batch_id),
            ).rowcount
            if changed:
                db.execute(
                    "UPDATE batch_runs SET status = ?, error = ? WHERE batch_id = ?"
                    f" AND status IN ({_ACTIVE})",
                    (Status.INTERRUPTED, error or "the batch ended before this run", batch_id),
                )
        return bool(changed)

    def set_run_result(self, batch_id: str, index: int, result: RunResult) -> None:
        """The outcome of one run of a batch."""
        with self.write("batches") as db:
            db.execute(
                "UPDATE batch_runs SET status = ?, kpis = ?, events = ?, error = ?,"
                " finished_at = ? WHERE batch_id = ? AND idx = ?",
                (Status.DONE if result["ok"] else Status.FAILED, dumps(result["kpis"]),
                 dumps(result["events"]), result["error"], time.time(), batch_id, int(index)),
            )

    def requeue_batch(self, batch_id: str) -> BatchRow:
        """Queue an ``interrupted`` or ``failed`` batch again; its runs that did not finish
        go back to ``queued``. :class:`ConflictError` if it is in another status by then
        (a concurrent resubmit won)."""
        requeued = self.transition("batches", batch_id, allowed=RESUBMITTABLE_STATUSES,
                                   to=Status.QUEUED, assign="finished_at = NULL, error = NULL")
        if requeued:  # this call owns the batch now: nothing else moves its runs
            with self.write("batches") as db:
                db.execute(
                    "UPDATE batch_runs SET status = ?, error = NULL WHERE batch_id = ?"
                    f" AND status NOT IN ({_ENDED})",
                    (Status.QUEUED, batch_id),
                )
        row = self.get_batch(batch_id)
        if not requeued:
            raise ConflictError(
                f"batch is {row.status}; only interrupted or failed batches are resubmitted"
            )
        return row

    def delete_batch(self, batch_id: str) -> None:
        """Delete a batch that has ended, its runs and its files; :class:`ConflictError`
        while it is queued or running. The status is checked and the rows deleted in one
        write transaction, so of a delete and a concurrent resubmit one wins."""
        self.get_batch(batch_id)
        with self.write("batches") as db:
            row = db.execute("SELECT status FROM batches WHERE id = ?", (batch_id,)).fetchone()
            gone = row is not None and row[0] not in ACTIVE_STATUSES
            if gone:
                db.execute("DELETE FROM batch_runs WHERE batch_id = ?", (batch_id,))
                db.execute("DELETE FROM batches WHERE id = ?", (batch_id,))
        if row is None:
            raise NotFoundError("batch", batch_id)
        if not gone:
            raise ConflictError(f"batch {batch_id} is {row[0]}: cancel it or let it end first")
        shutil.rmtree(self._item("batch", batch_id), ignore_errors=True)

    # --- parameter defaults -----------------------------------------------------------

    def parameter_defaults(self) -> dict[str, Any]:
        """The stored overrides that new sessions start from."""
        rows = self._db().execute("SELECT name, value FROM parameter_defaults ORDER BY name")
        return {name: json.loads(value) for name, value in rows.fetchall()}

    def set_parameter_defaults(self, overrides: dict[str, Any]) -> None:
        """Replace the stored overrides."""
        with self.write("parameters") as db:
            db.execute("DELETE FROM parameter_defaults")
            db.executemany(
                "INSERT INTO parameter_defaults (name, value) VALUES (?, ?)",
                [(k, dumps(v)) for k, v in overrides.items()],
            )

    # --- recovery ---------------------------------------------------------------------

    def recover(self, reason: str = INTERRUPTED_REASON) -> dict[str, int]:
        """Mark work left ``queued``/``running`` by a previous process ``interrupted``.

        Files it left half-written are deleted (nothing writes while the server starts).
        Returns the number of sessions, batches and batch runs marked.
        """
        for kind in _WRITTEN:
            self.remove_partial_files(kind)
        now = time.time()
        with self.write("sessions", "batches") as db:
            sessions = db.execute(
                "UPDATE sessions SET status = ?, error = ?, finished_at = ?"
                f" WHERE status IN ({_ACTIVE})",
                (Status.INTERRUPTED, reason, now),
            ).rowcount
            runs = db.execute(
                f"UPDATE batch_runs SET status = ?, error = ? WHERE status IN ({_ACTIVE})",
                (Status.INTERRUPTED, reason),
            ).rowcount
            batches = db.execute(
                "UPDATE batches SET status = ?, error = ?, finished_at = ?"
                f" WHERE status IN ({_ACTIVE})",
                (Status.INTERRUPTED, reason, now),
            ).rowcount
        return {"sessions": sessions, "batches": batches, "batch_runs": runs}
