"""``POST /laps`` against the real server: the body streamed to disk and hashed on the way,
a logger's channel table read with a channel map and units, and the corners of a REST
session's events.

The shared server has a 1 MiB upload limit; the write block is 256 KiB
(:data:`bbw.server.upload.WRITE_BLOCK_BYTES`), so a 0.8 MB file is written in three.
"""

from __future__ import annotations

import hashlib
import math
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from server_harness import ServerProcess, still_serving, wait_session

from bbw.server.upload import WRITE_BLOCK_BYTES
from bbw.sessions.circuit import load_track, speed_profile
from bbw.sessions.corners import ANTICIPATION_S, ZONE_LEAD_FRACTION
from bbw.sessions.io.channel_table import UNITS
from bbw.sessions.io.lever import write_lever_csv, write_lever_mcap
from bbw.sessions.lapgen import LapTrace, generate_stint, riders

BAR_PER_PSI = UNITS["p_ref_bar"]["psi"]
#: Seconds of the generated lap the tests replay: the first braking and what follows.
WINDOW_S = 20.0
#: Relative tolerance of the KPIs of the psi table against the bar lap. The table writes
#: psi with two decimals (as loggers do): each sample is off by at most 0.005 psi
#: = 3.4e-4 bar, 2.7e-5 of the lap's 12.6 bar peak. To first order the loop answers a
#: reference that small apart with KPIs as far apart: 1.1e-5 relative on this lap
#: measured with the kernel alone (mean delay 29.1823 against 29.1830 ms); 1e-3 leaves
#: room for a threshold crossing one tick later, not for a unit left unconverted
#: (a factor of 14.5).
KPI_RTOL = 1e-3


@pytest.fixture(scope="module")
def trace() -> LapTrace:
    (lap,) = generate_stint(load_track("valle"), laps=1, rider=riders()[0], seed=11)
    return lap


@pytest.fixture(scope="module")
def window(trace: LapTrace) -> dict[str, np.ndarray]:
    """The lap from 1 s before its first braking, for :data:`WINDOW_S`: times on whole
    microseconds (so that both files write the same numbers), pressure, distance."""
    t0_s = max(trace.braking_events[0].t_start_s - 1.0, 0.0)
    keep = (trace.t_s >= t0_s) & (trace.t_s < t0_s + WINDOW_S)
    return {"t_s": np.round(trace.t_s[keep] - trace.t_s[keep][0], 6),
            "p_ref_bar": trace.p_ref_bar[keep], "distance_m": trace.distance_m[keep]}


def _psi_table(window: dict[str, np.ndarray], *, unit: str = "psi") -> bytes:
    """The window as a logger exports it: metadata rows, a names row, a units row, ``;``
    and decimal commas, the pressure in psi with two decimals, a channel bbw ignores."""
    lines = ['"Format";"AiM CSV File"', '"Venue";"Valle"', '"Driver";"Rossi"',
             '"Date";"2026-05-01"', "", '"Time";"Speed";"Brake Press F"',
             f'"s";"km/h";"{unit}"']
    for t_s, p_ref_bar in zip(window["t_s"], window["p_ref_bar"], strict=True):
        lines.append(f"{t_s:.6f};123,4;{p_ref_bar / BAR_PER_PSI:.2f}".replace(".", ","))
    return ("\n".join(lines) + "\n").encode()


def _post(client: httpx.Client, name: str, content: bytes, **fields: list[str]
          ) -> httpx.Response:
    return client.post("/laps", files={"file": (name, content)}, data=fields, timeout=60.0)


def _session_kpis(client: httpx.Client, lap_id: str) -> dict[str, Any]:
    session = client.post("/sessions", json={"lap_id": lap_id}).raise_for_status().json()
    done = wait_session(client, session["id"], timeout_s=120.0)
    assert done["status"] == "done", done
    return done


