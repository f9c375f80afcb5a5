"""Design of the baseline strategies the paper argues against (its Section I).

``controller.strategy`` selects the architecture the kernel runs (see
:data:`bbw.core.strategies.STRATEGIES`):

``adaptive-cascade``
    the paper's design: pressure loop (200 Hz) -> position target -> position loop
    (1 kHz) -> current, with the recursive map estimator.
``direct-pid`` (ref. [19])
    a linear pressure PID from the pressure error straight to the current reference at
    the pressure-loop rate (200 Hz), no position loop in the pressure path; in DEAD
    ZONE the position loop retracts the piston as in the cascade.
``hybrid`` (refs. [18], [19])
    position control on the identified (model) map, ``x_ref = x_dz + p^-1(p_ref)``,
    through the first part of the braking, then the cascade's pressure loop once the
    measured pressure exceeds a switch threshold; back to position control when the
    request falls below a release threshold. No map adaptation.
``no-retract`` (ref. [17])
    the adaptive cascade, but at rest the piston holds ``x_dz`` plus the travel of a
    small preload pressure on the model map instead of retracting to 0: it never
    uncovers the reservoir holes (no fluid compensation) and keeps a residual
    pressure on the pads.

The direct PID is designed here, honestly, from the linearised current -> pressure
model of eq. (7) at a mid working point, with the hydraulic lag, the 100 Hz current
loop and the 200 Hz zero-order hold in series (:func:`pressure_plant`):

    G_p(s) = Q_eq p'(x) / (M_eq s^2 + K_damp s + K_spring + A_mc p'(x))
             * 1 / (T_i s + 1) * w_i / (s + w_i)

At the default model and 6 bar (d = 1.303 mm, p' = 7.21 bar/mm) its poles sit at
3.79 Hz with damping 0.42, its static gain is 4.72 bar/A, and at 15 Hz the sampled
plant already lags by 214 degrees: a loop that *crosses over* at 15 Hz cannot get more
than ~23 degrees of phase margin from any PID (a search over the corners gave at best
22.6 deg), so the target is read as the spec is written: a closed-loop -3 dB bandwidth
of ``direct_pid_bandwidth_hz`` at the working point.

The controller is the model-based PID of a second-order plant: its zeros cancel the
mechanical poles of eq. (7) at the working point,

    C(s) = K (M_eq s^2 + K_damp s + K_spring + A_mc p') / s   (derivative filtered by
                                                              1/(T_F s + 1))

i.e. ``k_p = K K_damp``, ``k_i = K (K_spring + A_mc p')``, ``k_d = K M_eq`` in parallel
form, so that the loop is an integrator times the lags; ``T_F = 1/(2 pi 90 Hz)``, the
fastest filter below the 100 Hz Nyquist frequency. It runs as it is analysed
(backward-Euler integral and filtered derivative at 200 Hz). ``K`` is found by bisection
so that the sampled closed loop at the working point has the target bandwidth. A grid
search over free zeros (1.5-10 Hz, damping 0.3-1.5) and filters (50-90 Hz) at the same
15 Hz bandwidth found nothing materially better: a linear step overshoot of 8-11 % at
best against this design's 13 %, with the same ~7.5 Hz crossover. At the defaults
(checked in ``tests/core/test_baselines.py``): ``k_p = 0.331 A/bar``,
``k_i = 9.32 A/(bar s)``, ``k_d = 0.0164 A s/bar``; crossover 7.6 Hz, phase margin
52 deg, gain margin 10.8 dB, linear step overshoot 13 % at 6 bar. Along the map the same
gains give 5.6 Hz of bandwidth at 1 bar and 20 Hz with 39 deg of margin at 13 bar. The
linear design is sound at its working point; what it cannot handle is what is not
linear: the dead zone (crossed at whatever speed the current the error asks for gives),
the play of the map and the change of ``p'`` along it.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from bbw.core.params import PlantParams
from bbw.core.pressure_map import invert_map_m
from bbw.core.rates import PRESSURE_DT_S

if TYPE_CHECKING:  # python-control designs the direct PID only: other runs never import it
    import control

__all__ = [
    "DirectPid",
    "design_direct_pid",
    "pressure_plant",
    "preload_travel_m",
]

# Derivative filter of the direct PID (the fastest below the 100 Hz Nyquist frequency).
_DERIVATIVE_FILTER_HZ = 90.0
# Frequency grid of the bandwidth computation, Hz (up to just below Nyquist at 200 Hz).
_GRID_HZ = np.logspace(-1, math.log10(99.9), 3000)


def _working_slope_pa_per_m(model: PlantParams, working_point_bar: float) -> tuple[float, float]:
    """Travel beyond x_dz (m) and map slope p'(x) (Pa/m) at ``working_point_bar``."""
    a = model.a_bar_per_mm2 * 1e11
    b = model.b_bar_per_mm * 1e8
    d = invert_map_m(working_point_bar * 1e5, a, b)
    return d, 2.0 * a * d + b


