"""Batch replay of logged laps: the engine behind ``bbw replay``, the server's batches and
``bbw analyze robustness``.

A :class:`LapJob` names one lever-reference file (docs/design.md §4.3) or one built-in scenario
(§4.5), the parameter overrides to run it with and where to write its session telemetry
(§4.4). :func:`run_job` runs one job and never raises for a bad input: the outcome says
``ok=False`` with a one-line reason. :func:`run_batch` runs many jobs on all local cores
(a process pool), on a ``distributed.LocalCluster`` or on a running Dask scheduler - the
same :func:`run_job` in every case - and returns the outcomes in input order.
:func:`bbw.sessions.batch_summary.summarize` condenses them per grid point.

With a Dask scheduler, the workers read the inputs and write the outputs themselves:
paths must be valid on the workers (absolute paths on a shared file system) and the
workers need bbw installed.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NotRequired, TypedDict

import numpy as np

from bbw.core.errors import CoreError
from bbw.core.params import Params, flatten, with_overrides
from bbw.core.simulation import PRESSURE_RATE_HZ
from bbw.core.telemetry import BrakingEvent, Telemetry
from bbw.sessions.corners import annotate_events, place_lap
from bbw.sessions.errors import SessionsError, one_line
from bbw.sessions.io.atomic import write_atomically
from bbw.sessions.io.lever import read_lever, resample
from bbw.sessions.pool import WorkerPool, pool_context
from bbw.sessions.runner import RunDocument, SessionResult, run_reference, run_scenario
from bbw.sessions.scenarios import get_scenario
from bbw.sessions.version import package_version

__all__ = [
    "EventComparison",
    "LapDocument",
    "LapJob",
    "LapOutcome",
    "MeasuredComparison",
    "compare_measured",
    "expand_grid",
    "grid_label",
    "run_batch",
    "run_job",
]

Progress = Callable[[int, int, "LapOutcome"], None]
Task = Callable[["LapJob"], "LapOutcome"]
#: A parameter value as ``--set`` or ``--grid`` gives it (typed, or a string to parse).
Value = str | float | bool


class EventComparison(TypedDict):
    """Simulated against measured over one braking event."""

    event: int
    rms_p_error_bar: float | None
    rms_x_error_mm: float | None


class MeasuredComparison(TypedDict):
    """What :func:`compare_measured` gives."""

    events: list[EventComparison]
    rms_p_error_bar: float | None
    rms_x_error_mm: float | None
    ticks_compared: int


class LapDocument(RunDocument):
    """:class:`~bbw.sessions.runner.RunDocument` of a job, with its ``source``
    (:attr:`LapJob.source`); for a lever file ``salvaged`` and, if the file carried
    measured telemetry, ``measured``; ``robustness`` when the task of
    :mod:`bbw.sessions.robustness` ran it, ``worst_case`` when that of
    :mod:`bbw.sessions.worst_case` did."""

    source: str
    salvaged: NotRequired[bool]
    measured: NotRequired[MeasuredComparison]
    robustness: NotRequired[dict[str, Any]]
    worst_case: NotRequired[dict[str, Any]]


@dataclass
class LapJob:
    """One lap to replay, or one built-in scenario to run.

    Attributes
    ----------
    path : str or None
        The lever-reference file (MCAP or CSV); None for a scenario job.
    overrides : dict
        Dotted-name parameter overrides (``--set``), values typed or as strings.
    grid_point : dict
        The grid values of this job (``--grid``); applied on top of ``overrides``.
    out_path : str or None
        Where to write the session telemetry MCAP; None writes nothing. Written only if
        the run succeeds (through a temporary file in the same directory).
    salvage : bool
        Replay the readable prefix of a file broken part-way instead of rejecting it
        (lever files only).
    keep_telemetry : bool
        Return the per-tick telemetry array in the outcome (for a Rerun recording).
    scenario : str or None
        A built-in scenario (``bbw scenarios``) to run instead of a file; exactly one of
        ``path`` and ``scenario`` is given.
    channels : dict
        A channel map (bbw channel -> column): read the file as a logger's channel
        table (:mod:`bbw.sessions.io.channel_table`); empty for a lever file.

    Raises
    ------
    ValueError
        If both or neither of ``path`` and ``scenario`` are given, or ``salvage`` is
        asked of a scenario job.
    bbw.sessions.scenarios.UnknownScenarioError
        For a scenario that is not built in.
    """

    path: str | None = None
    overrides: Mapping[str, Value] = field(default_factory=dict)
    grid_point: Mapping[str, Value] = field(default_factory=dict)
    out_path: str | None = None
    salvage: bool = False
    keep_telemetry: bool = False
    scenario: str | None = None
    channels: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if (self.path is None) == (self.scenario is None):
            raise ValueError(
                f"a job needs exactly one of path and scenario (path={self.path!r}, "
                f"scenario={self.scenario!r})"
            )
        if self.scenario is not None:
            get_scenario(self.scenario)
            if self.salvage:
                raise ValueError(f"salvage applies to lever files, not scenario {self.scenario!r}")

    @property
    def source(self) -> str:
        """The file, or ``"scenario:<name>"`` for a scenario job."""
        return self.path if self.path is not None else f"scenario:{self.scenario}"

    @property
    def effective_overrides(self) -> dict[str, Any]:
        """``overrides`` with ``grid_point`` applied on top."""
        return {**self.overrides, **self.grid_point}


@dataclass
class LapOutcome:
    """What replaying one :class:`LapJob` gave.

    Attributes
    ----------
    path : str
        The input file, as in the job; ``"scenario:<name>"`` for a scenario job
        (:attr:`LapJob.source`).
    grid_point : dict
        The job's grid values.
    ok : bool
        True if the lap was read, simulated and (if asked) written.
    error : str or None
        One-line reason when ``ok`` is False.
    result_json : LapDocument or None
        :meth:`SessionResult.as_json` (``scenario``, ``kpis``, ``events``,
        ``parameter_changes``) plus ``source`` (:attr:`LapJob.source`) and, for a lever
        file, ``salvaged``; if the file carried measured ``/bbw/telemetry``, each event also has
        ``measured_rms_p_error_bar`` and ``measured_rms_x_error_mm`` and ``measured``
        holds the figures over all events (see :func:`compare_measured`). None on failure.
    out_path : str or None
        The telemetry file written, or None.
    telemetry : ndarray or None
        The :class:`bbw.core.telemetry.Telemetry` data when the job asked to keep it.
    """

    path: str
    grid_point: dict[str, Any]
    ok: bool
    error: str | None = None
    result_json: LapDocument | None = None
    out_path: str | None = None
    telemetry: np.ndarray | None = None


# --- one job --------------------------------------------------------------------------


def _rms(err: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(err**2))) if err.size else None


def _measured_on(t_s: np.ndarray, measured: dict[str, np.ndarray], name: str) -> np.ndarray | None:
    """Measured column ``name`` interpolated at ``t_s`` (NaN outside its span), or None."""
    if name not in measured:
        return None
    t_m, y_m = measured["t_s"], measured[name]
    keep = np.isfinite(t_m) & np.isfinite(y_m)
    t_m, y_m = t_m[keep], y_m[keep]
    if t_m.size < 2:
        return None
    order = np.argsort(t_m, kind="stable")
    t_m, y_m = t_m[order], y_m[order]
    out: np.ndarray = np.interp(t_s, t_m, y_m)
    out[(t_s < t_m[0]) | (t_s > t_m[-1])] = np.nan
    return out


def compare_measured(
    telemetry: Telemetry, events: Sequence[BrakingEvent], measured: dict[str, np.ndarray]
) -> MeasuredComparison:
    """RMS differences between simulated and measured pressure and position.

    The measured columns (``t_s``, ``p_bar``, ``x_mm``, as read from a lever file's
    ``/bbw/telemetry``) are interpolated linearly at the simulated ticks; samples that
    are ``null`` and ticks outside the measured span are left out.

    Returns
    -------
    MeasuredComparison
        ``events``: per braking event ``{"event", "rms_p_error_bar", "rms_x_error_mm"}``
        over the ticks of the event; ``rms_p_error_bar``, ``rms_x_error_mm``: over the
        ticks of all events; ``ticks_compared``: the number of those ticks with a
        measured pressure. A figure is None if the file has no such column or no
        sample overlaps.
    """
    t_s = telemetry["t_s"]
    sim = {"p_bar": telemetry["p_bar"], "x_mm": telemetry["x_mm"]}
    err: dict[str, np.ndarray | None] = {}
    for name, values in sim.items():
        on_ticks = _measured_on(t_s, measured, name)
        err[name] = None if on_ticks is None else values - on_ticks
    in_event = telemetry.event_index >= 0

    def rms_where(name: str, mask: np.ndarray) -> float | None:
        e = err[name]
        if e is None:
            return None
        e = e[mask]
        return _rms(e[np.isfinite(e)])

    rows = []
    for event in events:
        mask = (t_s >= event.t_start_s) & (t_s <= event.t_end_s)
        rows.append(EventComparison(
            event=event.event, rms_p_error_bar=rms_where("p_bar", mask),
            rms_x_error_mm=rms_where("x_mm", mask),
        ))
    p_err = err["p_bar"]
    compared = 0 if p_err is None else int(np.count_nonzero(np.isfinite(p_err[in_event])))
    return MeasuredComparison(
        events=rows, rms_p_error_bar=rms_where("p_bar", in_event),
        rms_x_error_mm=rms_where("x_mm", in_event), ticks_compared=compared,
    )


def _document(run: RunDocument, source: str) -> LapDocument:
    return LapDocument(
        scenario=run["scenario"], kpis=run["kpis"], events=run["events"], faults=run["faults"],
        parameter_changes=run["parameter_changes"], source=source,
    )


def _simulate(job: LapJob, overrides: dict[str, Any]) -> tuple[SessionResult, LapDocument]:
    """Run the job's scenario or lever file; the result and its JSON document."""
    if job.scenario is not None:
        result = run_scenario(job.scenario, overrides)
        return result, _document(result.as_json(), job.source)
    assert job.path is not None  # LapJob guarantees one of path and scenario
    ref = read_lever(job.path, salvage=job.salvage, channels=job.channels or None)
    _, p_ref_bar = resample(ref, PRESSURE_RATE_HZ)
    result = run_reference(p_ref_bar, source=ref.source, overrides=overrides)
    document = _document(result.as_json(), job.path)
    document["salvaged"] = ref.salvaged
    annotate_events(document["events"], place_lap(ref))
    if ref.measured is not None:
        comparison = compare_measured(result.telemetry, result.events, ref.measured)
        for row, per_event in zip(document["events"], comparison["events"], strict=True):
            row["measured_rms_p_error_bar"] = per_event["rms_p_error_bar"]
            row["measured_rms_x_error_mm"] = per_event["rms_x_error_mm"]
        document["measured"] = comparison
    return result, document


