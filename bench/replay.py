"""Batch replay throughput: process pool with 1 and 2 workers, and a Dask LocalCluster(2).

Generates ``--laps`` laps of the valle track (first rider, cut to ``--lap-s`` seconds)
once into a temporary directory, then replays the same batch three times with
:func:`bbw.sessions.batch.run_batch`, each lap writing its telemetry MCAP as
``bbw replay --out`` does. Wall times include starting the pool or the cluster; the
steady rate is measured from the first to the last finished lap. Also times writing the
telemetry MCAP of one lap.

Targets: 2-worker speedup >= 1.7x over 1 worker; Dask/pool wall-time ratio <= 1.3x;
one 100 s lap written in <= 0.5 s.

Usage: ``python bench/replay.py [--laps 200] [--lap-s 100] [--no-write] [--keep DIR]``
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

from bbw.sessions.batch import LapJob, LapOutcome, run_batch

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


def _verdict(ok: bool) -> str:
    return "ok" if ok else "MISSED"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--laps", type=int, default=200, help="laps in the batch")
    parser.add_argument("--lap-s", type=float, default=100.0, help="length of each lap [s]")
    parser.add_argument("--no-write", action="store_true", help="do not write telemetry")
    parser.add_argument("--keep", type=Path, help="generate into (and reuse) this directory")
    parser.add_argument("--skip-dask", action="store_true", help="only the process pool")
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
