"""The parameter tree: docs/design.md §3 defaults, dotted overrides and their validation,
independence of the plant and the controller's model of it, flat listings with units.

Tolerances: the derived M_eq and Q_eq are compared at the precision docs/design.md prints
them (148.6 kg, 55.34 N/A); stored defaults are compared exactly (they are literals).
"""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from bbw.core.errors import CoreError, ParameterError
from bbw.core.params import (
    ControllerParams,
    EstimatorParams,
    Params,
    PlantParams,
    ScenarioParams,
    describe,
    flatten,
    with_overrides,
)


def _leaf_names(node: object, prefix: str = "") -> set[str]:
    """Every leaf of the tree, walked independently of bbw.core.params' own walker."""
    names: set[str] = set()
    for f in dataclasses.fields(node):
        value = getattr(node, f.name)
        if dataclasses.is_dataclass(value):
            names |= _leaf_names(value, f"{prefix}{f.name}.")
        else:
            names.add(f"{prefix}{f.name}")
    return names


# ---------------------------------------------------------------------------------------
# defaults


def test_derived_mass_and_force_per_amp_match_design() -> None:
    plant = Params().plant
    # K = 0.3036e-3 m/rad (1.91 mm/rev screw): J/K^2 dominates the equivalent mass
    assert plant.equivalent_mass_kg == pytest.approx(148.6, abs=0.1), (
        "M_eq = M_pist + J_mot/K^2 must be 148.6 kg (docs/design.md §3 reading of Table II)"
    )
    assert plant.force_per_amp_n_per_a == pytest.approx(55.34, abs=0.01), (
        "Q_eq = K_T/K must be 55.34 N/A"
    )


def test_stored_defaults_match_design_table() -> None:
    p = Params()
    plant = p.plant
    expected = {
        "transmission_m_per_rad": 0.3036e-3,
        "master_cylinder_area_m2": 1.13e-4,
        "spring_n_per_m": 3000.0,
        "damping_n_s_per_m": 3000.0,
        "x_dz_mm": 2.0,
        "a_bar_per_mm2": 2.0,
        "b_bar_per_mm": 2.0,
        "pressure_lag_s": 0.005,
        "current_limit_a": 10.0,
        "current_bandwidth_hz": 100.0,
        "hysteresis_mm": 0.01,
    }
    for name, value in expected.items():
        assert getattr(plant, name) == value, f"plant.{name}"
    # p(4 mm) = a*d^2 + b*d at d = 2 mm beyond the dead zone: 12 bar (racing range)
    d = 4.0 - plant.x_dz_mm
    assert plant.a_bar_per_mm2 * d**2 + plant.b_bar_per_mm * d == pytest.approx(12.0)
    assert p.controller.preset == "tuned", "docs/design.md §3: tuned is the default preset"
    assert p.controller.strategy == "adaptive-cascade"
    assert p.estimator.forgetting == 0.995
    assert p.estimator.enabled is True
    # the controller's model defaults to the nominal plant
    assert p.controller.model == plant


def test_every_default_lies_within_its_bounds() -> None:
    # a default outside its own range could never be set back once changed
    for row in describe():
        if "min" in row:
            assert row["min"] <= row["value"] <= row["max"], row["name"]
        if "choices" in row:
            assert row["value"] in row["choices"], row["name"]


# ---------------------------------------------------------------------------------------
# accepted overrides


def test_string_and_typed_values_are_accepted_and_converted() -> None:
    base = Params()
    from_str = with_overrides(base, {"plant.x_dz_mm": "2.2"})
    typed = with_overrides(base, {"plant.x_dz_mm": 2.2})
    assert from_str.plant.x_dz_mm == 2.2 and isinstance(from_str.plant.x_dz_mm, float)
    assert typed == from_str
    assert base.plant.x_dz_mm == 2.0, "with_overrides must not modify its input"

    p = with_overrides(
        base,
        {
            "scenario.laps": "3",
            "scenario.seed": 7.0,
            "estimator.enabled": "false",
            "controller.preset": "paper",
            "estimator.forgetting": "1e0",
        },
    )
    assert p.scenario.laps == 3 and type(p.scenario.laps) is int
    assert p.scenario.seed == 7 and type(p.scenario.seed) is int
    assert p.estimator.enabled is False
    assert p.controller.preset == "paper"
    assert p.estimator.forgetting == 1.0
    for raw, expected in [("true", True), ("FALSE", False), ("1", True), ("no", False),
                          (True, True), (False, False)]:
        assert with_overrides(base, {"estimator.enabled": raw}).estimator.enabled is expected