def run_job(job: LapJob) -> LapOutcome:
    """Run one job; never raises for a bad input, a bad parameter or an unwritable output.

    The overrides are validated before the file is read. A lever reference is
    resampled to the pressure-loop rate and run from rest with the overridden defaults;
    a scenario is built from them (:func:`bbw.sessions.runner.run_scenario`). The telemetry
    MCAP, with the parameter tree the run started with in its metadata, is written to
    ``job.out_path`` only if everything else worked.

    Parameters
    ----------
    job : LapJob

    Returns
    -------
    LapOutcome
        ``ok=False`` with the one-line reason for a :class:`SessionsError`,
        :class:`CoreError`, ``ValueError`` or ``OSError``; anything else propagates.
    """
    grid_point = dict(job.grid_point)
    try:
        overrides = job.effective_overrides
        with_overrides(Params(), overrides)  # a bad parameter fails before the file is read
        result, document = _simulate(job, overrides)
        if job.out_path is not None:
            from bbw.sessions.io.telemetry_mcap import write_telemetry_mcap

            def write(path: Path) -> None:
                write_telemetry_mcap(
                    path, result.telemetry, result.events, scenario=result.scenario,
                    params=flatten(result.params), version=package_version(),
                    parameter_changes=result.parameter_changes,
                )

            write_atomically(job.out_path, write)
    except (SessionsError, CoreError, ValueError, OSError) as exc:
        return LapOutcome(job.source, grid_point, ok=False, error=one_line(exc))
    return LapOutcome(
        job.source, grid_point, ok=True, result_json=document, out_path=job.out_path,
        telemetry=result.telemetry.data if job.keep_telemetry else None,
    )


