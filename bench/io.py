"""Replay throughput of 100 s laps per worker: lever file in, KPIs and telemetry MCAP out,
with the ``mcap`` package's own reader and writer as the peer in the same run.

Run from the repository root::

    .venv/bin/python bench/io.py                 # table
    .venv/bin/python bench/io.py --json --laps 20

Two kinds of lever file, 100 s each: as ``bbw laps generate`` writes them (the lap
generator's samples, our writer) and at 1 kHz (resampled). For each, one process (one
worker), numba cache warm, every figure the mean over ``--laps`` files:

- *kernel only*: ``run_reference`` of the lap already resampled to 200 Hz;
- *KPIs only*: ``read_lever`` + ``resample`` + ``run_reference`` (KPIs and events);
- *with telemetry MCAP*: the same and ``write_telemetry_mcap`` of the result;
- the peer: the lever file read with ``mcap.reader.make_reader(...).iter_messages()`` and
  ``json.loads`` per message (CRCs validated), and the telemetry written with
  ``mcap.writer.Writer.add_message`` per row (the payloads encoded as ours are), each
  replacing our reader or writer in the same pipeline;
- our reader without its fast path (``bbw.sessions.io.lever_fast``): the general path
  that reads any other layout, e.g. a foreign logger's file.

Targets (issue 12): >= 20 laps/s with telemetry MCAP, >= 40 laps/s KPIs only.

``--cpu`` times with the process's CPU time instead of the wall clock: on a machine
shared with other work that is the figure of one worker with a core of its own (the
wall clock counts the time the process waited for a core).

``--read-parts`` instead splits the read of each kind of file into what bounds it: the
zstd decompression of its chunks and the CRC32 of the chunks and of the file (the
libraries' own calls), the compiled record walk, the compiled parse and checks of the
fast path, and the rest (Python between them, the final checks).

``--zstd-levels`` instead times writing each generated lap's telemetry MCAP at zstd
levels -1, 1 (ours), 2 and 3, with the files' sizes, each level's file read back by the
``mcap`` package with CRC validation.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

LAP_S = 100.0
TARGET_MCAP_LAPS_PER_S = 20.0
TARGET_KPI_LAPS_PER_S = 40.0


def make_laps(folder: Path, laps: int) -> dict[str, list[Path]]:
    """``laps`` files of each kind, cut to :data:`LAP_S`."""
    from bbw.sessions.circuit import load_track
    from bbw.sessions.io.lever import write_lever_mcap
    from bbw.sessions.lapgen import generate_stint, riders

    traces: list[Any] = []
    seed = 1
    while len(traces) < laps:
        stint = generate_stint(load_track("valle"), laps=laps, rider=riders()[0], seed=seed)
        traces += [t for t in stint if t.t_s[-1] >= LAP_S]
        seed += 1
    files: dict[str, list[Path]] = {"generated": [], "1 kHz": []}
    for k, trace in enumerate(traces[:laps]):
        keep = trace.t_s <= LAP_S
        t_s, p_bar = trace.t_s[keep], trace.p_ref_bar[keep]
        path = folder / f"gen{k:03d}.mcap"
        write_lever_mcap(path, t_s, p_bar, metadata=trace.metadata())
        files["generated"].append(path)
        grid_s = np.arange(int(LAP_S * 1000) + 1) / 1000.0
        path = folder / f"khz{k:03d}.mcap"
        write_lever_mcap(path, grid_s, np.interp(grid_s, t_s, p_bar), metadata=trace.metadata())
        files["1 kHz"].append(path)
    return files


def peer_read(path: Path) -> Any:
    """The lever samples read by the mcap package (CRCs validated), one ``json.loads``
    per message."""
    from mcap.reader import make_reader

    from bbw.sessions.io.lever import LeverReference

    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        rows = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/bbw/lever"])]
    return LeverReference(t_s=[r["t_s"] for r in rows], p_ref_bar=[r["p_ref_bar"] for r in rows])


def peer_write(path: Path, result: Any) -> None:
    """The session file written by the mcap package, one ``add_message`` per row."""
    from mcap.writer import CompressionType, Writer

    from bbw.core.params import flatten
    from bbw.core.supervisor import fault_intervals
    from bbw.sessions.io import telemetry_mcap as tm

    tel = result.telemetry
    rows = tm.encode_json_rows(tm._file_columns(tel))
    t_ns = tm.log_time_ns(tel["t_s"]).tolist()
    events = [json.dumps(e.as_dict(), default=float).encode() for e in result.events]
    faults = fault_intervals(tel["t_s"], tel["fault"])
    with open(path, "wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD, enable_data_crcs=True)
        writer.start()
        writer.add_metadata(tm.SESSION_METADATA_NAME, {
            "scenario": result.scenario, "version": "bench",
            "params": json.dumps(flatten(result.params), default=str)})
        for topic, schema, payloads, times in (
            (tm.TELEMETRY_TOPIC, tm.telemetry_schema(), rows, t_ns),
            (tm.EVENTS_TOPIC, tm.EVENT_SCHEMA, events,
             [round(e.t_start_s * 1e9) for e in result.events]),
            (tm.FAULTS_TOPIC, tm.FAULT_EVENT_SCHEMA, [json.dumps(f).encode() for f in faults],
             [round(f["t_start_s"] * 1e9) for f in faults]),
        ):
            schema_id = writer.register_schema(schema["title"], "jsonschema",
                                               json.dumps(schema).encode())
            channel = writer.register_channel(topic, "json", schema_id)
            for k, (data, t) in enumerate(zip(payloads, times, strict=True)):
                writer.add_message(channel, log_time=t, data=data, publish_time=t, sequence=k)
        writer.finish()


def _mean_s(paths: list[Path], work: Callable[[Path], None],
            clock: Callable[[], float] = time.perf_counter) -> float:
    work(paths[0])  # warm: caches, compiled code, file pages
    start = clock()
    for path in paths:
        work(path)
    return (clock() - start) / len(paths)


def general_read(path: Path) -> Any:
    """Our reader without its fast path (every chunk read the general way)."""
    from bbw.sessions.io.lap_checks import LapLimits
    from bbw.sessions.io.lever import _lever_from_mcap

    return _lever_from_mcap(path, path.read_bytes(), salvage=False, limits=LapLimits(),
                            fast=False)


def measure(files: list[Path], out: Path, clock: Callable[[], float] = time.perf_counter
            ) -> dict[str, float]:
    """Seconds per lap of each stage and pipeline, ours and the peer's, by ``clock``."""
    from bbw.core.params import flatten
    from bbw.core.simulation import PRESSURE_RATE_HZ
    from bbw.sessions.io.lever import read_lever, resample
    from bbw.sessions.io.telemetry_mcap import write_telemetry_mcap
    from bbw.sessions.runner import run_reference

    refs = {path: resample(read_lever(path), PRESSURE_RATE_HZ)[1] for path in files}

    def write(result: Any) -> None:
        write_telemetry_mcap(out, result.telemetry, result.events, scenario=result.scenario,
                             params=flatten(result.params), version="bench",
                             parameter_changes=result.parameter_changes)

    def replay(read: Callable[[Path], Any], path: Path) -> Any:
        return run_reference(resample(read(path), PRESSURE_RATE_HZ)[1], source=path.name)

    def mean_s(paths: list[Path], work: Callable[[Path], None]) -> float:
        return _mean_s(paths, work, clock)

    return {
        "read_s": mean_s(files, lambda p: read_lever(p)),
        "general_read_s": mean_s(files, lambda p: general_read(p)),
        "peer_read_s": mean_s(files, lambda p: peer_read(p)),
        "kernel_only_s": mean_s(files, lambda p: run_reference(refs[p], source=p.name)),
        "kpis_only_s": mean_s(files, lambda p: replay(read_lever, p)),
        "general_kpis_only_s": mean_s(files, lambda p: replay(general_read, p)),
        "with_mcap_s": mean_s(files, lambda p: write(replay(read_lever, p))),
        "peer_kpis_only_s": mean_s(files, lambda p: replay(peer_read, p)),
        "peer_with_mcap_s": mean_s(files, lambda p: peer_write(out, replay(peer_read, p))),
        "write_s": mean_s(files[:3], lambda p: write(run_reference(refs[p], source=p.name)))
        - mean_s(files[:3], lambda p: run_reference(refs[p], source=p.name)),
    }


