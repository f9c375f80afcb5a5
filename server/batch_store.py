"""The batches and their runs in the store (:class:`BatchStore`)."""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Any

from bbw.server.db import (
    check_id,
    dumps,
    new_id,
)
from bbw.server.errors import ConflictError, NotFoundError
from bbw.server.records import (
    ACTIVE_STATUSES,
    RESUBMITTABLE_STATUSES,
    BatchRow,
    BatchRunRow,
    RunResult,
    Status,
)
from bbw.server.store_core import _ACTIVE, _ENDED, StoreCore

__all__ = ["BatchStore"]

#: The counts of a batch's runs that :class:`BatchRow` carries.
_BATCH_COUNTS = (
    f"(SELECT COUNT(*) FROM batch_runs r WHERE r.batch_id = b.id AND r.status IN ({_ENDED}))"
    " AS done, (SELECT COUNT(*) FROM batch_runs r WHERE r.batch_id = b.id"
    f" AND r.status = '{Status.FAILED.value}') AS failed"
)


class BatchStore(StoreCore):
    """Batches and batch runs: created, paged, started, ended, requeued, deleted."""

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
        with self.write("batches", ongoing=True) as db:
            db.execute(
                "UPDATE batches SET status = ?, started_at = ? WHERE id = ?",
                (Status.RUNNING, time.time(), batch_id),
            )

    def end_batch(self, batch_id: str, status: Status, *, error: str | None = None,
                  only_running: bool = False) -> bool:
        """End a batch that is still queued or running (the first end wins).

        Runs that did not finish are marked ``interrupted`` with ``error`` as their
        reason. Returns False if the batch had already ended. ``only_running``: end it
        only if it is ``running`` (the batch's own process ending: a batch cancelled and
        then resubmitted is ``queued`` again, and its old process must not end that).
        """
        ending = Status.RUNNING.value if only_running else None
        with self.write("batches", ongoing=only_running) as db:
            changed = db.execute(
                "UPDATE batches SET status = ?, finished_at = ?, error = ? WHERE id = ?"
                + (f" AND status = '{ending}'" if ending else f" AND status IN ({_ACTIVE})"),
                (status, time.time(), error, batch_id),
            ).rowcount
            if changed:
                db.execute(
                    "UPDATE batch_runs SET status = ?, error = ? WHERE batch_id = ?"
                    f" AND status IN ({_ACTIVE})",
                    (Status.INTERRUPTED, error or "the batch ended before this run", batch_id),
                )
        return bool(changed)

    def set_run_result(self, batch_id: str, index: int, result: RunResult) -> bool:
        """The outcome of one run of a batch, if that run is still queued or running.

        A run the batch's end has already marked ``interrupted`` keeps that status: a
        result still in the pipe when a batch is cancelled is dropped, so a cancelled
        batch's count stops at the cancel. Returns True if the result was stored.
        """
        with self.write("batches", ongoing=True) as db:
            changed = db.execute(
                "UPDATE batch_runs SET status = ?, kpis = ?, events = ?, error = ?,"
                f" finished_at = ? WHERE batch_id = ? AND idx = ? AND status IN ({_ACTIVE})",
                (Status.DONE if result["ok"] else Status.FAILED, dumps(result["kpis"]),
                 dumps(result["events"]), result["error"], time.time(), batch_id, int(index)),
            ).rowcount
        return bool(changed)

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