def test_bounds_are_closed() -> None:
    # docs/design.md §4.2 "bounds": the documented limits themselves are admissible
    p = with_overrides(Params(), {"plant.x_dz_mm": 0, "estimator.forgetting": 1.0})
    assert p.plant.x_dz_mm == 0.0 and p.estimator.forgetting == 1.0
    with_overrides(Params(), {"plant.x_dz_mm": "10", "plant.stroke_mm": 50})


# ---------------------------------------------------------------------------------------
# rejected overrides


def _rejection(overrides: dict) -> ParameterError:
    with pytest.raises(ParameterError) as info:
        with_overrides(Params(), overrides)
    return info.value


@pytest.mark.parametrize(
    ("name", "raw"),
    [
        ("plant.x_dz_mm", 11.0),
        ("plant.x_dz_mm", "-0.1"),
        ("plant.x_dz_mm", float("nan")),
        ("plant.x_dz_mm", "nan"),
        ("plant.current_limit_a", float("inf")),
        ("plant.current_limit_a", "inf"),
        ("plant.current_limit_a", "-inf"),
        ("estimator.forgetting", 1.0001),
        ("controller.model.a_bar_per_mm2", 0.0),
    ],
)
def test_numeric_rejection_names_parameter_value_and_range(name: str, raw: object) -> None:
    err = _rejection({name: raw})
    leaf = {r["name"]: r for r in describe()}[name]
    msg = str(err)
    assert err.name == name and err.value is raw
    assert name in msg, msg
    assert repr(raw) in msg, msg
    # the allowed range, with its unit, is spelled out
    assert f"{leaf['min']:g}" in msg and f"{leaf['max']:g}" in msg and leaf["unit"] in msg, msg


@pytest.mark.parametrize(
    ("name", "raw"),
    [
        ("estimator.enabled", "maybe"),
        ("estimator.enabled", 1),  # an int is not a bool in JSON
        ("estimator.enabled", None),
        ("controller.preset", "fast"),
        ("controller.preset", 1),
        ("controller.strategy", "ADAPTIVE-CASCADE"),
        ("plant.x_dz_mm", True),  # a bool is not a number
        ("plant.x_dz_mm", "2,2"),
        ("plant.x_dz_mm", None),
        ("plant.x_dz_mm", [2.0]),
        ("scenario.laps", 2.5),  # an integer leaf
        ("scenario.laps", "2.5"),
    ],
)
def test_wrong_type_is_rejected_with_what_is_allowed(name: str, raw: object) -> None:
    err = _rejection({name: raw})
    msg = str(err)
    assert name in msg and repr(raw) in msg, msg
    leaf = {r["name"]: r for r in describe()}[name]
    if "choices" in leaf:
        for choice in leaf["choices"]:
            assert repr(choice) in msg, msg
    elif "min" in leaf:
        assert f"{leaf['min']:g}" in msg and f"{leaf['max']:g}" in msg, msg
    else:
        assert "true" in msg and "false" in msg, msg


@pytest.mark.parametrize(
    "name", ["plant.nope", "nope.x_dz_mm", "plant", "controller.model", "plant.x_dz_mm.extra", ""]
)
def test_unknown_names_are_rejected(name: str) -> None:
    err = _rejection({name: 1.0})
    assert isinstance(err, CoreError) and isinstance(err, ValueError)
    assert f"{name}=1.0" in str(err), str(err)


def test_inconsistent_combinations_are_rejected() -> None:
    err = _rejection({"estimator.a_min_bar_per_mm2": 30.0})  # above a_max = 20
    assert "a_min" in str(err) and "30" in str(err)
    err = _rejection({"plant.x_dz_mm": 9.0, "plant.stroke_mm": 8.0})
    assert "plant.x_dz_mm" in str(err) and "8" in str(err)
    err = _rejection({"controller.model.x_dz_mm": 9.0, "controller.model.stroke_mm": 8.0})
    assert "controller.model.x_dz_mm" in str(err)


