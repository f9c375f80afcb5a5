"""REST API under load: the real server (uvicorn subprocess), clients on httpx.AsyncClient.

1. **burst** — ``--sessions`` short sessions (scenario ``step``) submitted at once; all
   must complete. Reports submit latency and the time until the last one is done.
2. **list under load** — a batch of ``--laps`` whole laps × a grid runs on the worker
   pool while ``--clients`` concurrent clients call ``GET /sessions`` (100 sessions in
   the list) for ``--duration-s``: closed loop (each client sends its next request as soon
   as the last one is answered: the worst case) and paced (each client polls every
   ``--poll-s``, as dashboards do). Reports latency percentiles.
3. **uploads** — a 1 kHz lap as MCAP (about 3 MB) and a 40 MB CSV lap are uploaded
   one at a time while ``/health`` is polled every 50 ms: its latency (max, p99) and the
   server's loop lag during each upload (``recent_max_loop_lag_ms``), ``--upload-rounds``
   times. With ``--peer-python`` (the interpreter of another checkout's virtualenv, e.g.
   the commit before a change) a second server runs that code on its own data folder and
   the uploads alternate between the two, so both are measured under the same load.
   ``--only-uploads`` runs this phase alone.
4. **event-loop stall** — the server measures its own scheduling lag (``/health``:
   ``max_loop_lag_ms`` since start, ``recent_max_loop_lag_ms`` over 10 s); sampled each
   second through both phases.

Targets: GET /sessions p99 <= 50 ms while a batch runs; every burst session done; no
event-loop stall over 100 ms, uploads included.

Usage: ``python bench/api.py [--clients 50] [--duration-s 10] [--sessions 100] [--json]``
``[--only-uploads] [--upload-rounds 3] [--peer-python ../before/.venv/bin/python]``
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from server_process import start_server, stop_server

TARGET_P99_MS = 50.0
TARGET_LAG_MS = 100.0


def _make_laps(folder: Path, n: int) -> list[Path]:
    from bbw.sessions.io.lever import write_lever_mcap
    from bbw.sessions.lapgen import generate_stint, riders

    paths = []
    for trace in generate_stint("valle", laps=n, rider=riders()[0], seed=3):
        path = folder / f"lap{trace.lap_index}.mcap"
        write_lever_mcap(path, trace.t_s, trace.p_ref_bar, metadata=trace.metadata())
        paths.append(path)
    return paths


def _stats_ms(samples_s: list[float]) -> dict[str, float]:
    ms = np.array(samples_s) * 1e3
    return {
        "n": int(ms.size), "p50_ms": float(np.percentile(ms, 50)),
        "p95_ms": float(np.percentile(ms, 95)), "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
    }


_PROBE = """
import asyncio, time
async def main():
    worst = 0.0
    while True:
        t0 = time.monotonic()
        await asyncio.sleep(0.01)
        lag = (time.monotonic() - t0 - 0.01) * 1e3
        if lag > worst:
            worst = lag
            print(f"{worst:.3f}", flush=True)
asyncio.run(main())
"""


class NoiseProbe:
    """An idle asyncio loop in its own process, measuring its own lag: what the machine
    alone (scheduling, other load) does to an event loop, to compare with the server's."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", _PROBE], stdout=subprocess.PIPE,
                                     stdin=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                     text=True)

    def stop(self) -> float:
        self.proc.terminate()
        out, _ = self.proc.communicate(timeout=10)
        values = [float(v) for v in out.split()]
        return max(values, default=0.0)


