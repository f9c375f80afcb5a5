"""Batches on a Dask scheduler named in the settings (``BBW_DASK_SCHEDULER``): the same
engine as ``bbw replay --scheduler``, with the workers reading and writing the data
directory themselves."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import distributed
import pytest
from server_harness import ServerProcess, mcap_topics, upload, wait_batch

#: long-running: `make test-slow` (and CI) runs it, not the quick `make test`
pytestmark = pytest.mark.slow



@pytest.fixture(scope="module")
def scheduler() -> Iterator[str]:
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
        host="127.0.0.1",
    ) as cluster:
        yield cluster.scheduler_address


def test_batch_runs_on_the_dask_scheduler(
    make_server: Callable[..., ServerProcess], scheduler: str, lap_files: list[Path]
) -> None:
    server = make_server(dask_scheduler=scheduler)
    with server.client() as client:
        lap_ids = [upload(client, path).json()["id"] for path in lap_files[:2]]
        batch = client.post("/batches", json={"lap_ids": lap_ids,
                                              "grid": {"estimator.enabled": [True, False]}})
        assert batch.status_code == 202, batch.text
        done = wait_batch(client, batch.json()["id"], timeout_s=120)
        assert done["status"] == "done", done
        assert [r["status"] for r in done["results"]] == ["done"] * 4
        raw = client.get(done["results"][-1]["telemetry_mcap"]).content
        assert len(mcap_topics(raw)["/bbw/telemetry"]) == 2000
