"""Every reference in the docstrings and comments of ``core``, ``sessions`` and ``server``
resolves: a Sphinx role (``:mod:``, ``:func:``, ``:class:``, ``:data:``, ``:meth:``,
``:attr:``, ``:exc:``) names a module or attribute that exists, and a citation
``docs/<page>.md §N`` (or a bare ``§N``, which is ``docs/design.md``'s) names a page of the
repository and one of its numbered section headings.

Docstrings are read from the AST and comments from the tokens; the targets are resolved by
importing the module they are written in (importing the project has no side effects beyond
loading it) and looking the name up where Sphinx would: the enclosing class, the module's
namespace (its imports included), then as a dotted path from an importable module.
"""

from __future__ import annotations

import ast
import builtins
import importlib
import inspect
import io
import re
import tokenize
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
from test_layout import FILES, PACKAGES, ROOT  # the project's modules, by installed name

#: ``:role:`target``` with the roles this project uses; ``~`` and a leading ``.`` are
#: Sphinx's display shorthands, ``()`` a call written out.
_ROLE = re.compile(r":(mod|func|class|data|meth|attr|exc):`~?\.?(?P<target>[^`<>]+?)(?:\(\))?`")
#: ``docs/<page>.md §4.6`` (``§ 4.6`` too); a ``§`` with no page before it is ``docs/design.md``.
_CITATION = re.compile(r"(?:(?P<page>[\w./-]+\.md)\s*)?§\s*(?P<section>\d+(?:\.\d+)*)")
_DEFAULT_PAGE = "docs/design.md"


@dataclass(frozen=True)
class Reference:
    """A reference found in a module: where, what kind, to what."""

    module: str
    line: int
    kind: str  # a role name, or "§" for a citation
    target: str
    enclosing_class: str | None = None

    def where(self) -> str:
        return f"{self.module}:{self.line}"


def _texts(source: str) -> list[tuple[int, str, str | None]]:
    """``(line, text, enclosing class)`` of every docstring and comment of ``source``."""
    tree = ast.parse(source)
    out: list[tuple[int, str, str | None]] = []

    def visit(node: ast.AST, cls: str | None) -> None:
        if isinstance(node, ast.ClassDef):
            cls = f"{cls}.{node.name}" if cls else node.name
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            doc = ast.get_docstring(node, clean=False)
            if doc is not None:
                out.append((node.body[0].lineno, doc, cls))
        for child in ast.iter_child_nodes(node):
            visit(child, cls)

    visit(tree, None)
    classes = [(n.lineno, n.end_lineno or n.lineno, n.name) for n in ast.walk(tree)
               if isinstance(n, ast.ClassDef)]
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            line = tok.start[0]
            inside = [name for lo, hi, name in classes if lo <= line <= hi]
            out.append((line, tok.string, inside[-1] if inside else None))
    return out


def references(module: str, source: str) -> list[Reference]:
    """Every role reference and section citation in the docstrings and comments."""
    refs = []
    for line, text, cls in _texts(source):
        refs += [Reference(module, line + text[:m.start()].count("\n"), m[1], m["target"], cls)
                 for m in _ROLE.finditer(text)]
        refs += [Reference(module, line + text[:m.start()].count("\n"), "§",
                           f"{m['page'] or _DEFAULT_PAGE} §{m['section']}")
                 for m in _CITATION.finditer(text)]
    return refs


REFERENCES = [r for name, path in FILES.items() for r in references(name, path.read_text())]


# --- resolution -------------------------------------------------------------------------------


def _import(name: str) -> ModuleType | None:
    """The module ``name``, or None; the project's folders are not modules by their folder
    names (``core`` is importable from a checkout, but what installs is ``bbw.core``)."""
    if name.split(".")[0] in PACKAGES:
        return None
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


def _has_attribute(obj: Any, name: str) -> bool:
    """``obj.name`` exists, counting what a class declares without a class attribute:
    dataclass fields, annotations (TypedDict, NamedTuple, slots) and ``self.name = ...`` in
    its methods."""
    if hasattr(obj, name):
        return True
    if not inspect.isclass(obj):
        return False
    for klass in inspect.getmro(obj):
        if name in getattr(klass, "__annotations__", {}):
            return True
        try:
            source = inspect.getsource(klass)
        except (OSError, TypeError):
            continue
        if re.search(rf"\bself\.{re.escape(name)}\s*(:[^=\n]+)?=", source):
            return True
    return False


def _walk(obj: Any, parts: list[str]) -> bool:
    for depth, part in enumerate(parts, start=1):
        if not _has_attribute(obj, part):
            return False
        obj = getattr(obj, part, None)
        if obj is None:  # declared (a field, an instance attribute) but not a class member
            return depth == len(parts)
    return True


