"""Synthetic brake-lever pressure references for laps and stints of a circuit.

Each braking zone of the track's speed profile (:func:`bbw.sessions.circuit.speed_profile`)
becomes one lever application:

- a **hard** stop at the end of a straight: the lever is pulled to 10–14 bar in
  140–250 ms (10–90 % in 110–200 ms), held while the bike slows (easing off a little as
  speed falls, with small fluctuations of the rider's hand), then released progressively
  into the apex (trail braking);
- a **modulation** into a fast corner: 1–4 bar reached in 200–500 ms with smooth ramps
  and a gentle wave while the rider trims the line.

The front brake is modelled as ``decel = p_ref / bar_per_mps2``, with
:data:`HARD_PEAK_NOMINAL_BAR` at the bike's full-grip deceleration, and each application
carries the pressure-time area that takes off its zone's speed drop: a rider who brakes
harder brakes for less time and starts later. Between applications the lever is released
and ``p_ref_bar`` is exactly 0. All randomness comes from the ``rng`` passed in.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from bbw.core.first_order_filter import first_order_filter
from bbw.sessions.circuit import (
    BikeLimits,
    BrakingZone,
    SpeedProfile,
    Track,
    load_track,
    speed_profile,
)
from bbw.sessions.errors import SessionsError

__all__ = [
    "HARD_PEAK_NOMINAL_BAR",
    "LapGenError",
    "LapLever",
    "LapTrace",
    "LeverEvent",
    "Rider",
    "generate_lap",
    "generate_stint",
    "get_rider",
    "iter_stint",
    "iter_stint_levers",
    "lap_sample_times_s",
    "profile_at",
    "riders",
    "stint_lap_times_s",
]

#: Lever pressure of a nominal full-grip stop (the bike's ``brake_decel_mps2``), bar.
HARD_PEAK_NOMINAL_BAR = 12.0
_HARD_LEVEL_BAR = (10.5, 13.0)  # hold level: grip limit above, "hard" below
_MOD_LEVEL_BAR = (1.3, 3.0)  # the wave rides up to +20 % on top
_HARD_RAMP_S = (0.14, 0.25)  # 0 -> hold level; 10-90 % takes 0.78 of it
_MOD_RAMP_S = (0.20, 0.50)
_MIN_GAP_S = 0.25  # lever fully released between two applications
_EDGE_S = 0.05  # no application touches the start line
_NOISE_CUTOFF_HZ = 15.0  # bandwidth of the rider's hand tremor
_NOISE_FULL_BAR = 0.5  # the noise fades in over the first 0.5 bar of an application
_RAMP_ROUNDING = 0.1  # hard ramp: 0 is linear, 1 has zero slope at both ends


class LapGenError(SessionsError, ValueError):
    """A rider, lap or stint request that cannot be generated."""


@dataclass(frozen=True)
class Rider:
    """How a rider uses the front brake.

    Parameters
    ----------
    name : str
        Rider name.
    brake_gain : float
        Pressure relative to the nominal rider (1.0), in [0.8, 1.2]; harder braking also
        means a later, shorter stop and a slightly quicker lap.
    onset_ms : float
        Typical time to pull the lever from 0 to the hold level in a hard stop, ms, in
        [100, 250]; fast corners take about twice as long.
    trail_off : float
        Trail-braking tendency in [0, 1]: 0 releases in about 0.3 s, 1 carries the brake
        for about 1.5 s towards the apex.
    noise_bar : float
        Standard deviation of the lever noise while braking, bar, in [0, 0.3].
    """

    name: str
    brake_gain: float = 1.0
    onset_ms: float = 180.0
    trail_off: float = 0.5
    noise_bar: float = 0.05

    def __post_init__(self) -> None:
        checks = {
            "brake_gain": (self.brake_gain, 0.8, 1.2),
            "onset_ms": (self.onset_ms, 100.0, 250.0),
            "trail_off": (self.trail_off, 0.0, 1.0),
            "noise_bar": (self.noise_bar, 0.0, 0.3),
        }
        for field, (value, low, high) in checks.items():
            if not (low <= value <= high):
                raise LapGenError(f"{field}={value!r} must be in [{low}, {high}]")


class LeverEvent(NamedTuple):
    """One lever application: ``(t_start_s, t_end_s, kind, peak_bar)``.

    Parameters
    ----------
    t_start_s, t_end_s : float
        Bounds of the application, s from the start line; ``p_ref_bar`` is 0 outside.
    kind : str
        ``"hard"`` (straight-end stop) or ``"modulation"`` (fast corner).
    peak_bar : float
        Largest ``p_ref_bar`` inside the application, bar.
    """

    t_start_s: float
    t_end_s: float
    kind: str
    peak_bar: float


@dataclass(frozen=True, eq=False)
class LapTrace:
    """Lever pressure reference of one lap.

    Parameters
    ----------
    t_s, p_ref_bar : ndarray, shape (n,)
        Uniform sample times from the start line (s) and requested front-brake pressure
        (bar, >= 0); read-only.
    braking_events : list of LeverEvent
        Lever applications in time order.
    lap_time_s : float
        Lap time, s; the trace covers ``[0, lap_time_s)``.
    track, rider : str
        Track and rider names.
    lap_index : int
        Lap number within the stint, from 0.
    distance_m, speed_m_per_s : ndarray, shape (n,)
        Distance from the start line (m) and speed (m/s) at ``t_s``, from the track's
        speed profile stretched to this lap's time; read-only.
    """

    t_s: np.ndarray
    p_ref_bar: np.ndarray
    braking_events: list[LeverEvent]
    lap_time_s: float
    track: str
    lap_index: int
    rider: str
    distance_m: np.ndarray
    speed_m_per_s: np.ndarray

    def __post_init__(self) -> None:
        shapes = {a.shape for a in (self.t_s, self.p_ref_bar, self.distance_m, self.speed_m_per_s)}
        if len(shapes) != 1 or self.t_s.ndim != 1:
            raise LapGenError(
                f"t_s, p_ref_bar, distance_m and speed_m_per_s have shapes {sorted(shapes)}: "
                "they must be equal and one-dimensional"
            )
        for values in (self.t_s, self.p_ref_bar, self.distance_m, self.speed_m_per_s):
            values.flags.writeable = False

    @property
    def rate_hz(self) -> float:
        """Sample rate, Hz."""
        return float(1.0 / (self.t_s[1] - self.t_s[0]))

    def metadata(self) -> dict[str, str]:
        """String values for the ``bbw.lap`` metadata record of a lever file; ``lap_time_s``
        lets a reader map the lap's time to the track's distance exactly."""
        return {
            "track": self.track, "lap": str(self.lap_index), "rider": self.rider,
            "lap_time_s": f"{self.lap_time_s:.6f}",
        }


_RIDERS = (
    Rider("Marchetti", brake_gain=1.04, onset_ms=140.0, trail_off=0.75, noise_bar=0.04),
    Rider("Lindqvist", brake_gain=0.98, onset_ms=180.0, trail_off=0.45, noise_bar=0.03),
    Rider("Okafor", brake_gain=0.92, onset_ms=225.0, trail_off=0.2, noise_bar=0.08),
)


def riders() -> tuple[Rider, ...]:
    """The predefined riders: a late, hard braker, a smooth one and a cautious rookie."""
    return _RIDERS


def get_rider(name: str) -> Rider:
    """Predefined rider by name; :class:`LapGenError` listing the known names otherwise."""
    for rider in _RIDERS:
        if rider.name == name:
            return rider
    known = ", ".join(r.name for r in _RIDERS)
    raise LapGenError(f"unknown rider {name!r}; known riders: {known}")


@dataclass(frozen=True)
class _Plan:
    """Shape of one application; times in s from the lap start, pressures in bar."""

    kind: str
    t_start_s: float
    ramp_s: float
    hold_s: float
    release_s: float
    level_bar: float
    drift: float  # fraction the hold level eases off by its end
    waves: tuple[tuple[float, float, float], ...]  # (frequency Hz, amplitude bar, phase rad)
    release_exp: float  # hard release (1 - u) ** exp; modulation releases on a cosine

    @property
    def t_end_s(self) -> float:
        return self.t_start_s + self.ramp_s + self.hold_s + self.release_s


def generate_lap(
    track: Track | str,
    *,
    lap_index: int,
    rider: Rider,
    rng: np.random.Generator,
    rate_hz: float = 500.0,
    limits: BikeLimits | None = None,
) -> LapTrace:
    """Lever pressure reference of one flying lap.

    Parameters
    ----------
    track : Track or str
        The circuit, or the name of a shipped one.
    lap_index : int
        Lap number within the stint, from 0 (recorded; does not change the shape).
    rider : Rider
        Who rides.
    rng : numpy.random.Generator
        Source of the lap-to-lap variation (peaks, timing, durations, noise).
    rate_hz : float
        Sample rate, Hz, >= 50.
    limits : BikeLimits, optional
        Bike envelope for the speed profile; the default superbike when omitted.

    Returns
    -------
    LapTrace
    """
    if isinstance(track, str):
        track = load_track(track)
    if not (isinstance(lap_index, int) and lap_index >= 0):
        raise LapGenError(f"lap_index={lap_index!r} must be a non-negative integer")
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng={rng!r} must be a numpy.random.Generator")
    profile, bar_per_mps2 = _lap_setup(track, rate_hz, limits)
    lever = _lever(profile, rider, rng, rate_hz, bar_per_mps2)
    return _trace(lever, profile, track, lap_index, rider)


def _trace(lever: LapLever, profile: SpeedProfile, track: Track, lap_index: int,
           rider: Rider) -> LapTrace:
    """The :class:`LapTrace` of a lap's lever: its distance and speed on ``profile``."""
    distance_m, speed_m_per_s = profile_at(profile, lever.t_s, lever.lap_time_s)
    return LapTrace(
        lever.t_s, lever.p_ref_bar, lever.braking_events, lever.lap_time_s, track.name,
        lap_index, rider.name, distance_m, speed_m_per_s,
    )


