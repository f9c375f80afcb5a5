"""The sampled-data certificate of the pressure loop scheduled on the estimator's confidence.

The kernel schedules two things on the estimator's confidence ``c`` in [0, 1]
(:mod:`bbw.core.caution`): the map the pressure loop inverts, ``caution(c)`` times the
estimate (:func:`bbw.core.caution.caution_factor`), and the correction PI's bandwidth
(:func:`bbw.core.caution.correction_scale`), from
``controller.cautious_correction_bandwidth_hz`` at ``c = 0`` to
``controller.correction_bandwidth_hz`` at ``c = 1``. This module asks the circle
criterion of :mod:`bbw.core.analysis.stability` (sampled mode) whether each level of that
schedule is stable over the mismatch the estimator cannot yet exclude there.

**What the estimator cannot exclude.** Every estimator update adds ``confidence_rate`` of
the confidence still missing, so ``1 - c = (1 - r)**n`` after ``n`` updates from a fresh
start (a map change resets ``c`` to 0): the weight the prior keeps in a recursive
estimate that gives each update the weight ``r`` of what is left. The estimate is read
as that mix, ``w * model + (1 - w) * fit`` with ``w = 1 - c``: the model is off the plant
by a factor in the prior sector ``[lo, hi]`` (the paper's ``[0.25, 4]``: ``a* / a`` and
``b* / b`` independently), and the fit of the measured data by at most ``residual``
(:data:`RESIDUAL_MISMATCH`, measured), so that

    estimate / plant  in  [w lo + (1 - w)(1 - residual),  w hi + (1 - w)(1 + residual)].

The loop inverts ``caution(c)`` times the estimate: its factors ``k1 = a*/a``,
``k2 = b*/b`` range over that interval times ``caution(c)``. At ``c = 0`` the caution moves
the whole prior to the stiff side of the plant (``[0.5, 8]`` for ``[0.25, 4]`` and a
caution of 2), where ``psi``'s slope, the loop gain, is at most 2 instead of 4. The lag
factor ``k3 = T_i*/T_i`` is not the map estimator's to narrow (the PI's zero sits on the
model's lag): it ranges over the prior sector at every level, as every ``k_i`` does in
the paper's Proposition 1. This reading of the confidence is a premise, checked on the
kernel (``tests/core/test_stability_schedule.py``): over the map corners of U on ``step``
and ``sharp-braking`` the loop's mismatch stays inside the interval of its confidence at
every tick; a map that changes under a confident estimator (``knock-off``) leaves it until
the supervisor resets the confidence, and so does an estimate that overshoots while it
learns from a start far off (``adaptation``: 0.34 against 0.62 at confidence 0.19).

**What is certified.** Each level is certified as a frozen loop: the circle criterion at
that level's PI gain over that level's ``k1, k2`` and ``k3``. A loop whose gain moves
between certified levels is not covered by it (the confidence moves by at most
``confidence_rate`` of what is missing per 5 ms update: a slowly varying schedule, which
this does not prove). The overall certified sector is the largest prior ``[1/K, K]`` for
which every level holds (:func:`largest_scheduled_sector`). The loop is the one
:func:`bbw.core.analysis.stability.sampled_loop` models: the PI closing on the measured
pressure through the map inversion, the inner position loop and the hydraulic lag (the
tuned preset's planner, current feed-forward and model-following error are outside it).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bbw.core.analysis.stability import (
    DEFAULT_SECTOR,
    Certificate,
    LoopFamily,
    StabilityError,
    bisect_log,
    certify_families,
    check_sector,
    loop_families,
)
from bbw.core.caution import caution_factor, correction_scale
from bbw.core.kernel_state import S_CONFIDENCE, STATE_SIZE, KernelConfig
from bbw.core.params import Params, PlantParams
from bbw.core.simulation import kernel_config

__all__ = [
    "DEFAULT_CONFIDENCES",
    "RESIDUAL_MISMATCH",
    "ScheduledCertificate",
    "ScheduledLevel",
    "largest_scheduled_sector",
    "schedule_at",
    "scheduled_certificate",
    "unexcluded_interval",
]

#: Confidence levels checked: steps of 0.05 (the kernel's confidence moves by at most
#: ``confidence_rate`` = 0.1 of what is missing per update).
DEFAULT_CONFIDENCES = tuple(j / 20 for j in range(21))
#: How far the fit of the measured data may be off the plant's map (a and b, each). The
#: loop's mismatch measured at full confidence, the slope of the estimated map over the
#: plant's between 0.5 and 40 bar, spans 0.886-1.204 over the nine map corners of U on
#: ``step`` and ``sharp-braking`` (the a/b split of one event's data is loose: a and b
#: alone are off by up to 14 % and 81 %): rounded out to 25 %.
RESIDUAL_MISMATCH = 0.25
#: Grid points of ``k3`` per certificate (ends and 1 included), as in sampled mode.
_N_K3 = 15


@dataclass(frozen=True)
class ScheduledLevel:
    """One level of the schedule: at ``confidence`` the loop inverts ``caution`` times
    the estimate, whose mismatch with the plant the estimator cannot exclude within
    ``estimate_interval``; the loop's ``k1, k2`` range over ``k_interval`` (that times
    the caution), ``k3`` over ``lag_interval``; its PI runs at ``bandwidth_hz``.
    ``certificate`` is the circle criterion there, ``holds`` its verdict;
    ``certified_interval`` (when asked for) the widest ``k1, k2`` interval certified at
    this level's gain, about the same centre (None: none is)."""

    confidence: float
    caution: float
    estimate_interval: tuple[float, float]
    k_interval: tuple[float, float]
    lag_interval: tuple[float, float]
    bandwidth_hz: float
    certificate: Certificate
    certified_interval: tuple[float, float] | None = None

    @property
    def holds(self) -> bool:
        """The circle criterion certifies this level."""
        return self.certificate.certified

    def as_dict(self) -> dict[str, object]:
        return {
            "confidence": self.confidence, "caution": self.caution,
            "estimate_interval": list(self.estimate_interval),
            "k_interval": list(self.k_interval), "lag_interval": list(self.lag_interval),
            "bandwidth_hz": self.bandwidth_hz, "holds": self.holds,
            "certified_interval": None if self.certified_interval is None
            else list(self.certified_interval),
            "margin": self.certificate.margin,
            "where": {"k1": self.certificate.worst_k1, "k2": self.certificate.worst_k2,
                      "k3": self.certificate.worst_k3, "f_hz": self.certificate.worst_f_hz,
                      "slope_bar_per_mm": self.certificate.worst_slope_bar_per_mm},
        }


