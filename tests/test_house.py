"""The house's rules, checked on the source. Imports (inside functions included):

1. no cycle between modules of ``pldpo``, ``pldpo_core`` and ``data_gen``;
2. no import of a name starting with ``_`` from another module of the project;
3. the layers point one way: ``pldpo_core`` imports neither package, ``data_gen`` never imports ``pldpo``, and the
   library (everything but ``pldpo.cli``, ``pldpo.commands`` and ``pldpo.pipelines``) never imports the pipelines
   or the commands;
4. an import of the project's own modules inside a function carries a one-line reason as a trailing comment
   (an optional dependency, or start-up time).

Functions: none over 80 lines, at most 10 over 50 (decorators and docstrings count).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("pldpo", "pldpo_core", "data_gen")
TOP = ("pldpo.cli", "pldpo.commands", "pldpo.pipelines")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in (REPO / pkg).rglob("*.py"):
            parts = path.relative_to(REPO).with_suffix("").parts
            mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return mods


def _imports(name: str, path: Path, mods: dict[str, Path]):
    """(target module, imported name or None, import node, inside a function) of every own-module import."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    inside = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
              for n in ast.walk(f) if isinstance(n, (ast.Import, ast.ImportFrom))}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name in mods:
                    yield alias.name, None, node, id(node) in inside
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                if sub in mods:
                    yield sub, None, node, id(node) in inside
                elif base in mods:
                    yield base, alias.name, node, id(node) in inside


@pytest.fixture(scope="module")
def graph():
    mods = _modules()
    return mods, {name: list(_imports(name, path, mods)) for name, path in mods.items()}


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle(graph):
    _, imports = graph
    edges = {m: {t for t, _, _, _ in imps if t != m} for m, imps in imports.items()}
    assert _cycles(edges) == [], "import cycles between modules (imports inside functions included)"


def test_no_private_name_imported_from_another_module(graph):
    _, imports = graph
    bad = [f"{m} imports {n} from {t}" for m, imps in imports.items() for t, n, _, _ in imps
           if n and n.startswith("_") and not n.startswith("__") and t != m]
    assert bad == []


def test_layers_point_one_way(graph):
    _, imports = graph

    def wrong(m: str, t: str) -> bool:
        if m.startswith("pldpo_core"):
            return not t.startswith("pldpo_core")
        if m.startswith("data_gen"):
            return t.split(".")[0] == "pldpo"
        library = not any(m == p or m.startswith(p + ".") for p in TOP)
        return library and any(t == p or t.startswith(p + ".") for p in TOP)

    bad = [f"{m} -> {t}" for m, imps in imports.items() for t, _, _, _ in imps if wrong(m, t)]
    assert bad == []


def test_imports_inside_functions_give_their_reason(graph):
    mods, imports = graph
    bad = []
    for m, imps in imports.items():
        lines = mods[m].read_text().splitlines()
        for _, _, node, inside in imps:
            if inside and not any("#" in line for line in lines[node.lineno - 1:node.end_lineno]):
                bad.append(f"{mods[m].relative_to(REPO)}:{node.lineno}")
    assert sorted(set(bad)) == [], "an import inside a function needs a trailing '# reason' comment"


def test_the_checks_can_fail(tmp_path):
    """The cycle finder sees a cycle, and the import reader a private name imported inside a function."""
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    probe = tmp_path / "x.py"
    probe.write_text("def f():\n    from p.y import _hidden\n")
    found = list(_imports("p.x", probe, {"p.x": probe, "p.y": tmp_path / "y.py"}))
    assert [(t, n, inside) for t, n, _, inside in found] == [("p.y", "_hidden", True)]


MAX_LINES, LONG_LINES, MAX_LONG = 80, 50, 10


def _function_lengths(mods: dict[str, Path]) -> list[tuple[int, str]]:
    out = []
    for path in mods.values():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                out.append((node.end_lineno - node.lineno + 1, f"{path.relative_to(REPO)}:{node.lineno} {node.name}"))
    return sorted(out, reverse=True)


def test_functions_stay_short(graph):
    mods, _ = graph
    lengths = _function_lengths(mods)
    assert [f for n, f in lengths if n > MAX_LINES] == [], f"functions over {MAX_LINES} lines"
    long = [f"{n} {f}" for n, f in lengths if n > LONG_LINES]
    assert len(long) <= MAX_LONG, f"{len(long)} functions over {LONG_LINES} lines (at most {MAX_LONG}): {long}"