def test_a_streamed_upload_is_stored_byte_for_byte_under_its_hash(
    client: httpx.Client, server: ServerProcess, window: dict[str, np.ndarray], tmp_path: Path
) -> None:
    path = tmp_path / "long.csv"
    t_s = np.arange(0.0, 120.0, 2e-3)  # 60 000 samples: 0.8 MB, under the 1 MiB limit
    write_lever_csv(path, t_s, np.interp(t_s % WINDOW_S, window["t_s"], window["p_ref_bar"]))
    raw = path.read_bytes()
    assert 2 * WRITE_BLOCK_BYTES < len(raw) < 2**20  # written in three blocks
    body = _post(client, "long.csv", raw).raise_for_status().json()
    assert body["size_bytes"] == len(raw) and body["samples"] == t_s.size
    assert (server.data_dir / "laps" / f"{body['id']}.csv").read_bytes() == raw

    def small_chunks() -> Iterator[bytes]:  # the parts' headers and delimiters cut apart
        yield b'--bbw-chunks\r\nContent-Disposition: form-data; na'
        yield b'me="file"; filename="again.csv"\r\n\r\n'
        yield from (raw[k:k + 997] for k in range(0, len(raw), 997))
        yield b"\r\n--bbw-ch"
        yield b"unks--\r\n"

    again = client.post("/laps", content=small_chunks(), headers={
        "Content-Type": "multipart/form-data; boundary=bbw-chunks"}, timeout=60.0)
    assert again.status_code == 200, again.text  # the same SHA-256: the same lap
    assert again.json()["id"] == body["id"]
    with sqlite3.connect(f"file:{server.data_dir / 'bbw.sqlite3'}?mode=ro", uri=True) as db:
        (stored_hash,) = db.execute("SELECT sha256 FROM lap_hashes WHERE lap_id = ?",
                                    (body["id"],)).fetchone()
    assert stored_hash == hashlib.sha256(raw).hexdigest()  # hashed while it was written
    assert list((server.data_dir / "tmp").iterdir()) == []


@pytest.mark.parametrize(
    ("fields", "loc", "words"),
    [({"channel": ["p_ref_bar=Brake Press X"]}, ["body", "file"], "'Brake Press X'"),
     ({"channel": ["pressure=Brake Press F"]}, ["body", "channel"], "'pressure' is not one of"),
     ({"channel": ["Brake Press F"]}, ["body", "channel"], "expected NAME=COLUMN"),
     ({"channel": ["p_ref_bar=Brake Press F"], "unit": ["p_ref_bar=furlong"]},
      ["body", "unit"], "'furlong' is not a unit of p_ref_bar"),
     ({"channel": ["p_ref_bar=Brake Press F"], "unit": ["x_mm=mm"]},
      ["body", "unit"], "x_mm is not a mapped channel"),
     ({"unit": ["p_ref_bar=psi"]}, ["body", "unit"], "needs a channel map"),
     ({"channel": ["p_ref_bar=Brake Press F"], "_units_row": ["furlong"]},
      ["body", "file"], "is in 'furlong', which bbw cannot convert")],
)
def test_a_bad_channel_map_is_422_naming_it(
    client: httpx.Client, server: ServerProcess, window: dict[str, np.ndarray],
    fields: dict[str, list[str]], loc: list[str], words: str,
) -> None:
    laps_before = sorted((server.data_dir / "laps").iterdir())
    unit = fields.pop("_units_row", ["psi"])[0]
    response = _post(client, "aim.csv", _psi_table(window, unit=unit), **fields)
    assert response.status_code == 422, response.text
    (detail,) = response.json()["detail"]
    assert detail["loc"] == loc and words in detail["msg"], detail
    assert sorted((server.data_dir / "laps").iterdir()) == laps_before
    assert list((server.data_dir / "tmp").iterdir()) == []
    still_serving(client)


