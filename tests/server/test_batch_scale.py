"""Batches at scale against the real server: a 10,000-run batch is submitted without
blocking the event loop, its status is paged and cheap, it is cancelled atomically (one
winner, 409 for the others), and every batch offers its per-event KPI table as Parquet."""

from __future__ import annotations

import io
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pandas as pd
import pytest
from server_harness import ServerProcess, upload, wait_batch, wait_until

#: the event loop's longest stall allowed [ms]: the loop monitor ticks every 10 ms and
#: a worker thread holding the GIL yields it every 5 ms; today's 1.4 s is far above
MAX_LOOP_LAG_MS = 250.0
#: a page of 100 runs of a 10,000-run batch, rendered in a thread [s] (0.2-0.4 s before,
#: for all runs, on the loop)
MAX_PAGE_S = 0.5


def _grid_10k() -> dict[str, list[float]]:
    return {"plant.x_dz_mm": [round(1.0 + 0.02 * k, 2) for k in range(100)],
            "plant.spring_n_per_m": [2000.0 + 20.0 * k for k in range(100)]}


@pytest.mark.slow
def test_a_10000_run_batch_is_submitted_paged_and_cancelled_without_blocking_the_loop(
    make_server: Callable[..., ServerProcess], lap_files: list[Path]
) -> None:
    server = make_server()
    with server.client() as client:
        lap_id = upload(client, lap_files[0]).json()["id"]
        time.sleep(11.0)  # let the monitor's 10 s window forget the server's start
        assert client.get("/health").json()["recent_max_loop_lag_ms"] < MAX_LOOP_LAG_MS

        start = time.perf_counter()
        created = client.post("/batches", json={"lap_ids": [lap_id], "grid": _grid_10k()})
        post_s = time.perf_counter() - start
        assert created.status_code == 202, created.text
        batch = created.json()
        assert batch["total"] == 10_000 and len(batch["results"]) == 100
        assert [r["index"] for r in batch["results"]] == list(range(100))

        start = time.perf_counter()
        page = client.get(f"/batches/{batch['id']}", params={"offset": 9990, "limit": 50})
        page_s = time.perf_counter() - start
        assert page.status_code == 200, page.text
        body = page.json()
        assert [r["index"] for r in body["results"]] == list(range(9990, 10_000))
        assert body["offset"] == 9990 and body["limit"] == 50
        last = body["results"][-1]["grid_point"]
        assert last == {"plant.x_dz_mm": 2.98, "plant.spring_n_per_m": 3980.0}
        assert page_s < MAX_PAGE_S, f"a page took {page_s:.2f} s"

        health = client.get("/health").json()
        assert health["recent_max_loop_lag_ms"] < MAX_LOOP_LAG_MS, (health, post_s)

        wait_until(lambda: client.get(f"/batches/{batch['id']}", params={"limit": 1}).json(),
                   lambda b: b["done"] >= 1, timeout_s=60)
        with ThreadPoolExecutor(10) as pool:
            answers = list(pool.map(
                lambda _: client.post(f"/batches/{batch['id']}/cancel"), range(10)))
        codes = sorted(a.status_code for a in answers)
        assert codes == [200] + [409] * 9, [a.text for a in answers]
        assert "only a queued or running batch is cancelled" in next(
            a.json()["detail"] for a in answers if a.status_code == 409)
        ended = client.get(f"/batches/{batch['id']}", params={"limit": 1}).json()
        assert ended["status"] == "interrupted" and ended["error"] == "cancelled by request"
        time.sleep(2.0)  # the batch process has been stopped: nothing more finishes
        later = client.get(f"/batches/{batch['id']}", params={"limit": 1}).json()
        assert later["done"] == ended["done"] < 10_000
        tail = client.get(f"/batches/{batch['id']}", params={"offset": 9999}).json()
        assert tail["results"][0]["status"] == "interrupted"
        lag_ms = client.get("/health").json()["recent_max_loop_lag_ms"]
        assert lag_ms < MAX_LOOP_LAG_MS, lag_ms
        print(f"10,000 runs: POST {post_s:.2f} s, page {page_s:.3f} s, loop lag <= {lag_ms} ms")


def test_the_kpi_table_of_a_batch_downloads_as_parquet(
    make_server: Callable[..., ServerProcess], lap_files: list[Path]
) -> None:
    server = make_server()
    with server.client() as client:
        lap_ids = [upload(client, path).json()["id"] for path in lap_files[:2]]
        created = client.post("/batches", json={
            "lap_ids": lap_ids, "grid": {"plant.x_dz_mm": [1.8, 2.4]}})
        assert created.status_code == 202, created.text
        done = wait_batch(client, created.json()["id"], timeout_s=120)
        assert done["status"] == "done", done
        answer = client.get(f"/batches/{done['id']}/kpis.parquet")
        assert answer.status_code == 200, answer.text
        frame = pd.read_parquet(io.BytesIO(answer.content))
        events = sum(r["kpis"]["braking_events"] for r in done["results"])
        assert len(frame) == events and frame["ok"].all()
        assert set(frame["source"]) == set(lap_ids)
        assert set(frame["file_name"]) == {p.name for p in lap_files[:2]}
        assert set(frame["track"]) == {"valle"}
        assert sorted(set(frame["grid.plant.x_dz_mm"])) == [1.8, 2.4]
        assert frame["telemetry"].notna().all()  # 4 runs: all among the 10 worst kept
        link = frame["telemetry"].iloc[0]
        assert client.get(link).status_code == 200
        assert client.post(f"/batches/{done['id']}/cancel").status_code == 409
        assert client.get("/batches/0123456789abcdef0123456789abcdef/kpis.parquet"
                          ).status_code == 404


def test_bad_page_parameters_are_a_422(make_server: Callable[..., ServerProcess]) -> None:
    server = make_server()
    with server.client() as client:
        for params in ({"offset": -1}, {"limit": 0}, {"limit": 1001}):
            answer = client.get("/batches/0123456789abcdef0123456789abcdef", params=params)
            assert answer.status_code == 422, (params, answer.text)
