"""The kit's data: procedural apartments, the four test sets, the training split, Table 1.

The original LID/MLDT pickles sit behind dead links and carry no licence, so the kit builds its own,
following their construction (reference: mldt-protocol.md sections 6 and 7):

* 16 apartments (`data/scenes/<layout>.json`, built by apartments.py) in VirtualHome's graph
  shape; 10 are used for training and In-Distribution, 6 are held out for NovelScenes.
* Tasks: per task, objects of the paper's nine classes plus distractors are placed in the
  apartment (about three quarters inside containers, the rest on surfaces), and a goal is drawn from
  the paper's grammar and statistics. One JSON line per task (`data/tasks/<set>.jsonl`) holds the
  task's objects (id and class; `data/classes.json` gives each class's VirtualHome category,
  properties and default states) and their edges, the goal, min-steps and the seed.
* NovelTasks goals each hold a predicate outside the training vocabulary; LongTasks are built from
  the three other pools with `create_long.py`'s construction (min-steps > 60).

`build_all()` makes every file's bytes from fixed seeds; `mldt data` verifies and writes them,
`load_tasks()` reads them back as `sim.Task`s, `mldt stats` prints Table 1 beside the paper's.
The file format is documented in data/README.md; `mldt import-lid` is in lidpickle.py.
"""
from __future__ import annotations

import hashlib
import json
import random
import sys
from functools import lru_cache
from pathlib import Path

from kit import DATA_DIR, DATASET_NAMES, DATASETS, write_atomic
import oracle
import sim
from apartments import (CLASS_INFO, HELDOUT_LAYOUTS, LAYOUT_NAMES, LAYOUT_SEED, ROOMS, SURFACE_CLASSES,
                        TRAINING_LAYOUTS, build_layout, cached_layout, layout_index, make_node)

GENERATOR_VERSION = "1"
SPLITS = ("test", "pool", "train")
TEST_SIZE = 100
POOL_SIZES = {"indistribution": 400, "novelscenes": 400, "noveltasks": 400}
TRAIN_SIZE = 2000
SEEDS = {"layouts": LAYOUT_SEED, "indistribution": 11, "novelscenes": 13, "noveltasks": 17,
         "train": 19, "longtasks": 23, "select": 29}
LONG_MAX_COUNT, LONG_MIN_STEPS = 6, 60          # create_long.py: max_num and threshold

# ---------------------------------------------------------------------------------------------
# Goal vocabulary (reference section 6)

FOODS = ("pancake", "poundcake", "cupcake", "chicken")
DISHES = ("plate", "cutleryfork", "waterglass", "wineglass")
OBJECT_CLASSES = ("plate", "cutleryfork", "wineglass", "waterglass", "pancake", "poundcake",
                  "cupcake", "milk", "chicken")
DISTRACTOR_CLASSES = ("book", "remotecontrol", "mug", "juice", "cereal", "bananas", "candle",
                      "towel")
# target class -> (relation, object classes seen in training, largest count seen, state predicates)
TARGETS = {
    "kitchentable": ("on", OBJECT_CLASSES, 3, ()),
    "sink": ("on", ("wineglass", "cutleryfork", "waterglass", "plate"), 2, ()),
    "fridge": ("inside", ("milk",) + FOODS, 3, ("closed",)),
    "dishwasher": ("inside", DISHES, 3, ("closed", "turnon")),
    "stove": ("inside", FOODS, 3, ("closed", "turnon")),
    "microwave": ("inside", FOODS, 1, ("closed", "turnon")),
}
# The 85 goal-language strings of LID's training distribution (data_info.p), as
# "<relation> <object> <target> <count>" and "<closed|turnon> <target>".
TRAINING_VOCABULARY = frozenset(
    [f"{rel} {obj} {target} {n}" for target, (rel, objs, top, _) in TARGETS.items()
     for obj in objs for n in range(1, top + 1)]
    + [f"{state} {target}" for target, (_, _, _, states) in TARGETS.items() for state in states])


def vocabulary_string(key: str, count: int, class_of) -> str:
    """The vocabulary string of one goal predicate; `class_of(id)` names a target id's class."""
    parts = key.split("_")
    if parts[0] in ("closed", "turnon"):
        return f"{parts[0]} {class_of(int(parts[1]))}"
    return f"{parts[0]} {parts[1]} {class_of(int(parts[2]))} {count}"


def novel_predicates(goal: dict[str, int], class_of) -> list[str]:
    """The goal's predicates whose vocabulary string is outside the training vocabulary."""
    return [key for key, n in goal.items()
            if vocabulary_string(key, n, class_of) not in TRAINING_VOCABULARY]


# ---------------------------------------------------------------------------------------------
# Goals. A goal plan is a list of (target class, [(object class, count), ...]), one group per
# target; `goal_dict` turns it into the LID dict. The weights reproduce reference section 6.

