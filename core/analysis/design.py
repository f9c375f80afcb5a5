"""The design step of the identification (paper Section IV): the identified models
turned into the loops' figures.

:func:`design_from_identification` gives the position PID's crossover and margins per
working point (``control.margin`` on ``position_plant`` times the controller) and the
pressure PI ``k_p, T_i*`` with its bandwidth and margins, in continuous time
(``control.bandwidth``/``control.margin``) and as it runs at 200 Hz
(:func:`bbw.core.analysis.stability.sampled_loop`). :func:`identified_plant` puts the
fits of :mod:`bbw.core.analysis.identification` into an a-priori model.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from bbw.core.analysis.identification import AsDict, IdentificationError, MapFit
from bbw.core.analysis.stability import sampled_loop
from bbw.core.params import ControllerParams, PlantParams
from bbw.core.position_loop import design_position_controller, position_plant

if TYPE_CHECKING:  # python-control and scipy load when a design is analysed, not on import
    import control

__all__ = [
    "DesignReport", "PositionMargins", "design_from_identification", "discrete_bandwidth_hz",
    "identified_plant",
]


def discrete_bandwidth_hz(sys: control.LTI, *, drop_db: float = 3.0) -> float:
    """First frequency where a discrete SISO system's gain is ``drop_db`` below its DC
    gain, Hz (python-control 0.10.2's ``bandwidth`` evaluates discrete systems at
    ``z = j w`` instead of ``e^{j w dt}``, so it cannot be used for them)."""
    from scipy import optimize

    dt = float(sys.dt)
    level = abs(complex(np.squeeze(sys(1.0)))) * 10 ** (-drop_db / 20)

    def gap(w: np.ndarray | float) -> np.ndarray:
        return np.asarray(np.abs(np.squeeze(sys(np.exp(1j * np.asarray(w) * dt)))) - level)

    w = np.linspace(1e-3, math.pi / dt, 20000)
    below = np.flatnonzero(gap(w) < 0)
    if below.size == 0:
        return float("inf")
    k = int(below[0])
    if k == 0:
        return float(w[0] / (2 * math.pi))
    return float(optimize.brentq(lambda x: float(gap(x)), w[k - 1], w[k]) / (2 * math.pi))


@dataclass(frozen=True)
class PositionMargins(AsDict):
    """The position loop ``C(z) G(z)`` (1 kHz) at one working point: gain crossover,
    phase margin, gain margin (``inf`` if the phase never crosses -180 deg) and where,
    and the closed loop's -3 dB bandwidth."""

    working_point_mm: float
    slope_bar_per_mm: float
    crossover_hz: float
    phase_margin_deg: float
    gain_margin_db: float
    gain_margin_hz: float
    bandwidth_hz: float


@dataclass(frozen=True)
class DesignReport(AsDict):
    """Loops designed on the identified model (damping, map, hydraulic lag ``lag_s``).

    ``position``: the position loop at each working point. ``pressure_kp_rad_per_s``
    (``2 pi`` times the target bandwidth) and ``pressure_ti_s`` (``T_i*``, the
    Hammerstein lag) are the PI of eq. (14); ``pressure_*`` its figures on the
    Hammerstein model (``k_p / s``); ``sampled_*`` the worst over the working points of
    the loop as it runs (200 Hz PI, interpolating hold, 1 kHz position loop, current
    loop, mechanics and the identified hydraulic lag).
    """

    damping_n_s_per_m: float
    x_dz_mm: float
    a_bar_per_mm2: float
    b_bar_per_mm: float
    lag_s: float
    position_crossover_target_hz: float
    position: tuple[PositionMargins, ...]
    pressure_kp_rad_per_s: float
    pressure_ti_s: float
    pressure_bandwidth_hz: float
    pressure_phase_margin_deg: float
    pressure_gain_margin_db: float
    sampled_pressure_bandwidth_hz: float
    sampled_phase_margin_deg: float
    sampled_gain_margin_db: float

    def as_dict(self) -> dict[str, object]:
        return {**super().as_dict(), "position": [m.as_dict() for m in self.position],
                "pressure_ti_ms": 1e3 * self.pressure_ti_s}


def identified_plant(
    nominal: PlantParams, *, map_fit: MapFit | None = None,
    damping_n_s_per_m: float | None = None, lag_s: float | None = None,
) -> PlantParams:
    """``nominal`` with the identified map (and play), damping and lag put in."""
    changes: dict[str, float] = {}
    if map_fit is not None:
        changes.update(x_dz_mm=map_fit.x_dz_mm, a_bar_per_mm2=map_fit.a_bar_per_mm2,
                       b_bar_per_mm=map_fit.b_bar_per_mm,
                       hysteresis_mm=max(map_fit.play_half_width_mm, 0.0))
    if damping_n_s_per_m is not None:
        changes["damping_n_s_per_m"] = damping_n_s_per_m
    if lag_s is not None:
        changes["pressure_lag_s"] = lag_s
    return dataclasses.replace(nominal, **changes)


