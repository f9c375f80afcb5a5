"""The batch's outputs: the per-event KPI table (Parquet, read back by pandas, polars and
DuckDB), the choice of runs that keep their telemetry, and jobs run in chunks.

Real laps from the lap generator (short windows, as in test_batch), a real process pool.
"""

from __future__ import annotations

import math
from pathlib import Path

import duckdb
import pandas as pd
import polars as pl
import pytest
from test_batch import _crash_on_marker, make_bad_inputs, make_laps

from bbw.sessions.batch import LapJob, chunk_size_for, run_batch, run_job
from bbw.sessions.batch_output import TelemetryChoice, run_batch_keeping
from bbw.sessions.kpi_table import KpiTable, TableRun, read_kpi_table, run_of_outcome


@pytest.fixture(scope="module")
def laps(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    return make_laps(tmp_path_factory.mktemp("laps"), n=3)


@pytest.fixture(scope="module")
def truncated(tmp_path_factory: pytest.TempPathFactory, laps: list[Path]) -> Path:
    return make_bad_inputs(tmp_path_factory.mktemp("bad"), laps[0])["truncated"][0]


def _jobs(paths: list[Path], out: Path, grid: list[dict], *, salvage: bool = False
          ) -> list[LapJob]:
    return [LapJob(str(p), {}, point, str(out / f"{p.stem}_{k}.mcap"), salvage)
            for p in paths for k, point in enumerate(grid)]


def test_table_has_a_row_per_event_typed_grid_and_provenance_for_three_readers(
    laps: list[Path], tmp_path: Path
) -> None:
    grid = [{"plant.x_dz_mm": "2.0", "estimator.enabled": "false"},
            {"plant.x_dz_mm": "2.4", "estimator.enabled": "true"}]
    missing = tmp_path / "missing.mcap"
    jobs = _jobs([*laps, missing], tmp_path, grid)
    table = tmp_path / "kpis.parquet"
    outcomes = run_batch_keeping(jobs, telemetry=TelemetryChoice("none"), table=table,
                                 workers=2)
    events = sum(len(o.result_json["events"]) for o in outcomes if o.ok)
    assert events >= 2 * len(laps)  # every window holds at least one braking event

    frame = pd.read_parquet(table)
    assert len(frame) == events + 2  # the missing lap's two failed runs: one row each
    assert frame["grid.plant.x_dz_mm"].dtype == "float64"  # typed as the parameter
    assert frame["grid.estimator.enabled"].dtype == "bool"
    assert set(frame["grid.plant.x_dz_mm"]) == {2.0, 2.4}
    good = frame[frame["ok"]]
    assert set(good["track"]) == {"valle"} and good["rider"].notna().all()
    assert set(good["file_name"]) == {p.name for p in laps}
    # the table's events are the outcome's events, value for value
    first = outcomes[0].result_json["events"]
    rows = good[good["run"] == 0].sort_values("event")
    assert list(rows["mse_bar2"]) == [e["mse_bar2"] for e in first]
    assert list(rows["peak_p_ref_bar"]) == [e["peak_p_ref_bar"] for e in first]
    failed = frame[~frame["ok"]]
    assert len(failed) == 2 and failed["event"].isna().all()
    assert failed["error"].str.contains("missing.mcap").all()
    assert frame["telemetry"].isna().all()  # "none": nothing kept
    assert not any(tmp_path.glob("*_*.mcap"))

    polars = pl.read_parquet(table)
    assert polars.height == len(frame)
    assert polars.filter(pl.col("ok")).select(pl.col("mse_bar2").sum()).item() == \
        pytest.approx(good["mse_bar2"].sum(), rel=1e-12)
    by_point = duckdb.sql(
        f"SELECT \"grid.plant.x_dz_mm\" AS x_dz, count(DISTINCT run) AS runs "
        f"FROM read_parquet('{table}') WHERE ok GROUP BY x_dz ORDER BY x_dz").fetchall()
    assert by_point == [(2.0, len(laps)), (2.4, len(laps))]


def test_table_takes_corner_and_distance_when_events_carry_them() -> None:
    table = KpiTable()
    event = {"event": 0, "t_start_s": 1.0, "t_end_s": 2.0, "peak_p_ref_bar": 9.0,
             "mse_bar2": 0.1, "dead_zone_crossing_ms": None, "overshoot_pct": 0.0,
             "delay_ms": 4.0, "corner": "T1", "distance_m": 812.5}
    table.add(TableRun(run=0, source="a.mcap", file_name="a.mcap", lap={}, grid_point={},
                       ok=True, events=[event, {**event, "event": 1, "corner": None,
                                                "distance_m": None}]))
    rows = table.table().to_pylist()
    assert [r["corner"] for r in rows] == ["T1", None]
    assert [r["distance_m"] for r in rows] == [812.5, None]
    assert rows[0]["dead_zone_crossing_ms"] is None  # never crossed: null, not a string


def test_default_telemetry_keeps_the_worst_and_every_salvaged_run(
    laps: list[Path], truncated: Path, tmp_path: Path
) -> None:
    grid = [{"plant.x_dz_mm": v} for v in ("1.6", "2.0", "2.4", "2.8")]
    jobs = _jobs([*laps, truncated], tmp_path, grid, salvage=True)
    table = tmp_path / "kpis.parquet"
    outcomes = run_batch_keeping(jobs, telemetry=TelemetryChoice("worst", 3), table=table,
                                 workers=2)
    assert all(o.ok for o in outcomes)
    mse = [o.result_json["kpis"]["mse_bar2"] for o in outcomes]
    worst = sorted(range(len(mse)), key=lambda k: -mse[k])[:3]
    salvaged = [k for k, o in enumerate(outcomes) if o.result_json["salvaged"]]
    assert len(salvaged) == len(grid)
    kept = sorted(set(worst) | set(salvaged))
    assert [k for k, o in enumerate(outcomes) if o.out_path] == kept
    assert sorted(tmp_path.glob("*_*.mcap")) == sorted(Path(outcomes[k].out_path) for k in kept)
    # the telemetry written in the second pass is that of the run in the table
    frame = read_kpi_table(table).to_pandas()
    assert set(frame.loc[frame["telemetry"].notna(), "run"]) == set(kept)
    again = run_job(jobs[kept[0]])
    assert again.result_json["kpis"] == outcomes[kept[0]].result_json["kpis"]


def test_telemetry_choice_parses_the_three_forms_and_names_a_bad_one() -> None:
    assert TelemetryChoice.parse("all") == TelemetryChoice("all")
    assert TelemetryChoice.parse("none") == TelemetryChoice("none")
    assert TelemetryChoice.parse("worst") == TelemetryChoice("worst", 10)
    assert TelemetryChoice.parse("worst:25") == TelemetryChoice("worst", 25)
    assert TelemetryChoice.parse("worst 0") == TelemetryChoice("worst", 0)
    for bad in ("some", "worst:-1", "worst:x", "all:3"):
        with pytest.raises(ValueError, match="expected all, none, worst or worst:N"):
            TelemetryChoice.parse(bad)


def test_chunks_give_the_outcomes_of_single_jobs_in_input_order(
    laps: list[Path], tmp_path: Path
) -> None:
    jobs = [LapJob(str(p), {}, {"plant.x_dz_mm": v}, None, False)
            for p in laps for v in ("1.8", "2.2")]
    single = run_batch(jobs, workers=2, chunk_size=1)
    chunked = run_batch(jobs, workers=2, chunk_size=4)
    assert [o.grid_point for o in chunked] == [j.grid_point for j in jobs]
    for a, b in zip(single, chunked, strict=True):
        assert a.ok and b.ok
        assert a.result_json == b.result_json  # deterministic: bit-identical
    assert chunk_size_for(10_000, 2) == 8 and chunk_size_for(7, 2) == 1
    assert chunk_size_for(80, 2) == 2


def test_a_crash_in_a_chunk_fails_only_its_job(laps: list[Path], tmp_path: Path) -> None:
    crash = tmp_path / "crash_me.mcap"
    crash.write_bytes(laps[0].read_bytes())
    paths = [laps[0], laps[1], crash, laps[2], laps[0], laps[1]]
    jobs = [LapJob(str(p), {}, {}, None, False) for p in paths]
    outcomes = run_batch(jobs, workers=2, chunk_size=3, _task=_crash_on_marker)
    assert [o.ok for o in outcomes] == [True, True, False, True, True, True]
    assert "worker process died" in outcomes[2].error
    assert all(math.isfinite(o.result_json["kpis"]["mse_bar2"]) for o in outcomes if o.ok)


def test_run_of_outcome_keeps_a_scenario_source_without_a_file_name() -> None:
    outcome = run_job(LapJob(scenario="step"))
    run = run_of_outcome(0, outcome)
    assert outcome.ok, outcome.error
    assert run.source == "scenario:step" and run.file_name is None
    assert run.lap == {}


def test_a_lap_rewritten_between_jobs_is_read_again(laps: list[Path], tmp_path: Path) -> None:
    lap = tmp_path / "lap.mcap"
    lap.write_bytes(laps[0].read_bytes())
    first = run_job(LapJob(str(lap)))
    lap.write_bytes(laps[1].read_bytes())  # another lap under the same name
    second = run_job(LapJob(str(lap)))
    expected = run_job(LapJob(str(laps[1])))
    assert first.ok and second.ok and expected.ok
    assert second.result_json["kpis"] == expected.result_json["kpis"]
    assert second.result_json["kpis"] != first.result_json["kpis"]
    lap.unlink()
    gone = run_job(LapJob(str(lap)))
    assert not gone.ok and "lap.mcap" in gone.error  # a cached lap does not hide its removal
