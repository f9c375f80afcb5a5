"""Tests of :mod:`bbw.sessions.io.rerun_output` against the real rerun SDK and CLI (no mocks).

Files are read back with :class:`rerun.chunk.RrdReader` (rerun-sdk 0.41 has no
``rerun.dataframe``). Rerun stores ``Scalars`` as float64, so values come back bit for
bit; ``sim_time`` is stored as integer nanoseconds, so times are compared to 1 ns.
"""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import time
import urllib.request
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

import bbw.sessions.io.rerun_output as ro
from bbw.core.supervisor import FAULT_MAP, FAULT_PRESSURE
from bbw.core.telemetry import (
    COLUMN_INDEX,
    COLUMNS,
    ZONE_DEAD,
    ZONE_OPERATIVE,
    BrakingEvent,
    Telemetry,
)
from bbw.sessions.io import rerun_layout
from bbw.sessions.io.rerun_output import LiveRecording, build_blueprint, write_rrd
from bbw.sessions.io.rerun_viewer import grpc_url, spawn_viewer_command, web_viewer_url

RERUN = Path(sys.executable).with_name("rerun")

SERIES_ENTITIES = {
    "/pressure/reference",
    "/pressure/measured",
    "/position/reference",
    "/position/measured",
    "/current/reference",
    "/current/measured",
    "/estimates/a",
    "/estimates/b",
    "/zone",
}
TRUE_ENTITIES = {"/estimates/a_true", "/estimates/b_true"}


# --------------------------------------------------------------------------- helpers


def make_telemetry(n: int = 2000, *, t0_s: float = 0.0, with_truth: bool = True) -> Telemetry:
    """A 200 Hz run with known signals: p = 6 + 5 sin(2π·0.5 t) bar, and so on."""
    t = t0_s + np.arange(n) / 200.0
    data = np.zeros((n, len(COLUMNS)))
    col = COLUMN_INDEX
    data[:, col["t_s"]] = t
    data[:, col["p_ref_bar"]] = 6.0 + 5.0 * np.sin(2 * np.pi * 0.5 * t)
    data[:, col["p_bar"]] = 6.0 + 5.0 * np.sin(2 * np.pi * 0.5 * (t - 0.008))
    data[:, col["x_ref_mm"]] = 2.0 + np.cos(t)
    data[:, col["x_mm"]] = 2.0 + np.cos(t - 0.01)
    data[:, col["i_ref_a"]] = 3.0 * np.sin(3 * t)
    data[:, col["i_a"]] = 3.0 * np.sin(3 * t - 0.02)
    data[:, col["zone"]] = np.where(data[:, col["p_ref_bar"]] > 2.0, ZONE_OPERATIVE, ZONE_DEAD)
    data[:, col["a_hat_bar_per_mm2"]] = 2.0 + 0.1 * np.exp(-t)
    data[:, col["b_hat_bar_per_mm"]] = 2.0 - 0.1 * np.exp(-t)
    data[:, col["a_hat_bar_per_mm2"]][:10] = np.nan  # estimator not started yet
    truth = 2.0 if with_truth else np.nan
    data[:, col["a_true_bar_per_mm2"]] = truth
    data[:, col["b_true_bar_per_mm"]] = truth
    data[:, col["event"]] = -1
    return Telemetry(data)


EVENTS = [
    BrakingEvent(0, 0.5, 2.5, 11.0, 0.12, 23.5, 1.5, 8.4),
    BrakingEvent(1, 4.5, 6.5, 11.0, 0.10, float("nan"), 0.0, 8.1),
]
CHANGES = [{"t_s": 3.0, "name": "rls.forgetting", "old": 0.99, "new": 0.995}]


def read_store(path: Path) -> dict[str, list[pa.RecordBatch]]:
    """Entity path -> record batches of its chunks, of the recording store of ``path``."""
    with warnings.catch_warnings():
        # A stream saved by `rerun --save` has no footer; the reader warns and scans.
        warnings.simplefilter("ignore")
        stream = RrdReader(path).stream()
    out: dict[str, list[pa.RecordBatch]] = {}
    for chunk in stream:
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def column(batches: list[pa.RecordBatch], name: str) -> list:
    """One column over every non-static chunk, flattened, sorted by time if it has one."""
    rows = []
    for batch in batches:
        if name not in batch.schema.names:
            continue
        values = batch.column(name).to_pylist()
        times = batch.column("sim_time").to_pylist() if "sim_time" in batch.schema.names else None
        rows.extend(zip(times or [None] * len(values), values, strict=True))
    if rows and rows[0][0] is not None:
        rows.sort(key=lambda row: row[0])
    return [value for _, value in rows]


