"""The parameter tree: plant, controller (with its own model of the plant), estimator,
scenario.

Every leaf carries its unit in its name and its bounds in the field metadata. The tree
is immutable; :func:`with_overrides` returns a new tree from dotted names such as
``{"plant.x_dz_mm": 2.2}`` and rejects unknown names, wrong types, NaN and values out
of bounds with a :class:`~bbw.core.errors.ParameterError` that names the parameter, the
value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from bbw.core.errors import ParameterError
from bbw.core.fault_injection import FAULT_KIND_NAMES
from bbw.core.strategies import STRATEGY_NAMES

__all__ = [
    "ControllerParams",
    "FAULT_KINDS",
    "EstimatorParams",
    "FaultParams",
    "Params",
    "PlantParams",
    "ScenarioParams",
    "SupervisorParams",
    "describe",
    "flatten",
    "with_overrides",
]


def _num(default: float, lo: float, hi: float, unit: str, doc: str) -> Any:
    """A numeric leaf with closed bounds ``[lo, hi]``."""
    return field(default=default, metadata={"lo": lo, "hi": hi, "unit": unit, "doc": doc})


def _choice(default: str, choices: tuple[str, ...], doc: str) -> Any:
    return field(default=default, metadata={"choices": choices, "doc": doc})


def _flag(default: bool, doc: str) -> Any:
    return field(default=default, metadata={"doc": doc})


@dataclass(frozen=True)
class PlantParams:
    """Physical parameters of the actuator (Table II of the paper, docs/design.md §3).

    The equivalent mass and force per ampere are derived, never stored:
    ``M_eq = M_pist + J_mot / K**2`` and ``Q_eq = K_T / K``.
    """

    piston_mass_kg: float = _num(1e-3, 0.0, 1.0, "kg", "master-cylinder piston mass")
    motor_inertia_kg_m2: float = _num(1.37e-5, 1e-7, 1e-3, "kg m^2", "motor rotor inertia")
    transmission_m_per_rad: float = _num(
        0.3036e-3, 1e-5, 1e-2, "m/rad", "screw transmission ratio K"
    )
    torque_constant_nm_per_a: float = _num(0.0168, 1e-4, 1.0, "N m/A", "motor torque constant")
    master_cylinder_area_m2: float = _num(1.13e-4, 1e-6, 1e-2, "m^2", "master-cylinder area")
    spring_n_per_m: float = _num(3000.0, 0.0, 1e6, "N/m", "return spring stiffness")
    damping_n_s_per_m: float = _num(3000.0, 0.0, 1e6, "N s/m", "viscous damping K_damp")
    x_dz_mm: float = _num(2.0, 0.0, 10.0, "mm", "dead-zone length (reservoir holes)")
    a_bar_per_mm2: float = _num(2.0, 0.01, 100.0, "bar/mm^2", "map curvature a, eq. (11)")
    b_bar_per_mm: float = _num(2.0, 0.01, 100.0, "bar/mm", "map slope b at x_dz, eq. (11)")
    pressure_lag_s: float = _num(0.005, 1e-4, 0.1, "s", "first-order hydraulic lag T_i")
    current_limit_a: float = _num(10.0, 0.5, 50.0, "A", "motor current saturation")
    current_bandwidth_hz: float = _num(100.0, 10.0, 2000.0, "Hz", "current-loop bandwidth")
    hysteresis_mm: float = _num(0.01, 0.0, 1.0, "mm", "play (half-width) of the map")
    stroke_mm: float = _num(12.0, 1.0, 50.0, "mm", "piston travel to the front end stop")
    pressure_noise_bar: float = _num(0.0, 0.0, 5.0, "bar", "pressure sensor noise (std)")
    position_noise_mm: float = _num(0.0, 0.0, 1.0, "mm", "position sensor noise (std)")
    pressure_quantum_bar: float = _num(0.0, 0.0, 1.0, "bar", "pressure sensor resolution")
    position_quantum_mm: float = _num(0.0, 0.0, 0.1, "mm", "position sensor resolution")

    @property
    def equivalent_mass_kg(self) -> float:
        """``M_eq = M_pist + J_mot / K**2``, the mass seen at the piston."""
        return self.piston_mass_kg + self.motor_inertia_kg_m2 / self.transmission_m_per_rad**2

    @property
    def force_per_amp_n_per_a(self) -> float:
        """``Q_eq = K_T / K``, the piston force per ampere of motor current."""
        return self.torque_constant_nm_per_a / self.transmission_m_per_rad


@dataclass(frozen=True)
class ControllerParams:
    """The cascade controller and its model of the plant.

    ``preset="paper"`` is the literal design of the paper (position PID, PI with its zero
    on the pressure pole, ``k_p = 2*pi*pressure_bandwidth_hz``, feed-forward
    ``x_ff = x_dz``); ``preset="tuned"`` adds the trajectory planner, the current
    feed-forward and the model-following pressure correction (see ``core.pressure_loop``).

    ``strategy`` selects the architecture: the paper's ``adaptive-cascade`` or one of the
    baselines it argues against, ``direct-pid`` (ref. [19]), ``hybrid`` (refs. [18],
    [19]) and ``no-retract`` (ref. [17]); see :mod:`bbw.core.baselines`. The ``direct_pid_*``,
    ``hybrid_*`` and ``no_retract_*`` leaves only act under their strategy.
    """

    preset: str = _choice("tuned", ("tuned", "paper"), "controller design")
    strategy: str = _choice(
        "adaptive-cascade",
        STRATEGY_NAMES,
        "control architecture (the paper's, or a baseline it argues against)",
    )
    model: PlantParams = field(default_factory=PlantParams)
    position_crossover_hz: float = _num(30.0, 5.0, 100.0, "Hz", "position-loop crossover")
    pressure_bandwidth_hz: float = _num(15.0, 1.0, 60.0, "Hz", "pressure-loop bandwidth")
    correction_bandwidth_hz: float = _num(
        8.0, 0.5, 40.0, "Hz", "tuned: bandwidth of the model-error correction"
    )
    cautious_correction_bandwidth_hz: float = _num(
        5.0, 0.5, 40.0, "Hz",
        "tuned: that bandwidth at zero confidence, rising to the above as the estimator gains it",
    )
    planning_current_a: float = _num(
        9.0, 0.5, 50.0, "A", "tuned: current the trajectory planner may use"
    )
    approach_time_s: float = _num(
        0.003, 0.001, 0.1, "s", "tuned: time constant of the planner's final approach"
    )
    lead_time_factor: float = _num(
        0.12, 0.0, 2.0, "1", "tuned: lead on the request, in units of the model's T_i"
    )
    lead_filter_s: float = _num(0.0025, 0.0005, 0.05, "s", "tuned: filter of that lead")
    lead_max_bar: float = _num(1.0, 0.0, 10.0, "bar", "tuned: bound of that lead")
    play_compensation_rate: float = _num(
        1.5, 0.0, 20.0, "1", "tuned: play inverse speed, times the plan's (0 = off)"
    )
    lag_estimation: bool = _flag(True, "tuned: estimate the hydraulic lag T_i on line")
    play_estimation: bool = _flag(True, "tuned: estimate the play on line")
    caution_stiffness: float = _num(
        2.0, 1.0, 8.0, "1",
        "tuned: map the first contact is planned against, times the estimate (1 = off)",
    )
    confidence_rate: float = _num(
        0.1, 0.001, 1.0, "1", "tuned: that caution relaxes by this fraction per estimator update"
    )
    caution_softening: float = _num(
        1.0, 0.01, 1.0, "1", "tuned: an estimate this much softer after an event restores it"
    )
    p_on_bar: float = _num(0.05, 0.0, 5.0, "bar", "lever request that enters OPERATIVE ZONE")
    direct_pid_bandwidth_hz: float = _num(
        15.0, 1.0, 25.0, "Hz", "direct-pid: closed-loop bandwidth the PID is designed for"
    )
    direct_pid_working_point_bar: float = _num(
        6.0, 0.5, 30.0, "bar", "direct-pid: pressure where eq. (7) is linearised for the design"
    )
    hybrid_switch_fraction: float = _num(
        0.3, 0.0, 1.0, "1", "hybrid: pressure control once p exceeds this fraction of p_ref"
    )
    hybrid_switch_min_bar: float = _num(
        0.5, 0.0, 20.0, "bar", "hybrid: the switch also needs p above this"
    )
    hybrid_release_bar: float = _num(
        1.0, 0.0, 20.0, "bar", "hybrid: back to position control once p_ref falls below"
    )
    no_retract_preload_bar: float = _num(
        0.3, 0.0, 5.0, "bar", "no-retract: model-map pressure of the rest position"
    )


@dataclass(frozen=True)
class EstimatorParams:
    """Recursive least squares of eq. (17) on ``phi = [x - x_dz, (x - x_dz)**2]``."""

    enabled: bool = _flag(True, "adapt the map estimates a, b")
    forgetting: float = _num(0.995, 0.9, 1.0, "1", "forgetting factor mu")
    deadband_bar: float = _num(0.02, 0.0, 5.0, "bar", "no update below this prediction error")
    error_forgetting_bar: float = _num(
        0.3, 0.0, 50.0, "bar", "tuned: errors beyond this forget faster (0 = constant mu)"
    )
    min_pressure_bar: float = _num(0.5, 0.0, 50.0, "bar", "no update below this pressure")
    min_excitation_mm: float = _num(
        0.1, 0.0, 5.0, "mm", "no update while the recent spread (std) of x - x_dz is below"
    )
    a_min_bar_per_mm2: float = _num(0.05, 0.0, 100.0, "bar/mm^2", "lowest admissible a")
    a_max_bar_per_mm2: float = _num(20.0, 0.01, 1000.0, "bar/mm^2", "highest admissible a")
    b_min_bar_per_mm: float = _num(0.05, 0.0, 100.0, "bar/mm", "lowest admissible b")
    b_max_bar_per_mm: float = _num(20.0, 0.01, 1000.0, "bar/mm", "highest admissible b")


@dataclass(frozen=True)
class SupervisorParams:
    """Plausibility checks of the fault supervisor (see :mod:`bbw.core.supervisor`).

    The defaults are set from physics with margin: the hydraulics change the pressure
    by at most ~7 bar per 5 ms (a map four times stiffer than nominal), the piston
    accelerates at most ~4 m/s^2 (a second difference of 0.004 mm at 1 kHz), and the
    force balance of the nominal model holds within ~1 bar across the plant spreads of
    the test suite.
    """

    enabled: bool = _flag(True, "run the fault checks and fallbacks")
    max_reference_bar: float = _num(
        40.0, 1.0, 200.0, "bar", "a lever request above this is a glitch"
    )
    reference_timeout_s: float = _num(
        0.1, 0.005, 10.0, "s", "bad lever samples for this long release the brake"
    )
    release_rate_bar_per_s: float = _num(
        50.0, 1.0, 1e4, "bar/s", "rate of that release"
    )
    max_pressure_bar: float = _num(80.0, 1.0, 500.0, "bar", "pressure reading range, top")
    pressure_step_bar: float = _num(
        10.0, 0.5, 100.0, "bar", "a reading jumping more than this in 1 ms is a spike"
    )
    stuck_samples: int = _num(
        8, 2, 1000, "samples", "bit-identical readings (1 kHz) while moving: stuck"
    )
    stuck_travel_mm: float = _num(
        0.15, 0.001, 5.0, "mm", "travel that must change it (more than twice the play)"
    )
    observer_bandwidth_hz: float = _num(
        20.0, 1.0, 200.0, "Hz", "low-pass of the force-balance observer"
    )
    force_residual_bar: float = _num(
        2.0, 0.1, 100.0, "bar", "force balance against reading: fault above this ..."
    )
    force_residual_fraction: float = _num(
        0.15, 0.0, 10.0, "1", "... plus this fraction of the pressure"
    )
    damping_tolerance: float = _num(
        1.0, 0.0, 10.0, "1", "... plus this fraction of the model's damping force ..."
    )
    mass_tolerance: float = _num(
        0.15, 0.0, 10.0, "1", "... plus this fraction of its inertial force ..."
    )
    force_constant_tolerance: float = _num(
        0.12, 0.0, 10.0, "1", "... plus this fraction of the motor force (K_T +-10 %) ..."
    )
    # 3 RMS of the noise's share (1.2 bar at 2 µm) clears the run's many peaks with the
    # fixed 2 bar beside it; more delays the detection of a drift (100 -> 105 ms at 4)
    force_noise_sigmas: float = _num(
        3.0, 0.0, 20.0, "1", "... plus this many RMS of the encoder noise's share of it"
    )
    position_jump_mm: float = _num(
        0.1, 0.005, 10.0, "mm", "a position innovation above this is an offset step"
    )
    position_noise_mm: float = _num(
        0.012, 0.001, 10.0, "mm", "RMS second difference of the position above this: noise"
    )
    position_filter_hz: float = _num(
        35.0, 5.0, 1000.0, "Hz", "low-pass of the position the loop uses on a position fault"
    )
    current_error_a: float = _num(
        1.5, 0.1, 50.0, "A", "current short of its command by more than this ..."
    )
    current_samples: int = _num(6, 1, 1000, "samples", "... and flat for this many (1 kHz)")
    current_fault_fraction: float = _num(
        0.75, 0.0, 1.0, "1",
        "a limit reached above this fraction of the model's is adopted, not reported",
    )
    map_residual_bar: float = _num(
        2.0, 0.1, 100.0, "bar", "map prediction error: map change above this ..."
    )
    map_residual_fraction: float = _num(
        0.4, 0.0, 10.0, "1", "... plus this fraction of the pressure ..."
    )
    map_ticks: int = _num(3, 1, 1000, "ticks", "... for this many pressure-loop ticks")
    hold_s: float = _num(0.1, 0.005, 10.0, "s", "a fault stays active this long after its evidence")


#: Values of ``fault.kind``: the faults the simulation can inject
#: (:data:`bbw.core.fault_injection.FAULT_KINDS`).
FAULT_KINDS: tuple[str, ...] = FAULT_KIND_NAMES


@dataclass(frozen=True)
class FaultParams:
    """A fault injected into the simulated plant, its sensors or the lever reference.

    The fault acts from ``start_s`` for ``duration_s``; the defaults fit the ``fault-*``
    scenarios (the rise of their second braking event, cleared before the third).
    """

    kind: str = _choice("none", FAULT_KINDS, "fault to inject")
    start_s: float = _num(1.73, 0.0, 1e6, "s", "when the fault starts")
    duration_s: float = _num(0.9, 0.0, 1e6, "s", "how long it lasts")
    pressure_spike_bar: float = _num(20.0, 0.0, 500.0, "bar", "pressure-spike: height")
    pressure_spike_period_s: float = _num(
        0.035, 0.005, 10.0, "s", "pressure-spike: one spike every this long"
    )
    pressure_drift_bar_per_s: float = _num(
        100.0, -1e4, 1e4, "bar/s", "pressure-drift: rate of the offset"
    )
    position_noise_mm: float = _num(0.03, 0.0, 5.0, "mm", "position-noise: added std")
    position_offset_mm: float = _num(0.3, -20.0, 20.0, "mm", "position-offset: step")
    current_limit_factor: float = _num(
        0.5, 0.0, 1.0, "1", "current-limit: fraction of the limit the drive delivers"
    )
    map_factor: float = _num(
        0.4, 0.05, 20.0, "1", "map-jump: factor on the plant's a and b"
    )
    lever_spike_bar: float = _num(200.0, 0.0, 1e4, "bar", "lever-glitch: height of the spike")


@dataclass(frozen=True)
class ScenarioParams:
    """Knobs of the built-in scenarios."""

    laps: int = _num(1, 1, 500, "laps", "laps of a stint")
    seed: int = _num(0, 0, 2**31 - 1, "1", "random seed of the lever and drift")
    track: str = _choice("valle", ("valle", "porto"), "circuit of the lap and stint scenarios")


@dataclass(frozen=True)
class Params:
    """The whole parameter tree of a session."""

    plant: PlantParams = field(default_factory=PlantParams)
    controller: ControllerParams = field(default_factory=ControllerParams)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    supervisor: SupervisorParams = field(default_factory=SupervisorParams)
    fault: FaultParams = field(default_factory=FaultParams)
    scenario: ScenarioParams = field(default_factory=ScenarioParams)


def _leaf_fields(node: Any, prefix: str = "") -> dict[str, dataclasses.Field[Any]]:
    out: dict[str, dataclasses.Field[Any]] = {}
    for f in dataclasses.fields(node):
        name = f"{prefix}{f.name}"
        value = getattr(node, f.name)
        if dataclasses.is_dataclass(value):
            out.update(_leaf_fields(value, name + "."))
        else:
            out[name] = f
    return out


def _allowed(f: dataclasses.Field[Any]) -> str:
    meta = f.metadata
    if "choices" in meta:
        return "one of " + ", ".join(repr(c) for c in meta["choices"])
    if f.type in (bool, "bool"):
        return "true or false"
    kind = "an integer" if f.type in (int, "int") else "a number"
    return f"{kind} with {meta['lo']:g} <= value <= {meta['hi']:g} {meta['unit']}"


def _coerce(name: str, f: dataclasses.Field[Any], raw: Any) -> Any:
    """Convert ``raw`` (a JSON value or a command-line string) to the leaf's type."""
    allowed = _allowed(f)
    meta = f.metadata
    if "choices" in meta:
        if not isinstance(raw, str) or raw not in meta["choices"]:
            raise ParameterError(name, raw, allowed)
        return raw
    if f.type in (bool, "bool"):
        if isinstance(raw, bool):
            return raw
        if isinstance(raw, str) and raw.lower() in ("true", "false", "1", "0", "yes", "no"):
            return raw.lower() in ("true", "1", "yes")
        raise ParameterError(name, raw, allowed)
    if isinstance(raw, bool):
        raise ParameterError(name, raw, allowed)
    try:
        value = float(raw)
    except (TypeError, ValueError):
        raise ParameterError(name, raw, allowed) from None
    if not (meta["lo"] <= value <= meta["hi"]):  # also rejects NaN
        raise ParameterError(name, raw, allowed)
    if f.type in (int, "int"):
        if not value.is_integer():
            raise ParameterError(name, raw, allowed)
        return int(value)
    if math.isinf(value):
        raise ParameterError(name, raw, allowed)
    return value


