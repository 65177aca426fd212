"""The layer contract (docs/architecture.md): layers run one way, no import circles, and
armloop's own imports sit at module top.

The same layers are declared for ``lint-imports`` in pyproject.toml; this test reads them
from there, so the two cannot drift apart.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIG = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
LAYERS = next(c["layers"] for c in CONFIG["contracts"] if c["type"] == "layers")
SOURCE_FOLDERS = {"armloop.host": "host", "armloop.codegen": "codegen", "armloop.hil": "hil"}


def _build():
    return grimp.build_graph(*CONFIG["root_packages"], cache_dir=None)


@pytest.fixture(scope="module")
def graph():
    return _build()


def test_the_layers_are_bottom_to_top_as_documented():
    assert LAYERS == ["armloop.host.app", "armloop.hil", "armloop.host.link",
                      "armloop.codegen", "armloop.host.model"]


def test_no_layer_imports_a_higher_one(graph):
    illegal = graph.find_illegal_dependencies_for_layers(layers=LAYERS)
    assert not illegal, "\n".join(
        f"{d.importer} imports {d.imported}: " + "; ".join(
            " -> ".join(r.chains[0]) if hasattr(r, "chains") else str(r) for r in d.routes)
        for d in illegal)


def test_the_check_fails_on_a_forbidden_import():
    """The contract is not vacuous: the model importing the rig is caught."""
    g = _build()
    g.add_import(importer="armloop.host.model.arm", imported="armloop.hil.session")
    illegal = g.find_illegal_dependencies_for_layers(layers=LAYERS)
    assert {(d.importer, d.imported) for d in illegal} == {("armloop.host.model",
                                                            "armloop.hil")}


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def _module_edges(graph) -> dict[str, set[str]]:
    """Module-to-module imports, a package's __init__ counted as the package itself."""
    return {m: set(graph.find_modules_directly_imported_by(m)) for m in graph.modules}


def test_no_import_circles(graph):
    assert _cycles(_module_edges(graph)) == []


def test_the_circle_check_finds_a_circle():
    g = _build()
    g.add_import(importer="armloop.codegen.render", imported="armloop.codegen.toolchain")
    g.add_import(importer="armloop.codegen.toolchain", imported="armloop.codegen.render")
    assert ["armloop.codegen.render", "armloop.codegen.toolchain"] in _cycles(_module_edges(g))


def _deferred_armloop_imports(path: Path) -> list[str]:
    """armloop imports that are not at module level (TYPE_CHECKING blocks count as top)."""
    tree = ast.parse(path.read_text())
    top: set[int] = set()
    for node in tree.body:
        top.add(id(node))
        if isinstance(node, ast.If):
            top.update(id(n) for n in ast.walk(node))
    found = []
    for node in ast.walk(tree):
        if id(node) in top:
            continue
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("armloop"):
            found.append(f"{path}:{node.lineno}")
        elif isinstance(node, ast.Import) and any(a.name.startswith("armloop")
                                                  for a in node.names):
            found.append(f"{path}:{node.lineno}")
    return found


def test_armloop_imports_are_at_module_top():
    files = [p for folder in SOURCE_FOLDERS.values() for p in sorted((ROOT / folder).rglob("*.py"))]
    assert files
    deferred = [hit for p in files for hit in _deferred_armloop_imports(p)]
    assert deferred == []


def _uncommented_deferred_imports(path: Path) -> list[str]:
    """Any import inside a function without a ``# Deferred:`` comment on the line above."""
    text = path.read_text()
    lines = text.splitlines()
    tree = ast.parse(text)
    top = {id(n) for node in tree.body for n in ast.walk(node)
           if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))}
    return [f"{path}:{node.lineno}" for node in ast.walk(tree)
            if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in top
            and not lines[node.lineno - 2].strip().startswith("# Deferred:")]


def test_other_imports_in_functions_say_why():
    """Only optional heavy dependencies are imported where used, each with its reason."""
    files = [p for folder in SOURCE_FOLDERS.values() for p in sorted((ROOT / folder).rglob("*.py"))]
    assert [hit for p in files for hit in _uncommented_deferred_imports(p)] == []


def test_the_deferred_import_check_sees_one(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from armloop.host.model.arm import load_model\n")
    assert _deferred_armloop_imports(src) == [f"{src}:2"]
    src.write_text("def f():\n    import math\n\n\ndef g():\n    # Deferred: slow\n"
                   "    import json\n")
    assert _uncommented_deferred_imports(src) == [f"{src}:2"]
