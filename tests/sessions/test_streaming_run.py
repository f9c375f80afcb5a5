"""Constant-memory runs (issue 12): a :class:`StreamingRun` keeps no telemetry yet gives
the KPIs, braking events and fault intervals of the whole-run path, and ``bbw run
--mcap`` writes, chunk by chunk, the file the one-shot writer writes."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader

from bbw.core.params import flatten
from bbw.sessions.cli.main import main
from bbw.sessions.io.telemetry_mcap import read_telemetry_mcap, write_telemetry_mcap
from bbw.sessions.runner import StreamingRun, run_scenario

#: Whole-run and chunked sums of squared errors differ by summation order only: a few
#: ulps of the sum, far below the 12 significant digits the files keep.
RTOL_SUM = 1e-12


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=RTOL_SUM)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


@pytest.mark.parametrize(
    ("name", "overrides", "chunk_ticks"),
    [
        ("stint", {"scenario.laps": 2}, 2000),
        ("sharp-braking", {}, 37),  # chunk edges inside every braking event
        ("fault-pressure-stuck", {}, 50),  # a fault interval and its KPIs
        ("fault-lever-glitch", {}, 7),
        ("step", {}, 1),  # whole-run scenario KPIs, one tick per chunk
    ],
)
def test_streaming_run_gives_the_whole_run_results(
    name: str, overrides: dict[str, Any], chunk_ticks: int
) -> None:
    whole = run_scenario(name, overrides).as_json()
    run = StreamingRun(name, overrides)
    while not run.done:
        run.step(chunk_ticks)
    streamed = run.finish().as_json()
    assert streamed["events"], name
    assert _same(streamed["events"], whole["events"])
    assert streamed["faults"] == whole["faults"]
    assert _same(streamed["kpis"], whole["kpis"])


def test_bbw_run_mcap_streams_the_file_the_one_shot_writer_writes(tmp_path: Path) -> None:
    overrides = {"scenario.laps": 1}
    streamed = tmp_path / "streamed.mcap"
    assert main(["run", "stint", "--set", "scenario.laps=1", "--mcap", str(streamed)]) == 0
    result = run_scenario("stint", overrides)
    whole = tmp_path / "whole.mcap"
    write_telemetry_mcap(whole, result.telemetry, result.events, scenario="stint",
                         params=flatten(result.params), version="x",
                         parameter_changes=result.parameter_changes)
    a, b = read_telemetry_mcap(streamed), read_telemetry_mcap(whole)
    assert len(a) == len(b) == len(result.telemetry)
    for name, column in b.columns.items():
        np.testing.assert_array_equal(a.columns[name], column, err_msg=name)
    assert _same(a.events, b.events)
    assert a.faults == b.faults and a.parameter_changes == b.parameter_changes == []
    assert a.session["params"] == b.session["params"]
    with open(streamed, "rb") as stream:  # the reference reader, CRCs checked
        summary = make_reader(stream, validate_crcs=True).get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(a) + len(a.events)
        assert len(summary.chunk_indexes) > 1  # written in chunks as the run advanced
    with open(streamed, "rb") as stream:
        assert sum(1 for _ in NonSeekingReader(stream, validate_crcs=True).iter_messages()) \
            == len(a) + len(a.events)