def _make_upload_files(folder: Path) -> list[Path]:
    """A 1 kHz lap as MCAP (about 3 MB: one lap of Valle) and a 40 MB CSV (a 1999 s lap at
    1 kHz, just under the 2 million samples a lap may have, written with 20 bytes a line)."""
    from bbw.sessions.io.lever import write_lever_mcap
    from bbw.sessions.lapgen import generate_stint, riders

    (trace,) = generate_stint("valle", laps=1, rider=riders()[0], seed=5)
    t_s = np.arange(0.0, float(trace.t_s[-1]), 1e-3)
    mcap = folder / "lap-1khz.mcap"
    write_lever_mcap(mcap, t_s, np.interp(t_s, trace.t_s, trace.p_ref_bar),
                     metadata=trace.metadata())
    csv = folder / "lap-40mb.csv"
    t_long = np.arange(0.0, 1999.0, 1e-3)
    period_s = float(trace.t_s[-1])
    p_long = np.interp(t_long % period_s, trace.t_s, trace.p_ref_bar)
    with open(csv, "w") as out:
        out.write("t_s,p_ref_bar\n")
        np.savetxt(out, np.column_stack([t_long, p_long]), fmt=("%09.4f", "%09.6f"),
                   delimiter=",")
    return [mcap, csv]


async def _poll_health(client: httpx.AsyncClient, done: asyncio.Event,
                       latencies: list[float], lags: list[float]) -> None:
    while not done.is_set():
        t0 = time.perf_counter()
        health = (await client.get("/health")).json()
        latencies.append(time.perf_counter() - t0)
        lags.append(health["recent_max_loop_lag_ms"])
        await asyncio.sleep(0.05)


async def _upload_once(client: httpx.AsyncClient, path: Path, server: str) -> dict[str, Any]:
    """``path`` uploaded alone while ``/health`` is polled every 50 ms."""
    await asyncio.sleep(10.5)  # /health's recent lag window (10 s) starts clean
    latencies: list[float] = []
    lags: list[float] = []
    done = asyncio.Event()
    probe = NoiseProbe()
    poller = asyncio.create_task(_poll_health(client, done, latencies, lags))
    t0 = time.perf_counter()
    with open(path, "rb") as file:
        response = await client.post("/laps", files={"file": (path.name, file)})
    upload_s = time.perf_counter() - t0
    await asyncio.sleep(0.2)
    done.set()
    await poller
    health_ms = 1e3 * np.array(latencies or [0.0])
    return {
        "server": server, "file": path.name, "size_mb": path.stat().st_size / 1e6,
        "status": response.status_code, "upload_s": upload_s,
        "max_loop_lag_ms": max(lags, default=0.0),
        "health_max_ms": float(health_ms.max()),
        "health_p99_ms": float(np.percentile(health_ms, 99)),
        "idle_probe_max_ms": probe.stop(), "load_average": os.getloadavg()[0],
    }


async def upload_lag(clients: dict[str, httpx.AsyncClient], files: list[Path],
                     rounds: int) -> list[dict[str, Any]]:
    """Each file uploaded alone to each server (``clients``: name -> client), the servers
    taking turns, ``rounds`` times; a new copy each round (an identical upload is not
    stored again)."""
    results = []
    for k in range(rounds):
        for path in files:
            for name, client in clients.items():
                copy = path.with_name(f"{path.stem}-{name}-{k}{path.suffix}")
                _fresh_copy(path, copy, k)
                results.append(await _upload_once(client, copy, name))
                copy.unlink()
    return results


def _fresh_copy(path: Path, copy: Path, k: int) -> None:
    """``path`` with different content each round: the first time of a CSV gets ``k``
    more trailing zeros (the same number), an MCAP is rewritten with the round in its
    metadata."""
    if path.suffix == ".csv":
        raw = path.read_bytes()
        head, sep, rest = raw.partition(b"\n")
        first, comma, tail = rest.partition(b",")
        copy.write_bytes(head + sep + first + b"0" * k + comma + tail)
        return
    from bbw.sessions.io.lever import read_lever, write_lever_mcap

    ref = read_lever(path)
    write_lever_mcap(copy, ref.t_s, ref.p_ref_bar,
                     metadata={**ref.metadata, "lap": f"{ref.metadata.get('lap', '')}-{k}"})


