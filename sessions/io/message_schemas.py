"""JSON schemas (jsonschema) of the session telemetry messages: ``bbw.Telemetry``,
``bbw.BrakingEvent`` and ``bbw.ParameterChange``, with units in every description."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from bbw.core.supervisor import FAULT_BITS
from bbw.core.telemetry import FIELDS, ZONE_NAMES, FieldKind, TelemetryField

__all__ = [
    "EVENT_SCHEMA",
    "FAULT_EVENT_SCHEMA",
    "FILE_FIELDS",
    "OPTIONAL_TELEMETRY_FIELDS",
    "PARAMETER_CHANGE_KEYS",
    "PARAMETER_CHANGE_SCHEMA",
    "TELEMETRY_FIELDS",
    "telemetry_schema",
]

#: The records of :data:`bbw.core.telemetry.FIELDS` that go into files, in file order.
FILE_FIELDS: tuple[TelemetryField, ...] = tuple(f for f in FIELDS if f.in_file)
#: Fields of a ``bbw.Telemetry`` message, in file order (docs/design.md §4.4).
TELEMETRY_FIELDS: tuple[str, ...] = tuple(f.name for f in FILE_FIELDS)
#: Fields added after the first files (the fault supervisor's, issue 6): written always,
#: not required when read, so that files from before them stay readable.
OPTIONAL_TELEMETRY_FIELDS: tuple[str, ...] = tuple(f.name for f in FILE_FIELDS if f.optional)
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
    schema: dict[str, Any] = {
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


def _telemetry_property(f: TelemetryField) -> dict[str, Any]:
    """The jsonschema property of a telemetry field, typed by its kind."""
    description = f"{f.description.format(faults=_FAULT_LIST)} [{f.unit}]"
    if f.kind is FieldKind.ZONE:
        return _prop("string", description, enum=sorted(ZONE_NAMES.values()))
    if f.kind is FieldKind.INDEX:
        return _prop("integer", description, minimum=-1)
    base = "string" if f.kind is FieldKind.FAULTS else "number"
    return _prop([base, "null"] if f.nullable else base, description)


_TELEMETRY_PROPERTIES: dict[str, dict[str, Any]] = {
    f.name: _telemetry_property(f) for f in FILE_FIELDS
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
