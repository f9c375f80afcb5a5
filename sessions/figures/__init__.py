"""The paper's figures from our own runs (``bbw figures``).

Each ``fig*`` function runs what its figure needs (scenarios, the experiments of
:mod:`bbw.core.analysis.experiments`, the loop models of
:mod:`bbw.core.analysis.stability`) and draws it (:mod:`bbw.sessions.figures.base`);
:data:`FIGURES` lists them (``figNN_<name>.png``) and :func:`make_figures` writes them;
:mod:`bbw.sessions.figures.report` puts their numbers beside the paper's claims.
Runs use the default parameters (the ``tuned`` preset) unless a figure says otherwise.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from bbw.sessions.figures.adaptation import fig14, fig15, fig16
from bbw.sessions.figures.base import DPI, FigureContext, FigureOutput, FigureSpec
from bbw.sessions.figures.identification import fig02, fig04, fig05, fig06
from bbw.sessions.figures.loop import fig10, fig11, fig12, fig13

__all__ = ["FIGURES", "make_figures"]

#: Every figure by id, in the paper's order.
FIGURES: dict[str, FigureSpec] = {s.id: s for s in (
    FigureSpec("fig02", "fig02_quasi_static_map", "Quasi-static map (ramp)", fig02),
    FigureSpec("fig04", "fig04_current_position_frf", "Current -> position FRFs", fig04),
    FigureSpec("fig05", "fig05_position_steps", "Position-loop validation", fig05),
    FigureSpec("fig06", "fig06_position_pressure_frf", "x_ref -> p FRFs, Hammerstein", fig06),
    FigureSpec("fig10", "fig10_circle_criterion", "Nyquist and the circle criterion", fig10),
    FigureSpec("fig11", "fig11_sharp_braking", "Sharp braking", fig11),
    FigureSpec("fig12", "fig12_fine_modulation", "Fine modulation", fig12),
    FigureSpec("fig13", "fig13_step_response", "Step response vs 15 Hz ideal", fig13),
    FigureSpec("fig14", "fig14_adaptation", "Adaptation: MSE and estimates", fig14),
    FigureSpec("fig15", "fig15_knock_off_tracking", "Knock-off vs nominal tracking", fig15),
    FigureSpec("fig16", "fig16_knock_off_map", "Knock-off position-pressure curve", fig16),
)}


def make_figures(out_dir: Path, *, ids: Sequence[str] | None = None,
                 overrides: dict[str, Any] | None = None,
                 progress: Callable[[str], None] | None = None) -> list[FigureOutput]:
    """Write the figures ``ids`` (default all of :data:`FIGURES`) into ``out_dir`` as PNG;
    ``KeyError`` for an unknown id, before anything runs."""
    ids = list(FIGURES) if ids is None else list(ids)
    unknown = [i for i in ids if i not in FIGURES]
    if unknown:
        raise KeyError(f"unknown figure(s) {', '.join(unknown)}; known: {', '.join(FIGURES)}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ctx = FigureContext(overrides)
    outputs = []
    for i in ids:
        spec = FIGURES[i]
        if progress is not None:
            progress(f"figures: {spec.id} {spec.title}")
        fig, numbers = spec.make(ctx)
        path = out_dir / f"{spec.stem}.png"
        fig.savefig(path, dpi=DPI)
        outputs.append(FigureOutput(spec.id, path, spec.title, numbers))
    return outputs
