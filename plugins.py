"""Planner plugins: a student's planner loaded from FILE.py:Class or module:Class (`mldt eval --planner`).

Unlike grading a submission, which only reads data, `load_planner` IMPORTS AND RUNS the named code
with the user's rights (docs/grading.md says how to sandbox it). `plugin_identity` is what a run's
manifest records of a plugin, so that resuming a run with changed student code is refused.
"""
from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import re
import sys
import traceback
from pathlib import Path
from typing import Any


class PlannerLoadError(Exception):
    """A planner plugin could not be loaded; the message names the file, module or attribute."""


def _import_file(path: Path):
    if not path.is_file():
        raise PlannerLoadError(f"planner file not found: {path}")
    name = "mldt_planner_" + re.sub(r"\W", "_", path.stem)
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise PlannerLoadError(f"cannot import {path} as Python (is it a .py file?)")
    module = importlib.util.module_from_spec(spec)
    folder = str(path.resolve().parent)
    if folder not in sys.path:
        sys.path.append(folder)          # the student's helper modules, never ahead of the kit's
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except SyntaxError as err:
        del sys.modules[name]
        raise PlannerLoadError(f"{path}:{err.lineno}: syntax error: {err.msg}") from err
    except Exception as err:
        del sys.modules[name]
        where = traceback.extract_tb(err.__traceback__)[-1]
        raise PlannerLoadError(f"importing {path} failed: {type(err).__name__}: {err} "
                               f"(at {where.filename}:{where.lineno})") from err
    return module


def _import_module(name: str):
    if os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as err:
        if err.name and name.startswith(err.name):
            raise PlannerLoadError(f"no module named {name!r}: install it, run from the folder that "
                                   f"holds it, or give FILE.py:Class") from err
        raise PlannerLoadError(f"importing module {name!r} failed: {err}") from err
    except Exception as err:
        raise PlannerLoadError(f"importing module {name!r} failed: {type(err).__name__}: {err}") from err


def load_planner(spec: str):
    """The planner named by `spec`: `path/to/file.py:Class` or `package.module:Class`.

    This IMPORTS AND RUNS the named code with the user's rights (unlike grading a submission, which
    only reads data). A class is instantiated with no arguments; an object (a module-level instance)
    is used as it is. The result must have a `name` string and a `plan(task, backend)` method."""
    source, sep, attr = spec.rpartition(":")
    if not sep or not source or not attr:
        raise PlannerLoadError(f"planner {spec!r}: expected FILE.py:Class or module:Class")
    is_file = source.endswith(".py") or "/" in source or os.sep in source
    module = _import_file(Path(source)) if is_file else _import_module(source)
    obj: Any = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            classes = sorted(k for k, v in vars(module).items()
                             if isinstance(v, type) and v.__module__ == module.__name__)
            raise PlannerLoadError(f"{source} has no {attr!r}; it defines: {', '.join(classes) or 'no classes'}")
        obj = getattr(obj, part)
    if isinstance(obj, type):
        try:
            obj = obj()
        except Exception as err:
            raise PlannerLoadError(f"could not create {attr}() from {source}: {type(err).__name__}: {err} "
                                   f"(a planner class must be constructible with no arguments)") from err
    name = getattr(obj, "name", None)
    if not isinstance(name, str) or not name.strip():
        raise PlannerLoadError(f"{spec}: the planner lacks a `name` (a non-empty string attribute)")
    if not callable(getattr(obj, "plan", None)):
        raise PlannerLoadError(f"{spec}: the planner lacks a `plan(task, backend)` method")
    return obj


def plugin_identity(planner) -> dict:
    """What a run's manifest should record of a plugin planner: its name, class and the sha256 of
    its source file (so that resuming a run with changed student code can be refused)."""
    cls = type(planner)
    path = getattr(sys.modules.get(cls.__module__), "__file__", None)
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest() if path and Path(path).is_file() else None
    return {"name": planner.name, "class": cls.__qualname__, "source": Path(path).name if path else None,
            "source_sha256": digest}
