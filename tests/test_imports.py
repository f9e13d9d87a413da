"""The kit's modules import one another in one direction: no circle, and no kit import hidden inside a
function (those are for heavy optional dependencies: torch, llama_cpp, gguf). No module uses another
module's private names (the files of one package share theirs), the root holds at most 25 modules and
packages, and every module has a docstring."""
from __future__ import annotations

import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SETUP = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
PACKAGES = set(SETUP["packages"])
# every module of the kit by its dotted name: the root modules, each package and the files in it
FILES = {m: ROOT / f"{m}.py" for m in SETUP["py-modules"]}
FILES.update({p: ROOT / p / "__init__.py" for p in PACKAGES})
FILES.update({f"{p}.{f.stem}": f for p in PACKAGES for f in (ROOT / p).glob("*.py") if f.stem != "__init__"})
MODULES = set(FILES)


def imported(node: ast.AST) -> list[str]:
    """The kit modules an import statement names (a package's file where it names one)."""
    if isinstance(node, ast.Import):
        names = [alias.name for alias in node.names]
    elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
        names = [f"{node.module}.{alias.name}" for alias in node.names] + [node.module]
    else:
        return []
    found = []
    for name in names:
        while name and name not in MODULES:
            name = name.rpartition(".")[0]
        if name and name not in found:
            found.append(name)
    if isinstance(node, ast.ImportFrom) and len(found) > 1 and node.module in found:
        found.remove(node.module)           # `from backends import llm` imports backends.llm (and the package)
    return found


def kit_imports(module: str) -> list[tuple[str, int, bool]]:
    """(imported kit module, line, at the top level) for every import statement of `module`."""
    tree = ast.parse(FILES[module].read_text(encoding="utf-8"))
    top = {id(node) for node in tree.body}
    return [(name, node.lineno, id(node) in top) for node in ast.walk(tree) for name in imported(node)
            if name != module and not module.startswith(name + ".")]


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
    assert all(path.is_file() for path in FILES.values())
    assert {p.stem for p in ROOT.glob("*.py")} == set(SETUP["py-modules"])   # a new module must be listed
    assert {p.parent.name for p in ROOT.glob("*/__init__.py")} == PACKAGES


def test_the_kit_imports_in_one_direction():
    graph = {m: {name for name, _, _ in kit_imports(m)} for m in MODULES}
    assert cycle(graph) is None, " -> ".join(cycle(graph))


def test_no_kit_import_inside_a_function():
    inside = [f"{m}.py:{line} imports {name}" for m in sorted(MODULES) for name, line, top in kit_imports(m) if not top]
    assert inside == []


