"""The contract pages of ``docs/`` cover what the code exposes, and their links resolve.

Each page is checked against the code it documents, so that a new command, option,
route, telemetry field or Rerun entity without its documentation fails here:

- ``docs/cli.md``: every ``bbw`` command and sub-command and every option of each;
- ``docs/rest.md``: every route of the OpenAPI document (method and path) and every
  ``BBW_*`` setting;
- ``docs/files.md``: every telemetry field, topic, schema and metadata name;
- ``docs/rerun.md``: the application id, the timelines and every entity;
- every relative Markdown link of ``docs/`` and the README names a file, and its
  ``#anchor`` a heading of it (GitHub's anchors).
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from bbw.server.app import create_app
from bbw.server.serve_cli import add_parser as add_serve_parser
from bbw.server.settings import Settings
from bbw.sessions.cli.main import build_parser
from bbw.sessions.io import lever, message_schemas, rerun_layout, telemetry_mcap

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _page(name: str) -> str:
    return (DOCS / name).read_text()


def _commands(parser: argparse.ArgumentParser, prefix: str = "bbw"
              ) -> list[tuple[str, argparse.ArgumentParser]]:
    """``("bbw run", parser)`` for every command and sub-command, depth first."""
    out = []
    for action in parser._actions:  # argparse has no public walk of its sub-parsers
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out.append((f"{prefix} {name}", sub))
                out += _commands(sub, f"{prefix} {name}")
    return out


COMMANDS = _commands(build_parser(extensions=(add_serve_parser,)))


def test_every_command_is_found() -> None:
    names = {name for name, _ in COMMANDS}
    assert {"bbw run", "bbw analyze faults", "bbw serve", "bbw readme-figures"} <= names


@pytest.mark.parametrize(("command", "parser"), COMMANDS, ids=[c for c, _ in COMMANDS])
def test_cli_md_documents_every_command_and_option(
    command: str, parser: argparse.ArgumentParser,
) -> None:
    page = _page("cli.md")
    assert f"`{command}" in page, f"docs/cli.md does not document `{command}`"
    options = {s for a in parser._actions for s in a.option_strings if s.startswith("--")}
    options.discard("--help")
    # the options of a command are documented in its own section
    heading = re.search(rf"^#+ [\d.]+ `{re.escape(command)}[ `]", page, re.MULTILINE)
    assert heading, f"docs/cli.md has no section for `{command}`"
    rest = page[heading.end():]
    following = re.search(r"^#{1,3} [\d.]+ `bbw ", rest, re.MULTILINE)
    section = rest[:following.start()] if following else rest
    missing = sorted(o for o in options if o not in section)
    assert not missing, f"docs/cli.md, `{command}`: {missing} not documented"


def test_rest_md_documents_every_route_and_setting(tmp_path: Path) -> None:
    page = _page("rest.md")
    spec = create_app(Settings(data_dir=tmp_path, viewer=False)).openapi()
    routes = [(method.upper(), path) for path, ops in spec["paths"].items() for method in ops]
    assert len(routes) > 20
    tables = {(m, p.split("?")[0])
              for line in page.splitlines() if line.startswith("| `")
              for m, p in re.findall(r"`(GET|PUT|PATCH|POST|DELETE) (/[^` ]*)", line)}
    missing = [f"{m} {p}" for m, p in routes if (m, p.replace("session_id", "id")
               .replace("batch_id", "id").replace("lap_id", "id")) not in tables]
    assert not missing, f"docs/rest.md has no row for {missing}"
    variables = [f"BBW_{name.upper()}" for name in Settings.model_fields]
    assert not [v for v in variables if f"`{v}`" not in page]


def test_rest_md_gives_a_curl_example_for_every_mutating_route(tmp_path: Path) -> None:
    page = _page("rest.md")
    spec = create_app(Settings(data_dir=tmp_path, viewer=False)).openapi()
    curls = re.findall(r"curl -X (PUT|PATCH|POST|DELETE) \$B(/\S*)", page)
    examples = {(m, re.sub(r"<[^>]+>", "{}", p)) for m, p in curls}
    for path, ops in spec["paths"].items():
        for method in ops:
            if method.upper() in ("PUT", "PATCH", "POST", "DELETE"):
                shape = re.sub(r"\{[^}]+\}", "{}", path)
                assert (method.upper(), shape) in examples, f"no curl for {method} {path}"


def test_files_md_documents_every_field_topic_and_schema() -> None:
    page = _page("files.md")
    names = [
        *message_schemas.TELEMETRY_FIELDS,
        telemetry_mcap.TELEMETRY_TOPIC, telemetry_mcap.EVENTS_TOPIC,
        telemetry_mcap.FAULTS_TOPIC, telemetry_mcap.PARAMETER_CHANGES_TOPIC,
        telemetry_mcap.SESSION_METADATA_NAME, lever.LEVER_TOPIC, lever.LEVER_SCHEMA_NAME,
        lever.LAP_METADATA_NAME,
        *(s["title"] for s in (message_schemas.EVENT_SCHEMA, message_schemas.FAULT_EVENT_SCHEMA,
                               message_schemas.PARAMETER_CHANGE_SCHEMA)),
        *message_schemas.EVENT_SCHEMA["properties"],
        *message_schemas.FAULT_EVENT_SCHEMA["properties"],
        *message_schemas.PARAMETER_CHANGE_KEYS,
    ]
    assert not [n for n in names if f"`{n}`" not in page]
    for name in message_schemas.OPTIONAL_TELEMETRY_FIELDS:
        assert f"`{name}` *(optional)*" in page, name


def test_rerun_md_documents_the_ids_timelines_and_entities() -> None:
    page = _page("rerun.md")
    entities = [*rerun_layout.SERIES, rerun_layout.EVENTS_ENTITY, rerun_layout.KPI_ENTITY]
    names = [rerun_layout.APPLICATION_ID, rerun_layout.TIMELINE, rerun_layout.LAP_TIMELINE,
             *entities]
    assert not [n for n in names if f"`{n}`" not in page]


def _anchor(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = re.sub(r"[`*_]", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


_LINK = re.compile(r"\]\((?P<target>[^)\s]+)\)")
PAGES = [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_relative_link_resolves(page: Path) -> None:
    bad = []
    for m in _LINK.finditer(page.read_text()):
        target = m["target"]
        if re.match(r"[a-z]+:", target):
            continue
        name, _, anchor = target.partition("#")
        path = page.parent / name if name else page
        if not path.exists():
            bad.append(f"{target}: no file")
        elif anchor and path.suffix == ".md":
            headings = re.findall(r"^#+ (.+)$", path.read_text(), re.MULTILINE)
            if anchor not in {_anchor(h) for h in headings}:
                bad.append(f"{target}: no heading")
    assert not bad, f"{page.name}: " + "; ".join(bad)
