"""``bbw analyze stability|identify`` end to end.

The commands are driven through a parser built here with
:func:`bbw.sessions.cli.analyze.add_parser` (the call
``bbw.sessions.cli.main.build_parser`` makes), so
these tests do not depend on the wiring of the ``bbw`` entry point.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from bbw.core.metrics import braking_events
from bbw.core.params import Params, flatten
from bbw.core.simulation import simulate
from bbw.sessions.cli.analyze import add_parser
from bbw.sessions.io.lever import write_lever_mcap
from bbw.sessions.io.telemetry_mcap import write_telemetry_mcap
from bbw.sessions.scenarios import get_scenario

EXIT_OK, EXIT_USAGE = 0, 2


def bbw(argv: list[str]) -> int:
    """``bbw analyze ...`` through a parser that has only the analyze command."""
    parser = argparse.ArgumentParser(prog="bbw")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def run_json(argv: list[str], capsys) -> dict:
    assert bbw([*argv, "--json"]) == EXIT_OK
    out = capsys.readouterr().out
    return json.loads(out)


def one_error_line(capsys) -> str:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("bbw: error: ")
    assert captured.out == ""
    return lines[0]


@pytest.fixture(scope="module")
def ramp_files(tmp_path_factory) -> dict[str, Path]:
    """A session telemetry file of the ramp scenario, and lever files with measured
    telemetry (a team's log) with and without ``x_mm``."""
    d = tmp_path_factory.mktemp("logs")
    params, inputs = get_scenario("ramp").build(Params())
    tel = simulate(params, inputs)
    session = d / "ramp_session.mcap"
    write_telemetry_mcap(session, tel, braking_events(tel), scenario="ramp",
                         params=flatten(params), version="test")
    t = tel["t_s"]
    full = {"t_s": t, "x_mm": tel["x_mm"], "p_bar": tel["p_bar"], "i_a": tel["i_a"]}
    team = d / "team_ramp.mcap"
    write_lever_mcap(team, t, np.zeros_like(t), measured=full)
    no_x = d / "team_no_x.mcap"
    write_lever_mcap(no_x, t, np.zeros_like(t),
                     measured={k: v for k, v in full.items() if k != "x_mm"})
    return {"session": session, "team": team, "no_x": no_x}


# --- stability ------------------------------------------------------------------------------


def test_stability_continuous_default_is_certified(capsys):
    doc = run_json(["analyze", "stability"], capsys)
    assert doc["mode"] == "continuous"
    assert doc["sector"] == [0.25, 4.0]
    assert doc["certified"] is True
    assert doc["margin"] > 0
    lo, hi = doc["largest_certified_sector"]
    assert lo < 0.25 and hi > 4.0
    assert doc["paper_claim"]["certified_here"] is True
    assert set(doc["where"]) >= {"k1", "k2", "k3", "f_hz"}


def test_stability_wide_sector_is_not_certified(capsys):
    doc = run_json(["analyze", "stability", "--sector", "0.05", "20"], capsys)
    assert doc["sector"] == [0.05, 20.0]
    assert doc["certified"] is False
    assert doc["margin"] < 0


def test_stability_sampled_with_monte_carlo(capsys):
    doc = run_json(["analyze", "stability", "--mode", "sampled", "--monte-carlo", "4"], capsys)
    assert doc["mode"] == "sampled"
    assert doc["certified"] is False  # [0.25, 4] does not hold as the loop runs
    assert doc["paper_claim"]["certified_here"] is False
    lo, hi = doc["largest_certified_sector"]
    assert lo == pytest.approx(1 / hi) and 1.3 < hi < 4
    r_lo, r_hi = doc["largest_certified_sector_over_spreads"]
    assert r_hi <= hi
    mc = doc["monte_carlo"]
    assert mc["n_runs"] == 27 + 8 + 4
    assert mc["certified_sector"] == [r_lo, r_hi]
    assert mc["consistent"] is True and mc["diverged_inside"] == []
    assert 0 < mc["fraction_stable"] < 1


def test_stability_continuous_monte_carlo_says_the_proof_is_contradicted(capsys):
    """Proposition 1 certifies k1 = k2 = 0.25, where the loop as it runs limit-cycles:
    the cross-check must say so rather than pass quietly."""
    doc = run_json(["analyze", "stability", "--monte-carlo", "2"], capsys)
    mc = doc["monte_carlo"]
    assert mc["consistent"] is False
    assert "DIVERGED" in mc["message"]
    assert any(r["k1"] == 0.25 and r["k2"] == 0.25 for r in mc["diverged_inside"])
    assert bbw(["analyze", "stability", "--monte-carlo", "2"]) == EXIT_OK
    assert "DIVERGED" in capsys.readouterr().out


def test_stability_text_output_names_the_verdict(capsys):
    assert bbw(["analyze", "stability"]) == EXIT_OK
    out = capsys.readouterr().out
    assert "CERTIFIED" in out and "largest certified symmetric sector" in out


@pytest.mark.slow
def test_stability_scheduled_certifies_the_papers_sector(capsys):
    """``--scheduled``: one row per confidence level; the tuned schedule holds at every
    level of [0.25, 4] (exit 0), and the largest prior it certifies holds that sector
    (about 15 s of CPU: the widest interval of every level, then the largest prior)."""
    doc = run_json(["analyze", "stability", "--mode", "sampled", "--scheduled"], capsys)
    assert doc["mode"] == "sampled" and doc["prior"] == [0.25, 4.0]
    assert doc["certified"] is True and doc["margin"] > 0
    levels = doc["levels"]
    assert [lv["confidence"] for lv in levels] == [j / 20 for j in range(21)]
    first, last = levels[0], levels[-1]
    assert first["k_interval"] == pytest.approx([0.5, 8.0])
    assert first["bandwidth_hz"] == pytest.approx(5.0)
    assert last["bandwidth_hz"] == pytest.approx(8.0)
    for lv in levels:
        assert lv["holds"] is True
        lo, hi = lv["certified_interval"]
        assert lo <= lv["k_interval"][0] and lv["k_interval"][1] <= hi
    lo, hi = doc["largest_certified_prior"]
    assert lo <= 0.25 and hi >= 4.0


@pytest.mark.slow
def test_stability_scheduled_exits_1_when_a_level_fails(capsys):
    """8 Hz from zero confidence on: the first level of [0.25, 4] fails, the table says
    which (about 15 s of CPU)."""
    argv = ["analyze", "stability", "--scheduled",
            "--set", "controller.cautious_correction_bandwidth_hz=8"]
    assert bbw(argv) == 1
    out = capsys.readouterr().out
    assert "NOT certified" in out
    row = next(line for line in out.splitlines() if line.strip().startswith("0.00"))
    assert row.split()[-1] == "NO"


@pytest.mark.parametrize("argv,phrase", [
    (["--scheduled", "--mode", "continuous"], "--mode sampled"),
    (["--scheduled", "--monte-carlo", "3"], "no --monte-carlo"),
    (["--sector", "4", "1"], "LO < HI"),
    (["--sector", "2", "2"], "LO < HI"),
    (["--sector", "-1", "4"], "positive"),
    (["--sector", "0", "4"], "positive"),
    (["--sector", "a", "4"], "must be numbers"),
    (["--monte-carlo", "-3"], "must be >= 0"),
    (["--monte-carlo", "many"], "not an integer"),
    (["--mode", "discrete"], "continuous or sampled"),
    (["--set", "plant.pressure_lag_s=-1"], "plant.pressure_lag_s"),
    (["--set", "plant.nonsense=1"], "plant.nonsense"),
])
def test_stability_bad_input_exits_2_with_one_line(argv, phrase, capsys):
    assert bbw(["analyze", "stability", *argv]) == EXIT_USAGE
    assert phrase in one_error_line(capsys)


# --- identify -------------------------------------------------------------------------------


def test_identify_ramp_on_the_simulated_plant(capsys):
    doc = run_json(["analyze", "identify", "ramp"], capsys)
    r = doc["ramp"]
    for key in ("x_dz_mm", "a_bar_per_mm2", "b_bar_per_mm"):
        assert abs(r[f"{key}_error_pct"]) < 5
    assert abs(r["hysteresis_width_mm_error_pct"]) < 20
    assert len(r["x_up_mm"]) == len(r["levels_p_bar"])


def test_identify_all_on_the_simulated_plant(capsys):
    doc = run_json(["analyze", "identify", "all"], capsys)
    pos = doc["frf_position"]
    assert pos["spread_15_100_hz_db"] < 1.0 and pos["spread_below_5_hz_db"] > 3.0
    assert abs(pos["damping_error_pct"]) < 10
    assert len(pos["frfs"]) == 3
    assert doc["frf_pressure"]["hydraulic"]["lag_ms"] > 0
    design = doc["design"]
    assert len(design["position"]) == 3
    assert design["pressure_bandwidth_hz"] == pytest.approx(15.0, rel=0.01)


def test_identify_ramp_from_a_session_mcap(ramp_files, capsys):
    doc = run_json(["analyze", "identify", "ramp", "--from", str(ramp_files["session"])], capsys)
    assert doc["source"] == "ramp_session.mcap"
    assert doc["ramp"]["x_dz_mm"] == pytest.approx(2.0, rel=0.05)
    assert doc["ramp"]["a_bar_per_mm2"] == pytest.approx(2.0, rel=0.05)


def test_identify_ramp_from_a_teams_log(ramp_files, capsys):
    doc = run_json(["analyze", "identify", "ramp", "--from", str(ramp_files["team"])], capsys)
    assert doc["ramp"]["b_bar_per_mm"] == pytest.approx(2.0, rel=0.05)


def test_identify_all_from_a_ramp_log_reports_what_it_cannot_do(ramp_files, capsys):
    doc = run_json(["analyze", "identify", "all", "--from", str(ramp_files["team"])], capsys)
    assert "x_dz_mm" in doc["ramp"]
    assert "no excitation" in doc["frf_position"]["error"]
    assert "error" in doc["design"]


def test_identify_from_a_log_without_x_mm_exits_2(ramp_files, capsys):
    assert bbw(["analyze", "identify", "ramp", "--from", str(ramp_files["no_x"])]) == EXIT_USAGE
    line = one_error_line(capsys)
    assert "x_mm" in line and "team_no_x.mcap" in line


@pytest.mark.parametrize("argv,phrase", [
    (["bogus"], "unknown part 'bogus'"),
    (["ramp", "--from", "/nonexistent/lap.mcap"], "lap.mcap"),
    (["ramp", "--seed", "x"], "not an integer"),
])
def test_identify_bad_input_exits_2_with_one_line(argv, phrase, capsys):
    assert bbw(["analyze", "identify", *argv]) == EXIT_USAGE
    assert phrase in one_error_line(capsys)


def test_identify_from_a_file_that_is_not_mcap(tmp_path, capsys):
    bad = tmp_path / "notes.mcap"
    bad.write_text("hello")
    assert bbw(["analyze", "identify", "ramp", "--from", str(bad)]) == EXIT_USAGE
    assert "notes.mcap" in one_error_line(capsys)
