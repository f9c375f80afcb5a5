"""Data hygiene, the leftovers (issue 13) against the real server: DELETE of a batch and
one winner of concurrent resubmits, the provenance of a lap carried into sessions,
batches and their telemetry, salvaged replays marked in theirs, the lap sanity checks
of an upload, ``BBW_MAX_LAP_S`` in the live worker, rounded numbers in ``/bbw/events``."""

from __future__ import annotations

import io
import json
import re
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from mcap.reader import make_reader
from server_harness import ServerProcess, upload, wait_batch, wait_session, wait_until

from bbw.sessions.batch import LapJob, run_job
from bbw.sessions.io.lever import read_lever, write_lever_mcap
from bbw.sessions.io.telemetry_mcap import EVENTS_TOPIC, read_telemetry_mcap

#: A float printed with more than 12 significant digits (0.20500000000000002).
_LONG_FLOAT = re.compile(r"\d\.\d{13,}")
#: The provenance the laps of these tests carry (their ``bbw.lap`` record).
_PROVENANCE = {"track": "valle", "lap": "3", "rider": "hyg2-rider", "date": "2026-12-17"}


def _relabelled(source: Path, dest: Path, **metadata: str) -> Path:
    """``source`` rewritten with its own ``bbw.lap`` record (so its content is new)."""
    ref = read_lever(source)
    write_lever_mcap(dest, ref.t_s, ref.p_ref_bar, metadata={**_PROVENANCE, **metadata})
    return dest


def _telemetry(client: httpx.Client, url: str, tmp_path: Path, name: str) -> Path:
    response = client.get(url)
    assert response.status_code == 200, response.text
    path = tmp_path / name
    path.write_bytes(response.content)
    return path


def _lap_files(server: ServerProcess) -> set[str]:
    return {p.name for p in (server.data_dir / "laps").iterdir()}


def test_a_batch_is_deleted_with_its_files_and_resubmitted_once(
    client: httpx.Client, server: ServerProcess, lap_files: list[Path], tmp_path: Path
) -> None:
    lap = upload(client, _relabelled(lap_files[3], tmp_path / "lap.mcap"),
                 name="stint 4 lap 3.mcap").json()
    # 60 runs of a 10 s window: seconds of work, so the batch is still queued or running
    body = {"lap_ids": [lap["id"]],
            "grid": {"plant.x_dz_mm": [round(1.4 + 0.02 * k, 2) for k in range(60)]}}
    batch = client.post("/batches", json=body).json()
    bid, folder = batch["id"], server.data_dir / "batches" / batch["id"]
    refused = client.delete(f"/batches/{bid}")
    assert refused.status_code == 409, refused.text
    assert re.search(r"is (queued|running)", refused.text), refused.text
    assert client.post(f"/batches/{bid}/cancel").status_code == 200
    ended = wait_batch(client, bid)
    assert ended["status"] == "interrupted"

    with ThreadPoolExecutor(10) as pool:
        codes = sorted(pool.map(lambda _: client.post(f"/batches/{bid}/resubmit").status_code,
                                range(10)))
    assert codes == [202] + [409] * 9, codes
    assert client.delete(f"/batches/{bid}").status_code == 409  # queued or running again
    assert client.post(f"/batches/{bid}/cancel").status_code == 200
    wait_batch(client, bid)
    # the cancelled batch's process may still be stopping: 409 until it has
    deleted = wait_until(lambda: {"code": client.delete(f"/batches/{bid}").status_code},
                         lambda r: r["code"] != 409, timeout_s=60, interval_s=0.2)
    assert deleted["code"] == 204
    assert client.get(f"/batches/{bid}").status_code == 404
    assert client.delete(f"/batches/{bid}").status_code == 404
    assert bid not in {b["id"] for b in client.get("/batches", params={"limit": 1000}).json()}
    assert not folder.exists()
    assert client.delete("/batches/..%2F..%2Fbbw.sqlite3").status_code == 404
    assert client.get("/health").status_code == 200  # the batch loop lives on
    again = client.post("/batches", json={"lap_ids": [lap["id"]]}).json()
    assert wait_batch(client, again["id"])["status"] == "done"


def test_the_provenance_of_a_lap_reaches_sessions_batches_and_their_telemetry(
    client: httpx.Client, lap_files: list[Path], tmp_path: Path
) -> None:
    name = "valle 2026-12-17 rider lap 3.mcap"
    lap = upload(client, _relabelled(lap_files[2], tmp_path / "x.mcap"), name=name).json()
    assert lap["metadata"] == _PROVENANCE
    expected = {"id": lap["id"], "filename": name, "metadata": _PROVENANCE}

    sid = client.post("/sessions", json={"lap_id": lap["id"]}).json()["id"]
    session = wait_session(client, sid)
    assert session["status"] == "done", session["error"]
    assert session["lap"] == expected
    listed = {s["id"]: s for s in client.get("/sessions", params={"limit": 1000}).json()}
    assert listed[sid]["lap"] == expected
    telemetry = read_telemetry_mcap(
        _telemetry(client, session["links"]["telemetry_mcap"], tmp_path, "session.mcap"))
    assert telemetry.session["scenario"] == f"replay:{name}"
    assert telemetry.lap == {**_PROVENANCE, "file": name, "salvaged": "false"}

    batch = client.post("/batches", json={"lap_ids": [lap["id"]]}).json()
    assert batch["laps"] == [expected]
    done = wait_batch(client, batch["id"])
    assert done["status"] == "done" and done["laps"] == [expected]
    (run,) = done["results"]
    run_file = read_telemetry_mcap(
        _telemetry(client, run["telemetry_mcap"], tmp_path, "run.mcap"))
    assert run_file.lap == {**_PROVENANCE, "file": name, "salvaged": "false"}

    scenario = client.post("/sessions", json={"scenario": "step"}).json()
    assert scenario["lap"] is None
    assert read_telemetry_mcap(_telemetry(
        client, wait_session(client, scenario["id"])["links"]["telemetry_mcap"], tmp_path,
        "step.mcap")).lap == {}


