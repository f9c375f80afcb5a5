"""``bbw compare``: one table (or JSON list) with every strategy on the same reference;
bad usage exits with 2 and one line on stderr before anything runs.

Driven through a parser of our own with :func:`bbw.sessions.cli.compare.add_parser`, as
``bbw.sessions.cli.main`` wires it.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from bbw.core.telemetry import COLUMN_INDEX, COLUMNS, Telemetry
from bbw.sessions.cli.compare import STRATEGIES, add_parser, compare, rest_kpis


def _bbw(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="bbw")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_json_is_one_document_per_strategy(capsys: pytest.CaptureFixture[str]) -> None:
    assert _bbw(["compare", "step", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["strategy"] for r in rows] == list(STRATEGIES)
    for r in rows:
        assert r["scenario"] == "step"
        for key in ("mse_bar2", "max_overshoot_pct", "mean_delay_ms",
                    "max_dead_zone_crossing_ms", "step_5_to_10_rise_ms",
                    "step_5_to_10_overshoot_pct"):
            assert isinstance(r[key], float) and np.isfinite(r[key]), (r["strategy"], key)
        # step holds the lever to the end: no rest after the first event
        assert r["residual_pressure_bar"] is None
        assert r["retracted_behind_reservoir"] is None
    by = {r["strategy"]: r for r in rows}
    assert by["direct-pid"]["max_overshoot_pct"] > 5 * by["adaptive-cascade"]["max_overshoot_pct"]
    assert by["adaptive-cascade"]["step_5_to_10_rise_ms"] < 30.0


def test_table_has_every_strategy_and_the_rest_columns(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert _bbw(["compare", "sharp-braking"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0] == "scenario: sharp-braking"
    header = lines[1]
    for title in ("MSE (bar^2)", "overshoot (%)", "delay (ms)", "dz crossing (ms)",
                  "p at rest (bar)", "retracted"):
        assert title in header
    rows = {line.split()[0]: line.split() for line in lines[2:6]}
    assert list(rows) == list(STRATEGIES)
    assert rows["no-retract"][-1] == "no"
    assert all(rows[s][-1] == "yes" for s in STRATEGIES if s != "no-retract")
    assert float(rows["no-retract"][-2]) == pytest.approx(0.29, abs=0.05)


def test_overrides_reach_every_strategy() -> None:
    rows = compare("sharp-braking", {"controller.no_retract_preload_bar": "1.0"})
    by = {r["strategy"]: r for r in rows}
    assert by["no-retract"]["residual_pressure_bar"] == pytest.approx(1.0, abs=0.1)
    assert by["adaptive-cascade"]["residual_pressure_bar"] < 0.05


def test_sweep_reports_the_bandwidth(capsys: pytest.CaptureFixture[str]) -> None:
    assert _bbw(["compare", "sweep"]) == 0
    out = capsys.readouterr().out
    assert "bandwidth (Hz)" in out and "peak (dB)" in out


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["compare", "no-such-scenario"], "no-such-scenario"),
        (["compare", "step", "--set", "controller.strategy=hybrid"], "controller.strategy"),
        (["compare", "step", "--set", "plant.x_dz_mm=-1"], "plant.x_dz_mm"),
        (["compare", "step", "--set", "controller.hybrid_release_bar=99"],
         "controller.hybrid_release_bar"),
        (["compare", "step", "--set", "novalue"], "NAME=VALUE"),
        (["compare", "step", "--set", "controller.direct_pid_bandwidth_hz=25",
          "--set", "controller.model.pressure_lag_s=0.05"], "controller.direct_pid_bandwidth_hz"),
    ],
)
def test_bad_usage_exits_2_with_one_line(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _bbw(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], captured.err


def _telemetry(event: list[int], p: list[float], p_ref: list[float], x: list[float]) -> Telemetry:
    data = np.zeros((len(event), len(COLUMNS)))
    data[:, COLUMN_INDEX["event"]] = event
    data[:, COLUMN_INDEX["p_bar"]] = p
    data[:, COLUMN_INDEX["p_ref_bar"]] = p_ref
    data[:, COLUMN_INDEX["x_mm"]] = x
    return Telemetry(data)


def test_rest_kpis_count_only_the_rest_after_the_first_event() -> None:
    # before the event (ignored), the event, then rest: p_ref 0 except one sub-p_on tick
    tel = _telemetry(
        event=[-1, -1, 0, 0, -1, -1, -1],
        p=[9.0, 9.0, 5.0, 5.0, 0.4, 0.2, 0.3],
        p_ref=[0.0, 0.0, 5.0, 5.0, 0.0, 0.04, 0.0],
        x=[0.0, 0.0, 3.0, 3.0, 2.5, 2.2, 2.1],
    )
    got = rest_kpis(tel, x_dz_mm=2.0)
    assert got["residual_pressure_bar"] == pytest.approx(0.35)
    assert got["retracted_behind_reservoir"] is False
    assert rest_kpis(tel, x_dz_mm=2.15)["retracted_behind_reservoir"] is True
    never = _telemetry([-1, 0, 0], [0.0, 1.0, 1.0], [0.0, 1.0, 1.0], [0.0, 2.5, 2.5])
    assert rest_kpis(never, 2.0) == {
        "residual_pressure_bar": None, "retracted_behind_reservoir": None
    }
