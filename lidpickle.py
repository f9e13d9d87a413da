"""`mldt import-lid`: the original LID/MLDT test pickles, for users who have them.

A pickle is a program, not data: loading an untrusted one with `pickle.load` can run any code.
The pickles are therefore read with `SafeUnpickler`, which builds only plain containers (dict,
list, tuple, set, frozenset), strings, bytes, numbers, booleans and None, and refuses every other
global (a class, a function, numpy) before anything is called.

The structure read (mldt-protocol.md 7.2): a list of dicts with `task_id`, `task_name`, `env_id`,
`init_rooms`, `init_graph` (`{'nodes': [...], 'edges': [...]}`, VirtualHome format) and
`task_goal` (`{0: goal, 1: goal}`, only agent 0's is used). As the paper's evaluation does, the
list is filtered to one apartment (`env_id == 1` by default) and a task's index in the filtered
list is the id the paper's test lists (`InDistributation.txt`, ...) use; our task ids end in it.
"""
from __future__ import annotations

import io
import json
import pickle
from pathlib import Path

from fetch import write_atomic
import sim

SAFE_GLOBALS = {("builtins", "set"), ("builtins", "frozenset"), ("__builtin__", "set"),
                ("__builtin__", "frozenset")}


class LidPickleError(ValueError):
    """A pickle that is unsafe, unreadable or not in the LID structure."""


class SafeUnpickler(pickle.Unpickler):
    """Unpickles plain containers and numbers only; any other global is refused."""

    def find_class(self, module: str, name: str):
        if (module, name) in SAFE_GLOBALS:
            return {"set": set, "frozenset": frozenset}[name]
        raise pickle.UnpicklingError(
            f"refused to load {module}.{name}: only plain containers and numbers are allowed")


def safe_load(data: bytes):
    """The object in a pickle, built by SafeUnpickler."""
    try:
        return SafeUnpickler(io.BytesIO(data)).load()
    except pickle.UnpicklingError as err:
        raise LidPickleError(f"unsafe or unreadable pickle: {err}") from None
    except (EOFError, ValueError, TypeError, KeyError, IndexError, AttributeError) as err:
        raise LidPickleError(f"not a readable pickle ({type(err).__name__}: {err})") from None


def convert(samples, stem: str, env_id: str = "1") -> list[dict]:
    """LID samples as the kit's task records (whole graph in `nodes`/`edges`, no layout)."""
    if not isinstance(samples, list):
        raise LidPickleError(f"expected a list of task dicts, found {type(samples).__name__}")
    records = []
    for pos, sample in enumerate(samples):
        try:
            if env_id != "all" and sample["env_id"] != int(env_id):
                continue
            graph, goal = sample["init_graph"], sample["task_goal"][0]
            nodes = [{"id": node["id"], "class_name": node["class_name"],
                      "category": node.get("category", ""),
                      "properties": list(node.get("properties") or ()),
                      "states": list(node.get("states") or ())} for node in graph["nodes"]]
            edges = [[e["from_id"], e["relation_type"], e["to_id"]] for e in graph["edges"]]
            goal = {str(k): int(n) for k, n in goal.items() if n > 0}
            task_id, task_name, env = sample["task_id"], sample["task_name"], sample["env_id"]
        except (KeyError, TypeError, AttributeError, ValueError) as err:
            raise LidPickleError(f"sample {pos} is not in the LID structure (mldt-protocol 7.2): "
                                 f"{type(err).__name__}: {err}") from None
        raw = {"nodes": nodes, "edges": [{"from_id": a, "relation_type": r, "to_id": b}
                                         for a, r, b in edges]}
        try:
            sim.Scene.from_graph(raw)
        except sim.SceneError as err:
            raise LidPickleError(f"sample {pos}: its graph does not load: "
                                 + "; ".join(err.problems[:5])) from None
        records.append({"dataset": stem, "edges": edges, "goal": goal,
                        "id": f"{stem}-{len(records):04d}", "layout": None,
                        "min_steps": sim.min_steps(raw, goal), "nodes": nodes, "seed": None,
                        "source": {"task_id": task_id, "task_name": task_name, "env_id": env,
                                   "position": pos},
                        "split": "test"})
    return records


def import_file(path: Path, out: Path | None = None, env_id: str = "1") -> tuple[int, Path]:
    """Convert FILE.p into a .jsonl task file (atomically written); returns (tasks, path)."""
    path = Path(path)
    if not path.is_file():
        raise LidPickleError(f"{path} does not exist")
    if env_id != "all" and not env_id.isdigit():
        raise LidPickleError(f"--env-id must be a number or 'all', not {env_id!r}")
    records = convert(safe_load(path.read_bytes()), path.stem.lower(), env_id)
    out = Path(out) if out else path.with_suffix(".jsonl")
    write_atomic(out, "".join(json.dumps(record, separators=(",", ":")) + "\n" for record in records))
    return len(records), out