def scalars(batches: list[pa.RecordBatch], timeline: str = "sim_time") -> tuple[np.ndarray, ...]:
    """(time in s, values) of a Scalars entity on ``timeline``, sorted by time."""
    t_ns, values = [], []
    for batch in batches:
        if "Scalars:scalars" not in batch.schema.names or timeline not in batch.schema.names:
            continue
        t_ns.append(batch.column(timeline).cast(pa.int64()).to_numpy())
        values.append(np.array([v[0] for v in batch.column("Scalars:scalars").to_pylist()]))
    t = np.concatenate(t_ns)
    order = np.argsort(t, kind="stable")
    return t[order], np.concatenate(values)[order]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, proc: subprocess.Popen, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"{proc.args} exited with {proc.returncode}")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.2):
            return
        time.sleep(0.1)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout_s} s")


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="session", autouse=True)
def _rerun_analytics_off() -> None:
    """Keep the CLI from announcing analytics (no environment variable turns it off)."""
    subprocess.run([str(RERUN), "analytics", "disable"], check=True, capture_output=True)


@pytest.fixture(scope="module")
def rrd_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Telemetry]:
    path = tmp_path_factory.mktemp("rrd") / "session.rrd"
    telemetry = make_telemetry()
    write_rrd(path, telemetry, EVENTS, session_id="sess-42", lap=3, parameter_changes=CHANGES)
    return path, telemetry


@pytest.fixture(scope="module")
def store(rrd_file: tuple[Path, Telemetry]) -> dict[str, list[pa.RecordBatch]]:
    return read_store(rrd_file[0])


@pytest.fixture()
def viewer() -> Iterator[tuple[int, int]]:
    """A headless viewer server (gRPC proxy + web viewer) as `bbw serve` starts it."""
    grpc_port, web_port = free_port(), free_port()
    argv = spawn_viewer_command(grpc_port=grpc_port, web_port=web_port)
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for_port(grpc_port, proc)
        wait_for_port(web_port, proc)
        yield grpc_port, web_port
    finally:
        stop(proc)


def pull_from_proxy(grpc_port: int, path: Path, entity: str, n_rows: int) -> dict:
    """Read back what the proxy buffered: `rerun --save` as a late-arriving client."""
    argv = [
        spawn_viewer_command(grpc_port=1, web_port=2)[0],
        "--bind",
        "127.0.0.1",
        "--port",
        str(free_port()),
        "--save",
        str(path),
        grpc_url(grpc_port),
    ]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            time.sleep(0.3)
            with contextlib.suppress(Exception):  # the file is still being written
                got = read_store(path)
                if (
                    entity in got
                    and sum(b.num_rows for b in got[entity] if "Scalars:scalars" in b.schema.names)
                    >= n_rows
                ):
                    return got
        raise TimeoutError(f"{entity} did not reach {n_rows} rows in {path}")
    finally:
        stop(proc)


# --------------------------------------------------------------------------- rrd files


