"""Shared helpers of the test suite: small hand-made scenes and tasks, LID-like random scenes, a
scripted backend that answers perfectly, the test tiers' marks, the shipped tasks loaded once, and
the command-line runner.

Test modules import them by name (`from conftest import TASKS, reference_backend`); pytest puts this
folder on sys.path before it collects them.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import shutil
import struct
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import pytest

import fetch
import course
import datagen
import grade
from backends import llm
import mldt
import oracle
import sim
from backends import transcripts
# --- tiny tasks, and a backend that answers them perfectly ----------------------------------------

def node(node_id, cls, category, properties=(), states=()):
    return {"id": node_id, "class_name": cls, "category": category, "properties": list(properties),
            "states": list(states)}


def tiny_task(index: int, dataset: str = "indistribution") -> sim.Task:
    """A kitchen with a table and a closed fridge and index + 1 milks: even tasks put the milks from
    the fridge on the table, odd tasks put them from the table into the fridge and close it."""
    milks = list(range(300, 301 + index))
    nodes = [node(1, "character", "Characters"), node(10, "kitchen", "Rooms"),
             node(123, "kitchentable", "Furniture", ["SURFACES"]),
             node(149, "fridge", "Appliances", ["CAN_OPEN", "CONTAINERS", "HAS_SWITCH"], ["CLOSED", "OFF"])]
    nodes += [node(m, "milk", "Food", ["GRABBABLE", "DRINKABLE", "POURABLE", "MOVABLE"]) for m in milks]
    edges = [{"from_id": i, "relation_type": "INSIDE", "to_id": 10} for i in (1, 123, 149)]
    for m in milks:
        if index % 2:
            edges += [{"from_id": m, "relation_type": "INSIDE", "to_id": 10},
                      {"from_id": m, "relation_type": "ON", "to_id": 123}]
        else:
            edges.append({"from_id": m, "relation_type": "INSIDE", "to_id": 149})
    graph = {"nodes": nodes, "edges": edges}
    goal = {"on_milk_123": index + 1} if index % 2 == 0 else {"inside_milk_149": index + 1, "closed_149": 1}
    return sim.Task(task_id=f"t{index:03d}", dataset=dataset, scene=sim.Scene.from_graph(graph), goal=goal,
                    min_steps=oracle.min_steps(graph, goal), meta={})


TASKS = [tiny_task(i) for i in range(6)]


SETTINGS = {"dataset": "indistribution", "method": "embodied", "demos": 0, "rules": "mldt",
            "rule_options": sorted(sim.DEFAULT_OPTIONS["mldt"]), "limit": None}


def reference_backend(tasks, method="embodied", broken=()):
    """A scripted backend that gives the perfect answer to every call, except for tasks in `broken`."""
    answers = {}
    for task in tasks:
        for _, prompt, answer in mldt.reference_outputs(task, method):
            answers[prompt] = "" if task.task_id in broken else answer
    return llm.ScriptedBackend(answers)


# --- the real default model -----------------------------------------------------------------------

MODEL = fetch.MODELS[fetch.DEFAULT_MODEL]


# A test that loads a real model is marked `model` (`@needs_model`, or pytestmark), one that runs the
# whole pipeline or replays a whole shipped row `e2e`, one that needs the VirtualHome wheels `make peers`
# fetches `peers`: `make test-fast` deselects all three, and MLDT_TEST_FAST=1 (which it sets) makes any
# unmarked test that loads a model fail, so the fast tier stays model-free. A `model` test skips where
# the default model is not fetched.
needs_model = pytest.mark.model
_MODEL_MISSING = fetch.verify(MODEL) is not None


# Fixtures that load a real model, start a model server or copy the model's file (tests/test_foundation.py,
# whose fetch of a truncated one downloads it again): a test using one is a `model` test.
MODEL_FIXTURES = {"server_url", "local", "pair", "base", "gemma", "models_copy"}
# The fixture that fetches VirtualHome's own executor into .peers/ (tests/test_vh_peers.py): `peers`.
PEERS_FIXTURES = {"peers"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        fixtures = set(getattr(item, "fixturenames", ()))
        if MODEL_FIXTURES & fixtures:
            item.add_marker(pytest.mark.model)
        if PEERS_FIXTURES & fixtures:
            item.add_marker(pytest.mark.peers)
        if _MODEL_MISSING and item.get_closest_marker("model"):
            item.add_marker(pytest.mark.skip(reason="default model missing: run `make model`"))
    if os.environ.get("PYTEST_XDIST_WORKER"):
        # `make test` hands whole modules to its xdist workers (each module's fixtures, a loaded model
        # or a replayed row, set up once) in this order (--no-loadscope-reorder): the modules with
        # model, peers or e2e tests first, the quick ones last, to fill in while the last slow one runs
        slow = {item.path for item in items if any(item.get_closest_marker(m) for m in ("model", "peers", "e2e"))}
        items.sort(key=lambda item: item.path not in slow)


@pytest.fixture(autouse=True, scope="session")
def _fast_tier_loads_no_model():
    if not os.environ.get("MLDT_TEST_FAST"):
        yield
        return
    original = llm.LlamaBackend._load

    def refuse(self, *args, **kwargs):
        raise AssertionError("this test loads a real model: mark it `model` (tests/conftest.py, needs_model)")

    llm.LlamaBackend._load = refuse
    try:
        yield
    finally:
        llm.LlamaBackend._load = original


# --- the shipped tasks, loaded once ---------------------------------------------------------------

@pytest.fixture(scope="session")
def train_tasks() -> tuple:
    """The 2,000 tasks of data/'s training split (seconds to load; tests only read them)."""
    return tuple(datagen.load_tasks("train", "train"))


