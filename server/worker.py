"""What runs in the worker processes: whole sessions, lap checks, files written atomically.

Everything here is a plain function of picklable arguments (a :class:`SessionSpec`, a
path) returning picklable records, so it can run in a
:class:`concurrent.futures.ProcessPoolExecutor`, a live-session process or on a Dask
worker. Expected failures (bad lap file, bad parameter, unwritable file) come back as a
:class:`JobFailure` or :class:`LapRejected` rather than as exceptions, whose custom
constructors do not survive pickling.

Worker processes run at a lower scheduling priority than the API (``nice`` +10) so that
a busy pool does not slow the event loop, and exit on their own when the server process
that started them is gone (:func:`bbw.sessions.watchdog.start_parent_watchdog`, which
every pool runs in each of its workers, and which :func:`init_worker` starts too).
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bbw.core.errors import CoreError
from bbw.core.params import flatten
from bbw.core.simulation import PRESSURE_RATE_HZ
from bbw.server.records import LapInfo, SessionFile, SessionOutcome, ViewerReport
from bbw.sessions.batch import LapJob, LapOutcome, run_job
from bbw.sessions.corners import LapPlacement, annotate_events, place_lap
from bbw.sessions.errors import SessionsError, TruncatedFileError, one_line
from bbw.sessions.io.atomic import write_atomically
from bbw.sessions.io.json_safe import json_safe
from bbw.sessions.io.lever import MAX_LAP_S, read_lever, resample, write_lever_mcap
from bbw.sessions.io.mcap_scan import MCAP_MAGIC
from bbw.sessions.io.telemetry_mcap import lap_record
from bbw.sessions.runner import ChunkedRun, SessionResult
from bbw.sessions.scenarios import UnknownScenarioError
from bbw.sessions.version import package_version
from bbw.sessions.watchdog import WATCH_ENV, start_parent_watchdog, watch_me

__all__ = [
    "EXPECTED_ERRORS",
    "WATCH_ENV",
    "WORKER_NICE",
    "JobFailure",
    "LAP_WORKER_NAME",
    "LapRejected",
    "LiveSpec",
    "TableImport",
    "SessionSpec",
    "batch_task",
    "exit_reason",
    "init_lap_worker",
    "init_worker",
    "inspect_lap",
    "load_kernel",
    "outcome_of",
    "run_session_job",
    "start_parent_watchdog",
    "stream_to_viewer",
    "warm_up",
    "watch_me",
    "write_session_files",
]

#: Errors that mean "this input cannot be run", not "the service is broken".
EXPECTED_ERRORS: tuple[type[Exception], ...] = (
    CoreError, SessionsError, UnknownScenarioError, ValueError, OSError,
)
#: Niceness added to simulation workers (the API process keeps its priority).
WORKER_NICE = 10
_initialised = False


def exit_reason(exitcode: int | None) -> str:
    """How a child process ended, for an error message: ``"killed by SIGKILL"``..."""
    if exitcode is None:
        return "still running"
    if exitcode < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-exitcode).name}"
    return f"exit code {exitcode}"


@dataclass(frozen=True, kw_only=True)
class SessionSpec:
    """What a worker needs to run one session: a scenario or a lap file.

    Attributes
    ----------
    session_id, out_dir : str
        The session and the folder of its files.
    overrides : dict
        Dotted-name parameter overrides in force (stored defaults + the request's).
    scenario : str or None
        A built-in scenario; else ``lap_path`` names the lever file, shown as
        ``lap_source`` (the name it was uploaded with), with ``lap_metadata`` (its
        ``bbw.lap`` record) for the telemetry's provenance.
    viewer_url : str or None
        The viewer's gRPC proxy to stream the run to, if one runs.
    max_lap_s : float
        The longest lap read (the service's ``BBW_MAX_LAP_S``).
    """

    session_id: str
    out_dir: str
    overrides: dict[str, Any]
    scenario: str | None = None
    lap_path: str | None = None
    lap_source: str | None = None
    lap_metadata: dict[str, str] = field(default_factory=dict)
    viewer_url: str | None = None
    max_lap_s: float = MAX_LAP_S

    def lap_provenance(self) -> dict[str, str] | None:
        """The ``bbw.lap`` record of the session's telemetry; None for a scenario."""
        if self.lap_path is None:
            return None
        return lap_record(self.lap_source or Path(self.lap_path).name, self.lap_metadata,
                          salvaged=False)

    def build(self) -> tuple[ChunkedRun, LapPlacement | None]:
        """The run, ready to step (the lap file read and resampled to 200 Hz), and the
        lap placed on its track (its own distance, or the track its metadata names;
        None for a scenario or a lap that cannot be placed)."""
        if self.scenario is not None:
            return ChunkedRun.for_scenario(self.scenario, self.overrides), None
        if self.lap_path is None:
            raise ValueError(f"session {self.session_id} has neither a scenario nor a lap")
        ref = read_lever(self.lap_path, max_lap_s=self.max_lap_s)
        _, p_ref_bar = resample(ref, PRESSURE_RATE_HZ)
        run = ChunkedRun.for_reference(p_ref_bar, source=self.lap_source or ref.source,
                                       overrides=self.overrides)
        return run, place_lap(ref)


@dataclass(frozen=True, kw_only=True)
class LiveSpec(SessionSpec):
    """A live session: chunks of ``chunk_ticks`` pressure-loop ticks at ``pace`` times
    wall-clock speed."""

    chunk_ticks: int
    pace: float


@dataclass(frozen=True)
class JobFailure:
    """A session that could not run: the one-line reason."""

    error: str


@dataclass(frozen=True)
class LapRejected:
    """An uploaded file that is not a usable lever reference, and why."""

    error: str
    truncated: bool


@dataclass(frozen=True)
class TableImport:
    """An upload to read as a logger's channel table and store converted.

    Attributes
    ----------
    channels, units : dict of str to str
        The channel map and the unit overrides
        (:func:`bbw.sessions.io.channel_table.parse_channel_map`, ``parse_unit_map``).
    converted_path : str
        Where to write the lap as a lever MCAP in bbw's units (its measured channels,
        distance and metadata rows with it).
    """

    channels: dict[str, str]
    units: dict[str, str]
    converted_path: str


def init_worker() -> None:
    """Pool initializer: lower the priority, watch the server (idempotent)."""
    global _initialised
    if _initialised:
        return
    _initialised = True
    with contextlib.suppress(OSError):  # not permitted on some systems
        os.nice(WORKER_NICE)
    start_parent_watchdog()


#: Process name (``comm``, as ``ps`` and ``top`` show it) of the lap-check worker, which
#: tells it from the session workers that share its forkserver.
LAP_WORKER_NAME = "bbw-lap-check"
#: ``prctl`` option that sets the calling thread's name (Linux).
_PR_SET_NAME = 15


def init_lap_worker() -> None:
    """Pool initializer of the lap-check pool: :func:`init_worker`, and the process named
    :data:`LAP_WORKER_NAME` (Linux; elsewhere it keeps its name)."""
    init_worker()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).prctl(_PR_SET_NAME, LAP_WORKER_NAME.encode(), 0, 0, 0)


def load_kernel() -> None:
    """Load the simulation kernel (numba's cache) in this process: one pressure-loop tick.

    A process forked afterwards has it loaded; otherwise each process spends ~0.5 s of
    CPU on it at its first tick. A failure costs only that time, so it is logged, never
    raised (this runs in the forkserver, which an exception would bring down).
    """
    from bbw.sessions.runner import ChunkedRun

    try:
        ChunkedRun.for_scenario("step").step(1)
    except Exception:  # see above: never raised
        logging.getLogger("bbw.worker").warning("the kernel could not be preloaded",
                                                exc_info=True)


def warm_up() -> int:
    """A no-op job that makes the pool start its processes; returns the pid."""
    init_worker()
    return os.getpid()


def batch_task(job: LapJob) -> LapOutcome:
    """:func:`bbw.sessions.batch.run_job` in a niced, parent-watching process."""
    init_worker()
    return run_job(job)


def write_session_files(
    result: SessionResult, out_dir: Path, *, session_id: str, version: str | None = None,
    lap: dict[str, str] | None = None,
) -> None:
    """``telemetry.mcap``, ``telemetry.csv`` and ``recording.rrd`` of a finished run
    (``lap``: the provenance record of a replayed lap, :meth:`SessionSpec.lap_provenance`)."""
    from bbw.sessions.io.rerun_output import write_rrd
    from bbw.sessions.io.telemetry_mcap import telemetry_csv, write_telemetry_mcap

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    changes = result.parameter_changes

    def mcap(path: Path) -> None:
        write_telemetry_mcap(
            path, result.telemetry, result.events, scenario=result.scenario,
            params=flatten(result.params), version=version or package_version(),
            parameter_changes=changes, lap=lap,
        )

    def csv(path: Path) -> None:
        path.write_text(telemetry_csv(result.telemetry))

    def rrd(path: Path) -> None:
        write_rrd(path, result.telemetry, result.events, session_id=session_id,
                  parameter_changes=changes)

    write_atomically(out_dir / SessionFile.TELEMETRY_MCAP, mcap)
    write_atomically(out_dir / SessionFile.TELEMETRY_CSV, csv)
    write_atomically(out_dir / SessionFile.RECORDING_RRD, rrd)


def stream_to_viewer(result: SessionResult, *, session_id: str, url: str) -> ViewerReport:
    """Send a whole run to the viewer's gRPC proxy."""
    from bbw.sessions.io.rerun_output import LiveRecording

    try:
        live = LiveRecording(session_id=session_id, url=url, flush_timeout_s=5.0)
        try:
            live.send_chunk(result.telemetry)
            live.send_events(result.events, parameter_changes=result.parameter_changes)
        finally:
            live.close()
    except (RuntimeError, ValueError, OSError) as exc:
        return ViewerReport(streamed=False, error=one_line(exc))
    return ViewerReport(streamed=True, error=None)


def outcome_of(
    result: SessionResult, *, viewer: ViewerReport | None = None, stopped: bool = False,
    placement: LapPlacement | None = None,
) -> SessionOutcome:
    """What the parent stores of a finished run (strict JSON: NaN -> None), its events
    with ``distance_m`` and ``corner`` at their start from ``placement`` (None for both
    without one: :func:`bbw.sessions.corners.annotate_events`)."""
    document = result.as_json()
    events: list[dict[str, Any]] = [dict(e) for e in document["events"]]
    annotate_events(events, placement)
    return SessionOutcome(
        kpis=json_safe(document["kpis"]), events=json_safe(events),
        parameter_changes=json_safe(document["parameter_changes"]),
        duration_s=float(len(result.telemetry) / PRESSURE_RATE_HZ), viewer=viewer,
        stopped=stopped,
    )


def run_session_job(spec: SessionSpec) -> SessionOutcome | JobFailure:
    """Run one whole session, write its files and, with ``spec.viewer_url``, stream it."""
    init_worker()
    try:
        run, placement = spec.build()
        run.step(len(run.inputs))
        result = run.finish()
        write_session_files(result, Path(spec.out_dir), session_id=spec.session_id,
                            lap=spec.lap_provenance())
    except EXPECTED_ERRORS as exc:
        return JobFailure(one_line(exc))
    viewer = None
    if spec.viewer_url:
        viewer = stream_to_viewer(result, session_id=spec.session_id, url=spec.viewer_url)
    return outcome_of(result, viewer=viewer, placement=placement)


def inspect_lap(
    path: str, max_lap_s: float = MAX_LAP_S, table: TableImport | None = None
) -> LapInfo | LapRejected:
    """Read and validate an uploaded lever reference (at most ``max_lap_s`` long); with
    ``table``, read it as a channel table and write it converted."""
    init_worker()
    try:
        if table is None:
            ref = read_lever(path, max_lap_s=max_lap_s)
        else:
            ref = read_lever(path, max_lap_s=max_lap_s, channels=table.channels,
                             units=table.units)
            write_lever_mcap(table.converted_path, ref.t_s, ref.p_ref_bar,
                             metadata=ref.metadata, measured=ref.measured,
                             distance_m=ref.distance_m)
    except TruncatedFileError as exc:
        return LapRejected(exc.reason, truncated=True)
    except SessionsError as exc:
        return LapRejected(getattr(exc, "reason", one_line(exc)), truncated=False)
    with open(path if table is None else table.converted_path, "rb") as file:
        is_mcap = file.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    return LapInfo(
        format="mcap" if is_mcap else "csv", samples=len(ref), duration_s=ref.duration_s,
        rate_hz=ref.rate_hz, metadata=dict(ref.metadata), has_measured=ref.measured is not None,
    )