def test_rrd_verifies_with_the_cli(rrd_file: tuple[Path, Telemetry]) -> None:
    result = subprocess.run(
        [str(RERUN), "rrd", "verify", str(rrd_file[0])], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr


def test_recording_has_the_application_and_session_ids(rrd_file: tuple[Path, Telemetry]) -> None:
    recordings = RrdReader(rrd_file[0]).recordings()
    assert [(r.application_id, r.recording_id) for r in recordings] == [("bbw", "sess-42")]


def test_entities_of_the_contract_exist(store: dict[str, list[pa.RecordBatch]]) -> None:
    expected = SERIES_ENTITIES | TRUE_ENTITIES | {"/events", "/events/kpis"}
    assert expected <= set(store)


def test_pressure_measured_round_trips_exactly(
    rrd_file: tuple[Path, Telemetry], store: dict[str, list[pa.RecordBatch]]
) -> None:
    telemetry = rrd_file[1]
    t_ns, values = scalars(store["/pressure/measured"])
    # float64 end to end: no rounding at all.
    np.testing.assert_array_equal(values, telemetry["p_bar"])
    # sim_time is integer nanoseconds.
    np.testing.assert_allclose(t_ns, telemetry["t_s"] * 1e9, rtol=0, atol=1.0)


def test_every_series_carries_its_column(
    rrd_file: tuple[Path, Telemetry], store: dict[str, list[pa.RecordBatch]]
) -> None:
    telemetry = rrd_file[1]
    for entity, (name, *_) in rerun_layout.SERIES.items():
        _, values = scalars(store[entity])
        expected = telemetry[name][np.isfinite(telemetry[name])]
        np.testing.assert_array_equal(values, expected, err_msg=entity)
    _, zone = scalars(store["/zone"])
    np.testing.assert_array_equal(zone, telemetry["zone"])


def test_nan_samples_are_left_out(
    rrd_file: tuple[Path, Telemetry], store: dict[str, list[pa.RecordBatch]]
) -> None:
    t_ns, values = scalars(store["/estimates/a"])
    assert len(values) == len(rrd_file[1]) - 10
    assert np.isfinite(values).all()
    assert t_ns[0] == pytest.approx(10 / 200 * 1e9, abs=1.0)


def test_all_nan_truth_is_not_sent(tmp_path: Path) -> None:
    path = tmp_path / "real.rrd"
    write_rrd(path, make_telemetry(400, with_truth=False), [], session_id="real")
    got = read_store(path)
    assert set(got) >= SERIES_ENTITIES
    assert not any(
        "Scalars:scalars" in b.schema.names for e in TRUE_ENTITIES for b in got.get(e, [])
    )


def test_series_styling_is_static_with_units(store: dict[str, list[pa.RecordBatch]]) -> None:
    names = column(store["/pressure/measured"], "SeriesLines:names")
    assert names == [["p [bar]"]]
    static = [b for b in store["/pressure/measured"] if "SeriesLines:names" in b.schema.names]
    assert all("sim_time" not in b.schema.names for b in static)
    assert "dead_zone" in column(store["/zone"], "SeriesLines:names")[0][0]


def test_events_and_parameter_changes_are_text_logs(store: dict[str, list[pa.RecordBatch]]) -> None:
    batches = store["/events"]
    texts = [t[0] for t in column(batches, "TextLog:text")]
    times = sorted(t for b in batches for t in b.column("sim_time").to_pylist())
    assert [t.total_seconds() for t in times] == [0.5, 3.0, 4.5]
    assert texts[0].startswith("braking event 0:") and "23.5 ms" in texts[0]
    assert texts[1] == "parameter rls.forgetting: 0.99 -> 0.995"
    assert texts[2].startswith("braking event 1:") and "crossing n/a ms" in texts[2]


def test_kpi_table_is_a_markdown_document(store: dict[str, list[pa.RecordBatch]]) -> None:
    (text,) = column(store["/events/kpis"], "TextDocument:text")[0]
    (media,) = column(store["/events/kpis"], "TextDocument:media_type")[0]
    assert media == "text/markdown"
    lines = [line for line in text.splitlines() if line.startswith("|")]
    assert len(lines) == 2 + len(EVENTS)  # header, alignment row, one row per event
    assert lines[2].startswith("| 0 | 0.500 | 2.500 | 11.00 |")


def test_lap_series_start_at_zero_on_lap_time(tmp_path: Path) -> None:
    path = tmp_path / "lap.rrd"
    telemetry = make_telemetry(600, t0_s=90.0)
    write_rrd(path, telemetry, [], session_id="stint", lap=7)
    got = read_store(path)
    for entity in rerun_layout.LAP_SERIES:
        assert f"/laps/7{entity}" in got
    t_ns, values = scalars(got["/laps/7/pressure/measured"], timeline="lap_time")
    np.testing.assert_array_equal(values, telemetry["p_bar"])
    np.testing.assert_allclose(t_ns, (telemetry["t_s"] - 90.0) * 1e9, rtol=0, atol=1.0)
    assert not any("sim_time" in b.schema.names for b in got["/laps/7/pressure/measured"])


def blueprint_views(path: Path) -> dict[str, str]:
    """Display name -> view class of the blueprint store embedded in ``path``."""
    reader = RrdReader(path)
    (entry,) = reader.blueprints()
    assert entry.application_id == "bbw"
    views = {}
    for chunk in reader.store(store=entry).stream():
        batch = chunk.to_record_batch()
        if "ViewBlueprint:display_name" in batch.schema.names:
            name = batch.column("ViewBlueprint:display_name").to_pylist()[0][0]
            views[name] = batch.column("ViewBlueprint:class_identifier").to_pylist()[0][0]
    return views


def test_blueprint_is_embedded(rrd_file: tuple[Path, Telemetry]) -> None:
    views = blueprint_views(rrd_file[0])
    time_series = {name for name, kind in views.items() if kind == "TimeSeries"}
    assert {
        "pressure [bar]",
        "position [mm]",
        "current [A]",
        "estimate a [bar/mm²]",
        "estimate b [bar/mm]",
        "FSM zone",
        "brake pressure [bar] by lap_time",
        "lever request p_ref [bar] by lap_time",
        "position [mm] by lap_time",
    } == time_series
    assert views["events"] == "TextLog"
    assert views["braking-event KPIs"] == "TextDocument"


def test_rrd_print_lists_a_blueprint_store(rrd_file: tuple[Path, Telemetry]) -> None:
    out = subprocess.run(
        [str(RERUN), "rrd", "print", str(rrd_file[0])], capture_output=True, text=True, check=True
    ).stdout
    assert "Blueprint," in out and '"bbw"' in out


def test_build_blueprint_without_laps_has_six_time_series_views() -> None:
    blueprint = build_blueprint()
    assert isinstance(blueprint, rrb.Blueprint)
    views = []

    def walk(part: object) -> None:
        if isinstance(part, rrb.View):
            views.append(part)
        for child in getattr(part, "contents", None) or []:
            walk(child)

    walk(blueprint.root_container)
    assert sum(isinstance(v, rrb.TimeSeriesView) for v in views) == 6


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"lap": -1}, "lap=-1"),
        ({"parameter_changes": [{"t_s": 1.0, "name": "x"}]}, "lacks the keys"),
        ({"session_id": ""}, "session_id"),
        (
            {"parameter_changes": [{"t_s": float("nan"), "name": "x", "old": 1, "new": 2}]},
            "t_s=nan",
        ),
    ],
)
def test_bad_inputs_are_named(tmp_path: Path, kwargs: dict, match: str) -> None:
    args = {"session_id": "s", **kwargs}
    with pytest.raises(ValueError, match=match):
        write_rrd(tmp_path / "bad.rrd", make_telemetry(10), [], **args)
    assert not (tmp_path / "bad.rrd").exists()  # rejected before the file is created