def _resolve_dotted(target: str) -> bool:
    """``pkg.module.name.attr`` from the longest importable module prefix."""
    parts = target.split(".")
    for cut in range(len(parts), 0, -1):
        module = _import(".".join(parts[:cut]))
        if module is not None:
            return _walk(module, parts[cut:])
    return False


def resolves(ref: Reference) -> bool:
    """Whether the role reference ``ref`` names a module or attribute that exists."""
    if ref.kind == "mod":
        return _import(ref.target) is not None
    module = importlib.import_module(ref.module)
    parts = ref.target.split(".")
    scopes: list[Any] = []
    if ref.enclosing_class is not None:
        obj: Any = module
        for name in ref.enclosing_class.split("."):
            obj = getattr(obj, name, None)
        if obj is not None:
            scopes.append(obj)
    scopes += [module, builtins]
    return any(_walk(scope, parts) for scope in scopes) or _resolve_dotted(ref.target)


def _sections(page: Path) -> set[str]:
    """The numbers of the page's numbered headings (``## 4. Contracts`` -> ``4``)."""
    heading = re.compile(r"^#{1,6}\s+(\d+(?:\.\d+)*)\.?\s", re.MULTILINE)
    return set(heading.findall(page.read_text()))


def cites_what_exists(ref: Reference) -> str | None:
    """``None`` when the citation's page and section exist, else what is missing."""
    page_name, _, section = ref.target.partition(" §")
    page = ROOT / page_name
    if not page.is_file():
        return f"no page {page_name}"
    if section not in _sections(page):
        return f"{page_name} has no section {section}"
    return None


# --- the tests ----------------------------------------------------------------------------------


def test_the_modules_and_their_references_are_found() -> None:
    assert len(FILES) > 50
    kinds = {r.kind for r in REFERENCES}
    assert {"mod", "func", "class", "§"} <= kinds, kinds


@pytest.mark.parametrize("module", sorted(FILES), ids=lambda name: name.removeprefix("bbw."))
def test_every_role_reference_resolves(module: str) -> None:
    bad = [f"{r.where()} :{r.kind}:`{r.target}`" for r in REFERENCES
           if r.module == module and r.kind != "§" and not resolves(r)]
    assert not bad, "references to nothing:\n" + "\n".join(bad)


@pytest.mark.parametrize("module", sorted(FILES), ids=lambda name: name.removeprefix("bbw."))
def test_every_section_citation_names_a_page_and_section(module: str) -> None:
    bad = [f"{r.where()} {r.target}: {why}" for r in REFERENCES
           if r.module == module and r.kind == "§" and (why := cites_what_exists(r))]
    assert not bad, "citations of nothing:\n" + "\n".join(bad)


def test_the_checker_catches_what_it_should() -> None:
    source = (
        '"""See :mod:`bbw.core.no_such_module`, :func:`bbw.core.params.with_overrides`,\n'
        'DESIGN.md §4.6 and docs/design.md §4.6."""\n'
        "# :class:`Params` is imported below; docs/design.md §9 does not exist\n"
        "from bbw.core.params import Params\n"
        "class A:\n"
        '    """:meth:`f`, :attr:`x`, :meth:`g`."""\n'
        "    def __init__(self):\n"
        "        self.x = 1\n"
        "    def f(self):\n"
        '        """:exc:`ValueError`, :data:`MISSING`."""\n'
    )
    refs = references("bbw.core.params", source)
    found = {(r.kind, r.target): r for r in refs}
    assert set(found) == {
        ("mod", "bbw.core.no_such_module"), ("func", "bbw.core.params.with_overrides"),
        ("§", "DESIGN.md §4.6"), ("§", "docs/design.md §4.6"), ("class", "Params"),
        ("§", "docs/design.md §9"), ("meth", "f"), ("attr", "x"), ("meth", "g"),
        ("exc", "ValueError"), ("data", "MISSING"),
    }
    assert found[("§", "docs/design.md §9")].line == 3
    assert found[("meth", "g")].enclosing_class == "A"
    # resolved against the real bbw.core.params, where A does not exist: only the module-
    # level and dotted names can resolve
    assert not resolves(found[("mod", "bbw.core.no_such_module")])
    assert not resolves(Reference("bbw.core.params", 1, "mod", "core"))
    assert resolves(found[("func", "bbw.core.params.with_overrides")])
    assert resolves(found[("class", "Params")])
    assert resolves(found[("exc", "ValueError")])
    assert not resolves(found[("data", "MISSING")])
    assert cites_what_exists(found[("§", "docs/design.md §4.6")]) is None
    assert cites_what_exists(found[("§", "DESIGN.md §4.6")]) == "no page DESIGN.md"
    assert cites_what_exists(found[("§", "docs/design.md §9")]) == (
        "docs/design.md has no section 9")
