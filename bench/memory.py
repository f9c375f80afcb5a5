"""Peak memory and time of a 20-lap stint, each measurement in a fresh process.

Run from the repository root::

    .venv/bin/python bench/memory.py                 # table
    .venv/bin/python bench/memory.py --json
    .venv/bin/python bench/memory.py --laps 50 --tracemalloc --cold
    .venv/bin/python bench/memory.py --cli-mcap      # bbw run stint --mcap, 10 and 100 laps

The child process imports the packages, records its RSS, then calls
``bbw.sessions.runner.run_scenario("stint", {"scenario.laps": LAPS})`` once and reports
its peak resident set (``resource.getrusage(RUSAGE_SELF).ru_maxrss``), the wall time
of the call and the size of the telemetry it returned. The parent cross-checks the
peak with ``RUSAGE_CHILDREN``. ``--tracemalloc`` runs a second child under
:mod:`tracemalloc` for the peak of Python/numpy allocations (slower; its time is not
the figure to quote).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

TARGET_MB = 400.0
#: bbw run stint --mcap (issue 12): peak for 100 laps, and its growth from 10 laps [MB].
CLI_TARGET_MB = 500.0
CLI_GROWTH_MB = 50.0
_CLI_CHILD = """
import runpy, sys, time
sys.argv = ["bbw", *sys.argv[1:]]
start = time.perf_counter()
try:
    runpy.run_module("bbw.sessions.cli.main", run_name="__main__")
except SystemExit as exc:
    if exc.code:
        raise
with open("/proc/self/status") as f:  # VmHWM: this process's peak (ru_maxrss keeps the
    peak_kib = next(int(l.split()[1]) for l in f if l.startswith("VmHWM"))  # parent's)
print(peak_kib, time.perf_counter() - start, file=sys.stderr)
"""


def measure_cli_mcap(laps: int) -> dict:
    """Peak RSS and wall time of ``bbw run stint --mcap`` of ``laps`` laps, fresh process."""
    with tempfile.TemporaryDirectory(prefix="bbw-bench-memory-") as tmp:
        out = Path(tmp) / "stint.mcap"
        cmd = [sys.executable, "-c", _CLI_CHILD, "run", "stint", "--set",
               f"scenario.laps={laps}", "--mcap", str(out)]
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        if proc.returncode != 0:
            raise SystemExit(f"bbw run failed ({proc.returncode}):\n{proc.stderr}")
        maxrss_kib, wall_s = proc.stderr.strip().splitlines()[-1].split()
        return {"laps": laps, "peak_rss_mb": int(maxrss_kib) / 1024, "wall_s": float(wall_s),
                "mcap_mb": out.stat().st_size / 2**20}


def cli_mcap_report() -> dict:
    small, large = measure_cli_mcap(10), measure_cli_mcap(100)
    growth = large["peak_rss_mb"] - small["peak_rss_mb"]
    return {"10_laps": small, "100_laps": large, "growth_mb": growth,
            "load_average": os.getloadavg(),
            "peak_target_met": large["peak_rss_mb"] <= CLI_TARGET_MB,
            "growth_target_met": growth <= CLI_GROWTH_MB}


def _rss_mb() -> float:
    """Current resident set of this process, MB (Linux /proc)."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * resource.getpagesize() / 2**20


def _maxrss_mb(who: int) -> float:
    # ru_maxrss is in KiB on Linux (bytes on macOS)
    scale = 1.0 if sys.platform == "darwin" else 1024.0
    return resource.getrusage(who).ru_maxrss * scale / 2**20


def _child(laps: int, trace: bool) -> None:
    if trace:
        import tracemalloc

        tracemalloc.start()
    t0 = time.perf_counter()
    from bbw.sessions.runner import run_scenario

    import_s = time.perf_counter() - t0
    rss_after_import = _rss_mb()
    maxrss_after_import = _maxrss_mb(resource.RUSAGE_SELF)
    traced_before = 0.0
    if trace:
        tracemalloc.reset_peak()
        traced_before = tracemalloc.get_traced_memory()[0] / 2**20
    t1 = time.perf_counter()
    result = run_scenario("stint", {"scenario.laps": laps})
    run_s = time.perf_counter() - t1
    out = {
        "laps": laps,
        "import_s": import_s,
        "run_s": run_s,
        "sim_s": result.kpis["duration_s"],
        "ticks": len(result.telemetry),
        "telemetry_mb": result.telemetry.data.nbytes / 2**20,
        "braking_events": len(result.events),
        "rss_after_import_mb": rss_after_import,
        "maxrss_after_import_mb": maxrss_after_import,
        "rss_end_mb": _rss_mb(),
        "peak_rss_mb": _maxrss_mb(resource.RUSAGE_SELF),
    }
    if trace:
        out["tracemalloc_peak_mb"] = tracemalloc.get_traced_memory()[1] / 2**20
        out["tracemalloc_before_run_mb"] = traced_before
    from bbw.core.kernel import advance

    # a miss means this process compiled the kernel (LLVM), which costs time and memory
    out["advance_cache_hits"] = sum(advance.stats.cache_hits.values())
    out["advance_cache_misses"] = sum(advance.stats.cache_misses.values())
    print(json.dumps(out))


