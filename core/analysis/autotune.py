"""Autotuning of the pressure loop against a bandwidth / overshoot target (``bbw tune``).

The search runs on the sampled-data model itself, the simulation kernel: every
candidate is judged by the closed-loop runs that ``bbw run`` makes (the ``sweep``
multisine for the -3 dB bandwidth, the three steps of ``step`` for the overshoot),
through an ``evaluate(params) -> Measurement`` callback (the scenarios live in
``sessions``; ``core`` does not import them).

Knobs (:data:`KNOBS`), the ones that actually move bandwidth and overshoot:

- ``paper``: ``controller.pressure_bandwidth_hz`` (``k_p``; the PI zero stays on the
  model's lag, the paper's rule, so that the certificate's ``k3`` keeps its meaning);
- ``tuned``: ``controller.approach_time_s`` (the planner's final approach: the main
  bandwidth knob), ``controller.correction_bandwidth_hz`` (the model-error correction)
  and ``controller.lead_time_factor`` (the lag-compensating lead on the request: the
  prefilter). ``controller.planning_current_a`` is not searched: with a current limit
  it is set to 0.9 of it (the planner needs force headroom over the model's load: with
  ``a* = 2 a, b* = 2 b`` a 4 A plan stalls short of 10 bar), else the preset's.

Objective. A candidate *meets* the target if its bandwidth is at least the target, its
overshoot on every step of ``step`` at most the maximum and, with a current limit, its
largest current on both runs within it. Among those the search prefers the bandwidth
closest to ``target * (1 + headroom)`` (as close to the target as sensible, not the
largest: the headroom covers the spread of the estimate over multisine realisations,
about 5 %), then the flattest response (resonant peak, overshoot). A candidate that
misses is ranked by ``10 * bandwidth shortfall / target + overshoot excess / max(max,
1 %) + 10 * current excess / limit``: meet the bandwidth first, then overshoot as little
as possible. Between equals, a candidate whose certificate (below) holds over the
sector goes first. The search: a coarse log grid of the primary knob, a bisection onto
the target bandwidth between the grid points that bracket it, then a pattern search
over all knobs with halving steps, within ``max_simulations`` (two per candidate), the
verification of the written parameter set included.

Stability (:func:`stability_check`): the sampled-data circle criterion of
:mod:`bbw.core.analysis.stability` over a stated sector (default ``[0.5, 2]``: the knock-off
scenario's 1.4x map dilation is ``k1 = 1.96``, ``k2 = 1.4``) and the largest certified
sector; for ``tuned`` it is applied to the correction PI, which has the paper's form with
``k_p = 2 pi correction_bandwidth_hz`` (the planner and the lead are feed-forward and
not modelled; in simulation both loops lose stability near the same gain, ~23 Hz).
A cross-check by simulation runs the 8 corners ``k1, k2, k3 in {lo, hi}`` (estimator
off) on the step test plus a 1 s hold.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bbw.core.analysis.monte_carlo import step_reference_bar
from bbw.core.analysis.stability import certificate, check_sector, largest_certified_sector
from bbw.core.metrics import step_metrics
from bbw.core.params import ControllerParams, Params, flatten, with_overrides
from bbw.core.simulation import Inputs, simulate

__all__ = [
    "DEFAULT_HEADROOM", "DEFAULT_SECTOR", "KNOBS", "Candidate", "Knob", "Measurement",
    "TuneError", "TuneResult", "TuneTarget", "corner_check", "knobs_for",
    "parameter_document", "stability_check", "tune",
]

#: Sector of the certificate the tuner reports (covers the knock-off's k1 = 1.96).
DEFAULT_SECTOR = (0.5, 2.0)
#: Aim this fraction above the target bandwidth (spread of the multisine estimate).
DEFAULT_HEADROOM = 0.05
#: Highest bandwidth the ``sweep`` scenario measures, Hz.
SWEEP_TOP_HZ = 40.0
_GRID_POINTS = 6
_BISECTIONS = 4
# cost a pattern-search move must gain (0.002 ~ 0.2 % of bandwidth, 0.04 dB of peak)
_MIN_GAIN = 0.002


class TuneError(ValueError):
    """A target or search setting that cannot be used (bad usage)."""


@dataclass(frozen=True)
class TuneTarget:
    """What the tuned loop must do.

    ``bandwidth_hz``: lowest acceptable -3 dB bandwidth on ``sweep`` (0 < f < 40 Hz);
    ``max_overshoot_pct``: highest acceptable overshoot on any step of ``step``;
    ``current_limit_a``: if given, the controller's current reference is clamped there
    (``controller.model.current_limit_a``) and the runs must stay within it.
    """

    bandwidth_hz: float
    max_overshoot_pct: float
    current_limit_a: float | None = None
    headroom: float = DEFAULT_HEADROOM

    def __post_init__(self) -> None:
        bw, os_ = self.bandwidth_hz, self.max_overshoot_pct
        if not (isinstance(bw, int | float) and math.isfinite(bw) and 0 < bw < SWEEP_TOP_HZ):
            raise TuneError(f"bandwidth {bw!r} Hz must be a number in (0, {SWEEP_TOP_HZ:g}) "
                            "(the sweep measures 1-40 Hz)")
        if not (isinstance(os_, int | float) and math.isfinite(os_) and os_ >= 0):
            raise TuneError(f"maximum overshoot {os_!r} % must be a number >= 0")
        lim = self.current_limit_a
        if lim is not None and not (isinstance(lim, int | float) and math.isfinite(lim)
                                    and lim > 0):
            raise TuneError(f"current limit {lim!r} A must be a positive number")
        if not (0 <= self.headroom < 1):
            raise TuneError(f"headroom {self.headroom!r} must lie in [0, 1)")

    @property
    def goal_hz(self) -> float:
        """The bandwidth the search aims at, Hz."""
        return self.bandwidth_hz * (1 + self.headroom)


@dataclass(frozen=True)
class Measurement:
    """What the evaluation runs measured for one parameter set.

    ``bandwidth_hz`` is NaN when the response never falls 3 dB inside the sweep band
    (then it is above 40 Hz); ``overshoot_pct`` maps each step's KPI key (e.g.
    ``"step_5_to_10_bar"``) to its overshoot.
    """

    bandwidth_hz: float
    peak_db: float
    overshoot_pct: dict[str, float]
    max_abs_current_a: float
    rise_ms: dict[str, float] = field(default_factory=dict)

    @property
    def max_overshoot_pct(self) -> float:
        return max(self.overshoot_pct.values(), default=0.0)

    @property
    def effective_bandwidth_hz(self) -> float:
        """``bandwidth_hz``, with "above the band" read as the band's top."""
        return SWEEP_TOP_HZ if math.isnan(self.bandwidth_hz) else self.bandwidth_hz


