"""The response models of batches (``/batches``): runs, per-grid-point KPI statistics,
per-corner tables, the batch summary and the batch with its page of runs."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, Field

from bbw.server.records import Status
from bbw.server.schemas import CornerRowPublic, CornerTablePublic, LapSource

__all__ = [
    "BatchPublic",
    "BatchReportPublic",
    "BatchRunPublic",
    "BatchSummary",
    "CornerRowPublic",
    "CornerTablePublic",
    "FailurePublic",
    "GridPointPublic",
    "KpiStatsPublic",
    "WorstEventPublic",
]


class BatchRunPublic(BaseModel):
    """One lap at one grid point."""

    index: int = Field(ge=0)
    lap_id: str
    grid_point: dict[str, Any]
    status: Status
    kpis: dict[str, Any] | None
    error: str | None
    telemetry_mcap: str | None = Field(description="download link once done")


class KpiStatsPublic(BaseModel):
    """One KPI over the laps of a grid point that succeeded (null: no finite value)."""

    mean: float | None
    worst: float | None = Field(description="largest value: for every KPI, larger is worse")
    worst_source: str | None = Field(description="the lap that gave the worst value")


class GridPointPublic(BaseModel):
    """The runs at one grid point."""

    grid_point: dict[str, Any]
    label: str = Field(description='e.g. "plant.x_dz_mm=2.2"; "defaults" for no grid')
    laps: int = Field(ge=0)
    ok: int = Field(ge=0)
    kpis: dict[str, KpiStatsPublic] = Field(description="mse_bar2, max_overshoot_pct, ...")
    corners: CornerTablePublic | None = Field(
        default=None, description="per corner: mean, worst, each lap against the first"
    )


class WorstEventPublic(BaseModel):
    """One of the braking events with the largest MSE over the batch."""

    source: str
    lap_id: str
    grid_point: dict[str, Any]
    event: int = Field(ge=0)
    mse_bar2: float = Field(ge=0, description="mean squared error [bar²]")
    t_start_s: float | None = Field(description="start [s]")
    peak_p_ref_bar: float | None = Field(description="peak requested pressure [bar]")


class FailurePublic(BaseModel):
    """A run that failed."""

    source: str
    lap_id: str
    grid_point: dict[str, Any]
    error: str | None


class BatchReportPublic(BaseModel):
    """:func:`bbw.sessions.batch_summary.summarize` over the runs ended so far."""

    laps: int = Field(ge=0)
    ok: int = Field(ge=0)
    failed: int = Field(ge=0)
    grid_points: list[GridPointPublic]
    worst_events: list[WorstEventPublic]
    failures: list[FailurePublic]


class BatchSummary(BaseModel):
    """A batch in a list."""

    id: str
    status: Status
    lap_ids: list[str]
    laps: list[LapSource] = Field(
        default_factory=list, description="the laps of lap_ids that are still stored")
    set: dict[str, Any]
    overrides: dict[str, Any]
    grid: dict[str, list[Any]]
    total: int = Field(ge=0, description="runs: laps × grid points")
    done: int = Field(ge=0, description="runs finished (ok or failed)")
    failed: int = Field(ge=0)
    progress: float = Field(ge=0, le=1, description="done / total")
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    error: str | None


class BatchPublic(BatchSummary):
    """A batch with its per-run results and their summary."""

    results: list[BatchRunPublic] = Field(description="runs offset to offset + limit - 1")
    offset: int = Field(0, ge=0, description="index of the first run in results")
    limit: int = Field(100, ge=1, description="most runs results lists (?limit=)")
    summary: BatchReportPublic = Field(
        description="grid_points (mean/worst KPIs), worst_events, failures"
    )
