"""The sampled-data certificate of the pressure loop's schedule on the estimator's confidence.

Measured at the defaults (tuned preset: caution 2 at zero confidence, correction PI from
5 Hz to 8 Hz; prior [0.25, 4], residual 25 %), for the report:

    every level of [0.25, 4] holds; worst margin 0.0146 at confidence 1 (8 Hz, k in
    [0.75, 1.25]), 0.0174 at confidence 0 (5 Hz, k in [0.5, 8], k3 = 4, 30.5 Hz, slope
    18 bar/mm); largest prior certified at every level [0.245, 4.08]; residual 30 %: the
    confident level fails
    no caution and 8 Hz throughout: [0.4, 2.5] fails at confidence 0 (margin -0.14)
    8 Hz at zero confidence: [0.25, 4] fails there (k in [0.5, 8], margin -0.27)
    no caution (stiffness 1): [0.25, 4] fails at confidence 0 (k in [0.25, 4] at 5 Hz)

Tolerances: a margin is a distance in the Nyquist plane, evaluated on a 3300-point
frequency grid refined between the grid's neighbours to 1e-9 of the frequency, on a grid
of k3 whose ends are where the worst case sits (61 points instead of 15 give the same
0.01742 to 1e-6), so a margin above 0.005 is a certificate and not grid luck.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from bbw.core.analysis.stability import StabilityError, certify_families, loop_families
from bbw.core.analysis.stability_schedule import (
    DEFAULT_CONFIDENCES,
    RESIDUAL_MISMATCH,
    largest_scheduled_sector,
    schedule_at,
    scheduled_certificate,
    unexcluded_interval,
)
from bbw.core.kernel_state import S_CONFIDENCE, S_RLS
from bbw.core.params import Params, with_overrides
from bbw.core.simulation import Simulation
from bbw.sessions.scenarios import get_scenario

ISSUE_SECTOR = (0.4, 2.5)
PAPER_SECTOR = (0.25, 4.0)
#: Margin that is a certificate, not the grids' error (module docstring).
MARGIN_TOL = 0.005


@pytest.fixture(scope="module")
def paper_schedule():
    return scheduled_certificate(Params(), PAPER_SECTOR)


def test_the_schedule_is_the_kernels():
    """The caution and the correction's bandwidth at a confidence are the kernel's own
    (bbw.core.caution on the kernel configuration of the preset)."""
    params = Params()
    assert schedule_at(params, 0.0) == pytest.approx((2.0, 5.0))
    assert schedule_at(params, 0.5) == pytest.approx((1.5, 6.5))
    assert schedule_at(params, 1.0) == pytest.approx((1.0, 8.0))
    paper = with_overrides(params, {"controller.preset": "paper"})
    assert schedule_at(paper, 0.0) == pytest.approx((1.0, 15.0))
    assert schedule_at(paper, 1.0) == pytest.approx((1.0, 15.0))


def test_the_unexcluded_interval_shrinks_from_the_prior_to_the_fit():
    lo, hi = PAPER_SECTOR
    assert unexcluded_interval(0.0, PAPER_SECTOR) == pytest.approx(PAPER_SECTOR)
    assert unexcluded_interval(1.0, PAPER_SECTOR) == pytest.approx(
        (1 - RESIDUAL_MISMATCH, 1 + RESIDUAL_MISMATCH))
    # after n updates 1 - c = 0.9**n of the prior is left: one update removes 10 % of
    # the prior's spread
    one = unexcluded_interval(0.1, PAPER_SECTOR)
    assert one[1] == pytest.approx(0.9 * hi + 0.1 * (1 + RESIDUAL_MISMATCH))
    intervals = [unexcluded_interval(c, PAPER_SECTOR) for c in DEFAULT_CONFIDENCES]
    for wide, narrow in zip(intervals, intervals[1:], strict=False):
        assert wide[0] < narrow[0] and narrow[1] < wide[1]


def test_the_schedule_certifies_the_papers_sector(paper_schedule):
    """The caution puts the whole prior on the stiff side of the plant at zero confidence
    (k in [0.5, 8]: loop gain at most 2), where the 5 Hz correction is certified; the
    bandwidth rises only as fast as the interval narrows."""
    cert = paper_schedule
    assert [lv.confidence for lv in cert.levels] == list(DEFAULT_CONFIDENCES)
    assert cert.certified and all(lv.holds for lv in cert.levels)
    assert cert.margin > MARGIN_TOL
    first, last = cert.levels[0], cert.levels[-1]
    assert first.k_interval == pytest.approx((0.5, 8.0))
    assert first.bandwidth_hz == pytest.approx(5.0) and last.bandwidth_hz == pytest.approx(8.0)
    assert last.k_interval == pytest.approx((0.75, 1.25))
    assert cert.worst_confidence in (0.0, 1.0)  # the two ends bind, 0.0146 and 0.0174
    assert all(lv.lag_interval == PAPER_SECTOR for lv in cert.levels)


def test_the_schedule_certifies_the_issue_sector_with_room():
    cert = scheduled_certificate(Params(), ISSUE_SECTOR)
    assert cert.certified
    assert cert.margin > 0.1


def test_an_unscheduled_loop_fails_the_issue_sector():
    """Neither caution nor a lower cautious bandwidth (8 Hz on the estimate from the first
    update on): the zero-confidence level sees [0.4, 2.5] at 8 Hz and fails."""
    flat = with_overrides(Params(), {"controller.cautious_correction_bandwidth_hz": 8.0,
                                     "controller.caution_stiffness": 1.0})
    cert = scheduled_certificate(flat, ISSUE_SECTOR, confidences=(0.0, 0.5, 1.0))
    assert not cert.certified
    assert not cert.levels[0].holds and cert.levels[0].certificate.margin < -MARGIN_TOL
    assert cert.levels[-1].holds


def test_the_papers_sector_needs_both_the_caution_and_the_low_bandwidth():
    """8 Hz at zero confidence fails [0.5, 8] (the caution alone is not enough); without
    the caution the 5 Hz loop sees the paper's [0.25, 4] itself, whose soft side is a loop
    gain of 4, and fails (the figure of [0.36, 2.75])."""
    fast = with_overrides(Params(), {"controller.cautious_correction_bandwidth_hz": 8.0})
    bold = with_overrides(Params(), {"controller.caution_stiffness": 1.0})
    for params, k_interval in ((fast, (0.5, 8.0)), (bold, PAPER_SECTOR)):
        level = scheduled_certificate(params, PAPER_SECTOR, confidences=(0.0,)).levels[0]
        assert level.k_interval == pytest.approx(k_interval)
        assert not level.holds and level.certificate.margin < -MARGIN_TOL


def test_without_an_estimator_only_zero_confidence_is_checked():
    """The confidence grows with the estimator's updates only: without them the loop
    stays at zero confidence, with neither caution nor schedule (the kernel's config)."""
    off = with_overrides(Params(), {"estimator.enabled": False})
    cert = scheduled_certificate(off, ISSUE_SECTOR)
    assert [lv.confidence for lv in cert.levels] == [0.0]
    assert cert.levels[0].caution == 1.0 and cert.levels[0].bandwidth_hz == pytest.approx(8.0)


def test_the_largest_scheduled_sector_holds_the_papers_and_no_more():
    """Bisection on the prior [1/K, K]: certified at its answer, not 2 % beyond (its
    tolerance 0.2 %). Three levels suffice: zero confidence binds (above)."""
    levels = (0.0, 0.5, 1.0)
    (lo, hi), at_edge = largest_scheduled_sector(Params(), confidences=levels)
    assert lo == pytest.approx(1 / hi)
    assert 4.0 <= hi < 4.5
    assert at_edge is not None and at_edge.certified
    beyond = scheduled_certificate(Params(), (lo / 1.02, hi * 1.02), confidences=levels)
    assert not beyond.certified


def test_a_levels_widest_certified_interval_is_its_edge():
    """At zero confidence the 5 Hz loop is certified a little beyond [0.5, 8], about the
    same centre; 1 % further out it is not (bisection tolerance 0.2 %)."""
    cert = scheduled_certificate(Params(), PAPER_SECTOR, confidences=(0.0,), widest=True,
                                 rel_tol=0.002)
    level = cert.levels[0]
    lo, hi = level.certified_interval
    k_lo, k_hi = level.k_interval
    assert lo < k_lo and k_hi < hi
    assert math.sqrt(lo * hi) == pytest.approx(math.sqrt(k_lo * k_hi))
    fams = [f.with_gain(2 * math.pi * level.bandwidth_hz)
            for f in loop_families(Params(), "sampled")]

    def certified(sector):
        return certify_families(fams, sector, n_k3=15, hold="interpolate",
                                k3_range=level.lag_interval).certified

    assert certified((lo, hi))
    assert not certified((lo / 1.01, hi * 1.01))


@pytest.mark.parametrize("kwargs,phrase", [
    ({"confidences": (1.5,)}, "must lie in [0, 1]"),
    ({"confidences": ()}, "no confidence level"),
    ({"residual": 0.0}, "residual=0.0"),
    ({"prior": (4.0, 0.25)}, "LO < HI"),
])
def test_bad_questions_are_refused(kwargs, phrase):
    with pytest.raises(StabilityError, match=re.escape(phrase)):
        scheduled_certificate(Params(), **kwargs)


# --- the premise, on the kernel ----------------------------------------------------------


def _loop_mismatch(scenario: str, a_factor: float, b_factor: float):
    """Per tick of ``scenario`` on a plant with its map scaled: the confidence, and the
    loop's mismatch between 0.5 and 40 bar, the slope of the map the kernel inverts
    (caution times the estimate) over the plant's at the same travel, lowest and highest."""
    base = with_overrides(Params(), {"plant.a_bar_per_mm2": 2.0 * a_factor,
                                     "plant.b_bar_per_mm": 2.0 * b_factor})
    params, inputs = get_scenario(scenario).build(base)
    sim = Simulation(params, inputs)
    a_true = inputs.a_true_bar_per_mm2
    b_true = inputs.b_true_bar_per_mm
    rows = []
    while not sim.done:
        k = sim.tick
        a = params.plant.a_bar_per_mm2 if a_true is None else a_true[k]
        b = params.plant.b_bar_per_mm if b_true is None else b_true[k]
        sim.step(1)
        b_hat, a_hat = sim.state[S_RLS], sim.state[S_RLS + 1]
        c = min(float(sim.state[S_CONFIDENCE]), 1.0)
        caution, _ = schedule_at(params, c)
        d = np.array([2 * p / (b + math.sqrt(b * b + 4 * a * p)) for p in (0.5, 40.0)])
        d = np.linspace(d[0], d[1], 40)
        ratio = caution * (2 * a_hat * d + b_hat) / (2 * a * d + b)
        rows.append((c, caution, float(ratio.min()), float(ratio.max())))
    return rows


@pytest.mark.slow
def test_the_kernels_mismatch_stays_inside_the_interval_of_its_confidence():
    """The premise of the schedule's certificate, on the kernel (about 10 s): over the
    nine map corners of U (a, b x0.5-2, the model nominal, so inside the prior) on ``step``
    and ``sharp-braking``, at every tick, the loop's mismatch over the operative range lies
    in caution(c) times the interval the estimator cannot exclude at its confidence c
    (the confidence reaches 1). A knock-off is where the premise ends: the map changes
    under a confident estimator, and the mismatch leaves the interval (2.7 against 1.25)."""
    reached = 0.0
    for scenario in ("step", "sharp-braking"):
        for fa in (0.5, 1.0, 2.0):
            for fb in (0.5, 1.0, 2.0):
                for c, caution, lo, hi in _loop_mismatch(scenario, fa, fb):
                    e_lo, e_hi = unexcluded_interval(c, PAPER_SECTOR)
                    assert caution * e_lo <= lo and hi <= caution * e_hi, (scenario, fa, fb, c)
                    reached = max(reached, c)
    assert reached > 0.99
    knock_off = _loop_mismatch("knock-off", 0.5, 2.0)
    assert any(hi > 1.5 * caution * unexcluded_interval(c, PAPER_SECTOR)[1]
               for c, caution, _, hi in knock_off)
