"""What a lap (a lever reference) must be: the limits and checks every reader and writer
of lever files applies (docs/files.md §1.3).

A lap has at least :data:`MIN_SAMPLES` samples over at least :data:`MIN_DURATION_S`,
finite, strictly increasing times at a median rate of at least :data:`MIN_RATE_HZ`,
requests in [0, :data:`P_REF_MAX_BAR`] bar and, if it has one, a finite, non-negative,
non-decreasing ``distance_m``; a file of one is also at most :class:`LapLimits` long
(``max_lap_s``, :data:`MAX_SAMPLES`), checked chunk by chunk while it is read.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from bbw.core.params import SupervisorParams

__all__ = [
    "MAX_LAP_S",
    "MAX_SAMPLES",
    "MIN_DURATION_S",
    "MIN_RATE_HZ",
    "MIN_SAMPLES",
    "P_REF_MAX_BAR",
    "LapLimits",
    "distance_problem",
    "first_index",
    "pressure_problem",
    "sample_problem",
    "time_problem",
]

#: Lowest accepted median sample rate of a lever reference [Hz].
MIN_RATE_HZ = 50.0
#: Shortest lap [s]: less is not a lap (a 0.02 s file of 3 samples was once accepted).
MIN_DURATION_S = 1.0
#: Fewest samples a lever reference can have: a second at the lowest rate.
MIN_SAMPLES = int(MIN_DURATION_S * MIN_RATE_HZ)
#: Longest lap read by default [s] (the service's ``BBW_MAX_LAP_S`` passes its own).
MAX_LAP_S = 3600.0
#: Most samples a lap file may hold (and most rows of its measured telemetry): an hour
#: at 555 Hz, half an hour at 1 kHz (~50 MB of columns).
MAX_SAMPLES = 2_000_000
#: Highest lever request a lap may hold [bar]: the top of the range of the supervisor's
#: ``max_reference_bar`` (a request above it is a glitch at any setting).
P_REF_MAX_BAR: float = {
    f.name: f for f in dataclasses.fields(SupervisorParams)
}["max_reference_bar"].metadata["hi"]

_RATE_TOLERANCE = 1e-6  # relative: 50 Hz sampled with float jitter is still 50 Hz


def first_index(mask: np.ndarray) -> int | None:
    hits = np.flatnonzero(mask)
    return int(hits[0]) if hits.size else None


def time_problem(t_s: np.ndarray, first: int = 0, t_before_s: float | None = None) -> str | None:
    """Non-finite or non-increasing times among samples ``first...`` (after ``t_before_s``)."""
    k = first_index(~np.isfinite(t_s))
    if k is not None:
        return f"t_s[{first + k}]={float(t_s[k])!r} is not finite"
    t = t_s if t_before_s is None else np.concatenate([[t_before_s], t_s])
    k = first_index(np.diff(t) <= 0.0)
    if k is not None:
        k_here = k if t_before_s is None else k - 1
        after_s, before_s = float(t[k + 1]), float(t[k])
        return (
            f"time does not increase at sample {first + k_here + 1}: t_s={after_s!r} after"
            f" {before_s!r}"
        )
    return None


def pressure_problem(t_s: np.ndarray, p_ref_bar: np.ndarray, first: int = 0) -> str | None:
    k = first_index(~np.isfinite(p_ref_bar))
    if k is not None:
        return f"p_ref_bar[{first + k}]={float(p_ref_bar[k])!r} is not finite"
    k = first_index((p_ref_bar < 0.0) | (p_ref_bar > P_REF_MAX_BAR))
    if k is not None:
        return (
            f"p_ref_bar[{first + k}]={float(p_ref_bar[k])!r} bar at t_s={float(t_s[k])!r} s"
            f" is outside the physical range [0, {P_REF_MAX_BAR:g}] bar"
        )
    return None


def distance_problem(distance_m: np.ndarray, first: int = 0,
                      before_m: float | None = None) -> str | None:
    k = first_index(~np.isfinite(distance_m) | (distance_m < 0.0))
    if k is not None:
        return f"distance_m[{first + k}]={float(distance_m[k])!r} is not finite and >= 0"
    d = distance_m if before_m is None else np.concatenate([[before_m], distance_m])
    k = first_index(np.diff(d) < 0.0)
    if k is not None:
        k_here = k + 1 if before_m is None else k
        return (
            f"distance_m decreases at sample {first + k_here}: {float(d[k + 1])!r} m after"
            f" {float(d[k])!r} m"
        )
    return None


def sample_problem(
    t_s: np.ndarray, p_ref_bar: np.ndarray, distance_m: np.ndarray | None = None
) -> str | None:
    """What makes these samples unusable as a lever reference, or None if nothing."""
    if t_s.ndim != 1 or t_s.shape != p_ref_bar.shape:
        return f"t_s {t_s.shape} and p_ref_bar {p_ref_bar.shape} must be 1-D of the same length"
    if distance_m is not None and distance_m.shape != t_s.shape:
        return f"distance_m {distance_m.shape} must have the shape of t_s {t_s.shape}"
    too_few = f"has {len(t_s)} samples; a lap needs at least {MIN_SAMPLES}"
    if len(t_s) < 2:
        return too_few
    problem = time_problem(t_s) or pressure_problem(t_s, p_ref_bar)
    if problem is None and distance_m is not None:
        problem = distance_problem(distance_m)
    if problem is not None:
        return problem
    rate_hz = 1.0 / float(np.median(np.diff(t_s)))
    if rate_hz < MIN_RATE_HZ * (1.0 - _RATE_TOLERANCE):
        return f"median sample rate {rate_hz:.4g} Hz is below {MIN_RATE_HZ:g} Hz"
    if len(t_s) < MIN_SAMPLES:
        return too_few
    duration_s = float(t_s[-1] - t_s[0])
    if duration_s < MIN_DURATION_S:
        return f"lasts {duration_s:g} s; a lap needs at least {MIN_DURATION_S:g} s"
    return None


@dataclass(frozen=True)
class LapLimits:
    """How long a lap file may be, checked while it is read (before anything is kept).

    Attributes
    ----------
    max_lap_s : float
        Longest lap [s] (the service's ``BBW_MAX_LAP_S``).
    max_samples : int
        Most lever samples (and most measured-telemetry rows).
    """

    max_lap_s: float = MAX_LAP_S
    max_samples: int = MAX_SAMPLES

    def problem(self, t_s: np.ndarray, first: int, t_first_s: float) -> str | None:
        """What in samples ``first...`` at ``t_s`` crosses a limit (lap started at
        ``t_first_s``), or None."""
        if first + len(t_s) > self.max_samples:
            return f"holds over {self.max_samples} samples, the most a lap may have"
        k = first_index(t_s - t_first_s > self.max_lap_s)
        if k is not None:
            return (
                f"lap lasts over {self.max_lap_s:g} s (the longest accepted): sample"
                f" {first + k} is at t_s={float(t_s[k])!r} s"
            )
        return None
