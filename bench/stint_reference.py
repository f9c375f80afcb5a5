"""``bbw run stint`` end to end against a compiled single-loop reference of the same
plant and controller physics.

Run from the repository root::

    .venv/bin/python bench/stint_reference.py            # table, 10 laps
    .venv/bin/python bench/stint_reference.py --laps 20 --json

The reference is one numba-compiled loop over every pressure tick of the stint calling
the kernel's own tick (``bbw.core.kernel.advance`` on one tick, compiled into the loop:
the same plant, cascade, supervisor and RLS code), with its inputs (lever reference,
drifting map, sensor noise, fault arrays) prepared beforehand exactly as
``Simulation.run`` prepares them (captured from one), writing each tick's telemetry row
into one reused row and keeping the run's KPIs as running sums: what a standalone
compiled simulator of the stint would do, with no Python between ticks. Its real-time
factor is the simulated time over the loop's wall time (best of three before ours and
three after: on a shared machine the load changes within a run); building the inputs
is not counted, which favours the reference.

Ours is measured end to end: ``bbw run stint --set scenario.laps=N`` in a fresh process
(wall time, imports and numba cache load included), and the same ``main([...])`` in
this process (warm, what a long-running worker pays; best of three, as the reference),
without and with ``--mcap``. The table gives both, and the fresh process's start-up
(its wall time less the warm run's): a long stint (``--laps 100``) amortises it.
Target (issue 12): ours >= 1x the reference's real-time factor.

``--breakdown`` adds where the time goes: in a fresh process, the imports of ``bbw``'s
command line and the first kernel call (the numba cache load); in this process, a
profile (cProfile, which inflates the Python parts a little) of each warm run split into
the kernel, the stint's inputs (laps, drift, map), the rest of ``Simulation.step`` (the
chunk's inputs, noise and fault arrays), the KPIs and events, the telemetry MCAP and
the argument parsing.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
for folder in (ROOT, ROOT / "bench"):
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))

import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

from bbw.core.kernel import advance  # noqa: E402
from bbw.core.telemetry import COLUMN_INDEX, COLUMNS  # noqa: E402

_P_REF, _P, _I = COLUMN_INDEX["p_ref_bar"], COLUMN_INDEX["p_bar"], COLUMN_INDEX["i_a"]


@njit(cache=True)
def reference_loop(state, cfg, scfg, coef, p_ref_pa, i_ol, a_pa, b_pa, noise_p, noise_x,
                   p_offset, p_stuck, i_limit, row):  # noqa: ANN001, ANN201 - numba types
    """The stint in one compiled loop: (sum of squared pressure error while braking
    [bar^2], braking ticks, max |i| [A])."""
    n = p_ref_pa.shape[0]
    sub = noise_x.shape[0] // n
    sq_error, braking, max_i = 0.0, 0, 0.0
    for k in range(n):
        advance(state, cfg, scfg, coef, p_ref_pa[k : k + 1], i_ol[k : k + 1], a_pa[k : k + 1],
                b_pa[k : k + 1], noise_p[k : k + 1], noise_x[k * sub : (k + 1) * sub],
                p_offset[k : k + 1], p_stuck[k : k + 1], i_limit[k : k + 1], row)
        if row[0, _P_REF] > 0.0:
            sq_error += (row[0, _P_REF] - row[0, _P]) ** 2
            braking += 1
        max_i = max(max_i, abs(row[0, _I]))
    return sq_error, braking, max_i


def time_reference(laps: int) -> dict[str, Any]:
    from kernel import capture_advance_args

    from bbw.core.params import Params, with_overrides
    from bbw.core.simulation import PRESSURE_RATE_HZ
    from bbw.sessions.scenarios import get_scenario

    params, inputs = get_scenario("stint").build(
        with_overrides(Params(), {"scenario.laps": laps}))
    state0, *args = capture_advance_args(params, inputs)
    args = args[:-1]  # the telemetry array: the reference writes one row
    row = np.empty((1, len(COLUMNS)))
    reference_loop(state0.copy(), *args, row)  # compiled (or loaded from the cache)
    best = float("inf")
    for _ in range(3):
        state = state0.copy()
        start = time.perf_counter()
        sq_error, braking, max_i = reference_loop(state, *args, row)
        best = min(best, time.perf_counter() - start)
    sim_s = len(inputs) / PRESSURE_RATE_HZ
    return {"sim_s": sim_s, "loop_s": best, "x_real_time": sim_s / best,
            "mse_bar2": sq_error / max(braking, 1), "max_abs_current_a": max_i}


def time_ours(laps: int, folder: Path) -> dict[str, Any]:
    from bbw.sessions.cli.main import main

    mcap = folder / "stint.mcap"
    argv = ["run", "stint", "--set", f"scenario.laps={laps}", "--json"]
    out: dict[str, Any] = {}
    for label, extra in (("", []), ("_mcap", ["--mcap", str(mcap)])):
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "bbw.sessions.cli.main", *argv, *extra],
                       check=True, capture_output=True, cwd=ROOT)
        out[f"process{label}_s"] = time.perf_counter() - start
        best = float("inf")
        with contextlib.redirect_stdout(io.StringIO()) as printed:
            main(argv + extra)  # warm: compiled kernel and tracks loaded
            for _ in range(3):  # best of three, as the reference
                start = time.perf_counter()
                main(argv + extra)
                best = min(best, time.perf_counter() - start)
        out[f"in_process{label}_s"] = best
        out["kpis"] = json.loads(printed.getvalue().strip().splitlines()[-1])["kpis"]
    return out


_STARTUP_CHILD = """
import time
start = time.perf_counter()
import numpy as np
from bbw.sessions.cli.main import main
from bbw.core.params import Params
from bbw.core.simulation import Inputs, simulate
imported = time.perf_counter()
simulate(Params(), Inputs(np.zeros(2)))
print(imported - start, time.perf_counter() - imported)
"""

#: The parts of a profiled run: (label, file, function) whose cumulative times are
#: reported; ``Simulation.step`` less the kernel and the stint's inputs it calls.
_PARTS = (
    ("kernel (advance)", "core/kernel.py", "advance"),
    ("stint inputs (laps, drift, map)", "core/simulation.py", "_pull"),
    ("Simulation.step: chunk inputs, noise, faults", "core/simulation.py", "step"),
    ("KPIs and events, whole run", "sessions/runner.py", "_finish"),
    ("KPIs and events, chunk by chunk", "sessions/runner.py", "add"),
    ("telemetry MCAP", "sessions/io/telemetry_mcap.py", "add_telemetry"),
    ("argument parsing", "sessions/cli/main.py", "build_parser"),
)


def breakdown(laps: int, folder: Path) -> dict[str, Any]:
    """Where the time of ``bbw run stint`` goes (see the module docstring), s."""
    import cProfile
    import pstats

    from bbw.sessions.cli.main import main

    proc = subprocess.run([sys.executable, "-c", _STARTUP_CHILD], check=True,
                          capture_output=True, text=True, cwd=ROOT)
    import_s, first_call_s = map(float, proc.stdout.split())
    out: dict[str, Any] = {"fresh_process": {"imports_s": import_s,
                                             "first_kernel_call_s": first_call_s}}
    argv = ["run", "stint", "--set", f"scenario.laps={laps}", "--json"]
    for label, extra in (("run", []), ("run_mcap", ["--mcap", str(folder / "stint.mcap")])):
        with contextlib.redirect_stdout(io.StringIO()):
            main(argv + extra)  # warm
            profile = cProfile.Profile()
            start = time.perf_counter()
            profile.runcall(main, argv + extra)
            total = time.perf_counter() - start
        stats = pstats.Stats(profile).stats
        cumulative = {name: 0.0 for name, _, _ in _PARTS}
        for (filename, _, function), (_, _, _, ct, _) in stats.items():
            for name, file, func in _PARTS:
                if filename.endswith(file) and function == func:
                    cumulative[name] += ct
        cumulative["Simulation.step: chunk inputs, noise, faults"] -= (
            cumulative["kernel (advance)"] + cumulative["stint inputs (laps, drift, map)"])
        parts = {name: t for name, t in cumulative.items() if t > 0}
        parts["rest"] = total - sum(parts.values())
        out[label] = {"total_s": total, "parts_s": parts}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--laps", type=int, default=10)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--breakdown", action="store_true", help="also where the time goes")
    args = ap.parse_args(argv)
    load_start = os.getloadavg()[0]
    ref = time_reference(args.laps)
    with tempfile.TemporaryDirectory(prefix="bbw-bench-stint-") as tmp:
        ours = time_ours(args.laps, Path(tmp))
        # timed again after ours, the best kept: on a shared machine the load changes
        # within a run, and the reference gets the quieter moment of the two
        ref = min(ref, time_reference(args.laps), key=lambda r: r["loop_s"])
        parts = breakdown(args.laps, Path(tmp)) if args.breakdown else None
    sim_s = ref["sim_s"]
    report = {"laps": args.laps, "load_average": (load_start, os.getloadavg()[0]), "reference": ref,
              "ours": ours, "breakdown": parts}
    ours["startup_s"] = ours["process_s"] - ours["in_process_s"]
    for key in ("process_s", "in_process_s", "process_mcap_s", "in_process_mcap_s"):
        ours[key.replace("_s", "_x_real_time")] = sim_s / ours[key]
        ours[key.replace("_s", "_vs_reference")] = sim_s / ours[key] / ref["x_real_time"]
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"stint of {args.laps} laps, {sim_s:.0f} s simulated"
          f" (load average {load_start:.1f} at the start,"
          f" {report['load_average'][1]:.1f} at the end)")
    print(f"  compiled single-loop reference   {ref['loop_s']:7.2f} s"
          f"  {ref['x_real_time']:7.0f}x real time")
    for label, key in (("bbw run stint, in process (warm)", "in_process"),
                       ("bbw run stint, fresh process", "process"),
                       ("bbw run stint --mcap, in process", "in_process_mcap"),
                       ("bbw run stint --mcap, fresh process", "process_mcap")):
        print(f"  {label:34} {ours[key + '_s']:7.2f} s  {ours[key + '_x_real_time']:7.0f}x"
              f" real time = {ours[key + '_vs_reference']:.2f}x the reference")
    print(f"  fresh process start-up (fresh less warm): {ours['startup_s']:.2f} s")
    print(f"  KPIs: reference mse {ref['mse_bar2']:.4g} bar^2, max |i| "
          f"{ref['max_abs_current_a']:.4g} A; ours mse {ours['kpis']['mse_bar2']:.4g} bar^2,"
          f" max |i| {ours['kpis']['max_abs_current_a']:.4g} A")
    if parts is not None:
        fresh = parts["fresh_process"]
        print(f"  fresh process: imports {fresh['imports_s']:.2f} s, first kernel call"
              f" (numba cache load) {fresh['first_kernel_call_s']:.2f} s")
        for label, title in (("run", "bbw run stint"), ("run_mcap", "bbw run stint --mcap")):
            print(f"  {title}, in process, profiled: {parts[label]['total_s']:.2f} s")
            for name, t in parts[label]["parts_s"].items():
                print(f"    {name:46} {t:6.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
