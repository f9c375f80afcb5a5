"""The scenario figures the tuned controller must reach (issue: core), with tolerances.

The limits are the racing specification; the physical floor they sit above is the
open-loop time-optimal response of this plant at 10 A (about 17 ms 10-90 % on 5->10 bar
and 43 ms to 0.5 bar from rest, docs/design.md §3).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bbw.core.analysis.time_optimal import time_optimal_step
from bbw.core.params import Params, with_overrides
from bbw.sessions.runner import run_scenario

NOMINAL_INERTIA = 1.37e-5
NOMINAL_TORQUE = 0.0168

CORNERS = {
    "nominal": {},
    "damping+30%": {"plant.damping_n_s_per_m": 3900.0},
    "damping-30%": {"plant.damping_n_s_per_m": 2100.0},
    "mass+10%": {"plant.motor_inertia_kg_m2": NOMINAL_INERTIA * 1.1},
    "mass-10%": {"plant.motor_inertia_kg_m2": NOMINAL_INERTIA * 0.9},
    "force+10%": {"plant.torque_constant_nm_per_a": NOMINAL_TORQUE * 1.1},
    "force-10%": {"plant.torque_constant_nm_per_a": NOMINAL_TORQUE * 0.9},
}


@pytest.mark.parametrize("corner", list(CORNERS))
def test_step_targets_hold_with_model_mismatch(corner: str) -> None:
    kpis = run_scenario("step", CORNERS[corner]).kpis
    up = kpis["step_5_to_10_bar"]
    # the racing figure on the nominal plant; off it, issue 11's: within 1.4x the plant's
    # own time-optimal rise (bang-bang at the drive's limit)
    plant = with_overrides(Params(), CORNERS[corner])
    bound_ms = 22.0 if corner == "nominal" else 1.4 * time_optimal_step(plant, 5.0, 10.0).rise_ms
    assert up["rise_ms"] <= bound_ms, (up, bound_ms)
    assert up["overshoot_pct"] <= 2.0, up
    # "within +-2 % of 10 bar from 60 ms after the step on"
    assert up["settling_ms"] <= 60.0, up
    first = kpis["step_0_to_10_bar"]
    assert first["reach_0_5_bar_ms"] <= 50.0, first
    # above the plant's own floor: faster would mean the metric or the plant is wrong
    assert first["reach_0_5_bar_ms"] >= 40.0, first
    assert first["overshoot_pct"] <= 2.0, first


def test_sweep_bandwidth_peak_and_estimator_sanity() -> None:
    kpis = run_scenario("sweep").kpis
    assert kpis["bandwidth_hz"] >= 20.0 or math.isnan(kpis["bandwidth_hz"]), kpis
    assert not math.isnan(kpis["bandwidth_hz"]), "the response must roll off inside 1-40 Hz"
    assert kpis["peak_db"] <= 1.0, kpis
    assert abs(kpis["a_drift_pct"]) <= 15.0, kpis
    assert abs(kpis["b_drift_pct"]) <= 15.0, kpis


def test_adaptation_converges_and_lowers_mse() -> None:
    adaptive = run_scenario("adaptation")
    est = adaptive.kpis["estimates_at_event_end"]
    # "within 5 % by the end of event 2": the second event, index 1
    assert abs(est[1]["a_err_pct"]) <= 5.0, est[1]
    assert abs(est[1]["b_err_pct"]) <= 5.0, est[1]
    mse = [e.mse_bar2 for e in adaptive.events]
    assert len(mse) >= 5
    assert all(m <= mse[0] for m in mse[1:]), mse
    frozen = run_scenario("adaptation", {"estimator.enabled": False})
    # from the second event on (the first is planned cautiously against a stiffer map by
    # design): the correction PI absorbs much of the map error, so adaptation buys ~30 %
    adaptive_mse = sum(mse[1:]) / len(mse[1:])
    frozen_mse = [e.mse_bar2 for e in frozen.events][1:]
    assert sum(frozen_mse) / len(frozen_mse) > adaptive_mse * 1.2, (frozen_mse, mse)


def test_knock_off_is_tracked_without_dangerous_overshoot() -> None:
    result = run_scenario("knock-off")
    # the knock-off event tracked about as well as the nominal event before it (against
    # the one after, the ratio grows as that event gets better: 0.19 bar^2 now, was 0.37)
    before, knock_off, _ = (e.mse_bar2 for e in result.events)
    assert knock_off <= 2.0 * before, (knock_off, before)
    # issue 11: no event more than 5 % over its peak reference
    assert all(e.overshoot_pct <= 5.0 for e in result.events), result.events


def test_ramp_shows_the_quasi_static_map_and_its_play() -> None:
    result = run_scenario("ramp")
    assert 40.0 <= result.kpis["p_at_max_current_bar"] <= 50.0
    # the up and down branches are apart by the full play, 2 x 0.01 mm (+-30 %: the
    # pressure lag adds a little on a 60 s ramp, the sampling a little noise)
    assert 0.014 <= result.kpis["branch_gap_mm"] <= 0.026, result.kpis


def test_paper_preset_runs_and_reports_its_own_numbers() -> None:
    paper = run_scenario("step", {"controller.preset": "paper"}).kpis
    tuned = run_scenario("step").kpis
    for key in ("step_0_to_10_bar", "step_5_to_10_bar"):
        assert np.isfinite(paper[key]["rise_ms"])
    # the literal design is slower on large steps: the current saturates
    assert paper["step_5_to_10_bar"]["rise_ms"] > tuned["step_5_to_10_bar"]["rise_ms"]


@pytest.mark.parametrize("name", ["sharp-braking", "fine-modulation", "lap"])
def test_braking_scenarios_track_without_overshoot(name: str) -> None:
    result = run_scenario(name)
    assert result.kpis["braking_events"] >= 1
    assert result.kpis["max_overshoot_pct"] <= 2.0, result.kpis
    assert np.all(np.isfinite(result.telemetry.data))
    # the piston retracts behind the reservoir between events (fluid compensation)
    rest = result.telemetry.event_index < 0
    assert result.telemetry["x_mm"][rest][-1] < 2.0