class LapLever(NamedTuple):
    """The lever of one lap: the :class:`LapTrace` without its distance and speed (what
    a simulated run of the lap needs); the same values as :func:`generate_lap`'s."""

    t_s: np.ndarray
    p_ref_bar: np.ndarray
    braking_events: list[LeverEvent]
    lap_time_s: float


def _lap_setup(
    track: Track, rate_hz: float, limits: BikeLimits | None
) -> tuple[SpeedProfile, float]:
    """The speed profile of the laps and the lever's bar per m/s^2 of deceleration;
    :class:`LapGenError` for a bad ``rate_hz``."""
    if not (rate_hz >= 50.0 and math.isfinite(rate_hz)):
        raise LapGenError(f"rate_hz={rate_hz!r} must be a finite number >= 50")
    limits = limits or BikeLimits()
    return speed_profile(track, limits), HARD_PEAK_NOMINAL_BAR / limits.brake_decel_mps2


def _lever(profile: SpeedProfile, rider: Rider, rng: np.random.Generator, rate_hz: float,
           bar_per_mps2: float) -> LapLever:
    """One lap's lever drawn from ``rng`` (the draws of :func:`generate_lap`, in order)."""
    scale = _lap_time_scale(rider, rng)
    lap_time_s = profile.lap_time_s * scale
    plans = [_plan(zone, scale, rider, rng, bar_per_mps2) for zone in profile.zones]
    plans = _separate(sorted(plans, key=lambda p: p.t_start_s), lap_time_s)

    t_s = lap_sample_times_s(lap_time_s, rate_hz)
    n = len(t_s)
    beta = math.exp(-2.0 * math.pi * _NOISE_CUTOFF_HZ / rate_hz)
    noise = first_order_filter(rng.standard_normal(n), beta, gain=1.0 - beta)
    noise *= rider.noise_bar / math.sqrt((1.0 - beta) / (1.0 + beta))  # unit variance first
    p_ref_bar = np.zeros(n)
    events: list[LeverEvent] = []
    for plan in plans:
        i0, i1 = np.searchsorted(t_s, [plan.t_start_s, plan.t_end_s], side="right")
        clean = _shape(plan, t_s[i0:i1] - plan.t_start_s)
        fade = np.minimum(clean / _NOISE_FULL_BAR, 1.0)
        p_ref_bar[i0:i1] = np.maximum(clean + fade * noise[i0:i1], 0.0)
        peak_bar = float(p_ref_bar[i0:i1].max()) if i1 > i0 else 0.0
        events.append(LeverEvent(plan.t_start_s, plan.t_end_s, plan.kind, peak_bar))
    return LapLever(t_s, p_ref_bar, events, float(lap_time_s))


