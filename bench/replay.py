"""Batch replay throughput: process pool with 1 and 2 workers, and a Dask LocalCluster(2).

Generates ``--laps`` laps of the valle track (first rider, cut to ``--lap-s`` seconds)
once into a temporary directory, then replays the same batch three times with
:func:`bbw.sessions.batch.run_batch`, each lap writing its telemetry MCAP as
``bbw replay --out`` does. Wall times include starting the pool or the cluster; the
steady rate is measured from the first to the last finished lap. Also times writing the
telemetry MCAP of one lap.

Targets: 2-worker speedup >= 1.7x over 1 worker; Dask/pool wall-time ratio <= 1.3x;
one 100 s lap written in <= 0.5 s.

``--throughput N`` measures runs per second per core on 2 workers, one job per worker call
(the code path before issue 12, ``chunk_size=1``) against jobs in chunks (the default), for
N replay jobs and for N runs of the robustness campaign (``campaign_task``), in the same
run. ``--grid-jobs N`` replays ``--laps`` laps x a grid of ``plant.x_dz_mm`` values, N
jobs, on 2 workers with the KPI table and the default telemetry (the 10 worst runs), and
reports the wall time, the files written and their size.

Usage: ``python bench/replay.py [--laps 200] [--lap-s 100] [--no-write] [--keep DIR]
[--skip-dask] [--throughput N] [--grid-jobs N] [--only-extra]``
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from bbw.sessions.batch import LapJob, LapOutcome, run_batch, run_job
from bbw.sessions.batch_output import DEFAULT_TELEMETRY, run_batch_keeping

TARGET_SPEEDUP = 1.7
TARGET_DASK_RATIO = 1.3
TARGET_RRD_S = 0.3
TARGET_WRITE_S = 0.5


def _write_lap(args: tuple[int, int, float, str]) -> str:
    """Lap ``index`` of the stint ``seed`` cut to ``lap_s`` seconds, as a lever MCAP."""
    from bbw.sessions.circuit import load_track
    from bbw.sessions.lapgen import generate_lap, riders

    index, seed, lap_s, directory = args
    rng = np.random.default_rng(np.random.SeedSequence([seed, index]))
    trace = generate_lap(load_track("valle"), lap_index=index, rider=riders()[0], rng=rng)
    keep = trace.t_s < lap_s
    from bbw.sessions.io.lever import write_lever_mcap

    path = Path(directory) / f"valle_lap{index:04d}.mcap"
    write_lever_mcap(path, trace.t_s[keep], trace.p_ref_bar[keep], metadata=trace.metadata())
    return str(path)


def generate(directory: Path, laps: int, lap_s: float) -> list[str]:
    """Write the laps (in parallel; reuses the files already there)."""
    directory.mkdir(parents=True, exist_ok=True)
    wanted = [directory / f"valle_lap{k:04d}.mcap" for k in range(laps)]
    missing = [(k, 2024, lap_s, str(directory)) for k, p in enumerate(wanted) if not p.exists()]
    if missing:
        with ProcessPoolExecutor(max_workers=os.cpu_count()) as pool:
            list(pool.map(_write_lap, missing, chunksize=4))
    return [str(p) for p in wanted]


class _Clock:
    """Progress callback that records when each lap finished."""

    def __init__(self) -> None:
        self.times: list[float] = []

    def __call__(self, done: int, total: int, outcome: LapOutcome) -> None:
        self.times.append(time.perf_counter())


def timed_batch(label: str, jobs: list[LapJob], **mode: object) -> dict[str, float]:
    clock = _Clock()
    start = time.perf_counter()
    outcomes = run_batch(jobs, progress=clock, **mode)
    wall = time.perf_counter() - start
    failed = [o for o in outcomes if not o.ok]
    if failed:
        raise SystemExit(f"{label}: {len(failed)} laps failed, e.g. {failed[0].error}")
    span = clock.times[-1] - clock.times[0]
    steady = (len(jobs) - 1) / span if span > 0 else float("nan")
    row = {
        "wall_s": wall,
        "laps_per_s": len(jobs) / wall,
        "steady_laps_per_s": steady,
        "startup_s": clock.times[0] - start,
    }
    print(
        f"  {label:<22} {wall:7.2f} s  {row['laps_per_s']:6.2f} laps/s"
        f"  (steady {steady:6.2f} laps/s, first lap after {row['startup_s']:.2f} s)",
        flush=True,
    )
    return row


def time_write(path: str) -> tuple[float, float, float]:
    """Best of three: writing the telemetry MCAP and the Rerun recording of the lap in
    ``path``; its duration."""
    from bbw.core.params import flatten
    from bbw.core.simulation import PRESSURE_RATE_HZ
    from bbw.sessions.io.lever import read_lever, resample
    from bbw.sessions.io.rerun_output import write_rrd
    from bbw.sessions.io.telemetry_mcap import write_telemetry_mcap
    from bbw.sessions.runner import run_reference

    _, p_ref = resample(read_lever(path), PRESSURE_RATE_HZ)
    result = run_reference(p_ref, source=Path(path).name)
    best = float("inf")
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(3):
            start = time.perf_counter()
            write_telemetry_mcap(
                Path(tmp) / "lap.mcap",
                result.telemetry,
                result.events,
                scenario=result.scenario,
                params=flatten(result.params),
                version="bench",
                parameter_changes=result.parameter_changes,
            )
            best = min(best, time.perf_counter() - start)
        best_rrd = float("inf")
        for k in range(3):
            start = time.perf_counter()
            write_rrd(Path(tmp) / "lap.rrd", result.telemetry, result.events,
                      session_id=f"bench-{k}")
            best_rrd = min(best_rrd, time.perf_counter() - start)
    return best, best_rrd, result.kpis["duration_s"]


def _rate(label: str, jobs: list[LapJob], workers: int, **mode: object) -> float:
    """Runs per second per core of ``jobs`` on ``workers`` workers (pool start included)."""
    per_core = timed_batch(label, jobs, workers=workers, **mode)["laps_per_s"] / workers
    print(f"  {'':<22} = {per_core:.2f} runs/s per core", flush=True)
    return per_core


def _run_job_as_before(job: LapJob) -> LapOutcome:
    """:func:`run_job` reading its lap afresh, as every job did before issue 12."""
    from bbw.sessions import batch

    batch._read_resampled.cache_clear()
    return batch.run_job(job)


def throughput(paths: list[str], n: int, workers: int = 2) -> None:
    """Runs/s per core, one job per call (before) and in chunks (after)."""
    from bbw.core.params import Params
    from bbw.sessions.robustness import DEFAULT_SCENARIOS, campaign_task, sample_plants

    points = max(1, n // len(paths))  # laps x grid, lap-major as bbw replay orders them
    replay = [LapJob(p, {}, {"plant.x_dz_mm": round(1.8 + 0.05 * k, 2)}, None, False)
              for p in paths for k in range(points)][:n]
    base = Params().plant
    plants = sample_plants(max(1, n // len(DEFAULT_SCENARIOS)), seed=0)
    campaign = [LapJob(scenario=s, grid_point=plant.overrides(base))
                for plant in plants for s in DEFAULT_SCENARIOS]
    print(f"\nthroughput on {workers} workers ({n} replay jobs, {len(campaign)} campaign runs)")
    rows = {}
    cases = (("replay", replay, _run_job_as_before, run_job),
             ("campaign", campaign, campaign_task, campaign_task))
    for name, jobs, old_task, task in cases:
        before = _rate(f"{name}, one job per call (before)", jobs, workers, chunk_size=1,
                       _task=old_task)
        after = _rate(f"{name}, in chunks (after)", jobs, workers, _task=task)
        rows[name] = (before, after)
    for name, (before, after) in rows.items():
        print(f"{name:<9} {before:7.2f} -> {after:7.2f} runs/s per core ({after / before:.2f}x)")


def grid_replay(paths: list[str], n_jobs: int, out: Path, workers: int = 2) -> None:
    """``n_jobs`` = laps x grid points with the KPI table and the default telemetry."""
    points = -(-n_jobs // len(paths))
    grid = [{"plant.x_dz_mm": round(1.0 + 2.0 * k / points, 4)} for k in range(points)]
    jobs = [LapJob(p, {}, point, str(out / f"{Path(p).stem}__{k:04d}.mcap"), False)
            for p in paths for k, point in enumerate(grid)][:n_jobs]
    out.mkdir(parents=True, exist_ok=True)
    clock = _Clock()
    start = time.perf_counter()
    outcomes = run_batch_keeping(jobs, telemetry=DEFAULT_TELEMETRY, table=out / "kpis.parquet",
                                 workers=workers, progress=clock)
    wall = time.perf_counter() - start
    files = [f for f in out.iterdir() if f.is_file()]
    size = sum(f.stat().st_size for f in files)
    failed = sum(1 for o in outcomes if not o.ok)
    print(f"\n{len(jobs)}-job grid replay ({len(paths)} laps x {points} grid points) on"
          f" {workers} workers, KPI table and telemetry {DEFAULT_TELEMETRY}:")
    print(f"  wall {wall:.1f} s ({len(jobs) / wall:.2f} runs/s, "
          f"{len(jobs) / wall / workers:.2f} per core), {failed} failed;"
          f" first pass ended {clock.times[-1] - start:.1f} s")
    print(f"  {len(files)} files written, {size / 1e6:.1f} MB in total"
          f" (kpis.parquet {(out / 'kpis.parquet').stat().st_size / 1e6:.2f} MB)")


def _verdict(ok: bool) -> str:
    return "ok" if ok else "MISSED"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--laps", type=int, default=200, help="laps in the batch")
    parser.add_argument("--lap-s", type=float, default=100.0, help="length of each lap [s]")
    parser.add_argument("--no-write", action="store_true", help="do not write telemetry")
    parser.add_argument("--keep", type=Path, help="generate into (and reuse) this directory")
    parser.add_argument("--skip-dask", action="store_true", help="only the process pool")
    parser.add_argument("--throughput", type=int, metavar="N",
                        help="runs/s per core before/after chunking, N runs each")
    parser.add_argument("--grid-jobs", type=int, metavar="N",
                        help="an N-job grid replay with KPI table and default telemetry")
    parser.add_argument("--only-extra", action="store_true",
                        help="only --throughput and --grid-jobs, not the pool/Dask comparison")
    args = parser.parse_args(argv)

    root = Path(tempfile.mkdtemp(prefix="bbw-bench-replay-"))
    lap_dir = args.keep or root / "laps"
    try:
        start = time.perf_counter()
        paths = generate(lap_dir, args.laps, args.lap_s)
        print(
            f"{args.laps} laps of {args.lap_s:g} s (valle) in {lap_dir}"
            f" ({time.perf_counter() - start:.1f} s to prepare); {os.cpu_count()} CPUs"
        )

        def jobs(tag: str) -> list[LapJob]:
            out = root / tag
            out.mkdir(exist_ok=True)
            return [
                LapJob(p, {}, {}, None if args.no_write else str(out / Path(p).name), False)
                for p in paths
            ]

        if args.throughput:
            throughput(paths, args.throughput)
        if args.grid_jobs:
            grid_replay(paths, args.grid_jobs, root / "grid")
        if args.only_extra:
            return 0
        one = timed_batch("process pool, 1 worker", jobs("pool1"), workers=1)
        two = timed_batch("process pool, 2 workers", jobs("pool2"), workers=2)
        dask = None
        if not args.skip_dask:
            dask = timed_batch("Dask LocalCluster(2)", jobs("dask2"), dask_local_workers=2)
        write_s, rrd_s, lap_s = time_write(paths[0])

        speedup = one["wall_s"] / two["wall_s"]
        steady_speedup = two["steady_laps_per_s"] / one["steady_laps_per_s"]
        print()
        print(
            f"speedup 2 vs 1 workers   {speedup:5.2f}x  (steady {steady_speedup:.2f}x)"
            f"  target >= {TARGET_SPEEDUP}x  {_verdict(speedup >= TARGET_SPEEDUP)}"
        )
        if dask is not None:
            ratio = dask["wall_s"] / two["wall_s"]
            steady_ratio = two["steady_laps_per_s"] / dask["steady_laps_per_s"]
            print(
                f"Dask / pool wall time    {ratio:5.2f}x  (steady {steady_ratio:.2f}x)"
                f"  target <= {TARGET_DASK_RATIO}x  {_verdict(ratio <= TARGET_DASK_RATIO)}"
            )
        print(
            f"telemetry MCAP of one {lap_s:g} s lap written in {write_s:.3f} s"
            f"  target <= {TARGET_WRITE_S} s  {_verdict(write_s <= TARGET_WRITE_S)}"
        )
        print(
            f"Rerun recording of one {lap_s:g} s lap written in {rrd_s:.3f} s"
            f"  target <= {TARGET_RRD_S} s  {_verdict(rrd_s <= TARGET_RRD_S)}"
        )
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
