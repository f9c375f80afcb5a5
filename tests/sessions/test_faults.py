"""Fault injection and the fail-safe supervisor (issue 6), on the ``fault-*`` scenarios.

Bounds from the issue: nothing non-finite leaves the controller; the plant's pressure
stays within 2 bar of the highest clean request; the fault is reported within 50 ms of
its start; the braking event after a transient fault tracks within 20 % of the
fault-free run (mean squared error of the plant pressure).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from bbw.core.params import FAULT_KINDS
from bbw.core.supervisor import FAULT_BITS, fault_intervals, fault_label, fault_mask
from bbw.sessions.cli.main import main
from bbw.sessions.fault_report import BOUNDS, fault_table, format_fault_table
from bbw.sessions.runner import run_scenario

# A drift starts at zero: it can only be seen once its offset passes the force-balance
# tolerance (2 bar + 15 % of the pressure + the model's uncertainty in motion), which at
# 100 bar/s during the rise of a hard stop takes 90 ms. Bound it there, not at 50 ms.
DRIFT_DETECTION_BOUND_MS = 100.0


@pytest.fixture(scope="module")
def table() -> list[dict]:
    return fault_table()


def test_every_fault_kind_has_a_row(table: list[dict]) -> None:
    assert [row["kind"] for row in table] == list(FAULT_KINDS[1:])
    assert "| pressure-stuck |" in format_fault_table(table)


@pytest.mark.parametrize("kind", FAULT_KINDS[1:])
def test_fault_is_reported_and_the_controller_stays_safe(table: list[dict], kind: str) -> None:
    row = next(r for r in table if r["kind"] == kind)
    assert row["outputs_finite"], kind
    assert row["max_excess_over_peak_bar"] <= BOUNDS["max_excess_over_peak_bar"], row
    assert row["detection_ms"] is not None, f"{kind} was never reported"
    bound = DRIFT_DETECTION_BOUND_MS if kind == "pressure-drift" else BOUNDS["detection_ms"]
    assert row["detection_ms"] <= bound, row
    assert row["recovery_mse_ratio"] <= BOUNDS["recovery_mse_ratio"], row


@pytest.mark.parametrize(
    ("kind", "what_goes_wrong"),
    [
        ("pressure-stuck", "overshoot"),  # the loop pushes against a frozen low reading
        ("pressure-dropout", "nan"),
        ("lever-glitch", "nan"),
        # the softer map learnt, then the real one stiffens; the tuned preset's caution
        # now starts the next event from the estimates of the last one's start (a
        # knock-off), so the paper's cascade shows it
        ("map-jump", "overshoot"),
    ],
)
def test_without_the_supervisor_the_same_fault_is_unsafe(kind: str, what_goes_wrong: str) -> None:
    """The fault scenarios are hard enough to fail: the bare cascade does."""
    overrides: dict[str, str | bool] = {"supervisor.enabled": False}
    if kind == "map-jump":
        overrides["controller.preset"] = "paper"
    kpis = run_scenario(f"fault-{kind}", overrides=overrides).kpis
    if what_goes_wrong == "nan":
        assert not kpis["outputs_finite"]
    else:
        assert kpis["max_excess_over_peak_bar"] > BOUNDS["max_excess_over_peak_bar"]


@pytest.mark.parametrize("scenario", ["step", "sharp-braking", "knock-off", "adaptation", "lap"])
@pytest.mark.parametrize(
    "spread",
    [{}, {"plant.damping_n_s_per_m": 2100.0}, {"plant.damping_n_s_per_m": 3900.0},
     {"plant.torque_constant_nm_per_a": 0.0168 * 0.9}, {"plant.hysteresis_mm": 0.05}],
    ids=["nominal", "damping-30%", "damping+30%", "torque-10%", "play-0.05mm"],
)
def test_no_false_alarm_on_healthy_plants(scenario: str, spread: dict) -> None:
    """The thresholds sit above what model spreads of the test suite produce."""
    tel = run_scenario(scenario, overrides=spread).telemetry
    assert not tel["fault"].any(), fault_label(int(np.bitwise_or.reduce(tel["fault"].astype(int))))


# U's plant #67 (seed 0): a 1.9 µm encoder on 0.044 mm of play. Its sweep drove the
# force balance's residual to 4.5 bar against a 4.5 bar tolerance (a pressure-sensor
# fault on a healthy plant) until the tolerance budgeted for the encoder's noise.
NOISY_WIDE_PLAY = {
    "plant.position_quantum_mm": 0.001, "plant.pressure_quantum_bar": 0.01,
    "plant.pressure_lag_s": 0.00357, "plant.hysteresis_mm": 0.0438,
    "plant.position_noise_mm": 0.00188, "plant.pressure_noise_bar": 0.0131,
    "plant.a_bar_per_mm2": 1.017, "plant.b_bar_per_mm": 1.953,
    "plant.damping_n_s_per_m": 1932.0, "plant.motor_inertia_kg_m2": 1.498e-05,
    "plant.torque_constant_nm_per_a": 0.01810, "plant.current_limit_a": 9.92,
}


def test_no_false_alarm_from_a_noisy_encoder() -> None:
    """The force balance's acceleration passes the encoder's noise through at w^2: its
    tolerance carries that share, so a healthy noisy plant raises no pressure fault."""
    tel = run_scenario("sweep", overrides=NOISY_WIDE_PLAY).telemetry
    assert not tel["fault"].any(), fault_label(int(np.bitwise_or.reduce(tel["fault"].astype(int))))


def test_a_fault_can_be_injected_into_any_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    status = main(["run", "lap", "--json", "--set", "fault.kind=pressure-dropout",
                   "--set", "fault.start_s=10", "--set", "fault.duration_s=0.5"])
    assert status == 0
    assert "pressure_sensor" in json.dumps(json.loads(capsys.readouterr().out))


def test_bad_fault_parameters_are_rejected_by_name(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "step", "--set", "fault.kind=gremlins"]) == 2
    assert "fault.kind" in capsys.readouterr().err
    assert main(["run", "step", "--set", "fault.duration_s=nan"]) == 2
    assert "fault.duration_s" in capsys.readouterr().err


def test_fault_labels_round_trip_and_intervals() -> None:
    for bit in FAULT_BITS:
        assert fault_mask(fault_label(bit)) == bit
    assert fault_label(0) == "none" and fault_mask("none") == 0
    with pytest.raises(ValueError, match="gremlin"):
        fault_mask("gremlin")
    t = np.arange(10) * 0.005
    mask = np.array([0, 2, 2, 0, 0, 2, 18, 16, 16, 16])
    events = fault_intervals(t, mask)
    assert [(e["fault"], e["t_start_s"], e["t_end_s"], e["active_at_end"]) for e in events] == [
        ("pressure_sensor", 0.005, 0.015, False),
        ("pressure_sensor", 0.025, 0.035, False),
        ("map_change", 0.03, 0.045, True),
    ]


def test_lost_lever_is_held_then_released() -> None:
    """Bad lever samples hold the last good request; after the timeout it ramps down."""
    tel = run_scenario("fault-lever-glitch").telemetry
    t, p_ref = tel["t_s"], tel["p_ref_bar"]
    assert np.isfinite(p_ref).all() and (p_ref >= 0).all() and p_ref.max() <= 12.0 + 1e-9
    # the 160 ms gap at 0.4 s into the fault: held for 100 ms, then 50 bar/s down
    start = 1.73 + 0.4
    held = (t >= start + 0.01) & (t < start + 0.095)
    assert np.ptp(p_ref[held]) == 0.0
    ramp = (t >= start + 0.11) & (t < start + 0.155)
    slope_bar_per_s = np.diff(p_ref[ramp]) / 0.005
    np.testing.assert_allclose(slope_bar_per_s, -50.0, rtol=1e-9)


def test_analyze_faults_reports_the_table_and_flags_the_drift(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The drift misses the 50 ms bound (see DRIFT_DETECTION_BOUND_MS): exit status 1."""
    assert main(["analyze", "faults", "--json"]) == 1
    doc = json.loads(capsys.readouterr().out)
    assert doc["bounds"] == BOUNDS
    failing = [r["kind"] for r in doc["faults"] if not all(r["meets"].values())]
    assert failing == ["pressure-drift"]