@dataclass(frozen=True)
class Knob:
    """A parameter the search moves, in ``[lo, hi]`` (on a log scale if ``log``)."""

    name: str
    lo: float
    hi: float
    log: bool = True

    def clip(self, value: float) -> float:
        return float(min(max(value, self.lo), self.hi))


#: Knobs per preset; the first is the primary one (graded and bisected).
KNOBS: dict[str, tuple[Knob, ...]] = {
    "paper": (Knob("controller.pressure_bandwidth_hz", 2.0, 30.0),),
    "tuned": (
        Knob("controller.approach_time_s", 0.002, 0.04),
        Knob("controller.correction_bandwidth_hz", 1.0, 16.0),
        Knob("controller.lead_time_factor", 0.0, 0.6, log=False),
    ),
}


def knobs_for(preset: str) -> tuple[Knob, ...]:
    """The knobs of ``preset``, the primary one first."""
    if preset not in KNOBS:
        raise TuneError(f"preset {preset!r} must be one of {', '.join(KNOBS)}")
    return KNOBS[preset]


def _round(value: float) -> float:
    return float(f"{value:.4g}")


@dataclass(frozen=True)
class Candidate:
    """One evaluated parameter set: knob values, what it measured, how it ranks."""

    values: dict[str, float]
    measurement: Measurement
    meets: bool
    violation: float
    cost: float
    certified: bool = False

    @property
    def rank(self) -> tuple[float, float, float]:
        return (self.violation, 0.0 if self.certified else 1.0, self.cost)

    def better_than(self, other: Candidate, *, min_gain: float = 0.0) -> bool:
        """Ranks before ``other``; on equal violation and certificate, by at least
        ``min_gain`` of cost."""
        if self.rank[:2] != other.rank[:2]:
            return self.rank[:2] < other.rank[:2]
        return self.cost < other.cost - min_gain

    def shortfall(self, target: TuneTarget) -> dict[str, float]:
        """By how much each requirement is missed (0 where it is met)."""
        m = self.measurement
        out = {
            "bandwidth_hz": max(0.0, target.bandwidth_hz - m.effective_bandwidth_hz),
            "overshoot_pct": max(0.0, m.max_overshoot_pct - target.max_overshoot_pct),
        }
        if target.current_limit_a is not None:
            out["current_a"] = max(0.0, m.max_abs_current_a - target.current_limit_a)
        return out