def _lap_time_scale(rider: Rider, rng: np.random.Generator) -> float:
    """The lap's time over the profile's, the first draw of a lap from its ``rng``: a
    harder braker laps a little quicker; the rest is lap-to-lap spread."""
    spread = _clip(rng.normal(0.0, 0.004), -0.01, 0.01)
    return 1.0 + 0.1 * (1.0 - rider.brake_gain) + spread


def lap_sample_times_s(lap_time_s: float, rate_hz: float) -> np.ndarray:
    """Sample times (s) of a lap trace of ``lap_time_s`` at ``rate_hz``: ``LapTrace.t_s``."""
    return np.arange(int(round(lap_time_s * rate_hz))) / rate_hz


def profile_at(
    profile: SpeedProfile, t_s: np.ndarray, lap_time_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Distance (m) and speed (m/s) at ``t_s`` of a lap ridden on ``profile`` in ``lap_time_s``.

    A lap of :func:`generate_lap` is the profile with its time stretched by
    ``lap_time_s / profile.lap_time_s`` (and its speed shrunk by the same factor).
    """
    scale = lap_time_s / profile.lap_time_s
    t_profile_s = np.append(profile.t_s, profile.lap_time_s)
    s_m = np.append(profile.s_m, profile.s_m[-1] + (profile.s_m[1] - profile.s_m[0]))
    v_mps = np.append(profile.v_mps, profile.v_mps[0])
    tau_s = np.asarray(t_s, dtype=float) / scale
    return np.interp(tau_s, t_profile_s, s_m), np.interp(tau_s, t_profile_s, v_mps) / scale


def generate_stint(
    track: Track | str,
    *,
    laps: int,
    rider: Rider,
    seed: int,
    rate_hz: float = 500.0,
    limits: BikeLimits | None = None,
) -> list[LapTrace]:
    """Consecutive flying laps of one rider, reproducible from ``seed``: the laps of
    :func:`iter_stint` in a list.

    Parameters
    ----------
    track : Track or str
        The circuit, or the name of a shipped one.
    laps : int
        Number of laps, >= 1.
    rider : Rider
        Who rides.
    seed : int
        Seed of the stint; lap ``k`` draws from the ``k``-th child of
        ``numpy.random.SeedSequence(seed)``, so a lap does not depend on how many follow.
    rate_hz : float
        Sample rate, Hz, >= 50.
    limits : BikeLimits, optional
        Bike envelope for the speed profile.

    Returns
    -------
    list of LapTrace
    """
    return list(iter_stint(track, laps=laps, rider=rider, seed=seed, rate_hz=rate_hz,
                           limits=limits))


def iter_stint(
    track: Track | str,
    *,
    laps: int,
    rider: Rider,
    seed: int,
    rate_hz: float = 500.0,
    limits: BikeLimits | None = None,
) -> Iterator[LapTrace]:
    """The laps of :func:`generate_stint`, each generated when it is asked for (a long
    stint holds one lap at a time). The arguments are checked at the call."""
    track, rngs = _stint_start(track, laps, seed)
    profile, bar_per_mps2 = _lap_setup(track, rate_hz, limits)
    return (_trace(_lever(profile, rider, g, rate_hz, bar_per_mps2), profile, track, k, rider)
            for k, g in enumerate(rngs))


def iter_stint_levers(
    track: Track | str,
    *,
    laps: int,
    rider: Rider,
    seed: int,
    rate_hz: float = 500.0,
    limits: BikeLimits | None = None,
) -> Iterator[LapLever]:
    """The levers of the laps of :func:`iter_stint` (the same values), without their
    distance and speed, which are not computed: what a simulated stint needs. The
    arguments are checked at the call."""
    track, rngs = _stint_start(track, laps, seed)
    profile, bar_per_mps2 = _lap_setup(track, rate_hz, limits)
    return (_lever(profile, rider, g, rate_hz, bar_per_mps2) for g in rngs)


def stint_lap_times_s(
    track: Track | str, *, laps: int, rider: Rider, seed: int, limits: BikeLimits | None = None
) -> list[float]:
    """Lap times (s) of the laps :func:`generate_stint` gives, without generating them."""
    track, rngs = _stint_start(track, laps, seed)
    lap_time_s = speed_profile(track, limits or BikeLimits()).lap_time_s
    return [float(lap_time_s * _lap_time_scale(rider, g)) for g in rngs]


def _stint_start(
    track: Track | str, laps: int, seed: int
) -> tuple[Track, list[np.random.Generator]]:
    """The stint's track (loaded by name) and the generators of its laps: lap ``k``
    draws from the ``k``-th child seed."""
    if not (isinstance(laps, int) and laps >= 1):
        raise LapGenError(f"laps={laps!r} must be a positive integer")
    rngs = [np.random.default_rng(c) for c in np.random.SeedSequence(seed).spawn(laps)]
    return (load_track(track) if isinstance(track, str) else track), rngs


def _clip(value: float, low: float, high: float) -> float:
    """``value`` clipped to ``[low, high]`` (``numpy.clip`` of one number, without its
    per-call cost)."""
    return float(min(max(value, low), high))


def _plan(
    zone: BrakingZone, scale: float, rider: Rider, rng: np.random.Generator, bar_per_mps2: float
) -> _Plan:
    """Draw one application whose pressure-time area removes the zone's speed drop."""
    area = zone.speed_drop_mps * bar_per_mps2  # bar*s
    nominal_bar = bar_per_mps2 * zone.decel_mps2 * rider.brake_gain
    jitter = rng.standard_normal(4)
    if zone.kind == "hard":
        level = _clip(nominal_bar * (1.0 + 0.035 * jitter[0]), *_HARD_LEVEL_BAR)
        ramp_s = _clip(rider.onset_ms / 1e3 * math.exp(0.1 * jitter[1]), *_HARD_RAMP_S)
        trail_s = (0.3 + 1.2 * rider.trail_off) * math.exp(0.15 * jitter[2])
        release_s = _clip(trail_s, 0.2, 2.0)
        drift = _clip(0.08 + 0.04 * jitter[3], 0.0, 0.18)
        exp = float(rng.uniform(1.3, 1.8))
        waves = tuple(
            (float(f), float(a) * level, float(ph))
            for f, a, ph in zip(
                rng.uniform(1.2, 3.5, 2),
                rng.uniform(0.006, 0.015, 2),
                rng.uniform(0.0, 2.0 * math.pi, 2),
                strict=True,
            )
        )
        ramp_area = 0.5 * level * ramp_s
        release_area = level * (1.0 - drift) * release_s / (exp + 1.0)
        hold_s = max(0.15, (area - ramp_area - release_area) / (level * (1.0 - 0.5 * drift)))
        # Half of the release happens before the corner entry of the profile.
        t_start_s = zone.t_end_s * scale - (ramp_s + hold_s + 0.5 * release_s)
        t_start_s += 0.03 * float(rng.standard_normal())
        return _Plan("hard", t_start_s, ramp_s, hold_s, release_s, level, drift, waves, exp)
    level = _clip(nominal_bar * math.exp(0.12 * jitter[0]), *_MOD_LEVEL_BAR)
    ramp_s = _clip(2e-3 * rider.onset_ms * math.exp(0.15 * jitter[1]), *_MOD_RAMP_S)
    release_s = _clip(rng.uniform(0.25, 0.45) * (0.8 + 0.4 * rider.trail_off), *_MOD_RAMP_S)
    waves = ((float(rng.uniform(0.5, 1.4)), float(rng.uniform(0.08, 0.2)) * level, 0.0),)
    hold_s = max(0.2, area / level - 0.5 * (ramp_s + release_s))
    t_mid_s = 0.5 * (zone.t_start_s + zone.t_end_s) * scale + 0.06 * float(jitter[2])
    t_start_s = t_mid_s - 0.5 * (ramp_s + hold_s + release_s)
    return _Plan("modulation", t_start_s, ramp_s, hold_s, release_s, level, 0.0, waves, 1.0)


def _separate(plans: list[_Plan], lap_time_s: float) -> list[_Plan]:
    """Keep applications inside the lap and at least ``_MIN_GAP_S`` apart."""
    out: list[_Plan] = []
    for plan in plans:
        start_min = out[-1].t_end_s + _MIN_GAP_S if out else _EDGE_S
        if out and plan.t_start_s < start_min:  # shorten the previous release first
            cut = start_min - plan.t_start_s
            out[-1] = replace(out[-1], release_s=max(0.1, out[-1].release_s - cut))
            start_min = out[-1].t_end_s + _MIN_GAP_S
        if plan.t_start_s < start_min:
            plan = replace(plan, t_start_s=start_min)
        overrun = plan.t_end_s - (lap_time_s - _EDGE_S)
        if overrun > 0:
            plan = replace(plan, hold_s=max(0.05, plan.hold_s - overrun))
            if plan.t_end_s > lap_time_s - _EDGE_S:
                continue
        out.append(plan)
    return out


def _shape(plan: _Plan, tau_s: np.ndarray) -> np.ndarray:
    """Noise-free pressure of ``plan`` at ``tau_s`` s after its start (increasing), bar;
    0 at both ends. Each phase (ramp, hold, release) is evaluated on its samples only."""
    t_release = plan.ramp_s + plan.hold_s

    def held(tau: np.ndarray) -> np.ndarray:
        th = tau - plan.ramp_s
        p = plan.level_bar * (1.0 - plan.drift * th / plan.hold_s)
        for f_hz, a_bar, ph in plan.waves:
            p = p + a_bar * (np.sin(2.0 * np.pi * f_hz * th + ph) - math.sin(ph))
        return p

    holding, releasing = np.searchsorted(tau_s, [plan.ramp_s, t_release])  # tau < ramp: rise
    u_rise = np.clip(tau_s[:holding] / plan.ramp_s, 0.0, 1.0)
    u_rel = np.clip((tau_s[releasing:] - t_release) / plan.release_s, 0.0, 1.0)
    p_end = float(held(np.array([t_release]))[0])
    if plan.kind == "hard":
        rise = u_rise - _RAMP_ROUNDING * np.sin(2.0 * np.pi * u_rise) / (2.0 * np.pi)
        release = (1.0 - u_rel) ** plan.release_exp
    else:
        rise = 0.5 * (1.0 - np.cos(np.pi * u_rise))
        release = 0.5 * (1.0 + np.cos(np.pi * u_rel))
    p = np.concatenate([plan.level_bar * rise, held(tau_s[holding:releasing]), p_end * release])
    return np.maximum(p, 0.0)