@dataclass(frozen=True)
class ScheduledCertificate:
    """Every level of the schedule for the prior sector ``prior`` (the model's mismatch
    with the plant before any update): ``certified`` when all hold; ``margin`` the
    smallest of theirs, at ``worst_confidence``."""

    prior: tuple[float, float]
    residual: float
    levels: tuple[ScheduledLevel, ...]

    @property
    def certified(self) -> bool:
        """Every level holds."""
        return all(level.holds for level in self.levels)

    @property
    def margin(self) -> float:
        """The smallest margin over the levels (Nyquist plane, positive when certified)."""
        return min(level.certificate.margin for level in self.levels)

    @property
    def worst_confidence(self) -> float:
        """The level of :attr:`margin`."""
        return min(self.levels, key=lambda level: level.certificate.margin).confidence

    def as_dict(self) -> dict[str, object]:
        return {
            "prior": list(self.prior), "residual": self.residual,
            "certified": self.certified, "margin": self.margin,
            "worst_confidence": self.worst_confidence,
            "levels": [level.as_dict() for level in self.levels],
        }


def unexcluded_interval(
    confidence: float, prior: Sequence[float], residual: float = RESIDUAL_MISMATCH
) -> tuple[float, float]:
    """``estimate / plant`` the estimator cannot exclude at ``confidence`` (module
    docstring): the prior sector at 0, ``[1 - residual, 1 + residual]`` at 1."""
    lo, hi = check_sector(prior)
    if not (0.0 <= confidence <= 1.0):
        raise StabilityError(f"confidence={confidence} must lie in [0, 1]")
    if not (0.0 < residual < 1.0):
        raise StabilityError(f"residual={residual} must lie in (0, 1)")
    w = 1.0 - confidence
    return (w * lo + (1 - w) * (1 - residual), w * hi + (1 - w) * (1 + residual))


