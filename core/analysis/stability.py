"""Stability of the pressure loop under map and lag mismatch (paper Section V).

The controller's map and lag are off by ``a* = k1 a``, ``b* = k2 b`` (eq. (18)) and
``T_i* = k3 T_i`` (eq. (19)). With the inversion (13) in the loop, the pressure loop is
a Lur'e system: the linear part ``L`` (PI times plant) in feedback with the static
``psi(u, k1, k2)`` of eq. (21), the pressure the plant makes of the PI output ``u``.
Its sector bounds (eqs. (25), (28)) are the slopes at ``u = 0`` and ``u -> inf``,
``1/k2`` and ``1/k1``: they do not depend on ``a, b``, and for ``k1, k2`` in
``[lo, hi]`` the sector is ``[1/hi, 1/lo]``.

Circle criterion (sector ``[alpha, beta]``, ``0 < alpha < beta``): if the loop closed
with the gain ``alpha`` is stable and the Nyquist plot of ``L`` stays outside the disc
on the diameter ``[-1/alpha, -1/beta]``, the Lur'e loop is absolutely stable. ``L`` has
a pole at ``s = 0`` (``z = 1``); the loop transformation ``L / (1 + alpha L)`` is stable
with the ``alpha``-loop, so no indentation is needed, and outside the disc every point
of it is encircled as often as ``-1/alpha``: zero times. The margin is the smallest
signed distance of ``L(jw)`` from the disc (positive outside), in the Nyquist plane.

``mode="continuous"`` is Proposition 1 as the paper states it, ``L(s)`` of eq. (20);
``mode="sampled"`` is the loop as it runs: the PI at 200 Hz, the kernel's interpolation
of the position target over the five 1 kHz ticks, the inner position loop (the real PID,
current loop, mass, damping, spring, pressure force) and the hydraulic lag, at working
points over the operative range, with ``psi`` acting on the 200 Hz command (the inner
loop's unit DC gain lets it commute with the map). As in the paper, ``u >= 0`` (the
operative zone; the kernel clamps ``u`` at 0, a sector ``[0, beta]`` for ``u < 0``).
The Monte-Carlo cross-check by simulation lives in :mod:`bbw.core.analysis.monte_carlo`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from bbw.core.errors import CoreError
from bbw.core.params import Params, PlantParams
from bbw.core.position_loop import PositionController, design_position_controller
from bbw.core.rates import POSITION_SUBSTEPS as _POSITION_TICKS
from bbw.core.rates import PRESSURE_DT_S
from bbw.core.zoh import zoh

if TYPE_CHECKING:  # python-control and scipy load when a loop is analysed, not on import
    import control

__all__ = [
    "DEFAULT_SECTOR", "Certificate", "LoopFamily", "StabilityError",
    "bisect_log", "certificate", "certify_families", "check_sector", "circle_distance",
    "continuous_certificate", "loop_families",
    "inner_position_loop", "largest_certified_lag_s", "largest_certified_sector",
    "pressure_loop_tf", "psi", "sampled_certificate", "sampled_loop",
    "sector_bounds", "spread_plants",
]

#: Proposition 1's range of the mismatch factors.
DEFAULT_SECTOR = (0.25, 4.0)
#: Pressures of the working points of the sampled-data check, bar.
_SAMPLED_PRESSURES_BAR = (0.5, 2.0, 5.0, 10.0, 20.0, 40.0)


class StabilityError(CoreError, ValueError):
    """A stability question that cannot be asked (an empty or negative sector...)."""


def check_sector(sector: Sequence[float]) -> tuple[float, float]:
    """``(lo, hi)`` with ``0 < lo < hi < inf``; :class:`StabilityError` otherwise."""
    if len(sector) != 2:
        raise StabilityError(f"sector={list(sector)} must be two numbers LO HI")
    lo, hi = float(sector[0]), float(sector[1])
    if not (lo > 0 and hi > 0):
        raise StabilityError(f"sector [{lo:g}, {hi:g}]: the factors k must be positive")
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise StabilityError(f"sector [{lo:g}, {hi:g}] must be finite")
    if not (lo < hi):
        raise StabilityError(f"sector [{lo:g}, {hi:g}] needs LO < HI")
    return lo, hi


# --- the nonlinearity ------------------------------------------------------------------


def psi(u: np.ndarray | float, k1: float, k2: float, *, a: float, b: float) -> np.ndarray:
    """Eq. (21): the static pressure the plant makes of the PI output ``u >= 0``.

    ``a, b`` in consistent units (bar/mm^2, bar/mm with ``u`` in bar). Computed as the
    map (11) of the mismatched inverse (13), which is eq. (21) without its 0/0 at
    ``k1 = k2``.
    """
    u = np.maximum(np.asarray(u, dtype=float), 0.0)
    a_s, b_s = k1 * a, k2 * b
    d = 2 * u / (b_s + np.sqrt(b_s**2 + 4 * a_s * u))
    return a * d**2 + b * d


def sector_bounds(k1: float, k2: float, *, a: float = 1.0, b: float = 1.0) -> tuple[float, float]:
    """``[lower, upper]`` of ``psi(., k1, k2)``, eqs. (25)/(28): ``1/k1`` and
    ``1/k1 + A B / 2`` (``= 1/k2``) with the paper's ``A``, ``B``, in order."""
    if not (k1 > 0 and k2 > 0):
        raise StabilityError(f"k1={k1}, k2={k2} must be positive")
    big_a = k2 * b**2 * (k1 - k2) / (2 * a * k1**2)
    big_b = 4 * k1 * a / (k2**2 * b**2)
    at_zero, at_inf = 1 / k1 + big_a * big_b / 2, 1 / k1
    return (min(at_zero, at_inf), max(at_zero, at_inf))