def read_parts(files: list[Path], clock: Callable[[], float] = time.perf_counter
               ) -> dict[str, float]:
    """Seconds per lap of the parts of our lever read (see the module docstring)."""
    import zlib

    import zstandard
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    from bbw.sessions.io.lap_checks import LapLimits
    from bbw.sessions.io.lever import read_lever
    from bbw.sessions.io.lever_fast import LeverChunkState, clean_lever_rows
    from bbw.sessions.io.mcap_chunk import walk_records
    from bbw.sessions.io.mcap_scan import McapStream

    raws = {p: p.read_bytes() for p in files}
    chunks = {p: [r for r in StreamReader(io.BytesIO(raws[p]), emit_chunks=True).records
                  if isinstance(r, Chunk)] for p in files}
    batches = {p: list(McapStream(raws[p], max_messages=len(raws[p])).batches())
               for p in files}
    first = LeverChunkState(0, 0.0, None, None, LapLimits())

    def decompress(p: Path) -> None:
        for chunk in chunks[p]:
            zstandard.ZstdDecompressor().decompress(chunk.data)

    def crc(p: Path) -> None:
        zlib.crc32(raws[p])
        for batch in batches[p]:
            zlib.crc32(batch.data)

    def walk(p: Path) -> None:
        for batch in batches[p]:
            walk_records(batch.data, len(batch.data))

    def parse(p: Path) -> None:  # each chunk checked as a first one: the same work
        for batch in batches[p]:
            clean_lever_rows(batch, first)

    parts = {name: _mean_s(files, work, clock) for name, work in (
        ("read_s", lambda p: read_lever(p)), ("zstd_s", decompress), ("crc32_s", crc),
        ("walk_s", walk), ("parse_and_checks_s", parse))}
    parts["rest_s"] = parts["read_s"] - sum(v for k, v in parts.items() if k != "read_s")
    return parts