def _replace_path(node: Any, path: list[str], value: Any) -> Any:
    head = path[0]
    if len(path) == 1:
        return dataclasses.replace(node, **{head: value})
    return dataclasses.replace(node, **{head: _replace_path(getattr(node, head), path[1:], value)})


def with_overrides(params: Params, overrides: dict[str, Any]) -> Params:
    """Return a copy of ``params`` with dotted-name overrides applied and validated.

    Parameters
    ----------
    params : Params
        The tree to start from.
    overrides : dict
        Dotted name -> value. Values may be typed (JSON) or strings (command line).

    Returns
    -------
    Params
        The new tree.

    Raises
    ------
    ParameterError
        For an unknown name, a value of the wrong type, NaN or infinity, a value out of
        its bounds, or a combination that is inconsistent (a minimum above its maximum).
    """
    leaves = _leaf_fields(params)
    for name, raw in overrides.items():
        if name not in leaves:
            known = sorted(n for n in leaves if n.split(".")[0] == name.split(".")[0])
            hint = f"a known parameter name (e.g. {', '.join(known[:6])})" if known else (
                "a known parameter name; top-level groups are plant, controller, "
                "estimator, supervisor, fault, scenario"
            )
            raise ParameterError(name, raw, hint)
        params = _replace_path(params, name.split("."), _coerce(name, leaves[name], raw))
    _check_consistency(params)
    return params


