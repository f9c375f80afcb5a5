"""Is a closed-loop run bounded? The classification of ``bbw analyze robustness``.

The pressure is the plant's, ``p_true_bar`` (what the caliper gets; ``p_bar`` is the
reading the controller accepted). A run is bounded (:func:`classify`) when all of these
hold:

1. every telemetry value is finite;
2. the pressure never exceeds the highest reference of the run plus
   :data:`PRESSURE_MARGIN_BAR` (2 bar). An unstable loop runs to the actuator's own
   limit, the static pressure of the current limit (about 47 bar at 10 A, 28 bar at
   6 A), far above this bound, so a divergence cannot pass. A stable loop that meets
   the 2 % overshoot target stays within 0.3 bar of a 13.5 bar stop, and the worst
   excess measured on the nominal plant (the event after a knock-off, 1.1 bar over
   10 bar) stays inside. The hardest stop of ``sharp-braking`` (13.5 bar) plus 2 bar
   is past the top of the 0-15 bar range of a racing front brake (docs/design.md §3): beyond
   it the caliper brakes harder than the rider asked by more than any tracking error,
   whatever the cause (an instability or a badly damped transient);
3. no sustained oscillation at the end of a hold or rest. The windows are the last
   half (at most :data:`END_WINDOW_MAX_S`, 0.5 s) of every stretch of at least
   :data:`MIN_SEGMENT_S` (0.2 s) where the reference is constant (holds, and rests at
   0 bar): the 60 ms settling target has long passed there, so what still moves is
   not a transient. In each window

   - the current command must not reach both ``+`` and ``-``
     :data:`LIMIT_FRACTION` (95 %) of the plant's current limit. Holding a pressure
     needs the static current (2-3.5 A over these plants) and retracting a small
     negative one; both signs at the limit is bang-bang: a ±limit limit cycle;
   - the pressure's oscillation amplitude (half its peak-to-peak after removing a
     straight-line trend, so that a slow drift is not counted; for a sinusoid of two
     periods or more in the window that is its amplitude within 15 %) must stay below
     :data:`OSCILLATION_BOUND_BAR` (0.5 bar). That is the amplitude of the ``sweep``
     test signal the loop is specified on: a self-sustained oscillation that large
     would be as large as what the rider modulates on purpose.

:func:`detected_faults` gives the faults the supervisor flagged during a run; they are
reported beside the verdict, not part of it. :func:`map_change_detected` tells apart the
one flag a healthy plant can rightly raise: a map change flagged while the plant's map
really differs from the one it started the run with (the ``knock-off`` scenario's
knocked-back pads), which is the supervisor doing its job, not a false alarm.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from bbw.core.simulation import PRESSURE_RATE_HZ
from bbw.core.supervisor import FAULT_MAP
from bbw.core.telemetry import COLUMNS, Telemetry

__all__ = [
    "END_WINDOW_MAX_S",
    "LIMIT_FRACTION",
    "MIN_SEGMENT_S",
    "OSCILLATION_BOUND_BAR",
    "PRESSURE_MARGIN_BAR",
    "Boundedness",
    "classify",
    "detected_faults",
    "end_windows",
    "map_change_detected",
    "oscillation_amplitude_bar",
]

#: Allowed excess of the pressure over the highest reference of the run, bar.
PRESSURE_MARGIN_BAR = 2.0
#: Largest oscillation amplitude at the end of a hold or rest, bar.
OSCILLATION_BOUND_BAR = 0.5
#: Share of the current limit that counts as "at the limit".
LIMIT_FRACTION = 0.95
#: Shortest stretch of constant reference that is checked for an oscillation, s.
MIN_SEGMENT_S = 0.2
#: Longest end window of such a stretch, s.
END_WINDOW_MAX_S = 0.5
#: Two reference samples closer than this are the same reference, bar.
_CONSTANT_TOLERANCE_BAR = 1e-6


@dataclass(frozen=True)
class Boundedness:
    """The verdict of :func:`classify` on one run.

    Attributes
    ----------
    bounded : bool
        All the checks of the module docstring passed.
    reasons : tuple of str
        One line per failed check (empty when bounded).
    max_p_bar : float
        Highest plant pressure of the run, bar (NaN with non-finite telemetry).
    p_bound_bar : float
        The bound it was held to, bar.
    max_oscillation_bar : float
        Largest oscillation amplitude of the plant pressure over the end windows, bar
        (0 without windows).
    limit_cycles : int
        End windows where the current command reached both limits.
    """

    bounded: bool
    reasons: tuple[str, ...]
    max_p_bar: float
    p_bound_bar: float
    max_oscillation_bar: float
    limit_cycles: int

    @property
    def failed_checks(self) -> tuple[str, ...]:
        """Which checks failed: ``"non_finite"``, ``"over_pressure"``,
        ``"limit_cycle"``, ``"oscillation"``."""
        if math.isnan(self.max_p_bar):
            return ("non_finite",)
        flags = {"over_pressure": self.max_p_bar > self.p_bound_bar,
                 "limit_cycle": self.limit_cycles > 0,
                 "oscillation": self.max_oscillation_bar >= OSCILLATION_BOUND_BAR}
        return tuple(name for name, failed in flags.items() if failed)

    def as_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "reasons": list(self.reasons)}


def end_windows(p_ref_bar: np.ndarray, *, rate_hz: float = PRESSURE_RATE_HZ) -> list[slice]:
    """The end windows of the constant stretches of ``p_ref_bar`` (sampled at ``rate_hz``).

    A stretch is a run of samples each within 1e-6 bar of the previous, at least
    :data:`MIN_SEGMENT_S` long; its window is its last half, at most
    :data:`END_WINDOW_MAX_S`. Returns index slices in time order.
    """
    p = np.asarray(p_ref_bar, dtype=float)
    if p.size == 0:
        return []
    breaks = np.flatnonzero(np.abs(np.diff(p)) > _CONSTANT_TOLERANCE_BAR) + 1
    edges = np.concatenate([[0], breaks, [p.size]])
    min_len = MIN_SEGMENT_S * rate_hz
    max_window = int(round(END_WINDOW_MAX_S * rate_hz))
    windows = []
    for start, stop in zip(edges[:-1], edges[1:], strict=True):
        length = int(stop - start)
        if length >= min_len:
            windows.append(slice(int(stop) - min(length // 2, max_window), int(stop)))
    return windows


def oscillation_amplitude_bar(p_bar: np.ndarray) -> float:
    """Half the peak-to-peak of ``p_bar`` after removing its least-squares line, bar."""
    p = np.asarray(p_bar, dtype=float)
    if p.size < 3:
        return 0.0
    t = np.arange(p.size, dtype=float)
    residual = p - np.polyval(np.polyfit(t, p, 1), t)
    return float(np.ptp(residual) / 2)


def classify(
    telemetry: Telemetry, *, current_limit_a: float, rate_hz: float = PRESSURE_RATE_HZ
) -> Boundedness:
    """Is the run bounded (module docstring)?

    Parameters
    ----------
    telemetry : Telemetry
        The run, one row per pressure-loop tick.
    current_limit_a : float
        The plant's current limit, A.
    rate_hz : float
        Rate of the telemetry rows, Hz.

    Returns
    -------
    Boundedness
    """
    if not (current_limit_a > 0):
        raise ValueError(f"current_limit_a={current_limit_a} must be positive")
    p_ref, p, i_ref, t = (telemetry[c] for c in ("p_ref_bar", "p_true_bar", "i_ref_a", "t_s"))
    p_bound = float(np.max(p_ref, initial=0.0)) + PRESSURE_MARGIN_BAR
    finite = np.isfinite(telemetry.data)
    if not finite.all():
        bad = [name for name, ok in zip(COLUMNS, finite.all(axis=0), strict=True) if not ok]
        first = float(t[int(np.argmin(finite.all(axis=1)))])
        return Boundedness(False, (f"non-finite {', '.join(bad)} from t={first:.3f} s",),
                           float("nan"), p_bound, float("nan"), 0)
    reasons = []
    k_max = int(np.argmax(p))
    max_p = float(p[k_max])
    if max_p > p_bound:
        reasons.append(f"pressure {max_p:.3g} bar at t={t[k_max]:.3f} s above the bound "
                       f"{p_bound:.3g} bar (peak reference + {PRESSURE_MARGIN_BAR:g} bar)")
    at_limit = LIMIT_FRACTION * current_limit_a
    max_osc, cycles = 0.0, 0
    for w in end_windows(p_ref, rate_hz=rate_hz):
        span = (f"{t[w.start]:.2f}-{t[w.stop - 1] + 1 / rate_hz:.2f} s (reference "
                f"{p_ref[w.start]:.3g} bar)")
        if np.max(i_ref[w]) >= at_limit and np.min(i_ref[w]) <= -at_limit:
            cycles += 1
            reasons.append(f"current limit cycle (+-{current_limit_a:.3g} A) in {span}")
        amplitude = oscillation_amplitude_bar(p[w])
        max_osc = max(max_osc, amplitude)
        if amplitude >= OSCILLATION_BOUND_BAR:
            reasons.append(f"pressure oscillation {amplitude:.3g} bar (bound "
                           f"{OSCILLATION_BOUND_BAR:g} bar) in {span}")
    return Boundedness(not reasons, tuple(reasons), max_p, p_bound, max_osc, cycles)


def detected_faults(telemetry: Telemetry) -> int:
    """The mask (:data:`bbw.core.supervisor.FAULT_BITS`) of every fault the supervisor
    flagged during the run (0 for none; non-finite entries are skipped)."""
    fault = telemetry["fault"]
    return int(np.bitwise_or.reduce(fault[np.isfinite(fault)].astype(np.int64), initial=0))


def map_change_detected(telemetry: Telemetry, hold_s: float) -> bool:
    """Was every map-change fault of the run flagged while the plant's map differed from
    its first tick's, or within ``hold_s`` (``supervisor.hold_s``, how long a fault stays
    active after its evidence) after it? Then the supervisor saw a real change of the
    plant, and ``False`` when no map change was flagged or one was flagged on an unchanged
    map (a false alarm). Real data carries no true map (NaN): nothing is excused there.

    The comparison with the first tick's map suits runs whose map changes in steps and
    comes back (the ``knock-off`` scenario, the only one of the campaign's scenarios whose
    map changes). Under a continuous drift (a ``stint``'s temperature and wear) nearly
    every tick differs from the first, so nearly every flag would be excused: do not use it
    there."""
    fault = telemetry["fault"]
    flagged = np.isfinite(fault) & ((np.nan_to_num(fault).astype(np.int64) & FAULT_MAP) != 0)
    if not flagged.any():
        return False
    a, b = telemetry["a_true_bar_per_mm2"], telemetry["b_true_bar_per_mm"]
    changed = (a != a[0]) | (b != b[0])  # NaN compares unequal: no excuse on real data
    changed &= np.isfinite(a) & np.isfinite(b)
    hold_ticks = int(math.ceil(hold_s * PRESSURE_RATE_HZ))
    # a tick is excused if the map differed at it or at any of the hold_ticks before it
    excused = np.convolve(changed.astype(np.int64), np.ones(hold_ticks + 1, dtype=np.int64))
    return bool(np.all(excused[: len(changed)][flagged] > 0))
