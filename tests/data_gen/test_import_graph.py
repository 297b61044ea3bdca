"""The simulator side's import graph, read from the source (imports inside functions included): no cycles
between the modules of data_gen and pldpo_core, and data_gen never imports pldpo (pldpo_core is the
package both share)."""

import ast
from functools import lru_cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("data_gen", "pldpo_core")


@lru_cache(maxsize=1)
def _modules() -> dict[str, ast.AST]:
    """Module name -> its parsed source."""
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = ast.parse(path.read_text())
    return out


def _imported(tree: ast.AST) -> set[str]:
    """Every module name an ``import`` / ``from … import`` anywhere in ``tree`` names (absolute only)."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.update([node.module] + [f"{node.module}.{a.name}" for a in node.names])
    return names


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {m: {n for n in _imported(tree) if n in mods and n != m} for m, tree in mods.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as [a, b, …, a], or None (depth-first search)."""
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state and (found := visit(n)):
                return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_no_import_cycle():
    cycle = _cycle(_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_lights_sit_below_scene_batch():
    graph = _graph()
    assert "data_gen.sim.lights" in graph["data_gen.sim.scene_batch"]
    assert not graph["data_gen.sim.lights"] & {"data_gen.sim.scene_batch", "data_gen.sim.simulator"}


def test_data_gen_does_not_import_pldpo():
    bad = [m for m, tree in _modules().items() if m.startswith("data_gen")
           and any(n == "pldpo" or n.startswith("pldpo.") for n in _imported(tree))]
    assert not bad, f"data_gen modules importing pldpo: {bad}"