@pytest.fixture(scope="session")
def test_sets() -> dict:
    """The 100 test tasks of each of data/'s four sets, by set (a tenth of a second a set)."""
    return {dataset: tuple(datagen.load_tasks(dataset)) for dataset in datagen.DATASETS}


# --- the command line -----------------------------------------------------------------------------

def mldt_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="mldt")
    course.register(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.run(args)


def write_lines(path: Path, rows) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows), encoding="utf-8")
    return path


# --- a hand-made apartment with the paper's furniture ids -----------------------------------------

_FURNITURE = {  # id: (class, room, properties, states)
    123: ("kitchentable", 50, ["SURFACES"], []),
    143: ("sink", 50, ["RECIPIENT", "CONTAINERS"], []),
    149: ("fridge", 50, ["CAN_OPEN", "HAS_SWITCH", "CONTAINERS"], ["CLOSED", "OFF"]),
    150: ("stove", 50, ["SURFACES", "CAN_OPEN", "HAS_SWITCH", "CONTAINERS"], ["CLOSED", "OFF"]),
    152: ("dishwasher", 50, ["CAN_OPEN", "HAS_SWITCH", "CONTAINERS"], ["CLOSED", "OFF"]),
    158: ("microwave", 50, ["CAN_OPEN", "HAS_SWITCH", "CONTAINERS"], ["CLOSED", "OFF"]),
    60: ("kitchencounter", 50, ["SURFACES"], []),
    190: ("bed", 185, ["SURFACES"], []),
    270: ("coffeetable", 262, ["SURFACES"], []),
    222: ("cabinet", 262, ["SURFACES", "CAN_OPEN", "CONTAINERS"], ["CLOSED"]),
    **{i: ("kitchencabinet", 50, ["SURFACES", "CAN_OPEN", "CONTAINERS"], ["CLOSED"]) for i in range(126, 134)},
}


_ROOMS = {50: "kitchen", 185: "bedroom", 262: "livingroom"}


_SURFACE_OF_ROOM = {50: 60, 185: 190, 262: 270}


