"""``bbw figures``: every figure file is produced and is a real picture, and the report
puts each figure and the paper's claims beside our numbers.

One full run (all eleven figures, ~10 s) is shared by the module; driven through a
parser of our own with :func:`bbw.sessions.cli.figures.add_parser`, as ``bbw.sessions.cli.main``
wires it.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from bbw.sessions.cli.figures import add_parser
from bbw.sessions.figures import FIGURES, make_figures

_PAPER_NUMBER = {"fig02": "2", "fig04": "4", "fig05": "5", "fig06": "6", "fig10": "10",
                 "fig11": "11", "fig12": "12", "fig13": "13", "fig14": "14", "fig15": "15",
                 "fig16": "16"}


def _bbw(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="bbw")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("figures")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert _bbw(["figures", "--out", str(out), "--json"]) == 0
    return out, json.loads(buf.getvalue())


def test_the_paper_figures_are_all_there() -> None:
    assert set(FIGURES) == {f"fig{n:02d}" for n in (2, 4, 5, 6, 10, 11, 12, 13, 14, 15, 16)}


@pytest.mark.parametrize("fid", list(FIGURES))
def test_each_figure_is_a_non_trivial_png(out_dir: tuple[Path, dict], fid: str) -> None:
    out, _ = out_dir
    path = out / f"{FIGURES[fid].stem}.png"
    assert path.is_file() and path.stat().st_size > 20_000
    with Image.open(path) as im:
        assert im.format == "PNG"
        assert im.width >= 800 and im.height >= 450
        pixels = np.asarray(im.convert("L"), dtype=float)
    assert pixels.std() > 20.0  # not blank
    assert np.mean(pixels < 200) > 0.02  # ink: lines, text, markers
    # something is drawn in the middle of the picture, not only the frame and the title
    h, w = pixels.shape
    assert pixels[h // 4: 3 * h // 4, w // 4: 3 * w // 4].std() > 10.0


def test_the_report_mentions_each_figure_and_the_claims(out_dir: tuple[Path, dict]) -> None:
    out, _ = out_dir
    report = (out / "report.md").read_text()
    for fid, spec in FIGURES.items():
        assert f"({spec.stem}.png)" in report, fid
        assert re.search(rf"## Fig\. {_PAPER_NUMBER[fid]} - ", report), fid
    for claim in ("15 Hz", "no overshoot", "[0.25, 4]", "adaptation", "knock-off"):
        assert claim in report, claim
    # a table of the paper's claims beside ours, with a verdict column
    assert "| paper | ours | verdict |" in report
    assert not re.search(r"\bnan\b|n/a", report)  # every number was computed


def test_json_summary_lists_the_files_and_numbers(out_dir: tuple[Path, dict]) -> None:
    out, doc = out_dir
    assert Path(doc["report"]) == out / "report.md"
    assert [f["id"] for f in doc["figures"]] == list(FIGURES)
    by = {f["id"]: f["numbers"] for f in doc["figures"]}
    # a few numbers the report rests on, checked against what the issue asks of them
    assert all(abs(v) < 5.0 for k, v in by["fig02"]["error_pct"].items()
               if k != "hysteresis_width_mm")
    assert by["fig04"]["spread_15_100_hz_db"] < 1.0 < 3.0 < by["fig04"]["spread_below_5_hz_db"]
    assert by["fig10"]["continuous_certified"] is True
    assert by["fig13"]["tuned for 15 Hz (bbw tune)"]["sweep_bandwidth_hz"] >= 15.0


def test_a_subset_and_bad_usage(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _bbw(["figures", "--out", str(tmp_path), "--only", "fig11,fig12"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "fig11_sharp_braking.png", "fig12_fine_modulation.png", "report.md"]
    report = (tmp_path / "report.md").read_text()
    assert "Fig. 11" in report and "Fig. 13" not in report
    capsys.readouterr()
    for argv in (["--only", "fig99"], ["--only", ","], ["--set", "plant.bogus=1"]):
        assert _bbw(["figures", "--out", str(tmp_path / "bad"), *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("bbw: error:")
    assert not (tmp_path / "bad").exists()
    with pytest.raises(KeyError, match="fig99"):
        make_figures(tmp_path, ids=["fig99"])
