"""The KPI table of a batch: one Parquet file (Apache Arrow) with a row per braking event of
every run, readable by pandas, polars and DuckDB (``bbw replay --table``,
``GET /batches/{id}/kpis.parquet``).

Every row carries its run (index, source, the lap's provenance), its grid point (a column
``grid.<name>`` per grid parameter, typed as the parameter is) and the event's KPIs
(the fields of :class:`bbw.core.telemetry.BrakingEvent`, plus ``corner`` and
``distance_m`` when the events carry them). A run that failed or braked no event still has
one row, with the event columns null, so that the table counts every run.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bbw.core.params import Params, flatten, with_overrides
from bbw.core.telemetry import BrakingEvent
from bbw.sessions.batch import LapOutcome
from bbw.sessions.batch_summary import RUN_KPIS
from bbw.sessions.io.atomic import write_atomically
from bbw.sessions.io.json_safe import json_safe

if TYPE_CHECKING:  # pyarrow loads when a table is built or read, not on import
    import pyarrow as pa

__all__ = ["GRID_PREFIX", "KpiTable", "TableRun", "read_kpi_table", "run_of_outcome"]

#: Prefix of the grid-point columns: ``grid.plant.x_dz_mm``.
GRID_PREFIX = "grid."
#: Provenance of the lap, from its ``bbw.lap`` metadata (strings, null where unknown).
PROVENANCE = ("track", "lap", "rider", "date")
#: Event columns beyond the :class:`BrakingEvent` fields, taken when the events have them.
#: Column types are Arrow's type names (``pyarrow.type_for_alias``).
_EXTRA_EVENT: tuple[tuple[str, str], ...] = (("corner", "string"), ("distance_m", "float64"))
_EVENT_FIELDS = tuple(f.name for f in dataclasses.fields(BrakingEvent))
_RUN_KPI_PREFIX = "run_"


def _event_type(name: str) -> str:
    return "int32" if name == "event" else "float64"


#: The columns every table has, in order (the grid columns follow ``error``).
_FIXED: tuple[tuple[str, str], ...] = (
    ("run", "int32"), ("source", "string"), ("file_name", "string"),
    *((name, "string") for name in PROVENANCE),
    ("ok", "bool"), ("error", "string"), ("salvaged", "bool"),
    ("telemetry", "string"),
    *((f"{_RUN_KPI_PREFIX}{name}", "float64") for name in RUN_KPIS),
)
_EVENTS: tuple[tuple[str, str], ...] = (
    *((name, _event_type(name)) for name in _EVENT_FIELDS), *_EXTRA_EVENT,
)


@dataclass
class TableRun:
    """One run as the table takes it (from a :class:`LapOutcome` or a stored batch run).

    Attributes
    ----------
    run : int
        Index of the run in its batch.
    source : str
        The input file, the lap id, or ``scenario:<name>``.
    file_name : str or None
        The lap file's name.
    lap : dict
        The lap's ``bbw.lap`` metadata (``track``, ``lap``, ``rider``, ``date``).
    grid_point : dict
    ok : bool
    error : str or None
    salvaged : bool
    kpis : dict
        The run's whole-run KPIs (``run_<name>`` columns for :data:`RUN_KPIS`).
    events : list of dict
        Its braking events (:class:`BrakingEvent` fields, ``corner``, ``distance_m``).
    telemetry : str or None
        The telemetry MCAP kept for the run.
    """

    run: int
    source: str
    file_name: str | None
    lap: Mapping[str, Any]
    grid_point: Mapping[str, Any]
    ok: bool
    error: str | None = None
    salvaged: bool = False
    kpis: Mapping[str, Any] = field(default_factory=dict)
    events: Sequence[Mapping[str, Any]] = ()
    telemetry: str | None = None


def run_of_outcome(run: int, outcome: LapOutcome) -> TableRun:
    """The table's view of the outcome of job ``run``."""
    doc = outcome.result_json
    return TableRun(
        run=run, source=outcome.path,
        file_name=None if outcome.path.startswith("scenario:") else Path(outcome.path).name,
        lap={} if doc is None else doc.get("lap", {}), grid_point=outcome.grid_point,
        ok=outcome.ok, error=outcome.error,
        salvaged=False if doc is None else doc.get("salvaged", False),
        kpis={} if doc is None else doc["kpis"], events=[] if doc is None else doc["events"],
        telemetry=outcome.out_path if outcome.ok else None,
    )


