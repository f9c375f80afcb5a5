"""Circuits as ordered segments and the quasi-steady speed profile of a superbike on them.

A :class:`Track` is an ordered, closed list of :class:`Segment` (straights and corners)
read from ``sessions/tracks/<name>.json``. :func:`speed_profile` computes the classic
lap-time-simulation profile on a 1 m grid: each corner caps the speed through the
lateral-acceleration (lean) limit, a forward pass limits acceleration (traction at low
speed, power against drag towards top speed) and a backward pass limits deceleration.
Where the speed falls the rider brakes: a full-grip stop (``"hard"``) before hairpins,
tight corners and chicanes, a light trimming of speed (``"modulation"``) into fast ones.

Track file: ``{"name": "valle", "description": "...", "segments": [{"type": "straight",
"length_m": 850}, {"type": "corner", "kind": "hairpin", "radius_m": 30, "angle_deg": 150,
"label": "T1"}, ...]}``; a corner gives ``angle_deg`` or its arc ``length_m``, not both.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from typing import Any

import numpy as np

from bbw.sessions.errors import SessionsError

__all__ = [
    "CORNER_KINDS",
    "BikeLimits",
    "BrakingZone",
    "Segment",
    "SpeedProfile",
    "Track",
    "TrackError",
    "load_track",
    "parse_track",
    "speed_profile",
    "track_names",
]

#: Standard gravity, m/s².
G_MPS2 = 9.80665

#: Corner kind -> the braking style used to reach its speed ("hard" or "modulation").
CORNER_KINDS: dict[str, str] = dict.fromkeys(("hairpin", "tight", "medium", "chicane"), "hard")
CORNER_KINDS.update(dict.fromkeys(("fast", "kink"), "modulation"))

_TRACKS_PACKAGE = __package__ or "sessions"
_GRID_M = 1.0


class TrackError(SessionsError, ValueError):
    """A track name, track file, segment or bike limit that cannot be used."""


def _check_positive(name: str, value: float) -> None:
    if not (value > 0 and math.isfinite(value)):
        raise TrackError(f"{name}={value!r} must be positive and finite")


@dataclass(frozen=True)
class Segment:
    """One piece of a circuit.

    Parameters
    ----------
    kind : str
        ``"straight"`` or a corner kind from :data:`CORNER_KINDS`.
    length_m, radius_m : float
        Length and radius of the racing line, m (> 0); the radius of a straight is inf.
    label : str
        Name shown to people, e.g. ``"T1"``.
    """

    kind: str
    length_m: float
    radius_m: float = math.inf
    label: str = ""

    def __post_init__(self) -> None:
        if self.kind != "straight" and self.kind not in CORNER_KINDS:
            raise TrackError(f"kind={self.kind!r} must be 'straight' or in {sorted(CORNER_KINDS)}")
        if self.is_corner:
            _check_positive("radius_m", self.radius_m)
        elif self.radius_m != math.inf:
            raise TrackError(f"radius_m={self.radius_m!r} must be inf for a straight")
        _check_positive("length_m", self.length_m)

    @property
    def is_corner(self) -> bool:
        """Whether the segment is a corner."""
        return self.kind != "straight"

    @property
    def angle_deg(self) -> float:
        """Heading change through the segment, degrees (0 for a straight)."""
        return math.degrees(self.length_m / self.radius_m) if self.is_corner else 0.0


@dataclass(frozen=True)
class Track:
    """A closed circuit: segments in driving order, the start line at the first one.

    Parameters
    ----------
    name, description : str
        Short name (the stem of the track file) and free text.
    segments : tuple of Segment
        In driving order; the lap wraps from the last back to the first.
    """

    name: str
    segments: tuple[Segment, ...]
    description: str = ""

    def __post_init__(self) -> None:
        if not any(seg.is_corner for seg in self.segments):
            raise TrackError(f"track {self.name!r} has no corners")

    @property
    def length_m(self) -> float:
        """Lap length along the racing line, m."""
        return float(sum(seg.length_m for seg in self.segments))


@dataclass(frozen=True)
class BikeLimits:
    """Performance envelope of the bike and rider used for the speed profile.

    Parameters
    ----------
    lateral_accel_mps2 : float
        Cornering limit, m/s² (1.3 g is a lean angle of about 52°).
    drive_accel_mps2, top_speed_mps : float
        Acceleration at low speed (traction, wheelie), m/s², falling as
        ``1 - (v / top_speed)²`` (power against drag); top speed, m/s.
    brake_decel_mps2, modulation_decel_mps2 : float
        Deceleration of a full-grip stop (stoppie limit ≈ 1.3 g) and while trimming
        speed into a fast corner, m/s².
    max_modulation_s, min_speed_drop_mps : float
        A light-braking zone longer than this (s) is ridden as a hard stop; smaller speed
        drops (m/s) are made by closing the throttle, not with the brake.
    """

    lateral_accel_mps2: float = 1.3 * G_MPS2
    drive_accel_mps2: float = 0.8 * G_MPS2
    brake_decel_mps2: float = 1.3 * G_MPS2
    modulation_decel_mps2: float = 0.25 * G_MPS2
    top_speed_mps: float = 300.0 / 3.6
    max_modulation_s: float = 3.0
    min_speed_drop_mps: float = 2.0

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            _check_positive(name, value)
        if not self.modulation_decel_mps2 < self.brake_decel_mps2:
            raise TrackError(
                f"modulation_decel_mps2={self.modulation_decel_mps2!r} must be "
                f"below brake_decel_mps2={self.brake_decel_mps2!r}"
            )


@dataclass(frozen=True)
class BrakingZone:
    """A stretch of the lap where the speed profile falls.

    Parameters
    ----------
    kind : str
        ``"hard"`` (full-grip stop) or ``"modulation"`` (light trimming of speed).
    corner : str
        Label of the corner the rider brakes for.
    s_start_m, s_end_m, t_start_s, t_end_s : float
        Where (m) and when (s) braking starts and ends, from the start line.
    v_entry_mps, v_exit_mps, decel_mps2 : float
        Speed at the start and the end (m/s), deceleration in between (m/s²).
    """

    kind: str
    corner: str
    s_start_m: float
    s_end_m: float
    t_start_s: float
    t_end_s: float
    v_entry_mps: float
    v_exit_mps: float
    decel_mps2: float

    @property
    def duration_s(self) -> float:
        """Duration of the zone, s."""
        return self.t_end_s - self.t_start_s

    @property
    def speed_drop_mps(self) -> float:
        """Speed lost in the zone, m/s."""
        return self.v_entry_mps - self.v_exit_mps


@dataclass(frozen=True, eq=False)
class SpeedProfile:
    """Speed along one lap on a 1 m grid, and its braking zones.

    Parameters
    ----------
    track : str
        Track name.
    s_m, v_mps, t_s : ndarray, shape (n,)
        Distance (m) and time (s) from the start line, speed (m/s); read-only.
    lap_time_s : float
        Time to complete the lap, back to the start line, s.
    zones : tuple of BrakingZone
        Braking zones in lap order.
    """

    track: str
    s_m: np.ndarray
    v_mps: np.ndarray
    t_s: np.ndarray
    lap_time_s: float
    zones: tuple[BrakingZone, ...]


def parse_track(data: Mapping[str, Any], *, name: str | None = None) -> Track:
    """Build a :class:`Track` from the decoded JSON of a track file.

    Parameters
    ----------
    data : mapping
        ``{"name", "description", "segments": [...]}`` as described in the module.
    name : str, optional
        Name to use when ``data`` has none (the file stem).

    Raises
    ------
    TrackError
        On a missing or invalid field; the message names the segment and the field.
    """
    track_name = str(data.get("name", name or ""))
    raw = data.get("segments")
    if not isinstance(raw, list) or not raw:
        raise TrackError(f"track {track_name!r}: 'segments' must be a non-empty list")
    segments, n_corners = [], 0
    for k, item in enumerate(raw):
        where = f"track {track_name!r} segment {k}"
        if not isinstance(item, Mapping):
            raise TrackError(f"{where}: expected an object, got {item!r}")
        n_corners += item.get("type") == "corner"
        default_label = f"T{n_corners}" if item.get("type") == "corner" else f"straight {k}"
        try:
            segments.append(_parse_segment(item, default_label))
        except KeyError as exc:
            raise TrackError(f"{where}: missing field {exc}") from exc
        except (TypeError, ValueError) as exc:
            raise TrackError(f"{where}: {exc}") from exc
    return Track(
        name=track_name, segments=tuple(segments), description=str(data.get("description", ""))
    )


def _parse_segment(item: Mapping[str, Any], default_label: str) -> Segment:
    kind, label = item.get("type"), str(item.get("label", default_label))
    if kind == "straight":
        return Segment("straight", float(item["length_m"]), label=label)
    if kind != "corner":
        raise TrackError(f"type={kind!r} must be 'straight' or 'corner'")
    if ("angle_deg" in item) == ("length_m" in item):
        raise TrackError("a corner needs exactly one of 'angle_deg' and 'length_m'")
    radius_m, angle_deg = float(item["radius_m"]), float(item.get("angle_deg", 1.0))
    if not (0 < angle_deg <= 360):
        raise TrackError(f"angle_deg={angle_deg!r} must be in (0, 360]")
    length_m = float(item.get("length_m", radius_m * math.radians(angle_deg)))
    return Segment(str(item.get("kind", "")), length_m, radius_m, label)


def track_names() -> list[str]:
    """Names of the tracks shipped in ``sessions/tracks``, sorted."""
    folder = resources.files(_TRACKS_PACKAGE).joinpath("tracks")
    return sorted(
        entry.name.removesuffix(".json")
        for entry in folder.iterdir()
        if entry.is_file() and entry.name.endswith(".json")
    )


def load_track(name: str) -> Track:
    """Load a shipped track by name.

    Parameters
    ----------
    name : str
        Track name, e.g. ``"valle"``; see :func:`track_names`.

    Raises
    ------
    TrackError
        (a ValueError) if no track has that name, the message listing the known ones, or
        if its file is invalid.
    """
    known = track_names()
    if name not in known:
        raise TrackError(f"unknown track {name!r}; known tracks: {', '.join(known)}")
    text = resources.files(_TRACKS_PACKAGE).joinpath("tracks", f"{name}.json").read_text("utf-8")
    return parse_track(json.loads(text), name=name)


@lru_cache(maxsize=32)
def speed_profile(track: Track, limits: BikeLimits | None = None) -> SpeedProfile:
    """Quasi-steady speed profile of one flying lap.

    Parameters
    ----------
    track : Track
        The circuit.
    limits : BikeLimits, optional
        Performance envelope; the defaults describe a superbike.

    Returns
    -------
    SpeedProfile
        A lap in the middle of a long run (the speed at the line is periodic).

    Notes
    -----
    Corners are ridden at ``sqrt(lateral_accel * radius)``, approached at ``brake_decel``
    or, for the ``"modulation"`` kinds, at ``modulation_decel`` unless that would take
    longer than ``max_modulation_s``. Drops below ``min_speed_drop_mps`` are no zones.
    A start line inside a braking zone raises :class:`TrackError`.
    """
    limits = limits or BikeLimits()
    edges_m = np.cumsum([0.0] + [seg.length_m for seg in track.segments])
    n = max(int(round(edges_m[-1] / _GRID_M)), 2)
    ds_m = edges_m[-1] / n
    s_m = np.arange(n) * ds_m
    seg_of = np.searchsorted(edges_m, s_m, side="right") - 1
    radius_m = np.array([seg.radius_m for seg in track.segments])[seg_of]
    v_lim = np.minimum(np.sqrt(limits.lateral_accel_mps2 * radius_m), limits.top_speed_mps)
    styles = {k: CORNER_KINDS[seg.kind] for k, seg in enumerate(track.segments) if seg.is_corner}
    while True:
        gentle = np.array([styles.get(k) == "modulation" for k in range(len(track.segments))])
        decel = np.where(gentle, limits.modulation_decel_mps2, limits.brake_decel_mps2)[seg_of]
        v, gov = _passes(np.tile(v_lim, 3), np.tile(decel, 3), ds_m, limits)
        v, gov = v[n : 2 * n + 1], gov[n : 2 * n + 1] % n
        t_s = np.concatenate([[0.0], np.cumsum(2.0 * ds_m / (v[:-1] + v[1:]))])
        found = _zones(track, limits, v, t_s, gov, (seg_of, decel, ds_m))
        slow = [
            k for z, k in found if z.kind == "modulation" and z.duration_s > limits.max_modulation_s
        ]
        if not slow:
            break
        styles.update(dict.fromkeys(slow, "hard"))
    if v[1] < v[0] - 1e-9 and v[-1] < v[-2] - 1e-9:  # a braking zone across the line
        raise TrackError(f"track {track.name!r}: the start line lies in a braking zone")
    for arr in (s_m, v, t_s):
        arr.flags.writeable = False
    zones = tuple(zone for zone, _ in found)
    return SpeedProfile(track.name, s_m, v[:-1], t_s[:-1], float(t_s[-1]), zones)


def _passes(
    v_lim: np.ndarray, decel: np.ndarray, ds_m: float, limits: BikeLimits
) -> tuple[np.ndarray, np.ndarray]:
    """Backward (braking) then forward (drive) pass; returns speed and governing point."""
    m, v_b, gov = v_lim.size, v_lim.copy(), np.arange(v_lim.size)
    for i in range(m - 2, -1, -1):
        reach = math.sqrt(v_b[i + 1] ** 2 + 2.0 * decel[gov[i + 1]] * ds_m)
        if reach < v_lim[i]:
            v_b[i] = reach
            gov[i] = gov[i + 1]
    v, a0, v_top = v_b.copy(), limits.drive_accel_mps2, limits.top_speed_mps
    for i in range(m - 1):
        accel = a0 * max(0.0, 1.0 - (v[i] / v_top) ** 2)
        v[i + 1] = min(v_b[i + 1], math.sqrt(v[i] ** 2 + 2.0 * accel * ds_m))
    return v, gov


def _zones(
    track: Track, limits: BikeLimits, v: np.ndarray, t_s: np.ndarray, gov: np.ndarray, grid: tuple
) -> list[tuple[BrakingZone, int]]:
    """Runs of falling speed towards one governing point, with the segment braked for."""
    seg_of, decel, ds_m = grid
    falling = v[1:] < v[:-1] - 1e-9
    target = gov[1:]  # the point each step's end speed is braking for
    same = np.concatenate([[False], falling[:-1] & (target[1:] == target[:-1])])
    zones: list[tuple[BrakingZone, int]] = []
    for i in np.flatnonzero(falling & ~same):
        j, g = i, target[i]
        while j + 1 < falling.size and falling[j + 1] and target[j + 1] == g:
            j += 1
        if v[i] - v[j + 1] >= limits.min_speed_drop_mps:
            kind = "modulation" if decel[g] < limits.brake_decel_mps2 else "hard"
            label = track.segments[seg_of[g]].label
            s_m, t = (float(i * ds_m), float((j + 1) * ds_m)), (float(t_s[i]), float(t_s[j + 1]))
            zone = BrakingZone(kind, label, *s_m, *t, float(v[i]), float(v[j + 1]), float(decel[g]))
            zones.append((zone, int(seg_of[g])))
    return zones
