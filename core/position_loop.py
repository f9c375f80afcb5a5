"""The inner position loop: a discrete PID at 1 kHz with filtered derivative,
current-loop compensation and conditional-integration anti-windup.

The controller is designed on the linearised current-to-position model, eq. (4), with
the 100 Hz current loop in series:

    G(s) = Q_eq / (M_eq s^2 + K_damp s + K_spring + A_mc p'(x)) * w_i / (s + w_i)

and has the series form

    C(s) = k_p (1 + 1/(T_I s)) (1 + T_D s)/(1 + T_F s) (1 + s/w_i)/(1 + s/(N_i w_i))

discretised with Tustin's rule. The last factor moves the current-loop pole up to ``N_i``
times its frequency: the 100 Hz current loop and the 1 kHz hold cost about 23 degrees at
a 30 Hz crossover (the paper's 85 degrees is a continuous-time figure that ignores both).
Every lead factor multiplies the encoder's noise at high frequency, so ``N_i`` and the
derivative filter are kept low (see :meth:`PositionController.nyquist_gain_a_per_m`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from bbw.core.params import PlantParams
from bbw.core.zoh import zoh

if TYPE_CHECKING:  # python-control is for the analysis only: a run never imports it
    import control

__all__ = [
    "POSITION_DT_S",
    "PositionController",
    "design_position_controller",
    "position_plant",
    "position_plant_response",
    "position_step",
]

#: Sample time of the position loop, s (1 kHz).
POSITION_DT_S = 1e-3

# Placement of the controller's corners relative to the crossover, designed for a noise
# budget: the encoder (2 um RMS, 1 um quantisation in the uncertainty set) must not drive
# the current into its limit. The gain at Nyquist is k_p T_D/T_F N_i; the earlier design
# (40 Hz crossover, derivative filter at 450 Hz, N_i = 4) had 7.7 A/um there and sat at
# +-10 A a quarter of the time under 2 um of noise. These corners give 0.74 A/um at
# Nyquist (0.58 A/um RMS over the band) and 58 deg of phase margin at a 30 Hz crossover at
# every slope of the map up to four times the model's.
_INTEGRAL_CORNER = 0.03  # 1/T_I = 0.03 w_c
_DERIVATIVE_CORNER = 0.15  # 1/T_D = 0.15 w_c
_DERIVATIVE_FILTER_HZ = 150.0  # 1/T_F
_CURRENT_COMPENSATION_RATIO = 1.5  # N_i


@dataclass(frozen=True)
class PositionController:
    """Coefficients of the discrete position controller.

    Attributes
    ----------
    kp_a_per_m : float
        Proportional gain k_p, A/m.
    ti_s, td_s, tf_s : float
        Integral time T_I, derivative time T_D and derivative filter T_F, s.
    current_comp_hz : float
        Frequency of the cancelled current-loop pole, Hz (0 disables the factor).
    current_comp_ratio : float
        ``N_i``, how far above the cancelled pole the compensator's own pole sits.
    dt_s : float
        Sample time, s.
    """

    kp_a_per_m: float
    ti_s: float
    td_s: float
    tf_s: float
    current_comp_hz: float
    current_comp_ratio: float
    dt_s: float = POSITION_DT_S

    def continuous_tf(self) -> control.TransferFunction:
        """``C(s)`` as a python-control transfer function (A/m)."""
        import control

        c = control.tf([self.ti_s, 1.0], [self.ti_s, 0.0]) * control.tf(
            [self.td_s, 1.0], [self.tf_s, 1.0]
        )
        if self.current_comp_hz > 0:
            w = 2 * math.pi * self.current_comp_hz
            c = c * control.tf([1 / w, 1.0], [1 / (self.current_comp_ratio * w), 1.0])
        return self.kp_a_per_m * c

    def nyquist_gain_a_per_m(self) -> float:
        """``|C(z = -1)|``, A/m: how much of the encoder's noise at half the sample rate
        reaches the current reference (the noise budget of the design)."""
        return float(abs(self.discrete_tf()(-1.0)))

    def discrete_tf(self) -> control.TransferFunction:
        """``C(z)``: Tustin discretisation of :meth:`continuous_tf`."""
        import control

        return control.c2d(self.continuous_tf(), self.dt_s, method="tustin")

    def discrete_response(self, z: complex) -> complex:
        """``C(z)`` at a point ``z`` of the plane (A/m), ``z != -1``.

        :meth:`continuous_tf` at Tustin's ``s = (2/dt)(z - 1)/(z + 1)``: exactly
        :meth:`discrete_tf`, without python-control's state-space round trip (which
        carries 1e-11 to 2e-9 relative error on this controller, measured).

        Parameters
        ----------
        z : complex
            Where to evaluate, e.g. ``exp(j w dt)`` on the unit circle.

        Returns
        -------
        complex
            The controller's response there, A/m.
        """
        s = 2.0 / self.dt_s * (z - 1.0) / (z + 1.0)
        c = self.kp_a_per_m * (1.0 + 1.0 / (self.ti_s * s)) * (1.0 + self.td_s * s) / (
            1.0 + self.tf_s * s
        )
        if self.current_comp_hz > 0:
            w = 2 * math.pi * self.current_comp_hz
            c = c * (1.0 + s / w) / (1.0 + s / (self.current_comp_ratio * w))
        return complex(c)

    def coefficients(self) -> np.ndarray:
        """Coefficients consumed by :func:`position_step`.

        ``[kp, ki_half, f1_b0, f1_b1, f1_a1, f2_b0, f2_b1, f2_a1]`` where the two
        first-order Tustin sections ``y = b0 x + b1 x[-1] - a1 y[-1]`` are the lead
        factors and ``ki_half = dt / (2 T_I)`` scales the trapezoidal integrator.
        """
        f1 = _tustin_first_order(self.td_s, self.tf_s, self.dt_s)
        if self.current_comp_hz > 0:
            w = 2 * math.pi * self.current_comp_hz
            f2 = _tustin_first_order(1 / w, 1 / (self.current_comp_ratio * w), self.dt_s)
        else:
            f2 = (1.0, 0.0, 0.0)
        return np.array([self.kp_a_per_m, self.dt_s / (2 * self.ti_s), *f1, *f2])


def _tustin_first_order(t_zero_s: float, t_pole_s: float, dt_s: float) -> tuple[float, ...]:
    """Tustin coefficients (b0, b1, a1) of ``(1 + t_zero s)/(1 + t_pole s)``."""
    k = 2.0 / dt_s
    den = 1.0 + t_pole_s * k
    return ((1.0 + t_zero_s * k) / den, (1.0 - t_zero_s * k) / den, (1.0 - t_pole_s * k) / den)


def _stiffness_n_per_m(model: PlantParams, slope_bar_per_mm: float) -> float:
    """Return spring plus hydraulic stiffness ``K_spring + A_mc p'(x)`` at a map slope, N/m."""
    if not (slope_bar_per_mm >= 0):
        raise ValueError(f"slope_bar_per_mm={slope_bar_per_mm} must be non-negative")
    return model.spring_n_per_m + model.master_cylinder_area_m2 * slope_bar_per_mm * 1e8


