"""How the plant's position-pressure map changes with time.

The paper models every change of the operative zone (temperature, pad wear,
knock-off) as a dilation of the map on the position axis: the same pressure needs
``lam`` times the travel beyond the dead zone, ``p = a (d/lam)^2 + b (d/lam)``, i.e.
``a' = a / lam^2`` and ``b' = b / lam``. The dead zone itself does not move
(Section III). This module turns a dilation schedule into per-tick ``a`` and ``b``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bbw.core.first_order_filter import first_order_filter

__all__ = ["StintDrift", "dilated_map"]


def dilated_map(
    a_bar_per_mm2: float, b_bar_per_mm: float, dilation: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-tick map coefficients for a dilation schedule.

    Parameters
    ----------
    a_bar_per_mm2, b_bar_per_mm : float
        The nominal map.
    dilation : ndarray
        Travel multiplier per tick (1 = nominal, > 1 = more travel needed).

    Returns
    -------
    a, b : ndarray
        ``a / dilation**2`` (bar/mm^2) and ``b / dilation`` (bar/mm).
    """
    dilation = np.asarray(dilation, dtype=float)
    if not np.all(dilation > 0):
        raise ValueError("dilation must be positive everywhere")
    return a_bar_per_mm2 / dilation**2, b_bar_per_mm / dilation


@dataclass
class StintDrift:
    """Dilation from brake temperature and pad wear over a stint, block by block.

    The disc-pad temperature rise ``T`` (K above ambient) grows with the braking work,
    taken proportional to the requested pressure, and relaxes with ``cooling_time_s``:
    ``dT/dt = heat * p_ref - T / cooling_time``. Hot pads and fluid need more travel
    (``dilation_per_k``) and worn pads more still, growing with the integral of the
    pressure (``wear_per_bar_s``). Each :meth:`advance` takes the next block of the
    reference and continues the temperature and the pressure sum where the previous one
    left them: the blocks' values are those of one call on the whole reference, bit for
    bit (the same operations in the same order), whatever the blocks.

    Parameters
    ----------
    dt_s : float
        Tick, s.
    heat_per_bar_s_k : float
        Temperature rise per unit of pressure-time, K/(bar s).
    cooling_time_s : float
        Time constant of the cooling, s.
    dilation_per_k : float
        Travel multiplier gained per K of temperature rise.
    wear_per_bar_s : float
        Travel multiplier gained per bar s of braking (pad wear).
    temperature_k : float
        Temperature rise above ambient before the first block, K; updated by
        :meth:`advance`.
    pressure_sum_bar : float
        Sum of the reference over the ticks before the first block, bar; updated by
        :meth:`advance`.
    """

    dt_s: float
    heat_per_bar_s_k: float = 1.5
    cooling_time_s: float = 60.0
    dilation_per_k: float = 1.0e-3
    wear_per_bar_s: float = 2.0e-6
    temperature_k: float = 0.0
    pressure_sum_bar: float = 0.0

    def __post_init__(self) -> None:
        if not (self.dt_s > 0):
            raise ValueError(f"dt_s={self.dt_s} must be positive")

    def advance(self, p_ref_bar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The next block of the stint.

        Parameters
        ----------
        p_ref_bar : ndarray
            Lever reference per tick of the block, bar.

        Returns
        -------
        dilation : ndarray
            Travel multiplier per tick.
        temperature_k : ndarray
            Temperature rise above ambient per tick, K.
        """
        p = np.asarray(p_ref_bar, dtype=float)
        if p.size == 0:
            return np.empty(0), np.empty(0)
        decay = np.exp(-self.dt_s / self.cooling_time_s)
        heat = self.heat_per_bar_s_k * p * self.dt_s
        # T[k] = T[k-1] * decay + heat[k], from the block before's last temperature
        temperature = first_order_filter(heat, decay, y0=self.temperature_k)
        total = np.cumsum(np.concatenate([[self.pressure_sum_bar], p]))[1:]
        self.temperature_k = float(temperature[-1])
        self.pressure_sum_bar = float(total[-1])
        wear = self.wear_per_bar_s * total * self.dt_s
        return 1.0 + self.dilation_per_k * temperature + wear, temperature