def _pick(rng: random.Random, weights: dict):
    keys = list(weights)
    return rng.choices(keys, weights=[weights[k] for k in keys])[0]


GOAL_STYLES = {
    # targets per goal; how often each target class is a goal target; object classes per group;
    # counts per predicate; total objects per goal. From reference 6's 1,800 goals: fridge groups
    # = closed - turnon predicates, turnon split in the demos' dishwasher:stove:microwave ratio,
    # kitchentable and sink the remaining groups; classes and counts tuned so that predicates,
    # counts and objects per goal match 6's distributions (see data/README.md).
    "training": {
        "groups": {1: 1284, 2: 463, 3: 53},
        "targets": {"kitchentable": 890, "sink": 200, "fridge": 463, "dishwasher": 393,
                    "stove": 292, "microwave": 117},
        "classes": {"kitchentable": {1: 28, 2: 40, 3: 32}, "sink": {1: 70, 2: 30},
                    "fridge": {1: 18, 2: 45, 3: 37}, "dishwasher": {1: 27, 2: 45, 3: 28},
                    "stove": {1: 100}, "microwave": {1: 100}},
        "counts": {"on": {1: 34, 2: 38, 3: 28}, "inside": {1: 34, 2: 35, 3: 31}},
        "total": (2, 6),
    },
}
GOAL_STYLES["novel"] = dict(
    GOAL_STYLES["training"], groups={1: 75, 2: 23, 3: 2},
    targets={"kitchentable": 300, "sink": 150, "fridge": 400, "dishwasher": 400, "stove": 400,
             "microwave": 300},
    classes={"kitchentable": {1: 25, 2: 40, 3: 35}, "sink": {1: 65, 2: 35},
             "fridge": {1: 18, 2: 42, 3: 40}, "dishwasher": {1: 25, 2: 42, 3: 33},
             "stove": {1: 85, 2: 15}, "microwave": {1: 90, 2: 10}},
    counts={"on": {1: 46, 2: 34, 3: 20}, "inside": {1: 46, 2: 34, 3: 20}})


def sample_goal_plan(rng: random.Random, style: dict) -> list[tuple[str, list[tuple[str, int]]]]:
    """Target groups drawn with the style's weights, resampled until the totals fit."""
    n_groups = _pick(rng, style["groups"])      # drawn once, so the totals do not bias it
    while True:
        weights = dict(style["targets"])
        plan, used = [], set()
        for _ in range(n_groups):
            target = _pick(rng, weights)
            del weights[target]
            relation, allowed, top, _ = TARGETS[target]
            free = [c for c in allowed if c not in used]
            k = _pick(rng, style["classes"][target])
            if k > len(free):
                break
            classes = rng.sample(free, k)
            counts = {n: w for n, w in style["counts"][relation].items() if n <= top}
            plan.append((target, [(c, _pick(rng, counts)) for c in classes]))
            used.update(classes)
        else:
            low, high = style["total"]
            if low <= sum(n for _, group in plan for _, n in group) <= high:
                return plan


def novel_options(plan, index: int) -> list[tuple[int, str, int]]:
    """Ways to make group `index` novel: (predicate position, object class, count) replacing one
    of its predicates by a pair never seen in training, or by a count never seen with that pair."""
    target, group = plan[index]
    _, allowed, top, _ = TARGETS[target]
    used = {cls for _, g in plan for cls, _ in g}
    options = []
    for pos, (cls, n) in enumerate(group):
        options += [(pos, new, n) for new in OBJECT_CLASSES
                    if new not in allowed and new not in used]
        options += [(pos, cls, m) for m in range(top + 1, 4)]
    return options


def sample_novel_plan(rng: random.Random, style: dict):
    """A goal plan with at least one predicate outside the training vocabulary."""
    while True:
        plan = sample_goal_plan(rng, style)
        index = rng.randrange(len(plan))
        options = novel_options(plan, index)
        if not options:
            continue
        pos, cls, n = rng.choice(options)
        target, group = plan[index]
        group = list(group)
        group[pos] = (cls, n)
        plan[index] = (target, group)
        low, high = style["total"]
        if low <= sum(m for _, g in plan for _, m in g) <= high:
            return plan


def goal_dict(rng: random.Random, plan, target_ids: dict[str, int]) -> dict[str, int]:
    """The LID goal dict: the state predicates first, then the object predicates shuffled
    (the order LID's goals show, e.g. closed_150, turnon_150, on_milk_123, inside_poundcake_150)."""
    goal, objects = {}, []
    for target, group in plan:
        relation, _, _, states = TARGETS[target]
        tid = target_ids[target]
        goal.update({f"{state}_{tid}": 1 for state in states})
        objects += [(f"{relation}_{cls}_{tid}", n) for cls, n in group]
    rng.shuffle(objects)
    goal.update(objects)
    return goal