def test_a_psi_channel_table_gives_the_kpis_of_the_same_lap_in_bar(
    client: httpx.Client, window: dict[str, np.ndarray], tmp_path: Path
) -> None:
    bar = tmp_path / "lap_bar.csv"
    write_lever_csv(bar, window["t_s"], window["p_ref_bar"])
    bar_lap = _post(client, "lap_bar.csv", bar.read_bytes()).raise_for_status().json()
    table = _psi_table(window)
    channels = ["p_ref_bar=Brake Press F", "t_s=Time"]
    response = _post(client, "aim_export.csv", table, channel=channels)
    assert response.status_code == 201, response.text
    psi_lap = response.json()
    # stored converted: a lever MCAP in bar with the metadata rows as its bbw.lap record
    assert psi_lap["format"] == "mcap" and psi_lap["filename"] == "aim_export.csv"
    assert psi_lap["metadata"] == {"track": "Valle", "rider": "Rossi", "date": "2026-05-01"}
    assert psi_lap["samples"] == bar_lap["samples"] == window["t_s"].size
    assert psi_lap["size_bytes"] == len(table)
    # the same table with the same map is that lap; with another map another one
    again = _post(client, "copy.csv", table, channel=list(reversed(channels)))
    assert (again.status_code, again.json()["id"]) == (200, psi_lap["id"])
    kpa = _post(client, "aim_export.csv", table, channel=channels, unit=["p_ref_bar=kPa"])
    assert kpa.status_code == 201 and kpa.json()["id"] != psi_lap["id"]

    by_bar, by_psi = _session_kpis(client, bar_lap["id"]), _session_kpis(client, psi_lap["id"])
    assert by_psi["lap"]["metadata"]["rider"] == "Rossi"
    assert by_bar["kpis"].keys() == by_psi["kpis"].keys()
    for key, value in by_bar["kpis"].items():
        if isinstance(value, float):
            assert math.isclose(by_psi["kpis"][key], value, rel_tol=KPI_RTOL,
                                abs_tol=1e-9), key
        else:
            assert by_psi["kpis"][key] == value, key
    assert len(by_psi["events"]) == len(by_bar["events"]) >= 1
    assert by_bar["kpis"]["mse_bar2"] > 0


def test_session_events_on_a_lap_with_distance_name_the_corners_of_its_track(
    client: httpx.Client, window: dict[str, np.ndarray], tmp_path: Path, trace: LapTrace
) -> None:
    path = tmp_path / "valle_distance.mcap"
    write_lever_mcap(path, window["t_s"], window["p_ref_bar"], metadata=trace.metadata(),
                     distance_m=window["distance_m"])
    lap = _post(client, path.name, path.read_bytes()).raise_for_status().json()
    done = _session_kpis(client, lap["id"])
    zones = {z.corner: z for z in speed_profile(load_track("valle")).zones}
    events = done["events"]
    assert len(events) >= 2
    for event in events:
        # the lap's own distance at the event's start (rounded to 0.1 m) ...
        expected_m = float(np.interp(event["t_start_s"], window["t_s"], window["distance_m"]))
        assert abs(event["distance_m"] - expected_m) <= 0.05 + 1e-9, event
        # ... in the braking zone of its corner, or at most its lead before it
        zone = zones[event["corner"]]
        lead_m = max(zone.v_entry_mps * ANTICIPATION_S,
                     ZONE_LEAD_FRACTION * (zone.s_end_m - zone.s_start_m))
        assert zone.s_start_m - lead_m <= event["distance_m"] <= zone.s_end_m, (event, zone)
    table = done["corners"]
    assert table["laps"] == [lap["filename"]] and table["kpi"] == "mse_bar2"
    assert [row["corner"] for row in table["corners"]] == list(
        dict.fromkeys(e["corner"] for e in sorted(events, key=lambda e: e["distance_m"])))
    for row in table["corners"]:
        mine = [e["mse_bar2"] for e in events if e["corner"] == row["corner"]]
        assert row["per_lap"][lap["filename"]] == pytest.approx(max(mine), rel=1e-11)

    scenario = _session_kpis_of_scenario(client)
    assert all(e["corner"] is None and e["distance_m"] is None for e in scenario["events"])
    assert scenario["corners"] is None
    schema = client.get("/openapi.json").json()["components"]["schemas"]["BrakingEventPublic"]
    assert {"corner", "distance_m"} <= set(schema["properties"])
    assert not {"corner", "distance_m"} & set(schema.get("required", []))


def _session_kpis_of_scenario(client: httpx.Client) -> dict[str, Any]:
    session = client.post("/sessions", json={"scenario": "step"}).raise_for_status().json()
    done = wait_session(client, session["id"], timeout_s=120.0)
    assert done["status"] == "done", done
    return done