def position_plant(
    model: PlantParams, slope_bar_per_mm: float, *, dt_s: float | None = POSITION_DT_S
) -> control.TransferFunction:
    """Linearised current-reference -> position model at a working point, eq. (4).

    Parameters
    ----------
    model : PlantParams
        Plant parameters.
    slope_bar_per_mm : float
        Local slope ``p'(x)`` of the map, bar/mm (0 in the dead zone).
    dt_s : float or None
        Sample time of the zero-order-hold discretisation, s; None for continuous time.
    """
    import control

    stiffness = _stiffness_n_per_m(model, slope_bar_per_mm)
    w_i = 2 * math.pi * model.current_bandwidth_hz
    g = control.tf(
        [model.force_per_amp_n_per_a],
        [model.equivalent_mass_kg, model.damping_n_s_per_m, stiffness],
    ) * control.tf([w_i], [1.0, w_i])
    return g if dt_s is None else control.c2d(g, dt_s, method="zoh")


def position_plant_response(
    model: PlantParams, slope_bar_per_mm: float, z: complex, *, dt_s: float = POSITION_DT_S
) -> complex:
    """:func:`position_plant`'s zero-order-hold ``G(z)`` at a point ``z`` (m/A).

    The exact hold equivalent (:func:`bbw.core.zoh.zoh`) of the states (position,
    velocity, current), ``G(z) = C (z I - A_d)^-1 B_d``, without a python-control
    transfer function (whose polynomial round trip carries ~4e-10 relative error here).

    Parameters
    ----------
    model : PlantParams
        Plant parameters.
    slope_bar_per_mm : float
        Local slope ``p'(x)`` of the map, bar/mm (0 in the dead zone).
    z : complex
        Where to evaluate, e.g. ``exp(j w dt)`` on the unit circle.
    dt_s : float
        Sample time of the hold, s.

    Returns
    -------
    complex
        The plant's response there, m/A.
    """
    mass_kg = model.equivalent_mass_kg
    w_i = 2 * math.pi * model.current_bandwidth_hz
    a_c = np.array([
        [0.0, 1.0, 0.0],
        [-_stiffness_n_per_m(model, slope_bar_per_mm) / mass_kg,
         -model.damping_n_s_per_m / mass_kg, model.force_per_amp_n_per_a / mass_kg],
        [0.0, 0.0, -w_i],
    ])
    a_d, b_d = zoh(a_c, np.array([[0.0], [0.0], [w_i]]), dt_s)
    return complex(np.linalg.solve(z * np.eye(3) - a_d, b_d)[0, 0])


