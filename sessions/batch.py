"""Batch replay of logged laps: the engine behind ``bbw replay``, the server's batches and
``bbw analyze robustness``.

A :class:`LapJob` names one lever-reference file (docs/design.md §4.3) or one built-in scenario
(§4.5), the parameter overrides to run it with and where to write its session telemetry
(§4.4). :func:`run_job` runs one job and never raises for a bad input: the outcome says
``ok=False`` with a one-line reason. :func:`run_batch` runs many jobs on all local cores
(a process pool), on a ``distributed.LocalCluster`` or on a running Dask scheduler - the
same :func:`run_job` in every case - and returns the outcomes in input order.
:func:`summarize` condenses them per grid point.

With a Dask scheduler, the workers read the inputs and write the outputs themselves:
paths must be valid on the workers (absolute paths on a shared file system) and the
workers need bbw installed.
"""

from __future__ import annotations

import itertools
import math
import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bbw.core.errors import CoreError
from bbw.core.params import Params, flatten, with_overrides
from bbw.core.simulation import PRESSURE_RATE_HZ
from bbw.core.telemetry import BrakingEvent, Telemetry
from bbw.sessions.errors import SessionsError
from bbw.sessions.io.atomic import write_atomically
from bbw.sessions.io.lever import read_lever, resample
from bbw.sessions.runner import SessionResult, run_reference, run_scenario
from bbw.sessions.scenarios import get_scenario
from bbw.sessions.version import package_version

