"""The one-place tables: telemetry fields, strategies, fault kinds, and what derives from
them (the kernel's columns, the file schema, the Rerun layout, the parameter choices,
the injected fault arrays)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bbw.core.fault_injection import FAULT_KINDS, FAULT_OF_KIND, inject
from bbw.core.params import ControllerParams, FaultParams, Params, with_overrides
from bbw.core.rates import POSITION_SUBSTEPS, PRESSURE_DT_S
from bbw.core.strategies import STRATEGY_NAMES
from bbw.core.supervisor import FAULT_BITS
from bbw.core.telemetry import COLUMNS, FIELDS
from bbw.sessions.io import rerun_layout
from bbw.sessions.io.message_schemas import OPTIONAL_TELEMETRY_FIELDS, telemetry_schema
from bbw.sessions.scenarios import scenario_names


def _choices(cls: type, name: str) -> tuple[str, ...]:
    return next(f for f in dataclasses.fields(cls) if f.name == name).metadata["choices"]


def test_parameter_choices_are_the_tables() -> None:
    assert _choices(ControllerParams, "strategy") == STRATEGY_NAMES
    assert _choices(FaultParams, "kind") == tuple(k.name for k in FAULT_KINDS)
    assert [f"fault-{k.name}" for k in FAULT_KINDS[1:]] == [
        s for s in scenario_names() if s.startswith("fault-")
    ]


def test_every_fault_kind_raises_a_supervisor_bit() -> None:
    assert FAULT_KINDS[0].name == "none" and FAULT_KINDS[0].bit == 0
    assert all(k.bit in FAULT_BITS for k in FAULT_KINDS[1:])
    # every bit the supervisor reports can be injected
    assert {k.bit for k in FAULT_KINDS[1:]} == set(FAULT_BITS)


@pytest.mark.parametrize("kind", FAULT_KINDS[1:], ids=lambda k: k.name)
def test_an_injector_acts_inside_its_window_only(kind) -> None:
    """Outside ``[start_s, start_s + duration_s)`` the chunk is the fault-free one."""
    fault = with_overrides(Params(), {
        "fault.kind": kind.name, "fault.start_s": 0.5, "fault.duration_s": 1.0,
    }).fault
    n = 400
    t_s = np.arange(n) * PRESSURE_DT_S
    p_ref = np.full(n, 5e5)
    noise = np.random.default_rng(2).standard_normal(n * POSITION_SUBSTEPS)
    got = inject(fault, t_s, p_ref, 30.0, POSITION_SUBSTEPS, noise)
    clean = inject(dataclasses.replace(fault, kind="none"), t_s, p_ref, 30.0,
                   POSITION_SUBSTEPS, noise)
    inside = (t_s >= 0.5) & (t_s < 1.5)
    np.testing.assert_array_equal(got.injected, np.where(inside, FAULT_OF_KIND[kind.name], 0))
    changed = np.zeros(n, dtype=bool)
    for name in ("p_ref_pa", "p_offset_pa", "p_stuck", "i_limit_a"):
        a, b = getattr(got, name), getattr(clean, name)
        changed |= ~((a == b) | (np.isnan(a) & np.isnan(b)))
    if got.x_error_m is not None:
        changed |= got.x_error_m.reshape(n, POSITION_SUBSTEPS).any(axis=1)
    if got.map_factor is not None:
        changed |= got.map_factor != 1.0
    assert changed.any(), f"{kind.name} changes nothing"
    assert not (changed & ~inside).any(), f"{kind.name} acts outside its window"


def test_telemetry_fields_have_unique_names_and_entities() -> None:
    assert len(set(COLUMNS)) == len(COLUMNS)
    entities = [f.rerun.entity for f in FIELDS if f.rerun is not None]
    assert len(set(entities)) == len(entities)
    assert list(rerun_layout.SERIES) == entities
    # an optional field is one that files have: the kernel-only ones are never read
    assert set(OPTIONAL_TELEMETRY_FIELDS) == {f.name for f in FIELDS if f.optional}
    assert all(f.in_file for f in FIELDS if f.optional)


def test_schema_describes_every_file_field_with_its_unit() -> None:
    props = telemetry_schema()["properties"]
    assert list(props) == [f.name for f in FIELDS if f.in_file]
    for f in FIELDS:
        if f.in_file:
            assert props[f.name]["description"].endswith(f"[{f.unit}]"), f.name
            assert "{" not in props[f.name]["description"], f.name
