"""Planner plugins (plugins.load_planner): FILE.py:Class and module:Class, with clear errors.

Unlike a submission, a plugin is code and is run: these tests show both that it runs and that every
way of getting the spec wrong gives a message naming what is wrong."""
from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import pytest

from plugins import PlannerLoadError, load_planner, plugin_identity

PLANNER = """
class Planner:
    name = "student"
    def plan(self, task, backend):
        return []
"""


@pytest.fixture(autouse=True)
def isolated_imports(monkeypatch):
    """Each test gets its own sys.path and forgets the modules it imported."""
    monkeypatch.setattr(sys, "path", list(sys.path))
    before = set(sys.modules)
    yield
    for name in set(sys.modules) - before:
        del sys.modules[name]


def source(tmp_path: Path, text: str, name: str = "student.py") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


def test_file_class_is_loaded_and_instantiated(tmp_path):
    planner = load_planner(f"{source(tmp_path, PLANNER)}:Planner")
    assert planner.name == "student" and planner.plan(None, None) == []


def test_loading_runs_the_students_code(tmp_path):
    marker = tmp_path / "ran"
    path = source(tmp_path, PLANNER + f"\nopen({str(marker)!r}, 'w').close()\n")
    load_planner(f"{path}:Planner")
    assert marker.exists()        # docs/grading.md's warning is not hypothetical


def test_students_helper_modules_next_to_the_file_import(tmp_path):
    source(tmp_path, "def answer():\n    return ['[walk] <kitchen> (1)']\n", "student_helpers.py")
    path = source(tmp_path, """
        import student_helpers
        class Planner:
            name = "helped"
            def plan(self, task, backend):
                return student_helpers.answer()
        """)
    assert load_planner(f"{path}:Planner").plan(None, None) == ["[walk] <kitchen> (1)"]
    assert sys.path.index(str(tmp_path)) > 0       # appended: never shadows the kit's modules


def test_module_instance_and_dotted_attribute(tmp_path):
    path = source(tmp_path, PLANNER + textwrap.dedent("""
        class Outer:
            class Inner(Planner):
                name = "inner"
        ready = Planner()
        ready.name = "ready-made"
        """))
    assert load_planner(f"{path}:ready").name == "ready-made"
    assert load_planner(f"{path}:Outer.Inner").name == "inner"


def test_module_spec_imports_from_the_current_folder(tmp_path, monkeypatch):
    source(tmp_path, PLANNER, "course_planner_mod.py")
    monkeypatch.chdir(tmp_path)
    assert load_planner("course_planner_mod:Planner").name == "student"


@pytest.mark.parametrize("spec, fragment", [
    ("nocolon", "expected FILE.py:Class or module:Class"),
    ("file.py:", "expected FILE.py:Class or module:Class"),
    (":Planner", "expected FILE.py:Class or module:Class"),
    ("missing_dir/absent.py:Planner", "planner file not found"),
    ("no_such_module_xyz:Planner", "no module named 'no_such_module_xyz'"),
])
def test_bad_specs(spec, fragment):
    with pytest.raises(PlannerLoadError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        load_planner(spec)


@pytest.mark.parametrize("text, attr, fragment", [
    ("class Planner:\n    name = 'x'\n    def plan(self, task, backend:\n        pass\n", "Planner",
     "student.py:3: syntax error"),
    ("import no_such_dependency_xyz\n", "Planner", "ModuleNotFoundError"),
    ("raise RuntimeError('boom')\n", "Planner", "RuntimeError: boom (at "),
    (PLANNER + "class Other:\n    pass\n", "Plannr", "has no 'Plannr'; it defines: Other, Planner"),
    ("class Planner:\n    name = 'x'\n    def __init__(self, model):\n        pass\n"
     "    def plan(self, task, backend):\n        pass\n", "Planner", "constructible with no arguments"),
    ("class Planner:\n    name = 'x'\n", "Planner", "lacks a `plan(task, backend)` method"),
    ("class Planner:\n    def plan(self, task, backend):\n        pass\n", "Planner", "lacks a `name`"),
    ("class Planner:\n    name = 3\n    def plan(self, task, backend):\n        pass\n", "Planner",
     "lacks a `name`"),
    ("class Planner:\n    name = 'x'\n    plan = 'not callable'\n", "Planner", "lacks a `plan"),
])
def test_bad_plugins_say_what_is_wrong(tmp_path, text, attr, fragment):
    path = source(tmp_path, text)
    with pytest.raises(PlannerLoadError) as caught:
        load_planner(f"{path}:{attr}")
    assert fragment in str(caught.value)


def test_a_failed_import_leaves_no_half_module(tmp_path):
    path = source(tmp_path, "x = 1\nraise ValueError('half')\n", "halfway.py")
    with pytest.raises(PlannerLoadError):
        load_planner(f"{path}:x")
    assert not any(name.endswith("halfway") for name in sys.modules)


def test_plugin_identity_follows_the_source(tmp_path):
    import hashlib
    path = source(tmp_path, PLANNER)
    identity = plugin_identity(load_planner(f"{path}:Planner"))
    assert identity == {"name": "student", "class": "Planner", "source": "student.py",
                        "source_sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
