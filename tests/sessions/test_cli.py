"""The ``bbw`` command line: exit codes, one-line errors, the JSON document, the MCAP, and
every scenario through the terminal path (the table a person reads, not only ``--json``)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from bbw.sessions.cli.main import main
from bbw.sessions.scenarios import SCENARIOS


def _bbw(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "bbw.sessions.cli.main", *args],
        capture_output=True, text=True, timeout=300,
    )


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["run", "step", "--set", "plant.x_dz_mm=-1"], "plant.x_dz_mm"),
        (["run", "step", "--set", "plant.no_such_thing=1"], "plant.no_such_thing"),
        (["run", "step", "--set", "plant.a_bar_per_mm2=nan"], "plant.a_bar_per_mm2"),
        (["run", "no-such-scenario"], "no-such-scenario"),
        (["run", "step", "--set", "novalue"], "NAME=VALUE"),
    ],
)
def test_bad_input_exits_2_with_one_line(args: list[str], needle: str) -> None:
    proc = _bbw(*args)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert needle in lines[0]
    assert "Traceback" not in proc.stderr


def test_run_json_and_mcap(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "step.mcap"
    assert main(["run", "step", "--json", "--mcap", str(out)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["scenario"] == "step"
    assert doc["kpis"]["step_5_to_10_bar"]["rise_ms"] > 0
    assert len(doc["events"]) == 1
    with out.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        topics = {c.topic for c in reader.get_summary().channels.values()}
        n = sum(1 for _ in reader.iter_messages(topics=["/bbw/telemetry"]))
    assert {"/bbw/telemetry", "/bbw/events"} <= topics
    assert n == 640  # 3.2 s at 200 Hz


def test_scenarios_lists_every_contract_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenarios", "--json"]) == 0
    names = {s["name"] for s in json.loads(capsys.readouterr().out)}
    assert names == {
        "step", "sweep", "sharp-braking", "fine-modulation", "adaptation", "knock-off",
        "ramp", "lap", "stint",
        # issue 6: one scenario per injectable fault
        "fault-pressure-stuck", "fault-pressure-dropout", "fault-pressure-spike",
        "fault-pressure-drift", "fault-position-noise", "fault-position-offset",
        "fault-current-limit", "fault-lever-glitch", "fault-map-jump",
    }


# --- every scenario through the terminal path (no --json) -----------------------------------

#: Settings that keep a long scenario short; the rest run as they are (the longest, `lap`,
#: simulates 103 s in well under a second of kernel time).
_SHORT = {"stint": ["--set", "scenario.laps=1"]}
_EVENT_COLUMNS = ["event", "t_start_s", "peak_p_ref_bar", "mse_bar2", "dead_zone_crossing_ms",
                  "overshoot_pct", "delay_ms"]
_KPI_LINE = re.compile(r"^  (?P<name>[a-z0-9_]+(?:\.[a-z0-9_]+|\[\d+\])?) {2,}(?P<value>\S.*)$")


def test_the_terminal_lists_the_scenarios_that_run_below(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["scenarios"]) == 0
    listed = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert listed == list(SCENARIOS)


def _right_edges(line: str) -> list[int]:
    """The column just after each whitespace-separated field of ``line``."""
    return [m.end() for m in re.finditer(r"\S+", line)]


@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_every_scenario_prints_a_readable_table(
    scenario: str, capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["run", scenario, *_SHORT.get(scenario, [])]) == 0
    captured = capsys.readouterr()
    assert captured.err == ""
    head, *blocks = captured.out.rstrip("\n").split("\n\n")
    first, *kpi_lines = head.splitlines()
    assert first == f"scenario: {scenario}"
    # one KPI a line, `name  value`, the values in one column, nothing left as a raw
    # dict or list (what crashed or printed `{...}` before)
    matches = [_KPI_LINE.match(line) for line in kpi_lines]
    assert all(matches), [line for line, m in zip(kpi_lines, matches, strict=True) if not m]
    kpis = {m["name"]: m["value"] for m in matches if m}
    assert len(kpis) == len(kpi_lines)  # no name twice
    assert len({m.start("value") for m in matches if m}) == 1
    assert not [v for v in kpis.values() if v[0] in "{[("]
    assert {"duration_s", "braking_events", "mse_bar2", "faults"} <= set(kpis)
    n_events = int(kpis["braking_events"])
    if n_events == 0:
        assert blocks == []
        return
    # the events: a header of the columns, one right-aligned row per event, in order
    (table,) = blocks
    header, *rows = table.splitlines()
    assert header.split() == _EVENT_COLUMNS
    assert [int(row.split()[0]) for row in rows] == list(range(n_events))
    for row in rows:
        assert _right_edges(row) == _right_edges(header), row
