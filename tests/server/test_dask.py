"""Dask without a shared disk: a real scheduler and two workers that cannot see the test's
folders (each in a mount namespace of its own with a tmpfs over them, ``unshare -rm``),
all on loopback. ``run_batch`` ships each lap's bytes and gets the telemetry back; the
server's ``BBW_DASK_SCHEDULER`` path is the same engine. The KPIs must be those of the
process pool and of a ``LocalCluster`` (the simulation is deterministic)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import distributed
import pytest
from mcap.reader import make_reader
from server_harness import ServerProcess, mcap_topics, upload, wait_batch

from bbw.sessions.batch import LapJob, run_batch

#: long-running: `make test-slow` (and CI) runs it, not the quick `make test`
pytestmark = pytest.mark.slow

_BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _stop(process: subprocess.Popen[bytes]) -> None:
    process.terminate()
    try:
        process.wait(timeout=10)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A scheduler and two workers, each worker with a tmpfs over pytest's whole base
    temporary folder (the laps, the server's data folder, every test's outputs)."""
    if shutil.which("unshare") is None or subprocess.run(
        ["unshare", "-rm", "true"], capture_output=True, check=False
    ).returncode != 0:
        pytest.skip("unshare -rm does not work here: no private mount namespace")
    hidden = tmp_path_factory.getbasetemp()
    address = f"tcp://127.0.0.1:{_free_port()}"
    procs = [subprocess.Popen(
        [str(_BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port",
         address.rsplit(":", 1)[1], "--no-dashboard"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )]
    worker = (f'mount -t tmpfs none "{hidden}" && exec "{_BIN / "dask"}" worker {address}'
              " --nthreads 1 --no-dashboard --no-nanny --memory-limit 0")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    procs += [subprocess.Popen(["unshare", "-rm", "sh", "-c", worker], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
              for _ in range(2)]
    try:
        with distributed.Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=60)
        yield address
    finally:
        for process in reversed(procs):
            _stop(process)


def _messages(path: Path) -> int:
    with open(path, "rb") as stream:
        return sum(1 for _, channel, _ in make_reader(stream, validate_crcs=True)
                   .iter_messages() if channel.topic == "/bbw/telemetry")


def test_blind_workers_give_the_kpis_and_files_of_the_pool_and_a_local_cluster(
    scheduler: str, lap_files: list[Path], tmp_path: Path
) -> None:
    with distributed.Client(scheduler) as client:
        seen = client.run(os.path.exists, str(lap_files[0]))
        assert len(seen) == 2 and not any(seen.values())  # the workers cannot see the laps
    missing = tmp_path / "nowhere.mcap"

    def jobs(tag: str) -> list[LapJob]:
        out = tmp_path / tag
        out.mkdir()
        return [LapJob(str(p), {}, {"plant.x_dz_mm": v}, str(out / f"{p.stem}_{v}.mcap"))
                for p in [*lap_files[:3], missing] for v in ("1.8", "2.4")]

    pool = run_batch(jobs("pool"), workers=2)
    local = run_batch(jobs("local"), dask_local_workers=2)
    blind = run_batch(jobs("blind"), scheduler=scheduler)
    assert [o.ok for o in blind] == [True] * 6 + [False] * 2
    for a, b, c in zip(pool, local, blind, strict=True):
        assert a.path == b.path == c.path and a.error == b.error == c.error
        if a.ok:
            assert a.result_json == b.result_json == c.result_json
            assert c.out_path is not None and c.out_path.startswith(str(tmp_path / "blind"))
            assert _messages(Path(c.out_path)) == _messages(Path(a.out_path)) == 2000
    assert "nowhere.mcap" in blind[-1].error


def test_batch_runs_on_the_dask_scheduler(
    make_server: Callable[..., ServerProcess], scheduler: str, lap_files: list[Path]
) -> None:
    server = make_server(dask_scheduler=scheduler)
    with server.client() as client:
        lap_ids = [upload(client, path).json()["id"] for path in lap_files[:2]]
        batch = client.post("/batches", json={"lap_ids": lap_ids,
                                              "grid": {"estimator.enabled": [True, False]}})
        assert batch.status_code == 202, batch.text
        done = wait_batch(client, batch.json()["id"], timeout_s=120)
        assert done["status"] == "done", done
        assert [r["status"] for r in done["results"]] == ["done"] * 4
        raw = client.get(done["results"][-1]["telemetry_mcap"]).content
        assert len(mcap_topics(raw)["/bbw/telemetry"]) == 2000