def apartment(objects: list[tuple[int, str, int]]) -> sim.Scene:
    """A scene with the paper's fixed furniture ids and `objects` as (id, class, parent): a parent
    room puts the object on that room's table or counter; a container puts it INSIDE the container
    and (as raw VirtualHome graphs do) INSIDE its room as well."""
    nodes = [{"id": i, "class_name": c, "category": "Rooms", "properties": [], "states": []}
             for i, c in _ROOMS.items()]
    nodes.append({"id": 1, "class_name": "character", "category": "Characters", "properties": [],
                  "states": []})
    edges = [{"from_id": 1, "relation_type": "INSIDE", "to_id": 50}]
    for i, (cls, room, props, states) in _FURNITURE.items():
        nodes.append({"id": i, "class_name": cls, "category": "Furniture", "properties": props,
                      "states": list(states)})
        edges.append({"from_id": i, "relation_type": "INSIDE", "to_id": room})
    for i, cls, parent in objects:
        nodes.append({"id": i, "class_name": cls, "category": "Props",
                      "properties": ["GRABBABLE", "MOVABLE"], "states": []})
        if parent in _ROOMS:
            edges.append({"from_id": i, "relation_type": "INSIDE", "to_id": parent})
            edges.append({"from_id": i, "relation_type": "ON", "to_id": _SURFACE_OF_ROOM[parent]})
        else:
            edges.append({"from_id": i, "relation_type": "INSIDE", "to_id": parent})
            edges.append({"from_id": i, "relation_type": "INSIDE", "to_id": _FURNITURE[parent][1]})
    return sim.Scene.from_graph({"nodes": nodes, "edges": edges})


# --- LID-like random scenes and goals, seeded -----------------------------------------------------

ROOMS = ("kitchen", "livingroom", "bedroom", "bathroom")


FURNITURE = {   # class: (room, properties, states)
    "kitchentable": ("kitchen", ["SURFACES", "MOVABLE"], []),
    "kitchencounter": ("kitchen", ["SURFACES"], ["CLEAN"]),
    "sink": ("kitchen", ["RECIPIENT", "CONTAINERS"], ["CLEAN"]),
    "fridge": ("kitchen", ["CAN_OPEN", "HAS_SWITCH", "CONTAINERS", "HAS_PLUG"], ["CLOSED", "OFF", "PLUGGED_IN"]),
    "dishwasher": ("kitchen", ["CAN_OPEN", "HAS_SWITCH", "CONTAINERS"], ["CLOSED", "OFF"]),
    "stove": ("kitchen", ["SURFACES", "CAN_OPEN", "HAS_SWITCH", "CONTAINERS"], ["CLOSED", "OFF"]),
    "microwave": ("kitchen", ["CAN_OPEN", "HAS_SWITCH", "CONTAINERS", "HAS_PLUG"], ["CLOSED", "OFF", "PLUGGED_IN"]),
    "kitchencabinet": ("kitchen", ["SURFACES", "CAN_OPEN", "CONTAINERS"], ["CLOSED"]),
    "coffeetable": ("livingroom", ["SURFACES", "MOVABLE"], ["CLEAN"]),
    "sofa": ("livingroom", ["SURFACES", "SITTABLE", "LIEABLE", "MOVABLE"], ["CLEAN"]),
    "cabinet": ("livingroom", ["SURFACES", "CAN_OPEN", "CONTAINERS"], ["CLOSED"]),
    "bed": ("bedroom", ["SURFACES", "SITTABLE", "LIEABLE"], []),
    "nightstand": ("bedroom", ["SURFACES", "CAN_OPEN", "CONTAINERS"], ["CLOSED"]),
    "bathroomcabinet": ("bathroom", ["SURFACES", "CAN_OPEN", "CONTAINERS"], ["CLOSED"]),
}


OBJECTS = {
    "plate": ["SURFACES", "GRABBABLE", "RECIPIENT", "MOVABLE"],
    "cutleryfork": ["GRABBABLE", "MOVABLE"],
    "wineglass": ["GRABBABLE", "RECIPIENT", "POURABLE", "MOVABLE"],
    "waterglass": ["GRABBABLE", "RECIPIENT", "POURABLE", "MOVABLE"],
    "pancake": ["GRABBABLE", "EATABLE", "CUTTABLE", "MOVABLE"],
    "poundcake": ["GRABBABLE", "EATABLE", "MOVABLE"],
    "cupcake": ["GRABBABLE", "EATABLE", "MOVABLE"],
    "chicken": ["GRABBABLE", "MOVABLE"],
    "milk": ["GRABBABLE", "DRINKABLE", "POURABLE", "CAN_OPEN", "MOVABLE"],
}


