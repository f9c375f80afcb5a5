"""The uncertainty set U and the worst case over it (``bbw analyze robustness
--uncertainty U``): the set, its corners and draws, the figures of a run measured on
signals whose answers are known, the worst-case table, and the command line."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
from scipy import signal

import bbw.sessions.uncertainty as unc
import bbw.sessions.worst_case as wc
from bbw.core.params import Params, with_overrides
from bbw.core.simulation import PRESSURE_RATE_HZ
from bbw.core.supervisor import FAULT_MAP
from bbw.core.telemetry import COLUMN_INDEX, COLUMNS, Telemetry
from bbw.sessions.batch import LapJob
from bbw.sessions.cli.analyze import add_parser
from bbw.sessions.io.telemetry_mcap import read_telemetry_mcap
from bbw.sessions.scenarios import get_scenario

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
DT_S = 1.0 / PRESSURE_RATE_HZ


def bbw(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="bbw")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def _telemetry(p_ref: np.ndarray, p_true: np.ndarray, event: np.ndarray | None = None
               ) -> Telemetry:
    data = np.zeros((len(p_ref), len(COLUMNS)))
    data[:, COLUMN_INDEX["t_s"]] = np.arange(len(p_ref)) * DT_S
    data[:, COLUMN_INDEX["p_ref_bar"]] = p_ref
    data[:, COLUMN_INDEX["p_true_bar"]] = p_true
    data[:, COLUMN_INDEX["p_bar"]] = p_true
    data[:, COLUMN_INDEX["event"]] = -1 if event is None else event
    return Telemetry(data)


# --- the set -------------------------------------------------------------------------------


def test_u_is_the_set_of_the_design_notes() -> None:
    u = unc.UNCERTAINTY_SETS["U"]
    spans = {r.name: (r.spread.lo, r.spread.hi, r.spread.log) for r in u.ranges}
    # docs/design.md §3.1, in the ranges' units (s, mm, bar, factors, A)
    assert spans == {
        "pressure_lag_s": (0.003, 0.010, False), "hysteresis_mm": (0.0, 0.05, False),
        "position_noise_mm": (0.0, 0.002, False), "pressure_noise_bar": (0.0, 0.05, False),
        "a_factor": (0.5, 2.0, True), "b_factor": (0.5, 2.0, True),
        "damping_factor": (0.5, 2.0, True), "inertia_factor": (0.9, 1.1, True),
        "torque_constant_factor": (0.9, 1.1, True), "current_limit_a": (8.0, 10.0, False),
    }
    assert u.fixed == {"plant.position_quantum_mm": 0.001, "plant.pressure_quantum_bar": 0.01}
    # the controller's model is never drawn
    assert all(not t.startswith("controller") for r in u.ranges for t in r.targets)


def test_campaign_plants_are_the_nominal_the_corners_and_seeded_draws() -> None:
    u = unc.UNCERTAINTY_SETS["U"]
    plants = unc.campaign_plants(u, 400, seed=3)
    base = Params().plant
    assert plants[0].kind == "nominal" and plants[0].overrides(u, base) == {}
    corners = [p for p in plants if p.kind == "corner"]
    assert len(corners) == 16  # T_i, play, position noise, map scale: 2^4
    ends = {(c.values["pressure_lag_s"], c.values["hysteresis_mm"],
             c.values["position_noise_mm"], c.values["a_factor"]) for c in corners}
    assert len(ends) == 16
    for c in corners:
        assert c.values["a_factor"] == c.values["b_factor"], "the map scales as one"
        assert c.values["damping_factor"] == 1.0 and c.values["current_limit_a"] == 10.0
        assert c.overrides(u, base)["plant.position_quantum_mm"] == 0.001
    drawn = [p for p in plants if p.kind == "random"]
    assert len(drawn) == 400 and [p.index for p in plants] == list(range(len(plants)))
    for r in u.ranges:
        v = np.array([p.values[r.name] for p in drawn])
        assert np.all((v >= r.spread.lo) & (v <= r.spread.hi))
    # log-uniform factors: the median of log(a_factor) over 0.5-2 is 0; 400 draws put the
    # sample median within 3 standard errors (1.25 sqrt(pi/2) ln(4)/sqrt(12 n) ~ 0.03)
    assert abs(np.median(np.log([p.values["a_factor"] for p in drawn]))) < 0.1
    # seeded, and the first draws do not depend on how many follow
    again = unc.campaign_plants(u, 10, seed=3)
    assert again == plants[: len(again)]
    assert unc.campaign_plants(u, 10, seed=4)[-1] != again[-1]
    with pytest.raises(ValueError, match="non-negative"):
        unc.campaign_plants(u, -1, seed=0)


def test_factors_scale_the_base_tree_and_values_set_it() -> None:
    u = unc.UNCERTAINTY_SETS["U"]
    base = with_overrides(Params(), {"plant.a_bar_per_mm2": 3.0}).plant
    plant = unc.CampaignPlant(1, "random", {"a_factor": 0.5, "pressure_lag_s": 0.008}, {})
    assert plant.overrides(u, base) == {"plant.a_bar_per_mm2": 1.5, "plant.pressure_lag_s": 0.008}


def test_set_range_changes_a_range_and_rejects_what_is_not_one() -> None:
    u = unc.with_ranges(unc.UNCERTAINTY_SETS["U"], {"pressure_lag_s": (0.002, 0.012)})
    assert (u.range("pressure_lag_s").spread.lo, u.range("pressure_lag_s").spread.hi) == (
        0.002, 0.012)
    assert unc.UNCERTAINTY_SETS["U"].range("pressure_lag_s").spread.hi == 0.010, "a copy"
    with pytest.raises(KeyError, match="not a range of the set U"):
        unc.with_ranges(u, {"lag": (1.0, 2.0)})
    with pytest.raises(ValueError, match="positive"):
        unc.with_ranges(u, {"a_factor": (0.0, 2.0)})
    assert unc.parse_range("a_factor=0.25:4") == ("a_factor", 0.25, 4.0)
    for bad in ("a_factor", "a_factor=1", "a_factor=x:2", "a_factor=3:2", "=1:2",
                "a_factor=nan:2"):
        with pytest.raises(ValueError):
            unc.parse_range(bad)


# --- figures of a run ------------------------------------------------------------------------


def _second_order(t: np.ndarray, t0: float, p0: float, p1: float, zeta: float, f_hz: float
                  ) -> np.ndarray:
    wn = 2 * math.pi * f_hz
    tau = np.maximum(t - t0, 0.0)
    unit = 1 - np.exp(-zeta * wn * tau) / math.sqrt(1 - zeta**2) * np.sin(
        wn * math.sqrt(1 - zeta**2) * tau + math.acos(zeta))
    return p0 + (p1 - p0) * unit


def test_step_figures_of_known_second_order_responses() -> None:
    """The step scenario's reference; the 'plant' answers each rising step with a known
    second-order response: overshoot exp(-pi zeta / sqrt(1 - zeta^2)), the 10-90 % rise
    from the same formula on a 0.01 ms grid, 0.5 bar from rest where it crosses."""
    params, inputs = get_scenario("step").build(Params())
    p_ref = inputs.p_ref_bar
    t = np.arange(len(p_ref)) * DT_S
    steps = wc.reference_steps(t, p_ref)
    assert [(round(a, 3), p0, p1) for a, _, p0, p1 in steps] == [
        (0.2, 0.0, 10.0), (1.2, 10.0, 5.0), (2.2, 5.0, 10.0)]
    zeta, f_hz = 0.5, 12.0
    p = np.where(t < 0.2, 0.0, _second_order(t, 0.2, 0.0, 10.0, zeta, f_hz))
    p = np.where(t < 1.2, p, 5.0)
    p = np.where(t < 2.2, p, _second_order(t, 2.2, 5.0, 10.0, zeta, f_hz))
    figures = wc.step_figures(_telemetry(p_ref, p), params)
    expected_os = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))  # 16.3 %
    # the 5 ms samples miss the true peak by ~(w_d dt)^2 / 2 of the excursion: 0.5 %-points
    assert figures["overshoot_5_10_pct"] == pytest.approx(expected_os, abs=0.5)
    assert figures["first_contact_overshoot_pct"] == pytest.approx(expected_os, abs=0.5)
    fine = np.arange(0.0, 0.2, 1e-5)
    unit = _second_order(fine, 0.0, 0.0, 1.0, zeta, f_hz)
    slope, curve = np.gradient(unit, fine), np.gradient(np.gradient(unit, fine), fine)

    def crossing(level: float) -> tuple[float, float]:
        """Where the response crosses ``level`` (ms), and the error bound of a linear
        interpolation between 5 ms samples there, dt^2 |y''| / (8 |y'|) (ms)."""
        k = int(np.argmax(unit >= level))
        return 1e3 * fine[k], 1e3 * DT_S**2 * abs(curve[k]) / (8 * slope[k])

    (t10, e10), (t90, e90), (t05, e05) = crossing(0.1), crossing(0.9), crossing(0.05)
    assert figures["rise_5_10_ms"] == pytest.approx(t90 - t10, abs=e10 + e90 + 0.01)
    assert figures["reach_0_5_bar_ms"] == pytest.approx(t05, abs=e05 + 0.01)
    rise_ms = t90 - t10
    # the nominal plant's own limits and the ratios to them
    assert figures["optimal_rise_ms"] == pytest.approx(17.0, abs=0.5)
    assert figures["rise_ratio"] == figures["rise_5_10_ms"] / figures["optimal_rise_ms"]
    assert figures["reach_ratio"] == figures["reach_0_5_bar_ms"] / figures["optimal_reach_ms"]
    assert figures["rise_ratio"] == pytest.approx(rise_ms / figures["optimal_rise_ms"], rel=0.03)


def test_knock_off_figures_are_each_events_excess_over_its_peak() -> None:
    ramp = np.concatenate([np.linspace(0.0, 10.0, 30), np.full(60, 10.0), np.linspace(10, 0, 30)])
    gap = np.zeros(40)
    p_ref = np.concatenate([gap, ramp, gap, ramp, gap, ramp, gap])
    event = np.concatenate([np.full(40, -1), np.full(120, 0), np.full(40, -1), np.full(120, 1),
                            np.full(40, -1), np.full(120, 2), np.full(40, -1)])
    p = p_ref.copy()
    p[event == 0] *= 0.99  # never above: no overshoot
    p[np.flatnonzero(event == 1)[50]] = 10.3  # 3 % over the knock-off event's peak
    p[np.flatnonzero(event == 2)[50]] = 10.8  # 8 % over the next one's
    f = wc.knock_off_figures(_telemetry(p_ref, p, event), Params())
    assert f["knock_off_first_overshoot_pct"] == 0.0
    assert f["later_overshoot_pct"] == pytest.approx(8.0, rel=1e-9)
    assert f["knock_off_excess_pct"] == pytest.approx(8.0, rel=1e-9)


def _sweep_through(b: np.ndarray, a: np.ndarray, noise_bar: float = 0.0) -> dict[str, float]:
    params, inputs = get_scenario("sweep").build(Params())
    p_ref = inputs.p_ref_bar
    p = signal.lfilter(b, a, p_ref - p_ref[0]) + p_ref[0]
    p += noise_bar * np.random.default_rng(0).standard_normal(p.size)
    return wc.sweep_figures(_telemetry(p_ref, p), params)


def test_sweep_figures_are_gated_by_the_coherence() -> None:
    wn = 2 * math.pi * 22.0
    b, a = signal.bilinear([wn**2], [1, 2 * 0.6 * wn, wn**2], fs=PRESSURE_RATE_HZ)
    clean = _sweep_through(b, a)
    f = np.linspace(1.0, 40.0, 3901)
    _, h = signal.freqz(b, a, worN=f, fs=PRESSURE_RATE_HZ)
    mag = 20 * np.log10(np.abs(h))
    # the sweep's lines are 0.5 Hz apart: the -3 dB point within 1 %
    assert clean["bandwidth_hz"] == pytest.approx(f[np.argmax(mag <= -3.0)], rel=0.01)
    assert clean["no_coherent_bandwidth"] == 0.0 and clean["coherent_to_hz"] == 40.0
    # 0.5 bar of noise on a 0.5 bar multisine: no coherent bandwidth, not a number
    drowned = _sweep_through(b, a, noise_bar=0.5)
    assert drowned["no_coherent_bandwidth"] == 1.0 and math.isnan(drowned["bandwidth_hz"])
    # a loop wider than the band counts as the band's top (a lower bound)
    wide = 2 * math.pi * 90.0
    bw, aw = signal.bilinear([wide**2], [1, 2 * 0.7 * wide, wide**2], fs=PRESSURE_RATE_HZ)
    assert _sweep_through(bw, aw)["bandwidth_hz"] == 40.0


def test_run_figures_measure_a_scenario_run_as_the_campaign_does() -> None:
    # ideal sensors: the reading is the plant's pressure, so the campaign's figure (on
    # p_true_bar) is the scenario's coherence-gated KPI (on p_bar) exactly
    from bbw.sessions.runner import run_scenario

    kpis = run_scenario("sweep").kpis
    figures = wc.run_figures("sweep")
    assert kpis["coherence"] == "measured"
    assert figures["bandwidth_hz"] == kpis["coherent_bandwidth_hz"] > 20.0
    assert figures["peak_db"] == kpis["coherent_peak_db"]


# --- the table -----------------------------------------------------------------------------


def test_a_knock_off_flagged_as_a_map_change_is_a_detection_not_a_fault() -> None:
    """U's #172 (seed 0; a x1.76, b x0.51) flags the knock-off's dilated map as a map
    change: the worker keeps it out of the fault mask and marks the detection, which the
    campaign lists apart; the same flag on an unchanged map stays a fault."""
    plant = unc.campaign_plants(unc.U, 300, 0)[172]
    grid = dict(plant.overrides(unc.U, Params().plant))
    doc = wc.worst_case_task(LapJob(scenario="knock-off", overrides={}, grid_point=grid)
                             ).result_json["worst_case"]
    assert doc["faults_detected"] == 0 and doc["map_change_detected"] is True
    records = [(172, doc), (3, {**doc, "map_change_detected": False,
                                "faults_detected": FAULT_MAP})]
    assert wc.map_change_plants(records) == [172]
    assert wc.fault_plants({k: int(d["faults_detected"]) for k, d in records}) == {
        "map_change": [3]}


def test_worst_rows_pick_the_worst_plant_and_count_the_misses() -> None:
    figures = {
        0: {"rise_5_10_ms": 21.0, "bandwidth_hz": 30.0, "peak_db": 0.5},
        1: {"rise_5_10_ms": 45.0, "bandwidth_hz": 14.0, "peak_db": 1.0},
        2: {"rise_5_10_ms": math.nan, "bandwidth_hz": 9.0, "peak_db": 7.0},
        3: {"rise_5_10_ms": 30.0, "bandwidth_hz": math.nan, "peak_db": math.nan},
    }
    play = {0: 0.01, 1: 0.02, 2: 0.05, 3: 0.0}
    rows = {(r.figure.key, r.figure.play): r for r in wc.worst_rows(figures, play)}
    rise = rows[("rise_5_10_ms", "all")]
    # a plant that never reached 90 % is the worst, and misses
    assert rise.plant == 2 and math.isnan(rise.value) and rise.missed == 2 and rise.plants == 4
    assert rise.nominal == 21.0 and rise.best == 21.0 and not rise.met
    tight = rows[("bandwidth_hz", "tight")]  # plants 0, 1, 3 (play <= 0.02 mm)
    assert tight.plants == 3 and tight.plant == 3 and tight.missed == 2
    wide = rows[("bandwidth_hz", "wide")]
    assert wide.plants == 1 and wide.plant == 2 and not wide.nominal_applies
    peak = rows[("peak_db", "wide")]
    assert peak.value == 7.0 and peak.missed == 1
    table = wc.markdown_table(list(rows.values()), lambda k: f"#{k}")
    assert "no coherent bandwidth" in table and "**no**" in table
    assert table.count("\n") == len(rows) + 1


# --- the command line ------------------------------------------------------------------------


@pytest.mark.parametrize(("argv", "phrase"), [
    (["--uncertainty", "U", "--set-range", "lag=1:2"], "not a range of the set U"),
    (["--uncertainty", "U", "--set-range", "a_factor=2"], "NAME=LO:HI"),
    (["--uncertainty", "U", "--set", "plant.hysteresis_mm=0.02"], "the set U draws it"),
    (["--uncertainty", "U", "--scenario", "step"], "runs step, sweep, knock-off"),
    (["--uncertainty", "U", "--set-range", "current_limit_a=8:80"],
     "of the set has plant.current_limit_a"),
    (["--markdown"], "only with --uncertainty"),
    (["--plot", "campaign.png"], "only with --uncertainty"),
    (["--uncertainty", "U", "--plot", "campaign.svg"], "the plot is a PNG file"),
    (["--uncertainty", "U", "--plot", "no/such/folder/campaign.png"], "does not exist"),
    (["--set-range", "a_factor=1:2"], "not a spread of the campaign"),
])
def test_bad_usage_is_one_line_and_exit_2(argv: list[str], phrase: str, capsys) -> None:
    assert bbw(["analyze", "robustness", *argv]) == EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and phrase in err[0]


@pytest.mark.slow
def test_the_campaign_over_u_reports_the_nominal_plant_and_the_corners(capsys, tmp_path
                                                                       ) -> None:
    """Nominal and 16 corners (51 runs on 2 workers, ~10 s quiet): the nominal column
    is the README's figures of the tuned preset; the worst case is far worse, and the
    worst plant of every figure is saved as a session."""
    plot = tmp_path / "campaign.png"
    status = bbw(["analyze", "robustness", "--uncertainty", "U", "--plants", "0",
                  "--workers", "2", "--out", str(tmp_path), "--plot", str(plot), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for f in doc["figures"]:
        plant, session = f["plant"], f["session"]
        assert session is not None and session.endswith(f"__plant{plant:04d}.mcap")
        assert read_telemetry_mcap(session).session["scenario"] in wc.SCENARIOS
    assert status in (EXIT_OK, EXIT_FAILED) and doc["plants"] == 17 and not doc["failures"]
    assert isinstance(doc["map_changes_detected_on_plants"], list)
    assert status == (EXIT_OK if doc["targets_met"] else EXIT_FAILED)
    rows = {(f["key"], f["label"]): f for f in doc["figures"]}
    by_key = {k: f for (k, _), f in rows.items()}
    assert by_key["rise_5_10_ms"]["nominal"] == pytest.approx(20.9, abs=0.5)
    assert by_key["optimal_rise_ms"]["nominal"] == pytest.approx(16.8, abs=0.3)
    assert by_key["rise_5_10_ms"]["worst"] is None or by_key["rise_5_10_ms"]["worst"] > 20.9