def dynamic_imports(source: str) -> list[tuple[int, str]]:
    """(line, name) of every `__import__("x")` or `importlib.import_module("x")` with a literal name."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            func = node.func
            name = func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else ""
            if name in ("__import__", "import_module"):
                found.append((node.lineno, node.args[0].value))
    return sorted(found)


def test_no_module_imports_by_a_literal_string():
    """A module named in a string escapes the checks above and goes stale unnoticed when it moves (an
    import statement says the same thing and is checked)."""
    assert dynamic_imports('x = __import__("kit").ROOT\nimportlib.import_module("tuning.tune")\n') == \
        [(1, "kit"), (2, "tuning.tune")]
    found = [f"{m}: line {line} imports {name!r}" for m in sorted(MODULES)
             for line, name in dynamic_imports(FILES[m].read_text(encoding="utf-8"))]
    assert found == []


def test_the_cycle_finder_finds_a_circle():
    assert cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert cycle({"a": {"b"}, "b": set()}) is None


# --- private names stay inside their module (or their package) ---

def is_private(name: str) -> bool:
    return len(name) > 1 and name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def package_of(module: str, packages: set[str]) -> str | None:
    return module.split(".")[0] if "." in module or module in packages else None


def display(module: str, packages: set[str]) -> str:
    return f"{module}/__init__.py" if module in packages else module.replace(".", "/") + ".py"


def class_fields(tree: ast.AST) -> set[str]:
    """The private names the classes of a module define: methods, class attributes, `__slots__`
    and the `self._x` / `cls._x` attributes their methods set."""
    fields = set()
    for cls in (n for n in ast.walk(tree) if isinstance(n, ast.ClassDef)):
        for item in cls.body:
            if isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                fields.add(item.name)
            targets = item.targets if isinstance(item, ast.Assign) else [getattr(item, "target", None)]
            for target in targets:
                for name in ast.walk(target) if target else ():
                    if isinstance(name, ast.Name):
                        fields.add(name.id)
            if isinstance(item, ast.Assign) and any(getattr(t, "id", "") == "__slots__" for t in item.targets):
                fields.update(c.value for c in ast.walk(item.value) if isinstance(c, ast.Constant))
        for node in ast.walk(cls):
            if (isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store)
                    and isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")):
                fields.add(node.attr)
            elif (isinstance(node, ast.Call) and len(node.args) >= 2 and isinstance(node.args[1], ast.Constant)
                  and getattr(node.func, "attr", getattr(node.func, "id", "")) in ("setattr", "__setattr__")):
                fields.add(node.args[1].value)
    return {f for f in fields if isinstance(f, str) and is_private(f)}


def module_aliases(tree: ast.AST, modules: set[str]) -> dict[str, str]:
    """Local name -> the kit module it is bound to by an import statement."""
    aliases = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.asname and alias.name in modules:
                    aliases[alias.asname] = alias.name
                elif not alias.asname and alias.name.split(".")[0] in modules:
                    aliases[alias.name.split(".")[0]] = alias.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for alias in node.names:
                if f"{node.module}.{alias.name}" in modules:
                    aliases[alias.asname or alias.name] = f"{node.module}.{alias.name}"
    return aliases


def module_of(node: ast.AST, aliases: dict[str, str], modules: set[str]) -> str | None:
    """The kit module an expression names (`sim`, `backends.llm`), else None."""
    if isinstance(node, ast.Name):
        return aliases.get(node.id)
    if isinstance(node, ast.Attribute) and (outer := module_of(node.value, aliases, modules)):
        return f"{outer}.{node.attr}" if f"{outer}.{node.attr}" in modules else None
    return None


def crossings(sources: dict[str, str], packages: set[str]) -> list[str]:
    """Every use of another module's private name in `sources` (dotted module -> its text), as
    `user.py:LINE uses owner._name`; the files of one package may share theirs."""
    modules = set(sources)
    trees = {m: ast.parse(text) for m, text in sources.items()}
    fields = {m: class_fields(tree) for m, tree in trees.items()}

    def shares(user, owner):
        package = package_of(user, packages)
        return user == owner or package is not None and package == package_of(owner, packages)

    found = []
    for user, tree in sorted(trees.items()):
        aliases = module_aliases(tree, modules)
        own = set().union(*(fields[m] for m in modules if shares(user, m)))
        where = display(user, packages)
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module in modules:
                found += [(where, node.lineno, f"{node.module}.{a.name}") for a in node.names
                          if is_private(a.name) and not shares(user, node.module)]
            if not isinstance(node, ast.Attribute) or not is_private(node.attr):
                continue
            if owner := module_of(node.value, aliases, modules):
                if not shares(user, owner):
                    found.append((where, node.lineno, f"{owner}.{node.attr}"))
                continue
            if isinstance(node.value, ast.Name) and node.value.id in ("self", "cls") or node.attr in own:
                continue
            owners = [m for m in sorted(fields) if node.attr in fields[m] and not shares(user, m)]
            if owners:
                found.append((where, node.lineno, f"{owners[0]}.{node.attr}"))
    return [f"{where}:{line} uses {name}" for where, line, name in sorted(set(found))]


def test_no_module_uses_another_modules_private_names():
    sources = {m: path.read_text(encoding="utf-8") for m, path in FILES.items()}
    found = crossings(sources, PACKAGES)
    assert found == [], "private names used across modules:\n" + "\n".join(found)


OWNER = """
_LIMIT = 3
def _helper(): pass
class Box:
    __slots__ = ("_slot", "_items")
    _kind = 1
    def __init__(self):
        self._items = []
    def _peek(self):
        return self._items, self.__class__
"""
USER = """
import owner
import pkg.a as pa
from owner import _LIMIT, Box
def f(box, other):
    owner._helper()
    box._items.append(box._peek())
    box.__class__, other._mine, box._slot
    return Box._kind, pa._shared
class Mine:
    def __init__(self):
        self._mine = 1
"""
IN_PACKAGE = """
from pkg.a import _shared
from pkg import a
import owner
def g(x):
    return a._shared, x._peek(), owner._LIMIT
"""


def test_the_private_name_finder_finds_each_kind_of_crossing():
    sources = {"owner": OWNER, "user": USER, "pkg": "", "pkg.b": IN_PACKAGE,
               "pkg.a": "_shared = 1\nclass A:\n    def _peek(self): pass\n"}
    assert crossings(sources, {"pkg"}) == [
        "pkg/b.py:6 uses owner._LIMIT",          # a package's file shares its package's names, no one else's
        "user.py:4 uses owner._LIMIT",           # from M import _x
        "user.py:6 uses owner._helper",          # M._x
        "user.py:7 uses owner._items",           # a field another module's class sets
        "user.py:7 uses owner._peek",            # its private method
        "user.py:8 uses owner._slot",            # a __slots__ entry
        "user.py:9 uses owner._kind",            # a class attribute
        "user.py:9 uses pkg.a._shared",          # a package's file from outside the package
    ]                                            # not: dunders, self._x, a field the module defines itself


def test_the_root_stays_small():
    entries = sorted(SETUP["py-modules"]) + sorted(PACKAGES)
    assert len(entries) <= 25, f"{len(entries)} modules and packages at the root: {', '.join(entries)}"


def test_every_module_has_a_docstring():
    missing = [display(m, PACKAGES) for m, path in sorted(FILES.items())
               if not ast.get_docstring(ast.parse(path.read_text(encoding="utf-8")))]
    assert missing == []
