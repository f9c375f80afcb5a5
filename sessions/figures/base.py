"""What every figure of ``bbw figures`` shares: the runs' context, the figure record and
the drawing style.

A figure is a :class:`FigureSpec`: ``make(ctx)`` runs what the figure needs through a
:class:`FigureContext` (which caches the scenario runs figures share), draws it on a bare
matplotlib :class:`~matplotlib.figure.Figure` (the Agg canvas, no pyplot state) and
returns it with the numbers the report puts beside the paper's claims.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bbw.core.params import Params, with_overrides
from bbw.core.simulation import PRESSURE_RATE_HZ
from bbw.sessions.runner import SessionResult, run_scenario

if TYPE_CHECKING:  # matplotlib loads when a figure is drawn, not on import
    from matplotlib.figure import Figure

__all__ = [
    "COLORS", "DPI", "DT_S", "SIZE", "FigureContext", "FigureOutput", "FigureSpec",
    "current_limits", "event_slice", "grid", "inset", "new_figure",
]

#: The pressure-loop tick of the telemetry the figures draw, s.
DT_S = 1.0 / PRESSURE_RATE_HZ
#: Default figure size, inches.
SIZE = (9.0, 5.6)
#: Resolution of the PNG files, dots per inch.
DPI = 110
#: The colours of the traces, by role.
COLORS = {"ref": "#222222", "meas": "#1f77b4", "alt": "#d62728", "ideal": "#2ca02c",
          "aux": "#ff7f0e", "grey": "#888888"}


class FigureContext:
    """The parameters of the figures' runs and a cache of the scenario runs they share
    (Figs. 15 and 16 draw the same ``knock-off`` run)."""

    def __init__(self, overrides: dict[str, Any] | None = None) -> None:
        self.overrides = dict(overrides or {})
        self.params = with_overrides(Params(), self.overrides)
        self._runs: dict[tuple, SessionResult] = {}

    def run(self, scenario: str, **extra: Any) -> SessionResult:
        """Scenario ``scenario`` with the context's overrides plus ``extra`` (cached)."""
        key = (scenario, tuple(sorted(extra.items())))
        if key not in self._runs:
            self._runs[key] = run_scenario(scenario, {**self.overrides, **extra})
        return self._runs[key]


@dataclass(frozen=True)
class FigureSpec:
    """How to make one figure: ``make(ctx) -> (Figure, numbers)``."""

    id: str
    stem: str
    title: str
    make: Callable[[FigureContext], tuple[Figure, dict[str, Any]]]


@dataclass
class FigureOutput:
    """A written figure: its id, file, title and the numbers behind it."""

    id: str
    path: Path
    title: str
    numbers: dict[str, Any] = field(default_factory=dict)


def new_figure(title: str, size: tuple[float, float] = SIZE) -> Figure:
    """An empty figure with its bold title."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    fig.suptitle(title, fontsize=12, fontweight="bold")
    return fig


def grid(*axes: Any) -> None:
    """Light major and minor grid lines on each of ``axes``."""
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)


def current_limits(ax: Any, limit_a: float) -> None:
    """Dotted lines at the current limit ``+-limit_a``, A."""
    for v in (limit_a, -limit_a):
        ax.axhline(v, color=COLORS["grey"], ls=":", lw=1)


def inset(ax: Any, xlabel: str, ylabel: str) -> None:
    """Small ticks, labels and grid for an inset axis."""
    ax.tick_params(labelsize=6)
    ax.locator_params(nbins=4)
    ax.set_xlabel(xlabel, fontsize=6)
    ax.set_ylabel(ylabel, fontsize=6)
    ax.grid(True, alpha=0.3)


def event_slice(result: SessionResult, index: int, pad_s: float = 0.05) -> slice:
    """The telemetry rows of braking event ``index``, ``pad_s`` either side."""
    e, t = result.events[index], result.telemetry["t_s"]
    return slice(*np.searchsorted(t, [e.t_start_s - pad_s, e.t_end_s + pad_s]))