def measure(laps: int, trace: bool = False, cold: bool = False) -> dict:
    """Run :func:`_child` in a fresh interpreter and return its report.

    ``cold`` points ``NUMBA_CACHE_DIR`` at an empty directory, so that the child
    compiles the kernel as on a fresh install or after a change to ``core/``.
    """
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_child", "--laps", str(laps)]
    if trace:
        cmd.append("--tracemalloc")
    env = dict(os.environ)
    with tempfile.TemporaryDirectory(prefix="bbw-numba-cold-") as tmp:
        if cold:
            env["NUMBA_CACHE_DIR"] = tmp
        before = _maxrss_mb(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"child failed ({proc.returncode}):\n{proc.stderr}")
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    report["process_wall_s"] = wall
    # RUSAGE_CHILDREN reports the largest child so far; only meaningful if it grew
    after = _maxrss_mb(resource.RUSAGE_CHILDREN)
    report["parent_view_children_maxrss_mb"] = after if after > before else None
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--laps", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--tracemalloc", action="store_true", help="also a tracemalloc child")
    ap.add_argument(
        "--cold", action="store_true", help="also a child with an empty numba cache (compiles)"
    )
    ap.add_argument("--cli-mcap", action="store_true",
                    help="bbw run stint --mcap of 10 and 100 laps instead")
    ap.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._child:
        _child(args.laps, args.tracemalloc)
        return 0
    if args.cli_mcap:
        cli = cli_mcap_report()
        if args.json:
            print(json.dumps(cli, indent=2))
            return 0
        print(f"bbw run stint --set scenario.laps=N --mcap FILE, fresh process"
              f" (load average {cli['load_average'][0]:.1f})")
        for key in ("10_laps", "100_laps"):
            r = cli[key]
            print(f"  {r['laps']:>3} laps: peak RSS {r['peak_rss_mb']:6.1f} MB,"
                  f" {r['wall_s']:6.1f} s, MCAP {r['mcap_mb']:.0f} MB")
        peak_ok = "met" if cli["peak_target_met"] else "NOT met"
        print(f"  100 laps <= {CLI_TARGET_MB:.0f} MB: {peak_ok};"
              f" growth {cli['growth_mb']:.1f} MB <= {CLI_GROWTH_MB:.0f} MB:"
              f" {'met' if cli['growth_target_met'] else 'NOT met'}")
        return 0

    rep = measure(args.laps)
    if args.tracemalloc:
        rep["tracemalloc_child"] = measure(args.laps, trace=True)
    if args.cold:
        rep["cold_cache_child"] = measure(args.laps, cold=True)
    rep["target_mb"] = TARGET_MB
    rep["target_met"] = rep["peak_rss_mb"] < TARGET_MB
    if args.json:
        print(json.dumps(rep, indent=2))
        return 0

    def row(label, value):
        print(f"  {label:<44} {value}")

    print(f'run_scenario("stint", {{"scenario.laps": {rep["laps"]}}}) in a fresh process')
    row(
        "simulated",
        f"{rep['sim_s']:.1f} s ({rep['ticks']} ticks, {rep['braking_events']} braking events)",
    )
    row("import bbw.sessions.runner", f"{rep['import_s']:.2f} s")
    row(
        "run_scenario wall time",
        f"{rep['run_s']:.2f} s = {rep['sim_s'] / rep['run_s']:.0f}x real time",
    )
    row("whole process wall time", f"{rep['process_wall_s']:.2f} s")
    row("RSS after imports", f"{rep['rss_after_import_mb']:.1f} MB")
    row(
        "peak RSS (ru_maxrss)",
        f"{rep['peak_rss_mb']:.1f} MB (target < {TARGET_MB:.0f} MB: "
        f"{'met' if rep['target_met'] else 'NOT met'})",
    )
    above = rep["peak_rss_mb"] - rep["maxrss_after_import_mb"]
    row("  of which above the imports", f"{above:.1f} MB")
    row("telemetry array returned", f"{rep['telemetry_mb']:.1f} MB")
    if rep["parent_view_children_maxrss_mb"] is not None:
        row("parent's RUSAGE_CHILDREN maxrss", f"{rep['parent_view_children_maxrss_mb']:.1f} MB")
    row(
        "kernel from numba cache (hits / misses)",
        f"{rep['advance_cache_hits']} / {rep['advance_cache_misses']}"
        + ("  <- this run compiled the kernel" if rep["advance_cache_misses"] else ""),
    )
    if args.cold:
        cc = rep["cold_cache_child"]
        row(
            "empty numba cache (compiles): peak RSS, time",
            f"{cc['peak_rss_mb']:.1f} MB, run_scenario {cc['run_s']:.2f} s",
        )
    if args.tracemalloc:
        tm = rep["tracemalloc_child"]
        row(
            "tracemalloc: traced before run / peak in run",
            f"{tm['tracemalloc_before_run_mb']:.1f} MB / {tm['tracemalloc_peak_mb']:.1f} MB "
            f"(its peak RSS {tm['peak_rss_mb']:.1f} MB)",
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