def _gains(cfg: KernelConfig, confidence: float) -> tuple[float, float]:
    """The kernel's ``(caution, k_p)`` at ``confidence`` (rad/s, the pressure PI's
    integral gain: its bandwidth times 2 pi)."""
    state = np.zeros(STATE_SIZE)
    state[S_CONFIDENCE] = confidence
    caution = caution_factor(state, cfg)
    if cfg.tuned > 0.0:
        return caution, correction_scale(state, cfg) * cfg.corr_ki
    return caution, cfg.pi_ki


def schedule_at(params: Params, confidence: float) -> tuple[float, float]:
    """``(caution, bandwidth_hz)`` the kernel configured by ``params`` uses at
    ``confidence``: the factor on the estimated map it inverts, and the pressure PI's
    bandwidth (the tuned preset's correction, or the paper's PI)."""
    if not (0.0 <= confidence <= 1.0):
        raise StabilityError(f"confidence={confidence} must lie in [0, 1]")
    caution, kp = _gains(kernel_config(params)[0], confidence)
    return caution, kp / (2 * math.pi)


def _levels(params: Params, confidences: Sequence[float]) -> tuple[float, ...]:
    """The levels the kernel reaches: without an estimator the confidence stays 0."""
    levels = tuple(sorted({float(c) for c in confidences}))
    if not levels:
        raise StabilityError("no confidence level to check")
    for c in levels:
        if not (0.0 <= c <= 1.0):
            raise StabilityError(f"confidence={c} must lie in [0, 1]")
    cfg, _ = kernel_config(params)
    return levels if cfg.est_enabled > 0.0 else (0.0,)


def _level(
    families: Sequence[LoopFamily], cfg: KernelConfig, confidence: float,
    prior: tuple[float, float], residual: float, hold: str,
) -> ScheduledLevel:
    caution, kp = _gains(cfg, confidence)
    est = unexcluded_interval(confidence, prior, residual)
    k = (caution * est[0], caution * est[1])
    cert = certify_families([f.with_gain(kp) for f in families], k, n_k3=_N_K3, hold=hold,
                            k3_range=prior)
    return ScheduledLevel(
        confidence=confidence, caution=caution, estimate_interval=est, k_interval=k,
        lag_interval=prior, bandwidth_hz=kp / (2 * math.pi), certificate=cert,
    )


def _widest(
    families: Sequence[LoopFamily], level: ScheduledLevel, hold: str, rel_tol: float
) -> tuple[float, float] | None:
    """The widest ``k1, k2`` interval certified at ``level``'s gain and lag interval,
    ``[g / rho, g rho]`` about the geometric centre ``g`` of its ``k_interval`` (bisection
    on ``log rho``); None if not even ``rho`` just above 1 is."""
    lo, hi = level.k_interval
    g, rho = math.sqrt(lo * hi), math.sqrt(hi / lo)
    fams = [f.with_gain(2 * math.pi * level.bandwidth_hz) for f in families]

    def ok(r: float) -> bool:
        return certify_families(fams, (g / r, g * r), n_k3=_N_K3, hold=hold,
                                k3_range=level.lag_interval).certified

    if level.holds:
        r = bisect_log(ok, rho, rho * 4, rel_tol)
    elif ok(1.0 + 1e-3):
        r = bisect_log(ok, 1.0 + 1e-3, rho, rel_tol)
    else:
        return None
    return (g / r, g * r)


