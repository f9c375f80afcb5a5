"""Faults injected into the simulated plant, its sensors and the lever reference.

:data:`FAULT_KINDS` is the one table of the faults ``fault.kind`` can name: for each,
the supervisor's fault bit it should raise (:data:`bbw.core.supervisor.FAULT_BITS`),
its injector and what it does. The parameter choices (:class:`bbw.core.params.FaultParams`)
and the ``fault-*`` scenarios are derived from it. :func:`inject` turns
:class:`bbw.core.params.FaultParams` into the per-tick arrays the kernel consumes for a
chunk of pressure-loop ticks; the fault acts on the ticks whose time lies in
``[start_s, start_s + duration_s)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from bbw.core.rates import PRESSURE_DT_S
from bbw.core.supervisor import (
    FAULT_CURRENT,
    FAULT_LEVER,
    FAULT_MAP,
    FAULT_POSITION,
    FAULT_PRESSURE,
)

__all__ = [
    "FAULT_KINDS",
    "FAULT_KIND_NAMES",
    "FAULT_OF_KIND",
    "FaultChunk",
    "FaultKind",
    "FaultSettings",
    "inject",
]

# The lever-glitch pattern: (from, to) in s after the start, and the sample value in bar
# (NaN: no sample).
_LEVER_GLITCHES: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.02, np.nan),
    (0.06, 0.065, -5.0),
    (0.2, 0.26, np.nan),
    (0.4, 0.56, np.nan),
)
_LEVER_SPIKE_AT_S = 0.12


class FaultSettings(Protocol):
    """What an injector reads of :class:`bbw.core.params.FaultParams`."""

    @property
    def kind(self) -> str: ...
    @property
    def start_s(self) -> float: ...
    @property
    def duration_s(self) -> float: ...
    @property
    def pressure_spike_bar(self) -> float: ...
    @property
    def pressure_spike_period_s(self) -> float: ...
    @property
    def pressure_drift_bar_per_s(self) -> float: ...
    @property
    def position_noise_mm(self) -> float: ...
    @property
    def position_offset_mm(self) -> float: ...
    @property
    def current_limit_factor(self) -> float: ...
    @property
    def lever_spike_bar(self) -> float: ...
    @property
    def map_factor(self) -> float: ...


@dataclass(frozen=True)
class FaultChunk:
    """Kernel inputs of one chunk of ticks with the fault applied.

    Attributes
    ----------
    p_ref_pa : ndarray, shape (n,)
        Lever reference as it reaches the controller, Pa (NaN: no sample); the clean
        reference itself unless the lever is faulty.
    p_offset_pa : ndarray, shape (n,)
        Error added to the pressure reading, Pa (NaN: no reading).
    p_stuck : ndarray, shape (n,)
        1.0 where the pressure sensor's output is frozen.
    x_error_m : ndarray, shape (n * position ticks per tick,), or None
        Error added to the position reading, m; None when there is none (it is the
        largest array of a chunk).
    i_limit_a : ndarray, shape (n,)
        Current the drive delivers at most, A.
    map_factor : ndarray, shape (n,), or None
        Factor on the plant's a and b; None when the map is left alone.
    injected : ndarray, shape (n,)
        Fault bit of the injected fault where it acts, else 0.
    """

    p_ref_pa: np.ndarray
    p_offset_pa: np.ndarray
    p_stuck: np.ndarray
    x_error_m: np.ndarray | None
    i_limit_a: np.ndarray
    map_factor: np.ndarray | None
    injected: np.ndarray


@dataclass
class _Chunk:
    """An injector's view of the chunk: the ticks (inputs) and the kernel inputs it
    replaces (the fault-free ones to start with; shared arrays are never written)."""

    tau_s: np.ndarray  # time since the fault's start, s
    active: np.ndarray  # the fault acts
    dt_s: float  # tick, s
    position_ticks: int  # position-loop ticks per tick
    unit_noise_x: np.ndarray  # unit-variance noise per position tick
    current_limit_a: float  # the drive's limit without the fault, A
    p_ref_pa: np.ndarray
    p_offset_pa: np.ndarray
    p_stuck: np.ndarray
    x_error_m: np.ndarray | None
    i_limit_a: np.ndarray
    map_factor: np.ndarray | None


#: An injector: applies the fault (its settings) to the chunk, in place.
Injector = Callable[[FaultSettings, _Chunk], None]


def _no_fault(fault: FaultSettings, c: _Chunk) -> None:
    """Nothing injected."""


def _pressure_stuck(fault: FaultSettings, c: _Chunk) -> None:
    c.p_stuck = c.active.astype(float)


def _pressure_dropout(fault: FaultSettings, c: _Chunk) -> None:
    c.p_offset_pa = np.where(c.active, np.nan, 0.0)


def _pressure_spike(fault: FaultSettings, c: _Chunk) -> None:
    phase = np.mod(c.tau_s, fault.pressure_spike_period_s)
    on = c.active & (phase < c.dt_s - 1e-12)
    c.p_offset_pa = np.where(on, fault.pressure_spike_bar * 1e5, 0.0)


def _pressure_drift(fault: FaultSettings, c: _Chunk) -> None:
    c.p_offset_pa = np.zeros(len(c.tau_s))
    c.p_offset_pa[c.active] = fault.pressure_drift_bar_per_s * c.tau_s[c.active] * 1e5


def _position_noise(fault: FaultSettings, c: _Chunk) -> None:
    on = np.repeat(c.active, c.position_ticks)
    c.x_error_m = on * (fault.position_noise_mm * 1e-3) * c.unit_noise_x


def _position_offset(fault: FaultSettings, c: _Chunk) -> None:
    c.x_error_m = np.repeat(c.active, c.position_ticks) * (fault.position_offset_mm * 1e-3)


def _current_limit(fault: FaultSettings, c: _Chunk) -> None:
    c.i_limit_a[c.active] = c.current_limit_a * fault.current_limit_factor


def _lever_glitch(fault: FaultSettings, c: _Chunk) -> None:
    p_ref = np.array(c.p_ref_pa, dtype=float)
    tau, active = c.tau_s, c.active
    for lo_s, hi_s, value_bar in _LEVER_GLITCHES:
        p_ref[active & (tau >= lo_s) & (tau < hi_s)] = value_bar * 1e5
    at_spike = active & (tau >= _LEVER_SPIKE_AT_S) & (tau < _LEVER_SPIKE_AT_S + c.dt_s - 1e-12)
    p_ref[at_spike] = fault.lever_spike_bar * 1e5
    c.p_ref_pa = p_ref


def _map_jump(fault: FaultSettings, c: _Chunk) -> None:
    c.map_factor = np.where(c.active, fault.map_factor, 1.0)


@dataclass(frozen=True)
class FaultKind:
    """One injectable fault.

    Attributes
    ----------
    name : str
        The value of ``fault.kind``.
    bit : int
        The fault bit (:data:`bbw.core.supervisor.FAULT_BITS`) it should raise; 0 for none.
    injector : Injector
        Applies it to a chunk's kernel inputs.
    description : str
        What it does.
    """

    name: str
    bit: int
    injector: Injector
    description: str


#: The faults ``fault.kind`` names, ``none`` first.
FAULT_KINDS: tuple[FaultKind, ...] = (
    FaultKind("none", 0, _no_fault, "no fault"),
    FaultKind("pressure-stuck", FAULT_PRESSURE, _pressure_stuck,
              "the pressure sensor's output freezes at its last reading"),
    FaultKind("pressure-dropout", FAULT_PRESSURE, _pressure_dropout,
              "no pressure reading (NaN)"),
    FaultKind("pressure-spike", FAULT_PRESSURE, _pressure_spike,
              "pressure_spike_bar added on one tick every pressure_spike_period_s"),
    FaultKind("pressure-drift", FAULT_PRESSURE, _pressure_drift,
              "a pressure offset growing at pressure_drift_bar_per_s"),
    FaultKind("position-noise", FAULT_POSITION, _position_noise,
              "noise of position_noise_mm std added to the position reading"),
    FaultKind("position-offset", FAULT_POSITION, _position_offset,
              "a step of position_offset_mm added to the position reading"),
    FaultKind("current-limit", FAULT_CURRENT, _current_limit,
              "the drive delivers current_limit_factor of its limit"),
    FaultKind("lever-glitch", FAULT_LEVER, _lever_glitch,
              "the lever stream, from the start: no sample for 20 ms, a -5 bar sample at"
              " 60 ms, a lever_spike_bar sample at 120 ms, a 60 ms gap at 200 ms (the"
              " stream's clock jumping forward) and a 160 ms gap at 400 ms (longer than"
              " the supervisor's timeout)"),
    FaultKind("map-jump", FAULT_MAP, _map_jump,
              "the plant's a and b multiplied by map_factor (pads knocked back further"
              " than the knock-off scenario's, or a change of fluid or pads)"),
)
#: The values of ``fault.kind``, in table order.
FAULT_KIND_NAMES: tuple[str, ...] = tuple(k.name for k in FAULT_KINDS)
#: ``fault.kind`` -> the fault bit (:data:`bbw.core.supervisor.FAULT_BITS`) it should raise.
FAULT_OF_KIND: dict[str, int] = {k.name: k.bit for k in FAULT_KINDS}
_BY_NAME: dict[str, FaultKind] = {k.name: k for k in FAULT_KINDS}


def inject(
    fault: FaultSettings,
    t_s: np.ndarray,
    p_ref_pa: np.ndarray,
    current_limit_a: float,
    position_ticks: int,
    unit_noise_x: np.ndarray,
) -> FaultChunk:
    """The kernel inputs of the ticks at ``t_s`` with ``fault`` applied.

    Parameters
    ----------
    fault : FaultSettings
        The fault to inject (:class:`bbw.core.params.FaultParams`; ``kind="none"``: none).
    t_s : ndarray, shape (n,)
        Times of the pressure-loop ticks, s.
    p_ref_pa : ndarray, shape (n,)
        The clean lever reference, Pa.
    current_limit_a : float
        The drive's current limit without the fault, A.
    position_ticks : int
        Position-loop ticks per pressure-loop tick.
    unit_noise_x : ndarray, shape (n * position_ticks,)
        Unit-variance noise per position tick; only read for ``position-noise``.

    Returns
    -------
    FaultChunk
    """
    n = len(t_s)
    tau = t_s - fault.start_s
    active = (tau >= 0.0) & (tau < fault.duration_s)
    kind = _BY_NAME[fault.kind]
    # arrays a fault leaves alone are shared or None: the kernel only reads them
    zeros = np.zeros(n)
    chunk = _Chunk(
        tau_s=tau, active=active,
        dt_s=float(t_s[1] - t_s[0]) if n > 1 else PRESSURE_DT_S,
        position_ticks=position_ticks, unit_noise_x=unit_noise_x,
        current_limit_a=current_limit_a,
        p_ref_pa=p_ref_pa, p_offset_pa=zeros, p_stuck=zeros, x_error_m=None,
        i_limit_a=np.full(n, current_limit_a), map_factor=None,
    )
    kind.injector(fault, chunk)
    injected = zeros if kind.bit == 0 else np.where(active, float(kind.bit), 0.0)
    return FaultChunk(
        chunk.p_ref_pa, chunk.p_offset_pa, chunk.p_stuck, chunk.x_error_m, chunk.i_limit_a,
        chunk.map_factor, injected,
    )