def pressure_plant(
    model: PlantParams, working_point_bar: float, *, dt_s: float | None = PRESSURE_DT_S
) -> control.TransferFunction:
    """Linearised current-reference -> pressure model at a working point (Pa/A).

    Eq. (7) of the paper with the return spring kept, in series with the first-order
    hydraulic lag ``1/(T_i s + 1)`` and the current loop ``w_i/(s + w_i)``; discretised
    with a zero-order hold at ``dt_s`` (None: continuous time).
    """
    import control

    if not (working_point_bar > 0):
        raise ValueError(f"working_point_bar={working_point_bar} must be positive")
    _, slope = _working_slope_pa_per_m(model, working_point_bar)
    w_i = 2 * math.pi * model.current_bandwidth_hz
    stiffness = model.spring_n_per_m + model.master_cylinder_area_m2 * slope
    g = (
        control.tf(
            [model.force_per_amp_n_per_a * slope],
            [model.equivalent_mass_kg, model.damping_n_s_per_m, stiffness],
        )
        * control.tf([1.0], [model.pressure_lag_s, 1.0])
        * control.tf([w_i], [1.0, w_i])
    )
    return g if dt_s is None else control.c2d(g, dt_s, method="zoh")


@dataclass(frozen=True)
class DirectPid:
    """The direct pressure PID of ref. [19] and the figures of its design.

    Attributes
    ----------
    kp_a_per_pa, ki_a_per_pa_s, kd_a_s_per_pa : float
        Parallel gains: ``i_ref = k_p e + k_i int(e) + k_d de/dt`` (derivative filtered),
        ``e = p_ref - p`` in Pa.
    tf_s : float
        Derivative filter time constant, s.
    dt_s : float
        Sample time, s (the pressure-loop tick).
    working_point_bar, slope_bar_per_mm : float
        Where the design linearised the map.
    crossover_hz, phase_margin_deg, gain_margin_db, bandwidth_hz, step_overshoot_pct : float
        Of the sampled linear loop at the working point.
    """

    kp_a_per_pa: float
    ki_a_per_pa_s: float
    kd_a_s_per_pa: float
    tf_s: float
    dt_s: float
    working_point_bar: float
    slope_bar_per_mm: float
    crossover_hz: float
    phase_margin_deg: float
    gain_margin_db: float
    bandwidth_hz: float
    step_overshoot_pct: float

    def discrete_tf(self) -> control.TransferFunction:
        """``C(z)`` exactly as the kernel runs it (A/Pa)."""
        return _pid_tf(self.kp_a_per_pa, self.ki_a_per_pa_s, self.kd_a_s_per_pa, self.tf_s,
                       self.dt_s)

    def as_dict(self) -> dict[str, float]:
        """Gains in A/bar units and the design figures."""
        return {
            "kp_a_per_bar": self.kp_a_per_pa * 1e5,
            "ki_a_per_bar_s": self.ki_a_per_pa_s * 1e5,
            "kd_a_s_per_bar": self.kd_a_s_per_pa * 1e5,
            "derivative_filter_s": self.tf_s,
            "working_point_bar": self.working_point_bar,
            "slope_bar_per_mm": self.slope_bar_per_mm,
            "crossover_hz": self.crossover_hz,
            "phase_margin_deg": self.phase_margin_deg,
            "gain_margin_db": self.gain_margin_db,
            "bandwidth_hz": self.bandwidth_hz,
            "step_overshoot_pct": self.step_overshoot_pct,
        }


def _pid_tf(kp: float, ki: float, kd: float, tf_s: float, dt_s: float) -> control.TransferFunction:
    """``k_p + k_i dt z/(z - 1) + k_d/(T_F + dt) (z - 1)/(z - alpha)``, alpha = T_F/(T_F + dt).

    Backward-Euler integral ``I_k = I_{k-1} + k_i dt e_k`` and filtered derivative
    ``D_k = alpha D_{k-1} + k_d (e_k - e_{k-1}) / (T_F + dt)``, as in the kernel.
    """
    import control

    z = control.tf([1.0, 0.0], [1.0], dt_s)
    alpha = tf_s / (tf_s + dt_s)
    return kp + ki * dt_s * z / (z - 1) + kd / (tf_s + dt_s) * (z - 1) / (z - alpha)


def _loop_at_crossover(
    plant_d: control.TransferFunction, zeros: tuple[float, float, float], w_c: float,
    tf_s: float, dt_s: float,
) -> tuple[float, float, float]:
    """Gains ``K * zeros`` that put the sampled loop's gain crossover at ``w_c``."""
    unit = _pid_tf(*zeros, tf_s, dt_s) * plant_d
    k = 1.0 / abs(unit(np.exp(1j * w_c * dt_s)))
    return k * zeros[0], k * zeros[1], k * zeros[2]