# ---------------------------------------------------------------------------------------
# plant versus controller model


def test_plant_and_controller_model_are_independent() -> None:
    base = Params()
    p = with_overrides(base, {"plant.x_dz_mm": 2.2, "plant.a_bar_per_mm2": 3.0})
    assert p.plant.x_dz_mm == 2.2 and p.plant.a_bar_per_mm2 == 3.0
    assert p.controller.model == base.controller.model, "a plant change leaked into the model"
    q = with_overrides(base, {"controller.model.pressure_lag_s": 0.008})
    assert q.controller.model.pressure_lag_s == 0.008
    assert q.plant == base.plant, "a model change leaked into the plant"
    # separate default instances, not one shared object
    assert Params().plant is not Params().controller.model


# ---------------------------------------------------------------------------------------
# flat listings


_UNIT_SUFFIX = {
    "kg": "_kg",
    "kg m^2": "_kg_m2",
    "m/rad": "_m_per_rad",
    "N m/A": "_nm_per_a",
    "m^2": "_m2",
    "N/m": "_n_per_m",
    "N s/m": "_n_s_per_m",
    "mm": "_mm",
    "bar/mm^2": "_bar_per_mm2",
    "bar/mm": "_bar_per_mm",
    "s": "_s",
    "A": "_a",
    "Hz": "_hz",
    "bar": "_bar",
    "bar/s": "_bar_per_s",
    "samples": "_samples",
    "ticks": "_ticks",
}
_DIMENSIONLESS = {"1", "laps"}


def test_flatten_and_describe_cover_every_leaf_with_units() -> None:
    p = Params()
    leaves = _leaf_names(p)
    assert set(flatten(p)) == leaves
    rows = describe(p)
    assert [r["name"] for r in rows] == list(flatten(p)), "describe and flatten disagree"
    flat = flatten(p)
    for row in rows:
        name = row["name"]
        assert row["value"] == flat[name], name
        assert row["doc"], f"{name} has no description"
        if isinstance(row["value"], bool):
            continue  # a flag has neither unit nor range
        if isinstance(row["value"], str):
            assert row["choices"], name
            continue
        assert row.get("unit"), f"{name} has no unit"
        assert row["min"] <= row["max"], name
        # docs/design.md §4.1: every public number carries its unit in its name
        if row["unit"] not in _DIMENSIONLESS:
            suffix = _UNIT_SUFFIX[row["unit"]]
            assert name.endswith(suffix), f"{name} ({row['unit']}) should end in {suffix}"
    # groups of the tree are all present
    groups = {n.split(".")[0] for n in leaves}
    assert groups == {"plant", "controller", "estimator", "supervisor", "fault", "scenario"}
    for cls in (PlantParams, ControllerParams, EstimatorParams, ScenarioParams):
        assert dataclasses.is_dataclass(cls)


def test_flatten_round_trips_through_json() -> None:
    # bbw.session metadata stores the tree as JSON; it must load back to the same tree
    p = with_overrides(
        Params(),
        {"plant.x_dz_mm": "2.2", "controller.preset": "paper", "scenario.laps": 4,
         "estimator.enabled": False, "controller.model.a_bar_per_mm2": 1.5},
    )
    text = json.dumps(flatten(p), allow_nan=False)
    again = with_overrides(Params(), json.loads(text))
    assert again == p


def test_describe_bounds_are_those_enforced() -> None:
    # every numeric bound listed is exactly the edge of what with_overrides accepts
    for row in describe():
        if "min" not in row or isinstance(row["value"], bool):
            continue
        name, lo, hi = row["name"], row["min"], row["max"]
        if name.endswith(("x_dz_mm", "stroke_mm")) or "_min_" in name or "_max_" in name:
            continue  # coupled by the consistency check
        with_overrides(Params(), {name: lo})
        with_overrides(Params(), {name: hi})
        step = max(abs(hi), 1.0) * 1e-6
        for outside in (hi + step, lo - max(abs(lo), 1.0) * 1e-6):
            with pytest.raises(ParameterError):
                with_overrides(Params(), {name: outside})
        assert not math.isnan(lo)
