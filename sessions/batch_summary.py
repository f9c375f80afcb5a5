"""The summary of a batch: mean and worst KPIs per grid point, the worst braking events,
the failures (``bbw replay``, ``GET /batches/{id}``, ``bbw analyze robustness``)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, NotRequired, TypedDict

import numpy as np

from bbw.sessions.batch import LapOutcome, grid_label
from bbw.sessions.corners import CornerTableJson, corner_table
from bbw.sessions.io.json_safe import json_safe

__all__ = [
    "RUN_KPIS",
    "WORST_EVENTS",
    "BatchSummary",
    "Failure",
    "GridPointSummary",
    "KpiSummary",
    "WorstEvent",
    "summarize",
]

#: Whole-run KPIs that :func:`summarize` aggregates; for each, larger is worse.
RUN_KPIS: tuple[str, ...] = (
    "mse_bar2",
    "max_overshoot_pct",
    "mean_delay_ms",
    "max_dead_zone_crossing_ms",
)
#: Number of worst braking events :func:`summarize` lists.
WORST_EVENTS = 5


class KpiSummary(TypedDict):
    """One of :data:`RUN_KPIS` over the laps of a grid point that succeeded (None if no
    lap has a finite value)."""

    mean: float | None
    worst: float | None
    worst_source: str | None


class GridPointSummary(TypedDict):
    """The laps run at one grid point."""

    grid_point: dict[str, Any]
    label: str
    laps: int
    ok: int
    kpis: dict[str, KpiSummary]
    corners: NotRequired[CornerTableJson]


class WorstEvent(TypedDict):
    """A braking event among those with the largest ``mse_bar2``."""

    source: str
    grid_point: dict[str, Any]
    event: int
    mse_bar2: float
    t_start_s: float | None
    peak_p_ref_bar: float | None


class Failure(TypedDict):
    """A job that failed."""

    source: str
    grid_point: dict[str, Any]
    error: str | None


class BatchSummary(TypedDict):
    """What :func:`summarize` gives (``bbw replay --json``, ``GET /batches/{id}``)."""

    laps: int
    ok: int
    failed: int
    grid_points: list[GridPointSummary]
    worst_events: list[WorstEvent]
    failures: list[Failure]


def _number(value: Any) -> float | None:
    """A finite number as a float; None for NaN, infinity, None or anything else."""
    value = json_safe(value)
    return float(value) if isinstance(value, int | float) else None


def _point_key(grid_point: dict[str, Any]) -> tuple[tuple[str, str], ...]:
    return tuple((k, str(v)) for k, v in grid_point.items())


def _kpi_summary(pairs: list[tuple[float, str]]) -> KpiSummary:
    if not pairs:
        return KpiSummary(mean=None, worst=None, worst_source=None)
    worst, worst_source = max(pairs, key=lambda pair: pair[0])
    return KpiSummary(mean=float(np.mean([v for v, _ in pairs])), worst=worst,
                      worst_source=worst_source)


def summarize(
    outcomes: Sequence[LapOutcome], *, reference_lap: str | int | None = None
) -> BatchSummary:
    """Mean and worst KPIs per grid point, the worst braking events, the failures.

    Returns
    -------
    BatchSummary
        ``laps``, ``ok``, ``failed`` (counts);
        ``grid_points``: per grid point, in order of first appearance, ``{"grid_point",
        "label", "laps", "ok", "kpis"}`` where ``kpis[name]`` is ``{"mean", "worst",
        "worst_source"}`` over the laps that succeeded, for each of :data:`RUN_KPIS`
        (larger is worse; NaN values such as a never-crossed dead zone are left out,
        None if no lap has a finite value);
        ``worst_events``: the :data:`WORST_EVENTS` braking events with the largest
        ``mse_bar2`` over all laps, ``{"source", "grid_point", "event", "mse_bar2",
        "t_start_s", "peak_p_ref_bar"}``;
        ``failures``: ``{"source", "grid_point", "error"}`` for each failed job;
        per grid point, ``corners``: the per-corner ``mse_bar2`` table of its laps
        (:func:`bbw.sessions.corners.corner_table`) against ``reference_lap`` (a file
        name or a 0-based index among the laps that ran; the first by default).
    """
    points: dict[tuple[tuple[str, str], ...], GridPointSummary] = {}
    values: dict[tuple[tuple[str, str], ...], dict[str, list[tuple[float, str]]]] = {}
    events: list[WorstEvent] = []
    failures: list[Failure] = []
    for outcome in outcomes:
        key = _point_key(outcome.grid_point)
        point = points.setdefault(key, GridPointSummary(
            grid_point=dict(outcome.grid_point), label=grid_label(outcome.grid_point),
            laps=0, ok=0, kpis={},
        ))
        per_kpi = values.setdefault(key, {name: [] for name in RUN_KPIS})
        point["laps"] += 1
        if not outcome.ok or outcome.result_json is None:
            failures.append(Failure(source=outcome.path, grid_point=dict(outcome.grid_point),
                                    error=outcome.error))
            continue
        point["ok"] += 1
        kpis = outcome.result_json["kpis"]
        for name in RUN_KPIS:
            value = _number(kpis.get(name))
            if value is not None:
                per_kpi[name].append((value, outcome.path))
        for event in outcome.result_json["events"]:
            mse = _number(event.get("mse_bar2"))
            if mse is not None:
                events.append(WorstEvent(
                    source=outcome.path, grid_point=dict(outcome.grid_point),
                    event=event["event"], mse_bar2=mse, t_start_s=event.get("t_start_s"),
                    peak_p_ref_bar=event.get("peak_p_ref_bar"),
                ))
    for key, point in points.items():
        point["kpis"] = {name: _kpi_summary(pairs) for name, pairs in values[key].items()}
        laps = [
            (Path(o.path).name, o.result_json["events"]) for o in outcomes
            if o.ok and o.result_json is not None and _point_key(o.grid_point) == key
        ]
        point["corners"] = corner_table(laps, reference=reference_lap).as_json()
    events.sort(key=lambda e: -e["mse_bar2"])
    n_ok = sum(1 for o in outcomes if o.ok)
    return BatchSummary(
        laps=len(outcomes), ok=n_ok, failed=len(outcomes) - n_ok,
        grid_points=list(points.values()), worst_events=events[:WORST_EVENTS],
        failures=failures,
    )