SURFACES = ("kitchentable", "kitchencounter", "coffeetable", "sofa", "bed")


CONTAINERS = ("fridge", "dishwasher", "stove", "microwave", "kitchencabinet", "cabinet", "nightstand")


TARGETS = {"kitchentable": "on", "sink": "on", "fridge": "in", "dishwasher": "in", "stove": "in",
           "microwave": "in"}


def make_graph(rng: random.Random, n_objects: int = 12, cabinets: int = 3, contained: float = 0.6) -> dict:
    """A LID-like scene graph: returns the raw VirtualHome dict."""
    nodes, edges = [], []

    def node(cls, category, props=(), states=()):
        nid = len(nodes) + 1
        nodes.append({"id": nid, "class_name": cls, "category": category, "properties": list(props),
                      "states": list(states), "prefab_name": None, "bounding_box": None})
        return nid

    def edge(a, rel, b):
        edges.append({"from_id": a, "relation_type": rel, "to_id": b})

    room = {name: node(name, "Rooms") for name in ROOMS}
    char = node("character", "Characters")
    edge(char, "INSIDE", room[rng.choice(ROOMS)])
    furniture: dict[str, list[int]] = {}
    for cls, (where, props, states) in FURNITURE.items():
        for _ in range(cabinets if cls == "kitchencabinet" else 1):
            fid = node(cls, "Furniture" if "SWITCH" not in "".join(props) else "Appliances", props, states)
            edge(fid, "INSIDE", room[where])
            furniture.setdefault(cls, []).append(fid)
    by_room: dict[str, list[int]] = {}
    for cls, ids in furniture.items():
        by_room.setdefault(FURNITURE[cls][0], []).extend(ids)
    for ids in by_room.values():            # some furniture-furniture proximity
        for a, b in zip(ids, ids[1:]):
            if rng.random() < 0.5:
                edge(a, "CLOSE", b)
                edge(b, "CLOSE", a)
    classes = list(OBJECTS)
    for k in range(n_objects):
        cls = classes[k % len(classes)] if k < len(classes) else rng.choice(classes)
        oid = node(cls, "placable_objects", OBJECTS[cls], ["CLOSED"] if cls == "milk" else [])
        if rng.random() < contained:
            holder = rng.choice(furniture[rng.choice(CONTAINERS)])
            edge(oid, "INSIDE", room[_room_of_furniture(holder, furniture)])
            edge(oid, "INSIDE", holder)
        else:
            holder = rng.choice(furniture[rng.choice(SURFACES)])
            edge(oid, "INSIDE", room[_room_of_furniture(holder, furniture)])
            edge(oid, "ON", holder)
        edge(oid, "CLOSE", holder)
        edge(holder, "CLOSE", oid)
    return {"nodes": nodes, "edges": edges}


def _room_of_furniture(fid: int, furniture: dict) -> str:
    return next(FURNITURE[cls][0] for cls, ids in furniture.items() if fid in ids)


def make_goal(rng: random.Random, graph: dict, max_targets: int = 3, max_count: int = 3) -> dict:
    """A LID-style goal: 1..max_targets targets, each with one or two object classes, distinct classes."""
    by_class: dict[str, list[int]] = {}
    for n in graph["nodes"]:
        by_class.setdefault(n["class_name"], []).append(n["id"])
    at = {(e["from_id"], e["to_id"]) for e in graph["edges"] if e["relation_type"] in ("ON", "INSIDE")}
    free_classes = [c for c in OBJECTS if c in by_class]
    rng.shuffle(free_classes)
    goal: dict[str, int] = {}
    targets = rng.sample(sorted(TARGETS), rng.randint(1, max_targets))
    for tcls in targets:
        tid = by_class[tcls][0]
        rel = TARGETS[tcls]
        if tcls in ("fridge", "dishwasher", "stove", "microwave"):
            goal[f"closed_{tid}"] = 1
            if tcls != "fridge":
                goal[f"turnon_{tid}"] = 1
        for _ in range(rng.randint(1, 2)):
            if not free_classes:
                break
            ocls = free_classes.pop()
            avail = [o for o in by_class[ocls] if (o, tid) not in at]
            if not avail:
                continue
            key = f"{'inside' if rel == 'in' else 'on'}_{ocls}_{tid}"
            goal[key] = rng.randint(1, min(max_count, len(avail)))
    if not any(k.startswith(("on_", "inside_")) for k in goal):
        return make_goal(rng, graph, max_targets, max_count)
    return goal


