"""The autotuner's search, objective, bookkeeping and stability check (bbw.core.analysis.autotune).

The search is driven here by synthetic evaluations (a known bandwidth/overshoot
surface), so that what it finds can be checked exactly and fast; the runs through the
real scenarios are in tests/sessions/test_tune_cli.py.
"""

from __future__ import annotations

import math

import pytest

from bbw.core.analysis.autotune import (
    DEFAULT_SECTOR,
    KNOBS,
    Measurement,
    TuneError,
    TuneTarget,
    corner_check,
    parameter_document,
    stability_check,
    tune,
)
from bbw.core.params import Params, flatten, with_overrides

_STEPS = ("step_0_to_10_bar", "step_10_to_5_bar", "step_5_to_10_bar")


def _measure(bandwidth_hz: float, overshoot_pct: float, current_a: float = 9.0,
             peak_db: float = 0.0) -> Measurement:
    return Measurement(bandwidth_hz, peak_db, dict.fromkeys(_STEPS, overshoot_pct), current_a)


class _Surface:
    """Bandwidth falling as 0.19 / approach time (the kernel's shape, roughly), overshoot
    rising with the correction bandwidth, current = planning current + 0.4 A."""

    def __init__(self, overshoot_floor: float = 0.1) -> None:
        self.calls = 0
        self.floor = overshoot_floor

    def __call__(self, params: Params) -> Measurement:
        self.calls += 1
        c = params.controller
        bw = 0.19 / c.approach_time_s * (1 + 0.3 * c.lead_time_factor)
        return _measure(min(bw, 39.0), self.floor + 0.02 * c.correction_bandwidth_hz,
                        current_a=c.planning_current_a + 0.4)


def test_target_rejects_bad_usage() -> None:
    for bad in (0.0, -1.0, 40.0, 1e3, math.nan, math.inf):
        with pytest.raises(TuneError, match="bandwidth"):
            TuneTarget(bad, 1.0)
    for bad in (-0.1, math.nan):
        with pytest.raises(TuneError, match="overshoot"):
            TuneTarget(15.0, bad)
    for bad in (0.0, -2.0, math.inf):
        with pytest.raises(TuneError, match="current limit"):
            TuneTarget(15.0, 1.0, bad)
    with pytest.raises(TuneError, match="headroom"):
        TuneTarget(15.0, 1.0, headroom=1.5)
    assert TuneTarget(15.0, 0.0).goal_hz == pytest.approx(15.75)


def test_search_lands_near_the_goal_within_the_budget() -> None:
    surface = _Surface()
    result = tune(TuneTarget(15.0, 1.0), surface, max_simulations=60, check_stability=False)
    assert result.met
    assert result.n_simulations <= 60
    assert surface.calls * 2 == result.n_simulations
    bw = result.verified.measurement.bandwidth_hz
    # close to target * (1 + headroom), not the largest bandwidth the knobs reach
    assert 15.0 <= bw <= 16.5
    assert result.verified.measurement.max_overshoot_pct <= 1.0
    for knob in KNOBS["tuned"]:
        assert knob.lo <= result.overrides[knob.name] <= knob.hi
    assert result.overrides["controller.preset"] == "tuned"


def test_small_budget_still_gives_a_verified_answer() -> None:
    surface = _Surface()
    result = tune(TuneTarget(15.0, 1.0), surface, max_simulations=10, check_stability=False)
    assert result.n_simulations <= 10
    assert result.met  # the coarse grid already holds a point above 15 Hz
    with pytest.raises(TuneError, match="max_simulations"):
        tune(TuneTarget(15.0, 1.0), surface, max_simulations=4)


def test_unreachable_target_reports_the_shortfall() -> None:
    surface = _Surface(overshoot_floor=3.0)  # never below 3 %
    result = tune(TuneTarget(15.0, 1.0), surface, max_simulations=30, check_stability=False)
    assert not result.met
    short = result.verified.shortfall(result.target)
    assert short["overshoot_pct"] >= 2.0 - 1e-9
    assert short["bandwidth_hz"] == 0.0  # the bandwidth is met first, then the overshoot
    doc = parameter_document(result)
    assert doc["achieved"]["met"] is False
    assert doc["achieved"]["shortfall"] == short


def test_paper_preset_searches_the_pi_gain_only() -> None:
    seen = []

    def evaluate(params: Params) -> Measurement:
        seen.append(params.controller.pressure_bandwidth_hz)
        return _measure(1.7 * params.controller.pressure_bandwidth_hz, 0.5)

    result = tune(TuneTarget(15.0, 1.0), evaluate, preset="paper", max_simulations=30,
                  check_stability=False)
    assert result.met
    assert set(result.overrides) == {"controller.preset", "controller.pressure_bandwidth_hz"}
    assert 15.0 / 1.7 <= result.overrides["controller.pressure_bandwidth_hz"] <= 16.5 / 1.7
    assert len(set(seen)) > 5


def test_current_limit_clamps_the_controller_and_is_a_requirement() -> None:
    surface = _Surface()
    result = tune(TuneTarget(15.0, 1.0, current_limit_a=5.0), surface, max_simulations=24,
                  check_stability=False)
    assert result.overrides["controller.model.current_limit_a"] == 5.0
    assert result.overrides["controller.planning_current_a"] == pytest.approx(4.5)
    assert result.met
    assert result.verified.measurement.max_abs_current_a <= 5.0
    # a limit the planner cannot stay under: not met, and the excess is reported
    over = tune(TuneTarget(15.0, 1.0, current_limit_a=0.5), surface, max_simulations=12,
                check_stability=False)
    assert not over.met and over.verified.shortfall(over.target)["current_a"] > 0


def test_parameter_set_is_a_valid_override_set() -> None:
    result = tune(TuneTarget(15.0, 1.0), _Surface(), max_simulations=12,
                  base_overrides={"plant.x_dz_mm": "2.2"}, check_stability=False)
    doc = parameter_document(result)
    assert doc["set"]["plant.x_dz_mm"] == 2.2  # typed, not the command line's string
    params = with_overrides(Params(), doc["set"])
    flat = flatten(params)
    for name, value in doc["set"].items():
        assert flat[name] == value
    assert doc["achieved"]["n_simulations"] == result.n_simulations
    with pytest.raises(TuneError, match="controller.preset"):
        tune(TuneTarget(15.0, 1.0), _Surface(), base_overrides={"controller.preset": "paper"})


def test_stability_check_of_the_default_presets() -> None:
    tuned = stability_check(Params(), DEFAULT_SECTOR)
    assert tuned["mode"] == "sampled" and tuned["sector"] == list(DEFAULT_SECTOR)
    assert tuned["certified"] and tuned["margin"] > 0
    lo, hi = tuned["largest_certified_sector"]
    assert lo < DEFAULT_SECTOR[0] and hi > DEFAULT_SECTOR[1]
    assert "correction" in tuned["model"]
    sim = tuned["simulation"]
    assert sim["n_runs"] == 8 and sim["all_bounded"]
    # the paper's 15 Hz PI is not certified over [0.5, 2] in sampled mode
    paper = stability_check(with_overrides(Params(), {"controller.preset": "paper"}))
    assert not paper["certified"] and paper["largest_certified_sector"][1] < 2.0


def test_corner_check_flags_a_loop_that_cannot_settle() -> None:
    # the paper's PI at 40 Hz oscillates on the current limit at every corner
    params = with_overrides(Params(), {"controller.preset": "paper",
                                       "controller.pressure_bandwidth_hz": 40.0})
    check = corner_check(params, (0.8, 1.25))
    assert not check["all_settled"]
