"""``POST /sessions/compare`` against the real server: one recording overlaying sessions,
labelled by their lap files, on ``lap_distance`` for laps placed on their track, and the
lever references told apart."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from server_harness import ServerProcess, upload, wait_session

from bbw.sessions.circuit import load_track
from bbw.sessions.io.lever import write_lever_mcap
from bbw.sessions.lapgen import generate_stint, riders
from tests.sessions.test_replay_corners import legend_names, time_panel_timeline
from tests.sessions.test_rerun_output import read_store, scalars


@pytest.fixture(scope="module")
def compare_client(make_server: Callable[..., ServerProcess]) -> httpx.Client:
    with make_server().client() as client:
        yield client


@pytest.fixture(scope="module")
def sessions(compare_client: httpx.Client, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Done sessions: lap A at the defaults and with a slower hydraulics, lap B, a step."""
    folder = tmp_path_factory.mktemp("compare")
    lap_ids = {}
    for trace in generate_stint("porto", laps=2, rider=riders()[0], seed=9, rate_hz=200.0):
        path = folder / f"porto_lap{trace.lap_index}.mcap"
        write_lever_mcap(path, trace.t_s, trace.p_ref_bar, metadata=trace.metadata())
        lap_ids[trace.lap_index] = upload(compare_client, path).raise_for_status().json()["id"]
    requests = {
        "a": {"lap_id": lap_ids[0]},
        "a_slow": {"lap_id": lap_ids[0], "set": {"plant.pressure_lag_s": 0.008}},
        "b": {"lap_id": lap_ids[1]},
        "step": {"scenario": "step"},
    }
    ids = {k: compare_client.post("/sessions", json=v).raise_for_status().json()["id"]
           for k, v in requests.items()}
    for sid in ids.values():
        assert wait_session(compare_client, sid, timeout_s=120.0)["status"] == "done"
    return ids


def _compare(client: httpx.Client, *ids: str) -> dict[str, Any]:
    response = client.post("/sessions/compare", json={"session_ids": list(ids)})
    assert response.status_code == 201, response.text
    return response.json()


def _recording(client: httpx.Client, body: dict[str, Any], tmp_path: Path) -> Path:
    path = tmp_path / "compare.rrd"
    link = body["recording_rrd"]
    path.write_bytes(client.get(link[link.index("/sessions/"):]).raise_for_status().content)
    return path


def test_the_same_lap_twice_overlays_by_distance_with_one_entry_per_session(
    compare_client: httpx.Client, sessions: dict, tmp_path: Path
) -> None:
    body = _compare(compare_client, sessions["a"], sessions["a_slow"])
    assert body["references_differ"] is False and body["warning"] is None
    assert body["timeline"] == "lap_distance"
    labels = [s["label"] for s in body["sessions"]]
    # one lap file twice: told apart by the session id
    assert labels == [f"porto_lap0.mcap ({sessions[k][:8]})" for k in ("a", "a_slow")]
    assert all(s["placed"] and s["reference"].startswith("lap:") for s in body["sessions"])
    rrd = _recording(compare_client, body, tmp_path)
    assert time_panel_timeline(rrd) == "lap_distance"
    store = read_store(rrd)
    assert legend_names(store, "/pressure/measured") == labels
    d0, p0 = scalars(store["/laps/0/pressure/measured"], timeline="lap_distance")
    d1, p1 = scalars(store["/laps/1/pressure/measured"], timeline="lap_distance")
    np.testing.assert_array_equal(d0, d1)  # one lap: the same metres
    assert d0[-1] > load_track("porto").length_m - 100.0
    # slower hydraulics lag the same request: the pressures differ, by well under its peak
    assert 0.05 < float(np.max(np.abs(p0 - p1))) < float(np.max(p0))


def test_different_laps_are_flagged_as_different_references(
    compare_client: httpx.Client, sessions: dict
) -> None:
    body = _compare(compare_client, sessions["a"], sessions["b"], sessions["step"])
    assert body["references_differ"] is True
    assert "different lever references" in body["warning"]
    # the step scenario is not a lap of a track: the overlay falls back to lap_time
    assert body["timeline"] == "lap_time"
    assert [s["label"] for s in body["sessions"]] == ["porto_lap0.mcap", "porto_lap1.mcap", "step"]
    assert [s["placed"] for s in body["sessions"]] == [True, True, False]


@pytest.mark.parametrize(
    ("ids", "status", "pattern"),
    [
        (["a"], 422, "at least 2"),
        (["a", "a"], 422, "listed twice"),
        (["a", "0" * 32], 404, "session"),
        (["a", "../../etc/passwd"], 404, "session"),
    ],
)
def test_bad_requests_are_named(
    compare_client: httpx.Client, sessions: dict, ids: list[str], status: int, pattern: str
) -> None:
    body = [sessions.get(k, k) for k in ids]
    response = compare_client.post("/sessions/compare", json={"session_ids": body})
    assert response.status_code == status, response.text
    assert re.search(pattern, response.text), response.text


def test_an_unknown_comparison_is_404(compare_client: httpx.Client) -> None:
    assert compare_client.get(f"/sessions/compare/{'1' * 32}/recording.rrd").status_code == 404


def test_a_batch_result_carries_the_per_corner_table(
    compare_client: httpx.Client, sessions: dict
) -> None:
    from server_harness import wait_batch

    from bbw.sessions.circuit import speed_profile

    lap_ids = [compare_client.get(f"/sessions/{sessions[k]}").json()["lap_id"] for k in "ab"]
    batch = compare_client.post("/batches", json={"lap_ids": lap_ids}).raise_for_status().json()
    done = wait_batch(compare_client, batch["id"], timeout_s=180.0)
    assert done["status"] == "done", done
    (point,) = done["summary"]["grid_points"]
    table = point["corners"]
    assert table["kpi"] == "mse_bar2" and table["reference_lap"] == lap_ids[0]
    zones = speed_profile(load_track("porto")).zones
    assert [c["corner"] for c in table["corners"]] == [z.corner for z in zones]
    for row in table["corners"]:
        assert row["laps"] == 2 and row["delta"][lap_ids[0]] == 0.0
        assert row["worst"] == max(row["per_lap"].values())
