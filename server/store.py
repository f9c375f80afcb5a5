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
import time
from collections.abc import Sequence
from typing import Any

from bbw.server.batch_store import BatchStore
from bbw.server.db import (
    INTERRUPTED_REASON,
    check_id,
    dumps,
    is_id,
    new_id,
)
from bbw.server.errors import ConflictError
from bbw.server.records import (
    RESUBMITTABLE_STATUSES,
    LapInfo,
    LapRow,
    SessionLabels,
    SessionOutcome,
    SessionRow,
    Status,
)
from bbw.server.store_core import _ACTIVE, _WRITTEN

__all__ = ["INTERRUPTED_REASON", "Store", "check_id", "new_id"]


class Store(BatchStore):
    """The database and file layout of one data directory: sessions, laps, batches
    (:class:`~bbw.server.batch_store.BatchStore`) and parameter defaults.

    Parameters
    ----------
    data_dir : Path
        Created if missing.
    """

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
        """The session's row; :class:`~bbw.server.errors.NotFoundError` if there is none."""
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
        with self.write("sessions", ongoing=True) as db:
            db.execute(
                "UPDATE sessions SET status = ?, started_at = ?, progress_t_s = 0"
                " WHERE id = ? AND status = ?",
                (Status.RUNNING, time.time(), session_id, Status.QUEUED),
            )

    def set_session_progress(self, session_id: str, t_s: float) -> None:
        """Simulated time reached by a running session [s]."""
        with self.write("sessions", ongoing=True) as db:
            db.execute(
                "UPDATE sessions SET progress_t_s = ? WHERE id = ? AND status = ?",
                (float(t_s), session_id, Status.RUNNING),
            )

    def finish_session(
        self, session_id: str, status: Status, *, error: str | None = None
    ) -> None:
        """End a session that produced nothing: ``failed`` or ``interrupted``, with why."""
        with self.write("sessions", ongoing=True) as db:
            db.execute(
                "UPDATE sessions SET status = ?, finished_at = ?, error = ? WHERE id = ?",
                (status, time.time(), error, session_id),
            )

    def session_done(self, session_id: str, outcome: SessionOutcome) -> None:
        """End a session ``done``, with what it produced."""
        with self.write("sessions", ongoing=True) as db:
            db.execute(
                "UPDATE sessions SET status = ?, finished_at = ?, kpis = ?, events = ?,"
                " parameter_changes = ?, duration_s = ?, progress_t_s = ?, error = NULL,"
                " stopped = ?, viewer = ? WHERE id = ?",
                (Status.DONE, time.time(), dumps(outcome.kpis), dumps(outcome.events),
                 dumps(outcome.parameter_changes), outcome.duration_s, outcome.duration_s,
                 int(outcome.stopped), dumps(outcome.viewer), session_id),
            )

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
        """The lap's row; :class:`~bbw.server.errors.NotFoundError` if there is none."""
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