def _check(
    families: Sequence[LoopFamily], cfg: KernelConfig, levels: Sequence[float],
    prior: tuple[float, float], residual: float, hold: str, *, stop_at_failure: bool = False,
) -> ScheduledCertificate:
    out = []
    for c in levels:
        out.append(_level(families, cfg, c, prior, residual, hold))
        if stop_at_failure and not out[-1].holds:
            break
    return ScheduledCertificate(prior=prior, residual=residual, levels=tuple(out))


def scheduled_certificate(
    params: Params | None = None,
    prior: Sequence[float] = DEFAULT_SECTOR,
    *,
    confidences: Sequence[float] = DEFAULT_CONFIDENCES,
    residual: float = RESIDUAL_MISMATCH,
    hold: str = "interpolate",
    plants: Sequence[PlantParams] | None = None,
    widest: bool = False,
    rel_tol: float = 0.005,
) -> ScheduledCertificate:
    """The circle criterion at every level of the kernel's schedule.

    Parameters
    ----------
    params : Params, optional
        The design (its kernel configuration gives the schedule) and the plant.
    prior : (lo, hi)
        The model's mismatch with the plant before any update: every ``k_i``'s range.
    confidences : sequence of float
        Levels to check, in [0, 1] (only 0 without an estimator).
    residual : float
        How far the fit of the measured data may be off the plant (module docstring).
    hold : str
        The 200 Hz target's hold, ``"interpolate"`` (the kernel) or ``"zoh"``.
    plants : sequence of PlantParams, optional
        Certify over all of these; default the nominal one.
    widest : bool
        Also find each level's :attr:`ScheduledLevel.certified_interval` (to ``rel_tol``).
    """
    params = params or Params()
    sec = check_sector(prior)
    unexcluded_interval(0.0, sec, residual)  # validates the residual
    levels = _levels(params, confidences)
    families = loop_families(params, "sampled", hold=hold, plants=plants)
    cert = _check(families, kernel_config(params)[0], levels, sec, residual, hold)
    if not widest:
        return cert
    return dataclasses.replace(cert, levels=tuple(
        dataclasses.replace(level, certified_interval=_widest(families, level, hold, rel_tol))
        for level in cert.levels))


def largest_scheduled_sector(
    params: Params | None = None,
    *,
    confidences: Sequence[float] = DEFAULT_CONFIDENCES,
    residual: float = RESIDUAL_MISMATCH,
    hold: str = "interpolate",
    plants: Sequence[PlantParams] | None = None,
    k_max: float = 16.0,
    rel_tol: float = 0.002,
) -> tuple[tuple[float, float], ScheduledCertificate | None]:
    """The largest prior ``[1/K, K]`` (``K`` in ``(1, k_max]``, bisection on ``log K``)
    for which every level of the schedule holds, and the scheduled certificate there;
    ``((1, 1), None)`` if none is. Arguments as :func:`scheduled_certificate`."""
    params = params or Params()
    if not (k_max > 1):
        raise StabilityError(f"k_max={k_max} must be above 1")
    unexcluded_interval(0.0, (0.5, 2.0), residual)  # validates the residual
    levels = _levels(params, confidences)
    families = loop_families(params, "sampled", hold=hold, plants=plants)
    cfg, _ = kernel_config(params)
    found: dict[float, ScheduledCertificate] = {}

    def ok(k: float) -> bool:
        found[k] = _check(families, cfg, levels, (1 / k, k), residual, hold,
                          stop_at_failure=True)
        return found[k].certified

    k_lo = 1.0 + 1e-3
    if not ok(k_lo):
        return (1.0, 1.0), None
    k = bisect_log(ok, k_lo, k_max, rel_tol)
    return (1 / k, k), found[k]