@lru_cache(maxsize=64)
def design_position_controller(
    model: PlantParams, *, crossover_hz: float, dt_s: float = POSITION_DT_S
) -> PositionController:
    """Design the position controller for a crossover at ``crossover_hz``.

    The corners sit at fixed ratios of the crossover; ``k_p`` puts the discretised
    loop's gain (:meth:`PositionController.discrete_response` times
    :func:`position_plant_response`, no python-control) at 1 at the crossover for the
    dead-zone working point (above 10 Hz the working point changes the loop by less
    than 0.3 dB, Section III of the paper).

    Parameters
    ----------
    model : PlantParams
        The controller's model of the plant.
    crossover_hz : float
        Desired gain crossover of the loop, Hz.
    dt_s : float
        Sample time, s.
    """
    if not (0 < crossover_hz < 0.25 / dt_s):
        raise ValueError(f"crossover_hz={crossover_hz} must lie in (0, {0.25 / dt_s:g}) Hz")
    w_c = 2 * math.pi * crossover_hz
    unit = PositionController(
        kp_a_per_m=1.0,
        ti_s=1 / (_INTEGRAL_CORNER * w_c),
        td_s=1 / (_DERIVATIVE_CORNER * w_c),
        tf_s=1 / (2 * math.pi * _DERIVATIVE_FILTER_HZ),
        current_comp_hz=model.current_bandwidth_hz,
        current_comp_ratio=_CURRENT_COMPENSATION_RATIO,
        dt_s=dt_s,
    )
    z_c = complex(np.exp(1j * w_c * dt_s))
    gain = abs(unit.discrete_response(z_c) * position_plant_response(model, 0.0, z_c, dt_s=dt_s))
    return PositionController(
        kp_a_per_m=1.0 / gain,
        ti_s=unit.ti_s,
        td_s=unit.td_s,
        tf_s=unit.tf_s,
        current_comp_hz=unit.current_comp_hz,
        current_comp_ratio=unit.current_comp_ratio,
        dt_s=dt_s,
    )


@njit(cache=True)
def position_step(
    coef: np.ndarray, mem: np.ndarray, error_m: float, feedforward_a: float, limit_a: float
) -> float:
    """One tick of the discrete position controller.

    Parameters
    ----------
    coef : ndarray
        :meth:`PositionController.coefficients`.
    mem : ndarray, shape (6,)
        Controller memory, updated in place:
        ``[e[-1], f1[-1], f2[-1], integrator_a, saturated, unused]``.
    error_m : float
        Position reference minus measured position, m.
    feedforward_a : float
        Current added ahead of saturation, A.
    limit_a : float
        Current limit, A (the output is clipped to +-limit_a).

    Returns
    -------
    float
        Current reference, A.
    """
    kp = coef[0]
    f1 = coef[2] * error_m + coef[3] * mem[0] - coef[4] * mem[1]
    f2 = coef[5] * f1 + coef[6] * mem[1] - coef[7] * mem[2]
    increment = kp * coef[1] * (f2 + mem[2])
    integrator = mem[3] + increment
    raw = feedforward_a + kp * f2 + integrator
    out = raw
    saturated = 0.0
    if raw > limit_a:
        out = limit_a
        saturated = 1.0
        if increment > 0:
            integrator = mem[3]
    elif raw < -limit_a:
        out = -limit_a
        saturated = 1.0
        if increment < 0:
            integrator = mem[3]
    mem[0] = error_m
    mem[1] = f1
    mem[2] = f2
    mem[3] = integrator
    mem[4] = saturated
    return out
