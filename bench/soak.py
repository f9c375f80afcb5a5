"""Soak: many live sessions at once on the real server (uvicorn subprocess) for a minute.

``--sessions`` live sessions (``POST /sessions`` with ``"live": true``) of a scenario that
lasts longer than the soak run together for ``--duration-s`` of wall-clock time, then
are stopped (``POST /sessions/{id}/stop``, files written). Measured meanwhile:

1. **pacing** — ``progress_t_s`` of every session (``GET /sessions``, once a second)
   against the wall clock since the session started (``started_at``): the simulated
   seconds advanced per wall-clock second over its run, as a deviation from real time
   [%]; the same over the soak window alone; and how far it fell behind the wall clock at
   worst [s]. The soak window opens once every session is running.
2. **memory** — RSS of the server process plus all its descendants (workers, forkserver,
   live processes), sampled every second: the growth from the first to the last 10 s of
   the soak (median of each window) and the peak [MB]; the same for PSS, which counts a
   page shared by forked processes once. A live session keeps its telemetry until it
   ends (its files are written from it), ~29 kB/s each: that much growth is expected,
   and the bound applies to the growth beyond it (which can be negative: the telemetry
   partly fills heap that the start-up had already made resident).
3. **event loop** — latency of ``GET /health`` every ``--health-interval-s`` (p50, p99,
   max [ms]) and the server's own largest loop lag over the soak.

Targets: every session within 5 % of real time; memory growth beyond the telemetry held
<= ``--memory-bound-mb``; all sessions ``done`` after the stop. Exit status 1 if one is
missed, naming it.

Usage: ``python bench/soak.py [--sessions 20] [--duration-s 60] [--json]``
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psutil
from server_process import start_server, stop_server

TARGET_PACING_PCT = 5.0
MEMORY_BOUND_MB = 50.0
LAP_S = 100.0  # a generated lap of the default track lasts ~103 s
WINDOW_S = 10.0  # memory windows at the start and the end of the soak
MB = 1e6


def tree_memory_bytes(pid: int) -> tuple[int, int, int]:
    """RSS and PSS of process ``pid`` plus all its descendants [bytes], and their number.

    RSS counts a page shared by several processes (the forked processes share what the
    forkserver had loaded) once in each; PSS splits it between them.
    """
    root = psutil.Process(pid)
    rss, pss, count = 0, 0, 0
    for proc in (root, *root.children(recursive=True)):
        try:
            info = proc.memory_full_info()
        except psutil.NoSuchProcess:  # ended between the listing and the reading
            continue
        rss, pss, count = rss + info.rss, pss + info.pss, count + 1
    return rss, pss, count


class MemorySampler:
    """Memory of the server's process tree every ``interval_s`` (in a thread: psutil
    blocks): ``(monotonic s, RSS bytes, PSS bytes, processes)``."""

    def __init__(self, pid: int, interval_s: float = 1.0) -> None:
        self.pid = pid
        self.interval_s = interval_s
        self.samples: list[tuple[float, int, int, int]] = []
        self._task: asyncio.Task[None] | None = None

    async def _run(self) -> None:
        while True:
            rss, pss, count = await asyncio.to_thread(tree_memory_bytes, self.pid)
            self.samples.append((time.monotonic(), rss, pss, count))
            await asyncio.sleep(self.interval_s)

    def start(self) -> None:
        self._task = asyncio.create_task(self._run())

    def stop(self) -> None:
        assert self._task is not None
        self._task.cancel()


async def _health_probe(client: httpx.AsyncClient, interval_s: float, stop_at: float,
                        latencies_s: list[float], lags_ms: list[float]) -> None:
    """Latency of ``GET /health``; the server's own loop lag once the 10 s over which it
    reports (``recent_max_loop_lag_ms``) lies inside the soak window."""
    lag_from = time.monotonic() + 10.0
    while time.monotonic() < stop_at:
        t0 = time.perf_counter()
        health = (await client.get("/health")).raise_for_status().json()
        latencies_s.append(time.perf_counter() - t0)
        if time.monotonic() >= lag_from:
            lags_ms.append(health["recent_max_loop_lag_ms"])
        await asyncio.sleep(max(0.0, interval_s - (time.perf_counter() - t0)))


async def _sessions(client: httpx.AsyncClient, ids: set[str]) -> tuple[float, list[dict]]:
    """Our rows of ``GET /sessions`` and the wall-clock time (epoch s) mid-request."""
    t0 = time.time()
    rows = (await client.get("/sessions", params={"limit": 1000})).raise_for_status().json()
    return (t0 + time.time()) / 2, [row for row in rows if row["id"] in ids]


async def _all_running(client: httpx.AsyncClient, ids: set[str], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        _, rows = await _sessions(client, ids)
        if len(rows) == len(ids) and all(
                r["status"] == "running" and (r["progress_t_s"] or 0) > 0 for r in rows):
            return
        if time.monotonic() > deadline:
            raise TimeoutError(f"the sessions were not all running after {timeout_s} s: "
                               f"{sorted(r['status'] for r in rows)}")
        await asyncio.sleep(0.1)


async def _progress_probe(client: httpx.AsyncClient, ids: set[str], interval_s: float,
                          stop_at: float, samples: dict[str, list[tuple[float, float]]],
                          started: dict[str, float], statuses: dict[str, str]) -> None:
    """``(wall s, progress_t_s)`` of every running session; ``started_at`` of each."""
    while time.monotonic() < stop_at:
        t0 = time.monotonic()
        wall_s, rows = await _sessions(client, ids)
        for row in rows:
            statuses[row["id"]] = row["status"]
            if row["status"] == "running" and row["progress_t_s"]:
                samples[row["id"]].append((wall_s, float(row["progress_t_s"])))
                started[row["id"]] = _epoch_s(row["started_at"])
        await asyncio.sleep(max(0.0, interval_s - (time.monotonic() - t0)))


def _epoch_s(iso: str) -> float:
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def pacing(samples: list[tuple[float, float]], started_s: float, pace: float
           ) -> dict[str, float]:
    """Simulated time advanced against wall-clock time.

    ``deviation_pct``: over the run, from its start (``started_s``, epoch) to the last
    sample, against ``pace`` [%]; ``window_deviation_pct``: the same from the first to
    the last sample; ``max_behind_s``: how far the simulation was behind the wall clock
    since the start at worst (never negative: a live run does not run ahead).
    """
    if len(samples) < 2:
        return {"samples": len(samples), "rate": math.nan, "deviation_pct": math.nan,
                "window_deviation_pct": math.nan, "max_behind_s": math.nan}
    wall, sim = np.array(samples).T
    rate = sim[-1] / (wall[-1] - started_s)
    window_rate = (sim[-1] - sim[0]) / (wall[-1] - wall[0])
    behind = (wall - started_s) * pace - sim
    return {"samples": len(samples), "rate": float(rate),
            "deviation_pct": float((rate / pace - 1.0) * 100.0),
            "window_deviation_pct": float((window_rate / pace - 1.0) * 100.0),
            "max_behind_s": float(max(behind.max(), 0.0))}


def memory(samples: list[tuple[float, int, int, int]], t_start: float, t_end: float
           ) -> dict[str, Any]:
    """Growth between the medians of the first and last :data:`WINDOW_S` of the soak and
    the peak, of the RSS sum (and of the PSS sum, ``pss_*``) [MB]."""
    t = np.array([s[0] for s in samples])
    first = (t >= t_start) & (t < t_start + WINDOW_S)
    last = (t > t_end - WINDOW_S) & (t <= t_end)
    soak = (t >= t_start) & (t <= t_end)
    out: dict[str, Any] = {
        "samples": int(soak.sum()),
        "window_distance_s": float(np.median(t[last]) - np.median(t[first])),
        "processes": [int(min(s[3] for s in samples)), int(max(s[3] for s in samples))],
    }
    for prefix, column in (("", 1), ("pss_", 2)):
        mb = np.array([s[column] for s in samples], dtype=float) / MB
        out.update({
            f"{prefix}first_window_mb": float(np.median(mb[first])),
            f"{prefix}last_window_mb": float(np.median(mb[last])),
            f"{prefix}growth_mb": float(np.median(mb[last]) - np.median(mb[first])),
            f"{prefix}peak_mb": float(mb[soak].max()),
            f"{prefix}peak_with_stop_mb": float(mb.max()),
        })
    return out


def _stats_ms(samples_s: list[float]) -> dict[str, float]:
    ms = np.array(samples_s) * 1e3
    return {"n": int(ms.size), "p50_ms": float(np.percentile(ms, 50)),
            "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max())}


def _scenario(duration_s: float) -> dict[str, Any]:
    """A scenario lasting past the soak and its start: one lap, or a stint of laps."""
    laps = max(1, math.ceil((duration_s + 30.0) / LAP_S))
    if laps == 1:
        return {"scenario": "lap"}
    return {"scenario": "stint", "set": {"scenario.laps": laps}}


async def run(args: argparse.Namespace) -> dict[str, Any]:
    from bbw.core.simulation import PRESSURE_RATE_HZ
    from bbw.core.telemetry import COLUMNS

    with tempfile.TemporaryDirectory(prefix="bbw-bench-soak-") as tmp:
        data_dir = Path(tmp) / "data"
        data_dir.mkdir()
        proc, base = start_server(data_dir, {
            "BBW_VIEWER": "false", "BBW_WORKERS": str(args.workers),
            "BBW_MAX_LIVE_SESSIONS": str(args.sessions), "BBW_LIVE_PACE": str(args.pace),
        })
        try:
            limits = httpx.Limits(max_connections=args.sessions + 4)
            async with httpx.AsyncClient(base_url=base, timeout=60, limits=limits) as client:
                mem = MemorySampler(proc.pid)
                mem.start()
                await asyncio.sleep(3.0)  # the idle server's memory, for reference
                body = {**_scenario(args.duration_s * args.pace), "live": True}
                t_submit = time.monotonic()
                created = await asyncio.gather(
                    *(client.post("/sessions", json=body) for _ in range(args.sessions)))
                ids = {r.raise_for_status().json()["id"] for r in created}
                await _all_running(client, ids, timeout_s=120.0)
                t_start = time.monotonic()
                start_lag_ms = (await client.get("/health")).json()["recent_max_loop_lag_ms"]
                stop_at = t_start + args.duration_s
                samples: dict[str, list[tuple[float, float]]] = {sid: [] for sid in ids}
                started: dict[str, float] = {}
                statuses: dict[str, str] = {}
                health_s: list[float] = []
                lags_ms: list[float] = []
                await asyncio.gather(
                    _health_probe(client, args.health_interval_s, stop_at, health_s, lags_ms),
                    _progress_probe(client, ids, 1.0, stop_at, samples, started, statuses),
                )
                t_end = time.monotonic()
                t_stop = time.perf_counter()
                stopped = await asyncio.gather(
                    *(client.post(f"/sessions/{sid}/stop", timeout=120) for sid in ids))
                stop_s = time.perf_counter() - t_stop
                mem.stop()
                final = [r.json() for r in stopped]
        finally:
            stop_server(proc)

    per_session = {sid: pacing(s, started.get(sid, math.nan), args.pace)
                   for sid, s in samples.items()}
    deviations = [abs(p["deviation_pct"]) for p in per_session.values()]
    mem_result = memory(mem.samples, t_start, t_end)
    sim_s = mem_result["window_distance_s"] * args.pace * args.sessions
    telemetry_mb = sim_s * PRESSURE_RATE_HZ * len(COLUMNS) * 8 / MB
    mem_result["telemetry_held_mb"] = telemetry_mb
    mem_result["growth_beyond_telemetry_mb"] = mem_result["growth_mb"] - telemetry_mb
    idle = [s[1] for s in mem.samples if s[0] < t_submit]
    mem_result["idle_mb"] = float(np.median(idle) / MB) if idle else math.nan
    return {
        "sessions": args.sessions, "duration_s": args.duration_s, "pace": args.pace,
        "scenario": body, "workers": args.workers, "cpus": os.cpu_count(),
        "pacing": per_session,
        "worst_pacing_pct": float(max(deviations)) if deviations else math.nan,
        "memory": mem_result,
        "all_running_after_s": t_start - t_submit,
        "health": {**_stats_ms(health_s), "max_loop_lag_ms": float(max(lags_ms, default=0)),
                   "start_loop_lag_ms": start_lag_ms},
        "stop": {"all_s": stop_s, "statuses": sorted(b.get("status", "?") for b in final),
                 "during_soak": sorted(set(statuses.values()))},
        "memory_bound_mb": args.memory_bound_mb,
    }


def verdicts(r: dict[str, Any]) -> list[str]:
    """What missed its target (empty if all met)."""
    missed = []
    bad = {sid: p for sid, p in r["pacing"].items()
           if not abs(p["deviation_pct"]) <= TARGET_PACING_PCT}
    if bad:
        missed.append(f"pacing: {len(bad)} session(s) off real time by more than "
                      f"{TARGET_PACING_PCT:g} % (worst {r['worst_pacing_pct']:.2f} %)")
    beyond = r["memory"]["growth_beyond_telemetry_mb"]
    if not beyond <= r["memory_bound_mb"]:
        missed.append(f"memory: grew {r['memory']['growth_mb']:.1f} MB, {beyond:.1f} MB "
                      f"beyond the telemetry held (bound {r['memory_bound_mb']:g} MB)")
    done = r["stop"]["statuses"].count("done")
    if done != r["sessions"]:
        missed.append(f"stop: {done}/{r['sessions']} sessions done ({r['stop']['statuses']})")
    return missed


def _report(r: dict[str, Any]) -> str:
    m, h = r["memory"], r["health"]
    lines = [
        f"machine: {r['cpus']} CPUs; {r['sessions']} live sessions of {r['scenario']} for "
        f"{r['duration_s']:g} s at pace {r['pace']:g}; server workers {r['workers']}",
        "",
        f"all running {r['all_running_after_s']:.1f} s after the submission (loop lag up to "
        f"{r['health']['start_loop_lag_ms']:.0f} ms meanwhile); then the soak window",
        "",
        f"{'session':<10} {'samples':>7} {'sim s / wall s':>14} {'deviation %':>11} "
        f"{'in window %':>11} {'max behind s':>12}",
    ]
    for sid, p in sorted(r["pacing"].items()):
        lines.append(f"{sid[:8]:<10} {p['samples']:>7} {p['rate']:>14.4f} "
                     f"{p['deviation_pct']:>+11.2f} {p['window_deviation_pct']:>+11.2f} "
                     f"{p['max_behind_s']:>12.2f}")
    ok = "ok" if r["worst_pacing_pct"] <= TARGET_PACING_PCT else "MISSED"
    lines += [
        f"pacing: worst |deviation| {r['worst_pacing_pct']:.2f} % (target <= "
        f"{TARGET_PACING_PCT:g} %: {ok})",
        "",
        f"memory, RSS summed over the server and its {m['processes'][0]}-{m['processes'][1]} "
        f"processes ({m['samples']} samples): idle {m['idle_mb']:.0f} MB, first 10 s "
        f"{m['first_window_mb']:.0f} MB, last 10 s {m['last_window_mb']:.0f} MB",
        f"  growth {m['growth_mb']:.1f} MB over {m['window_distance_s']:.0f} s (target <= "
        f"{r['memory_bound_mb']:g} MB + the {m['telemetry_held_mb']:.1f} MB of telemetry the "
        f"sessions hold for their files: "
        f"{'ok' if m['growth_beyond_telemetry_mb'] <= r['memory_bound_mb'] else 'MISSED'})",
        f"  peak {m['peak_mb']:.0f} MB during the soak, {m['peak_with_stop_mb']:.0f} MB "
        "with the stop (files written)",
        f"  PSS (shared pages split between processes): first 10 s "
        f"{m['pss_first_window_mb']:.0f} MB, last 10 s {m['pss_last_window_mb']:.0f} MB, "
        f"growth {m['pss_growth_mb']:.1f} MB, peak {m['pss_peak_mb']:.0f} MB "
        f"({m['pss_peak_with_stop_mb']:.0f} MB with the stop)",
        "",
        f"GET /health during the soak: {h['n']} requests, p50 {h['p50_ms']:.1f} ms, p99 "
        f"{h['p99_ms']:.1f} ms, max {h['max_ms']:.1f} ms; server loop lag max "
        f"{h['max_loop_lag_ms']:.1f} ms",
        f"stop: {r['stop']['statuses'].count('done')}/{r['sessions']} done in "
        f"{r['stop']['all_s']:.1f} s",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sessions", type=int, default=20, help="live sessions at once")
    parser.add_argument("--duration-s", type=float, default=60.0, help="wall-clock soak")
    parser.add_argument("--pace", type=float, default=1.0, help="simulated s per wall s")
    parser.add_argument("--health-interval-s", type=float, default=0.1)
    parser.add_argument("--memory-bound-mb", type=float, default=MEMORY_BOUND_MB,
                        help="largest growth beyond the telemetry held [MB]")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if not (args.duration_s >= 2 * WINDOW_S):
        parser.error(f"--duration-s={args.duration_s} must be at least {2 * WINDOW_S:g}")
    result = asyncio.run(run(args))
    missed = verdicts(result)
    result["missed"] = missed
    print(json.dumps(result, indent=2) if args.json else _report(result))
    for line in missed:
        print(f"MISSED {line}", file=sys.stderr)
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
