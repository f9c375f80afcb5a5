"""Faults injected into the simulated plant, its sensors and the lever reference.

:func:`inject` turns :class:`bbw.core.params.FaultParams` into the per-tick arrays the
kernel consumes for a chunk of pressure-loop ticks. The fault acts on the ticks whose
time lies in ``[start_s, start_s + duration_s)``:

* ``pressure-stuck``: the sensor's output freezes at its last reading;
* ``pressure-dropout``: no reading (NaN);
* ``pressure-spike``: ``pressure_spike_bar`` added on one tick every
  ``pressure_spike_period_s``;
* ``pressure-drift``: an offset growing at ``pressure_drift_bar_per_s``;
* ``position-noise``, ``position-offset``: noise of ``position_noise_mm`` std, or a
  step of ``position_offset_mm``, added to the position reading;
* ``current-limit``: the drive delivers ``current_limit_factor`` of its limit;
* ``lever-glitch``: the lever stream, relative to the start: no sample for 20 ms, a
  negative sample (-5 bar) at 60 ms, a ``lever_spike_bar`` sample at 120 ms, a 60 ms gap
  at 200 ms (the stream's clock jumping forward: the samples in between never arrive)
  and a 160 ms gap at 400 ms (longer than the supervisor's timeout);
* ``map-jump``: the plant's a and b multiplied by ``map_factor`` (pads knocked back
  further than the ``knock-off`` scenario's, or a change of fluid or pads).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bbw.core.params import FaultParams
from bbw.core.supervisor import (
    FAULT_CURRENT,
    FAULT_LEVER,
    FAULT_MAP,
    FAULT_POSITION,
    FAULT_PRESSURE,
)

__all__ = ["FAULT_OF_KIND", "FaultChunk", "inject"]

#: ``fault.kind`` -> the fault bit (:data:`bbw.core.supervisor.FAULT_BITS`) it should raise.
FAULT_OF_KIND: dict[str, int] = {
    "none": 0,
    "pressure-stuck": FAULT_PRESSURE,
    "pressure-dropout": FAULT_PRESSURE,
    "pressure-spike": FAULT_PRESSURE,
    "pressure-drift": FAULT_PRESSURE,
    "position-noise": FAULT_POSITION,
    "position-offset": FAULT_POSITION,
    "current-limit": FAULT_CURRENT,
    "lever-glitch": FAULT_LEVER,
    "map-jump": FAULT_MAP,
}
# The lever-glitch pattern: (from, to) in s after the start, and the sample value in bar
# (NaN: no sample).
_LEVER_GLITCHES: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.02, np.nan),
    (0.06, 0.065, -5.0),
    (0.2, 0.26, np.nan),
    (0.4, 0.56, np.nan),
)
_LEVER_SPIKE_AT_S = 0.12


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


def inject(
    fault: FaultParams,
    t_s: np.ndarray,
    p_ref_pa: np.ndarray,
    current_limit_a: float,
    position_ticks: int,
    unit_noise_x: np.ndarray,
) -> FaultChunk:
    """The kernel inputs of the ticks at ``t_s`` with ``fault`` applied.

    Parameters
    ----------
    fault : FaultParams
        The fault to inject (``kind="none"``: none).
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
    per_tick = position_ticks
    tau = t_s - fault.start_s
    active = (tau >= 0.0) & (tau < fault.duration_s)
    kind = fault.kind
    # arrays a fault leaves alone are shared or None: the kernel only reads them
    zeros = np.zeros(n)
    p_ref = p_ref_pa
    p_offset = p_stuck = zeros
    x_error = map_factor = None
    i_limit = np.full(n, current_limit_a)
    dt_s = float(t_s[1] - t_s[0]) if n > 1 else 5e-3
    if kind in ("pressure-dropout", "pressure-spike", "pressure-drift"):
        p_offset = np.zeros(n)
    if kind == "pressure-stuck":
        p_stuck = active.astype(float)
    elif kind == "pressure-dropout":
        p_offset[active] = np.nan
    elif kind == "pressure-spike":
        phase = np.mod(tau, fault.pressure_spike_period_s)
        p_offset[active & (phase < dt_s - 1e-12)] = fault.pressure_spike_bar * 1e5
    elif kind == "pressure-drift":
        p_offset[active] = fault.pressure_drift_bar_per_s * tau[active] * 1e5
    elif kind == "position-noise":
        x_error = np.repeat(active, per_tick) * (fault.position_noise_mm * 1e-3) * unit_noise_x
    elif kind == "position-offset":
        x_error = np.repeat(active, per_tick) * (fault.position_offset_mm * 1e-3)
    elif kind == "current-limit":
        i_limit[active] = current_limit_a * fault.current_limit_factor
    elif kind == "lever-glitch":
        p_ref = np.array(p_ref_pa, dtype=float)
        for lo_s, hi_s, value_bar in _LEVER_GLITCHES:
            p_ref[active & (tau >= lo_s) & (tau < hi_s)] = value_bar * 1e5
        at_spike = active & (tau >= _LEVER_SPIKE_AT_S) & (tau < _LEVER_SPIKE_AT_S + dt_s - 1e-12)
        p_ref[at_spike] = fault.lever_spike_bar * 1e5
    elif kind == "map-jump":
        map_factor = np.where(active, fault.map_factor, 1.0)
    injected = zeros if kind == "none" else np.where(active, float(FAULT_OF_KIND[kind]), 0.0)
    return FaultChunk(p_ref, p_offset, p_stuck, x_error, i_limit, map_factor, injected)