# --------------------------------------------------------------------------- viewer


def test_spawn_viewer_command_flags() -> None:
    argv = spawn_viewer_command(grpc_port=9876, web_port=9090)
    assert Path(argv[0]).name == "rerun"
    assert argv[1:] == [
        "--serve-web",
        "--bind",
        "127.0.0.1",
        "--port",
        "9876",
        "--web-viewer-port",
        "9090",
        "--server-memory-limit",
        "500MiB",
    ]
    # The binary itself, so that terminating it stops the server (the venv's
    # bin/rerun is a Python wrapper that would leave the binary orphaned).
    if sys.platform == "linux":
        with open(argv[0], "rb") as binary:
            assert binary.read(4) == b"\x7fELF"


def test_spawn_viewer_command_checks_ports() -> None:
    with pytest.raises(ValueError, match="grpc_port=0"):
        spawn_viewer_command(grpc_port=0, web_port=9090)
    with pytest.raises(ValueError, match="must differ"):
        spawn_viewer_command(grpc_port=9090, web_port=9090)


def test_web_viewer_url() -> None:
    assert (
        web_viewer_url(9090, 9876)
        == "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy"
    )
    assert grpc_url(9876) == "rerun+http://127.0.0.1:9876/proxy"


def test_viewer_serves_the_web_page(viewer: tuple[int, int]) -> None:
    grpc_port, web_port = viewer
    with urllib.request.urlopen(web_viewer_url(web_port, grpc_port), timeout=10) as response:
        assert response.status == 200