def small_graph() -> dict:
    """A hand-made two-room scene with one node for every kind of rule the tests exercise."""
    spec = [  # id, class, category, properties, states, room, (relation, holder) or None
        (1, "kitchen", "Rooms", [], [], None, None),
        (2, "livingroom", "Rooms", [], [], None, None),
        (3, "character", "Characters", [], [], 2, None),
        (10, "kitchentable", "Furniture", ["SURFACES"], [], 1, None),
        (11, "fridge", "Appliances", ["CAN_OPEN", "HAS_SWITCH", "CONTAINERS"], ["CLOSED", "OFF"], 1, None),
        (12, "microwave", "Appliances", ["CAN_OPEN", "HAS_SWITCH", "CONTAINERS", "HAS_PLUG"],
         ["CLOSED", "OFF", "PLUGGED_IN"], 1, None),
        (13, "sink", "Furniture", ["RECIPIENT", "CONTAINERS"], [], 1, None),
        (14, "coffeetable", "Furniture", ["SURFACES"], [], 2, None),
        (15, "cabinet", "Furniture", ["SURFACES", "CAN_OPEN", "CONTAINERS"], ["CLOSED"], 2, None),
        (16, "bookshelf", "Furniture", ["SURFACES", "CAN_OPEN", "CONTAINERS"], ["OPEN"], 2, None),
        (20, "plate", "placable_objects", ["SURFACES", "GRABBABLE", "RECIPIENT"], [], 2, ("ON", 14)),
        (21, "chicken", "placable_objects", ["GRABBABLE"], [], 1, ("INSIDE", 11)),
        (22, "cupcake", "placable_objects", ["GRABBABLE", "EATABLE"], [], 2, ("INSIDE", 15)),
        (23, "wineglass", "placable_objects", ["GRABBABLE", "RECIPIENT", "POURABLE"], [], 2, ("ON", 14)),
        (24, "poundcake", "placable_objects", ["GRABBABLE", "EATABLE"], [], 1, ("ON", 10)),
        (25, "pancake", "placable_objects", ["GRABBABLE", "EATABLE", "CUTTABLE"], [], 1, ("ON", 10)),
        (26, "cutleryknife", "placable_objects", ["GRABBABLE"], [], 1, ("ON", 10)),
        (27, "juice", "placable_objects", ["GRABBABLE", "DRINKABLE", "POURABLE"], [], 1, ("ON", 10)),
        (28, "book", "placable_objects", ["GRABBABLE", "READABLE"], [], 2, ("ON", 14)),
        (29, "milk", "placable_objects", ["GRABBABLE", "DRINKABLE"], [], 2, ("INSIDE", 16)),
        (30, "sofa", "Furniture", ["SITTABLE", "LIEABLE", "SURFACES"], [], 2, None),
        (31, "tv", "Electronics", ["LOOKABLE", "HAS_SWITCH", "HAS_PLUG"], ["OFF", "PLUGGED_IN"], 2, None),
        (32, "shirt", "Clothes", ["CLOTHES", "GRABBABLE"], [], 2, ("ON", 30)),
        (33, "lamp", "Lamps", ["HAS_SWITCH", "HAS_PLUG"], ["ON", "PLUGGED_OUT"], 2, None),
        (34, "woman", "Characters", ["PERSON"], [], 2, None),
        (35, "box", "Props", ["MOVABLE"], [], 2, None),
        (36, "towel", "placable_objects", ["GRABBABLE"], ["DIRTY"], 2, ("ON", 30)),
        (37, "chair", "Furniture", ["SITTABLE"], [], 2, None),
        (38, "keyboard", "Electronics", ["GRABBABLE"], [], 2, ("ON", 14)),
        (39, "hand", "Body", ["BODY_PART"], [], 2, None),
    ]
    nodes, edges = [], []
    for nid, cls, cat, props, states, room, holder in spec:
        nodes.append({"id": nid, "class_name": cls, "category": cat, "properties": props, "states": states})
        if room is not None:
            edges.append({"from_id": nid, "relation_type": "INSIDE", "to_id": room})
        if holder is not None:
            edges.append({"from_id": nid, "relation_type": holder[0], "to_id": holder[1]})
            edges.append({"from_id": nid, "relation_type": "CLOSE", "to_id": holder[1]})
            edges.append({"from_id": holder[1], "relation_type": "CLOSE", "to_id": nid})
    edges.append({"from_id": 30, "relation_type": "FACING", "to_id": 31})
    edges.append({"from_id": 14, "relation_type": "CLOSE", "to_id": 30})
    edges.append({"from_id": 30, "relation_type": "CLOSE", "to_id": 14})
    return {"nodes": nodes, "edges": edges}


