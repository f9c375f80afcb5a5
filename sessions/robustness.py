"""Monte-Carlo robustness campaign over plant spreads (``bbw analyze robustness``).

Each draw changes the plant (``plant.*``) only; the controller's model
(``controller.model.*``) stays as the scenario defines it. The spreads
(:data:`SPREADS`):

- map scale ``k``, 0.25-4, log-uniform: the plant's ``a`` and ``b`` are the base
  values times ``k``;
- hydraulic lag ``T_i``, 2-20 ms, uniform;
- ``K_damp``, 0.5-2 times the base value, log-uniform;
- play (half-width of the map's hysteresis), 0-0.05 mm, uniform;
- current limit, 6-10 A, uniform.

Every plant runs every scenario once, as one scenario job of :mod:`bbw.sessions.batch`
(the engine of ``bbw replay``). :func:`campaign_task` runs in the worker and condenses
the run into two verdicts and the faults the supervisor detected (with no fault
injected, the default, each one is a false alarm or a plant outside the controller's
model, as a current limit below the model's), so that only a few numbers come back per
run.

**Bounded**: :func:`bbw.sessions.boundedness.classify`, on the plant's pressure: finite,
never 2 bar above the highest reference, no ±limit current cycle and no oscillation of
0.5 bar or more at the end of any hold or rest.

**Inside** (:func:`certify_run`). The run's mismatch factors are ``k1 = a*/a``,
``k2 = b*/b`` (eq. (18): the controller's map over the plant's) and ``k3 = T_i*/T_i``
(eq. (19)), taken from the parameter tree the run starts with. In ``sharp-braking``
``k1 = k2 = 1/k``; ``adaptation`` starts from ``a* = 0.4 a``, ``b* = 2.5 b`` of the
plant whatever ``k``, so there ``k1 = 0.4`` and ``k2 = 2.5``. With the estimator on,
``a*`` and ``b*`` move from their initial values toward the plant's, so the factors
travel toward 1: the sector to certify is the smallest ``[lo, hi]`` holding ``k1, k2,
k3`` and (estimator on) 1. A run is *inside* when
:func:`bbw.core.analysis.stability.sampled_certificate` certifies that sector for the run's
parameters (its plant's lag, damping, current loop and working points: every ``k_i``
in ``[lo, hi]``, ``k3`` included). ``inside_continuous`` asks Proposition 1 as the
paper states it (:func:`bbw.core.analysis.stability.continuous_certificate`) the same question.
Neither models the play, the current saturation, the supervisor's fallbacks or
transients of the estimator outside ``[lo, hi]``: a run inside that is not bounded is
a finding, not a bug of the classification. A sampled certificate costs 0.1-0.2 s,
more than the run; it is computed in the worker, per run (the sector depends on the
scenario).

**Worst runs** (:func:`worst_records`): the unbounded ones first, then by
``mse_bar2``, the whole-run MSE of eq. (31) over the braking events.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

import bbw.core.analysis.stability as stab
from bbw.core.params import Params, PlantParams, with_overrides
from bbw.core.supervisor import fault_names
from bbw.core.telemetry import Telemetry
from bbw.sessions.batch import LapJob, LapOutcome, run_job
from bbw.sessions.boundedness import Boundedness, classify, detected_faults
from bbw.sessions.scenarios import get_scenario

__all__ = [
    "DEFAULT_SCENARIOS",
    "DRAWN_PARAMETERS",
    "SPREADS",
    "CertificateVerdict",
    "PlantDraw",
    "RunRecord",
    "CAMPAIGN_KPIS",
    "Spread",
    "campaign_task",
    "certify_run",
    "condensed_run",
    "covering_sector",
    "group_stats",
    "mismatch_factors",
    "run_params",
    "run_record",
    "sample_plants",
    "scenario_summary",
    "target_met",
    "worst_records",
]

#: Scenarios of the campaign unless told otherwise.
DEFAULT_SCENARIOS: tuple[str, ...] = ("sharp-braking", "adaptation")
#: Narrowest sector handed to the certificate (it needs lo < hi), relative.
_MIN_SECTOR_WIDTH = 1e-3


# --- sampling -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Spread:
    """One spread of the campaign: ``field`` of :class:`PlantDraw` in ``[lo, hi]``
    (``unit``), log-uniform if ``log`` else uniform."""

    field: str
    lo: float
    hi: float
    log: bool
    unit: str

    def value(self, u: float) -> float:
        """The value at the quantile ``u`` in ``[0, 1)``."""
        if self.log:
            return math.exp(math.log(self.lo) + u * math.log(self.hi / self.lo))
        return self.lo + u * (self.hi - self.lo)


#: The spreads, in the order their quantiles are drawn.
SPREADS: tuple[Spread, ...] = (
    Spread("map_scale", 0.25, 4.0, True, "1"),
    Spread("pressure_lag_s", 0.002, 0.020, False, "s"),
    Spread("damping_factor", 0.5, 2.0, True, "1"),
    Spread("hysteresis_mm", 0.0, 0.05, False, "mm"),
    Spread("current_limit_a", 6.0, 10.0, False, "A"),
)
#: Plant parameters a draw sets outright (a ``--set`` of them would be overwritten);
#: the map and the damping are scaled from the base tree instead.
DRAWN_PARAMETERS: tuple[str, ...] = (
    "plant.pressure_lag_s", "plant.hysteresis_mm", "plant.current_limit_a",
)


@dataclass(frozen=True)
class PlantDraw:
    """One plant of the campaign.

    Attributes
    ----------
    index : int
        Position in the draw, from 0.
    map_scale : float
        ``k``: the plant's ``a`` and ``b`` are the base values times ``k``.
    pressure_lag_s : float
        Hydraulic lag ``T_i``, s.
    damping_factor : float
        The plant's ``K_damp`` is the base value times this.
    hysteresis_mm : float
        Play (half-width) of the map, mm.
    current_limit_a : float
        Motor current saturation, A.
    """

    index: int
    map_scale: float
    pressure_lag_s: float
    damping_factor: float
    hysteresis_mm: float
    current_limit_a: float

    def overrides(self, base: PlantParams) -> dict[str, float]:
        """The dotted-name plant values of this draw on top of ``base``."""
        return {
            "plant.a_bar_per_mm2": self.map_scale * base.a_bar_per_mm2,
            "plant.b_bar_per_mm": self.map_scale * base.b_bar_per_mm,
            "plant.pressure_lag_s": self.pressure_lag_s,
            "plant.damping_n_s_per_m": self.damping_factor * base.damping_n_s_per_m,
            "plant.hysteresis_mm": self.hysteresis_mm,
            "plant.current_limit_a": self.current_limit_a,
        }


def sample_plants(n: int, seed: int, spreads: Sequence[Spread] = SPREADS
                  ) -> tuple[PlantDraw, ...]:
    """``n`` plants drawn from ``spreads`` (:data:`SPREADS`, or the same spreads with other
    ranges).

    Parameters
    ----------
    n : int
        Number of plants, >= 1.
    seed : int
        Seed of ``numpy.random.default_rng``. The quantiles are drawn plant by plant,
        so the first ``m`` plants of a seed are the same for any ``n >= m``.

    Returns
    -------
    tuple of PlantDraw
        Indexed from 0.
    """
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"n={n!r} must be a positive integer")
    if [s.field for s in spreads] != [s.field for s in SPREADS]:
        raise ValueError(f"spreads must be those of SPREADS in order, not {spreads}")
    u = np.random.default_rng(seed).random((n, len(spreads)))
    return tuple(
        PlantDraw(index=i, **{s.field: s.value(float(u[i, j])) for j, s in enumerate(spreads)})
        for i in range(n)
    )


# --- inside -------------------------------------------------------------------------------


@dataclass(frozen=True)
class CertificateVerdict:
    """What the certificates say of one run (module docstring).

    Attributes
    ----------
    k1, k2, k3 : float
        The run's mismatch factors ``a*/a``, ``b*/b``, ``T_i*/T_i``.
    sector : (float, float)
        The sector that was asked, ``[lo, hi]``.
    inside_sampled, inside_continuous : bool
        The sampled-data and the continuous certificate hold on ``sector``.
    sampled_margin, continuous_margin : float
        Their margins (positive when certified, in the Nyquist plane).
    """

    k1: float
    k2: float
    k3: float
    sector: tuple[float, float]
    inside_sampled: bool
    sampled_margin: float
    inside_continuous: bool
    continuous_margin: float

    def as_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "sector": list(self.sector)}


def mismatch_factors(params: Params) -> tuple[float, float, float]:
    """``(k1, k2, k3) = (a*/a, b*/b, T_i*/T_i)``: the controller's model over the plant."""
    plant, model = params.plant, params.controller.model
    return (model.a_bar_per_mm2 / plant.a_bar_per_mm2, model.b_bar_per_mm / plant.b_bar_per_mm,
            model.pressure_lag_s / plant.pressure_lag_s)


