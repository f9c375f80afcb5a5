"""JSON schemas (jsonschema) of the session telemetry messages: ``bbw.Telemetry``,
``bbw.BrakingEvent`` and ``bbw.ParameterChange``, with units in every description."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from bbw.core.supervisor import FAULT_BITS
from bbw.core.telemetry import COLUMNS, ZONE_NAMES

__all__ = [
    "EVENT_SCHEMA",
    "FAULT_EVENT_SCHEMA",
    "OPTIONAL_TELEMETRY_FIELDS",
    "PARAMETER_CHANGE_KEYS",
    "PARAMETER_CHANGE_SCHEMA",
    "TELEMETRY_FIELDS",
    "telemetry_schema",
]

#: Fields of a ``bbw.Telemetry`` message, in file order (docs/design.md §4.4): the telemetry
#: columns less the kernel's internal saturation flag.
TELEMETRY_FIELDS: tuple[str, ...] = tuple(c for c in COLUMNS if c != "current_saturated")
#: Fields added by the fault supervisor (issue 6): written always, not required when
#: read, so that files from before them stay readable.
OPTIONAL_TELEMETRY_FIELDS: tuple[str, ...] = (
    "p_true_bar", "force_residual_bar", "fault", "fault_injected",
)
_FAULT_LIST = "'+'-joined names of " + ", ".join(FAULT_BITS.values()) + ", or 'none'"

_JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
_NUMBER_OR_NULL = ["number", "null"]


def _prop(type_: str | list[str], description: str, **extra: Any) -> dict[str, Any]:
    """A jsonschema property; the unit is in square brackets in the description."""
    return {"type": type_, "description": description, **extra}


def _object_schema(
    title: str,
    description: str,
    properties: dict[str, dict[str, Any]],
    *,
    closed: bool,
    optional: Iterable[str] = (),
) -> dict[str, Any]:
    schema = {
        "$schema": _JSON_SCHEMA_DIALECT,
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": [name for name in properties if name not in set(optional)],
    }
    if closed:
        schema["additionalProperties"] = False
    return schema


_TELEMETRY_PROPERTIES: dict[str, dict[str, Any]] = {
    "t_s": _prop("number", "time from session start [s]"),
    "p_ref_bar": _prop(_NUMBER_OR_NULL, "brake pressure requested by the lever [bar]"),
    "p_bar": _prop(_NUMBER_OR_NULL, "caliper pressure [bar]"),
    "x_ref_mm": _prop(_NUMBER_OR_NULL, "piston position reference [mm]"),
    "x_mm": _prop(_NUMBER_OR_NULL, "piston position [mm]"),
    "i_ref_a": _prop(_NUMBER_OR_NULL, "motor current command [A]"),
    "i_a": _prop(_NUMBER_OR_NULL, "motor current [A]"),
    "zone": _prop("string", "supervisor (FSM) zone [-]", enum=sorted(ZONE_NAMES.values())),
    "a_hat_bar_per_mm2": _prop(
        _NUMBER_OR_NULL, "estimated quadratic coefficient a of the pressure map [bar/mm^2]"
    ),
    "b_hat_bar_per_mm": _prop(
        _NUMBER_OR_NULL, "estimated linear coefficient b of the pressure map [bar/mm]"
    ),
    "a_true_bar_per_mm2": _prop(_NUMBER_OR_NULL, "plant a, null for real data [bar/mm^2]"),
    "b_true_bar_per_mm": _prop(_NUMBER_OR_NULL, "plant b, null for real data [bar/mm]"),
    "event": _prop("integer", "braking-event index from 0, -1 between events [-]", minimum=-1),
    "p_true_bar": _prop(_NUMBER_OR_NULL, "plant pressure, null for real data [bar]"),
    "force_residual_bar": _prop(
        _NUMBER_OR_NULL,
        "low-passed pressure reading minus the pressure the force balance infers [bar]",
    ),
    "fault": _prop("string", f"faults the supervisor reports: {_FAULT_LIST} [-]"),
    "fault_injected": _prop(
        ["string", "null"], f"faults the simulation injects: {_FAULT_LIST}; null for real data [-]"
    ),
}

EVENT_SCHEMA = _object_schema(
    "bbw.BrakingEvent",
    "KPIs of one braking event (DEAD ZONE -> OPERATIVE ZONE -> DEAD ZONE).",
    {
        "event": _prop("integer", "event index from 0 [-]", minimum=0),
        "t_start_s": _prop("number", "lever request, from session start [s]"),
        "t_end_s": _prop("number", "release, from session start [s]"),
        "peak_p_ref_bar": _prop(_NUMBER_OR_NULL, "highest requested pressure [bar]"),
        "mse_bar2": _prop(_NUMBER_OR_NULL, "mean squared pressure error [bar^2]"),
        "dead_zone_crossing_ms": _prop(
            _NUMBER_OR_NULL, "request until 0.5 bar, null if never reached [ms]"
        ),
        "overshoot_pct": _prop(_NUMBER_OR_NULL, "excess over the peak reference [%]"),
        "delay_ms": _prop(_NUMBER_OR_NULL, "lag of pressure behind reference [ms]"),
    },
    closed=False,
)

FAULT_EVENT_SCHEMA = _object_schema(
    "bbw.FaultEvent",
    "One interval during which the supervisor reported a fault.",
    {
        "fault": _prop("string", "fault name, one of " + ", ".join(FAULT_BITS.values()) + " [-]",
                       enum=list(FAULT_BITS.values())),
        "t_start_s": _prop("number", "first tick reporting it, from session start [s]"),
        "t_end_s": _prop("number", "first tick no longer reporting it (or the end) [s]"),
        "active_at_end": _prop("boolean", "still reported at the end of the session [-]"),
    },
    closed=True,
)

PARAMETER_CHANGE_KEYS = ("t_s", "name", "old", "new")
_PARAMETER_VALUE = ["number", "string", "boolean", "null"]
PARAMETER_CHANGE_SCHEMA = _object_schema(
    "bbw.ParameterChange",
    "One parameter changed during the session.",
    {
        "t_s": _prop("number", "time of the change from session start [s]"),
        "name": _prop("string", "dotted parameter name, e.g. plant.x_dz_mm [-]"),
        "old": _prop(_PARAMETER_VALUE, "value before the change [unit as in the name]"),
        "new": _prop(_PARAMETER_VALUE, "value after the change [unit as in the name]"),
    },
    closed=True,
)



# --- encoding -------------------------------------------------------------------------


def telemetry_schema(fields: Iterable[str] | None = None) -> dict[str, Any]:
    """JSON schema of a ``bbw.Telemetry`` message.

    Parameters
    ----------
    fields : iterable of str, optional
        The fields the messages carry (default :data:`TELEMETRY_FIELDS`). A measured
        log may carry a subset; a name outside :data:`TELEMETRY_FIELDS` is described as
        a nullable number whose unit is in its name.

    Returns
    -------
    dict
        A jsonschema document (draft 2020-12) with a type and a unit-carrying
        description for every property; all fields are required.
    """
    names = TELEMETRY_FIELDS if fields is None else tuple(fields)
    other = "measured {} [unit as in the name]"
    properties = {
        name: _TELEMETRY_PROPERTIES.get(name) or _prop(_NUMBER_OR_NULL, other.format(name))
        for name in names
    }
    return _object_schema(
        "bbw.Telemetry",
        "One pressure-loop tick of a brake-by-wire session.",
        properties,
        closed=True,
        optional=OPTIONAL_TELEMETRY_FIELDS,
    )