def _check_consistency(params: Params) -> None:
    est = params.estimator
    if est.a_min_bar_per_mm2 >= est.a_max_bar_per_mm2:
        raise ParameterError(
            "estimator.a_min_bar_per_mm2",
            est.a_min_bar_per_mm2,
            f"a value below estimator.a_max_bar_per_mm2={est.a_max_bar_per_mm2:g}",
        )
    if est.b_min_bar_per_mm >= est.b_max_bar_per_mm:
        raise ParameterError(
            "estimator.b_min_bar_per_mm",
            est.b_min_bar_per_mm,
            f"a value below estimator.b_max_bar_per_mm={est.b_max_bar_per_mm:g}",
        )
    for tree_name in ("plant", "controller.model"):
        tree = params.plant if tree_name == "plant" else params.controller.model
        if tree.x_dz_mm >= tree.stroke_mm:
            raise ParameterError(
                f"{tree_name}.x_dz_mm",
                tree.x_dz_mm,
                f"a value below the stroke {tree.stroke_mm:g} mm",
            )


def flatten(params: Params) -> dict[str, Any]:
    """The tree as a flat dotted-name -> value dict (JSON-serialisable)."""
    return {name: _get(params, name) for name in _leaf_fields(params)}


def _get(node: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        node = getattr(node, part)
    return node


def describe(params: Params | None = None) -> list[dict[str, Any]]:
    """One record per leaf: name, value, unit, bounds or choices, description.

    Used by ``bbw run --help``-style listings, the REST API and the dashboard form.
    """
    params = params or Params()
    rows = []
    for name, f in _leaf_fields(params).items():
        meta = f.metadata
        row: dict[str, Any] = {
            "name": name, "value": _get(params, name), "doc": meta.get("doc", "")
        }
        if "choices" in meta:
            row["choices"] = list(meta["choices"])
        elif "lo" in meta:
            row.update(unit=meta["unit"], min=meta["lo"], max=meta["hi"])
        rows.append(row)
    return rows
