"""What runs in the worker processes: whole sessions, lap checks, files written atomically.

Everything here is a plain function of picklable arguments returning JSON-ready dicts, so
it can run in a :class:`concurrent.futures.ProcessPoolExecutor`, a live-session process
or on a Dask worker. Expected failures (bad lap file, bad parameter, unwritable file)
come back as ``{"ok": False, "error": "..."}`` rather than as exceptions, whose custom
constructors do not survive pickling.

Worker processes run at a lower scheduling priority than the API (``nice`` +10) so that
a busy pool does not slow the event loop, and exit on their own when the server process
that started them is gone (:func:`start_parent_watchdog`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

from bbw.core.errors import CoreError
from bbw.core.params import flatten
from bbw.core.simulation import PRESSURE_RATE_HZ
from bbw.sessions.batch import LapJob, LapOutcome, run_job
from bbw.sessions.errors import SessionsError, TruncatedFileError
from bbw.sessions.io.atomic import write_atomically
from bbw.sessions.io.json_safe import dumps
from bbw.sessions.io.lever import read_lever, resample
from bbw.sessions.io.mcap_scan import MCAP_MAGIC
from bbw.sessions.runner import SessionResult, run_reference, run_scenario
from bbw.sessions.scenarios import UnknownScenarioError
from bbw.sessions.version import package_version

__all__ = [
    "EXPECTED_ERRORS",
    "WATCH_ENV",
    "WORKER_NICE",
    "batch_task",
    "clean_json",
    "exit_reason",
    "init_worker",
    "inspect_lap",
    "load_kernel",
    "one_line",
    "result_document",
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
#: Environment variable naming the process whose end makes a worker exit.
WATCH_ENV = "_BBW_WATCH_PID"

_initialised = False
_watchdog_started = False


def one_line(exc: BaseException) -> str:
    """The exception's message on one line (its type if it has none)."""
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def exit_reason(exitcode: int | None) -> str:
    """How a child process ended, for an error message: ``"killed by SIGKILL"``..."""
    if exitcode is None:
        return "still running"
    if exitcode < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-exitcode).name}"
    return f"exit code {exitcode}"


def clean_json(document: Any) -> Any:
    """``document`` as strict JSON values (numpy scalars unwrapped, NaN -> None)."""
    return json.loads(dumps(document))


def watch_me() -> None:
    """Make the processes started from now on (through a new forkserver) watch this one.

    Call it before the first child process is started: the forkserver, and every process
    it forks, inherit the environment variable :data:`WATCH_ENV` naming this process.
    """
    os.environ[WATCH_ENV] = str(os.getpid())


def _gone(pid: int) -> bool:
    """True once process ``pid`` has exited (a zombie counts as exited)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # pragma: no cover - someone else's pid: ours is gone
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[-1].split()[0] in ("Z", "X")


def start_parent_watchdog(interval_s: float = 0.5) -> None:
    """Exit this process (``os._exit``) once the process that started the work is gone.

    The watched process is the one named by :data:`WATCH_ENV` (the server, or a batch
    process for its pool), else the parent. Watching the parent alone is not enough
    under the forkserver: the forkserver outlives the server as long as any of its
    children runs, and its children wait for it.
    """
    global _watchdog_started
    if _watchdog_started:
        return
    _watchdog_started = True
    watched = int(os.environ.get(WATCH_ENV) or os.getppid())
    if watched == os.getpid():
        return

    def watch() -> None:
        while True:
            time.sleep(interval_s)
            if _gone(watched):
                os._exit(70)

    threading.Thread(target=watch, name="bbw-parent-watchdog", daemon=True).start()


def init_worker() -> None:
    """Pool initializer: lower the priority, watch the parent (idempotent)."""
    global _initialised
    if _initialised:
        return
    _initialised = True
    with contextlib.suppress(OSError):  # not permitted on some systems
        os.nice(WORKER_NICE)
    start_parent_watchdog()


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
    result: SessionResult, out_dir: Path, *, session_id: str, version: str | None = None
) -> None:
    """``telemetry.mcap``, ``telemetry.csv`` and ``recording.rrd`` of a finished run."""
    from bbw.sessions.io.rerun_output import write_rrd
    from bbw.sessions.io.telemetry_mcap import telemetry_csv, write_telemetry_mcap

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    changes = result.parameter_changes

    def mcap(path: Path) -> None:
        write_telemetry_mcap(
            path, result.telemetry, result.events, scenario=result.scenario,
            params=flatten(result.params), version=version or package_version(),
            parameter_changes=changes,
        )

    def csv(path: Path) -> None:
        path.write_text(telemetry_csv(result.telemetry))

    def rrd(path: Path) -> None:
        write_rrd(path, result.telemetry, result.events, session_id=session_id,
                  parameter_changes=changes)

    write_atomically(out_dir / "telemetry.mcap", mcap)
    write_atomically(out_dir / "telemetry.csv", csv)
    write_atomically(out_dir / "recording.rrd", rrd)


def stream_to_viewer(result: SessionResult, *, session_id: str, url: str) -> dict[str, Any]:
    """Send a whole run to the viewer's gRPC proxy; ``{"streamed", "error"}``."""
    from bbw.sessions.io.rerun_output import LiveRecording

    try:
        live = LiveRecording(session_id=session_id, url=url, flush_timeout_s=5.0)
        try:
            live.send_chunk(result.telemetry)
            live.send_events(result.events, parameter_changes=result.parameter_changes)
        finally:
            live.close()
    except (RuntimeError, ValueError, OSError) as exc:
        return {"streamed": False, "error": one_line(exc)}
    return {"streamed": True, "error": None}