def _judge(values: dict[str, float], m: Measurement, target: TuneTarget,
           certified: bool = False) -> Candidate:
    bw = m.effective_bandwidth_hz
    os_ = m.max_overshoot_pct
    violation = 10 * max(0.0, 1 - bw / target.bandwidth_hz)
    violation += max(0.0, os_ - target.max_overshoot_pct) / max(target.max_overshoot_pct, 1.0)
    if target.current_limit_a is not None:
        violation += 10 * max(0.0, m.max_abs_current_a / target.current_limit_a - 1 - 1e-9)
    if not all(math.isfinite(v) for v in (bw, os_, m.max_abs_current_a)):
        violation = math.inf
    cost = abs(math.log(max(bw, 1e-6) / target.goal_hz))
    peak = m.peak_db if math.isfinite(m.peak_db) else 20.0
    cost += 0.05 * max(peak, 0.0) + 0.2 * max(peak - 1.0, 0.0)
    cost += 0.05 * os_ / max(target.max_overshoot_pct, 1.0)
    return Candidate(dict(values), m, violation == 0.0, violation, cost, certified)


@dataclass
class TuneResult:
    """The outcome of :func:`tune`.

    ``best`` is the best candidate of the search, ``verified`` its re-run from the
    written parameter set (what ``bbw run --params FILE`` reproduces); ``met`` is
    decided on ``verified``. ``overrides`` is the parameter set (dotted name -> value)
    to write, ``history`` every candidate in the order evaluated.
    """

    preset: str
    target: TuneTarget
    best: Candidate
    verified: Candidate
    overrides: dict[str, Any]
    history: list[Candidate]
    n_simulations: int
    stability: dict[str, Any] | None = None

    @property
    def met(self) -> bool:
        return self.verified.meets

    def achieved(self) -> dict[str, Any]:
        """The ``achieved`` member of the parameter file: target, verified figures,
        shortfall, search size and the stability check."""
        m, t = self.verified.measurement, self.target
        return {
            "preset": self.preset,
            "met": self.met,
            "target": {"bandwidth_hz": t.bandwidth_hz, "max_overshoot_pct": t.max_overshoot_pct,
                       "current_limit_a": t.current_limit_a, "goal_bandwidth_hz": t.goal_hz},
            "bandwidth_hz": m.bandwidth_hz,
            "bandwidth_above_sweep_band": math.isnan(m.bandwidth_hz),
            "peak_db": m.peak_db,
            "overshoot_pct": dict(m.overshoot_pct),
            "max_overshoot_pct": m.max_overshoot_pct,
            "rise_ms": dict(m.rise_ms),
            "max_abs_current_a": m.max_abs_current_a,
            "shortfall": self.verified.shortfall(t),
            "knobs": dict(self.best.values),
            "n_candidates": len(self.history),
            "n_simulations": self.n_simulations,
            "stability": self.stability,
        }


def parameter_document(result: TuneResult) -> dict[str, Any]:
    """``{"set": {...}, "achieved": {...}}``: ``bbw run --params FILE`` reads ``set``
    (the REST API takes ``{"set": ...}`` with the same object)."""
    return {"set": dict(result.overrides), "achieved": result.achieved()}


