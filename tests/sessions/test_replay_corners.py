"""`bbw replay` of stints: the per-corner table and the recording that opens on the laps
overlaid by distance, one legend entry per lap file."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from bbw.sessions.circuit import load_track, speed_profile, track_names
from bbw.sessions.cli.main import main
from bbw.sessions.corners import ANTICIPATION_S, ZONE_LEAD_FRACTION
from bbw.sessions.io.lever import write_lever_mcap
from bbw.sessions.lapgen import generate_stint, riders
from tests.sessions.test_rerun_output import blueprint_views, read_store, scalars


def write_stint(folder: Path, track: str, laps: int, seed: int = 23) -> list[Path]:
    """``laps`` laps of ``track`` as lever MCAP files named as ``bbw laps generate`` does."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for trace in generate_stint(track, laps=laps, rider=riders()[2], seed=seed):
        path = folder / f"{track}_{trace.rider.lower()}_lap{trace.lap_index:03d}.mcap"
        write_lever_mcap(path, trace.t_s, trace.p_ref_bar, metadata=trace.metadata())
        paths.append(path)
    return paths


def time_panel_timeline(path: Path) -> str:
    """The timeline the embedded blueprint opens the time panel on."""
    reader = RrdReader(path)
    (entry,) = reader.blueprints()
    name = "TimePanelBlueprint:timeline"
    for chunk in reader.store(store=entry).stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path == "/time_panel" and name in batch.schema.names:
            return str(batch.column(name).to_pylist()[0][0])
    raise AssertionError("the blueprint has no time panel")


def legend_names(store: dict, view_entity: str) -> list[str]:
    """The legend names of ``/laps/*{view_entity}`` in lap order."""
    names = []
    entities = [e for e in store if re.fullmatch(rf"/laps/\d+{view_entity}", e)]
    for entity in sorted(entities, key=lambda e: int(e.split("/")[2])):
        for batch in store[entity]:
            if "SeriesLines:names" in batch.schema.names:
                names.append(batch.column("SeriesLines:names").to_pylist()[0][0])
    return names


def replay_stint(tmp_path: Path, capsys: pytest.CaptureFixture[str], track: str, laps: int):
    paths = write_stint(tmp_path / track, track, laps)
    rrd = tmp_path / f"{track}.rrd"
    code = main(["replay", str(tmp_path / track), "--rrd", str(rrd), "--workers", "2",
                 "--reference-lap", paths[-1].stem])
    out = capsys.readouterr().out
    assert code == 0, out
    return paths, rrd, out


def check_stint(paths: list[Path], rrd: Path, out: str, track: str) -> None:
    zones = speed_profile(load_track(track)).zones
    names = [p.name for p in paths]
    # the per-corner table: every braking zone of the track, each with all laps
    head, _, rest = out.partition("per corner: mse_bar2")
    assert rest, out
    assert f"reference lap {names[-1]}" in rest.splitlines()[0]
    table = rest.split("\n\n")[0].splitlines()[2:]
    rows = {line.split("  ")[1].strip(): line for line in table if line.strip()}
    assert list(rows) == [z.corner for z in zones]
    for corner, zone in zip(rows, zones, strict=True):
        cells = rows[corner].split()
        at_m, n_laps = float(cells[-6]), int(cells[-5])
        assert n_laps == len(paths)
        # the events start where the track brakes for the corner (or just before)
        lead_m = max(zone.v_entry_mps * ANTICIPATION_S,
                     ZONE_LEAD_FRACTION * (zone.s_end_m - zone.s_start_m))
        assert zone.s_start_m - lead_m <= at_m <= zone.s_end_m
    deltas = rest.split(f"each lap against {names[-1]}")[1].split("\n\n")[0].splitlines()[2:]
    assert [line.split()[0] for line in deltas] == names
    assert "(reference)" in deltas[-1]
    # the recording opens on the overlay by distance, one legend entry per lap file
    assert time_panel_timeline(rrd) == "lap_distance"
    views = blueprint_views(rrd)
    assert "brake pressure [bar] by lap_distance" in views
    assert not any(name.startswith("pressure [bar]") for name in views)  # no empty session tab
    store = read_store(rrd)
    for entity in ("/pressure/measured", "/pressure/reference", "/position/measured"):
        assert legend_names(store, entity) == names
    length_m = load_track(track).length_m
    d_m, p_bar = scalars(store["/laps/0/pressure/measured"], timeline="lap_distance")
    assert np.all(np.diff(d_m) == 1)  # one sample a metre
    assert d_m[0] == 0 and length_m - 100.0 < d_m[-1] <= length_m  # the last second or so
    assert p_bar.max() > 8.0  # hard stops on the overlay


@pytest.mark.parametrize("laps", [2, pytest.param(20, marks=pytest.mark.slow)])
@pytest.mark.parametrize("track", track_names())
def test_replay_of_a_stint_prints_the_corner_table_and_overlays_by_distance(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], track: str, laps: int
) -> None:
    paths, rrd, out = replay_stint(tmp_path, capsys, track, laps)
    check_stint(paths, rrd, out, track)


def test_a_reference_lap_that_is_not_an_input_is_a_usage_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_stint(tmp_path / "laps", "porto", 1)
    assert main(["replay", str(tmp_path / "laps"), "--reference-lap", "lap7"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("bbw: error: --reference-lap: reference lap 'lap7' is not one of")
    assert len(err.splitlines()) == 1