class LagSampler:
    """Samples ``recent_max_loop_lag_ms`` from /health every second."""

    def __init__(self, client: httpx.AsyncClient) -> None:
        self.client = client
        self.max_ms = 0.0
        self._task: asyncio.Task[None] | None = None

    async def _run(self) -> None:
        while True:
            health = (await self.client.get("/health")).json()
            self.max_ms = max(self.max_ms, health["recent_max_loop_lag_ms"])
            await asyncio.sleep(1.0)

    def __enter__(self) -> LagSampler:
        self._task = asyncio.create_task(self._run())
        return self

    def __exit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()


async def burst(client: httpx.AsyncClient, n: int) -> dict[str, Any]:
    """``n`` sessions submitted at once; wait until all are done."""
    async def submit() -> tuple[float, str]:
        t0 = time.perf_counter()
        response = await client.post("/sessions", json={"scenario": "step"})
        response.raise_for_status()
        return time.perf_counter() - t0, response.json()["id"]

    t0 = time.perf_counter()
    submitted = await asyncio.gather(*(submit() for _ in range(n)))
    ids = {sid for _, sid in submitted}
    deadline = time.monotonic() + 600
    while True:
        rows = (await client.get("/sessions", params={"limit": 1000})).json()
        ours = [r for r in rows if r["id"] in ids]
        if all(r["status"] not in ("queued", "running") for r in ours) and len(ours) == n:
            break
        if time.monotonic() > deadline:
            raise TimeoutError("burst sessions did not finish in 600 s")
        await asyncio.sleep(0.1)
    elapsed = time.perf_counter() - t0
    statuses = [r["status"] for r in ours]
    return {
        "sessions": n, "done": statuses.count("done"), "failed": statuses.count("failed"),
        "all_done_s": elapsed, "submit": _stats_ms([s for s, _ in submitted]),
    }


async def list_under_load(
    base: str, clients: int, duration_s: float, *, poll_s: float | None
) -> dict[str, Any]:
    """``clients`` concurrent GET /sessions loops for ``duration_s``, each client with
    its own ``httpx.AsyncClient`` (one keep-alive connection each)."""
    latencies: list[float] = []
    errors = 0
    stop_at = time.monotonic() + duration_s

    async def one_client(k: int) -> None:
        nonlocal errors
        async with httpx.AsyncClient(base_url=base, timeout=60) as client:
            if poll_s:
                await asyncio.sleep(poll_s * k / clients)  # spread the pollers
            while time.monotonic() < stop_at:
                t0 = time.perf_counter()
                response = await client.get("/sessions")
                latencies.append(time.perf_counter() - t0)
                errors += response.status_code != 200
                if poll_s:
                    await asyncio.sleep(max(0.0, poll_s - (time.perf_counter() - t0)))

    await asyncio.gather(*(one_client(k) for k in range(clients)))
    return {**_stats_ms(latencies), "errors": errors,
            "requests_per_s": len(latencies) / duration_s}


async def raw_list_under_load(base: str, clients: int, duration_s: float) -> dict[str, Any]:
    """The closed loop again with a minimal HTTP/1.1 client (keep-alive sockets, no
    library): the same server work with far less client CPU on the same machine."""
    host, port = base.removeprefix("http://").split(":")
    request = f"GET /sessions HTTP/1.1\r\nHost: {host}:{port}\r\n\r\n".encode()
    latencies: list[float] = []
    errors = 0
    stop_at = time.monotonic() + duration_s

    async def one_client() -> None:
        nonlocal errors
        reader, writer = await asyncio.open_connection(host, int(port))
        try:
            while time.monotonic() < stop_at:
                t0 = time.perf_counter()
                writer.write(request)
                head = await reader.readuntil(b"\r\n\r\n")
                length = int(head.lower().split(b"content-length:")[1].split(b"\r\n")[0])
                await reader.readexactly(length)
                latencies.append(time.perf_counter() - t0)
                errors += not head.startswith(b"HTTP/1.1 200")
        finally:
            writer.close()

    await asyncio.gather(*(one_client() for _ in range(clients)))
    return {**_stats_ms(latencies), "errors": errors,
            "requests_per_s": len(latencies) / duration_s}


