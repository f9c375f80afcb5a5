"""The plot of a campaign over an uncertainty set (``bbw analyze robustness --uncertainty U
--plot FILE``): every plant's figures against the two ranges that explain most misses, the
hydraulic lag and the play, with the targets of :data:`bbw.sessions.worst_case.FIGURES`.

Four panels: the 5→10 bar rise over the plant's time-optimal rise against T_i; the rise
itself against the play; the coherence-gated sweep bandwidth against the play (plants
without a coherent bandwidth drawn at 0 Hz as crosses); the overshoots against T_i. Each
point is one plant, coloured by the other range; a point beyond its target's line misses.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import PathCollection
from matplotlib.figure import Figure

from bbw.sessions.figures.base import COLORS, grid, new_figure
from bbw.sessions.worst_case import FIGURES, TIGHT_PLAY_MM
from bbw.sessions.worst_case import Figure as TableFigure

__all__ = ["CampaignPoint", "campaign_figure"]


@dataclass(frozen=True)
class CampaignPoint:
    """One plant of a campaign as the plot draws it.

    Attributes
    ----------
    lag_ms : float
        Its hydraulic lag T_i, ms.
    play_mm : float
        Its play (half-width), mm.
    figures : mapping
        Its figures (the keys of :data:`bbw.sessions.worst_case.FIGURES`; NaN where a run
        gave none).
    """

    lag_ms: float
    play_mm: float
    figures: Mapping[str, float]

    def value(self, key: str) -> float:
        return float(self.figures.get(key, math.nan))


def _table_figure(key: str, play: str = "all") -> TableFigure:
    return next(f for f in FIGURES if f.key == key and f.play == play)


def _target(ax: Axes, figure: TableFigure, x_span: tuple[float, float] | None = None,
            color: str = COLORS["alt"]) -> None:
    """The target of ``figure`` as a dashed line (over ``x_span`` if given)."""
    assert figure.target is not None
    if x_span is None:
        ax.axhline(figure.target, color=color, ls="--", lw=1.0)
    else:
        ax.hlines(figure.target, *x_span, color=color, ls="--", lw=1.0)


def _scatter(ax: Axes, x: np.ndarray, y: np.ndarray, c: np.ndarray, cmap: str,
             vmax: float) -> PathCollection:
    return ax.scatter(x, y, c=c, cmap=cmap, vmin=0.0, vmax=vmax, s=14, edgecolors="none")


def _missed(points: Sequence[CampaignPoint], figure: TableFigure) -> int:
    return sum(not figure.met(p.value(figure.key)) for p in points
               if figure.applies(p.play_mm))


def _panel(fig: Figure, ax: Axes, points: Sequence[CampaignPoint], figure: TableFigure,
           x: tuple[np.ndarray, str], colour: tuple[np.ndarray, str, str, float],
           ylabel: str, name: str) -> None:
    """One panel: ``figure`` of every plant against ``x`` (values, label), coloured by
    ``colour`` (values, label, colour map, top of its scale), the target dashed and the
    misses counted in the title."""
    values = np.array([p.value(figure.key) for p in points])
    drawn = _scatter(ax, x[0], values, colour[0], colour[2], colour[3])
    _target(ax, figure)
    ax.set_xlabel(x[1])
    ax.set_ylabel(ylabel)
    ax.set_title(f"{name}: {_missed(points, figure)} of {len(points)} above "
                 f"{figure.target:g}{' ' + figure.unit if figure.unit else ''}", fontsize=10)
    fig.colorbar(drawn, ax=ax, label=colour[1])


def campaign_figure(points: Sequence[CampaignPoint], title: str) -> Figure:
    """The four panels of the module docstring for ``points``, titled ``title``."""
    if not points:
        raise ValueError("a campaign plot needs at least one plant")
    lag = np.array([p.lag_ms for p in points])
    play = np.array([p.play_mm for p in points])
    lag_max_ms = float(max(lag.max(), 1e-9))
    play_max_mm = float(max(play.max(), 1e-9))
    fig = new_figure(title, size=(11.0, 8.0))
    (ax_ratio, ax_rise), (ax_bw, ax_os) = fig.subplots(2, 2)

    ratio, rise = _table_figure("rise_ratio"), _table_figure("rise_5_10_ms")
    _panel(fig, ax_ratio, points, ratio, (lag, "hydraulic lag T_i [ms]"),
           (play, "play [mm]", "viridis", play_max_mm),
           "5→10 bar rise / time-optimal rise [-]", "rise ratio")
    _panel(fig, ax_rise, points, rise, (play, "play [mm]"),
           (lag, "T_i [ms]", "plasma", lag_max_ms), "5→10 bar rise, 10–90 % [ms]", "rise")

    tight, wide = _table_figure("bandwidth_hz", "tight"), _table_figure("bandwidth_hz", "wide")
    bandwidth = np.array([p.value(tight.key) for p in points])
    coherent = np.isfinite(bandwidth)
    sc = _scatter(ax_bw, play[coherent], bandwidth[coherent], lag[coherent], "plasma", lag_max_ms)
    ax_bw.scatter(play[~coherent], np.zeros(int((~coherent).sum())), marker="x", s=18,
                  color=COLORS["grey"], label="no coherent bandwidth")
    _target(ax_bw, tight, (0.0, TIGHT_PLAY_MM))
    _target(ax_bw, wide, (TIGHT_PLAY_MM, play_max_mm))
    ax_bw.set_xlabel("play [mm]")
    ax_bw.set_ylabel("sweep bandwidth, coherence ≥ 0.8 [Hz]")
    ax_bw.set_title(f"sweep: {_missed(points, tight) + _missed(points, wide)} of "
                    f"{len(points)} below target", fontsize=10)
    if not coherent.all():
        ax_bw.legend(loc="upper right", fontsize=8)
    fig.colorbar(sc, ax=ax_bw, label="T_i [ms]")

    overshoots = (("overshoot_5_10_pct", "o", COLORS["meas"]),
                  ("first_contact_overshoot_pct", "^", COLORS["aux"]),
                  ("later_overshoot_pct", "s", COLORS["ideal"]))
    over = sum(any(not _table_figure(key).met(p.value(key)) for key, _, _ in overshoots)
               for p in points)
    for key, marker, color in overshoots:
        figure = _table_figure(key)
        ax_os.scatter(lag, [p.value(key) for p in points], marker=marker, s=12, color=color,
                      label=f"{figure.label} (≤ {figure.target:g} %)")
        _target(ax_os, figure, color=color)
    ax_os.set_xlabel("hydraulic lag T_i [ms]")
    ax_os.set_ylabel("overshoot [%]")
    ax_os.set_title(f"overshoots: {over} of {len(points)} plants over a target", fontsize=10)
    ax_os.legend(loc="upper left", fontsize=7)
    grid(ax_ratio, ax_rise, ax_bw, ax_os)
    return fig
