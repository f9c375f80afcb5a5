"""The pressure-loop tuner on the simulation kernel: what ``bbw tune`` and Fig. 13 run.

:func:`bbw.core.analysis.autotune.tune` searches the knobs; this module gives it its
evaluation, :func:`measure`: the ``sweep`` bandwidth and the overshoot of every step of
``step``, simulated by the kernel (the sampled-data loop as it runs).
"""

from __future__ import annotations

from typing import Any

from bbw.core.analysis.autotune import DEFAULT_SECTOR, Measurement, TuneResult, TuneTarget, tune
from bbw.core.params import Params
from bbw.sessions.runner import ChunkedRun, SessionResult
from bbw.sessions.scenarios import get_scenario

__all__ = ["STEP_KEYS", "measure", "run_tune"]

#: The step KPIs of the ``step`` scenario whose overshoot must stay within the maximum.
STEP_KEYS = ("step_0_to_10_bar", "step_10_to_5_bar", "step_5_to_10_bar")


def _run(name: str, params: Params) -> SessionResult:
    params, inputs = get_scenario(name).build(params)
    run = ChunkedRun(name, params, inputs)
    run.step(len(inputs))
    return run.finish()


def measure(params: Params) -> Measurement:
    """The ``step`` and ``sweep`` runs of ``params``: what the tuner judges."""
    step, sweep = _run("step", params), _run("sweep", params)
    return Measurement(
        bandwidth_hz=float(sweep.kpis["bandwidth_hz"]),
        peak_db=float(sweep.kpis["peak_db"]),
        overshoot_pct={k: float(step.kpis[k]["overshoot_pct"]) for k in STEP_KEYS},
        max_abs_current_a=max(float(step.kpis["max_abs_current_a"]),
                              float(sweep.kpis["max_abs_current_a"])),
        rise_ms={k: float(step.kpis[k]["rise_ms"]) for k in STEP_KEYS},
    )


def run_tune(
    target: TuneTarget, *, preset: str = "tuned", overrides: dict[str, Any] | None = None,
    max_simulations: int = 60, sector: tuple[float, float] = DEFAULT_SECTOR,
    progress: Any = None,
) -> TuneResult:
    """:func:`bbw.core.analysis.autotune.tune` with :func:`measure` as the evaluation."""
    return tune(target, measure, preset=preset, base_overrides=overrides,
                max_simulations=max_simulations, sector=sector, progress=progress)
