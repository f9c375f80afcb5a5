"""The Monte-Carlo cross-check of the stability certificates (paper Section V): the
paper's closed loop simulated over the mismatch grid (:func:`monte_carlo`) on the
``step`` test (:func:`step_reference_bar`), against the sector
:mod:`bbw.core.analysis.stability` certifies.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bbw.core.analysis.stability import StabilityError, check_sector
from bbw.core.metrics import step_metrics
from bbw.core.params import Params, PlantParams, with_overrides
from bbw.core.simulation import Inputs, simulate

__all__ = ["MonteCarloResult", "MonteCarloRun", "monte_carlo", "step_reference_bar"]

_STEPS = ((0.2, 1.2, 0.0, 10.0), (1.2, 2.2, 10.0, 5.0), (2.2, 3.2, 5.0, 10.0))


def step_reference_bar(*, hold_s: float = 0.0) -> np.ndarray:
    """The Fig. 13 test at 200 Hz (the ``step`` scenario: 0 -> 10 bar at 0.2 s, -> 5 at
    1.2 s, -> 10 at 2.2 s, end at 3.2 s), then ``hold_s`` more at 10 bar."""
    t = np.arange(int(round((3.2 + hold_s) * 200))) / 200
    return np.where(t < 0.2, 0.0, np.where(t < 1.2, 10.0, np.where(t < 2.2, 5.0, 10.0)))


@dataclass(frozen=True)
class MonteCarloRun:
    """One run of the paper's loop. ``k3 = T_i* / T_i`` of this run's plant; ``stable``
    is ``bounded`` (finite, below the bound) and ``settled`` at the end of the final
    hold; stable but not ``settled_in_steps`` means it converges slowly."""

    k1: float
    k2: float
    k3: float
    lag_s: float
    damping_n_s_per_m: float
    hysteresis_mm: float
    inside_certified: bool
    bounded: bool
    settled: bool
    settled_in_steps: bool
    overshoot_pct: float
    max_p_bar: float
    final_error_bar: float

    @property
    def stable(self) -> bool:
        return self.bounded and self.settled

    def as_dict(self) -> dict[str, object]:
        return {**dataclasses.asdict(self), "stable": self.stable}


@dataclass(frozen=True)
class MonteCarloResult:
    """Summary of :func:`monte_carlo`: fractions over all runs, over the ``n_inside``
    runs with every factor inside ``certified_sector``, the worst overshoot of the
    0 -> 10 and 5 -> 10 bar steps, and ``diverged_inside``: runs inside the certified
    sector that did not stay stable (there must be none; ``consistent`` says so)."""

    n_runs: int
    sector: tuple[float, float]
    certified_sector: tuple[float, float] | None
    fraction_bounded: float
    fraction_stable: float
    fraction_settled_in_steps: float
    n_inside: int
    fraction_stable_inside: float
    worst_overshoot_pct: float
    worst_overshoot_inside_pct: float
    diverged_inside: tuple[MonteCarloRun, ...]
    runs: tuple[MonteCarloRun, ...]

    @property
    def consistent(self) -> bool:
        return not self.diverged_inside

    @property
    def message(self) -> str:
        if self.certified_sector is None:
            return "no certified sector to compare with"
        sec = f"[{self.certified_sector[0]:.3g}, {self.certified_sector[1]:.3g}]"
        if self.consistent:
            return f"no run inside the certified sector {sec} diverged ({self.n_inside} inside)"
        return (f"{len(self.diverged_inside)} of {self.n_inside} runs inside the certified "
                f"sector {sec} DIVERGED: simulation contradicts the certificate")

    def as_dict(self, *, runs: bool = False) -> dict[str, object]:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
               if f.name not in ("runs", "diverged_inside")}
        out.update(sector=list(self.sector), consistent=self.consistent, message=self.message,
                   certified_sector=None if self.certified_sector is None
                   else list(self.certified_sector),
                   diverged_inside=[r.as_dict() for r in self.diverged_inside],
                   diverged=[r.as_dict() for r in self.runs if not r.stable])
        if runs:
            out["runs"] = [r.as_dict() for r in self.runs]
        return out


def _mc_draws(n_random: int, sector: tuple[float, float], cert: tuple[float, float] | None,
              rng: np.random.Generator, grid: bool,
              spreads: tuple[tuple[float, float], tuple[float, float], tuple[float, float]],
              plant: PlantParams) -> list[tuple[float, ...]]:
    lag_spread, damping_spread, hysteresis_mm = spreads
    nominal = (plant.pressure_lag_s, plant.damping_n_s_per_m, plant.hysteresis_mm)
    pts: list[tuple[float, ...]] = []
    if grid:
        lo, hi = sector
        mid = math.sqrt(lo * hi)
        pts = [(k1, k2, k3) for k1 in (lo, hi, mid) for k2 in (lo, hi, mid) for k3 in (lo, hi, mid)]
        pts.sort(key=lambda k: -sum(v != mid for v in k))  # corners first
        if cert is not None:
            pts += [(a, b, c) for a in cert for b in cert for c in cert]
    draws = [(*k, *nominal) for k in pts]
    for n in range(n_random):
        lo, hi = cert if (cert is not None and n % 2 == 0) else sector  # half inside
        ks = np.exp(rng.uniform(math.log(lo), math.log(hi), 3))
        lag = plant.pressure_lag_s * math.exp(rng.uniform(*np.log(lag_spread)))
        damp = plant.damping_n_s_per_m * math.exp(rng.uniform(*np.log(damping_spread)))
        draws.append((*ks, lag, damp, rng.uniform(*hysteresis_mm)))
    return draws


def _within(p: np.ndarray, t: np.ndarray, t_end: float, target: float, window: float,
            tol_bar: float, tol_pct: float) -> tuple[bool, float]:
    err = float(np.max(np.abs(p[(t >= t_end - window) & (t < t_end)] - target)))
    return err <= max(tol_bar, tol_pct / 100 * target), err


def monte_carlo(
    params: Params | None = None,
    *,
    n_runs: int = 40,
    sector: Sequence[float] = (0.25, 4.0),
    certified_sector: Sequence[float] | None = None,
    grid: bool = True,
    seed: int = 0,
    lag_spread: tuple[float, float] = (0.8, 1.25),
    damping_spread: tuple[float, float] = (0.8, 1.25),
    hysteresis_mm: tuple[float, float] = (0.0, 0.02),
    hold_s: float = 1.0,
    bound_bar: float | None = None,
    settle_window_s: float = 0.2,
    settle_tolerance_bar: float = 0.3,
    settle_tolerance_pct: float = 3.0,
) -> MonteCarloResult:
    """Simulate the paper's loop over the mismatch grid: the Monte-Carlo cross-check of
    :mod:`bbw.core.analysis.stability`.

    With ``grid``, first the 27 points of ``{lo, sqrt(lo hi), hi}^3`` and the 8 corners
    of ``certified_sector`` at the nominal plant; then ``n_runs`` draws of ``k1, k2, k3``
    (log-uniform in ``sector``, every other one in ``certified_sector``) with the plant's
    ``T_i`` and ``K_damp`` times log-uniform factors in ``lag_spread``/``damping_spread``
    and its play uniform in ``hysteresis_mm``. Each run: ``controller.preset = paper``,
    estimator off, ``a* = k1 a``, ``b* = k2 b``, ``T_i* = k3 T_i`` in ``controller.model``,
    on the ``step`` test plus ``hold_s`` at 10 bar. The current limit bounds this
    plant's pressure, so instability shows as a sustained oscillation, not a blow-up: a
    run is stable if bounded (below ``bound_bar``, default twice the largest reference)
    and, in the last ``settle_window_s`` of the hold, within
    ``max(settle_tolerance_bar, settle_tolerance_pct % of 10 bar)``.
    """
    params = params or Params()
    sec = check_sector(sector)
    cert = check_sector(certified_sector) if certified_sector is not None else None
    if not (n_runs >= 0) or (not grid and n_runs == 0):
        raise StabilityError(f"n_runs={n_runs} must be >= 0, and > 0 without the grid")
    if not (hold_s >= settle_window_s):
        raise StabilityError(f"hold_s={hold_s} must be at least settle_window_s={settle_window_s}")
    p_ref = step_reference_bar(hold_s=hold_s)
    bound = 2.0 * float(p_ref.max()) if bound_bar is None else float(bound_bar)
    t = np.arange(len(p_ref)) / 200
    tol = (settle_window_s, settle_tolerance_bar, settle_tolerance_pct)
    plant = params.plant
    base = with_overrides(params, {"controller.preset": "paper", "estimator.enabled": False})
    draws = _mc_draws(n_runs, sec, cert, np.random.default_rng(seed), grid,
                      (lag_spread, damping_spread, hysteresis_mm), plant)
    runs = []
    for k1, k2, k3, lag, damp, hyst in draws:
        p = simulate(with_overrides(base, {
            "plant.pressure_lag_s": lag, "plant.damping_n_s_per_m": damp,
            "plant.hysteresis_mm": hyst, "controller.model.pressure_lag_s": k3 * lag,
            "controller.model.a_bar_per_mm2": k1 * plant.a_bar_per_mm2,
            "controller.model.b_bar_per_mm": k2 * plant.b_bar_per_mm,
        }), Inputs(p_ref))["p_bar"]
        max_p = float(np.max(p)) if np.all(np.isfinite(p)) else float("inf")
        bounded = max_p <= bound
        settled, err = _within(p, t, len(p) / 200, 10.0, *tol) if bounded else (False, math.inf)
        in_steps, overshoot = bounded, 0.0 if bounded else math.inf
        for t0, t1, p0, p1 in _STEPS if bounded else ():
            in_steps &= _within(p, t, t1, p1, *tol)[0]
            if p1 > p0:
                m = step_metrics(t, p, t_step_s=t0, t_end_s=t1, p0_bar=p0, p1_bar=p1)
                overshoot = max(overshoot, m.overshoot_pct)
        inside = cert is not None and all(cert[0] <= k <= cert[1] for k in (k1, k2, k3))
        runs.append(MonteCarloRun(
            k1=float(k1), k2=float(k2), k3=float(k3), lag_s=float(lag),
            damping_n_s_per_m=float(damp), hysteresis_mm=float(hyst), inside_certified=inside,
            bounded=bounded, settled=settled, settled_in_steps=bool(in_steps),
            overshoot_pct=float(overshoot), max_p_bar=max_p, final_error_bar=err))
    inside_runs = [r for r in runs if r.inside_certified]

    def frac(rs: list[MonteCarloRun], attr: str) -> float:
        return sum(getattr(r, attr) for r in rs) / len(rs) if rs else float("nan")

    return MonteCarloResult(
        n_runs=len(runs), sector=sec, certified_sector=cert,
        fraction_bounded=frac(runs, "bounded"), fraction_stable=frac(runs, "stable"),
        fraction_settled_in_steps=frac(runs, "settled_in_steps"), n_inside=len(inside_runs),
        fraction_stable_inside=frac(inside_runs, "stable"),
        worst_overshoot_pct=max(r.overshoot_pct for r in runs),
        worst_overshoot_inside_pct=max((r.overshoot_pct for r in inside_runs),
                                       default=float("nan")),
        diverged_inside=tuple(r for r in inside_runs if not r.stable), runs=tuple(runs))
