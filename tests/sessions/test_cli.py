"""The ``bbw`` command line: exit codes, one-line errors, the JSON document, the MCAP."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from bbw.sessions.cli.main import main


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