class _Search:
    """Evaluations with a cache and a simulation budget (two runs per candidate)."""

    def __init__(self, base: dict[str, Any], knobs: Sequence[Knob], target: TuneTarget,
                 evaluate: Callable[[Params], Measurement], budget: int,
                 progress: Callable[[str], None] | None,
                 sector: tuple[float, float] | None) -> None:
        self.base, self.knobs, self.target = base, tuple(knobs), target
        self.evaluate, self.budget, self.progress = evaluate, budget, progress
        self.sector = sector
        self.cache: dict[tuple[float, ...], Candidate] = {}
        self.certified: dict[tuple[str, float], bool] = {}
        self.history: list[Candidate] = []
        self.n_sim = 0
        self.best: Candidate | None = None

    def can_run(self, reserve: int = 0) -> bool:
        return self.n_sim + 2 + reserve <= self.budget

    def overrides(self, values: dict[str, float]) -> dict[str, Any]:
        return {**self.base, **values}

    def run(self, values: dict[str, float], reserve: int = 2) -> Candidate | None:
        values = {k.name: _round(k.clip(values[k.name])) for k in self.knobs}
        key = tuple(values.values())
        if key in self.cache:
            return self.cache[key]
        if not self.can_run(reserve):
            return None
        params = with_overrides(Params(), self.overrides(values))
        m = self.evaluate(params)
        self.n_sim += 2
        cand = _judge(values, m, self.target, self.certify(params))
        self.cache[key] = cand
        self.history.append(cand)
        if self.best is None or cand.better_than(self.best):
            self.best = cand
        if self.progress is not None:
            b = self.best.measurement
            self.progress(
                f"tune: {self.n_sim}/{self.budget} simulations, best {b.effective_bandwidth_hz:.2f}"
                f" Hz, overshoot {b.max_overshoot_pct:.2f} %"
                + (" (meets)" if self.best.meets else ""))
        return cand


    def certify(self, params: Params) -> bool:
        """The sampled-data certificate over the sector (cached on the gain it sees)."""
        if self.sector is None:
            return False
        cert_params, _ = _certificate_params(params)
        key = (cert_params.controller.preset, cert_params.controller.pressure_bandwidth_hz)
        if key not in self.certified:
            self.certified[key] = certificate(cert_params, self.sector, mode="sampled").certified
        return self.certified[key]


def _axis(knob: Knob, n: int) -> np.ndarray:
    if knob.log:
        return np.geomspace(knob.lo, knob.hi, n)
    return np.linspace(knob.lo, knob.hi, n)


def _mid(knob: Knob, a: float, b: float) -> float:
    return math.sqrt(a * b) if knob.log else 0.5 * (a + b)


def _bisect(search: _Search, start: dict[str, float], grid: list[Candidate]) -> None:
    """Between neighbouring grid points whose bandwidths bracket the goal, halve the
    interval onto it (the side that keeps the goal)."""
    primary = search.knobs[0]
    goal = search.target.goal_hz
    pts = sorted(grid, key=lambda c: c.values[primary.name])
    pairs = [(a, b) for a, b in itertools.pairwise(pts)
             if (a.measurement.effective_bandwidth_hz - goal)
             * (b.measurement.effective_bandwidth_hz - goal) < 0]
    if not pairs:
        return
    # the bracket with the better end first
    a, b = min(pairs, key=lambda ab: min(ab[0].rank, ab[1].rank))
    for _ in range(_BISECTIONS):
        x = _mid(primary, a.values[primary.name], b.values[primary.name])
        c = search.run({**start, primary.name: x})
        if c is None:
            return
        above_a = a.measurement.effective_bandwidth_hz >= goal
        above_c = c.measurement.effective_bandwidth_hz >= goal
        a, b = (c, b) if above_c == above_a else (a, c)