__all__ = [
    "RUN_KPIS",
    "LapJob",
    "LapOutcome",
    "compare_measured",
    "expand_grid",
    "grid_label",
    "run_batch",
    "run_job",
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

Progress = Callable[[int, int, "LapOutcome"], None]
Task = Callable[["LapJob"], "LapOutcome"]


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

    Raises
    ------
    ValueError
        If both or neither of ``path`` and ``scenario`` are given, or ``salvage`` is
        asked of a scenario job.
    bbw.sessions.scenarios.UnknownScenarioError
        For a scenario that is not built in.
    """

    path: str | None = None
    overrides: dict[str, str | float | bool] = field(default_factory=dict)
    grid_point: dict[str, str | float | bool] = field(default_factory=dict)
    out_path: str | None = None
    salvage: bool = False
    keep_telemetry: bool = False
    scenario: str | None = None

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
    result_json : dict or None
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
    result_json: dict[str, Any] | None = None
    out_path: str | None = None
    telemetry: np.ndarray | None = None


# --- one job --------------------------------------------------------------------------


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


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
    out = np.interp(t_s, t_m, y_m)
    out[(t_s < t_m[0]) | (t_s > t_m[-1])] = np.nan
    return out


def compare_measured(
    telemetry: Telemetry, events: Sequence[BrakingEvent], measured: dict[str, np.ndarray]
) -> dict[str, Any]:
    """RMS differences between simulated and measured pressure and position.

    The measured columns (``t_s``, ``p_bar``, ``x_mm``, as read from a lever file's
    ``/bbw/telemetry``) are interpolated linearly at the simulated ticks; samples that
    are ``null`` and ticks outside the measured span are left out.

    Returns
    -------
    dict
        ``events``: per braking event ``{"event", "rms_p_error_bar", "rms_x_error_mm"}``
        over the ticks of the event; ``rms_p_error_bar``, ``rms_x_error_mm``: over the
        ticks of all events; ``ticks_compared``: the number of those ticks with a
        measured pressure. A figure is None if the file has no such column or no
        sample overlaps.
    """
    t_s = telemetry["t_s"]
    sim = {"p_bar": telemetry["p_bar"], "x_mm": telemetry["x_mm"]}
    err = {}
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
        rows.append(
            {
                "event": event.event,
                "rms_p_error_bar": rms_where("p_bar", mask),
                "rms_x_error_mm": rms_where("x_mm", mask),
            }
        )
    p_err = err["p_bar"]
    compared = 0 if p_err is None else int(np.count_nonzero(np.isfinite(p_err[in_event])))
    return {
        "events": rows,
        "rms_p_error_bar": rms_where("p_bar", in_event),
        "rms_x_error_mm": rms_where("x_mm", in_event),
        "ticks_compared": compared,
    }


def _simulate(job: LapJob, overrides: dict[str, Any]) -> tuple[SessionResult, dict[str, Any]]:
    """Run the job's scenario or lever file; the result and its JSON document."""
    if job.scenario is not None:
        result = run_scenario(job.scenario, overrides)
        return result, {**result.as_json(), "source": job.source}
    assert job.path is not None  # LapJob guarantees one of path and scenario
    ref = read_lever(job.path, salvage=job.salvage)
    _, p_ref_bar = resample(ref, PRESSURE_RATE_HZ)
    result = run_reference(p_ref_bar, source=ref.source, overrides=overrides)
    document = result.as_json()
    document["source"] = job.path
    document["salvaged"] = ref.salvaged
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
        return LapOutcome(job.source, grid_point, ok=False, error=_one_line(exc))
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
        f"the worker process died while replaying this lap ({_one_line(exc)})"
        if isinstance(exc, BrokenProcessPool)
        else f"replay failed unexpectedly: {type(exc).__name__}: {_one_line(exc)}"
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


def _pool_context() -> multiprocessing.context.BaseContext:
    """Forkserver (cheap workers with the engine preloaded) where available, else spawn."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["bbw.sessions.batch"])
        return ctx
    return multiprocessing.get_context("spawn")


def _pool_round(
    pending: list[int], jobs: Sequence[LapJob], workers: int, task: Task, out: _Collector
) -> tuple[list[int], list[int]]:
    """Run ``pending`` on one pool until done or a worker dies.

    Returns the jobs that were in flight when a worker died (their futures failed with
    ``BrokenProcessPool``) and the jobs not submitted yet; both empty if all went well.

    At most ``2 * workers`` jobs are submitted at a time, so a crash takes down only
    those (the pool fails every submitted future when one worker dies).
    """
    window = 2 * workers
    queue = list(reversed(pending))
    in_flight: dict[Future[LapOutcome], int] = {}
    suspects: list[int] = []
    ctx = _pool_context()
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
    try:
        while queue or in_flight:
            broken = bool(suspects)
            while queue and len(in_flight) < window and not broken:
                index = queue.pop()
                try:
                    in_flight[pool.submit(task, jobs[index])] = index
                except BrokenProcessPool:
                    queue.append(index)
                    broken = True
            if not in_flight:
                break
            finished, _ = wait(in_flight, return_when=FIRST_COMPLETED)
            for future in finished:
                index = in_flight.pop(future)
                try:
                    out.put(index, future.result())
                except BrokenProcessPool:
                    suspects.append(index)
                except Exception as exc:  # a bug in the task, not a bad input
                    out.put(index, _crash_outcome(jobs[index], exc))
        return sorted(suspects), list(reversed(queue))
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _run_pool(jobs: Sequence[LapJob], workers: int, task: Task, out: _Collector) -> None:
    pending = list(range(len(jobs)))
    while pending:
        suspects, pending = _pool_round(pending, jobs, min(workers, len(pending)), task, out)
        # Which of them killed the worker is unknown: rerun each alone on a fresh pool
        # (the innocent ones succeed, the culprit kills its worker again and is failed).
        for index in suspects:
            again, _ = _pool_round([index], jobs, 1, task, out)
            if again:
                out.put(index, _crash_outcome(jobs[index], BrokenProcessPool(
                    "a worker process terminated abruptly, twice")))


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
        flight with it are rerun one by one, and the one that kills a worker again is
        marked failed with the reason; the rest of the batch completes.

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


# --- summary --------------------------------------------------------------------------


def _finite(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) and math.isfinite(value) else None


def _point_key(grid_point: dict[str, Any]) -> tuple[tuple[str, str], ...]:
    return tuple((k, str(v)) for k, v in grid_point.items())


def summarize(outcomes: Sequence[LapOutcome]) -> dict[str, Any]:
    """Mean and worst KPIs per grid point, the worst braking events, the failures.

    Returns
    -------
    dict
        ``laps``, ``ok``, ``failed`` (counts);
        ``grid_points``: per grid point, in order of first appearance, ``{"grid_point",
        "label", "laps", "ok", "kpis"}`` where ``kpis[name]`` is ``{"mean", "worst",
        "worst_source"}`` over the laps that succeeded, for each of :data:`RUN_KPIS`
        (larger is worse; NaN values such as a never-crossed dead zone are left out,
        None if no lap has a finite value);
        ``worst_events``: the :data:`WORST_EVENTS` braking events with the largest
        ``mse_bar2`` over all laps, ``{"source", "grid_point", "event", "mse_bar2",
        "t_start_s", "peak_p_ref_bar"}``;
        ``failures``: ``{"source", "grid_point", "error"}`` for each failed job.
    """
    points: dict[tuple[tuple[str, str], ...], dict[str, Any]] = {}
    values: dict[tuple[tuple[str, str], ...], dict[str, list[tuple[float, str]]]] = {}
    events: list[dict[str, Any]] = []
    failures = []
    for outcome in outcomes:
        key = _point_key(outcome.grid_point)
        point = points.setdefault(
            key,
            {"grid_point": dict(outcome.grid_point), "label": grid_label(outcome.grid_point),
             "laps": 0, "ok": 0},
        )
        per_kpi = values.setdefault(key, {name: [] for name in RUN_KPIS})
        point["laps"] += 1
        if not outcome.ok or outcome.result_json is None:
            failures.append(
                {"source": outcome.path, "grid_point": dict(outcome.grid_point),
                 "error": outcome.error}
            )
            continue
        point["ok"] += 1
        kpis = outcome.result_json["kpis"]
        for name in RUN_KPIS:
            value = _finite(kpis.get(name))
            if value is not None:
                per_kpi[name].append((value, outcome.path))
        for event in outcome.result_json["events"]:
            mse = _finite(event.get("mse_bar2"))
            if mse is not None:
                events.append(
                    {"source": outcome.path, "grid_point": dict(outcome.grid_point),
                     "event": event["event"], "mse_bar2": mse,
                     "t_start_s": event.get("t_start_s"),
                     "peak_p_ref_bar": event.get("peak_p_ref_bar")}
                )
    for key, point in points.items():
        point["kpis"] = {}
        for name, pairs in values[key].items():
            if pairs:
                worst, worst_source = max(pairs, key=lambda pair: pair[0])
                mean = float(np.mean([v for v, _ in pairs]))
            else:
                worst, worst_source, mean = None, None, None
            point["kpis"][name] = {"mean": mean, "worst": worst, "worst_source": worst_source}
    events.sort(key=lambda e: -e["mse_bar2"])
    n_ok = sum(1 for o in outcomes if o.ok)
    return {
        "laps": len(outcomes),
        "ok": n_ok,
        "failed": len(outcomes) - n_ok,
        "grid_points": list(points.values()),
        "worst_events": events[:WORST_EVENTS],
        "failures": failures,
    }
