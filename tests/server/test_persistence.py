"""Accepted work survives the server: a clean restart, and a SIGKILL during a batch.

After a restart everything is listed as it was; the telemetry of finished work reads back
byte for byte with its CRCs valid; work that was cut off says ``interrupted`` with the
reason and runs again on resubmit; the database passes ``PRAGMA integrity_check``; and no
process of the killed server outlives it.

The SIGKILL lands while a batch, a live session and whole sessions run: the server gets
no chance to finish anything. What it had recorded as ``done`` must then be whole on
disk (files are written aside and renamed into place, and the database row is committed
after), and what it had not finished must be marked, not lost.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Callable
from pathlib import Path

import httpx
import pytest
from server_harness import (
    ServerProcess,
    check_session_files,
    mcap_topics,
    partial_files,
    stopped_cleanly,
    upload,
    wait_batch,
    wait_session,
    wait_until,
)

#: long-running: `make test-slow` (and CI) runs it, not the quick `make test`
pytestmark = pytest.mark.slow


def _integrity(data_dir: Path) -> str:
    with sqlite3.connect(data_dir / "bbw.sqlite3") as db:
        return db.execute("PRAGMA integrity_check").fetchone()[0]


def _snapshot(client: httpx.Client) -> dict:
    return {
        "sessions": {s["id"]: s for s in client.get("/sessions").json()},
        "laps": client.get("/laps").json(),
        "batches": client.get("/batches").json(),
        "parameters": client.get("/parameters").json()["overrides"],
    }


def test_clean_restart_keeps_everything(
    make_server: Callable[..., ServerProcess], lap_files: list[Path],
    tmp_path_factory: object,
) -> None:
    first = make_server()
    with first.client() as client:
        client.put("/parameters", json={"set": {"estimator.forgetting": 0.997}})
        lap = upload(client, lap_files[2]).json()
        whole = client.post("/sessions", json={"lap_id": lap["id"]}).json()
        assert wait_session(client, whole["id"])["status"] == "done"
        batch = client.post("/batches", json={"lap_ids": [lap["id"]]}).json()
        assert wait_batch(client, batch["id"])["status"] == "done"
        live = client.post("/sessions", json={"scenario": "lap", "live": True}).json()
        wait_until(lambda: client.get(f"/sessions/{live['id']}").json(),
                   lambda s: (s["progress_t_s"] or 0) > 0.2, timeout_s=30)
        before = _snapshot(client)
        mcap = client.get(f"/sessions/{whole['id']}/telemetry.mcap").content
    assert stopped_cleanly(first.stop())
    assert first.leftovers() == [], "a process outlived the server"

    second = make_server(first.data_dir)
    with second.client() as client:
        after = _snapshot(client)
        assert after["laps"] == before["laps"]
        assert after["batches"][0]["status"] == "done"
        assert after["parameters"] == {"estimator.forgetting": 0.997}
        assert after["sessions"][whole["id"]] == before["sessions"][whole["id"]]
        # the live session was stopped cleanly by the shutdown, with its files
        stopped = after["sessions"][live["id"]]
        assert stopped["status"] == "done" and stopped["stopped"]
        assert client.get(f"/sessions/{live['id']}/telemetry.mcap").status_code == 200
        assert client.get(f"/sessions/{whole['id']}/telemetry.mcap").content == mcap
        detail = client.get(f"/batches/{batch['id']}").json()
        assert detail["results"][0]["status"] == "done"
    assert stopped_cleanly(second.stop())
    assert _integrity(first.data_dir) == "ok"


def test_sigkill_during_a_batch_then_restart(
    make_server: Callable[..., ServerProcess], full_lap_files: list[Path]
) -> None:
    server = make_server(workers=2)
    grid = {"plant.x_dz_mm": [2.0, 2.2]}
    with server.client() as client:
        lap_ids = [upload(client, path).json()["id"] for path in full_lap_files]
        finished = client.post("/sessions", json={"scenario": "step"}).json()
        from_lap = client.post("/sessions", json={"lap_id": lap_ids[0]}).json()
        assert wait_session(client, finished["id"])["status"] == "done"
        assert wait_session(client, from_lap["id"])["status"] == "done"
        stopped = client.post("/sessions", json={"scenario": "step", "live": True}).json()
        wait_until(lambda: client.get(f"/sessions/{stopped['id']}").json(),
                   lambda s: (s["progress_t_s"] or 0) > 0.5, timeout_s=30)
        assert client.post(f"/sessions/{stopped['id']}/stop").json()["status"] == "done"
        mcap = client.get(f"/sessions/{finished['id']}/telemetry.mcap").content
        batch = client.post("/batches", json={"lap_ids": lap_ids, "grid": grid}).json()
        live = client.post("/sessions", json={"scenario": "lap", "live": True}).json()
        midway = wait_until(
            lambda: client.get(f"/batches/{batch['id']}").json(),
            lambda b: b["done"] >= 1 or b["status"] not in ("queued", "running"),
            timeout_s=60, interval_s=0.02,
        )
        assert midway["status"] == "running" and midway["done"] < midway["total"], midway
        # whole sessions in the pool at the kill (each ~1 s: a 100 s lap and its files)
        whole = [client.post("/sessions", json={"scenario": "lap"}).json() for _ in range(3)]
        wait_until(lambda: client.get("/health").json()["engine"],
                   lambda e: e["sessions_running"] == 2, timeout_s=30, interval_s=0.02)
        done_before = [s for s in client.get("/sessions").json() if s["status"] == "done"]
        assert {s["id"] for s in done_before} == {finished["id"], from_lap["id"], stopped["id"]}
        server.remember_children()
    server.kill()
    assert server.leftovers(wait_s=10.0) == [], "a process outlived the killed server"
    # as the kill left them, before a new server touches anything
    assert _integrity(server.data_dir) == "ok"
    for session in done_before:
        check_session_files(server.data_dir / "sessions" / session["id"], session["id"],
                            session["duration_s"])

    again = make_server(server.data_dir, workers=2)
    with again.client() as client:
        assert {x["id"] for x in client.get("/laps").json()} == set(lap_ids)
        sessions = {s["id"]: s for s in client.get("/sessions").json()}
        assert sessions[finished["id"]]["status"] == "done"
        assert client.get(f"/sessions/{finished['id']}/telemetry.mcap").content == mcap
        assert len(mcap_topics(mcap)["/bbw/telemetry"]) == 640
        cut = sessions[live["id"]]
        assert cut["status"] == "interrupted" and "server stopped" in cut["error"]
        for session in done_before:
            assert sessions[session["id"]] == session
        for session in whole:
            cut = sessions[session["id"]]
            assert cut["status"] == "interrupted" and "server stopped" in cut["error"], cut

        detail = client.get(f"/batches/{batch['id']}").json()
        assert detail["status"] == "interrupted" and "server stopped" in detail["error"]
        statuses = [r["status"] for r in detail["results"]]
        assert set(statuses) <= {"done", "interrupted"} and "interrupted" in statuses
        finished_runs = [r for r in detail["results"] if r["status"] == "done"]
        assert len(finished_runs) >= 1
        for run in finished_runs:
            topics = mcap_topics(client.get(run["telemetry_mcap"]).content)
            assert len(topics["/bbw/telemetry"]) > 10_000  # ~100 s at 200 Hz
        assert _integrity(server.data_dir) == "ok"
        assert list((server.data_dir / "tmp").iterdir()) == []
        assert partial_files(server.data_dir) == []  # what the kill cut short is cleared

        resubmitted = client.post(f"/batches/{batch['id']}/resubmit")
        assert resubmitted.status_code == 202, resubmitted.text
        complete = wait_batch(client, batch["id"], timeout_s=120)
        assert complete["status"] == "done" and complete["done"] == complete["total"] == 10
        kept = {r["index"]: r["kpis"] for r in complete["results"]}
        assert all(kept[r["index"]] == r["kpis"] for r in finished_runs)

        for session in whole:
            assert client.post(f"/sessions/{session['id']}/resubmit").status_code == 202
        rerun_whole = [wait_session(client, s["id"], timeout_s=120) for s in whole]
        assert all(s["status"] == "done" and s["attempts"] == 2 for s in rerun_whole)
        check_session_files(server.data_dir / "sessions" / whole[0]["id"], whole[0]["id"],
                            rerun_whole[0]["duration_s"])

        rerun = client.post(f"/sessions/{live['id']}/resubmit").json()
        assert rerun["status"] == "queued" and rerun["attempts"] == 2 and rerun["live"]
        wait_until(lambda: client.get(f"/sessions/{live['id']}").json(),
                   lambda s: (s["progress_t_s"] or 0) > 0.1, timeout_s=30)
        assert client.post(f"/sessions/{live['id']}/stop").json()["status"] == "done"
    assert stopped_cleanly(again.stop())