def _pattern(search: _Search) -> None:
    """Coordinate pattern search from the best candidate, secondary knobs first."""
    steps = {k.name: (math.log(1.3) if k.log else 0.125 * (k.hi - k.lo)) for k in search.knobs}
    order = list(search.knobs[1:]) + [search.knobs[0]]
    while search.can_run(2) and search.best is not None:
        moved = False
        for knob in order:
            base = search.best
            for sign in (1.0, -1.0):
                x = base.values[knob.name]
                new = x * math.exp(sign * steps[knob.name]) if knob.log \
                    else x + sign * steps[knob.name]
                if knob.clip(new) == x:
                    continue
                c = search.run({**base.values, knob.name: new})
                if c is None:
                    return
                if c.better_than(base, min_gain=_MIN_GAIN):
                    moved = True
                    break
        if not moved:
            for k in search.knobs:
                steps[k.name] *= 0.5
            if all(steps[k.name] < (math.log(1.02) if k.log else 0.01 * (k.hi - k.lo))
                   for k in search.knobs):
                return


def tune(
    target: TuneTarget,
    evaluate: Callable[[Params], Measurement],
    *,
    preset: str = "tuned",
    base_overrides: dict[str, Any] | None = None,
    max_simulations: int = 60,
    sector: Sequence[float] = DEFAULT_SECTOR,
    check_stability: bool = True,
    progress: Callable[[str], None] | None = None,
) -> TuneResult:
    """Search the pressure-loop knobs of ``preset`` for ``target``.

    Parameters
    ----------
    target : TuneTarget
    evaluate : callable
        ``evaluate(params) -> Measurement``: the ``step`` and ``sweep`` runs.
    preset : str
        ``"tuned"`` or ``"paper"``.
    base_overrides : dict, optional
        Dotted-name overrides the search starts from (e.g. the plant); written to the
        parameter set too.
    max_simulations : int
        Budget of the search and the verification, two simulations per candidate
        (at least 6).
    sector : (lo, hi)
        Sector of the stability certificate reported.
    check_stability : bool
        Compute :func:`stability_check` of the result.
    progress : callable, optional
        Called with a one-line status after each candidate.
    """
    if not (isinstance(max_simulations, int) and max_simulations >= 6):
        raise TuneError(f"max_simulations={max_simulations!r} must be an integer >= 6")
    knobs = knobs_for(preset)
    base: dict[str, Any] = dict(base_overrides or {})
    for forbidden in ("controller.preset", "controller.strategy"):
        if forbidden in base:
            raise TuneError(f"{forbidden} is set by the tuner; leave it out of the overrides")
    base["controller.preset"] = preset
    if target.current_limit_a is not None:
        base["controller.model.current_limit_a"] = target.current_limit_a
        if preset == "tuned":
            base["controller.planning_current_a"] = _round(max(0.5, min(
                ControllerParams().planning_current_a, 0.9 * target.current_limit_a)))
    start_params = with_overrides(Params(), base)  # ParameterError on a bad base
    flat = flatten(start_params)
    base = {k: flat[k] for k in base}  # typed values (the command line gives strings)
    start = {k.name: k.clip(float(flat[k.name])) for k in knobs}
    sec = check_sector(sector)
    search = _Search(base, knobs, target, evaluate, max_simulations, progress,
                     sec if check_stability else None)

    primary = knobs[0]
    n_grid = max(2, min(_GRID_POINTS, max_simulations // 2 - 2))
    grid = [c for x in _axis(primary, n_grid)
            if (c := search.run({**start, primary.name: float(x)})) is not None]
    if search.can_run(2):
        search.run(start)  # the preset's own defaults are a candidate too
    _bisect(search, start, grid)
    _pattern(search)
    best = search.best
    assert best is not None
    overrides = search.overrides(best.values)
    final = with_overrides(Params(), overrides)
    verified = _judge(best.values, evaluate(final), target, best.certified)
    search.n_sim += 2
    stability = stability_check(final, sec) if check_stability else None
    return TuneResult(preset, target, best, verified, overrides, search.history,
                      search.n_sim, stability)


# --- stability of the result ------------------------------------------------------------


def _certificate_params(params: Params) -> tuple[Params, str]:
    ctrl = params.controller
    if ctrl.preset == "paper":
        return params, ("the paper's PI at controller.pressure_bandwidth_hz "
                        f"= {ctrl.pressure_bandwidth_hz:g} Hz")
    equivalent = dataclasses.replace(
        params, controller=dataclasses.replace(
            ctrl, pressure_bandwidth_hz=ctrl.correction_bandwidth_hz))
    return equivalent, (
        "the tuned preset's correction PI in the paper's form, k_p = 2 pi "
        f"controller.correction_bandwidth_hz ({ctrl.correction_bandwidth_hz:g} Hz); the "
        "planner and the lead are feed-forward and not in the model")


def corner_check(params: Params, sector: Sequence[float], *, hold_s: float = 1.0,
                 settle_tolerance_bar: float = 0.3,
                 settle_tolerance_pct: float = 3.0) -> dict[str, Any]:
    """Simulate the 8 corners ``k1, k2, k3 in {lo, hi}`` (``a* = k1 a``, ``b* = k2 b``,
    ``T_i* = k3 T_i``, estimator off) on the step test plus ``hold_s`` at 10 bar: a run
    is ``bounded`` below twice the largest request and ``settled`` if, in the last
    0.2 s, within ``max(settle_tolerance_bar, settle_tolerance_pct % of 10 bar)`` (not
    settled but bounded: a slow or stalled convergence, or a limit cycle)."""
    lo, hi = check_sector(sector)
    p_ref = step_reference_bar(hold_s=hold_s)
    t = np.arange(len(p_ref)) / 200.0
    plant = params.plant
    base = with_overrides(params, {"estimator.enabled": False})
    tol = max(settle_tolerance_bar, settle_tolerance_pct / 100 * 10.0)
    runs = []
    for k1, k2, k3 in itertools.product((lo, hi), repeat=3):
        p = simulate(with_overrides(base, {
            "controller.model.a_bar_per_mm2": k1 * plant.a_bar_per_mm2,
            "controller.model.b_bar_per_mm": k2 * plant.b_bar_per_mm,
            "controller.model.pressure_lag_s": k3 * plant.pressure_lag_s,
        }), Inputs(p_ref))["p_bar"]
        finite = bool(np.all(np.isfinite(p)))
        bounded = finite and float(np.max(p)) <= 2 * float(p_ref.max())
        tail = p[t >= t[-1] - 0.2]
        settled = bounded and float(np.max(np.abs(tail - 10.0))) <= tol
        overshoot = max(
            step_metrics(t, p, t_step_s=t0, t_end_s=t1, p0_bar=p0, p1_bar=10.0).overshoot_pct
            for t0, t1, p0 in ((0.2, 1.2, 0.0), (2.2, 3.2, 5.0))) if finite else math.inf
        runs.append({"k1": k1, "k2": k2, "k3": k3, "bounded": bounded, "settled": settled,
                     "overshoot_pct": float(overshoot)})
    return {
        "sector": [lo, hi],
        "n_runs": len(runs),
        "all_bounded": all(r["bounded"] for r in runs),
        "all_settled": all(r["settled"] for r in runs),
        "worst_overshoot_pct": max(r["overshoot_pct"] for r in runs),
        "runs": runs,
    }


def stability_check(params: Params, sector: Sequence[float] = DEFAULT_SECTOR) -> dict[str, Any]:
    """Sampled-data certificate of ``params`` over ``sector``, the largest certified
    symmetric sector, and :func:`corner_check` by simulation."""
    cert_params, model = _certificate_params(params)
    cert = certificate(cert_params, sector, mode="sampled")
    largest, _ = largest_certified_sector(cert_params, mode="sampled")
    return {
        "mode": "sampled",
        "model": model,
        "sector": list(cert.sector),
        "certified": cert.certified,
        "margin": cert.margin,
        "where": {"k1": cert.worst_k1, "k2": cert.worst_k2, "k3": cert.worst_k3,
                  "f_hz": cert.worst_f_hz, "slope_bar_per_mm": cert.worst_slope_bar_per_mm},
        "largest_certified_sector": list(largest),
        "simulation": corner_check(params, sector),
    }
