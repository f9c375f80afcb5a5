"""Batch replay of logged laps: the engine behind ``bbw replay``, the server's batches and
``bbw analyze robustness``.

A :class:`LapJob` names one lever-reference file (docs/design.md §4.3) or one built-in scenario
(§4.5), the parameter overrides to run it with and where to write its session telemetry
(§4.4). :func:`run_job` runs one job and never raises for a bad input: the outcome says
``ok=False`` with a one-line reason. :func:`run_batch` runs many jobs on all local cores
(a process pool), on a ``distributed.LocalCluster`` or on a running Dask scheduler - the
same :func:`run_job` in every case - and returns the outcomes in input order.
:func:`bbw.sessions.batch_summary.summarize` condenses them per grid point.

Jobs go to the workers in chunks (several per worker call, :func:`chunk_size_for`). On
Dask the workers need bbw installed but no view of this machine's files: each lap's bytes
are shipped to them and each telemetry file comes back (:func:`run_shipped`).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import os
import tempfile
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NotRequired

import numpy as np

from bbw.core.errors import CoreError
from bbw.core.params import Params, flatten, with_overrides
from bbw.core.simulation import PRESSURE_RATE_HZ
from bbw.sessions.corners import annotate_events, place_lap
from bbw.sessions.errors import SessionsError, one_line
from bbw.sessions.io.atomic import write_atomically
from bbw.sessions.io.lever import LeverReference, read_lever, resample
from bbw.sessions.measured import EventComparison, MeasuredComparison, compare_measured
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
    "chunk_size_for",
    "run_batch",
    "run_chunk",
    "run_job",
    "run_shipped",
]

Progress = Callable[[int, int, "LapOutcome"], None]
Task = Callable[["LapJob"], "LapOutcome"]
#: A parameter value as ``--set`` or ``--grid`` gives it (typed, or a string to parse).
Value = str | float | bool
#: Most jobs in one worker call (:func:`chunk_size_for`).
MAX_CHUNK = 8
#: Worker calls per worker a batch is cut into, at least (:func:`chunk_size_for`): the
#: last chunks to end leave the other workers idle, so they stay small.
CHUNKS_PER_WORKER = 16
#: Laps a worker keeps read and resampled (the grid points of a lap run one after another).
LAPS_CACHED = 4


class LapDocument(RunDocument):
    """:class:`~bbw.sessions.runner.RunDocument` of a job, with its ``source``
    (:attr:`LapJob.source`); for a lever file ``lap`` (its ``bbw.lap`` metadata: ``track``,
    ``lap``, ``rider``, ``date`` where known), ``salvaged`` and, if the file carried
    measured telemetry, ``measured``; ``robustness`` when the task of
    :mod:`bbw.sessions.robustness` ran it, ``worst_case`` when that of
    :mod:`bbw.sessions.worst_case` did."""

    source: str
    lap: NotRequired[dict[str, str]]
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
    name : str or None
        The lap's own name (as uploaded) for the telemetry's ``bbw.lap`` record; the
        file's name if None.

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
    name: str | None = None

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


def _document(run: RunDocument, source: str) -> LapDocument:
    return LapDocument(
        scenario=run["scenario"], kpis=run["kpis"], events=run["events"], faults=run["faults"],
        parameter_changes=run["parameter_changes"], source=source,
    )


@functools.lru_cache(maxsize=LAPS_CACHED)
def _read_resampled(path: str, salvage: bool, channels: tuple[tuple[str, str], ...],
                    _stamp: tuple[int, int, int]) -> tuple[LeverReference, np.ndarray]:
    ref = read_lever(path, salvage=salvage, channels=dict(channels) or None)
    _, p_ref_bar = resample(ref, PRESSURE_RATE_HZ)
    p_ref_bar.setflags(write=False)
    return ref, p_ref_bar


def _lever(path: str, salvage: bool, channels: Mapping[str, str]
           ) -> tuple[LeverReference, np.ndarray]:
    """The lap and its reference resampled to the pressure-loop rate, read once per
    worker for the grid points of a lap that follow each other (keyed by the file's
    inode, size and mtime, so a changed file is read again; a bad one raises each time)."""
    channel_map = tuple(sorted(channels.items()))
    try:
        st = os.stat(path)
    except OSError:
        return _read_resampled.__wrapped__(path, salvage, channel_map, (0, 0, 0))  # its reason
    return _read_resampled(path, salvage, channel_map, (st.st_ino, st.st_size, st.st_mtime_ns))


def _simulate(job: LapJob, overrides: dict[str, Any]) -> tuple[SessionResult, LapDocument]:
    """Run the job's scenario or lever file; the result and its JSON document."""
    if job.scenario is not None:
        result = run_scenario(job.scenario, overrides)
        return result, _document(result.as_json(), job.source)
    assert job.path is not None  # LapJob guarantees one of path and scenario
    ref, p_ref_bar = _lever(job.path, job.salvage, job.channels)
    result = run_reference(p_ref_bar, source=ref.source, overrides=overrides)
    document = _document(result.as_json(), job.path)
    document["lap"] = dict(ref.metadata)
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
            from bbw.sessions.io.telemetry_mcap import lap_record, write_telemetry_mcap

            lap = None if job.path is None else lap_record(
                job.name or Path(job.path).name, document.get("lap", {}),
                salvaged=document.get("salvaged", False))

            def write(path: Path) -> None:
                write_telemetry_mcap(
                    path, result.telemetry, result.events, scenario=result.scenario,
                    params=flatten(result.params), version=package_version(),
                    parameter_changes=result.parameter_changes, lap=lap,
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


def run_chunk(task: Task, jobs: Sequence[LapJob]) -> list[LapOutcome]:
    """``task`` of each job in turn, in one worker call: the unit a batch is submitted in."""
    return [task(job) for job in jobs]


def chunk_size_for(n_jobs: int, workers: int) -> int:
    """Jobs per worker call: about :data:`CHUNKS_PER_WORKER` calls per worker, at most
    :data:`MAX_CHUNK` jobs each (a chunk's outcomes arrive together)."""
    return max(1, min(MAX_CHUNK, n_jobs // (workers * CHUNKS_PER_WORKER)))


def chunks(indices: Sequence[int], size: int) -> list[list[int]]:
    """``indices`` cut into runs of ``size`` (the last may be shorter)."""
    return [list(indices[k:k + size]) for k in range(0, len(indices), size)]


def _run_pool(jobs: Sequence[LapJob], workers: int, task: Task, out: _Collector,
              chunk_size: int) -> None:
    """The jobs on a :class:`~bbw.sessions.pool.WorkerPool` in chunks of ``chunk_size``,
    ``workers`` chunks at a time.

    No more than that many are submitted at once, so a worker death takes down only
    those; each of them is rerun alone, holding its place; a chunk that kills its worker
    again is split into its jobs, each run alone, and only the one that kills its worker
    again is failed.
    """
    pool = WorkerPool(min(workers, len(jobs)), pool_context(["bbw.sessions.batch"]))
    queue = list(reversed(chunks(range(len(jobs)), chunk_size)))
    in_flight: dict[Future[list[LapOutcome]], list[int]] = {}
    try:
        while queue or in_flight:
            while queue and len(in_flight) < pool.workers:
                part = queue.pop()
                in_flight[pool.submit(run_chunk, task, [jobs[k] for k in part])] = part
            finished, _ = wait(in_flight, return_when=FIRST_COMPLETED)
            for future in finished:
                part = in_flight.pop(future)
                try:
                    for index, outcome in zip(part, future.result(), strict=True):
                        out.put(index, outcome)
                except Exception as exc:  # a worker died twice, or a bug in the task
                    if len(part) > 1:
                        queue.extend([k] for k in reversed(part))  # find the culprit alone
                        continue
                    out.put(part[0], _crash_outcome(jobs[part[0]], exc))
    finally:
        pool.shutdown(wait=True)


# --- Dask, without a shared disk ---------------------------------------------------------


def run_shipped(task: Task, job: LapJob, lap: bytes | None) -> tuple[LapOutcome, bytes | None]:
    """``task(job)`` on a worker that sees none of the client's files.

    The lap's bytes (``lap``, None for a scenario job) are written to a private temporary
    folder under the file's own name, the job runs there, and the telemetry file it wrote
    comes back as bytes; the outcome names the client's paths, as :func:`run_job` would.
    """
    with tempfile.TemporaryDirectory(prefix="bbw-job-") as tmp:
        local = dataclasses.replace(
            job,
            path=None if job.path is None else str(Path(tmp, Path(job.path).name)),
            out_path=None if job.out_path is None else str(Path(tmp, "telemetry.mcap")),
        )
        if local.path is not None and lap is not None:
            Path(local.path).write_bytes(lap)
        outcome = task(local)
        written = None
        if outcome.ok and local.out_path is not None:
            written = Path(local.out_path).read_bytes()
    if outcome.result_json is not None:
        outcome.result_json["source"] = job.source
    outcome.path, outcome.out_path = job.source, job.out_path
    return outcome, written


def run_shipped_chunk(
    task: Task, shipped: list[tuple[LapJob, bytes | None]]
) -> list[tuple[LapOutcome, bytes | None]]:
    """:func:`run_shipped` of each ``(job, lap bytes)`` in turn, in one worker call."""
    return [run_shipped(task, job, lap) for job, lap in shipped]


def _received(outcome: LapOutcome, written: bytes | None) -> LapOutcome:
    """The outcome, with the telemetry file that came back written where the job asked."""
    if written is None or outcome.out_path is None:
        return outcome
    def write(path: Path) -> None:
        path.write_bytes(written)

    try:
        write_atomically(outcome.out_path, write)
    except OSError as exc:
        return LapOutcome(outcome.path, outcome.grid_point, ok=False, error=one_line(exc))
    return outcome


def _run_dask(client: Any, jobs: Sequence[LapJob], task: Task, out: _Collector,
              chunk_size: int) -> None:
    """The jobs on a Dask cluster in chunks; each lap file is read here and its bytes
    scattered once, however many grid points run it."""
    from distributed import as_completed

    laps: dict[str, Any] = {}
    where: list[int] = []  # the jobs that run on the cluster
    shipped: list[tuple[LapJob, Any]] = []  # and what each is sent with
    for index, job in enumerate(jobs):
        if job.path is not None and job.path not in laps:
            try:
                laps[job.path] = client.scatter(Path(job.path).read_bytes(), hash=False)
            except OSError:
                laps[job.path] = None
        if job.path is not None and laps[job.path] is None:
            out.put(index, task(job))  # unreadable here: fails here, with run_job's reason
            continue
        where.append(index)
        shipped.append((job, None if job.path is None else laps[job.path]))
    positions = chunks(range(len(where)), chunk_size)
    futures = [
        client.submit(run_shipped_chunk, task, [shipped[k] for k in part], pure=False)
        for part in positions
    ]
    part_of = {future.key: [where[k] for k in part]
               for future, part in zip(futures, positions, strict=True)}
    for future in as_completed(futures):
        part = part_of[future.key]
        try:
            results = future.result()
        except Exception as exc:  # KilledWorker after repeated worker deaths, or a bug
            for index in part:
                out.put(index, _crash_outcome(jobs[index], exc))
        else:
            for index, (outcome, written) in zip(part, results, strict=True):
                out.put(index, _received(outcome, written))
        future.release()


def run_batch(
    jobs: Sequence[LapJob],
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    dask_local_workers: int | None = None,
    progress: Progress | None = None,
    chunk_size: int | None = None,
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
        workers, which need no view of this machine's files: each lap file is read here
        and its bytes sent to the workers (once per file), and each telemetry file comes
        back as bytes and is written here.
    dask_local_workers : int, optional
        Start a ``distributed.LocalCluster`` of that many single-threaded worker
        processes for this batch.
    progress : callable, optional
        ``progress(done, total, outcome)``, called in this process as each job ends
        (the jobs of a chunk end together).
    chunk_size : int, optional
        Jobs per worker call (default :func:`chunk_size_for` the jobs and workers): short
        runs then cost one call, one pickling round trip, per chunk instead of per job.
    _task : callable, optional
        What runs each job in the workers (default :func:`run_job`): a module-level
        function ``task(job) -> LapOutcome``, so that it pickles; e.g. one that wraps
        :func:`run_job` and condenses its telemetry in the worker.

    Returns
    -------
    list of LapOutcome
        One per job. A worker that dies fails only the lap it was running: the chunks in
        flight with it are each rerun alone (:class:`bbw.sessions.pool.WorkerPool`), a
        chunk that kills a worker again is split into its jobs, and the job that kills a
        worker again is marked failed with the reason; the rest of the batch completes.

    Raises
    ------
    ValueError
        For ``workers``, ``dask_local_workers`` or ``chunk_size`` < 1, or both Dask
        options at once.
    OSError
        If the Dask scheduler cannot be reached.
    """
    if scheduler is not None and dask_local_workers is not None:
        raise ValueError("give either scheduler or dask_local_workers, not both")
    for name, value in (("workers", workers), ("dask_local_workers", dask_local_workers),
                        ("chunk_size", chunk_size)):
        if value is not None and not (isinstance(value, int) and value >= 1):
            raise ValueError(f"{name}={value!r} must be a positive integer")
    out = _Collector(len(jobs), progress)
    if not jobs:
        return []
    if scheduler is not None or dask_local_workers is not None:
        from distributed import Client, LocalCluster

        if scheduler is not None:
            with Client(scheduler) as client:
                n = len(client.scheduler_info()["workers"]) or 1
                _run_dask(client, jobs, _task, out, chunk_size or chunk_size_for(len(jobs), n))
        else:
            with (
                LocalCluster(
                    n_workers=dask_local_workers, threads_per_worker=1, processes=True,
                    dashboard_address=None,
                ) as cluster,
                Client(cluster) as client,
            ):
                size = chunk_size or chunk_size_for(len(jobs), dask_local_workers or 1)
                _run_dask(client, jobs, _task, out, size)
    else:
        n = min(workers or os.cpu_count() or 1, len(jobs))
        _run_pool(jobs, n, _task, out, chunk_size or chunk_size_for(len(jobs), n))
    return out.result()