def covering_sector(params: Params) -> tuple[float, float]:
    """The smallest ``[lo, hi]`` holding the mismatch factors and, with the estimator
    on, 1 (where the estimates go); widened to a relative 1e-3 if narrower."""
    factors = list(mismatch_factors(params))
    if params.estimator.enabled:
        factors.append(1.0)
    lo, hi = min(factors), max(factors)
    if hi / lo < 1 + _MIN_SECTOR_WIDTH:
        mid = math.sqrt(lo * hi)
        lo, hi = mid / math.sqrt(1 + _MIN_SECTOR_WIDTH), mid * math.sqrt(1 + _MIN_SECTOR_WIDTH)
    return lo, hi


def certify_run(params: Params) -> CertificateVerdict:
    """Both certificates of :mod:`bbw.core.analysis.stability` on :func:`covering_sector` of the run
    whose parameter tree (after the scenario built it) is ``params``."""
    sector = covering_sector(params)
    sampled = stab.sampled_certificate(params, sector)
    continuous = stab.continuous_certificate(params, sector)
    return CertificateVerdict(*mismatch_factors(params), sector=sector,
                              inside_sampled=sampled.certified, sampled_margin=sampled.margin,
                              inside_continuous=continuous.certified,
                              continuous_margin=continuous.margin)


