"""The kit's modules import one another in one direction: no circle, and no kit import hidden inside a
function (those are for heavy optional dependencies: torch, llama_cpp, gguf)."""
from __future__ import annotations

import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MODULES = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["py-modules"])


def kit_imports(module: str) -> list[tuple[str, int, bool]]:
    """(imported kit module, line, at the top level) for every import statement of `module`."""
    tree = ast.parse((ROOT / f"{module}.py").read_text(encoding="utf-8"))
    top = {id(node) for node in tree.body}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name.split(".")[0] for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module.split(".")[0]]
        else:
            continue
        found += [(name, node.lineno, id(node) in top) for name in names if name in MODULES and name != module]
    return found


def cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of `graph`, as a path that ends where it starts, or None."""
    state, path = {}, []

    def visit(node):
        state[node] = "open"
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        state[node] = "done"
        path.pop()
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_every_module_of_pyproject_exists():
    assert MODULES and all((ROOT / f"{m}.py").is_file() for m in MODULES)
    assert {p.stem for p in ROOT.glob("*.py")} == MODULES      # a new module must be listed to be installed


def test_the_kit_imports_in_one_direction():
    graph = {m: {name for name, _, _ in kit_imports(m)} for m in MODULES}
    assert cycle(graph) is None, " -> ".join(cycle(graph))


def test_no_kit_import_inside_a_function():
    inside = [f"{m}.py:{line} imports {name}" for m in sorted(MODULES) for name, line, top in kit_imports(m) if not top]
    assert inside == []


def test_the_cycle_finder_finds_a_circle():
    assert cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert cycle({"a": {"b"}, "b": set()}) is None
