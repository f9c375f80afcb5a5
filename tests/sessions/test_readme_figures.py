"""``bbw readme-figures``: the README's measured tables are what their commands print now,
and ``--check`` names a table that drifted without writing anything.

The runs are those of ``bbw compare sharp-braking`` (four strategies on three hard stops,
the smallest table); the marker rewriting itself is tested on text, without runs.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from bbw.sessions.cli.main import main
from bbw.sessions.cli.readme_figures import TABLES, ReadmeFiguresError, rewrite

README = Path(__file__).resolve().parents[2] / "README.md"
SMALL = "compare-sharp-braking"


def _readme_figures(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    capsys.readouterr()
    status = main(["readme-figures", *argv])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def test_every_table_has_its_markers_in_the_readme() -> None:
    _, changed = rewrite(README.read_text(), dict.fromkeys(TABLES, "x\n"))
    assert sorted(changed) == sorted(TABLES)


def test_rewrite_replaces_only_between_the_markers() -> None:
    text = ("intro\n<!-- readme-figures: a -->\n| old |\n<!-- /readme-figures -->\nmiddle\n"
            "<!-- readme-figures: b -->\n| kept |\n<!-- /readme-figures -->\nend\n")
    new, changed = rewrite(text, {"a": "| new |\n"})
    assert changed == ["a"]
    assert new == text.replace("| old |", "| new |")
    assert rewrite(new, {"a": "| new |\n"}) == (new, [])
    with pytest.raises(ReadmeFiguresError, match="for c"):
        rewrite(text, {"c": "| c |\n"})


def test_the_readme_table_is_what_the_command_prints_now(
    capsys: pytest.CaptureFixture[str],
) -> None:
    status, out, err = _readme_figures(capsys, "--readme", str(README), "--only", SMALL,
                                       "--check")
    assert status == 0, out + err


def test_check_names_a_drifted_table_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    readme = tmp_path / "README.md"
    stale = README.read_text().replace("| direct-pid | ", "| direct-pid | 9", 1)
    readme.write_text(stale)
    status, out, _ = _readme_figures(capsys, "--readme", str(readme), "--only", SMALL,
                                     "--check")
    assert status == 1
    assert f"table {SMALL} drifted" in out
    assert "-| direct-pid | 9" in out and "+| direct-pid | " in out
    assert readme.read_text() == stale
    status, out, _ = _readme_figures(capsys, "--readme", str(readme), "--only", SMALL)
    assert status == 0 and f"rewrote {SMALL}" in out
    assert "| direct-pid | 9" not in readme.read_text()


def test_an_unknown_table_is_bad_usage(capsys: pytest.CaptureFixture[str]) -> None:
    status, _, err = _readme_figures(capsys, "--readme", str(README), "--only", "nope")
    assert status == 2
    assert "nope" in err and len(err.strip().splitlines()) == 1
