"""``bbw analyze robustness``: the sampler, the classification (:mod:`bbw.sessions.boundedness`),
the certificates' sector and a small campaign end to end through the CLI on a real
process pool.

The campaign is run once (24 plants x 2 scenarios on 2 workers, about 10 s) and shared
by the tests that read its document and files.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

import bbw.sessions.boundedness as bnd
import bbw.sessions.robustness as rob
from bbw.core.params import Params, with_overrides
from bbw.core.supervisor import FAULT_MAP, FAULT_PRESSURE
from bbw.core.telemetry import COLUMN_INDEX, COLUMNS, Telemetry
from bbw.sessions.cli.analyze import add_parser
from bbw.sessions.cli.replay import ProgressBar
from bbw.sessions.scenarios import get_scenario

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
RATE_HZ = 200.0
LIMIT_A = 8.0


def bbw(argv: list[str]) -> int:
    """``bbw analyze ...`` through a parser that has only the analyze command."""
    parser = argparse.ArgumentParser(prog="bbw")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


# --- sampling -----------------------------------------------------------------------------


def test_the_draws_stay_in_their_ranges_and_follow_their_laws() -> None:
    plants = rob.sample_plants(2000, seed=3)
    assert [p.index for p in plants] == list(range(2000))
    for spread in rob.SPREADS:
        values = np.array([getattr(p, spread.field) for p in plants])
        assert values.min() >= spread.lo and values.max() <= spread.hi, spread.field
        # half the draws below the (geometric) middle: +-5 % is 4.5 standard deviations
        mid = math.sqrt(spread.lo * spread.hi) if spread.log else (spread.lo + spread.hi) / 2
        assert np.mean(values < mid) == pytest.approx(0.5, abs=0.05), spread.field


def test_the_draw_is_fixed_by_the_seed_and_a_longer_draw_extends_a_shorter_one() -> None:
    assert rob.sample_plants(24, seed=7) == rob.sample_plants(24, seed=7)
    assert rob.sample_plants(100, seed=7)[:24] == rob.sample_plants(24, seed=7)
    assert rob.sample_plants(24, seed=8) != rob.sample_plants(24, seed=7)
    with pytest.raises(ValueError, match="n=0"):
        rob.sample_plants(0, seed=7)


def test_a_draw_scales_the_map_and_damping_of_the_base_and_sets_the_rest() -> None:
    plant = rob.sample_plants(1, seed=0)[0]
    base = with_overrides(Params(), {"plant.a_bar_per_mm2": 3.0}).plant
    values = plant.overrides(base)
    assert values["plant.a_bar_per_mm2"] == pytest.approx(3.0 * plant.map_scale)
    assert values["plant.b_bar_per_mm"] == pytest.approx(2.0 * plant.map_scale)
    assert values["plant.damping_n_s_per_m"] == pytest.approx(3000.0 * plant.damping_factor)
    assert values["plant.pressure_lag_s"] == plant.pressure_lag_s
    assert set(rob.DRAWN_PARAMETERS) <= set(values)


# --- classification -----------------------------------------------------------------------


def hold_and_rest() -> Telemetry:
    """A clean run: rest 0.5 s, a 1 s hold at 10 bar tracked exactly, rest 1 s."""
    t = np.arange(int(2.5 * RATE_HZ)) / RATE_HZ
    data = np.zeros((t.size, len(COLUMNS)))
    p_ref = np.where((t >= 0.5) & (t < 1.5), 10.0, 0.0)
    columns = {"t_s": t, "p_ref_bar": p_ref, "p_bar": p_ref, "p_true_bar": p_ref,
               "i_ref_a": np.where(p_ref > 0, 2.5, -0.1), "i_a": np.where(p_ref > 0, 2.5, -0.1)}
    for name, values in columns.items():
        data[:, COLUMN_INDEX[name]] = values
    return Telemetry(data)


def altered(tel: Telemetry, column: str, values: np.ndarray, where: np.ndarray) -> Telemetry:
    data = tel.data.copy()
    data[where, COLUMN_INDEX[column]] = values
    return Telemetry(data)


def test_end_windows_are_the_last_half_of_each_constant_stretch() -> None:
    windows = bnd.end_windows(hold_and_rest()["p_ref_bar"], rate_hz=RATE_HZ)
    # rest 0-0.5 s, hold 0.5-1.5 s, rest 1.5-2.5 s: last halves, capped at 0.5 s
    assert [(w.start / RATE_HZ, w.stop / RATE_HZ) for w in windows] == [
        (0.25, 0.5), (1.0, 1.5), (2.0, 2.5)]
    # stretches shorter than MIN_SEGMENT_S are not checked
    assert bnd.end_windows(np.r_[np.zeros(10), np.ones(10)], rate_hz=RATE_HZ) == []


def test_a_clean_run_is_bounded() -> None:
    verdict = bnd.classify(hold_and_rest(), current_limit_a=LIMIT_A)
    assert verdict.bounded and verdict.reasons == ()
    assert verdict.max_p_bar == 10.0
    assert verdict.p_bound_bar == 10.0 + bnd.PRESSURE_MARGIN_BAR
    assert verdict.max_oscillation_bar < 1e-9 and verdict.limit_cycles == 0


def test_a_slow_drift_at_the_end_of_a_hold_is_not_an_oscillation() -> None:
    tel = hold_and_rest()
    hold = (tel["t_s"] >= 0.5) & (tel["t_s"] < 1.5)
    drift = 10.0 + np.linspace(0.0, 1.5, int(hold.sum()))  # 1.5 bar of slow creep
    assert bnd.classify(altered(tel, "p_true_bar", drift, hold), current_limit_a=LIMIT_A).bounded


def test_a_map_change_flag_is_a_detection_only_while_the_plant_s_map_differs() -> None:
    """The knock-off dilates the plant's map: a flag then, or within the fault's hold
    after, is the change detected; a flag on an unchanged map is a false alarm."""
    t = hold_and_rest()["t_s"]
    a = np.where((t >= 0.6) & (t < 0.9), 1.4, 2.0)  # the map differs 0.6-0.9 s
    tel = altered(altered(hold_and_rest(), "a_true_bar_per_mm2", a, t >= 0.0),
                  "b_true_bar_per_mm", 2.0, t >= 0.0)
    hold_s = 0.1
    assert not bnd.map_change_detected(tel, hold_s)  # nothing flagged
    flagged = (t >= 0.65) & (t < 0.95)  # during the change and 50 ms after
    assert bnd.map_change_detected(altered(tel, "fault", float(FAULT_MAP), flagged), hold_s)
    # the hold's edge: the last tick of the change is 0.895 s, 20 ticks (100 ms) more
    # reach 0.995 s, and the tick after is not excused
    edge = (t >= 0.65) & (t < 1.0)
    assert bnd.map_change_detected(altered(tel, "fault", float(FAULT_MAP), edge), hold_s)
    late = (t >= 0.65) & (t < 1.004)
    assert not bnd.map_change_detected(altered(tel, "fault", float(FAULT_MAP), late), hold_s)
    # the map bit is what counts: with a pressure fault beside it, still the change
    both = altered(tel, "fault", float(FAULT_MAP | FAULT_PRESSURE), flagged)
    assert bnd.map_change_detected(both, hold_s)
    assert not bnd.map_change_detected(altered(tel, "fault", float(FAULT_PRESSURE), flagged),
                                       hold_s)
    # real data has no true map: a flag there is never excused
    unknown = altered(altered(tel, "a_true_bar_per_mm2", np.nan, t >= 0.0), "fault",
                      float(FAULT_MAP), flagged)
    assert not bnd.map_change_detected(unknown, hold_s)


def test_non_finite_telemetry_is_unbounded() -> None:
    tel = hold_and_rest()
    verdict = bnd.classify(altered(tel, "p_bar", np.nan, tel["t_s"] >= 2.0),
                           current_limit_a=LIMIT_A)
    assert not verdict.bounded and verdict.failed_checks == ("non_finite",)
    assert verdict.reasons == ("non-finite p_bar from t=2.000 s",)


def test_pressure_over_the_bound_is_unbounded() -> None:
    tel = hold_and_rest()
    spike = np.isclose(tel["t_s"], 0.6)
    verdict = bnd.classify(altered(tel, "p_true_bar", 12.5, spike), current_limit_a=LIMIT_A)
    assert not verdict.bounded and verdict.max_p_bar == 12.5
    assert verdict.failed_checks == ("over_pressure",)
    assert "pressure 12.5 bar at t=0.600 s above the bound 12 bar" in verdict.reasons[0]
    # the bound is on the plant's pressure, not on the reading the controller accepted
    assert bnd.classify(altered(tel, "p_bar", 12.5, spike), current_limit_a=LIMIT_A).bounded


def test_a_current_limit_cycle_at_the_end_of_a_hold_is_unbounded() -> None:
    tel = hold_and_rest()
    end = (tel["t_s"] >= 1.3) & (tel["t_s"] < 1.5)
    bang = np.where(np.arange(int(end.sum())) % 4 < 2, LIMIT_A, -LIMIT_A)  # 50 Hz +-limit
    tel = altered(tel, "i_ref_a", bang, end)
    ripple = 10.0 + 0.2 * np.sin(2 * np.pi * 50.0 * tel["t_s"][end])
    verdict = bnd.classify(altered(tel, "p_true_bar", ripple, end), current_limit_a=LIMIT_A)
    assert not verdict.bounded and verdict.limit_cycles == 1
    assert verdict.failed_checks == ("limit_cycle",)
    assert verdict.reasons == ("current limit cycle (+-8 A) in 1.00-1.50 s (reference 10 bar)",)
    # one sign at the limit is a saturated push, not a cycle
    one_sided = altered(hold_and_rest(), "i_ref_a", LIMIT_A, end)
    assert bnd.classify(one_sided, current_limit_a=LIMIT_A).bounded


def test_a_pressure_oscillation_at_the_end_of_a_rest_is_unbounded() -> None:
    tel = hold_and_rest()
    end = tel["t_s"] >= 2.0
    wave = 0.6 + 0.6 * np.sin(2 * np.pi * 20.0 * tel["t_s"][end])  # 0.6 bar amplitude
    verdict = bnd.classify(altered(tel, "p_true_bar", wave, end), current_limit_a=LIMIT_A)
    assert not verdict.bounded and verdict.failed_checks == ("oscillation",)
    # the straight-line fit over ten periods and the 200 Hz samples: within 10 %
    assert verdict.max_oscillation_bar == pytest.approx(0.6, rel=0.1)
    assert len(verdict.reasons) == 1 and verdict.reasons[0].startswith("pressure oscillation")


# --- inside -------------------------------------------------------------------------------


def built(scenario: str, overrides: dict) -> Params:
    params, _ = get_scenario(scenario).build(with_overrides(Params(), overrides))
    return params


def test_the_sector_holds_the_runs_mismatch_factors_and_where_the_estimates_go() -> None:
    plant = {"plant.a_bar_per_mm2": 4.0, "plant.b_bar_per_mm": 4.0, "plant.pressure_lag_s": 0.01}
    sharp = built("sharp-braking", plant)
    assert rob.mismatch_factors(sharp) == pytest.approx((0.5, 0.5, 0.5))
    assert rob.covering_sector(sharp) == pytest.approx((0.5, 1.0))
    lo, hi = rob.covering_sector(with_overrides(sharp, {"estimator.enabled": False}))
    assert lo < 0.5 < hi and hi / lo == pytest.approx(1 + 1e-3)  # widened: the factors only
    # adaptation starts from a* = 0.4 a, b* = 2.5 b of the plant whatever its scale
    assert rob.mismatch_factors(built("adaptation", plant)) == pytest.approx((0.4, 2.5, 0.5))


def test_the_nominal_plant_is_inside_both_certificates() -> None:
    verdict = rob.certify_run(built("sharp-braking", {}))
    assert verdict.inside_sampled and verdict.inside_continuous
    assert verdict.sampled_margin > 0 and verdict.sector[0] < 1.0 < verdict.sector[1]


# --- aggregation --------------------------------------------------------------------------


def record(index: int, *, bounded: bool, inside: bool, mse: float) -> rob.RunRecord:
    plant = rob.sample_plants(index + 1, seed=0)[index]
    verdict = bnd.Boundedness(bounded, () if bounded else ("x",), 10.0 if bounded else 13.0,
                              12.0, 0.0, 0)
    cert = rob.CertificateVerdict(1.0, 1.0, 1.0, (0.9, 1.1), inside, 0.1, True, 0.2)
    kpis = {"mse_bar2": mse, "max_overshoot_pct": 2 * mse, "max_dead_zone_crossing_ms": math.nan}
    return rob.RunRecord(plant, "step", ok=True, boundedness=verdict, certificate=cert,
                         kpis=kpis)


def test_worst_runs_are_the_unbounded_first_then_by_mse() -> None:
    records = [record(0, bounded=True, inside=True, mse=5.0),
               record(1, bounded=False, inside=False, mse=0.1),
               record(2, bounded=True, inside=False, mse=7.0),
               rob.RunRecord(rob.sample_plants(1, seed=0)[0], "step", ok=False, error="boom")]
    assert [r.plant.index for r in rob.worst_records(records, 2)] == [1, 2]
    summary = rob.scenario_summary(records)
    assert summary["runs"] == 4 and summary["failed"] == 1
    assert summary["fraction_inside_sampled"] == pytest.approx(1 / 3)
    assert summary["outside"]["fraction_bounded"] == 0.5
    assert summary["outside"]["failed_checks"] == {"over_pressure": 1}
    assert summary["outside"]["worst_overshoot_pct"] == {"value": 14.0, "plant": 2}
    assert summary["inside"]["worst_dead_zone_crossing_ms"] == {"value": None, "plant": None}
    assert not rob.target_met(records)  # a job failed
    assert rob.target_met(records[:3])  # unbounded only outside
    assert not rob.target_met([record(3, bounded=False, inside=True, mse=1.0)])


def test_the_progress_bar_counts_runs() -> None:
    bar = ProgressBar(io.StringIO(), 48, width=4, unit="runs")
    assert bar.render(12, 2.0) == "[#...] 12/48 runs  6.0 runs/s  ETA 6 s"


# --- the command --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, dict, Path]:
    out = tmp_path_factory.mktemp("robustness")
    capture = io.StringIO()
    with contextlib.redirect_stdout(capture):
        status = bbw(["analyze", "robustness", "--plants", "24", "--workers", "2", "--seed", "0",
                      "--worst", "2", "--out", str(out), "--json"])
    return status, json.loads(capture.getvalue()), out


def test_the_campaign_reports_every_run_and_its_exit_status_follows_the_target(
    campaign: tuple[int, dict, Path],
) -> None:
    status, doc, _ = campaign
    assert doc["plants"] == 24 and doc["seed"] == 0 and doc["runs"] == 48
    assert doc["scenarios_run"] == list(rob.DEFAULT_SCENARIOS)
    assert doc["failures"] == []
    for summary in doc["scenarios"].values():
        assert summary["runs"] == 24 and summary["failed"] == 0
        assert summary["inside"]["runs"] + summary["outside"]["runs"] == 24
        assert summary["fraction_inside_sampled"] == pytest.approx(summary["inside"]["runs"] / 24)
        assert [r["plant"] for r in summary["unbounded_inside"]] == \
            summary["inside"]["unbounded_plants"]
    assert status == (EXIT_OK if doc["target_met"] else EXIT_FAILED)


def test_every_run_inside_the_sampled_certificate_is_bounded(
    campaign: tuple[int, dict, Path],
) -> None:
    """The issue's target; a failure names the runs, why they are not bounded and the
    faults the supervisor flagged in them."""
    _, doc, _ = campaign
    unbounded = [(name, r["plant"], r["boundedness"]["reasons"][0], r["faults_detected"])
                 for name, s in doc["scenarios"].items() for r in s["unbounded_inside"]]
    assert unbounded == []
    assert doc["target_met"]


def test_the_worst_runs_are_saved_as_sessions_with_their_plant(
    campaign: tuple[int, dict, Path],
) -> None:
    _, doc, out = campaign
    for name, summary in doc["scenarios"].items():
        assert len(summary["worst"]) == 2
        for worst in summary["worst"]:
            path = Path(worst["session"])
            assert path.parent == out and path.name == f"{name}__plant{worst['plant']:04d}.mcap"
            with open(path, "rb") as stream:
                reader = make_reader(stream, validate_crcs=True)
                events = [json.loads(m.data) for _, c, m in reader.iter_messages()
                          if c.topic == "/bbw/events"]
                session = {m.name: m.metadata for m in reader.iter_metadata()}["bbw.session"]
            assert session["scenario"] == name
            params = json.loads(session["params"])
            for key, value in worst["params"].items():
                assert params[key] == pytest.approx(value, rel=1e-12), key
            # the saved run is the run that was classified (the simulation is deterministic)
            assert max(e["overshoot_pct"] for e in events) == pytest.approx(
                worst["kpis"]["max_overshoot_pct"], rel=1e-9, abs=1e-9)


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["--plants", "0"], "--plants"),
        (["--plants", "many"], "--plants"),
        (["--worst", "-1"], "--worst"),
        (["--workers", "0"], "--workers"),
        (["--scenario", "no-such-scenario"], "--scenario"),
        (["--set", "plant.no_such=1"], "--set"),
        (["--set", "plant.x_dz_mm=99"], "--set"),
        (["--set", "plant.pressure_lag_s=0.01"], "--set plant.pressure_lag_s"),
        (["--set", "plant.a_bar_per_mm2=60"], "--set"),  # k = 4 takes a past 100
        (["--set", "controller.strategy=direct-pid"], "--set controller.strategy"),
        (["--scheduler", "tcp://h:1", "--dask"], "--scheduler"),
    ],
)
def test_bad_usage_exits_2_with_one_line_naming_the_option(
    argv: list[str], option: str, capsys: pytest.CaptureFixture[str], tmp_path: Path,
) -> None:
    assert bbw(["analyze", "robustness", "--out", str(tmp_path / "o"), *argv]) == EXIT_USAGE
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"bbw: error: {option}"), captured.err
    assert captured.out == ""
    assert not (tmp_path / "o").exists()  # checked before anything is written
