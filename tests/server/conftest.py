"""Fixtures of the service tests: a real uvicorn server in a subprocess, real laps.

Every server runs as ``python -m uvicorn --factory bbw.server.app:create_app`` (or
``python -m bbw.server.serve_cli``) on a free port with its own temporary data directory and
is reached over HTTP with httpx (:mod:`server_harness`). The viewer is off unless a test
turns it on.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from server_harness import (
    CHROMIUM,
    CHROMIUM_ARGS,
    PYTHON,
    WINDOW_S,
    ServerProcess,
    free_port,
    server_env,
)

from bbw.sessions.circuit import load_track
from bbw.sessions.io.lever import write_lever_csv, write_lever_mcap
from bbw.sessions.lapgen import generate_stint, riders


@pytest.fixture(scope="session")
def make_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Callable[..., ServerProcess]]:
    """``make_server(data_dir=None, cli=False, wrap=(), **settings)``: a started server
    (``wrap``: a command the server's command line is handed to, e.g. ``unshare ...``)."""
    servers: list[ServerProcess] = []

    def make(data_dir: Path | None = None, *, cli: bool = False, start: bool = True,
             cli_args: tuple[str, ...] = (), wrap: tuple[str, ...] = (),
             **settings: Any) -> ServerProcess:
        data_dir = data_dir or tmp_path_factory.mktemp("data")
        port = free_port()
        if cli:
            argv = [PYTHON, "-m", "bbw.server.serve_cli", "--port", str(port), "--data-dir",
                    str(data_dir), "--log-level", "warning"]
            if not settings.get("viewer", False):
                argv.append("--no-viewer")
            argv += list(cli_args)
        else:
            argv = [PYTHON, "-m", "uvicorn", "bbw.server.app:create_app", "--factory", "--host",
                    "127.0.0.1", "--port", str(port), "--log-level", "warning"]
        server = ServerProcess(
            data_dir=data_dir, port=port, env=server_env(data_dir, **settings),
            argv=[*wrap, *argv],
            log_path=data_dir.parent / f"{data_dir.name}-server-{port}.log",
            token=settings.get("api_token"),
        )
        servers.append(server)
        return server.start() if start else server

    yield make
    for server in servers:
        if server.proc is not None:
            server.stop(timeout_s=30)


@pytest.fixture(scope="session")
def server(make_server: Callable[..., ServerProcess]) -> ServerProcess:
    """The shared server of the API tests: 1 MiB upload limit, viewer off."""
    return make_server(max_upload_mb=1)


@pytest.fixture(scope="session")
def client(server: ServerProcess) -> Iterator[httpx.Client]:
    with server.client() as c:
        yield c


# --------------------------------------------------------------------------- laps


def _window(t_s: np.ndarray, p_ref_bar: np.ndarray, t0_s: float) -> tuple[np.ndarray, ...]:
    keep = (t_s >= t0_s) & (t_s < t0_s + WINDOW_S)
    return t_s[keep] - t_s[keep][0], p_ref_bar[keep]


@pytest.fixture(scope="session")
def lap_files(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Five generated laps cut to 10 s windows that hold braking, as lever MCAP files."""
    folder = tmp_path_factory.mktemp("laps")
    traces = generate_stint(load_track("valle"), laps=5, rider=riders()[0], seed=11)
    paths = []
    for trace in traces:
        t0_s = max(trace.braking_events[0].t_start_s - 1.0, 0.0)
        t_s, p_ref_bar = _window(trace.t_s, trace.p_ref_bar, t0_s)
        path = folder / f"valle_lap{trace.lap_index}.mcap"
        write_lever_mcap(path, t_s, p_ref_bar, metadata=trace.metadata())
        paths.append(path)
    csv = folder / "valle_lap0.csv"
    t_s, p_ref_bar = _window(traces[0].t_s, traces[0].p_ref_bar,
                             max(traces[0].braking_events[0].t_start_s - 1.0, 0.0))
    write_lever_csv(csv, t_s, p_ref_bar)
    paths.append(csv)
    return paths


@pytest.fixture(scope="session")
def full_lap_files(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Five whole generated laps (~100 s each) for batches that take a few seconds."""
    folder = tmp_path_factory.mktemp("full_laps")
    traces = generate_stint(load_track("valle"), laps=5, rider=riders()[1], seed=5)
    paths = []
    for trace in traces:
        path = folder / f"full_lap{trace.lap_index}.mcap"
        write_lever_mcap(path, trace.t_s, trace.p_ref_bar, metadata=trace.metadata())
        paths.append(path)
    return paths




@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Headless Debian chromium through playwright (``.ci/install-browser.sh``), one per
    test module: the browser tests of the dashboard, the replay overlay and compare."""
    from playwright.sync_api import sync_playwright

    assert Path(CHROMIUM).exists(), f"{CHROMIUM} is missing: run .ci/install-browser.sh"
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()