# --- one run, in the worker ------------------------------------------------------------


def run_params(job: LapJob) -> Params:
    """The parameter tree a scenario job's run starts with (the scenario may change the
    model, e.g. ``adaptation``)."""
    if job.scenario is None:
        raise ValueError(f"{job.source}: the campaign runs scenario jobs only")
    params, _ = get_scenario(job.scenario).build(with_overrides(Params(), job.effective_overrides))
    return params


def condensed_run(
    job: LapJob, key: Literal["robustness", "worst_case"],
    condense: Callable[[Telemetry, Params], dict[str, Any]],
) -> LapOutcome:
    """:func:`bbw.sessions.batch.run_job` of ``job`` condensed in the worker: its
    ``result_json[key]`` is ``condense(telemetry, params)`` of the run (``params`` from
    :func:`run_params`) and its telemetry is dropped. A failed run comes back as
    :func:`run_job` gave it."""
    outcome = run_job(dataclasses.replace(job, keep_telemetry=True))
    if not outcome.ok or outcome.result_json is None or outcome.telemetry is None:
        return outcome
    outcome.result_json[key] = condense(Telemetry(outcome.telemetry), run_params(job))
    outcome.telemetry = None
    return outcome


def _robustness(telemetry: Telemetry, params: Params) -> dict[str, Any]:
    verdict = classify(telemetry, current_limit_a=params.plant.current_limit_a)
    return {
        "boundedness": verdict.as_dict(), "certificate": certify_run(params).as_dict(),
        "faults_detected": detected_faults(telemetry),
    }


def campaign_task(job: LapJob) -> LapOutcome:
    """:func:`bbw.sessions.batch.run_job` condensed in the worker: the task of the campaign.

    Runs the scenario job, then adds ``result_json["robustness"]``:
    ``{"boundedness": Boundedness.as_dict(), "certificate": CertificateVerdict.as_dict(),
    "faults_detected": detected_faults(...)}`` and drops the telemetry. A failed run
    comes back as :func:`run_job` gave it.
    """
    return condensed_run(job, "robustness", _robustness)


# --- aggregation --------------------------------------------------------------------------


@dataclass(frozen=True)
class RunRecord:
    """One plant in one scenario, as the campaign reports it.

    Attributes
    ----------
    plant : PlantDraw
    scenario : str
    ok : bool
        The job ran; ``error`` says why not otherwise, and the rest is empty.
    error : str or None
    boundedness : Boundedness or None
    certificate : CertificateVerdict or None
    kpis : dict
        ``mse_bar2``, ``max_overshoot_pct``, ``max_dead_zone_crossing_ms`` of the run.
    faults : int
        Mask of the faults the supervisor detected (:func:`detected_faults`).
    session : str or None
        The telemetry file written for it (worst runs with ``--out``).
    """

    plant: PlantDraw
    scenario: str
    ok: bool
    error: str | None = None
    boundedness: Boundedness | None = None
    certificate: CertificateVerdict | None = None
    kpis: dict[str, float] = dataclasses.field(default_factory=dict)
    faults: int = 0
    session: str | None = None

    @property
    def bounded(self) -> bool:
        return self.boundedness is not None and self.boundedness.bounded

    @property
    def inside(self) -> bool:
        """Inside the sector the sampled-data certificate covers."""
        return self.certificate is not None and self.certificate.inside_sampled

    def as_dict(self, base: PlantParams) -> dict[str, Any]:
        """JSON-ready, with the plant as drawn and as dotted names on ``base``."""
        return {
            "plant": self.plant.index, "scenario": self.scenario, "ok": self.ok,
            "error": self.error, "draw": dataclasses.asdict(self.plant),
            "params": self.plant.overrides(base),
            "bounded": self.bounded if self.ok else None,
            "boundedness": None if self.boundedness is None else self.boundedness.as_dict(),
            "certificate": None if self.certificate is None else self.certificate.as_dict(),
            "kpis": self.kpis, "faults_detected": fault_names(self.faults),
            "session": self.session,
        }