# --- grids ----------------------------------------------------------------------------


def expand_grid(grid: dict[str, list[Any]]) -> list[dict[str, Any]]:
    """Every combination of the grid values, the first name varying slowest.

    ``{"a": [1, 2], "b": ["x"]}`` -> ``[{"a": 1, "b": "x"}, {"a": 2, "b": "x"}]``; an
    empty grid gives ``[{}]`` (one run with no grid values).
    """
    names = list(grid)
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*grid.values())]


def grid_label(grid_point: dict[str, Any]) -> str:
    """``"plant.x_dz_mm=2.2 estimator.enabled=false"``; ``"defaults"`` for no grid values."""
    return " ".join(f"{k}={v}" for k, v in grid_point.items()) or "defaults"


# --- many jobs ------------------------------------------------------------------------


def _crash_outcome(job: LapJob, exc: BaseException) -> LapOutcome:
    reason = (
        f"the worker process died while replaying this lap ({one_line(exc)})"
        if isinstance(exc, BrokenProcessPool)
        else f"replay failed unexpectedly: {type(exc).__name__}: {one_line(exc)}"
    )
    return LapOutcome(job.source, dict(job.grid_point), ok=False, error=reason)


class _Collector:
    """Outcomes in input order, with the progress callback."""

    def __init__(self, n: int, progress: Progress | None) -> None:
        self.outcomes: list[LapOutcome | None] = [None] * n
        self.done = 0
        self.progress = progress

    def put(self, index: int, outcome: LapOutcome) -> None:
        self.outcomes[index] = outcome
        self.done += 1
        if self.progress is not None:
            self.progress(self.done, len(self.outcomes), outcome)

    def result(self) -> list[LapOutcome]:
        missing = [k for k, o in enumerate(self.outcomes) if o is None]
        assert not missing, f"jobs {missing} have no outcome"
        return [o for o in self.outcomes if o is not None]


