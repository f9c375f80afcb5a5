"""``bbw replay`` end to end: real lap files, a real process pool, a real LocalCluster.

The command is driven through a parser built here with :func:`bbw.sessions.cli.replay.add_parser`
(the same call ``bbw.sessions.cli.main.build_parser`` makes), so these tests do not depend on the
wiring of the ``bbw`` entry point.
"""

from __future__ import annotations

import argparse
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from bbw.sessions.circuit import load_track
from bbw.sessions.cli.replay import ProgressBar, add_parser, collect_inputs, output_name
from bbw.sessions.io.lever import write_lever_mcap
from bbw.sessions.lapgen import generate_stint, riders

WINDOW_S = 10.0
EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
#: Each bad input and a phrase its reason must contain.
BAD_REASONS = {
    "truncated.mcap": "truncated",
    "no_lever.mcap": "no /bbw/lever channel",
    "nan_samples.csv": "is not finite",
    "backwards.csv": "time does not increase",
    "slow_10hz.csv": "below 50 Hz",
    "empty.mcap": "file is empty",
    "wrong_header.csv": "CSV header",
}


def bbw(argv: list[str]) -> int:
    """``bbw replay ...`` through a parser that has only the replay command."""
    parser = argparse.ArgumentParser(prog="bbw")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def _lap_files(directory: Path, n: int) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for trace in generate_stint(load_track("valle"), laps=n, rider=riders()[1], seed=3):
        t0_s = max(trace.braking_events[0].t_start_s - 1.0, 0.0)
        keep = (trace.t_s >= t0_s) & (trace.t_s < t0_s + WINDOW_S)
        t_s = trace.t_s[keep] - trace.t_s[keep][0]
        path = directory / f"valle_lap{trace.lap_index:02d}.mcap"
        write_lever_mcap(path, t_s, trace.p_ref_bar[keep], metadata=trace.metadata())
        paths.append(path)
    return paths


