"""The uncertainty set U (docs/design.md §3.1) as a named set of plant ranges, its
draws and its corners.

A set is a tuple of :class:`UncertainRange`: each names a quantity of the plant, its
range, its law and the plant parameters it sets (outright, or as a factor on the base
tree's value). The controller's model (``controller.model.*``) is never drawn: it stays
as the base tree has it. :data:`UNCERTAINTY_SETS` holds the named sets (``U``);
:func:`with_ranges` changes ranges by name (``--set-range NAME=LO:HI``).

:func:`campaign_plants` gives the plants of a campaign: the nominal plant (the base
tree as it is), the corners of the set's corner quantities (every other quantity at its
model value) and ``n`` random draws (seeded; log-uniform for factors, uniform
otherwise). Corners and draws also carry the set's fixed plant values (the sensors'
quantisation); the nominal plant is the base tree's own.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from bbw.core.params import PlantParams
from bbw.sessions.robustness import Spread

__all__ = [
    "UNCERTAINTY_SETS",
    "CampaignPlant",
    "UncertainRange",
    "UncertaintySet",
    "campaign_plants",
    "parse_range",
    "with_ranges",
]


@dataclass(frozen=True)
class UncertainRange:
    """One uncertain quantity of the plant.

    Attributes
    ----------
    spread : Spread
        Name (``spread.field``), range, law and unit.
    targets : tuple of str
        The ``plant.*`` leaves it sets.
    factor : bool
        The value multiplies each target's base value (else it is the target's value).
    model : float
        The value the controller's model assumes (where the corners put the quantities
        that are not corners).
    symbol : str
        Short name in tables (``T_i``, ``play``, ...).
    """

    spread: Spread
    targets: tuple[str, ...]
    factor: bool
    model: float
    symbol: str

    @property
    def name(self) -> str:
        return self.spread.field

    def overrides(self, value: float, base: PlantParams) -> dict[str, float]:
        """The dotted plant values of ``value`` on top of ``base``."""
        return {
            f"plant.{leaf}": value * getattr(base, leaf) if self.factor else value
            for leaf in self.targets
        }


@dataclass(frozen=True)
class UncertaintySet:
    """A named set of plant uncertainties.

    Attributes
    ----------
    name : str
    ranges : tuple of UncertainRange
        In the order their quantiles are drawn.
    corners : tuple of tuple of str
        Groups of range names whose corners are run; the ranges of a group move
        together (the map scale is ``a`` and ``b`` at the same end).
    fixed : dict
        Plant values every corner and draw has (``plant.*`` -> value).
    """

    name: str
    ranges: tuple[UncertainRange, ...]
    corners: tuple[tuple[str, ...], ...]
    fixed: Mapping[str, float]

    def range(self, name: str) -> UncertainRange:
        """The range called ``name``; KeyError naming the known ones otherwise."""
        for r in self.ranges:
            if r.name == name:
                return r
        raise KeyError(f"{name!r} is not a range of the set {self.name}; its ranges: "
                       + ", ".join(r.name for r in self.ranges))


def _factor(name: str, lo: float, hi: float, target: str, symbol: str) -> UncertainRange:
    return UncertainRange(Spread(name, lo, hi, True, "1"), (target,), True, 1.0, symbol)


def _value(name: str, lo: float, hi: float, unit: str, model: float,
           symbol: str) -> UncertainRange:
    return UncertainRange(Spread(name, lo, hi, False, unit), (name,), False, model, symbol)


#: The set U of docs/design.md §3.1 and issue 11.
U = UncertaintySet(
    name="U",
    ranges=(
        _value("pressure_lag_s", 0.003, 0.010, "s", 0.005, "T_i"),
        _value("hysteresis_mm", 0.0, 0.05, "mm", 0.01, "play"),
        _value("position_noise_mm", 0.0, 0.002, "mm", 0.0, "x noise"),
        _value("pressure_noise_bar", 0.0, 0.05, "bar", 0.0, "p noise"),
        _factor("a_factor", 0.5, 2.0, "a_bar_per_mm2", "a"),
        _factor("b_factor", 0.5, 2.0, "b_bar_per_mm", "b"),
        _factor("damping_factor", 0.5, 2.0, "damping_n_s_per_m", "K_damp"),
        _factor("inertia_factor", 0.9, 1.1, "motor_inertia_kg_m2", "J"),
        _factor("torque_constant_factor", 0.9, 1.1, "torque_constant_nm_per_a", "K_T"),
        _value("current_limit_a", 8.0, 10.0, "A", 10.0, "I_max"),
    ),
    corners=(("pressure_lag_s",), ("hysteresis_mm",), ("position_noise_mm",),
             ("a_factor", "b_factor")),
    fixed={"plant.position_quantum_mm": 0.001, "plant.pressure_quantum_bar": 0.01},
)
#: The named sets of ``--uncertainty``.
UNCERTAINTY_SETS: dict[str, UncertaintySet] = {U.name: U}


def parse_range(text: str) -> tuple[str, float, float]:
    """``"NAME=LO:HI"`` -> ``(NAME, LO, HI)``; ValueError naming what is wrong."""
    name, sep, span = text.partition("=")
    lo_text, colon, hi_text = span.partition(":")
    if not (sep and colon and name):
        raise ValueError(f"{text!r}: expected NAME=LO:HI")
    try:
        lo, hi = float(lo_text), float(hi_text)
    except ValueError:
        raise ValueError(f"{text!r}: LO and HI must be numbers") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
        raise ValueError(f"{text!r}: need finite LO <= HI")
    return name, lo, hi


def with_ranges(uset: UncertaintySet, changes: Mapping[str, tuple[float, float]]
                ) -> UncertaintySet:
    """``uset`` with the ranges named in ``changes`` set to ``(lo, hi)``.

    Raises
    ------
    KeyError
        For a name that is not a range of the set.
    ValueError
        For a log-uniform range that does not stay positive.
    """
    ranges = list(uset.ranges)
    for name, (lo, hi) in changes.items():
        k = ranges.index(uset.range(name))
        spread = ranges[k].spread
        if spread.log and lo <= 0:
            raise ValueError(f"{name}={lo:g}:{hi:g}: a factor's range must be positive")
        ranges[k] = dataclasses.replace(
            ranges[k], spread=dataclasses.replace(spread, lo=lo, hi=hi))
    return dataclasses.replace(uset, ranges=tuple(ranges))


@dataclass(frozen=True)
class CampaignPlant:
    """One plant of a campaign over a set.

    Attributes
    ----------
    index : int
        Position in the campaign, from 0 (0 is the nominal plant).
    kind : str
        ``"nominal"``, ``"corner"`` or ``"random"``.
    values : dict
        Range name -> value (empty for the nominal plant).
    fixed : dict
        The set's fixed plant values (empty for the nominal plant).
    """

    index: int
    kind: str
    values: Mapping[str, float]
    fixed: Mapping[str, float]

    def overrides(self, uset: UncertaintySet, base: PlantParams) -> dict[str, float]:
        """The dotted plant values of this plant on top of ``base``."""
        out = dict(self.fixed)
        for name, value in self.values.items():
            out.update(uset.range(name).overrides(value, base))
        return out


def _corners(uset: UncertaintySet) -> list[dict[str, float]]:
    groups = [[uset.range(name) for name in group] for group in uset.corners]
    out = []
    for ends in itertools.product((0, 1), repeat=len(groups)):
        values = {r.name: r.model for r in uset.ranges}
        for end, group in zip(ends, groups, strict=True):
            for r in group:
                values[r.name] = r.spread.hi if end else r.spread.lo
        out.append(values)
    return out


def campaign_plants(uset: UncertaintySet, n: int, seed: int) -> tuple[CampaignPlant, ...]:
    """The nominal plant, the corners and ``n`` seeded draws of ``uset`` (module
    docstring). The draws' quantiles are drawn plant by plant, so the first ``m`` draws
    of a seed are the same for any ``n >= m``."""
    if not (isinstance(n, int) and n >= 0):
        raise ValueError(f"n={n!r} must be a non-negative integer")
    plants = [CampaignPlant(0, "nominal", {}, {})]
    for values in _corners(uset):
        plants.append(CampaignPlant(len(plants), "corner", values, dict(uset.fixed)))
    u = np.random.default_rng(seed).random((n, len(uset.ranges)))
    for row in u:
        values = {r.name: r.spread.value(float(q)) for r, q in zip(uset.ranges, row, strict=True)}
        plants.append(CampaignPlant(len(plants), "random", values, dict(uset.fixed)))
    return tuple(plants)
