"""The architecture as the import graph shows it, and the size of modules.

Checked on the AST of every module of ``core``, ``sessions`` and ``server`` (imports
inside functions included), not by importing them:

- every module of the project is imported by its installed name, ``bbw.core...``,
  ``bbw.sessions...``, ``bbw.server...``, never as a top-level ``core`` or ``server``;
- ``core`` imports neither ``sessions`` nor ``server``, nor FastAPI, Rerun or MCAP, and
  reads neither environment variables nor wall time: a simulation is a function of its
  parameters and inputs alone; ``sessions`` does not import ``server``;
- no library module imports a command-line module (``bbw.sessions.cli``,
  ``bbw.server.cli``, ``bbw.server.serve_cli``);
- the graph has no cycle, not even one broken by a late import;
- no module is longer than :data:`MAX_LINES`.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("core", "sessions", "server")
MAX_LINES = 600  # docs/design.md §2: "about 600 lines"; one concept per module

#: top-level modules ``core`` must not import
_FORBIDDEN_IN_CORE = {
    "fastapi", "starlette", "uvicorn", "rerun", "mcap", "pydantic_settings", "time",
    "datetime", "sqlite3", "httpx",
}
#: attribute chains that read the environment or the clock
_FORBIDDEN_CALLS = {
    ("os", "environ"), ("os", "getenv"), ("os", "putenv"),
    ("time", "time"), ("time", "time_ns"), ("time", "monotonic"), ("time", "perf_counter"),
    ("datetime", "now"), ("datetime", "utcnow"), ("datetime", "today"), ("date", "today"),
}
#: command-line modules: only other command-line modules may import them
_CLI = ("bbw.sessions.cli", "bbw.server.cli", "bbw.server.serve_cli")


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return "bbw." + ".".join(parts)


FILES: dict[str, Path] = {
    _module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))
}


def _imports(path: Path) -> set[str]:
    """Every module (and ``module.name``) imported anywhere in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
            names |= {f"{node.module}.{alias.name}" for alias in node.names}
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id == "__import__"
            and node.args
            and isinstance(node.args[0], ast.Constant)
        ):
            names.add(str(node.args[0].value))
    return names


def _project_imports(path: Path) -> set[str]:
    """The project's modules the file imports (``from pkg import mod`` counts as mod)."""
    return {name for name in _imports(path) if name in FILES and name != "bbw"}


def _attribute_pairs(path: Path) -> set[tuple[str, str]]:
    """(base, attr) of every ``base.attr`` expression in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    return {
        (node.value.id, node.attr)
        for node in ast.walk(tree)
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
    }


def _is_cli(name: str) -> bool:
    return any(name == c or name.startswith(c + ".") for c in _CLI)


#: who imports whom; a package's ``from pkg import mod`` names the package itself too,
#: which is no edge
GRAPH: dict[str, set[str]] = {
    name: _project_imports(path) - {name} for name, path in FILES.items()
}
IDS = {"ids": lambda name: name.removeprefix("bbw.")}


def test_the_packages_are_found() -> None:
    for pkg in PACKAGES:
        assert f"bbw.{pkg}" in FILES, f"{pkg}/__init__.py is missing"
    assert len(FILES) > 50


@pytest.mark.parametrize("name", sorted(FILES), **IDS)
def test_the_project_is_imported_by_its_installed_name(name: str) -> None:
    bare = sorted(n for n in _imports(FILES[name]) if n.split(".")[0] in PACKAGES)
    assert not bare, f"{name} imports {bare}: write bbw.{bare[0]}"


@pytest.mark.parametrize("name", sorted(n for n in FILES if n.startswith("bbw.core")), **IDS)
def test_core_imports_nothing_outside_physics(name: str) -> None:
    path = FILES[name]
    bad = sorted(
        n for n in _imports(path)
        if n.split(".")[0] in _FORBIDDEN_IN_CORE
        or n.startswith(("bbw.sessions", "bbw.server"))
        or n in {"os.environ", "os.getenv", "os.putenv"}
    )
    assert not bad, f"{name} imports {bad}"
    calls = sorted(_attribute_pairs(path) & _FORBIDDEN_CALLS)
    assert not calls, f"{name} uses {['.'.join(c) for c in calls]}"


@pytest.mark.parametrize("name", sorted(n for n in FILES if n.startswith("bbw.sessions")), **IDS)
def test_sessions_does_not_import_server(name: str) -> None:
    bad = sorted(n for n in _imports(FILES[name]) if n.startswith("bbw.server"))
    assert not bad, f"{name} imports {bad}"


@pytest.mark.parametrize("name", sorted(n for n in FILES if not _is_cli(n)), **IDS)
def test_no_library_module_imports_a_command_line_module(name: str) -> None:
    bad = sorted(n for n in GRAPH[name] if _is_cli(n))
    assert not bad, f"{name} (a library module) imports {bad}"


def _cycle() -> list[str]:
    """One cycle of :data:`GRAPH` (empty if there is none), by depth-first search."""
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(node: str) -> list[str]:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(GRAPH[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return []

    for node in sorted(GRAPH):
        if node not in state and (found := visit(node)):
            return found
    return []


def test_the_import_graph_has_no_cycle() -> None:
    cycle = _cycle()
    assert not cycle, "import cycle: " + " -> ".join(cycle)


@pytest.mark.parametrize("name", sorted(FILES), **IDS)
def test_modules_stay_small(name: str) -> None:
    n = len(FILES[name].read_text().splitlines())
    assert n <= MAX_LINES, f"{FILES[name].relative_to(ROOT)} has {n} lines (> {MAX_LINES})"


def test_the_checker_catches_what_it_should(tmp_path: Path) -> None:
    # the AST walk must see a lazy import inside a function and an environment read
    probe = tmp_path / "probe.py"
    probe.write_text(
        "import os\n"
        "def f():\n"
        "    import rerun as rr\n"
        "    from bbw.sessions.io import lever\n"
        "    from time import monotonic\n"
        "    return os.environ.get('X'), rr, lever, monotonic\n"
    )
    imported = _imports(probe)
    assert {"rerun", "bbw.sessions.io.lever", "time.monotonic"} <= imported
    assert "bbw.sessions.io.lever" in _project_imports(probe)
    assert ("os", "environ") in _attribute_pairs(probe)
