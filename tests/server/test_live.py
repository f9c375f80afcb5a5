"""Live sessions over HTTP: wall-clock pace, a parameter change mid-run, stop.

The change (the plant's current limit, 10 A -> 3 A, before the 5 -> 10 bar step of the
``step`` scenario at 2.2 s) must apply at the chunk boundary that follows the request,
show in the telemetry MCAP's ``/bbw/parameter_changes`` at that time, limit the measured
current from then on, slow the later step (KPIs), and appear in the recording's events.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import httpx
import numpy as np
from rerun.chunk import RrdReader
from server_harness import mcap_topics, upload, wait_session, wait_until

from bbw.sessions.io.telemetry_mcap import read_telemetry_mcap

CHUNK_S = 0.05  # BBW_LIVE_CHUNK_TICKS=10 at 200 Hz
LIMIT_A = 3.0


def _running_past(client: httpx.Client, session_id: str, t_s: float) -> dict:
    return wait_until(
        lambda: client.get(f"/sessions/{session_id}").json(),
        lambda s: s["status"] != "queued" and (s["progress_t_s"] or 0) >= t_s
        or s["status"] not in ("queued", "running"),
        timeout_s=30.0, interval_s=0.02,
    )


def _event_texts(path: Path) -> list[str]:
    texts = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == "/events":
            batch = chunk.to_record_batch()
            if "TextLog:text" in batch.schema.names:
                texts += [t[0] for t in batch.column("TextLog:text").to_pylist()]
    return texts


def test_parameter_change_mid_run_reaches_telemetry_kpis_and_recording(
    client: httpx.Client, tmp_path: Path
) -> None:
    baseline = client.post("/sessions", json={"scenario": "step"}).json()
    started = time.monotonic()
    session = client.post("/sessions", json={"scenario": "step", "live": True}).json()
    assert session["live"] and session["status"] == "queued"
    sid = session["id"]

    first = _running_past(client, sid, 0.6)
    assert first["status"] == "running", first
    assert client.get(f"/sessions/{sid}/telemetry.mcap").status_code == 409
    before = client.get(f"/sessions/{sid}").json()["progress_t_s"]
    assert before >= first["progress_t_s"]  # progress moves on while it runs
    # wall-clock pace: the simulated time cannot be (much) ahead of the wall clock
    assert before <= time.monotonic() - started + 2 * CHUNK_S
    patched = client.patch(f"/sessions/{sid}/parameters",
                           json={"set": {"plant.current_limit_a": LIMIT_A}})
    assert patched.status_code == 200, patched.text
    after = client.get(f"/sessions/{sid}").json()["progress_t_s"]
    (change,) = patched.json()
    assert change["name"] == "plant.current_limit_a"
    assert (change["old"], change["new"]) == (10.0, LIMIT_A)
    assert before <= change["t_s"] <= after
    assert change["t_s"] - before <= 0.5, "applied more than a few chunks late"
    assert change["t_s"] < 2.2, "too late for the test: the step at 2.2 s must follow"
    ticks = change["t_s"] / CHUNK_S
    assert math.isclose(ticks, round(ticks), abs_tol=1e-6), "not at a chunk boundary"

    done = wait_session(client, sid, timeout_s=30.0)
    assert done["status"] == "done", done["error"]
    assert not done["stopped"] and math.isclose(done["duration_s"], 3.2)
    assert done["parameter_changes"] == [change]

    path = tmp_path / "live.mcap"
    path.write_bytes(client.get(f"/sessions/{sid}/telemetry.mcap").content)
    tel = read_telemetry_mcap(path)
    assert tel.parameter_changes == [change]
    assert mcap_topics(path.read_bytes())["/bbw/parameter_changes"] == [change]
    t, i_a = tel.columns["t_s"], np.abs(tel.columns["i_a"])
    assert i_a[t < change["t_s"]].max() > 6.0  # the first step used the full current
    assert i_a[t >= change["t_s"]].max() <= LIMIT_A + 1e-6

    reference = wait_session(client, baseline["id"])
    slow = done["kpis"]["step_5_to_10_bar"]["rise_ms"]
    nominal = reference["kpis"]["step_5_to_10_bar"]["rise_ms"]
    assert slow > 1.5 * nominal, (slow, nominal)

    rrd = tmp_path / "live.rrd"
    rrd.write_bytes(client.get(f"/sessions/{sid}/recording.rrd").content)
    assert any("plant.current_limit_a" in text for text in _event_texts(rrd))


def test_live_lap_session_stops_cleanly_with_its_files(
    client: httpx.Client, tmp_path: Path, lap_files: list[Path]
) -> None:
    lap = upload(client, lap_files[3]).json()  # a logged lap, replayed live (10 s long)
    session = client.post("/sessions", json={"lap_id": lap["id"], "live": True}).json()
    assert session["lap_id"] == lap["id"] and session["live"]
    sid = session["id"]
    assert _running_past(client, sid, 0.3)["status"] == "running"

    bad = client.patch(f"/sessions/{sid}/parameters", json={"set": {"plant.current_limit_a": 99}})
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"][-1] == "plant.current_limit_a"
    clash = client.patch(f"/sessions/{sid}/parameters",
                         json={"set": {"estimator.b_min_bar_per_mm": 50.0}})
    assert clash.status_code == 422 and "estimator.b_min_bar_per_mm" in clash.json()["message"]
    assert client.get(f"/sessions/{sid}").json()["status"] == "running"

    stopped = client.post(f"/sessions/{sid}/stop")
    assert stopped.status_code == 200, stopped.text
    body = stopped.json()
    assert body["status"] == "done" and body["stopped"] and body["parameter_changes"] == []
    assert 0.3 <= body["duration_s"] < 9.0  # stopped before the end of the lap
    raw = client.get(f"/sessions/{sid}/telemetry.mcap").content
    assert len(mcap_topics(raw)["/bbw/telemetry"]) == round(body["duration_s"] * 200)
    assert client.get(f"/sessions/{sid}/telemetry.csv").status_code == 200
    rrd = tmp_path / "stopped.rrd"
    rrd.write_bytes(client.get(f"/sessions/{sid}/recording.rrd").content)
    assert [r.recording_id for r in RrdReader(rrd).recordings()] == [sid]
    assert client.post(f"/sessions/{sid}/stop").status_code == 409
