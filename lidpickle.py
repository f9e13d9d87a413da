"""`mldt import-lid`: the original LID/MLDT test pickles, for users who have them.

A pickle is a program, not data: loading an untrusted one with `pickle.load` can run any code.
The pickles are therefore read with `SafeUnpickler`, which builds only plain containers (dict,
list, tuple, set, frozenset), strings, bytes, numbers, booleans and None, and refuses every other
global (a class, a function, numpy) before anything is called. It is the pure-Python unpickler
(`pickle._Unpickler`, a few MB/s): its memo is a dict, so a forged memo index cannot make it
allocate gigabytes as the C one does. What it built is then walked once, without recursion, and
refused if it holds more than `max_items(file size)` references or nests deeper than MAX_DEPTH:
a few KB of shared references (a "pickle bomb") would otherwise expand without bound when
converted. Every converted task is checked as `mldt eval` loads a task (datagen.record_to_task).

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
import sys
from pathlib import Path

import datagen
from kit import write_atomic
import oracle

SAFE_GLOBALS = {("builtins", "set"), ("builtins", "frozenset"), ("__builtin__", "set"),
                ("__builtin__", "frozenset")}


class LidPickleError(ValueError):
    """A pickle that is unsafe, unreadable or not in the LID structure."""


MAX_DEPTH = 32                 # the LID structure nests about 8 deep (sample, graph, nodes, node, transform)
ITEMS_PER_BYTE = 4             # a plain pickle spends at least a byte per reference (most go to strings)


class SafeUnpickler(pickle._Unpickler):
    """Unpickles plain containers and numbers only; any other global is refused."""

    def find_class(self, module: str, name: str):
        if (module, name) in SAFE_GLOBALS:
            return {"set": set, "frozenset": frozenset}[name]
        raise pickle.UnpicklingError(
            f"refused to load {module}.{name}: only plain containers and numbers are allowed")


def safe_load(data: bytes):
    """The object in a pickle, built by SafeUnpickler and checked by `check_shape`."""
    try:
        obj = SafeUnpickler(io.BytesIO(data)).load()
    except pickle.UnpicklingError as err:
        raise LidPickleError(f"unsafe or unreadable pickle: {err}") from None
    except Exception as err:       # nothing but containers is built, so any failure means bad bytes
        raise LidPickleError(f"not a readable pickle ({type(err).__name__}: {err})") from None
    check_shape(obj, max_items(len(data)))
    return obj


def max_items(size: int) -> int:
    return 1_000_000 + ITEMS_PER_BYTE * size


def check_shape(obj, limit: int, max_depth: int = MAX_DEPTH) -> None:
    """A LidPickleError where `obj`, walked as a tree (a shared object counted at every reference),
    holds more than `limit` items or nests deeper than `max_depth`."""
    stack, items = [(obj, 0)], 0
    while stack:
        value, depth = stack.pop()
        items += 1
        if items > limit:
            raise LidPickleError(f"the pickle expands to more than {limit:,} items (shared references "
                                 "repeated without end, a 'pickle bomb'); refused")
        if isinstance(value, dict):
            children = [*value.keys(), *value.values()]
        elif isinstance(value, (list, tuple, set, frozenset)):
            children = value
        else:
            continue
        if children and depth + 1 > max_depth:
            raise LidPickleError(f"the pickle nests containers more than {max_depth} deep (the LID "
                                 "structure needs about 8); refused")
        stack.extend((child, depth + 1) for child in children)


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
            if not isinstance(task_id, (int, str)) or not isinstance(task_name, str) or not isinstance(env, int):
                raise TypeError("task_id must be an int or a string, task_name a string, env_id an int")
        except (KeyError, TypeError, AttributeError, ValueError) as err:
            raise LidPickleError(f"sample {pos} is not in the LID structure (mldt-protocol 7.2): "
                                 f"{type(err).__name__}: {err}") from None
        raw = {"nodes": nodes, "edges": [{"from_id": a, "relation_type": r, "to_id": b} for a, r, b in edges]}
        record = {"dataset": stem, "edges": edges, "goal": goal, "id": f"{stem}-{len(records):04d}",
                  "layout": None, "min_steps": 0, "nodes": nodes, "seed": None,
                  "source": {"task_id": task_id, "task_name": task_name, "env_id": env, "position": pos},
                  "split": "test"}
        try:
            task = datagen.record_to_task(record)          # the checks `mldt eval` makes of a task
        except datagen.DataError as err:
            raise LidPickleError(f"sample {pos} (task_id {task_id!r}): {err}") from None
        record["min_steps"] = oracle.min_steps(raw, task.goal)
        records.append(record)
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
    try:
        text = "".join(json.dumps(record, separators=(",", ":")) + "\n" for record in records)
    except ValueError as err:                 # e.g. an id of more than 4300 digits
        raise LidPickleError(f"the tasks cannot be written as JSON ({err})") from None
    write_atomic(out, text)
    return len(records), out


def register(subparsers) -> None:
    lid = subparsers.add_parser("import-lid", help="convert a LID/MLDT test pickle to the kit's "
                                                   "task format (restricted unpickler)")
    lid.add_argument("pickle", type=Path, metavar="FILE.p")
    lid.add_argument("--out", type=Path, help="output .jsonl (default: beside FILE.p)")
    lid.add_argument("--env-id", default="1", help="keep tasks of this apartment only, as the "
                     "paper does (default 1; 'all' keeps every task)")
    lid.set_defaults(run=_cmd_import_lid)


def _cmd_import_lid(args) -> int:
    try:
        count, out = import_file(args.pickle, args.out, args.env_id)
    except LidPickleError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {count} tasks to {out}")
    return 0
