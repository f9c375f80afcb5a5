"""Data hygiene against the real server (issue 13): one stored copy per content, DELETE,
live PATCH of what cannot change, what a running session shows, rounding, JSON in 422s,
offline /docs."""

from __future__ import annotations

import json
import re
from pathlib import Path

import httpx
from server_harness import ServerProcess, upload, wait_session, wait_until

from bbw.server.schemas import NOT_LIVE_SETTABLE

#: A float printed with more than 12 significant digits (0.20500000000000002).
_LONG_FLOAT = re.compile(r"\d\.\d{13,}")


def test_identical_uploads_return_the_stored_lap(
    client: httpx.Client, server: ServerProcess, lap_files: list[Path], tmp_path: Path
) -> None:
    first = upload(client, lap_files[1])
    assert first.status_code in (200, 201), first.text  # another test may have sent it
    copy = tmp_path / "renamed.mcap"
    copy.write_bytes(lap_files[1].read_bytes())
    again = upload(client, copy)
    assert again.status_code == 200, again.text
    assert again.json()["id"] == first.json()["id"]
    stored = list((server.data_dir / "laps").glob(f"{first.json()['id']}.*"))
    assert len(stored) == 1
    copies = [p for p in (server.data_dir / "laps").iterdir()
              if p.read_bytes() == lap_files[1].read_bytes()]
    assert copies == stored  # one file for the content, whatever its name


def test_delete_a_lap_and_a_session_with_their_files(
    client: httpx.Client, server: ServerProcess, tmp_path: Path
) -> None:
    csv = tmp_path / "delete_me.csv"
    csv.write_text("t_s,p_ref_bar\n" + "".join(f"{k * 0.01:.2f},{k % 50 * 0.4:.1f}\n"
                                               for k in range(300)))
    lap = upload(client, csv).json()
    lap_path = server.data_dir / "laps" / f"{lap['id']}.csv"
    assert lap_path.is_file()
    session = client.post("/sessions", json={"lap_id": lap["id"]}).json()
    done = wait_session(client, session["id"])
    assert done["status"] == "done", done["error"]
    folder = server.data_dir / "sessions" / session["id"]
    assert (folder / "telemetry.mcap").is_file()

    assert client.delete(f"/sessions/{session['id']}").status_code == 204
    assert client.get(f"/sessions/{session['id']}").status_code == 404
    assert not folder.exists()
    assert client.delete(f"/sessions/{session['id']}").status_code == 404
    assert client.delete(f"/laps/{lap['id']}").status_code == 204
    assert client.get(f"/laps/{lap['id']}").status_code == 404
    assert not lap_path.exists()
    assert client.delete("/laps/..%2F..%2Fbbw.sqlite3").status_code == 404


def test_a_running_session_is_not_deleted_and_shows_lists(client: httpx.Client) -> None:
    sid = client.post("/sessions", json={"scenario": "lap", "live": True}).json()["id"]
    try:
        running = wait_until(lambda: client.get(f"/sessions/{sid}").json(),
                             lambda s: (s["progress_t_s"] or 0) > 0.2, timeout_s=60)
        assert running["status"] == "running"
        assert running["events"] == [] and running["parameter_changes"] == []
        assert running["duration_s"] > 60  # a generated lap of valle: about 100 s
        deleted = client.delete(f"/sessions/{sid}")
        assert deleted.status_code == 409 and "running" in deleted.text

        for name, value in (("scenario.track", "porto"), ("scenario.laps", 2),
                            ("scenario.seed", 7)):
            assert any(name.startswith(prefix) for prefix in NOT_LIVE_SETTABLE)
            refused = client.patch(f"/sessions/{sid}/parameters", json={"set": {name: value}})
            assert refused.status_code == 422, refused.text
            (item,) = refused.json()["detail"]
            assert item["loc"] == ["body", "set", name] and item["type"] == "not_live_settable"
            assert name in refused.json()["message"]
        changed = client.patch(f"/sessions/{sid}/parameters",
                               json={"set": {"plant.current_limit_a": 8.0}})
        assert changed.status_code == 200, changed.text
        shown = client.get(f"/sessions/{sid}").json()["parameter_changes"]
        assert shown == changed.json()
    finally:
        client.post(f"/sessions/{sid}/stop", timeout=60)
    done = wait_session(client, sid)
    assert done["status"] == "done" and len(done["parameter_changes"]) == 1


def test_numbers_are_rounded_like_the_telemetry(client: httpx.Client) -> None:
    sid = client.post("/sessions", json={"scenario": "knock-off"}).json()["id"]
    done = wait_session(client, sid)
    assert done["status"] == "done", done["error"]
    raw = client.get(f"/sessions/{sid}").text
    assert done["events"], "the scenario brakes: there are events to show"
    assert not _LONG_FLOAT.search(raw), _LONG_FLOAT.findall(raw)[:5]
    for lap in client.get("/laps").json():
        assert not _LONG_FLOAT.search(json.dumps(lap)), lap


def test_422_messages_print_json_values(client: httpx.Client) -> None:
    response = client.post("/sessions", json={"scenario": "step",
                                              "set": {"plant.current_limit_a": False}})
    assert response.status_code == 422
    message = response.json()["message"]
    assert "(got false)" in message and "False" not in message


def test_docs_are_served_from_the_installed_swagger_ui(client: httpx.Client) -> None:
    page = client.get("/docs")
    assert page.status_code == 200
    scripts = re.findall(r'src="([^"]+)"', page.text) + re.findall(r'href="([^"]+\.css)"',
                                                                   page.text)
    assert scripts and all(s.startswith("/docs/static/") for s in scripts), scripts
    for path in scripts:  # nothing from a CDN: the page works offline
        asset = client.get(path)
        assert asset.status_code == 200 and len(asset.content) > 10_000


def test_sessions_carry_a_name_tags_and_notes(client: httpx.Client) -> None:
    created = client.post("/sessions", json={
        "scenario": "step", "name": "baseline", "tags": ["valle", "wet"], "notes": "rain",
    })
    assert created.status_code == 202, created.text
    sid = created.json()["id"]
    assert (created.json()["name"], created.json()["tags"]) == ("baseline", ["valle", "wet"])
    wait_session(client, sid)
    patched = client.patch(f"/sessions/{sid}", json={"name": "baseline 2", "notes": None})
    assert patched.status_code == 200, patched.text
    shown = client.get(f"/sessions/{sid}").json()
    assert (shown["name"], shown["tags"], shown["notes"]) == ("baseline 2", ["valle", "wet"],
                                                              None)
    listed = {s["id"]: s for s in client.get("/sessions", params={"limit": 1000}).json()}
    assert listed[sid]["name"] == "baseline 2"
    too_many = client.patch(f"/sessions/{sid}", json={"tags": [f"t{k}" for k in range(21)]})
    assert too_many.status_code == 422 and "tags" in too_many.json()["message"]
    assert client.patch(f"/sessions/{sid}", json={"colour": "red"}).status_code == 422
