"""``bbw tune`` on the real scenarios: the parameter file it writes makes `step` and
`sweep` meet the target when `bbw run` replays it; bad usage exits with 2.

Tolerance: none beyond the runs' own. The tuner verifies its result with the same
deterministic runs that ``bbw run step|sweep --params FILE`` makes (seed 0 of the sweep's
multisine), so the check here is ``bandwidth >= 15 Hz`` and ``overshoot <= 1 %``
exactly; on other multisine realisations the bandwidth estimate moves by about +-5 %,
which the tuner's 5 % headroom absorbs. Driven through a parser of our own with
:func:`bbw.sessions.cli.tune.add_parser`, as ``bbw.sessions.cli.main`` wires it; the searches use a
reduced ``--max-simulations``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pytest

from bbw.sessions.cli.main import main as bbw_main
from bbw.sessions.cli.tune import add_parser
from bbw.sessions.tuning import STEP_KEYS


def _bbw(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="bbw")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


@pytest.fixture(scope="module")
def tuned_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("tune") / "tuned.json"
    assert _bbw(["tune", "--bandwidth-hz", "15", "--max-overshoot-pct", "1",
                 "--max-simulations", "24", "--out", str(path)]) == 0
    return path, json.loads(path.read_text())


def _run_json(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict:
    capsys.readouterr()
    assert bbw_main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_the_file_replays_through_bbw_run_and_meets_the_target(
    tuned_file: tuple[Path, dict], capsys: pytest.CaptureFixture[str],
) -> None:
    path, doc = tuned_file
    assert set(doc) == {"set", "achieved"}
    assert doc["set"]["controller.preset"] == "tuned"
    achieved = doc["achieved"]
    assert achieved["met"] is True and achieved["n_simulations"] <= 24
    step = _run_json(capsys, ["run", "step", "--params", str(path), "--json"])["kpis"]
    sweep = _run_json(capsys, ["run", "sweep", "--params", str(path), "--json"])["kpis"]
    assert sweep["bandwidth_hz"] is None or sweep["bandwidth_hz"] >= 15.0  # None: > 40 Hz
    for key in STEP_KEYS:
        assert step[key]["overshoot_pct"] <= 1.0, key
    # what the file says it achieved is what bbw run measures
    assert sweep["bandwidth_hz"] == pytest.approx(achieved["bandwidth_hz"], rel=1e-9)
    assert step["step_5_to_10_bar"]["overshoot_pct"] == pytest.approx(
        achieved["overshoot_pct"]["step_5_to_10_bar"], rel=1e-9, abs=1e-12)
    stab = achieved["stability"]
    assert stab["mode"] == "sampled" and stab["sector"] == [0.5, 2.0]
    assert isinstance(stab["certified"], bool) and isinstance(stab["margin"], float)


def test_the_set_is_a_rest_api_body(tuned_file: tuple[Path, dict]) -> None:
    from bbw.server import schemas
    _, doc = tuned_file
    body = schemas.ParametersUpdate.model_validate({"set": doc["set"]})
    assert schemas.overrides_of(body.set) == doc["set"]


def test_json_and_text_output(capsys: pytest.CaptureFixture[str]) -> None:
    assert _bbw(["tune", "--max-simulations", "12", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["achieved"]["met"] is True
    assert _bbw(["tune", "--max-simulations", "12"]) == 0
    out = capsys.readouterr().out
    for text in ("target bandwidth >= 15 Hz", "verified by simulation:", "controller.",
                 "stability (sampled-data circle criterion", "target MET"):
        assert text in out


def test_a_current_limit_is_written_and_kept(capsys: pytest.CaptureFixture[str]) -> None:
    assert _bbw(["tune", "--current-limit-a", "6", "--max-simulations", "16", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["set"]["controller.model.current_limit_a"] == 6.0
    assert doc["achieved"]["max_abs_current_a"] <= 6.0
    assert doc["achieved"]["met"] is True


def test_an_unreachable_target_exits_1_with_the_shortfall(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    # the paper's literal design overshoots its steps by more than 1 % at any gain that
    # reaches 15 Hz (the dead-zone crossing and the sampled loop's resonance)
    path = tmp_path / "paper.json"
    assert _bbw(["tune", "--preset", "paper", "--max-simulations", "16",
                 "--out", str(path)]) == 1
    out = capsys.readouterr().out
    assert "target NOT met" in out and "overshoot by" in out
    doc = json.loads(path.read_text())  # the best found is written all the same
    assert doc["achieved"]["met"] is False
    assert doc["achieved"]["shortfall"]["overshoot_pct"] > 0
    assert doc["set"]["controller.preset"] == "paper"


@pytest.mark.parametrize("argv, needle", [
    (["--bandwidth-hz", "0"], "bandwidth"),
    (["--bandwidth-hz", "-15"], "bandwidth"),
    (["--bandwidth-hz", "45"], "bandwidth"),
    (["--bandwidth-hz", "fast"], "not a number"),
    (["--max-overshoot-pct", "-1"], "overshoot"),
    (["--max-overshoot-pct", "nan"], "finite"),
    (["--current-limit-a", "0"], "current limit"),
    (["--preset", "fast"], "--preset"),
    (["--max-simulations", "3"], "--max-simulations"),
    (["--max-simulations", "many"], "--max-simulations"),
    (["--sector", "2", "1"], "LO < HI"),
    (["--sector", "-1", "2"], "positive"),
    (["--set", "plant.bogus=1"], "plant.bogus"),
    (["--set", "controller.preset=paper"], "controller.preset"),
    (["--headroom", "2"], "headroom"),
])
def test_bad_usage_exits_2(argv: list[str], needle: str,
                           capsys: pytest.CaptureFixture[str]) -> None:
    assert _bbw(["tune", *argv]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("bbw: error:") and needle in lines[0]


def test_progress_line_only_on_a_terminal(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
) -> None:
    # 0 met, 1 not met within 8 simulations: either way a finished run (the subject here
    # is the progress line)
    assert _bbw(["tune", "--max-simulations", "8", "--json"]) in (0, 1)
    assert capsys.readouterr().err == ""
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert _bbw(["tune", "--max-simulations", "8", "--json"]) in (0, 1)
    err = capsys.readouterr().err
    assert "tune: 2/8 simulations" in err and err.endswith("\r\033[K")