def test_a_salvaged_replay_is_marked_in_its_telemetry(
    full_lap_files: list[Path], tmp_path: Path
) -> None:
    whole = _relabelled(full_lap_files[1], tmp_path / "whole.mcap")
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(whole.read_bytes()[: int(whole.stat().st_size * 0.6)])
    outcomes = {}
    for path, salvage in ((whole, False), (broken, True)):
        out = tmp_path / f"{path.stem}.telemetry.mcap"
        outcome = run_job(LapJob(path=str(path), salvage=salvage, out_path=str(out)))
        assert outcome.ok, outcome.error
        outcomes[path.name] = read_telemetry_mcap(out)
    assert outcomes["broken.mcap"].lap == {**_PROVENANCE, "file": "broken.mcap",
                                           "salvaged": "true"}
    assert outcomes["whole.mcap"].lap["salvaged"] == "false"
    # the salvaged run is the readable prefix: shorter than the whole lap
    assert len(outcomes["broken.mcap"]) < len(outcomes["whole.mcap"])
    refused = run_job(LapJob(path=str(broken)))
    assert not refused.ok and refused.error


def _csv(path: Path, t_s: np.ndarray, p_ref_bar: np.ndarray) -> Path:
    path.write_text("t_s,p_ref_bar\n" + "".join(f"{t:.3f},{p:.1f}\n"
                                               for t, p in zip(t_s, p_ref_bar, strict=True)))
    return path


def test_laps_failing_the_sanity_checks_are_422s_that_store_nothing(
    make_server: Callable[..., ServerProcess], tmp_path: Path
) -> None:
    max_lap_s = 3700.0  # longer than the readers' default (3600 s): the setting is used
    server = make_server(max_lap_s=max_lap_s, max_upload_mb=8)
    rate_hz = 50.0
    long_t_s = np.arange(0.0, max_lap_s + 50.0, 1.0 / rate_hz)
    fine_t_s = np.arange(0.0, max_lap_s - 50.0, 1.0 / rate_hz)
    brake = np.where((fine_t_s % 20.0) < 2.0, 12.0, 0.0)  # a braking every 20 s
    short_t_s = np.arange(0.0, 0.8, 0.01)
    glitch = np.full(500, 5.0)
    glitch[321] = 500.0
    cases: dict[str, tuple[Path, str]] = {
        "short": (_csv(tmp_path / "short.csv", short_t_s, np.zeros_like(short_t_s)),
                  "a lap needs at least 1 s"),
        "glitch": (_csv(tmp_path / "glitch.csv", np.arange(500) * 0.01, glitch),
                   "p_ref_bar[321]=500.0 bar"),
        "long": (_csv(tmp_path / "long.csv", long_t_s, np.zeros_like(long_t_s)),
                 f"{max_lap_s:g}"),
    }
    with server.client() as client:
        before = (client.get("/laps").json(), _lap_files(server))
        for what, (path, reason) in cases.items():
            response = upload(client, path)
            assert response.status_code == 422, (what, response.text)
            assert reason in response.json()["message"], (what, response.json()["message"])
            assert (client.get("/laps").json(), _lap_files(server)) == before, what
            assert list((server.data_dir / "tmp").iterdir()) == [], what

        # a lap longer than the readers' default but within BBW_MAX_LAP_S runs live
        lap = upload(client, _csv(tmp_path / "fine.csv", fine_t_s, brake))
        assert lap.status_code == 201, lap.text
        sid = client.post("/sessions", json={"lap_id": lap.json()["id"], "live": True}
                          ).json()["id"]
        try:
            running = wait_until(lambda: client.get(f"/sessions/{sid}").json(),
                                 lambda s: s["status"] != "queued"
                                 and ((s["progress_t_s"] or 0) > 0.2
                                      or s["status"] != "running"), timeout_s=60)
            assert running["status"] == "running", running["error"]
            assert running["duration_s"] > 3600.0
        finally:
            client.post(f"/sessions/{sid}/stop", timeout=60)
        assert wait_session(client, sid)["status"] == "done"


def test_numbers_in_the_events_channel_are_rounded_like_the_telemetry(
    client: httpx.Client, tmp_path: Path
) -> None:
    sid = client.post("/sessions", json={"scenario": "knock-off"}).json()["id"]
    done = wait_session(client, sid)
    assert done["status"] == "done", done["error"]
    raw = client.get(done["links"]["telemetry_mcap"]).content
    payloads: list[str] = [
        message.data.decode()
        for _, channel, message in make_reader(io.BytesIO(raw)).iter_messages()
        if channel.topic == EVENTS_TOPIC
    ]
    assert payloads, "the scenario brakes: there are events"
    long_floats: list[Any] = [m for p in payloads for m in _LONG_FLOAT.findall(p)]
    assert not long_floats, long_floats[:5]
    # rounding to 12 significant digits keeps what the REST record shows
    assert [e["t_start_s"] for e in done["events"]] == [json.loads(p)["t_start_s"]
                                                         for p in payloads]