# ---------------------------------------------------------------------------------------------
# Object placement

# Where each class tends to start (reference virtualhome-semantics.md 6.2): container classes, or
# a room (meaning on one of its surfaces).
LOCATION_WEIGHTS = {
    "cutleryfork": {"kitchencabinet": 62, "cabinet": 12, "dishwasher": 1, "kitchen": 8,
                    "livingroom": 3, "bedroom": 3},
    "milk": {"kitchencabinet": 52, "fridge": 4, "cabinet": 12, "kitchen": 8, "livingroom": 3,
             "bedroom": 3},
    "chicken": {"fridge": 7, "stove": 4, "microwave": 3, "kitchencabinet": 25, "cabinet": 12,
                "kitchen": 11, "livingroom": 3},
    "poundcake": {"cabinet": 40, "stove": 3, "fridge": 3, "kitchencabinet": 15, "kitchen": 11,
                  "livingroom": 6},
    "pancake": {"bedroom": 8, "livingroom": 8, "cabinet": 30, "fridge": 3, "stove": 3,
                "kitchencabinet": 20, "microwave": 2},
    "cupcake": {"kitchencabinet": 28, "cabinet": 28, "fridge": 3, "stove": 2, "microwave": 2,
                "kitchen": 6, "livingroom": 6, "bedroom": 3},
    "plate": {"kitchencabinet": 55, "cabinet": 15, "dishwasher": 2, "kitchen": 8,
              "livingroom": 3, "bedroom": 3},
    "wineglass": {"kitchencabinet": 50, "cabinet": 15, "dishwasher": 2, "kitchen": 6,
                  "livingroom": 6, "bedroom": 6},
    "waterglass": {"bedroom": 25, "kitchencabinet": 28, "cabinet": 5, "dishwasher": 1,
                   "kitchen": 6, "livingroom": 6},
}
DISTRACTOR_WEIGHTS = {"kitchencabinet": 30, "cabinet": 15, "fridge": 10, "kitchen": 15,
                      "livingroom": 15, "bedroom": 15}
# Goal objects start inside a container about three times in four (reference 6.2); other
# objects as VirtualHome's randomly placed props do, under half of the time (reference 6.1).
GOAL_IN_CONTAINER, OTHER_IN_CONTAINER = 0.77, 0.45
CENSUS = {
    "goal_extra": {0: 45, 1: 40, 2: 15},     # instances beyond a goal class's count
    "other_classes": {0: 35, 1: 35, 2: 20, 3: 10},   # further task classes in the scene
    "other_count": {1: 10, 2: 30, 3: 40, 4: 20},
    "distractors": {2: 30, 3: 40, 4: 30},
}


def scene_census(rng: random.Random, plan) -> list[tuple[str, int]]:
    """(class, instances) for every object class placed in the task's scene."""
    goal_counts = {cls: n for _, group in plan for cls, n in group}
    census = [(cls, n + _pick(rng, CENSUS["goal_extra"])) for cls, n in goal_counts.items()]
    others = [c for c in OBJECT_CLASSES if c not in goal_counts]
    for cls in rng.sample(others, min(len(others), _pick(rng, CENSUS["other_classes"]))):
        census.append((cls, _pick(rng, CENSUS["other_count"])))
    for _ in range(_pick(rng, CENSUS["distractors"])):
        census.append((rng.choice(DISTRACTOR_CLASSES), 1))
    rng.shuffle(census)
    merged: dict[str, int] = {}
    for cls, n in census:
        merged[cls] = merged.get(cls, 0) + n
    return list(merged.items())


def place_objects(rng: random.Random, layout_name: str, plan) -> tuple[list[list], list[list]]:
    """The task's objects as [id, class] (ids above the furniture) and their edges: INSIDE room,
    then ON surface or INSIDE container, then CLOSE both ways with that surface or container."""
    index = layout_index(layout_name)
    by_class, room_of = index["by_class"], index["room_of"]
    goal_target = {cls: target for target, group in plan for cls, _ in group}
    objects, edges = [], []
    next_id = index["max_id"] + 1
    for cls, count in scene_census(rng, plan):
        weights = dict(LOCATION_WEIGHTS.get(cls, DISTRACTOR_WEIGHTS))
        weights.pop(goal_target.get(cls), None)     # never start in the own goal target
        rooms = {w: weights.pop(w) for w in ROOMS if w in weights}
        for _ in range(count):
            share = GOAL_IN_CONTAINER if cls in goal_target else OTHER_IN_CONTAINER
            where = _pick(rng, weights if rng.random() < share else rooms)
            if where in ROOMS:
                surfaces = [i for c in SURFACE_CLASSES[where] for i in by_class.get(c, ())
                            if room_of[i] == by_class[where][0]]
                parent, relation = rng.choice(surfaces), "ON"
            else:
                parent, relation = rng.choice(by_class[where]), "INSIDE"
            objects.append([next_id, cls])
            edges += [[next_id, "INSIDE", room_of[parent]], [next_id, relation, parent],
                      [next_id, "CLOSE", parent], [parent, "CLOSE", next_id]]
            next_id += 1
    return objects, edges


