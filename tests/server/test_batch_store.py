"""The batch tables' rules that the batch process relies on, against a real SQLite file.

A cancel ends a batch in the store before its process has stopped: results still in the
pipe then must not land, or a cancelled batch's ``done`` count keeps climbing after the
cancel (seen on CI: 34 at the cancel, 40 two seconds later).
"""

from __future__ import annotations

from pathlib import Path

from bbw.server.records import RunResult
from bbw.server.store import Store
from bbw.server.store_core import Status

_OK: RunResult = {"ok": True, "error": None, "kpis": {"rise_ms": 20.0}, "events": []}


def _batch(store: Store, runs: int) -> str:
    lap_id = "a" * 32
    return store.create_batch(lap_ids=[lap_id], request_set={}, overrides={}, grid={},
                              runs=[(lap_id, {}) for _ in range(runs)]).id


def test_a_result_after_the_batch_ended_is_dropped_and_lands_after_a_resubmit(
    tmp_path: Path,
) -> None:
    store = Store(tmp_path)
    batch_id = _batch(store, 3)
    assert store.start_batch(batch_id)
    assert store.set_run_result(batch_id, 0, _OK)
    assert store.end_batch(batch_id, Status.INTERRUPTED, error="cancelled by request")

    assert not store.set_run_result(batch_id, 1, _OK)  # still in the pipe at the cancel
    row = store.get_batch(batch_id)
    assert (row.status, row.done) == (Status.INTERRUPTED, 1)
    statuses = [run.status for run in store.batch_runs(batch_id)]
    assert statuses == [Status.DONE, Status.INTERRUPTED, Status.INTERRUPTED]

    store.requeue_batch(batch_id)  # the finished run is kept, the others run again
    assert [run.status for run in store.batch_runs(batch_id)] == [
        Status.DONE, Status.QUEUED, Status.QUEUED]
    assert store.set_run_result(batch_id, 1, _OK)
    assert store.get_batch(batch_id).done == 2
