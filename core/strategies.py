"""The control strategies ``controller.strategy`` selects: one table.

Each :class:`Strategy` names the architecture, the code the kernel branches on
(:attr:`bbw.core.kernel_state.KernelConfig.strategy`), whether the map estimator runs,
its 200 Hz step (:mod:`bbw.core.strategy_steps`) and whether that step drives the
current itself. The parameter choices
(:class:`bbw.core.params.ControllerParams`), the kernel's codes and the strategies
``bbw compare`` runs are derived from :data:`STRATEGIES`. Designs of the baselines:
:mod:`bbw.core.baselines`.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "STRATEGIES",
    "STRATEGY_CASCADE",
    "STRATEGY_CODES",
    "STRATEGY_DIRECT_PID",
    "STRATEGY_HYBRID",
    "STRATEGY_NAMES",
    "STRATEGY_NO_RETRACT",
    "Strategy",
    "strategy_named",
]


@dataclass(frozen=True)
class Strategy:
    """One control architecture.

    Attributes
    ----------
    name : str
        The value of ``controller.strategy``.
    code : float
        Its code in :attr:`bbw.core.kernel_state.KernelConfig.strategy`.
    estimator : bool
        The recursive map estimator runs (``estimator.enabled`` permitting).
    pressure_step : str
        The 200 Hz step of :mod:`bbw.core.strategy_steps` in OPERATIVE ZONE.
    drives_current : bool
        The pressure step sets the current itself; the position loop idles
        (:func:`bbw.core.strategy_steps.direct_position_step`).
    description : str
        What it is, with the paper's reference.
    """

    name: str
    code: float
    estimator: bool
    pressure_step: str
    drives_current: bool
    description: str


#: The strategies, the paper's first (the order of ``bbw compare``).
STRATEGIES: tuple[Strategy, ...] = (
    Strategy(
        "adaptive-cascade", 0.0, True, "cascade_pressure_step", False,
        "the paper's design: pressure loop -> position target -> position loop, adaptive",
    ),
    Strategy(
        "direct-pid", 1.0, False, "direct_pid_step", True,
        "ref. [19]: a pressure PID straight on the current, no position loop in the path",
    ),
    Strategy(
        "hybrid", 2.0, False, "hybrid_step", False,
        "refs. [18], [19]: position control on the model map, then the pressure loop",
    ),
    Strategy(
        "no-retract", 3.0, True, "cascade_pressure_step", False,
        "ref. [17]: the adaptive cascade resting past the dead zone, never retracting",
    ),
)
#: The values of ``controller.strategy``, in table order.
STRATEGY_NAMES: tuple[str, ...] = tuple(s.name for s in STRATEGIES)
#: ``controller.strategy`` name -> code of
#: :attr:`bbw.core.kernel_state.KernelConfig.strategy`.
STRATEGY_CODES: dict[str, float] = {s.name: s.code for s in STRATEGIES}


_BY_NAME: dict[str, Strategy] = {s.name: s for s in STRATEGIES}


def strategy_named(name: str) -> Strategy:
    """The :class:`Strategy` called ``name`` (``KeyError`` if there is none)."""
    return _BY_NAME[name]


# The codes the kernel branches on (numba reads them as constants).
STRATEGY_CASCADE = STRATEGY_CODES["adaptive-cascade"]
STRATEGY_DIRECT_PID = STRATEGY_CODES["direct-pid"]
STRATEGY_HYBRID = STRATEGY_CODES["hybrid"]
STRATEGY_NO_RETRACT = STRATEGY_CODES["no-retract"]