# ---------------------------------------------------------------------------------------------
# Tasks

def task_graph(record: dict) -> dict:
    """The task's initial VirtualHome graph: its layout plus its objects."""
    layout = cached_layout(record["layout"])
    edges = layout["edges"] + [{"from_id": a, "relation_type": r, "to_id": b}
                               for a, r, b in record["edges"]]
    return {"nodes": layout["nodes"] + [make_node(i, cls) for i, cls in record["objects"]],
            "edges": edges}


def make_record(dataset: str, seed: int, style: dict, layouts: tuple[str, ...],
                novel: bool = False) -> dict:
    """One task, from its seed alone."""
    rng = random.Random(seed)
    layout = rng.choice(layouts)
    plan = sample_novel_plan(rng, style) if novel else sample_goal_plan(rng, style)
    target_ids = {t: layout_index(layout)["by_class"][t][0] for t in TARGETS}
    goal = goal_dict(rng, plan, target_ids)
    objects, edges = place_objects(rng, layout, plan)
    record = {"dataset": dataset, "layout": layout, "objects": objects, "edges": edges,
              "goal": goal, "seed": seed}
    record["min_steps"] = oracle.min_steps(task_graph(record), goal)
    return record


LONG_TARGETS = ("fridge", "dishwasher", "stove", "kitchentable", "microwave", "sink")
LONG_LOCATIONS = frozenset(LONG_TARGETS + ("kitchencabinet", "cabinet", "livingroom", "kitchen",
                                          "bedroom"))


def long_goal(rng: random.Random, record: dict) -> dict[str, int] | None:
    """create_long.py's goal for one source task (reference 7.4), or None when it has too few
    spare objects. Each object is counted at its innermost location: our graphs list an object's
    room edge first, so a literal first-INSIDE-edge scan would find only rooms and never set an
    occupied target aside, which is what that step is for."""
    class_of = {n["id"]: n["class_name"] for n in cached_layout(record["layout"])["nodes"]}
    class_of.update(record["objects"])
    parents: dict[int, list[int]] = {}
    for a, relation, b in record["edges"]:
        if relation == "INSIDE":
            parents.setdefault(a, []).append(b)
    counts: dict[str, int] = {}
    occupied = set()
    for obj, cls in record["objects"]:
        if cls not in OBJECT_CLASSES:
            continue
        inside = parents.get(obj, [])
        parent = next((p for p in inside if class_of[p] not in ROOMS), inside[0])
        if class_of[parent] in LONG_LOCATIONS:
            counts[cls] = counts.get(cls, 0) + 1
            occupied.add(parent)
    by_class = layout_index(record["layout"])["by_class"]
    candidates = {t: [i for i in by_class[t] if i not in occupied] for t in LONG_TARGETS}
    candidates = {t: ids for t, ids in candidates.items() if ids}
    used = sum(n for key, n in record["goal"].items() if key.split("_")[0] in ("on", "inside"))
    if sum(counts.values()) - used <= 5:
        return None
    goal: dict[str, int] = {}
    for cls, available in counts.items():
        if not candidates:
            break
        target = rng.choice(list(candidates))
        tid = candidates.pop(target)[0]
        n = min(LONG_MAX_COUNT, available)
        if target in ("stove", "microwave", "dishwasher"):
            goal.update({f"closed_{tid}": 1, f"turnon_{tid}": 1, f"inside_{cls}_{tid}": n})
        elif target == "fridge":
            goal.update({f"closed_{tid}": 1, f"inside_{cls}_{tid}": n})
        else:
            goal[f"on_{cls}_{tid}"] = n
    return goal


def composes(record: dict) -> bool:
    """Whether the goal planned subgoal by subgoal can succeed (`oracle.subgoal_plans_compose`), as
    MLDT's planners need. Only a goal object inside an appliance the goal switches on can break it,
    so only such tasks are checked."""
    goal = record["goal"]
    switched = {int(k.split("_")[1]) for k in goal if k.startswith("turnon_")}
    wanted = {k.split("_")[1] for k in goal if k.split("_")[0] in ("on", "inside")}
    classes = dict(record["objects"])
    if not any(rel == "INSIDE" and b in switched and classes.get(a) in wanted
               for a, rel, b in record["edges"]):
        return True
    scene = sim.Scene.from_graph(task_graph(record), validate=False)
    return oracle.subgoal_plans_compose(scene, goal)