def _closed_loop_bandwidth_hz(loop: control.TransferFunction, dt_s: float) -> float:
    resp = loop(np.exp(2j * math.pi * _GRID_HZ * dt_s))
    mag = np.abs(resp / (1 + resp))
    below = np.flatnonzero(mag < mag[0] / math.sqrt(2))
    return float(_GRID_HZ[below[0]]) if below.size else float("nan")


@lru_cache(maxsize=32)
def design_direct_pid(
    model: PlantParams,
    *,
    bandwidth_hz: float,
    working_point_bar: float,
    dt_s: float = PRESSURE_DT_S,
) -> DirectPid:
    """Design the direct pressure PID for a closed-loop bandwidth at a working point.

    Parameters
    ----------
    model : PlantParams
        The controller's model of the plant.
    bandwidth_hz : float
        Target -3 dB bandwidth of the sampled closed loop at the working point, Hz.
    working_point_bar : float
        Pressure at which eq. (7) is linearised, bar.
    dt_s : float
        Sample time, s.

    Raises
    ------
    ValueError
        When no stable loop of this family reaches ``bandwidth_hz``.
    """
    import control

    if not (0 < bandwidth_hz < 0.5 / dt_s):
        raise ValueError(f"bandwidth_hz={bandwidth_hz} must lie in (0, {0.5 / dt_s:g}) Hz")
    plant_d = pressure_plant(model, working_point_bar, dt_s=dt_s)
    tf_s = 1.0 / (2 * math.pi * _DERIVATIVE_FILTER_HZ)
    _, slope = _working_slope_pa_per_m(model, working_point_bar)
    # zeros on the mechanical poles: (k_p, k_i, k_d) = K (K_damp, stiffness, M_eq)
    zeros = (
        model.damping_n_s_per_m,
        model.spring_n_per_m + model.master_cylinder_area_m2 * slope,
        model.equivalent_mass_kg,
    )

    def bandwidth_at(fc_hz: float) -> float:
        gains = _loop_at_crossover(plant_d, zeros, 2 * math.pi * fc_hz, tf_s, dt_s)
        loop = _pid_tf(*gains, tf_s, dt_s) * plant_d
        if np.any(np.abs(control.poles(control.feedback(loop, 1))) >= 1.0):
            return float("inf")  # unstable: too far
        return _closed_loop_bandwidth_hz(loop, dt_s)

    lo, hi = 0.05 * bandwidth_hz, bandwidth_hz
    if not (bandwidth_at(lo) < bandwidth_hz <= bandwidth_at(hi)):
        raise ValueError(
            f"no stable direct PID reaches a {bandwidth_hz:g} Hz bandwidth at "
            f"{working_point_bar:g} bar"
        )
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if bandwidth_at(mid) < bandwidth_hz:
            lo = mid
        else:
            hi = mid
    fc_hz = hi
    kp, ki, kd = _loop_at_crossover(plant_d, zeros, 2 * math.pi * fc_hz, tf_s, dt_s)
    loop = _pid_tf(kp, ki, kd, tf_s, dt_s) * plant_d
    with warnings.catch_warnings():  # python-control notes its switch to the FRD method
        warnings.simplefilter("ignore", UserWarning)
        gm, pm, _, _ = control.margin(loop)
    reached = _closed_loop_bandwidth_hz(loop, dt_s)
    if not (abs(reached - bandwidth_hz) <= 0.02 * bandwidth_hz and pm > 5.0):
        raise ValueError(
            f"no stable direct PID reaches a {bandwidth_hz:g} Hz bandwidth at "
            f"{working_point_bar:g} bar (best: {reached:.3g} Hz, {pm:.3g} deg of margin)"
        )
    closed = control.feedback(loop, 1)
    _, y = control.step_response(closed, np.arange(400) * dt_s)
    y = np.asarray(y).ravel()
    return DirectPid(
        kp_a_per_pa=kp,
        ki_a_per_pa_s=ki,
        kd_a_s_per_pa=kd,
        tf_s=tf_s,
        dt_s=dt_s,
        working_point_bar=working_point_bar,
        slope_bar_per_mm=slope * 1e-8,
        crossover_hz=fc_hz,
        phase_margin_deg=float(pm),
        gain_margin_db=float(20 * math.log10(gm)) if np.isfinite(gm) else float("inf"),
        bandwidth_hz=reached,
        step_overshoot_pct=float(max(0.0, 100 * (y.max() / y[-1] - 1))),
    )


def preload_travel_m(model: PlantParams, preload_bar: float) -> float:
    """Travel beyond ``x_dz`` that gives ``preload_bar`` on the model map, m."""
    return invert_map_m(
        preload_bar * 1e5, model.a_bar_per_mm2 * 1e11, model.b_bar_per_mm * 1e8
    )