# --- the plan of issue 32's defect 11 (task indistribution-0005): two plates, each put on the other -

DEFECT_11 = ["[walk] <cabinet> (51)", "[open] <cabinet> (51)", "[walk] <plate> (80)", "[grab] <plate> (80)",
             "[walk] <plate> (81)", "[grab] <plate> (81)", "[putback] <plate> (81) <plate> (80)",
             "[putback] <plate> (80) <plate> (81)"]


# --- another process holding a run directory's lock ----------------------------------------------

@contextlib.contextmanager
def held_lock(run_dir: Path):
    """Another process holds the lock of `run_dir` (an evaluation running there) meanwhile."""
    pytest.importorskip("fcntl")
    run_dir.mkdir(parents=True, exist_ok=True)
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import fcntl, time
        handle = open({str(run_dir / '.lock')!r}, "a")
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        print("locked", flush=True)
        time.sleep(60)
    """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        yield
    finally:
        holder.kill()
        holder.wait()


def transcript_store(tmp_path: Path, identity: dict, entries) -> "transcripts.TranscriptStore":
    """A store at tmp_path/t.jsonl.gz holding, for `identity`, one completion (max_tokens 64) per entry
    (prompt, text, finish_reason, until or None)."""
    store = transcripts.TranscriptStore(tmp_path / "t.jsonl.gz")
    ident_id = store.add_identity(identity)
    for prompt, text, reason, until in entries:
        key = llm.transcript_key(identity, prompt, 64, (), None, until)
        store.add(key, ident_id, prompt, 64, (), None, llm.Completion(text, 3, 40, 1.5, reason, key))
    return store


# --- a real browser, for the pages (report.html, mldt trace --html) ------------------------------

def png_pixels(data: bytes) -> tuple[int, int, int, list[bytes]]:
    """Decode an 8-bit RGB/RGBA PNG (what Chromium writes): width, height, channels, rows."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, header = 8, b"", None
    while pos < len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        chunk = data[pos + 8:pos + 8 + length]
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", chunk)
        elif kind == b"IDAT":
            idat += chunk
        pos += 12 + length
    width, height, depth, color = header[:4]
    assert depth == 8 and color in (2, 6)
    channels = 3 if color == 2 else 4
    raw, stride, rows, previous = zlib.decompress(idat), width * channels, [], bytearray(width * channels)
    for y in range(height):
        kind, line = raw[y * (stride + 1)], bytearray(raw[y * (stride + 1) + 1:(y + 1) * (stride + 1)])
        for i in range(stride):
            a = line[i - channels] if i >= channels else 0
            b, c = previous[i], previous[i - channels] if i >= channels else 0
            if kind == 1:
                line[i] = (line[i] + a) & 255
            elif kind == 2:
                line[i] = (line[i] + b) & 255
            elif kind == 3:
                line[i] = (line[i] + (a + b) // 2) & 255
            elif kind == 4:
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                line[i] = (line[i] + (a if pa <= pb and pa <= pc else b if pb <= pc else c)) & 255
        rows.append(bytes(line))
        previous = line
    return width, height, channels, rows


def chromium() -> str | None:
    return next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")
                 if shutil.which(n)), None)
