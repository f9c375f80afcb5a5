"""The on-line play estimate (:mod:`bbw.core.play_estimate`), called alone on its block.

The bank is fed a piston travel and the pressure a known map gives through a known
play and first-order lag, discretised as the kernel does it (the map side of the play
from the position, then ``1 - exp(-dt/T)`` at 1 kHz), so that the candidate equal to
the plant's play fits exactly. The travel is a small oscillation about 8 bar (the
sweep's working point), where the play shows at every reversal.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bbw.core.play_estimate import (
    PLAY_H,
    PLAY_M,
    PLAY_STATE_SIZE,
    play_bank_step,
    play_estimate_step,
)
from bbw.core.rates import POSITION_DT_S, POSITION_SUBSTEPS

B_BAR_PER_MM, A_BAR_PER_MM2, X_DZ_MM = 2.0, 2.0, 2.0
LAG_ALPHA = 1.0 - math.exp(-POSITION_DT_S / 0.005)


def _oscillation(play_mm: float, *, use: bool = True, start_mm: float = 0.01,
                 amplitude_mm: float = 0.08, seconds: float = 2.0) -> np.ndarray:
    """A play block after ``seconds`` of a 3 + 7 Hz oscillation of ``amplitude_mm`` each
    about 1.56 mm past the dead zone (8 bar) on a plant of play ``play_mm``."""
    play = np.zeros(PLAY_STATE_SIZE)
    play[PLAY_H] = start_mm * 1e-3
    xh = f1 = f2 = 0.0
    for tick in range(int(seconds / POSITION_DT_S)):
        t_s = tick * POSITION_DT_S
        x_mm = X_DZ_MM + 1.56 + amplitude_mm * (
            math.sin(2 * math.pi * 3.0 * t_s) + math.sin(2 * math.pi * 7.0 * t_s + 1.0))
        if x_mm > xh + play_mm:
            xh = x_mm - play_mm
        elif x_mm < xh - play_mm:
            xh = x_mm + play_mm
        d_mm = max(xh - X_DZ_MM, 0.0)
        f1 += (d_mm - f1) * LAG_ALPHA
        f2 += (d_mm * d_mm - f2) * LAG_ALPHA
        p_bar = B_BAR_PER_MM * f1 + A_BAR_PER_MM2 * f2
        play_bank_step(play, x_mm, X_DZ_MM, LAG_ALPHA, p_bar, use)
        if tick % POSITION_SUBSTEPS == 0:
            play_estimate_step(play)
    return play


@pytest.mark.parametrize("play_mm", [0.0, 0.02, 0.035, 0.05])
def test_the_estimate_finds_the_plants_play(play_mm: float) -> None:
    # starting from the model's 0.01 mm: within 0.004 mm, 0.4 of the grid's 0.01 mm step
    # (the parabola through three residuals of a curve that is not one errs by a
    # fraction of a step; 0.004 mm is 0.03 bar at 8 bar, under U's pressure quantum)
    play = _oscillation(play_mm)
    assert abs(play[PLAY_H] * 1e3 - play_mm) <= 0.004


def test_no_statistics_while_not_in_use() -> None:
    # ``use`` False (released, a sensor fault, in the dead zone): the estimate stays
    play = _oscillation(0.05, use=False)
    assert play[PLAY_H] == pytest.approx(0.01e-3, rel=0, abs=0)
    assert np.all(play[PLAY_M:PLAY_H] == 0.0)
