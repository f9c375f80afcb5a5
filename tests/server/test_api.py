"""Every route of the REST API against the real server, over HTTP.

The full life of a session (queued -> running -> done, KPIs, the MCAP read back with CRC
validation, CSV, RRD), sessions from uploaded laps (MCAP and CSV), parameter defaults,
and a batch of five generated laps across a parameter grid.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from pathlib import Path

import httpx
import numpy as np
from rerun.chunk import RrdReader
from server_harness import (
    ServerProcess,
    mcap_topics,
    upload,
    wait_batch,
    wait_session,
)

from bbw.sessions.io.message_schemas import TELEMETRY_FIELDS
from bbw.sessions.io.telemetry_mcap import read_telemetry_mcap

API_PATHS = {
    "/health", "/scenarios", "/parameters", "/sessions", "/sessions/{session_id}",
    "/sessions/{session_id}/telemetry.mcap", "/sessions/{session_id}/telemetry.csv",
    "/sessions/{session_id}/recording.rrd", "/sessions/{session_id}/parameters",
    "/sessions/{session_id}/stop", "/laps", "/laps/{lap_id}", "/batches",
    "/batches/{batch_id}",
}


def test_health_reports_version_engine_and_loop_lag(client: httpx.Client) -> None:
    health = client.get("/health").json()
    assert health["status"] == "ok"
    assert health["version"]
    assert health["engine"]["workers"] == 2
    assert health["viewer"] == {"enabled": False, "running": False}
    assert 0 <= health["max_loop_lag_ms"] < 10_000


def test_openapi_documents_every_route_with_units_and_bounds(client: httpx.Client) -> None:
    spec = client.get("/openapi.json").json()
    assert set(spec["paths"]) >= API_PATHS
    leaf = spec["components"]["schemas"]["ParameterSet"]["properties"]["plant.x_dz_mm"]
    assert (leaf["minimum"], leaf["maximum"]) == (0.0, 10.0)
    assert "[mm]" in leaf["description"]
    preset = spec["components"]["schemas"]["ParameterSet"]["properties"]["controller.preset"]
    assert set(preset["enum"]) == {"tuned", "paper"}
    assert client.get("/docs").status_code == 200


def test_dashboard_is_served_at_the_root_with_the_facts_of_the_service(
    client: httpx.Client,
) -> None:
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    block = re.search(r'<script type="application/json" id="bbw-facts">(.*?)</script>', page.text)
    assert block is not None
    facts = json.loads(block.group(1))
    # what the script knows is what the API says: the statuses of the OpenAPI document...
    spec = client.get("/openapi.json").json()["components"]["schemas"]
    assert facts["statuses"] == spec["Status"]["enum"]
    assert set(facts["active"]) == {"queued", "running"}
    assert set(facts["resubmittable"]) == {"interrupted", "failed"}
    assert facts["parameter_kinds"] == spec["ParameterKind"]["enum"]
    # ...the session links and the KPIs a session has
    assert [f["link"] for f in facts["session_files"]] == list(
        spec["SessionLinks"]["properties"])
    kpis = {key for key, _, _ in facts["kpi_columns"]}
    assert kpis == {"mse_bar2", "max_overshoot_pct", "mean_delay_ms",
                    "max_dead_zone_crossing_ms", "faults"}
    events = {key for key, _, _ in facts["event_kpi_columns"]}
    assert events <= set(spec["BrakingEventPublic"]["properties"])


def test_scenarios_are_the_built_in_ones(client: httpx.Client) -> None:
    names = [s["name"] for s in client.get("/scenarios").json()]
    assert {"step", "sweep", "lap", "stint", "adaptation", "knock-off", "ramp"} <= set(names)


def test_parameter_defaults_get_put_patch_and_reach_new_sessions(client: httpx.Client) -> None:
    rows = {r["name"]: r for r in client.get("/parameters").json()["parameters"]}
    assert rows["plant.x_dz_mm"]["unit"] == "mm" and rows["plant.x_dz_mm"]["type"] == "float"
    assert rows["scenario.laps"]["type"] == "int"
    try:
        put = client.put("/parameters", json={"set": {"plant.x_dz_mm": 2.1}}).json()
        assert put["overrides"] == {"plant.x_dz_mm": 2.1}
        patched = client.patch("/parameters", json={"set": {"estimator.forgetting": 0.99}})
        assert patched.json()["overrides"] == {
            "plant.x_dz_mm": 2.1, "estimator.forgetting": 0.99}
        got = {r["name"]: r for r in client.get("/parameters").json()["parameters"]}
        assert got["plant.x_dz_mm"]["value"] == 2.1 and got["plant.x_dz_mm"]["builtin"] == 2.0
        session = client.post("/sessions", json={
            "scenario": "step", "set": {"estimator.forgetting": 0.999}}).json()
        assert session["set"] == {"estimator.forgetting": 0.999}
        assert session["overrides"] == {"plant.x_dz_mm": 2.1, "estimator.forgetting": 0.999}
        removed = client.patch("/parameters", json={"set": {"estimator.forgetting": None}})
        assert removed.json()["overrides"] == {"plant.x_dz_mm": 2.1}
        wait_session(client, session["id"])
    finally:
        assert client.put("/parameters", json={"set": {}}).json()["overrides"] == {}


def test_full_life_of_a_session(client: httpx.Client, tmp_path: Path) -> None:
    created = client.post("/sessions", json={"scenario": "lap"})
    assert created.status_code == 202
    session = created.json()
    assert session["status"] == "queued" and session["kpis"] is None
    statuses = ["queued"]
    done = wait_session(client, session["id"], statuses=statuses)
    assert done["status"] == "done", done["error"]
    assert [s for s in statuses if s != "queued"] in (["running", "done"], ["done"])
    assert done["created_at"] <= done["started_at"] <= done["finished_at"]
    kpis = done["kpis"]
    assert kpis["braking_events"] == len(done["events"]) >= 5
    assert math.isclose(kpis["duration_s"], done["duration_s"])
    assert done["events"][0]["event"] == 0 and done["events"][0]["mse_bar2"] >= 0

    raw = client.get(done["links"]["telemetry_mcap"])
    assert raw.status_code == 200
    assert session["id"] in raw.headers["content-disposition"]
    topics = mcap_topics(raw.content)
    assert len(topics["/bbw/telemetry"]) == round(done["duration_s"] * 200)
    assert len(topics["/bbw/events"]) == len(done["events"])
    path = tmp_path / "session.mcap"
    path.write_bytes(raw.content)
    tel = read_telemetry_mcap(path)
    assert tel.session["scenario"] == "lap"
    assert [e["event"] for e in tel.events] == [e["event"] for e in done["events"]]

    text = client.get(done["links"]["telemetry_csv"]).text
    rows = list(csv.reader(io.StringIO(text)))
    assert tuple(rows[0]) == tuple(TELEMETRY_FIELDS)
    assert len(rows) - 1 == len(tel)
    p_bar = np.array([float(r[TELEMETRY_FIELDS.index("p_bar")]) for r in rows[1:]])
    np.testing.assert_allclose(p_bar, tel.columns["p_bar"], rtol=1e-9, atol=1e-12)

    rrd = tmp_path / "recording.rrd"
    rrd.write_bytes(client.get(done["links"]["recording_rrd"]).content)
    assert [r.recording_id for r in RrdReader(rrd).recordings()] == [session["id"]]
    listed = {s["id"]: s for s in client.get("/sessions").json()}
    assert listed[session["id"]]["status"] == "done"
    assert "events" not in listed[session["id"]]


def test_session_list_filters_and_pages(client: httpx.Client) -> None:
    for _ in range(2):
        wait_session(client, client.post("/sessions", json={"scenario": "step"}).json()["id"])
    done = client.get("/sessions", params={"status": "done", "limit": 2}).json()
    assert len(done) == 2 and {s["status"] for s in done} == {"done"}
    assert done[0]["created_at"] >= done[1]["created_at"]
    second = client.get("/sessions", params={"status": "done", "limit": 1, "offset": 1}).json()
    assert second[0]["id"] == done[1]["id"]


def test_uploaded_laps_mcap_and_csv_run_as_sessions(
    client: httpx.Client, lap_files: list[Path]
) -> None:
    mcap_lap = upload(client, lap_files[0])
    assert mcap_lap.status_code == 201, mcap_lap.text
    lap = mcap_lap.json()
    assert lap["format"] == "mcap" and lap["metadata"]["track"] == "valle"
    assert math.isclose(lap["duration_s"], 10.0, abs_tol=0.01) and lap["rate_hz"] > 400
    csv_lap = upload(client, lap_files[-1]).json()
    assert csv_lap["format"] == "csv" and csv_lap["samples"] == lap["samples"]
    assert client.get(f"/laps/{lap['id']}").json() == lap
    assert {lap["id"], csv_lap["id"]} <= {x["id"] for x in client.get("/laps").json()}

    kpis = []
    for lap_id in (lap["id"], csv_lap["id"]):
        session = client.post("/sessions", json={"lap_id": lap_id}).json()
        assert session["lap_id"] == lap_id and session["scenario"] is None
        done = wait_session(client, session["id"])
        assert done["status"] == "done", done["error"]
        assert done["kpis"]["braking_events"] >= 1
        kpis.append(done["kpis"])
    # the same samples as MCAP and as CSV give the same run
    assert kpis[0]["mse_bar2"] == kpis[1]["mse_bar2"]


def test_batch_of_five_generated_laps(
    client: httpx.Client, server: ServerProcess, lap_files: list[Path], tmp_path: Path
) -> None:
    lap_ids = [upload(client, path).json()["id"] for path in lap_files[:5]]
    grid = {"plant.x_dz_mm": [2.0, 2.3]}
    created = client.post("/batches", json={"lap_ids": lap_ids, "grid": grid,
                                            "set": {"estimator.forgetting": 0.998}})
    assert created.status_code == 202, created.text
    batch = created.json()
    assert batch["total"] == 10 and batch["status"] == "queued"
    progress: list[int] = []
    done = wait_batch(client, batch["id"], progress=progress)
    assert done["status"] == "done", done["error"]
    assert progress == sorted(progress) and progress[-1] == 10
    assert done["done"] == 10 and done["failed"] == 0 and done["progress"] == 1.0
    assert [r["index"] for r in done["results"]] == list(range(10))
    for run in done["results"]:
        assert run["status"] == "done" and run["kpis"]["braking_events"] >= 1
    assert [r["lap_id"] for r in done["results"][:2]] == [lap_ids[0]] * 2
    assert [r["grid_point"] for r in done["results"][:2]] == [
        {"plant.x_dz_mm": 2.0}, {"plant.x_dz_mm": 2.3}]

    summary = done["summary"]
    assert [p["label"] for p in summary["grid_points"]] == [
        "plant.x_dz_mm=2.0", "plant.x_dz_mm=2.3"]
    worst = summary["worst_events"]
    assert worst and [e["mse_bar2"] for e in worst] == sorted(
        (e["mse_bar2"] for e in worst), reverse=True)
    assert {e["lap_id"] for e in worst} <= set(lap_ids)

    run = done["results"][3]
    raw = client.get(run["telemetry_mcap"])
    assert raw.status_code == 200
    topics = mcap_topics(raw.content)
    assert len(topics["/bbw/telemetry"]) == 2000
    assert batch["id"] in {b["id"] for b in client.get("/batches").json()}
    files = sorted(p.name for p in (server.data_dir / "batches" / batch["id"]).iterdir())
    assert files == sorted([*(f"{k}.mcap" for k in range(10)), "kpis.parquet"])
