"""Logger channel tables (metadata rows, names, units, `,` `;` or tab, decimal comma)
read as lever references, and replayed like the same lap in bbw's own CSV."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bbw.sessions.batch import LapJob, run_job
from bbw.sessions.errors import LeverFileError
from bbw.sessions.io.channel_table import UNITS, parse_channel_map
from bbw.sessions.io.lever import read_lever, write_lever_csv
from bbw.sessions.lapgen import generate_lap, riders

PSI_PER_BAR = 1.0 / UNITS["p_ref_bar"]["psi"]


@pytest.fixture(scope="module")
def lap() -> tuple[np.ndarray, np.ndarray]:
    """The first 27 s of a lap of porto (two hard stops), at 500 Hz."""
    trace = generate_lap("porto", lap_index=0, rider=riders()[1], rng=np.random.default_rng(5))
    keep = trace.t_s < 27.0
    return trace.t_s[keep], trace.p_ref_bar[keep]


def _logger_export(t_s: np.ndarray, p_bar: np.ndarray, *, sep: str, unit: str,
                   decimal_comma: bool) -> str:
    """A logger export: metadata rows, a names row with other channels, a units row."""
    factor = {"bar": 1.0, "psi": PSI_PER_BAR, "kPa": 100.0}[unit]
    rows = [
        ["Format", "Logger CSV"], ["Venue", "porto"], ["Driver", "Lindqvist"],
        ["Date", "2026-12-17"], [],
        ["Time", "Speed", "BrakeFront", "Gear"],
        ["s", "km/h", unit, ""],
    ]
    for k, (t, p) in enumerate(zip(t_s, p_bar * factor, strict=True)):
        rows.append([f"{t:.4f}", f"{150 + k % 7:.1f}", f"{p:.7g}", "3"])
    text = "\n".join(sep.join(row) for row in rows) + "\n"
    if decimal_comma:  # every decimal point of the table (the date has none)
        text = text.replace(".", ",")
    return text


@pytest.mark.parametrize(
    ("sep", "unit", "decimal_comma"),
    [(";", "psi", False), (";", "psi", True), ("\t", "kPa", True), (",", "bar", False)],
)
def test_a_logger_export_reads_as_the_lap_in_bar(
    tmp_path: Path, lap: tuple[np.ndarray, np.ndarray], sep: str, unit: str, decimal_comma: bool
) -> None:
    t_s, p_bar = lap
    path = tmp_path / "export.csv"
    path.write_text(_logger_export(t_s, p_bar, sep=sep, unit=unit, decimal_comma=decimal_comma))
    ref = read_lever(path, channels=parse_channel_map(["p_ref_bar=BrakeFront"]))
    np.testing.assert_allclose(ref.t_s, t_s, rtol=0, atol=5e-5 + 1e-12)  # 4 decimals written
    # 7 significant digits written, in the logger's unit
    np.testing.assert_allclose(ref.p_ref_bar, p_bar, rtol=1e-6, atol=1e-9)
    assert ref.metadata == {"track": "porto", "rider": "Lindqvist", "date": "2026-12-17"}
    assert ref.measured is None


def test_the_same_lap_in_psi_with_semicolons_gives_the_same_kpis(
    tmp_path: Path, lap: tuple[np.ndarray, np.ndarray]
) -> None:
    t_s, p_bar = lap
    bar_csv, psi_csv = tmp_path / "lap_bar.csv", tmp_path / "lap_psi.csv"
    write_lever_csv(bar_csv, t_s, p_bar)
    psi_csv.write_text(_logger_export(t_s, p_bar, sep=";", unit="psi", decimal_comma=True))
    bar = run_job(LapJob(str(bar_csv)))
    psi = run_job(LapJob(str(psi_csv), channels={"p_ref_bar": "BrakeFront", "t_s": "Time"}))
    assert bar.ok and psi.ok, (bar.error, psi.error)
    assert bar.result_json is not None and psi.result_json is not None
    kb, kp = bar.result_json["kpis"], psi.result_json["kpis"]
    assert kb["braking_events"] == kp["braking_events"] >= 2
    # the inputs differ by the 7-digit rounding (< 2e-5 bar) and the 4-decimal times:
    # the closed loop turns that into KPI differences far below what anyone reads
    assert kp["mse_bar2"] == pytest.approx(kb["mse_bar2"], rel=1e-3)
    assert kp["mean_delay_ms"] == pytest.approx(kb["mean_delay_ms"], abs=0.5)  # 1 tick = 5 ms
    assert kp["max_overshoot_pct"] == pytest.approx(kb["max_overshoot_pct"], abs=0.01)
    # 27 s of a lap without its lap time: not placed on the track it names
    assert {(e["corner"], e["distance_m"]) for e in psi.result_json["events"]} == {(None, None)}


def test_measured_channels_go_to_the_measured_comparison(tmp_path: Path) -> None:
    t_s = np.arange(0.0, 3.0, 0.005)
    p = np.clip(8.0 * np.sin(np.pi * t_s / 3.0), 0.0, None)
    rows = ["t;lever;press;pos", "s;MPa;bar;m"] + [
        f"{t:.3f};{v / 10:.6f};{0.9 * v:.4f};{0.002 * v:.6f}" for t, v in zip(t_s, p, strict=True)
    ]
    path = tmp_path / "m.txt"
    path.write_text("\n".join(rows))
    channels = parse_channel_map(["p_ref_bar=lever", "t_s=t", "p_bar=press", "x_mm=pos"])
    ref = read_lever(path, channels=channels)
    np.testing.assert_allclose(ref.p_ref_bar, p, atol=5e-6 + 1e-12)  # 1e-6 MPa written
    assert ref.measured is not None
    np.testing.assert_allclose(ref.measured["x_mm"], 2.0 * p, atol=1e-3)  # m -> mm
    outcome = run_job(LapJob(str(path), channels=channels))
    assert outcome.ok and outcome.result_json is not None
    assert outcome.result_json["measured"]["ticks_compared"] > 0


@pytest.mark.parametrize(
    ("text", "channels", "message"),
    [
        ("Time,Brake\ns,bar\n0,1\n0.01,2\n", ["p_ref_bar=BrakeFront"],
         "no row names all the mapped columns"),
        ("Time,Brake\ns,N\n0,1\n0.01,2\n", ["p_ref_bar=Brake"], "in 'N', which bbw cannot"),
        ("Time;Brake\ns;bar\n0;1\n0,01;x\n", ["p_ref_bar=Brake"], "sample row 4"),
        ("Brake\nbar\n1\n2\n", ["p_ref_bar=Brake"], "no time column"),
    ],
)
def test_a_bad_export_is_one_line_naming_the_problem(
    tmp_path: Path, text: str, channels: list[str], message: str
) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(LeverFileError, match=message):
        read_lever(path, channels=parse_channel_map(channels))


@pytest.mark.parametrize(
    ("items", "message"),
    [(["p_ref_bar"], "expected NAME=COLUMN"), (["speed=V", "p_ref_bar=B"], "'speed' is not"),
     (["t_s=T"], "needs p_ref_bar"), (["p_ref_bar=A", "p_ref_bar=B"], "mapped twice")],
)
def test_a_bad_channel_map_is_named(items: list[str], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_channel_map(items)