async def _load_phases(client: httpx.AsyncClient, base: str, tmp: Path,
                       args: argparse.Namespace) -> dict[str, Any]:
    """The burst and the list phases while a batch runs, with the loop lag sampled."""
    laps = []
    for path in _make_laps(tmp, args.laps):
        with open(path, "rb") as file:
            response = await client.post("/laps", files={"file": (path.name, file)})
        laps.append(response.raise_for_status().json()["id"])
    probe = NoiseProbe()
    with LagSampler(client) as lag:
        result: dict[str, Any] = {"burst": await burst(client, args.sessions)}
        step_mm = 1.0 / max(1, args.grid - 1)  # dead zones 1.5 to 2.5 mm
        grid = {"plant.x_dz_mm": [round(1.5 + step_mm * k, 4) for k in range(args.grid)]}
        batch = (await client.post("/batches", json={"lap_ids": laps, "grid": grid})).json()
        await asyncio.sleep(2.0)  # the batch's pool is up and busy
        closed = await list_under_load(base, args.clients, args.duration_s, poll_s=None)
        raw = await raw_list_under_load(base, args.clients, args.duration_s)
        paced = await list_under_load(base, args.clients, args.duration_s, poll_s=args.poll_s)
        state = (await client.get(f"/batches/{batch['id']}")).json()
        health = (await client.get("/health")).json()
    result["list_closed_loop"] = closed
    result["list_closed_loop_raw_client"] = raw
    result["list_paced"] = {**paced, "poll_s": args.poll_s}
    result["batch"] = {"runs": state["total"], "done_during": state["done"],
                       "status_at_end": state["status"]}
    result["loop_lag"] = {"max_since_start_ms": health["max_loop_lag_ms"],
                          "max_sampled_ms": lag.max_ms, "idle_probe_max_ms": probe.stop()}
    return result


async def run(args: argparse.Namespace) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bbw-bench-api-") as tmp_name:
        tmp = Path(tmp_name)
        env = {"BBW_VIEWER": "false", "BBW_WORKERS": str(args.workers),
               "BBW_MAX_UPLOAD_MB": "64"}
        pythons = {"this": sys.executable}
        if args.peer_python:
            pythons["peer"] = args.peer_python
        servers: dict[str, tuple[subprocess.Popen[bytes], str]] = {}
        try:
            for name, python in pythons.items():
                data_dir = tmp / name / "data"
                data_dir.mkdir(parents=True)
                servers[name] = start_server(data_dir, env, python=python)
            base = servers["this"][1]
            limits = httpx.Limits(max_connections=max(args.clients, args.sessions))
            async with contextlib.AsyncExitStack() as stack:
                clients = {
                    name: await stack.enter_async_context(
                        httpx.AsyncClient(base_url=url, timeout=120, limits=limits))
                    for name, (_, url) in servers.items()
                }
                load_before = os.getloadavg()[0]
                result: dict[str, Any] = {}
                result["uploads"] = await upload_lag(clients, _make_upload_files(tmp),
                                                     args.upload_rounds)
                if not args.only_uploads:
                    result.update(await _load_phases(clients["this"], base, tmp, args))
                result["load_average"] = [load_before, os.getloadavg()[0]]
                result["clients"] = args.clients
                result["workers"] = args.workers
                result["cpus"] = os.cpu_count()
        finally:
            for proc, _ in servers.values():
                stop_server(proc)
    return result


def _upload_lines(uploads: list[dict[str, Any]]) -> list[str]:
    lines = []
    for u in uploads:
        ok = "ok" if u["max_loop_lag_ms"] <= TARGET_LAG_MS else "MISSED"
        lines.append(
            f"upload [{u['server']}] {u['file']} ({u['size_mb']:.1f} MB): {u['status']} in "
            f"{u['upload_s']:.1f} s; loop lag max {u['max_loop_lag_ms']:.1f} ms (target <= "
            f"{TARGET_LAG_MS:g}: {ok}), /health p99 {u['health_p99_ms']:.0f} ms, max "
            f"{u['health_max_ms']:.0f} ms; idle asyncio loop in another process "
            f"{u['idle_probe_max_ms']:.1f} ms; load average {u['load_average']:.1f}"
        )
    for server in sorted({u["server"] for u in uploads}):
        for file_kind in (".mcap", ".csv"):
            mine = [u for u in uploads if u["server"] == server and u["file"].endswith(file_kind)]
            if not mine:
                continue
            lag = np.array([u["max_loop_lag_ms"] for u in mine])
            health = np.array([u["health_max_ms"] for u in mine])
            lines.append(
                f"uploads [{server}] {file_kind}: loop lag over {lag.size} uploads: median "
                f"{np.median(lag):.1f} ms, max {lag.max():.1f} ms; /health max median "
                f"{np.median(health):.0f} ms, max {health.max():.0f} ms"
            )
    return lines