def fingerprint(record: dict) -> str:
    """The task's full initial state and goal, hashed: equal tasks have equal fingerprints."""
    body = {k: record[k] for k in ("layout", "objects", "edges", "goal")}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


# ---------------------------------------------------------------------------------------------
# The sets

def _dump(record: dict) -> str:
    """One JSON line: top-level keys sorted, nested dicts (the goal's predicate order, a node's
    fields) kept in their order."""
    return json.dumps({k: record[k] for k in sorted(record)}, separators=(",", ":"))


def generate_pool(dataset: str) -> list[dict]:
    """The dataset's pool of distinct tasks (In-Distribution, NovelScenes or NovelTasks)."""
    layouts = HELDOUT_LAYOUTS if dataset == "novelscenes" else TRAINING_LAYOUTS
    style = GOAL_STYLES["novel" if dataset == "noveltasks" else "training"]
    records, seen = [], set()
    seed = SEEDS[dataset] * 100_000
    while len(records) < POOL_SIZES[dataset]:
        record = make_record(dataset, seed, style, layouts, novel=dataset == "noveltasks")
        seed += 1
        if fingerprint(record) not in seen and composes(record):
            seen.add(fingerprint(record))
            records.append(record)
    return _number(records, dataset)


def generate_longtasks(pools: dict[str, list[dict]]) -> list[dict]:
    """LongTasks from the three pools in order, as create_long.py does (seed 23, > 60 steps)."""
    rng = random.Random(SEEDS["longtasks"])
    records = []
    for dataset in DATASETS[:3]:
        for source in pools[dataset]:
            goal = long_goal(rng, source)
            if goal is None:
                continue
            record = {k: source[k] for k in ("layout", "objects", "edges", "seed")}
            record.update(dataset="longtasks", goal=goal, source=source["id"])
            record["min_steps"] = oracle.min_steps(task_graph(record), goal)
            if record["min_steps"] > LONG_MIN_STEPS and composes(record):
                records.append(record)
    return _number(records, "longtasks")


def _number(records: list[dict], dataset: str) -> list[dict]:
    """Give the pool its ids and mark TEST_SIZE of them as the test split: a systematic sample
    (seeded random start, fixed stride) of the pool ordered by its Table-1 figures, so that the
    test tasks' figures follow the pool's more closely than a simple random sample would."""
    test: set[int] = set()
    if dataset in DATASETS:
        order = sorted(range(len(records)),
                       key=lambda i: (task_figures(records[i]["goal"], records[i]["min_steps"]), i))
        stride = len(records) / TEST_SIZE
        start = random.Random(SEEDS["select"] * 10 + DATASETS.index(dataset)).random() * stride
        test = {order[int(start + k * stride)] for k in range(TEST_SIZE)}
    for i, record in enumerate(records):
        record["id"] = f"{dataset}-{i:04d}"
        record["split"] = "train" if dataset == "train" else "test" if i in test else "pool"
    return records


def generate_train(pools: dict[str, list[dict]]) -> list[dict]:
    """TRAIN_SIZE In-Distribution-style tasks on training layouts, none equal to a pool task."""
    taken = {fingerprint(r) for pool in pools.values() for r in pool}
    records, seed = [], SEEDS["train"] * 100_000
    while len(records) < TRAIN_SIZE:
        record = make_record("train", seed, GOAL_STYLES["training"], TRAINING_LAYOUTS)
        seed += 1
        if fingerprint(record) not in taken and composes(record):
            taken.add(fingerprint(record))
            records.append(record)
    return _number(records, "train")


def build_all() -> dict[str, bytes]:
    """Every generated file under data/, as {relative path: bytes}, manifest included."""
    files = {f"scenes/{name}.json": (_dump(build_layout(name)) + "\n").encode()
             for name in LAYOUT_NAMES}
    files["classes.json"] = class_table_json()
    pools = {ds: generate_pool(ds) for ds in DATASETS[:3]}
    pools["longtasks"] = generate_longtasks(pools)
    pools["train"] = generate_train(pools)
    for name, records in pools.items():
        files[f"tasks/{name}.jsonl"] = "".join(_dump(r) + "\n" for r in records).encode()
    files["manifest.json"] = _manifest(files, pools)
    return files