def _number(value: Any) -> float | None:
    value = json_safe(value)
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def _text(value: Any) -> str | None:
    return None if value is None else str(value)


class KpiTable:
    """Rows gathered run by run, then written as one Parquet file.

    The type of a ``grid.<name>`` column is that of the parameter (a grid value given as
    a string, ``"2.2"``, is stored as the number the run used).
    """

    def __init__(self) -> None:
        self._columns: dict[str, list[Any]] = {name: [] for name, _ in (*_FIXED, *_EVENTS)}
        self._grid: dict[str, list[Any]] = {}
        self._typed: dict[tuple[tuple[str, str], ...], dict[str, Any]] = {}
        self.rows = 0

    def _typed_point(self, grid_point: Mapping[str, Any]) -> dict[str, Any]:
        """The grid values as the parameter tree types them (computed once per point)."""
        key = tuple((k, str(v)) for k, v in grid_point.items())
        if key not in self._typed:
            try:
                flat = flatten(with_overrides(Params(), dict(grid_point)))
                self._typed[key] = {k: flat.get(k, v) for k, v in grid_point.items()}
            except ValueError:  # a point that failed its run: keep the values as given
                self._typed[key] = dict(grid_point)
        return self._typed[key]

    def add(self, run: TableRun) -> None:
        """The rows of one run: one per event, or one with null event columns."""
        point = self._typed_point(run.grid_point)
        fixed: dict[str, Any] = {
            "run": run.run, "source": run.source, "file_name": run.file_name,
            **{name: _text(run.lap.get(name)) for name in PROVENANCE},
            "ok": run.ok, "error": run.error, "salvaged": run.salvaged,
            "telemetry": run.telemetry,
            **{f"{_RUN_KPI_PREFIX}{n}": _number(run.kpis.get(n)) for n in RUN_KPIS},
        }
        events: Sequence[Mapping[str, Any]] = run.events or [{}]
        for event in events:
            for name, value in fixed.items():
                self._columns[name].append(value)
            for name, _ in _EVENTS:
                value = event.get(name)
                self._columns[name].append(
                    _text(value) if name == "corner"
                    else (None if value is None else int(value)) if name == "event"
                    else _number(value))
            for name in point.keys() | self._grid.keys():
                column = self._grid.setdefault(name, [None] * self.rows)
                column.append(point.get(name))
            self.rows += 1

    def table(self) -> pa.Table:
        """The rows as an Arrow table (fixed columns, then the grid, then the event)."""
        import pyarrow as pa

        fixed = [pa.array(self._columns[n], type=pa.type_for_alias(t)) for n, t in _FIXED]
        grid = [pa.array(values) for values in self._grid.values()]
        events = [pa.array(self._columns[n], type=pa.type_for_alias(t)) for n, t in _EVENTS]
        names = [n for n, _ in _FIXED] + [GRID_PREFIX + n for n in self._grid] + [
            n for n, _ in _EVENTS]
        return pa.Table.from_arrays([*fixed, *grid, *events], names=names)

    def write(self, path: str | Path) -> None:
        """The table as a Parquet file (zstd), written atomically."""
        import pyarrow.parquet as pq

        table = self.table()
        write_atomically(path, lambda tmp: pq.write_table(table, tmp, compression="zstd"))


def read_kpi_table(path: str | Path) -> pa.Table:
    """A table :meth:`KpiTable.write` wrote."""
    import pyarrow.parquet as pq

    return pq.read_table(path)