def circle_distance(values: np.ndarray, lower: float, upper: float) -> np.ndarray:
    """Signed distance of Nyquist points from the disc on ``[-1/lower, -1/upper]``
    (positive outside)."""
    center = -0.5 * (1 / lower + 1 / upper)
    radius = 0.5 * (1 / lower - 1 / upper)
    return np.abs(values - center) - radius


# --- the linear parts --------------------------------------------------------------------


def pressure_loop_tf(k3: float, *, kp_rad_per_s: float, lag_s: float) -> control.TransferFunction:
    """``L(s) = k_p (1 + T_i* s) / (s (1 + T_i s))`` of eq. (20), ``T_i* = k3 T_i``."""
    import control

    s = control.tf("s")
    return kp_rad_per_s * (1 + k3 * lag_s * s) / (s * (1 + lag_s * s))


def inner_position_loop(
    plant: PlantParams, controller: PositionController, *, slope_bar_per_mm: float
) -> control.StateSpace:
    """The closed position loop at 1 kHz, ``x_ref (m) -> [x (m), p (Pa)]``.

    The plant (states ``i, x, v, p``: current loop, eq. (1) linearised, the pressure
    force through the hydraulic lag) is held over each tick; the controller is
    :meth:`PositionController.discrete_tf`, what ``position_step`` computes unsaturated.
    """
    import control

    if not (slope_bar_per_mm > 0):
        raise StabilityError(f"slope_bar_per_mm={slope_bar_per_mm} must be positive")
    w_i = 2 * math.pi * plant.current_bandwidth_hz
    m, lag = plant.equivalent_mass_kg, plant.pressure_lag_s
    a_c = np.array([
        [-w_i, 0.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [plant.force_per_amp_n_per_a / m, -plant.spring_n_per_m / m,
         -plant.damping_n_s_per_m / m, -plant.master_cylinder_area_m2 / m],
        [0.0, slope_bar_per_mm * 1e8 / lag, 0.0, -1.0 / lag],
    ])
    ap, bp = zoh(a_c, np.array([[w_i], [0.0], [0.0], [0.0]]), controller.dt_s)
    cx, cp = np.array([[0.0, 1.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 0.0, 1.0]])
    c_ss = control.tf2ss(controller.discrete_tf())
    ac, bc, cc, dc = (np.atleast_2d(np.asarray(v, float)) for v in (c_ss.A, c_ss.B, c_ss.C, c_ss.D))
    zc = np.zeros((1, ac.shape[0]))
    a = np.block([[ap - bp @ dc @ cx, bp @ cc], [-bc @ cx, ac]])
    b = np.vstack([bp @ dc, bc])
    c = np.vstack([np.hstack([cx, zc]), np.hstack([cp, zc])])
    return control.ss(a, b, c, np.zeros((2, 1)), controller.dt_s)


def _lifted_plant(
    plant: PlantParams, controller: PositionController, slope_bar_per_mm: float, hold: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``H``: 200 Hz map from the static-pressure command to the sampled pressure (unit
    DC gain), ``(A, B, C)``, no feedthrough; state ``[inner loop, previous command]``.

    ``hold="interpolate"``: the target moves linearly from the previous to the new value
    over the five position ticks (the kernel); ``"zoh"``: it is held.
    """
    if hold not in ("interpolate", "zoh"):
        raise StabilityError(f"hold={hold!r} must be 'interpolate' or 'zoh'")
    loop = inner_position_loop(plant, controller, slope_bar_per_mm=slope_bar_per_mm)
    a1, b1 = np.asarray(loop.A), np.asarray(loop.B)
    c1 = np.asarray(loop.C)[1:2] / (slope_bar_per_mm * 1e8)
    n, ticks = a1.shape[0], _POSITION_TICKS
    weights = [(j + 1) / ticks if hold == "interpolate" else 1.0 for j in range(ticks)]
    powers = [np.eye(n)]
    for _ in range(ticks):
        powers.append(powers[-1] @ a1)
    b_new = sum(powers[ticks - 1 - j] @ b1 * w for j, w in enumerate(weights))
    b_old = sum(powers[ticks - 1 - j] @ b1 * (1 - w) for j, w in enumerate(weights))
    a = np.block([[powers[ticks], b_old], [np.zeros((1, n + 1))]])
    return a, np.vstack([b_new, [[1.0]]]), np.hstack([c1, [[0.0]]])


def _pi(kp_rad_per_s: float, ti_star_s: float) -> tuple[float, float]:
    """The kernel's PI at 200 Hz (``integ += k_p e dt; u = k_p T* e + integ``):
    ``R(z) = d + b / (z - 1)``, returns ``(b, d)``."""
    ki_dt = kp_rad_per_s * PRESSURE_DT_S
    return ki_dt, kp_rad_per_s * ti_star_s + ki_dt


def _series(h: tuple[np.ndarray, ...], pi: tuple[float, float]) -> tuple[np.ndarray, ...]:
    """``L = H R`` as ``(A, B, C)`` (no feedthrough): PI state first."""
    ah, bh, ch = h
    br, dr = pi
    a = np.block([[np.ones((1, 1)), np.zeros((1, ah.shape[0]))], [bh, ah]])
    return a, np.vstack([[[br]], bh * dr]), np.hstack([[[0.0]], ch])


def sampled_loop(
    plant: PlantParams, controller: PositionController, *, slope_bar_per_mm: float,
    kp_rad_per_s: float, ti_star_s: float, hold: str = "interpolate",
) -> control.StateSpace:
    """The pressure loop as it runs, ``L(z) = R(z) H(z)`` at 200 Hz (dimensionless), at
    the working point of map slope ``slope_bar_per_mm``, with the PI ``k_p, T_i*``."""
    import control

    a, b, c = _series(_lifted_plant(plant, controller, slope_bar_per_mm, hold),
                      _pi(kp_rad_per_s, ti_star_s))
    return control.ss(a, b, c, np.zeros((1, 1)), PRESSURE_DT_S)


# --- certificates ----------------------------------------------------------------------


@dataclass(frozen=True)
class Certificate:
    """The circle-criterion verdict for every ``k_i`` in ``sector`` (``[lo, hi]``).

    ``nonlinearity_sector`` is ``psi``'s ``[1/hi, 1/lo]``; ``certified`` needs every
    ``alpha``-loop stable (``loops_stable``) and ``margin > 0``, the smallest signed
    distance of the Nyquist plot from the disc. It occurs at ``worst_k1, worst_k2,
    worst_k3`` (the disc of ``(hi, lo)`` holds all others), ``worst_f_hz``, and in
    sampled mode at the working point ``worst_slope_bar_per_mm`` (of
    ``slopes_bar_per_mm``) and plant ``worst_lag_s, worst_damping_n_s_per_m`` (of
    ``n_plants``). ``kp_rad_per_s`` and ``lag_s`` are the PI gain and the first plant's
    hydraulic lag; ``hold`` the 200 Hz target's hold (sampled mode).
    """

    mode: str
    sector: tuple[float, float]
    nonlinearity_sector: tuple[float, float]
    certified: bool
    margin: float
    worst_k1: float
    worst_k2: float
    worst_k3: float
    worst_f_hz: float
    worst_slope_bar_per_mm: float
    loops_stable: bool
    kp_rad_per_s: float
    lag_s: float
    slopes_bar_per_mm: tuple[float, ...] = ()
    hold: str = ""
    n_plants: int = 1
    worst_lag_s: float = float("nan")
    worst_damping_n_s_per_m: float = float("nan")

    def as_dict(self) -> dict[str, object]:
        out = dataclasses.asdict(self)
        for key in ("sector", "nonlinearity_sector", "slopes_bar_per_mm"):
            out[key] = list(out[key])
        return out


@dataclass
class LoopFamily:
    """The linear part at one plant: ``L`` for any ``k3`` (only the PI depends on it)
    at each working point ``j``; ``mats[j]`` is ``H``'s ``(A, B, C)`` (sampled)."""

    mode: str
    w_rad_per_s: np.ndarray
    slopes: tuple[float, ...]
    mats: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    kp: float
    lag: float
    damping: float = float("nan")
    h_resp: list[np.ndarray] = dataclasses.field(default_factory=list)

    def _h(self, j: int, w: np.ndarray) -> np.ndarray:
        from scipy import linalg

        a, b, c = self.mats[j]
        z = np.exp(1j * w * PRESSURE_DT_S)
        vals, vecs = linalg.eig(a)  # C (zI - A)^-1 B through the eigen-decomposition
        weights = (c @ vecs)[0] * np.linalg.solve(vecs, b)[:, 0]
        return np.asarray((weights[None, :] / (z[:, None] - vals[None, :])).sum(axis=1))

    def _grid_h(self) -> list[np.ndarray]:
        """``H`` on the family's grid at every working point (computed once)."""
        if not self.h_resp:
            self.h_resp = [self._h(i, self.w_rad_per_s) for i in range(len(self.slopes))]
        return self.h_resp

    def with_gain(self, kp_rad_per_s: float) -> LoopFamily:
        """The same linear part with the PI gain ``k_p`` (``H`` shared, not recomputed)."""
        if self.mode == "sampled":
            self._grid_h()
        return dataclasses.replace(self, kp=kp_rad_per_s)

    def response(self, j: int, k3: float, w: np.ndarray | None = None) -> np.ndarray:
        """``L`` at ``w`` (default the family's grid), working point ``j``."""
        t_star = k3 * self.lag
        if self.mode == "continuous":
            s = 1j * (self.w_rad_per_s if w is None else w)
            return self.kp * (1 + t_star * s) / (s * (1 + self.lag * s))
        if w is None:
            h, w = self._grid_h()[j], self.w_rad_per_s
        else:
            h = self._h(j, w)
        br, dr = _pi(self.kp, t_star)
        return np.asarray((dr + br / (np.exp(1j * w * PRESSURE_DT_S) - 1.0)) * h)

    def stable(self, j: int, k3: float, gain: float) -> bool:
        """The loop ``L`` closed with the static gain ``gain`` is stable."""
        from scipy import linalg

        t_star = k3 * self.lag
        if self.mode == "continuous":  # s (1 + T s) + g k_p (1 + T* s)
            roots = np.roots([self.lag, 1 + gain * self.kp * t_star, gain * self.kp])
            return bool(np.all(roots.real < 0))
        a, b, c = _series(self.mats[j], _pi(self.kp, t_star))
        return bool(np.max(np.abs(linalg.eigvals(a - gain * b @ c))) < 1.0)


def _kp(params: Params) -> float:
    return 2 * math.pi * params.controller.pressure_bandwidth_hz


def _sampled_slopes(plant: PlantParams) -> tuple[float, ...]:
    """Map slopes at :data:`_SAMPLED_PRESSURES_BAR` that the current limit can hold."""
    a, b = plant.a_bar_per_mm2, plant.b_bar_per_mm
    slopes = []
    for p in _SAMPLED_PRESSURES_BAR:
        d = 2 * p / (b + math.sqrt(b * b + 4 * a * p))
        force = plant.spring_n_per_m * (plant.x_dz_mm + d) * 1e-3 \
            + plant.master_cylinder_area_m2 * p * 1e5
        if force <= plant.current_limit_a * plant.force_per_amp_n_per_a:
            slopes.append(2 * a * d + b)
    return tuple(slopes) or (b,)


def spread_plants(
    plant: PlantParams, *, lag_spread: tuple[float, float] = (1.0, 1.0),
    damping_spread: tuple[float, float] = (1.0, 1.0),
) -> tuple[PlantParams, ...]:
    """``plant`` and the corners of the spreads (factors) of its ``T_i`` and ``K_damp``."""
    out = [plant]
    for fl in sorted(set(lag_spread)):
        for fd in sorted(set(damping_spread)):
            if (fl, fd) != (1.0, 1.0):
                out.append(dataclasses.replace(
                    plant, pressure_lag_s=plant.pressure_lag_s * fl,
                    damping_n_s_per_m=plant.damping_n_s_per_m * fd))
    return tuple(out)


def loop_families(
    params: Params, mode: str, *, hold: str = "interpolate", lag_s: float | None = None,
    plants: Sequence[PlantParams] | None = None, slopes: Sequence[float] | None = None,
) -> list[LoopFamily]:
    """The linear part of :func:`certificate` (same arguments) at each plant, with
    ``k_p = 2 pi controller.pressure_bandwidth_hz`` (:meth:`LoopFamily.with_gain` another)."""
    plants = tuple(plants) if plants else (params.plant,)
    kp = _kp(params)
    if mode == "continuous":
        w = np.logspace(-2, 6, 4000)
        return [LoopFamily("continuous", w, (float("nan"),), [], kp,
                            p.pressure_lag_s if lag_s is None else lag_s, p.damping_n_s_per_m)
                for p in plants]
    if mode != "sampled":
        raise StabilityError(f"mode={mode!r} must be 'continuous' or 'sampled'")
    ctrl = design_position_controller(
        params.controller.model, crossover_hz=params.controller.position_crossover_hz)
    w = np.concatenate([np.logspace(-2, 1, 300), np.linspace(10.0, math.pi / PRESSURE_DT_S, 3000)])
    out = []
    for p in plants:
        sl = tuple(slopes) if slopes is not None else _sampled_slopes(p)
        mats = [_lifted_plant(p, ctrl, s, hold) for s in sl]
        out.append(LoopFamily("sampled", w, sl, mats, kp, p.pressure_lag_s, p.damping_n_s_per_m))
    return out


def _grid(lo: float, hi: float, n: int) -> np.ndarray:
    g = np.geomspace(lo, hi, n)
    return np.unique(np.concatenate([g, [1.0]] if lo < 1.0 < hi else [g]))


def certify_families(
    families: Sequence[LoopFamily], sector: tuple[float, float], *, n_k3: int, hold: str,
    k3_range: tuple[float, float] | None = None,
) -> Certificate:
    """The circle criterion over ``families`` for ``k1, k2`` in ``sector`` and ``k3`` in
    ``k3_range`` (default ``sector``), ``n_k3`` grid points of it; ``hold`` is a label."""
    from scipy import optimize

    lo, hi = sector
    k3_lo, k3_hi = k3_range or sector
    # the disc of (k1, k2) has the diameter [-k2, -k1]: those of a smaller mismatch lie
    # inside the one of (hi, lo), so outside that one is outside all, and closest to it
    k1, k2 = hi, lo
    bounds = sector_bounds(k1, k2)
    best: tuple[Any, ...] = (math.inf,)
    stable = True
    for fam in families:
        for j in range(len(fam.slopes)):
            for k3 in _grid(k3_lo, k3_hi, n_k3):
                stable &= fam.stable(j, k3, bounds[0])
                dist = circle_distance(fam.response(j, k3), *bounds)
                k = int(np.argmin(dist))
                if dist[k] < best[0]:
                    best = (float(dist[k]), fam, j, float(k3), k)
    margin, fam, j, k3, k = best
    w = fam.w_rad_per_s
    lo_w, hi_w = w[max(k - 1, 0)], w[min(k + 1, len(w) - 1)]
    w_best = float(w[k])
    if hi_w > lo_w:  # refine the closest approach between the grid's neighbours
        res = optimize.minimize_scalar(
            lambda x: float(circle_distance(fam.response(j, k3, np.array([x])), *bounds)[0]),
            bounds=(lo_w, hi_w), method="bounded", options={"xatol": 1e-9 * hi_w})
        if res.fun < margin:
            margin, w_best = float(res.fun), float(res.x)
    first = families[0]
    return Certificate(
        mode=first.mode, sector=(lo, hi), nonlinearity_sector=(1 / hi, 1 / lo),
        certified=bool(stable and margin > 0), margin=margin, worst_k1=k1, worst_k2=k2,
        worst_k3=k3, worst_f_hz=w_best / (2 * math.pi),
        worst_slope_bar_per_mm=float(fam.slopes[j]), loops_stable=bool(stable),
        kp_rad_per_s=first.kp, lag_s=first.lag,
        slopes_bar_per_mm=() if first.mode == "continuous" else first.slopes, hold=hold,
        n_plants=len(families), worst_lag_s=fam.lag, worst_damping_n_s_per_m=fam.damping,
    )


def certificate(
    params: Params | None = None,
    sector: Sequence[float] = DEFAULT_SECTOR,
    *,
    mode: str = "continuous",
    hold: str = "interpolate",
    lag_s: float | None = None,
    plants: Sequence[PlantParams] | None = None,
    slopes_bar_per_mm: Sequence[float] | None = None,
    n_k3: int | None = None,
) -> Certificate:
    """The circle criterion for ``k1, k2, k3`` in ``sector``.

    Parameters
    ----------
    params : Params, optional
        ``k_p = 2 pi controller.pressure_bandwidth_hz``; the plant ``params.plant``; in
        sampled mode the position controller designed on ``controller.model``.
    sector : (lo, hi)
        Range of every factor.
    mode : str
        ``"continuous"`` (eq. (20)) or ``"sampled"`` (the loop as it runs).
    hold : str
        Sampled mode: ``"interpolate"`` (the kernel) or ``"zoh"``.
    lag_s : float, optional
        Continuous mode: override of ``T_i``, s.
    plants : sequence of PlantParams, optional
        Certify over all of these (e.g. :func:`spread_plants`); default the nominal one.
    slopes_bar_per_mm : sequence of float, optional
        Sampled mode: working points; default the map slopes at 0.5-40 bar.
    n_k3 : int, optional
        Grid points of ``k3`` (log-spaced, ends and 1 included); 25 continuous, 15 sampled.
    """
    params = params or Params()
    sec = check_sector(sector)
    if lag_s is not None and not (lag_s > 0):
        raise StabilityError(f"lag_s={lag_s} must be positive")
    fams = loop_families(params, mode, hold=hold, lag_s=lag_s, plants=plants,
                         slopes=slopes_bar_per_mm)
    n = n_k3 if n_k3 is not None else (25 if mode == "continuous" else 15)
    return certify_families(fams, sec, n_k3=n, hold=hold if mode == "sampled" else "")


def continuous_certificate(params: Params | None = None,
                           sector: Sequence[float] = DEFAULT_SECTOR, **kw: Any) -> Certificate:
    """Proposition 1 as the paper states it: :func:`certificate` in continuous mode."""
    return certificate(params, sector, mode="continuous", **kw)


def sampled_certificate(params: Params | None = None,
                        sector: Sequence[float] = DEFAULT_SECTOR, **kw: Any) -> Certificate:
    """The loop as it runs: :func:`certificate` in sampled mode."""
    return certificate(params, sector, mode="sampled", **kw)


def largest_certified_sector(
    params: Params | None = None,
    *,
    mode: str = "sampled",
    hold: str = "interpolate",
    plants: Sequence[PlantParams] | None = None,
    k_max: float = 16.0,
    rel_tol: float = 0.002,
) -> tuple[tuple[float, float], Certificate | None]:
    """The largest certified symmetric sector ``[1/k, k]``, by bisection on ``log k`` in
    ``(1, k_max]``, and the certificate at it; ``((1, 1), None)`` if none is."""
    params = params or Params()
    if not (k_max > 1):
        raise StabilityError(f"k_max={k_max} must be above 1")
    fams = loop_families(params, mode, hold=hold, plants=plants)
    n, label = (25, "") if mode == "continuous" else (15, hold)

    def cert(k: float) -> Certificate:
        return certify_families(fams, (1 / k, k), n_k3=n, hold=label)

    top = cert(k_max)
    if top.certified:
        return (1 / k_max, k_max), top
    lo, hi, best = 1.0 + 1e-3, k_max, cert(1.0 + 1e-3)
    if not best.certified:
        return (1.0, 1.0), None
    while hi / lo > 1 + rel_tol:
        mid = math.sqrt(lo * hi)
        c = cert(mid)
        lo, hi, best = (mid, hi, c) if c.certified else (lo, mid, best)
    return (1 / lo, lo), best


def largest_certified_lag_s(
    params: Params | None = None, sector: Sequence[float] = DEFAULT_SECTOR, *,
    lag_max_s: float = 0.1, rel_tol: float = 0.002,
) -> float:
    """The largest hydraulic lag ``T_i`` for which the continuous proof holds over
    ``sector`` (bisection on ``log T_i`` from 0.1 ms), s; 0 if none."""
    params = params or Params()
    sec = check_sector(sector)

    def ok(lag: float) -> bool:
        return certificate(params, sec, mode="continuous", lag_s=lag).certified

    if not ok(1e-4):
        return 0.0
    return bisect_log(ok, 1e-4, lag_max_s, rel_tol)


def bisect_log(ok: Callable[[float], bool], lo: float, hi: float, rel_tol: float) -> float:
    """The largest ``x`` in ``[lo, hi]`` with ``ok(x)``, to ``rel_tol``, by bisection on
    ``log x`` (``ok`` monotone, true at ``lo``)."""
    if ok(hi):
        return hi
    while hi / lo > 1 + rel_tol:
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo
