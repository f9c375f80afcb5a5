"""`bbw run --rrd --mcap` and `bbw replay --rrd`: the recording reads back with Rerun's
own reader and agrees with the MCAP of the same run."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from bbw.sessions.circuit import load_track
from bbw.sessions.cli.main import main
from bbw.sessions.io.lever import write_lever_mcap
from bbw.sessions.io.rerun_viewer import rerun_executable
from bbw.sessions.io.telemetry_mcap import read_telemetry_mcap
from bbw.sessions.lapgen import generate_stint, riders
from tests.sessions.test_rerun_output import read_store, scalars

CONTRACT_ENTITIES = {
    "/pressure/reference", "/pressure/measured", "/position/reference", "/position/measured",
    "/current/reference", "/current/measured", "/estimates/a", "/estimates/b",
    "/estimates/a_true", "/estimates/b_true", "/zone", "/events",
}


def _verify(path: Path) -> None:
    proc = subprocess.run(
        [rerun_executable(), "rrd", "verify", str(path)], capture_output=True, text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def sharp_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("sharp")
    rrd, mcap = d / "sharp.rrd", d / "sharp.mcap"
    assert main(["run", "sharp-braking", "--rrd", str(rrd), "--mcap", str(mcap)]) == 0
    return rrd, mcap


def test_run_recording_verifies_and_has_the_contract_entities(sharp_run) -> None:
    rrd, _ = sharp_run
    _verify(rrd)
    assert set(read_store(rrd)) >= CONTRACT_ENTITIES


def test_run_recording_embeds_a_blueprint(sharp_run) -> None:
    rrd, _ = sharp_run
    out = subprocess.run(
        [rerun_executable(), "rrd", "print", str(rrd)], capture_output=True, text=True,
        check=True, timeout=120,
    ).stdout
    assert "Blueprint," in out and '"bbw"' in out


@pytest.mark.parametrize(
    ("entity", "column"),
    [("/pressure/measured", "p_bar"), ("/pressure/reference", "p_ref_bar"),
     ("/position/measured", "x_mm"), ("/current/reference", "i_ref_a")],
)
def test_run_recording_values_equal_the_mcap(sharp_run, entity: str, column: str) -> None:
    rrd, mcap = sharp_run
    t_ns, values = scalars(read_store(rrd)[entity])
    file = read_telemetry_mcap(mcap)
    # both come from one run; the MCAP keeps 12 significant digits
    np.testing.assert_allclose(t_ns * 1e-9, file.columns["t_s"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(values, file.columns[column], rtol=1e-11, atol=1e-12)


def test_replay_recording_overlays_laps_on_lap_time(tmp_path: Path) -> None:
    traces = generate_stint(load_track("porto"), laps=2, rider=riders()[1], seed=3)
    for trace in traces:
        keep = trace.t_s < 12.0
        write_lever_mcap(tmp_path / f"lap{trace.lap_index}.mcap", trace.t_s[keep],
                         trace.p_ref_bar[keep])
    rrd = tmp_path / "laps.rrd"
    assert main(["replay", str(tmp_path), "--rrd", str(rrd), "--workers", "1"]) == 0
    _verify(rrd)
    store = read_store(rrd)
    for lap in (0, 1):
        t_ns, p = scalars(store[f"/laps/{lap}/pressure/measured"], timeline="lap_time")
        assert t_ns[0] == 0 and len(p) == pytest.approx(12.0 * 200, abs=2)
        assert np.all(np.isfinite(p))