def test_live_recording_streams_to_a_viewer(viewer: tuple[int, int], tmp_path: Path) -> None:
    grpc_port, _ = viewer
    telemetry = make_telemetry(400)
    first, second = Telemetry(telemetry.data[:200]), Telemetry(telemetry.data[200:])
    with LiveRecording(session_id="live-1", url=grpc_url(grpc_port)) as live:
        live.send_chunk(first)
        live.mark(1.0, "lever pulled")
        live.send_chunk(second)
        live.send_events(EVENTS)
    with pytest.raises(RuntimeError, match="closed"):
        live.send_chunk(first)

    got = pull_from_proxy(grpc_port, tmp_path / "pulled.rrd", "/pressure/measured", 400)
    _, values = scalars(got["/pressure/measured"])
    np.testing.assert_array_equal(values, telemetry["p_bar"])
    assert "lever pulled" in [t[0] for t in column(got["/events"], "TextLog:text")]


def test_live_recording_also_writes_an_rrd(viewer: tuple[int, int], tmp_path: Path) -> None:
    grpc_port, _ = viewer
    path = tmp_path / "live.rrd"
    telemetry = make_telemetry(400)
    live = LiveRecording(session_id="live-2", url=grpc_url(grpc_port), rrd_path=path)
    live.send_chunk(Telemetry(telemetry.data[:150]))
    live.send_chunk(Telemetry(telemetry.data[150:]))
    live.close()
    live.close()  # idempotent

    verify = subprocess.run(
        [str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True
    )
    assert verify.returncode == 0, verify.stderr
    _, values = scalars(read_store(path)["/pressure/measured"])
    np.testing.assert_array_equal(values, telemetry["p_bar"])
    assert "pressure [bar]" in blueprint_views(path)


def _with_faults(telemetry: Telemetry) -> Telemetry:
    """``telemetry`` with a pressure fault over ticks 100-179 and a map change from
    tick 350 to the end (still active then)."""
    data = telemetry.data.copy()
    data[100:180, COLUMN_INDEX["fault"]] = FAULT_PRESSURE
    data[350:, COLUMN_INDEX["fault"]] = FAULT_MAP
    return Telemetry(data)


def _event_log(path: Path) -> list[tuple[float, str, str]]:
    batches = read_store(path)["/events"]
    rows = [
        (t.total_seconds(), text[0], level[0])
        for b in batches
        for t, text, level in zip(
            b.column("sim_time").to_pylist(),
            b.column("TextLog:text").to_pylist(),
            b.column("TextLog:level").to_pylist(),
            strict=True,
        )
    ]
    return sorted(rows)


def test_live_recording_logs_the_faults_as_a_whole_run_does(
    viewer: tuple[int, int], tmp_path: Path
) -> None:
    """Live sessions and ``bbw run --connect`` show the supervisor's faults as the
    ``.rrd`` of a whole run does, even with chunks cutting a fault interval."""
    grpc_port, _ = viewer
    telemetry = _with_faults(make_telemetry(400))
    write_rrd(tmp_path / "whole.rrd", telemetry, EVENTS, session_id="whole",
              parameter_changes=CHANGES)
    live = LiveRecording(session_id="live-3", url=grpc_url(grpc_port), rrd_path=tmp_path / "l.rrd")
    for lo, hi in ((0, 150), (150, 151), (151, 400)):
        live.send_chunk(Telemetry(telemetry.data[lo:hi]))
    live.send_events(EVENTS, parameter_changes=CHANGES)
    live.close()

    whole, streamed = _event_log(tmp_path / "whole.rrd"), _event_log(tmp_path / "l.rrd")
    assert streamed == whole
    errors = [text for _, text, level in whole if level == "ERROR"]
    assert errors == [
        "fault pressure_sensor reported at 0.500 s, until 0.900 s",
        "fault map_change reported at 1.750 s, still active at the end",
    ]


@pytest.mark.slow
def test_live_recording_to_nowhere_fails_at_close() -> None:
    """About 10 s: the SDK waits ~5 s to connect and ~5 s more at shutdown."""
    live = LiveRecording(session_id="lost", url=grpc_url(free_port()), flush_timeout_s=0.5)
    live.send_chunk(make_telemetry(20))
    with pytest.raises(RuntimeError):
        live.close()


def test_exported_members() -> None:
    for name in ro.__all__:
        assert hasattr(ro, name), name
    assert {"LiveRecording", "build_blueprint", "log_run", "write_rrd"} <= set(ro.__all__)
    assert callable(rr.send_columns)  # the columnar API this module is built on