def zstd_levels(files: list[Path], out: Path, levels: tuple[int, ...] = (-1, 1, 2, 3)
                ) -> dict[int, dict[str, float]]:
    """Writing each lap's telemetry MCAP at each zstd level: mean seconds and bytes per
    file, the last file of each level read back by the ``mcap`` package's reader (CRCs
    validated)."""
    import zstandard
    from mcap.reader import make_reader

    import bbw.sessions.io.mcap_writer as writer_module
    from bbw.core.params import flatten
    from bbw.core.simulation import PRESSURE_RATE_HZ
    from bbw.sessions.io.lever import read_lever, resample
    from bbw.sessions.io.telemetry_mcap import write_telemetry_mcap
    from bbw.sessions.runner import run_reference

    results = {p: run_reference(resample(read_lever(p), PRESSURE_RATE_HZ)[1], source=p.name)
               for p in files}
    chosen = writer_module._ZSTD
    table: dict[int, dict[str, float]] = {}
    try:
        for level in levels:
            writer_module._ZSTD = zstandard.ZstdCompressor(level=level)
            sizes: list[int] = []

            def write(path: Path, sizes: list[int] = sizes) -> None:
                r = results[path]
                write_telemetry_mcap(out, r.telemetry, r.events, scenario=r.scenario,
                                     params=flatten(r.params), version="bench")
                sizes.append(out.stat().st_size)

            write_s = _mean_s(files, write)
            with open(out, "rb") as stream:  # the last file read back, CRCs validated
                messages = sum(1 for _ in make_reader(stream, validate_crcs=True)
                               .iter_messages())
            table[level] = {"write_s": write_s, "bytes": float(np.mean(sizes)),
                            "messages_read_back": float(messages)}
    finally:
        writer_module._ZSTD = chosen
    return table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--laps", type=int, default=10, help="files of each kind")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--cpu", action="store_true",
                    help="time with the process's CPU time, not the wall clock")
    ap.add_argument("--read-parts", action="store_true",
                    help="only: the lever read split into its parts")
    ap.add_argument("--zstd-levels", action="store_true",
                    help="only: the telemetry MCAP's write time and size at zstd levels -1..3")
    args = ap.parse_args(argv)
    from bbw.sessions.io.lever import read_lever

    clock = time.process_time if args.cpu else time.perf_counter
    report: dict[str, Any] = {"lap_s": LAP_S, "laps": args.laps, "cpus": os.cpu_count(),
                              "clock": "process CPU time" if args.cpu else "wall clock",
                              "load_average": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="bbw-bench-io-") as tmp:
        files = make_laps(Path(tmp), args.laps)
        if args.read_parts:
            print(f"the lever read of a {LAP_S:g} s lap in parts, mean of {args.laps}, by"
                  f" {report['clock']} (load average {report['load_average'][0]:.1f})")
            for kind, paths in files.items():
                parts = read_parts(paths, clock)
                print(f"  {kind:>9}: " + ", ".join(
                    f"{name.removesuffix('_s').replace('_', ' ')} {1e3 * v:.2f} ms"
                    for name, v in parts.items()))
            return 0
        if args.zstd_levels:
            levels = zstd_levels(files["generated"], Path(tmp) / "out.mcap")
            print(f"telemetry MCAP of a generated {LAP_S:g} s lap by zstd level, mean of"
                  f" {args.laps} (load average {report['load_average'][0]:.1f})")
            for level, row in levels.items():
                print(f"  level {level:>2}: write {1e3 * row['write_s']:6.1f} ms,"
                      f" {row['bytes'] / 1e6:6.3f} MB, read back by the mcap package"
                      f" (CRCs validated): {row['messages_read_back']:.0f} messages")
            return 0
        for kind, paths in files.items():
            report[kind] = measure(paths, Path(tmp) / "out.mcap", clock)
            report[kind]["messages"] = len(read_lever(paths[0]))
            report[kind]["file_bytes"] = paths[0].stat().st_size
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"replay of {LAP_S:g} s laps, one worker, mean of {args.laps} files, by"
          f" {report['clock']} (load average {report['load_average'][0]:.1f} on"
          f" {report['cpus']} cpus)")
    for kind in files:
        r = report[kind]
        print(f"\n{kind} lever files ({r['messages']} samples, {r['file_bytes'] / 1e3:.0f} kB)")
        rows = [
            ("read the lever file", r["read_s"], r["peer_read_s"]),
            ("  the same, general path", r["general_read_s"], None),
            ("write the telemetry MCAP", r["write_s"], None),
            ("kernel only", r["kernel_only_s"], None),
            ("KPIs only", r["kpis_only_s"], r["peer_kpis_only_s"]),
            ("  the same, general path", r["general_kpis_only_s"], None),
            ("with telemetry MCAP", r["with_mcap_s"], r["peer_with_mcap_s"]),
        ]
        print(f"  {'':28} {'ours ms':>9} {'laps/s':>8}   {'mcap pkg ms':>11} {'laps/s':>8}")
        for label, ours, peer in rows:
            peer_text = f"{1e3 * peer:11.1f} {1 / peer:8.1f}" if peer else ""
            print(f"  {label:28} {1e3 * ours:9.1f} {1 / ours:8.1f}   {peer_text}")
        kpi_ok = 1 / r["kpis_only_s"] >= TARGET_KPI_LAPS_PER_S
        mcap_ok = 1 / r["with_mcap_s"] >= TARGET_MCAP_LAPS_PER_S
        print(f"  targets: KPIs only >= {TARGET_KPI_LAPS_PER_S:g} laps/s"
              f" {'met' if kpi_ok else 'NOT met'}; with MCAP >= {TARGET_MCAP_LAPS_PER_S:g}"
              f" laps/s {'met' if mcap_ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