#: Whole-run KPIs kept per run and summarised per group (larger is worse).
CAMPAIGN_KPIS: dict[str, str] = {
    "mse_bar2": "worst_mse_bar2",
    "max_overshoot_pct": "worst_overshoot_pct",
    "max_dead_zone_crossing_ms": "worst_dead_zone_crossing_ms",
}


def run_record(plant: PlantDraw, scenario: str, outcome: LapOutcome) -> RunRecord:
    """The record of one outcome of :func:`campaign_task`."""
    doc = outcome.result_json
    if not outcome.ok or doc is None or "robustness" not in doc:
        return RunRecord(plant, scenario, ok=False, error=outcome.error or "no verdict")
    verdicts = doc["robustness"]
    b, c = dict(verdicts["boundedness"]), dict(verdicts["certificate"])
    b["reasons"], c["sector"] = tuple(b["reasons"]), tuple(c["sector"])
    kpis = {name: float(doc["kpis"][name]) for name in CAMPAIGN_KPIS}
    return RunRecord(plant, scenario, ok=True, boundedness=Boundedness(**b),
                     certificate=CertificateVerdict(**c), kpis=kpis,
                     faults=int(verdicts["faults_detected"]))


def _worst(records: Sequence[RunRecord], kpi: str) -> dict[str, Any]:
    finite = [r for r in records if math.isfinite(r.kpis.get(kpi, math.nan))]
    if not finite:
        return {"value": None, "plant": None}
    top = max(finite, key=lambda r: r.kpis[kpi])
    return {"value": top.kpis[kpi], "plant": top.plant.index}


def group_stats(records: Sequence[RunRecord]) -> dict[str, Any]:
    """Counts and worst KPIs of the runs that ran.

    Returns
    -------
    dict
        ``runs``, ``bounded``, ``fraction_bounded`` (None without runs),
        ``unbounded_plants`` (indices), ``failed_checks``: per check of
        :attr:`bbw.sessions.boundedness.Boundedness.failed_checks` the runs that failed it,
        ``faults_detected``: per fault name the runs in which the supervisor flagged it,
        and for each KPI of :data:`CAMPAIGN_KPIS` its
        worst ``{"value", "plant"}`` (NaN values, e.g. a dead zone never crossed, left out).
    """
    ran = [r for r in records if r.ok]
    n_bounded = sum(r.bounded for r in ran)
    out: dict[str, Any] = {
        "runs": len(ran), "bounded": n_bounded,
        "fraction_bounded": n_bounded / len(ran) if ran else None,
        "unbounded_plants": [r.plant.index for r in ran if not r.bounded],
        "failed_checks": dict(Counter(
            check for r in ran if r.boundedness is not None
            for check in r.boundedness.failed_checks)),
        "faults_detected": dict(Counter(name for r in ran for name in fault_names(r.faults))),
    }
    for kpi, label in CAMPAIGN_KPIS.items():
        out[label] = _worst(ran, kpi)
    return out


def scenario_summary(records: Sequence[RunRecord]) -> dict[str, Any]:
    """One scenario's runs split by the sampled certificate (``inside``/``outside``)
    and, for comparison, the runs the continuous certificate covers
    (``inside_continuous``); ``fraction_inside_*`` over the runs that ran."""
    ran = [r for r in records if r.ok]

    def fraction(flags: list[bool]) -> float | None:
        return sum(flags) / len(flags) if flags else None

    return {
        "runs": len(records), "failed": len(records) - len(ran),
        "fraction_inside_sampled": fraction([r.inside for r in ran]),
        "fraction_inside_continuous": fraction(
            [r.certificate is not None and r.certificate.inside_continuous for r in ran]),
        "inside": group_stats([r for r in ran if r.inside]),
        "outside": group_stats([r for r in ran if not r.inside]),
        "inside_continuous": group_stats(
            [r for r in ran if r.certificate is not None and r.certificate.inside_continuous]),
    }


def worst_records(records: Sequence[RunRecord], k: int) -> list[RunRecord]:
    """The ``k`` worst runs that ran: unbounded first, then by ``mse_bar2`` (a NaN MSE
    counts as worst)."""
    def rank(r: RunRecord) -> tuple[bool, float]:
        mse = r.kpis.get("mse_bar2", math.nan)
        return (r.bounded, -mse if math.isfinite(mse) else -math.inf)

    return sorted((r for r in records if r.ok), key=rank)[:k]


def target_met(records: Sequence[RunRecord]) -> bool:
    """Every job ran and every run inside the sampled certificate is bounded."""
    return all(r.ok for r in records) and all(r.bounded for r in records if r.inside)