def _manifest(files: dict[str, bytes], pools: dict[str, list[dict]]) -> bytes:
    manifest = {
        "generator_version": GENERATOR_VERSION, "seeds": SEEDS,
        "layouts": {"training": list(TRAINING_LAYOUTS), "held_out": list(HELDOUT_LAYOUTS)},
        "counts": {name: {split: sum(r["split"] == split for r in records)
                          for split in ("test", "pool", "train") if any(r["split"] == split
                                                                        for r in records)}
                   for name, records in pools.items()},
        "sha256": {path: hashlib.sha256(data).hexdigest() for path, data in sorted(files.items())},
    }
    return (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode()


def verify(records: list[dict]) -> list[str]:
    """Problems of generated tasks: an oracle plan that fails under the mldt rules, a stored
    min-steps that is not the formula's, an oracle longer or shorter than min-steps."""
    problems = []
    for record in records:
        graph = task_graph(record)
        scene = sim.Scene.from_graph(graph)
        plan = oracle.oracle_plan(scene, record["goal"])
        run = sim.execute(scene, plan, record["goal"], rules="mldt")
        if not run.success:
            problems.append(f"{record['id']}: oracle plan fails ({run.error_type}: {run.message})")
        if record["min_steps"] != oracle.min_steps(graph, record["goal"]):
            problems.append(f"{record['id']}: stored min_steps differs from the formula")
        if len(plan) != record["min_steps"]:
            problems.append(f"{record['id']}: oracle plan has {len(plan)} steps, "
                            f"min-steps {record['min_steps']}")
    return problems


# ---------------------------------------------------------------------------------------------
# Files

def write_data(files: dict[str, bytes], root: Path = DATA_DIR) -> None:
    """Write every file atomically (temp file in the same folder, then os.replace), the
    manifest last."""
    for rel, data in sorted(files.items(), key=lambda item: (item[0] == "manifest.json", item[0])):
        write_atomic(root / rel, data)

def compare_data(files: dict[str, bytes], root: Path = DATA_DIR) -> list[str]:
    """The generated files that differ from (or are missing in) `root`."""
    differ = []
    for rel, data in sorted(files.items()):
        path = root / rel
        if not path.is_file():
            differ.append(f"{rel}: missing")
        elif path.read_bytes() != data:
            differ.append(f"{rel}: differs")
    return differ


class DataError(ValueError):
    """A task, scene or class file that cannot be used; the message names the file, line or task
    and what is wrong. (A missing file is a FileNotFoundError.)"""


_REGENERATE = "restore or regenerate it (the kit's data/: `make data`, or `git checkout -- data`)"


def _read_json_file(path: Path):
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: run `make data` (mldt data) to generate it")
    try:
        return json.loads(path.read_bytes().decode("utf-8"))
    except OSError as err:
        raise DataError(f"{path} cannot be read ({err.strerror or err})") from None
    except UnicodeDecodeError as err:
        raise DataError(f"{path}: byte {err.start} is not UTF-8; {_REGENERATE}") from None
    except ValueError as err:
        raise DataError(f"{path} is not valid JSON ({err}); {_REGENERATE}") from None


@lru_cache(maxsize=None)
def _scene_layout(name: str, root: str) -> dict:
    path = Path(root) / "scenes" / f"{name}.json"
    layout = _read_json_file(path)
    if not isinstance(layout, dict) or not isinstance(layout.get("nodes"), list) \
            or not isinstance(layout.get("edges"), list):
        raise DataError(f"{path} is not a scene: it must be a JSON object with a 'nodes' list and an "
                        f"'edges' list; {_REGENERATE}")
    return {"nodes": layout["nodes"], "edges": layout["edges"]}


def _task_file(path: Path) -> tuple[list[dict], bytes]:
    """The records of a task file (one JSON object per line) and its bytes, or a DataError naming
    the line at fault."""
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: run `make data` (mldt data) to generate it")
    try:
        data = path.read_bytes()
        text = data.decode("utf-8")
    except OSError as err:
        raise DataError(f"{path} cannot be read ({err.strerror or err})") from None
    except UnicodeDecodeError as err:
        raise DataError(f"{path}: byte {err.start} is not UTF-8; {_REGENERATE}") from None
    records = []
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except ValueError as err:
            raise DataError(f"{path} line {number} is not a JSON task record ({err}); {_REGENERATE}") from None
        if not isinstance(record, dict):
            raise DataError(f"{path} line {number} is a JSON {type(record).__name__}, not a task record; "
                            f"{_REGENERATE}")
        records.append(record)
    if not records:
        raise DataError(f"{path} holds no tasks; {_REGENERATE}")
    return records, data


def read_records(name: str, root: Path = DATA_DIR) -> list[dict]:
    """The raw task records of data/tasks/<name>.jsonl."""
    return _task_file(Path(root) / "tasks" / f"{name}.jsonl")[0]


# sha256s of task files (with the root whose scenes they use) whose scenes passed Scene's full
# validation in this process: generated tasks are checked once, not at every load (the scenes and
# classes are read once per process, see the lru_caches).
_VALIDATED: set[str] = set()


def load_tasks(dataset: str, split: str = "test", root: Path = DATA_DIR) -> list:
    """The tasks of one set as `sim.Task`s, ordered by task id. Datasets: DATASETS with split
    `test` (its 100 test tasks) or `pool` (the whole pool the test tasks were drawn from), and
    `train` (split `train`). A task file, scene or class table that does not load is a DataError."""
    if dataset == "train":
        if split not in ("train", "test"):       # "test" is the default argument
            raise ValueError(f"the train set has only the split 'train', not {split!r}")
        split = "train"
    elif dataset not in DATASETS:
        raise ValueError(f"unknown dataset {dataset!r}: choose one of {', '.join(DATASETS)}, train")
    elif split not in ("test", "pool"):
        raise ValueError(f"unknown split {split!r} for {dataset}: choose test or pool")
    path = Path(root) / "tasks" / f"{dataset}.jsonl"
    records, data = _task_file(path)
    records = [r for r in records if split != "test" or r.get("split") == "test"]
    if not records:
        raise DataError(f"{path} holds no {split} tasks; {_REGENERATE}")
    checksum = hashlib.sha256(f"{Path(root).resolve()}\0{split}\0".encode() + data).hexdigest()
    tasks = [record_to_task(r, dataset, root, validate=checksum not in _VALIDATED, where=path) for r in records]
    _VALIDATED.add(checksum)
    return sorted(tasks, key=lambda t: t.task_id)


def _record_problems(record: dict, generated: bool) -> list[str]:
    """What is missing or malformed in a task record's fields (not its scene)."""
    problems = []
    if not isinstance(record.get("id"), str) or not record["id"]:
        problems.append("'id' must be a non-empty string")
    goal = record.get("goal")
    if not isinstance(goal, dict) or not goal:
        problems.append("'goal' must be a non-empty object of goal keys and counts")
    else:
        for key, count in goal.items():
            try:
                sim.parse_goal_key(key)
            except sim.GoalError as err:
                problems.append(str(err))
            if not isinstance(count, int) or isinstance(count, bool) or count < 1:
                problems.append(f"goal {key!r} must count at least 1, not {count!r}")
    if not isinstance(record.get("min_steps"), int) or isinstance(record.get("min_steps"), bool) \
            or record["min_steps"] < 0:
        problems.append("'min_steps' must be an integer >= 0")
    edges = record.get("edges")
    if not isinstance(edges, list) or not all(isinstance(e, list) and len(e) == 3 for e in edges):
        problems.append("'edges' must be a list of [from_id, relation, to_id]")
    if generated:
        objects = record.get("objects")
        if not isinstance(record["layout"], str) or not isinstance(objects, list) or not all(
                isinstance(o, list) and len(o) == 2 and isinstance(o[1], str) for o in objects):
            problems.append("a generated task needs 'layout' (a scene name) and 'objects' ([id, class] pairs)")
    elif not isinstance(record.get("nodes"), list):
        problems.append("a task without 'layout' needs its whole graph's 'nodes' list")
    return problems


def record_to_task(record: dict, dataset: str | None = None, root: Path = DATA_DIR, validate: bool = True,
                   where: Path | None = None):
    """One task record as a `sim.Task`. A generated record names its layout and lists its objects
    as [id, class]; an imported one (no layout) carries its whole graph in `nodes`. The record, its
    goal and (unless `validate` is False) its scene are checked: a DataError says what is wrong."""
    generated = bool(record.get("layout"))
    name = f"task {record.get('id')!r}" + (f" of {where}" if where else "")
    problems = _record_problems(record, generated)
    if problems:
        raise DataError(f"{name}: " + "; ".join(problems[:5]))
    if generated:
        layout, classes = _scene_layout(record["layout"], str(root)), _class_table(str(root))
        unknown = sorted({cls for _, cls in record["objects"] if cls not in classes})
        if unknown:
            raise DataError(f"{name}: object class(es) {', '.join(unknown)} are not in classes.json")
        nodes = layout["nodes"] + [{"id": i, "class_name": cls, **classes[cls]}
                                   for i, cls in record["objects"]]
        edges = layout["edges"]
    else:
        nodes, edges = record["nodes"], []
    graph = {"nodes": nodes, "edges": edges + [{"from_id": a, "relation_type": r, "to_id": b}
                                               for a, r, b in record["edges"]]}
    try:
        scene = sim.Scene.from_graph(graph, validate=validate)
    except sim.SceneError as err:
        raise DataError(f"{name}: its scene does not load: {'; '.join(err.problems[:5])}") from None
    missing = sorted({n for key in record["goal"] for n in _goal_nodes(key) if not scene.has_node(n)})
    if missing:
        raise DataError(f"{name}: its goal names node(s) {', '.join(map(str, missing))}, which are not in its scene")
    meta = {k: record[k] for k in ("layout", "seed", "split", "source") if k in record}
    return sim.Task(record["id"], dataset or str(record.get("dataset", "")), scene,
                    dict(record["goal"]), record["min_steps"], meta)


def _goal_nodes(key: str) -> tuple[int, ...]:
    """The node ids a goal key names (its target, and the character where it names one)."""
    parsed = sim.parse_goal_key(key)
    return (parsed.target,) if parsed.src is None else (parsed.target, parsed.src)


@lru_cache(maxsize=None)
def _class_table(root: str) -> dict[str, dict]:
    path = Path(root) / "classes.json"
    table = _read_json_file(path)
    classes = table.get("classes") if isinstance(table, dict) else None
    if not isinstance(classes, dict) or not all(isinstance(v, dict) for v in classes.values()):
        raise DataError(f"{path} is not a class table (an object with 'classes'); {_REGENERATE}")
    return classes


def class_table_json() -> bytes:
    """data/classes.json: each object class's VirtualHome category, properties, default states."""
    table = {cls: {"category": c, "properties": p, "states": st}
             for cls, (c, p, st) in sorted(CLASS_INFO.items())}
    return (json.dumps({"classes": table}, indent=1) + "\n").encode()


def load_task_file(path: Path) -> list:
    """Every task of a task file in the kit's format (e.g. one written by `mldt import-lid`)."""
    return [record_to_task(record, where=Path(path)) for record in _task_file(Path(path))[0]]


# ---------------------------------------------------------------------------------------------
# Table 1 (reference 7.5)

def task_figures(goal: dict[str, int], min_steps: int) -> tuple[int, int, int, int]:
    """One task's Table-1 figures: predicates; min-steps; on/inside counts plus distinct target
    ids; object classes and target ids together (ids count as classes, as the paper's script)."""
    goal = {k: n for k, n in goal.items() if n > 0}
    objects = [k for k in goal if k.split("_")[0] in ("on", "inside")]
    targets = {k.split("_")[-1] for k in goal}
    classes = {"_".join(k.split("_")[1:-1]) for k in objects}
    return (len(goal), min_steps, sum(goal[k] for k in objects) + len(targets),
            len(classes | targets))


def table1_row(tasks) -> list[float]:
    """Goals number, action steps, objects number and objects variety averaged over tasks."""
    rows = [task_figures(task.goal, task.min_steps) for task in tasks]
    return [sum(col) / len(rows) for col in zip(*rows)]


def paper_table1() -> dict[str, list[float]]:
    return json.loads((DATA_DIR / "paper.json").read_text())["table1"]["rows"]


def table1_markdown(root: Path = DATA_DIR) -> str:
    """Table 1 of our test sets beside the paper's, as Markdown."""
    paper = paper_table1()
    lines = ["| dataset | goals number | action steps | objects number | objects variety |",
             "| --- | --- | --- | --- | --- |"]
    for dataset in DATASETS:
        ours = table1_row(load_tasks(dataset, "test", root))
        cells = [f"{o:.2f} ({p:.2f}, {100 * (o - p) / p:+.1f} %)"
                 for o, p in zip(ours, paper[dataset])]
        lines.append(f"| {DATASET_NAMES[dataset]} | " + " | ".join(cells) + " |")
    return "\n".join(lines + ["", "Ours over each set's 100 test tasks; in brackets the paper's "
                              "Table 1 figure and our difference from it."])


# ---------------------------------------------------------------------------------------------
# Commands

def register(subparsers) -> None:
    data = subparsers.add_parser("data", help="regenerate the test sets and the training split "
                                              "into data/ (byte for byte)")
    data.add_argument("--check", action="store_true",
                      help="only compare a fresh generation with the files in data/")
    data.add_argument("--no-verify", action="store_true",
                      help="skip executing every task's oracle plan (faster)")
    data.set_defaults(run=_cmd_data)
    stats = subparsers.add_parser("stats",
                                  help="Table 1 of the shipped test sets beside the paper's")
    stats.set_defaults(run=_cmd_stats)


def _cmd_data(args) -> int:
    files = build_all()
    if not args.no_verify:
        problems = [p for rel, data in files.items() if rel.startswith("tasks/")
                    for p in verify([json.loads(x) for x in data.decode().splitlines()])]
        if problems:
            print("error: generated tasks failed verification (nothing written):\n  "
                  + "\n  ".join(problems[:20]), file=sys.stderr)
            return 1
    if args.check:
        differ = compare_data(files)
        for line in differ:
            print(f"data/{line}")
        print("data/ matches a fresh generation" if not differ else
              f"{len(differ)} file(s) differ: run `mldt data` to regenerate them")
        return 1 if differ else 0
    write_data(files)
    print(f"wrote {len(files)} files to {DATA_DIR.name}/ "
          f"({sum(len(d) for d in files.values()) / 1e6:.1f} MB)")
    return 0


def _cmd_stats(args) -> int:
    try:
        print(table1_markdown())
    except (DataError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0