def _margin(loop: control.LTI) -> tuple[float, float, float, float]:
    """``(gm_db, pm_deg, w_pc, w_gc)`` from ``control.margin``, inf/nan kept."""
    import control

    gm, pm, wg, wc = control.margin(loop)
    return (20 * math.log10(gm) if np.isfinite(gm) else float("inf")), float(pm), wg, wc


def design_from_identification(
    model: PlantParams,
    *,
    working_points_mm: Sequence[float],
    ti_star_s: float | None = None,
    position_crossover_hz: float | None = None,
    pressure_bandwidth_hz: float = 15.0,
) -> DesignReport:
    """Design the cascade on an identified model and report its figures.

    ``model`` (see :func:`identified_plant`) gives the damping, map and hydraulic lag;
    the position controller is :func:`bbw.core.position_loop.design_position_controller` at
    ``position_crossover_hz`` (default: the controller's, ``ControllerParams``), evaluated
    at ``working_points_mm``. The pressure PI is the
    paper's: ``k_p = 2 pi pressure_bandwidth_hz`` and its zero on the identified
    Hammerstein lag ``ti_star_s`` (default ``model.pressure_lag_s``), so that the
    continuous loop is ``k_p / s``; the sampled figures run it at 200 Hz against the
    model's explicit position loop and hydraulic lag.
    """
    import control

    if not working_points_mm:
        raise IdentificationError("no working points to evaluate")
    t_star = model.pressure_lag_s if ti_star_s is None else float(ti_star_s)
    if not (pressure_bandwidth_hz > 0 and t_star > 0):
        raise IdentificationError(f"pressure_bandwidth_hz={pressure_bandwidth_hz} and "
                                  f"ti_star_s={t_star} must be positive")
    if position_crossover_hz is None:
        position_crossover_hz = ControllerParams().position_crossover_hz
    ctrl = design_position_controller(model, crossover_hz=position_crossover_hz)
    c_z = ctrl.discrete_tf()
    k_p = 2 * math.pi * pressure_bandwidth_hz
    margins, sampled = [], []
    for x in working_points_mm:
        slope = float(2 * model.a_bar_per_mm2 * max(x - model.x_dz_mm, 0.0) + model.b_bar_per_mm)
        loop = c_z * position_plant(model, slope)
        gm_db, pm, wg, wc = _margin(loop)
        margins.append(PositionMargins(
            working_point_mm=float(x), slope_bar_per_mm=slope, crossover_hz=wc / (2 * math.pi),
            phase_margin_deg=pm, gain_margin_db=gm_db,
            gain_margin_hz=wg / (2 * math.pi) if np.isfinite(wg) else float("nan"),
            bandwidth_hz=discrete_bandwidth_hz(control.feedback(loop, 1))))
        lz = sampled_loop(model, ctrl, slope_bar_per_mm=slope, kp_rad_per_s=k_p, ti_star_s=t_star)
        gmz, pmz, _, _ = _margin(lz)
        sampled.append((discrete_bandwidth_hz(control.feedback(lz, 1)), pmz, gmz))
    s = control.tf("s")
    loop_c = control.minreal(k_p * (1 + t_star * s) / (s * (1 + t_star * s)), verbose=False)
    gm_db, pm, _, _ = _margin(loop_c)
    worst = np.min(np.array(sampled), axis=0)
    return DesignReport(
        damping_n_s_per_m=model.damping_n_s_per_m, x_dz_mm=model.x_dz_mm,
        a_bar_per_mm2=model.a_bar_per_mm2, b_bar_per_mm=model.b_bar_per_mm,
        lag_s=model.pressure_lag_s, position_crossover_target_hz=position_crossover_hz,
        position=tuple(margins), pressure_kp_rad_per_s=k_p, pressure_ti_s=t_star,
        pressure_bandwidth_hz=float(control.bandwidth(control.feedback(loop_c, 1)))
        / (2 * math.pi),
        pressure_phase_margin_deg=pm, pressure_gain_margin_db=gm_db,
        sampled_pressure_bandwidth_hz=float(worst[0]), sampled_phase_margin_deg=float(worst[1]),
        sampled_gain_margin_db=float(worst[2]))