def _report(r: dict[str, Any]) -> str:
    lines = [
        f"machine: {r['cpus']} CPUs, load average {r['load_average'][0]:.1f} -> "
        f"{r['load_average'][1]:.1f}, server workers {r['workers']}, {r['clients']} clients",
        *_upload_lines(r["uploads"]),
    ]
    if "burst" not in r:
        return "\n".join(lines)
    b, c, p, lag = r["burst"], r["list_closed_loop"], r["list_paced"], r["loop_lag"]
    lines += [
        f"burst: {b['done']}/{b['sessions']} done ({b['failed']} failed) in "
        f"{b['all_done_s']:.1f} s; submit p50 {b['submit']['p50_ms']:.0f} ms, "
        f"p99 {b['submit']['p99_ms']:.0f} ms",
        f"batch during the list phases: {r['batch']['done_during']}/{r['batch']['runs']} runs"
        f" done, {r['batch']['status_at_end']} at the end",
    ]
    phases = (
        ("GET /sessions, closed loop (httpx)", c),
        ("GET /sessions, closed loop (minimal client)", r["list_closed_loop_raw_client"]),
        (f"GET /sessions, each client every {p['poll_s']:g} s (httpx)", p),
    )
    for name, s in phases:
        ok = "ok" if s["p99_ms"] <= TARGET_P99_MS else "MISSED"
        lines.append(
            f"{name}: {s['requests_per_s']:.0f} req/s, p50 {s['p50_ms']:.1f} ms, p95 "
            f"{s['p95_ms']:.1f} ms, p99 {s['p99_ms']:.1f} ms (target <= {TARGET_P99_MS:g}: "
            f"{ok}), max {s['max_ms']:.1f} ms, errors {s['errors']}"
        )
    ok = "ok" if lag["max_sampled_ms"] <= TARGET_LAG_MS else "MISSED"
    lines.append(
        f"event-loop lag: max {lag['max_sampled_ms']:.1f} ms during the load (target <= "
        f"{TARGET_LAG_MS:g}: {ok}), {lag['max_since_start_ms']:.1f} ms since start; an idle "
        f"asyncio loop in another process saw {lag['idle_probe_max_ms']:.1f} ms meanwhile"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--duration-s", type=float, default=10.0)
    parser.add_argument("--poll-s", type=float, default=0.5, help="paced client interval")
    parser.add_argument("--sessions", type=int, default=100)
    parser.add_argument("--laps", type=int, default=6, help="whole laps in the batch")
    parser.add_argument("--grid", type=int, default=40, help="grid points of the batch")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--upload-rounds", type=int, default=1,
                        help="times each file is uploaded (to each server)")
    parser.add_argument("--only-uploads", action="store_true",
                        help="the upload phase alone")
    parser.add_argument("--peer-python", metavar="PYTHON",
                        help="also run the uploads on a server of this interpreter's bbw "
                             "(another checkout's virtualenv), taking turns")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    result = asyncio.run(run(args))
    print(json.dumps(result, indent=2) if args.json else _report(result))
    uploads_ok = all(u["status"] in (200, 201) for u in result["uploads"])
    burst_ok = "burst" not in result or result["burst"]["done"] == args.sessions
    return 0 if burst_ok and uploads_ok else 1


if __name__ == "__main__":
    sys.exit(main())