def _run_pool(jobs: Sequence[LapJob], workers: int, task: Task, out: _Collector) -> None:
    """The jobs on a :class:`~bbw.sessions.pool.WorkerPool`, ``workers`` at a time.

    No more than that many are submitted at once, so a worker death takes down only
    those; each of them is rerun alone, holding its place, and only the one that kills
    its worker again is failed.
    """
    pool = WorkerPool(min(workers, len(jobs)), pool_context(["bbw.sessions.batch"]))
    queue = list(reversed(range(len(jobs))))
    in_flight: dict[Future[LapOutcome], int] = {}
    try:
        while queue or in_flight:
            while queue and len(in_flight) < pool.workers:
                index = queue.pop()
                in_flight[pool.submit(task, jobs[index])] = index
            finished, _ = wait(in_flight, return_when=FIRST_COMPLETED)
            for future in finished:
                index = in_flight.pop(future)
                try:
                    out.put(index, future.result())
                except Exception as exc:  # a worker died twice, or a bug in the task
                    out.put(index, _crash_outcome(jobs[index], exc))
    finally:
        pool.shutdown(wait=True)


def _run_dask(client: Any, jobs: Sequence[LapJob], task: Task, out: _Collector) -> None:
    from distributed import as_completed

    futures = [client.submit(task, job, pure=False) for job in jobs]
    index_of = {future.key: k for k, future in enumerate(futures)}
    for future in as_completed(futures):
        index = index_of[future.key]
        try:
            outcome = future.result()
        except Exception as exc:  # KilledWorker after repeated worker deaths, or a bug
            outcome = _crash_outcome(jobs[index], exc)
        out.put(index, outcome)
        future.release()


def run_batch(
    jobs: Sequence[LapJob],
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    dask_local_workers: int | None = None,
    progress: Progress | None = None,
    _task: Task = run_job,
) -> list[LapOutcome]:
    """Replay ``jobs`` in parallel; the outcomes come back in input order.

    Parameters
    ----------
    jobs : sequence of LapJob
    workers : int, optional
        Size of the local process pool (default ``os.cpu_count()``, never more than
        the number of jobs). Ignored with ``scheduler`` or ``dask_local_workers``.
    scheduler : str, optional
        Address of a running Dask scheduler, ``"tcp://host:port"``; the jobs run on its
        workers (which must see the same paths).
    dask_local_workers : int, optional
        Start a ``distributed.LocalCluster`` of that many single-threaded worker
        processes for this batch.
    progress : callable, optional
        ``progress(done, total, outcome)``, called in this process as each job ends.
    _task : callable, optional
        What runs each job in the workers (default :func:`run_job`): a module-level
        function ``task(job) -> LapOutcome``, so that it pickles; e.g. one that wraps
        :func:`run_job` and condenses its telemetry in the worker.

    Returns
    -------
    list of LapOutcome
        One per job. A worker that dies fails only the lap it was running: the laps in
        flight with it are each rerun alone (:class:`bbw.sessions.pool.WorkerPool`), and
        the one that kills a worker again is marked failed with the reason; the rest of
        the batch completes.

    Raises
    ------
    ValueError
        For ``workers`` or ``dask_local_workers`` < 1, or both Dask options at once.
    OSError
        If the Dask scheduler cannot be reached.
    """
    if scheduler is not None and dask_local_workers is not None:
        raise ValueError("give either scheduler or dask_local_workers, not both")
    for name, value in (("workers", workers), ("dask_local_workers", dask_local_workers)):
        if value is not None and not (isinstance(value, int) and value >= 1):
            raise ValueError(f"{name}={value!r} must be a positive integer")
    out = _Collector(len(jobs), progress)
    if not jobs:
        return []
    if scheduler is not None or dask_local_workers is not None:
        from distributed import Client, LocalCluster

        if scheduler is not None:
            with Client(scheduler) as client:
                _run_dask(client, jobs, _task, out)
        else:
            with (
                LocalCluster(
                    n_workers=dask_local_workers, threads_per_worker=1, processes=True,
                    dashboard_address=None,
                ) as cluster,
                Client(cluster) as client,
            ):
                _run_dask(client, jobs, _task, out)
    else:
        _run_pool(jobs, workers or os.cpu_count() or 1, _task, out)
    return out.result()