def _bad_files(directory: Path, good: Path) -> None:
    from mcap.writer import CompressionType, Writer

    raw = good.read_bytes()
    (directory / "truncated.mcap").write_bytes(raw[: len(raw) // 2])
    with open(directory / "no_lever.mcap", "wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start()
        schema_id = writer.register_schema("other", "jsonschema", b"{}")
        channel_id = writer.register_channel("/imu", "json", schema_id)
        writer.add_message(channel_id, log_time=0, data=b'{"ax": 1.0}', publish_time=0)
        writer.finish()
    t_s = np.arange(300) / 200.0
    lines = [f"{t:.6f},1.5" for t in t_s]
    lines[42] = "0.210000,nan"
    (directory / "nan_samples.csv").write_text("t_s,p_ref_bar\n" + "\n".join(lines) + "\n")
    t_back = np.concatenate([t_s[:150], t_s[150:] - 0.3])
    (directory / "backwards.csv").write_text(
        "t_s,p_ref_bar\n" + "".join(f"{t:.6f},1.0\n" for t in t_back)
    )
    (directory / "slow_10hz.csv").write_text(
        "t_s,p_ref_bar\n" + "".join(f"{k / 10:.2f},2.0\n" for k in range(50))
    )
    (directory / "empty.mcap").write_bytes(b"")
    (directory / "wrong_header.csv").write_text("time,p\n0,1\n0.005,1\n")
    (directory / "notes.txt").write_text("not an input: ignored by the directory expansion\n")


@pytest.fixture(scope="module")
def lap_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("laps")
    _lap_files(directory, 3)
    return directory


@pytest.fixture(scope="module")
def mixed_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("mixed")
    good = _lap_files(directory, 2)
    _bad_files(directory, good[0])
    return directory


def _json_run(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, list[dict]]:
    capsys.readouterr()
    status = bbw(argv)
    out = capsys.readouterr().out
    return status, json.loads(out)


def _readable(path: Path) -> int:
    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        return sum(1 for _ in reader.iter_messages(topics=["/bbw/telemetry"]))


# --- a directory with good and bad inputs ---------------------------------------------


def test_directory_with_bad_inputs(
    mixed_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    status, docs = _json_run(
        capsys, ["replay", str(mixed_dir), "--out", str(out), "--workers", "2", "--json"]
    )
    assert status == EXIT_FAILED
    names = [Path(d["source"]).name for d in docs]
    assert names == sorted(p.name for p in mixed_dir.iterdir() if p.suffix in (".mcap", ".csv"))
    by_name = dict(zip(names, docs, strict=True))
    for name, doc in by_name.items():
        assert set(doc) >= {"source", "grid_point", "ok", "error", "scenario", "kpis", "events"}
        if name in BAD_REASONS:
            assert doc["ok"] is False, name
            assert BAD_REASONS[name] in doc["error"], (name, doc["error"])
            assert doc["kpis"] is None and doc["events"] == [] and doc["telemetry"] is None
        else:
            assert doc["ok"] is True, doc["error"]
            assert doc["error"] is None
            assert doc["scenario"] == f"replay:{name}"
            assert math.isfinite(doc["kpis"]["mse_bar2"])
            assert doc["kpis"]["braking_events"] >= 1 and len(doc["events"]) >= 1
            assert doc["telemetry"] == str(out / name)
    good = sorted(n for n in by_name if n not in BAD_REASONS)
    assert good == ["valle_lap00.mcap", "valle_lap01.mcap"]
    # only the accepted inputs have a telemetry file, named <stem>.mcap; no leftovers
    assert sorted(p.name for p in out.iterdir()) == sorted([*good, "kpis.parquet"])
    for name in good:
        assert _readable(out / name) == round(WINDOW_S * 200)


def test_text_summary_lists_laps_worst_events_and_failures(
    mixed_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    files = [str(mixed_dir / "valle_lap00.mcap"), str(mixed_dir / "slow_10hz.csv")]
    status = bbw(["replay", *files, "--workers", "2"])
    text = capsys.readouterr().out
    assert status == EXIT_FAILED
    assert "1 ok, 1 failed" in text
    for heading in ("per lap", "per grid point", "worst braking events", "failures"):
        assert heading in text
    assert "slow_10hz.csv: median sample rate 10 Hz is below 50 Hz" in text


def test_salvage_replays_the_readable_prefix(
    mixed_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    status, docs = _json_run(
        capsys, ["replay", str(mixed_dir / "truncated.mcap"), "--salvage", "--json"]
    )
    assert status == EXIT_OK
    assert docs[0]["ok"] and docs[0]["salvaged"] is True
    assert 0 < docs[0]["kpis"]["duration_s"] < WINDOW_S


# --- grid, pool vs Dask ---------------------------------------------------------------


def test_grid_gives_one_result_per_point_and_dask_agrees(
    lap_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "grid"
    argv = ["replay", str(lap_dir), "--grid", "plant.x_dz_mm=1.8,2.2",
            "--grid", "estimator.enabled=true,false", "--set", "plant.current_limit_a=9.5",
            "--json"]
    status, pool = _json_run(capsys, [*argv, "--workers", "2", "--out", str(out),
                                      "--telemetry", "all"])
    assert status == EXIT_OK
    assert len(pool) == 3 * 4
    points = [d["grid_point"] for d in pool[:4]]
    assert points == [
        {"plant.x_dz_mm": x, "estimator.enabled": e}
        for x in ("1.8", "2.2") for e in ("true", "false")
    ]
    assert all(d["ok"] for d in pool)
    assert all(d["kpis"]["max_abs_current_a"] <= 9.5 + 1e-9 for d in pool)
    expected = sorted(
        f"valle_lap{k:02d}__plant.x_dz_mm={x}__estimator.enabled={e}.mcap"
        for k in range(3) for x in ("1.8", "2.2") for e in ("true", "false")
    )
    assert sorted(p.name for p in out.iterdir()) == sorted([*expected, "kpis.parquet"])
    assert _readable(out / expected[0]) > 0

    status, dask = _json_run(capsys, [*argv, "--dask", "--workers", "2"])
    assert status == EXIT_OK
    assert [(d["source"], d["grid_point"]) for d in dask] == [
        (d["source"], d["grid_point"]) for d in pool
    ]
    assert [d["kpis"] for d in dask] == [d["kpis"] for d in pool]


# --- usage errors: exit 2, nothing started --------------------------------------------


@pytest.mark.parametrize(
    ("extra", "phrase"),
    [
        (["--set", "plant.no_such=1"], "plant.no_such"),
        (["--set", "plant.x_dz_mm=55"], "plant.x_dz_mm"),
        (["--grid", "plant.nope=1,2"], "plant.nope"),
        (["--grid", "plant.x_dz_mm=2,nan"], "plant.x_dz_mm"),
        (["--grid", "plant.x_dz_mm"], "expected NAME=v1,v2"),
        (["--grid", "plant.x_dz_mm=1,2", "--set", "plant.x_dz_mm=2"], "both --set and --grid"),
        (["--set", "novalue"], "expected NAME=VALUE"),
        (["--scheduler", "localhost:8786"], "tcp://HOST:PORT"),
        (["--scheduler", "tcp://127.0.0.1:8786", "--dask"], "exclude each other"),
    ],
)
def test_bad_usage_exits_2_before_anything_runs(
    extra: list[str], phrase: str, lap_dir: Path, tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "out"
    status = bbw(["replay", str(lap_dir), "--out", str(out), *extra])
    err = capsys.readouterr().err
    assert status == EXIT_USAGE
    assert phrase in err
    assert not out.exists()


def test_no_inputs_found_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "readme.txt").write_text("nothing to replay")
    assert bbw(["replay", str(tmp_path)]) == EXIT_USAGE
    assert "no input files found" in capsys.readouterr().err


def test_output_may_not_overwrite_an_input(lap_dir: Path, capsys) -> None:
    assert bbw(["replay", str(lap_dir), "--out", str(lap_dir)]) == EXIT_USAGE
    assert "overwrite the input" in capsys.readouterr().err


def test_missing_file_is_a_failed_input_not_usage(
    lap_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "gone.mcap"
    status, docs = _json_run(
        capsys, ["replay", str(lap_dir / "valle_lap00.mcap"), str(missing), "--json"]
    )
    assert status == EXIT_FAILED
    assert [d["ok"] for d in docs] == [True, False]
    assert "gone.mcap: cannot be read" in docs[1]["error"]


def test_workers_must_be_positive(lap_dir: Path) -> None:
    with pytest.raises(SystemExit) as exc:
        bbw(["replay", str(lap_dir), "--workers", "0"])
    assert exc.value.code == EXIT_USAGE


# --- pieces ---------------------------------------------------------------------------


def test_collect_inputs_expands_directories_sorted(mixed_dir: Path) -> None:
    found = collect_inputs([str(mixed_dir), str(mixed_dir / "valle_lap00.mcap")])
    assert [p.name for p in found] == sorted(
        p.name for p in mixed_dir.iterdir() if p.suffix in (".mcap", ".csv")
    )
    assert all(p.is_absolute() for p in found)


def test_output_name() -> None:
    assert output_name("lap03", {}) == "lap03.mcap"
    assert output_name("lap03", {"plant.x_dz_mm": "2.2", "controller.preset": "paper"}) == (
        "lap03__plant.x_dz_mm=2.2__controller.preset=paper.mcap"
    )
    assert output_name("lap", {"a": "x/y"}) == "lap__a=x_y.mcap"


def test_progress_bar_shows_count_rate_and_eta() -> None:
    stream = io.StringIO()
    bar = ProgressBar(stream, 40, width=10)
    assert bar.render(10, 5.0) == "[##........] 10/40 laps  2.0 laps/s  ETA 15 s"
    assert bar.render(0, 0.0).endswith("0/40 laps  0.0 laps/s  ETA --")
    assert "ETA 1:30" in bar.render(10, 30.0)
