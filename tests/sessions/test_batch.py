"""Batch replay engine: real lap files, a real process pool and a real Dask LocalCluster.

Laps come from the lap generator (valle, first rider), cut to a 10 s window that holds
at least one braking event so each replay is short. The simulation is deterministic
(no sensor noise by default), so the pool and the Dask cluster must give bit-identical
KPIs for the same lap.
"""

from __future__ import annotations

import json
import math
import os
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from bbw.core.simulation import PRESSURE_RATE_HZ
from bbw.sessions.batch import (
    LapJob,
    LapOutcome,
    compare_measured,
    expand_grid,
    run_batch,
    run_job,
)
from bbw.sessions.batch_summary import RUN_KPIS, summarize
from bbw.sessions.circuit import load_track
from bbw.sessions.io.lever import LeverReference, resample, write_lever_mcap
from bbw.sessions.lapgen import generate_stint, riders
from bbw.sessions.pool import WorkerPool, pool_context
from bbw.sessions.runner import run_reference
from bbw.sessions.scenarios import UnknownScenarioError

WINDOW_S = 10.0
N_LAPS = 4


def _window(t_s: np.ndarray, p_ref_bar: np.ndarray, t0_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Samples in ``[t0_s, t0_s + WINDOW_S)``, shifted to start at 0 s."""
    keep = (t_s >= t0_s) & (t_s < t0_s + WINDOW_S)
    return t_s[keep] - t_s[keep][0], p_ref_bar[keep]


def make_laps(directory: Path, n: int = N_LAPS) -> list[Path]:
    """``n`` short laps (``lap00.mcap``...) each with at least one braking event."""
    directory.mkdir(parents=True, exist_ok=True)
    traces = generate_stint(load_track("valle"), laps=n, rider=riders()[0], seed=7)
    paths = []
    for trace in traces:
        t0_s = max(trace.braking_events[0].t_start_s - 1.0, 0.0)
        t_s, p_ref_bar = _window(trace.t_s, trace.p_ref_bar, t0_s)
        path = directory / f"lap{trace.lap_index:02d}.mcap"
        write_lever_mcap(path, t_s, p_ref_bar, metadata=trace.metadata())
        paths.append(path)
    return paths


def make_bad_inputs(directory: Path, good: Path) -> dict[str, tuple[Path, str]]:
    """Each bad input with a phrase its rejection must contain."""
    bad: dict[str, tuple[Path, str]] = {}
    raw = good.read_bytes()
    truncated = directory / "truncated.mcap"
    truncated.write_bytes(raw[: int(len(raw) * 0.6)])
    bad["truncated"] = (truncated, "truncated")

    no_lever = directory / "no_lever.mcap"
    with open(no_lever, "wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start()
        schema_id = writer.register_schema("bbw.Telemetry", "jsonschema", b"{}")
        channel_id = writer.register_channel("/bbw/telemetry", "json", schema_id)
        for k in range(10):
            data = f'{{"t_s": {k * 0.005}, "p_bar": 1.0}}'.encode()
            writer.add_message(channel_id, log_time=k * 5_000_000, data=data, publish_time=0)
        writer.finish()
    bad["no_lever"] = (no_lever, "no /bbw/lever channel")

    t_s = np.arange(400) / 200.0
    rows = [f"{t:.6f},{3.0:.3f}" for t in t_s]
    rows[123] = f"{t_s[123]:.6f},nan"
    nan_csv = directory / "nan_samples.csv"
    nan_csv.write_text("t_s,p_ref_bar\n" + "\n".join(rows) + "\n")
    bad["nan"] = (nan_csv, "p_ref_bar[123]=nan is not finite")

    t_back = t_s.copy()
    t_back[200:] -= 0.5
    backwards = directory / "backwards.csv"
    backwards.write_text("t_s,p_ref_bar\n" + "".join(f"{t:.6f},2.0\n" for t in t_back))
    bad["backwards"] = (backwards, "time does not increase at sample 200")

    slow = directory / "slow_10hz.csv"
    slow.write_text("t_s,p_ref_bar\n" + "".join(f"{k / 10:.3f},2.0\n" for k in range(100)))
    bad["10hz"] = (slow, "10 Hz is below 50 Hz")

    empty = directory / "empty.mcap"
    empty.write_bytes(b"")
    bad["empty"] = (empty, "file is empty")

    header = directory / "wrong_header.csv"
    header.write_text("time,pressure\n0.0,1.0\n0.005,1.0\n")
    bad["header"] = (header, "CSV header 'time,pressure' must start with 't_s,p_ref_bar'")
    return bad


@pytest.fixture(scope="module")
def laps(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    return make_laps(tmp_path_factory.mktemp("laps"))


@pytest.fixture(scope="module")
def bad_inputs(tmp_path_factory: pytest.TempPathFactory, laps: list[Path]) -> dict:
    return make_bad_inputs(tmp_path_factory.mktemp("bad"), laps[0])


def _assert_sane(outcome: LapOutcome) -> None:
    assert outcome.ok, outcome.error
    assert outcome.error is None
    kpis = outcome.result_json["kpis"]
    assert math.isfinite(kpis["mse_bar2"]) and kpis["mse_bar2"] >= 0.0
    # the tuned controller tracks a 0-15 bar request to well under 1 bar rms
    assert kpis["mse_bar2"] < 1.0
    assert kpis["braking_events"] >= 1
    assert len(outcome.result_json["events"]) == kpis["braking_events"]
    assert kpis["duration_s"] == pytest.approx(WINDOW_S, abs=0.05)


def _assert_readable_telemetry(path: Path) -> None:
    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        topics = {channel.topic for _, channel, _ in reader.iter_messages()}
    assert {"/bbw/telemetry", "/bbw/events"} <= topics


# --- grid -----------------------------------------------------------------------------


def test_expand_grid_is_the_cartesian_product_first_name_slowest() -> None:
    assert expand_grid({}) == [{}]
    assert expand_grid({"a": ["1", "2"], "b": ["x", "y", "z"]}) == [
        {"a": a, "b": b} for a in ("1", "2") for b in ("x", "y", "z")
    ]


# --- one job, in this process ---------------------------------------------------------


def test_good_lap_is_replayed_and_written_atomically(laps: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "lap00.mcap"
    outcome = run_job(LapJob(str(laps[0]), {}, {}, str(out), False))
    _assert_sane(outcome)
    assert outcome.out_path == str(out)
    assert outcome.result_json["source"] == str(laps[0])
    assert outcome.result_json["salvaged"] is False
    assert outcome.result_json["scenario"] == "replay:lap00.mcap"
    assert os.listdir(tmp_path) == ["lap00.mcap"]  # no temporary file left behind
    _assert_readable_telemetry(out)


@pytest.mark.parametrize(
    "kind", ["truncated", "no_lever", "nan", "10hz", "backwards", "empty", "header"]
)
def test_bad_input_fails_with_its_reason_and_writes_nothing(
    kind: str, bad_inputs: dict, tmp_path: Path
) -> None:
    path, phrase = bad_inputs[kind]
    out = tmp_path / f"{path.stem}.mcap"
    outcome = run_job(LapJob(str(path), {}, {}, str(out), False))
    assert not outcome.ok
    assert outcome.result_json is None and outcome.out_path is None
    assert phrase in outcome.error
    assert path.name in outcome.error  # the reason names the file
    assert "\n" not in outcome.error
    assert os.listdir(tmp_path) == []


def test_truncated_file_is_salvaged_on_request(bad_inputs: dict) -> None:
    path, _ = bad_inputs["truncated"]
    outcome = run_job(LapJob(str(path), {}, {}, None, True))
    assert outcome.ok, outcome.error
    assert outcome.result_json["salvaged"] is True
    assert 0.0 < outcome.result_json["kpis"]["duration_s"] < WINDOW_S


def test_overrides_are_validated_before_the_file_is_read(tmp_path: Path) -> None:
    missing = tmp_path / "does_not_exist.mcap"
    outcome = run_job(LapJob(str(missing), {"plant.x_dz_mm": "99"}, {}, None, False))
    assert not outcome.ok
    assert "plant.x_dz_mm" in outcome.error and "does_not_exist" not in outcome.error
    outcome = run_job(LapJob(str(missing), {}, {"plant.no_such_thing": "1"}, None, False))
    assert "plant.no_such_thing" in outcome.error


def test_a_job_names_exactly_one_of_a_file_and_a_scenario() -> None:
    with pytest.raises(ValueError, match="exactly one of path and scenario"):
        LapJob()
    with pytest.raises(ValueError, match="exactly one of path and scenario"):
        LapJob("lap.mcap", scenario="step")
    with pytest.raises(ValueError, match="salvage applies to lever files"):
        LapJob(scenario="step", salvage=True)
    with pytest.raises(UnknownScenarioError, match="no-such"):
        LapJob(scenario="no-such")
    assert LapJob(scenario="step").source == "scenario:step"
    assert LapJob("lap.mcap").source == "lap.mcap"


def test_a_scenario_job_runs_the_scenario_and_stores_the_tree_it_started_with(
    tmp_path: Path,
) -> None:
    out = tmp_path / "adaptation.mcap"
    grid = {"plant.a_bar_per_mm2": 3.0}
    outcome = run_job(LapJob(scenario="adaptation", grid_point=grid, out_path=str(out)))
    assert outcome.ok, outcome.error
    assert outcome.path == outcome.result_json["source"] == "scenario:adaptation"
    assert outcome.result_json["scenario"] == "adaptation"
    assert outcome.result_json["kpis"]["braking_events"] == 6
    _assert_readable_telemetry(out)
    with open(out, "rb") as stream:
        metadata = {m.name: m.metadata for m in make_reader(stream).iter_metadata()}
    params = json.loads(metadata["bbw.session"]["params"])
    assert params["plant.a_bar_per_mm2"] == 3.0
    # the scenario starts the model from a* = 0.4 a of the plant: that is what is stored
    assert params["controller.model.a_bar_per_mm2"] == pytest.approx(1.2)
    bad = run_job(LapJob(scenario="step", overrides={"plant.x_dz_mm": "99"}))
    assert not bad.ok and "plant.x_dz_mm" in bad.error


def test_grid_point_applies_on_top_of_overrides(laps: list[Path]) -> None:
    base = {"plant.x_dz_mm": "2.0"}
    a = run_job(LapJob(str(laps[0]), base, {}, None, False))
    b = run_job(LapJob(str(laps[0]), base, {"plant.x_dz_mm": "2.6"}, None, False))
    assert a.ok and b.ok
    # a longer dead zone takes longer to cross (more stroke before any pressure)
    crossing = "max_dead_zone_crossing_ms"
    assert b.result_json["kpis"][crossing] > a.result_json["kpis"][crossing]


def test_unwritable_output_is_a_failed_lap_not_an_exception(
    laps: list[Path], tmp_path: Path
) -> None:
    out = tmp_path / "no_such_dir" / "lap00.mcap"
    outcome = run_job(LapJob(str(laps[0]), {}, {}, str(out), False))
    assert not outcome.ok
    assert "no_such_dir" in outcome.error
    assert not out.parent.exists()


# --- measured telemetry ---------------------------------------------------------------


def test_measured_telemetry_is_compared_per_event(laps: list[Path], tmp_path: Path) -> None:
    from bbw.sessions.io.lever import read_lever

    ref = read_lever(laps[1])
    _, p_ref = resample(ref, PRESSURE_RATE_HZ)
    same = run_reference(p_ref, source="x")
    other = run_reference(p_ref, source="x", overrides={"plant.x_dz_mm": 2.4})
    results = {}
    for name, run in (("same", same), ("other", other)):
        tel = run.telemetry
        measured = {"t_s": tel["t_s"], "p_bar": tel["p_bar"], "x_mm": tel["x_mm"]}
        path = tmp_path / f"{name}.mcap"
        write_lever_mcap(path, ref.t_s, ref.p_ref_bar, measured=measured)
        outcome = run_job(LapJob(str(path), {}, {}, None, False))
        assert outcome.ok, outcome.error
        results[name] = outcome.result_json
    same_doc, other_doc = results["same"], results["other"]
    assert len(same_doc["measured"]["events"]) == len(same_doc["events"]) >= 1
    assert same_doc["measured"]["ticks_compared"] > 0
    # measured == simulated up to the 12 significant digits of the file format
    assert same_doc["measured"]["rms_p_error_bar"] < 1e-9
    assert same_doc["measured"]["rms_x_error_mm"] < 1e-9
    for event in same_doc["events"]:
        assert event["measured_rms_p_error_bar"] < 1e-9
    # a bike with a 0.4 mm longer dead zone sits visibly off in position
    assert other_doc["measured"]["rms_x_error_mm"] > 0.1
    assert other_doc["measured"]["rms_p_error_bar"] > 1e-3


def test_compare_measured_without_a_column_reports_none(laps: list[Path]) -> None:
    from bbw.sessions.io.lever import read_lever

    _, p_ref = resample(read_lever(laps[0]), PRESSURE_RATE_HZ)
    run = run_reference(p_ref, source="x")
    tel = run.telemetry
    comparison = compare_measured(tel, run.events, {"t_s": tel["t_s"], "p_bar": tel["p_bar"]})
    assert comparison["rms_x_error_mm"] is None
    assert comparison["rms_p_error_bar"] == pytest.approx(0.0, abs=1e-12)


# --- many jobs: process pool and Dask -------------------------------------------------


def _crash_on_marker(job: LapJob) -> LapOutcome:
    """Fault injection: the worker process dies on a file named ``*crash*``."""
    if "crash" in Path(job.path).name:
        os._exit(13)
    return run_job(job)


@pytest.fixture(scope="module")
def batch_jobs(laps: list[Path], bad_inputs: dict) -> list[LapJob]:
    paths = [*laps[:2], bad_inputs["nan"][0], *laps[2:], bad_inputs["truncated"][0]]
    return [LapJob(str(p), {}, {}, None, False) for p in paths]


def test_pool_and_local_cluster_give_identical_results_in_input_order(
    batch_jobs: list[LapJob],
) -> None:
    seen = []
    pool = run_batch(batch_jobs, workers=2, progress=lambda d, t, o: seen.append((d, t, o.path)))
    assert [d for d, _, _ in seen] == list(range(1, len(batch_jobs) + 1))
    assert {t for _, t, _ in seen} == {len(batch_jobs)}
    assert sorted(p for _, _, p in seen) == sorted(j.path for j in batch_jobs)

    dask = run_batch(batch_jobs, dask_local_workers=2)
    assert [o.path for o in pool] == [o.path for o in dask] == [j.path for j in batch_jobs]
    for a, b in zip(pool, dask, strict=True):
        assert a.ok == b.ok and a.error == b.error
        if a.ok:
            _assert_sane(a)
            assert a.result_json["kpis"] == b.result_json["kpis"]
            assert a.result_json["events"] == b.result_json["events"]
    assert [o.ok for o in pool] == [True, True, False, True, True, False]


def test_a_worker_crash_fails_only_its_lap(laps: list[Path], tmp_path: Path) -> None:
    crash = tmp_path / "crash_me.mcap"
    crash.write_bytes(laps[0].read_bytes())
    paths = [laps[0], laps[1], crash, laps[2], laps[3]]
    jobs = [LapJob(str(p), {}, {}, None, False) for p in paths]
    outcomes = run_batch(jobs, workers=2, _task=_crash_on_marker)
    assert [o.path for o in outcomes] == [str(p) for p in paths]
    assert [o.ok for o in outcomes] == [True, True, False, True, True]
    assert "worker process died" in outcomes[2].error and "twice" in outcomes[2].error
    for outcome in outcomes[:2] + outcomes[3:]:
        _assert_sane(outcome)


def _square_or_die(x: int) -> int:
    """Fault injection: the worker process dies on a negative number."""
    if x < 0:
        os._exit(13)
    return x * x


def test_the_worker_pool_fails_only_the_job_that_kills_its_worker() -> None:
    # the pool of the batch replay and of the server's sessions, used alone: the jobs a
    # worker death takes down with it are rerun alone and complete; the culprit fails
    pool = WorkerPool(2, pool_context(["bbw.sessions.batch"]))
    try:
        futures = [pool.submit(_square_or_die, x) for x in (2, -1, 3, 4)]
        assert [futures[k].result(timeout=120) for k in (0, 2, 3)] == [4, 9, 16]
        with pytest.raises(BrokenProcessPool, match="twice"):
            futures[1].result(timeout=120)
        assert pool.submit(_square_or_die, 5).result(timeout=120) == 25  # a fresh pool
    finally:
        pool.shutdown()


def test_run_batch_rejects_bad_options() -> None:
    with pytest.raises(ValueError, match="workers=0"):
        run_batch([], workers=0)
    with pytest.raises(ValueError, match="not both"):
        run_batch([], scheduler="tcp://127.0.0.1:1", dask_local_workers=1)
    assert run_batch([]) == []


# --- summary --------------------------------------------------------------------------


def test_summarize_per_grid_point_worst_events_and_failures(
    laps: list[Path], bad_inputs: dict
) -> None:
    grid = expand_grid({"plant.x_dz_mm": ["1.8", "2.4"]})
    paths = [laps[0], laps[1], bad_inputs["10hz"][0]]
    outcomes = [run_job(LapJob(str(p), {}, point, None, False)) for p in paths for point in grid]
    summary = summarize(outcomes)
    assert (summary["laps"], summary["ok"], summary["failed"]) == (6, 4, 2)
    assert [p["grid_point"] for p in summary["grid_points"]] == grid
    for point in summary["grid_points"]:
        assert (point["laps"], point["ok"]) == (3, 2)
        mine = [o for o in outcomes if o.ok and o.grid_point == point["grid_point"]]
        for name in RUN_KPIS:
            values = [o.result_json["kpis"][name] for o in mine]
            stats = point["kpis"][name]
            assert stats["mean"] == pytest.approx(np.mean(values), rel=1e-12)
            assert stats["worst"] == max(values)
            assert stats["worst_source"] in {o.path for o in mine}
    worst = summary["worst_events"]
    all_mse = sorted(
        (e["mse_bar2"] for o in outcomes if o.ok for e in o.result_json["events"]), reverse=True
    )
    assert [e["mse_bar2"] for e in worst] == all_mse[:5]
    assert all(e["source"] in {str(laps[0]), str(laps[1])} and e["event"] >= 0 for e in worst)
    assert [f["source"] for f in summary["failures"]] == [str(paths[2])] * 2
    assert all("below 50 Hz" in f["error"] for f in summary["failures"])


def test_lever_reference_from_window_is_valid(laps: list[Path]) -> None:
    """The test laps themselves: 10 s at 500 Hz from 0 s."""
    from bbw.sessions.io.lever import read_lever

    ref = read_lever(laps[0])
    assert isinstance(ref, LeverReference)
    assert ref.t_s[0] == 0.0 and ref.duration_s == pytest.approx(WINDOW_S, abs=0.01)
    assert ref.rate_hz == pytest.approx(500.0)
