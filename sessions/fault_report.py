"""The fault table: every ``fault-*`` scenario against its fault-free twin.

For each injectable fault (:data:`bbw.core.params.FAULT_KINDS`) :func:`fault_table` runs the
``fault-<kind>`` scenario and the same scenario with the fault lasting 0 s, and reports
what the reliability issue asks of the supervisor:

* ``outputs_finite``: no NaN or infinity in the controller's outputs and estimates;
* ``max_excess_over_peak_bar``: the plant's highest pressure minus the highest clean
  lever request (bound: 2 bar);
* ``detection_ms``: from the fault's start to the first tick reporting its fault bit
  (bound: 50 ms);
* ``recovery_mse_ratio``: mean squared error of the plant pressure in the first braking
  event after the fault cleared, over the fault-free run's (bound: 1.2).
"""

from __future__ import annotations

from typing import Any

from bbw.core.params import FAULT_KINDS
from bbw.core.supervisor import fault_mask, fault_names
from bbw.sessions.runner import run_scenario
from bbw.sessions.scenarios import FAULT_EVENT, RECOVERY_EVENT

__all__ = ["BOUNDS", "fault_table", "format_fault_table"]

#: The issue's bounds on the figures of each row.
BOUNDS: dict[str, float] = {
    "max_excess_over_peak_bar": 2.0,
    "detection_ms": 50.0,
    "recovery_mse_ratio": 1.2,
}


def fault_table(overrides: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """One row per fault kind (see the module docstring), with ``meets`` per bound.

    Parameters
    ----------
    overrides : dict, optional
        Dotted-name parameter overrides applied to every run (``--set``).

    Returns
    -------
    list of dict
        ``kind``, ``scenario``, ``faults_reported``, ``outputs_finite``,
        ``detection_ms`` (None if never detected), ``max_excess_over_peak_bar``,
        ``fault_event_mse_bar2``, ``recovery_mse_bar2``, ``fault_free_recovery_mse_bar2``,
        ``recovery_mse_ratio`` and ``meets`` (bound name -> bool).
    """
    overrides = dict(overrides or {})
    rows = []
    for kind in FAULT_KINDS[1:]:
        scenario = f"fault-{kind}"
        faulty = run_scenario(scenario, overrides=overrides).kpis
        clean = run_scenario(scenario, overrides={**overrides, "fault.duration_s": 0.0}).kpis
        mse, mse_clean = faulty["event_true_mse_bar2"], clean["event_true_mse_bar2"]
        ratio = mse[RECOVERY_EVENT] / mse_clean[RECOVERY_EVENT]
        row = {
            "kind": kind,
            "scenario": scenario,
            "faults_reported": fault_names(fault_mask(faulty["faults"])),
            "outputs_finite": faulty["outputs_finite"],
            "detection_ms": faulty["detection_ms"],
            "max_excess_over_peak_bar": faulty["max_excess_over_peak_bar"],
            "fault_event_mse_bar2": mse[FAULT_EVENT],
            "recovery_mse_bar2": mse[RECOVERY_EVENT],
            "fault_free_recovery_mse_bar2": mse_clean[RECOVERY_EVENT],
            "recovery_mse_ratio": ratio,
        }
        detection = row["detection_ms"]
        row["meets"] = {
            "outputs_finite": bool(row["outputs_finite"]),
            "max_excess_over_peak_bar": row["max_excess_over_peak_bar"]
            <= BOUNDS["max_excess_over_peak_bar"],
            "detection_ms": detection is not None and detection <= BOUNDS["detection_ms"],
            "recovery_mse_ratio": ratio <= BOUNDS["recovery_mse_ratio"],
        }
        rows.append(row)
    return rows


def format_fault_table(rows: list[dict[str, Any]]) -> str:
    """The rows as a Markdown table with units (the README's)."""
    lines = [
        "| fault | reported | finite | detected after | max p over peak request "
        "| MSE in the fault's event | MSE next event / fault-free |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        detection = "never" if r["detection_ms"] is None else f"{r['detection_ms']:.0f} ms"
        lines.append(
            f"| {r['kind']} | {', '.join(r['faults_reported']) or '-'} "
            f"| {'yes' if r['outputs_finite'] else 'NO'} | {detection} "
            f"| {r['max_excess_over_peak_bar']:+.2f} bar | {r['fault_event_mse_bar2']:.2f} bar² "
            f"| {r['recovery_mse_ratio']:.2f} |"
        )
    return "\n".join(lines)