def _run(spec: dict[str, Any]) -> SessionResult:
    overrides = spec.get("overrides") or {}
    if spec.get("scenario"):
        return run_scenario(spec["scenario"], overrides)
    ref = read_lever(spec["lap_path"])
    _, p_ref_bar = resample(ref, PRESSURE_RATE_HZ)
    return run_reference(p_ref_bar, source=spec.get("lap_source") or ref.source,
                         overrides=overrides)


def result_document(result: SessionResult) -> dict[str, Any]:
    """What the parent stores of a finished run: kpis, events, changes, duration."""
    doc = clean_json(result.as_json())
    doc["duration_s"] = float(len(result.telemetry) / PRESSURE_RATE_HZ)
    return doc


def run_session_job(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one whole session and write its files.

    Parameters
    ----------
    spec : dict
        ``session_id``, ``out_dir``, ``overrides`` and either ``scenario`` or
        ``lap_path`` (with ``lap_source``, the name shown); ``viewer_url`` to also
        stream the run to the viewer.

    Returns
    -------
    dict
        ``{"ok": True, "kpis", "events", "parameter_changes", "duration_s", "viewer"}``
        or ``{"ok": False, "error"}``.
    """
    init_worker()
    try:
        result = _run(spec)
        write_session_files(result, Path(spec["out_dir"]), session_id=spec["session_id"])
    except EXPECTED_ERRORS as exc:
        return {"ok": False, "error": one_line(exc)}
    doc = result_document(result)
    doc["ok"] = True
    doc["viewer"] = None
    if spec.get("viewer_url"):
        doc["viewer"] = stream_to_viewer(result, session_id=spec["session_id"],
                                         url=spec["viewer_url"])
    return doc


def inspect_lap(path: str) -> dict[str, Any]:
    """Read and validate an uploaded lever reference.

    Returns
    -------
    dict
        ``{"ok": True, "format", "samples", "duration_s", "rate_hz", "metadata",
        "has_measured"}`` or ``{"ok": False, "error", "truncated"}``.
    """
    init_worker()
    try:
        ref = read_lever(path)
    except TruncatedFileError as exc:
        return {"ok": False, "error": exc.reason, "truncated": True}
    except SessionsError as exc:
        return {"ok": False, "error": getattr(exc, "reason", one_line(exc)), "truncated": False}
    with open(path, "rb") as file:
        is_mcap = file.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    return {
        "ok": True,
        "format": "mcap" if is_mcap else "csv",
        "samples": len(ref),
        "duration_s": ref.duration_s,
        "rate_hz": ref.rate_hz,
        "metadata": dict(ref.metadata),
        "has_measured": ref.measured is not None,
    }
