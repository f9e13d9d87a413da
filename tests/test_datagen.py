"""The shipped data: apartments, the four test sets, the training split, Table 1, the LID import."""
from __future__ import annotations

import hashlib
import json
import os
import pickle
import random
from pathlib import Path

import pytest

import apartments
import cli
import datagen
import lidpickle
import oracle
import sim

ALL_SETS = datagen.DATASETS + ("train",)


@pytest.fixture(scope="module")
def records() -> dict[str, list[dict]]:
    return {name: datagen.read_records(name) for name in ALL_SETS}


def run_command(*argv: str) -> int:
    return cli.main(list(argv))


def class_map(record: dict) -> dict[int, str]:
    classes = {n["id"]: n["class_name"] for n in datagen.build_layout(record["layout"])["nodes"]}
    classes.update(record["objects"])
    return classes


# --- apartments ----------------------------------------------------------------------------

def test_layouts_are_distinct_virtualhome_apartments():
    layouts = [datagen.build_layout(name) for name in datagen.LAYOUT_NAMES]
    assert len(layouts) >= 12 and len(datagen.HELDOUT_LAYOUTS) >= 4
    assert not set(datagen.TRAINING_LAYOUTS) & set(datagen.HELDOUT_LAYOUTS)
    shapes = {json.dumps([layout["nodes"], layout["edges"]]) for layout in layouts}
    assert len(shapes) == len(layouts)
    for layout in layouts:
        scene = sim.Scene.from_graph(layout)          # validates
        classes = [n["class_name"] for n in layout["nodes"]]
        assert all("_" not in c for c in classes)
        rooms = {n["id"]: n["class_name"] for n in layout["nodes"] if n["category"] == "Rooms"}
        assert sorted(rooms.values()) == sorted(datagen.ROOMS)
        for cls in ("kitchentable", "kitchencounter", "sink", "fridge", "stove", "dishwasher",
                    "microwave", "sofa", "coffeetable", "cabinet", "bed", "nightstand"):
            assert cls in classes, (layout["layout"], cls)
        assert classes.count("kitchencabinet") >= 3
        assert scene.class_of(scene.character_id) == "character"
        for node in layout["nodes"]:
            if node["category"] == "Rooms":
                continue
            parents = scene.inside_parents(node["id"])
            assert len(parents) == 1 and parents[0] in rooms, node
            props, states = set(node["properties"]), set(node["states"])
            if "CAN_OPEN" in props:
                assert "CLOSED" in states, node
            if "HAS_SWITCH" in props:
                assert "OFF" in states, node


def test_layout_files_match_the_generator():
    for name in datagen.LAYOUT_NAMES:
        on_disk = json.loads((datagen.DATA_DIR / "scenes" / f"{name}.json").read_text())
        assert on_disk == datagen.build_layout(name)
        assert on_disk["held_out"] == (name in datagen.HELDOUT_LAYOUTS)


# --- the sets ------------------------------------------------------------------------------

def test_set_sizes_ids_and_layouts(records):
    for name in datagen.DATASETS:
        tasks = datagen.load_tasks(name)
        pool = [r["id"] for r in records[name]]
        assert len(tasks) == datagen.TEST_SIZE and len(pool) > 2 * datagen.TEST_SIZE
        assert [t.task_id for t in tasks] == sorted(t.task_id for t in tasks)
        assert {t.task_id for t in tasks} < set(pool)
        assert all(t.dataset == name and t.meta["split"] == "test" for t in tasks)
        assert pool == [f"{name}-{i:04d}" for i in range(len(pool))]
    assert len(records["train"]) >= 2000
    assert {r["split"] for r in records["train"]} == {"train"}
    layouts = {name: {r["layout"] for r in records[name]} for name in ALL_SETS}
    assert layouts["novelscenes"] <= set(datagen.HELDOUT_LAYOUTS)
    for name in ("indistribution", "noveltasks", "train"):
        assert layouts[name] <= set(datagen.TRAINING_LAYOUTS)


def test_load_tasks_rebuilds_the_graphs(records, tmp_path):
    for rel in ["classes.json"] + [f"scenes/{n}.json" for n in datagen.LAYOUT_NAMES]:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes((datagen.DATA_DIR / rel).read_bytes())
    lines = (datagen.DATA_DIR / "tasks" / "train.jsonl").read_text().splitlines()[:40]
    (tmp_path / "tasks").mkdir()
    (tmp_path / "tasks" / "train.jsonl").write_text("\n".join(reversed(lines)) + "\n")
    train = datagen.load_tasks("train", root=tmp_path)
    assert [t.task_id for t in train] == [f"train-{i:04d}" for i in range(40)]
    for task, record in zip(train, records["train"]):
        assert task.scene.to_graph() == sim.Scene.from_graph(datagen.task_graph(record)).to_graph()
        assert task.goal == record["goal"] and task.min_steps == record["min_steps"]
        assert task.meta == {"layout": record["layout"], "seed": record["seed"], "split": "train"}
    pool = datagen.load_tasks("longtasks", "pool")
    assert [t.task_id for t in pool] == [r["id"] for r in records["longtasks"]]


def test_task_objects_follow_the_scene_conventions(records):
    for name, recs in records.items():
        for record in recs:
            layout_max = max(n["id"] for n in datagen.build_layout(record["layout"])["nodes"])
            classes = class_map(record)
            ids = [i for i, _ in record["objects"]]
            assert min(ids) > layout_max and ids == sorted(ids)
            edges = {i: [] for i in ids}
            for a, rel, b in record["edges"]:
                if a in edges:
                    edges[a].append((rel, b))
            for i, out in edges.items():
                (r1, room), (r2, parent) = out[0], out[1]
                assert r1 == "INSIDE" and classes[room] in datagen.ROOMS
                assert (r2 == "ON" and parent in classes) or (
                    r2 == "INSIDE" and classes[parent] in apartments.CONTAINER_LOCATIONS)
                assert ("CLOSE", parent) in out and [parent, "CLOSE", i] in record["edges"]


def test_goals_follow_the_grammar(records):
    for name, recs in records.items():
        for record in recs:
            goal, classes = record["goal"], class_map(record)
            object_keys = [k for k in goal if k.split("_")[0] in ("on", "inside")]
            used = [k.split("_")[1] for k in object_keys]
            assert len(used) == len(set(used)), goal          # one class, one predicate
            assert all(c in datagen.OBJECT_CLASSES for c in used)
            for key in goal:
                kind, tid = key.split("_")[0], int(key.split("_")[-1])
                target = classes[tid]
                relation, _, _, states = datagen.TARGETS[target]
                assert kind in states or kind == relation, (record["id"], key)
            for target in {int(k.split("_")[-1]) for k in object_keys}:
                states = datagen.TARGETS[classes[target]][3]
                assert all(f"{s}_{target}" in goal for s in states), (record["id"], goal)
            # goal objects never start in (or on) their goal target
            placed = {(rel.lower(), classes[a], b) for a, rel, b in record["edges"]}
            for key in object_keys:
                rel, cls, tid = key.split("_")
                assert (rel, cls, int(tid)) not in placed, (record["id"], key)


def test_training_vocabulary_and_novel_tasks(records):
    assert len(datagen.TRAINING_VOCABULARY) == 85
    assert "inside pancake microwave 1" in datagen.TRAINING_VOCABULARY
    assert "inside pancake microwave 2" not in datagen.TRAINING_VOCABULARY
    assert "on chicken sink 1" not in datagen.TRAINING_VOCABULARY
    assert "turnon fridge" not in datagen.TRAINING_VOCABULARY
    for name in ("indistribution", "novelscenes", "train"):
        for record in records[name]:
            classes = class_map(record)
            assert datagen.novel_predicates(record["goal"], classes.__getitem__) == [], record["id"]
    for record in records["noveltasks"]:
        assert datagen.novel_predicates(record["goal"], class_map(record).__getitem__), record["id"]


def test_longtasks_follow_create_long(records):
    sources = {r["id"]: r for name in datagen.DATASETS[:3] for r in records[name]}
    for record in records["longtasks"]:
        assert record["min_steps"] > datagen.LONG_MIN_STEPS
        source = sources[record["source"]]
        assert all(record[k] == source[k] for k in ("layout", "objects", "edges", "seed"))
        classes = class_map(record)
        instances = {}
        for _, cls in record["objects"]:
            instances[cls] = instances.get(cls, 0) + 1
        targets = [classes[int(k.split("_")[-1])] for k in record["goal"]
                   if k.split("_")[0] in ("on", "inside")]
        assert len(targets) == len(set(targets))            # each target class at most once
        for key, n in record["goal"].items():
            if key.split("_")[0] in ("on", "inside"):
                assert n == min(datagen.LONG_MAX_COUNT, instances[key.split("_")[1]])


def test_train_split_is_disjoint_from_every_test_task(records):
    train = {datagen.fingerprint(r) for r in records["train"]}
    assert len(train) == len(records["train"])
    for name in datagen.DATASETS:
        assert not train & {datagen.fingerprint(r) for r in records[name]}, name


def test_shipped_tasks_are_solvable_in_min_steps(records):
    """Every test task, and every 10th other task (`mldt data` verifies all of them before it
    writes anything, and the byte-for-byte test ties the files to that generation)."""
    for name, recs in records.items():
        chosen = [r for i, r in enumerate(recs) if r["split"] == "test" or i % 10 == 0]
        assert datagen.verify(chosen) == [], name


def test_test_tasks_can_be_planned_subgoal_by_subgoal(records):
    for name in datagen.DATASETS:
        for record in records[name]:
            if record["split"] == "test":
                scene = sim.Scene.from_graph(datagen.task_graph(record), validate=False)
                assert oracle.subgoal_plans_compose(scene, record["goal"]), record["id"]


def test_composes_rejects_an_object_locked_in_a_switched_on_appliance():
    index = datagen.layout_index("layout00")
    stove, table = index["by_class"]["stove"][0], index["by_class"]["kitchentable"][0]
    counter, kitchen = index["by_class"]["kitchencounter"][0], index["by_class"]["kitchen"][0]
    chicken, pancake = index["max_id"] + 1, index["max_id"] + 2
    record = {"layout": "layout00", "objects": [[chicken, "chicken"], [pancake, "pancake"]],
              "edges": [[chicken, "INSIDE", kitchen], [chicken, "INSIDE", stove],
                        [pancake, "INSIDE", kitchen], [pancake, "ON", counter]]}
    stove_first = {f"closed_{stove}": 1, f"turnon_{stove}": 1, f"inside_pancake_{stove}": 1,
                   f"on_chicken_{table}": 1}
    table_first = {f"on_chicken_{table}": 1, **stove_first}
    assert not datagen.composes(dict(record, goal=stove_first))
    assert datagen.composes(dict(record, goal=table_first))


def test_a_task_regenerates_from_its_seed(records):
    for name in ("indistribution", "novelscenes", "noveltasks", "train"):
        for record in records[name][:: len(records[name]) // 5]:
            layouts = datagen.HELDOUT_LAYOUTS if name == "novelscenes" else datagen.TRAINING_LAYOUTS
            style = datagen.GOAL_STYLES["novel" if name == "noveltasks" else "training"]
            again = datagen.make_record(name, record["seed"], style, layouts,
                                        novel=name == "noveltasks")
            assert again == {k: v for k, v in record.items() if k not in ("id", "split")}
            assert list(again["goal"]) == list(record["goal"])       # predicate order too


# --- shipped and reproducible --------------------------------------------------------------

def test_data_regenerates_byte_for_byte(capsys):
    assert run_command("data", "--check", "--no-verify") == 0     # a fresh build_all() == data/
    assert "matches" in capsys.readouterr().out
    manifest = json.loads((datagen.DATA_DIR / "manifest.json").read_text())
    assert manifest["generator_version"] == datagen.GENERATOR_VERSION
    assert manifest["seeds"] == datagen.SEEDS
    assert set(manifest["sha256"]) == set(shipped_files()) - {"manifest.json"}
    for rel, digest in manifest["sha256"].items():
        assert hashlib.sha256((datagen.DATA_DIR / rel).read_bytes()).hexdigest() == digest, rel
    assert manifest["counts"]["train"]["train"] >= 2000
    assert all(manifest["counts"][name]["test"] == 100 for name in datagen.DATASETS)
    # data/ as a whole must stay under 25 MB; the generated part takes about 4 MB of it
    assert sum(len(data) for data in shipped_files().values()) < 6e6


def shipped_files() -> dict[str, bytes]:
    names = ["classes.json", "manifest.json"] + [f"scenes/{n}.json" for n in datagen.LAYOUT_NAMES]
    names += [f"tasks/{n}.jsonl" for n in ALL_SETS]
    return {rel: (datagen.DATA_DIR / rel).read_bytes() for rel in names}


def test_write_and_compare_in_a_fresh_folder(tmp_path):
    files = shipped_files()
    datagen.write_data(files, tmp_path)
    assert datagen.compare_data(files, tmp_path) == []
    assert not list(tmp_path.rglob(".*.tmp"))
    assert oct((tmp_path / "manifest.json").stat().st_mode & 0o777) == "0o644"
    victim = tmp_path / "tasks" / "noveltasks.jsonl"
    victim.write_bytes(victim.read_bytes()[:-10])
    (tmp_path / "scenes" / "layout03.json").unlink()
    assert datagen.compare_data(files, tmp_path) == ["scenes/layout03.json: missing",
                                                     "tasks/noveltasks.jsonl: differs"]
    record = next(r for r in datagen.read_records("indistribution", tmp_path)
                  if r["layout"] == "layout03")
    with pytest.raises(FileNotFoundError, match="layout03.json is missing"):
        datagen.record_to_task(record, root=tmp_path)


def test_load_tasks_rejects_bad_names(tmp_path):
    with pytest.raises(ValueError, match="unknown dataset"):
        datagen.load_tasks("indistributation")
    with pytest.raises(ValueError, match="choose test or pool"):
        datagen.load_tasks("longtasks", "train")
    with pytest.raises(FileNotFoundError, match="mldt data"):
        datagen.load_tasks("longtasks", root=tmp_path)


# --- Table 1 -------------------------------------------------------------------------------

def test_table1_is_within_ten_percent_of_the_paper(capsys):
    paper = datagen.paper_table1()
    for name in datagen.DATASETS:
        ours = datagen.table1_row(datagen.load_tasks(name))
        for value, reference in zip(ours, paper[name]):
            assert abs(value - reference) <= 0.10 * reference, (name, ours, paper[name])
    assert run_command("stats") == 0
    out = capsys.readouterr().out
    assert out.count("\n| ") == 5 and "LongTasks" in out and "(77.01," in out


def test_table1_definitions_on_a_known_goal():
    task = datagen.load_tasks("indistribution")[0]
    goal = {"closed_9": 1, "turnon_9": 1, "inside_plate_9": 2, "on_milk_4": 3}
    row = datagen.table1_row([sim.Task("x", "x", task.scene, goal, 40, {})])
    assert row == [4, 40, 2 + 3 + 2, 4]         # classes plate, milk + target ids 9, 4


# --- the LID pickle import -----------------------------------------------------------------

def lid_samples(records: list[dict]) -> list[dict]:
    """Samples in LID's structure (mldt-protocol 7.2), built from our tasks' graphs."""
    samples = []
    for i, record in enumerate(records):
        graph = datagen.task_graph(record)
        nodes = [dict(n, obj_transform={"position": [0.0, 1.0, 2.0]}, bounding_box=None)
                 for n in graph["nodes"]]
        goal = dict(record["goal"], **{"holds_plate_1": 0})
        samples.append({"task_id": 100 + i, "task_name": "setup_table", "env_id": 1 + i % 2,
                        "init_rooms": ["kitchen", "bedroom"],
                        "init_graph": {"nodes": nodes, "edges": graph["edges"]},
                        "task_goal": {0: goal, 1: goal}, "extras": {1, 2}})
    return samples


@pytest.mark.parametrize("protocol", [2, pickle.HIGHEST_PROTOCOL])
def test_import_lid_converts_the_documented_structure(records, tmp_path, capsys, protocol):
    source = records["indistribution"][:6]
    path = tmp_path / "InDistributation.p"
    path.write_bytes(pickle.dumps(lid_samples(source), protocol=protocol))
    out = tmp_path / "converted.jsonl"
    assert run_command("import-lid", str(path), "--out", str(out)) == 0
    assert "wrote 3 tasks" in capsys.readouterr().out
    tasks = datagen.load_task_file(out)
    kept = source[0::2]                              # env_id 1 only, as the paper's evaluation
    assert [t.task_id for t in tasks] == [f"indistributation-{i:04d}" for i in range(3)]
    for task, record in zip(tasks, kept):
        assert task.goal == record["goal"] and list(task.goal) == list(record["goal"])
        assert task.min_steps == record["min_steps"]
        assert task.scene.to_graph()["nodes"] == datagen.task_graph(record)["nodes"]
        plan = oracle.oracle_plan(task.scene, task.goal)
        assert sim.execute(task.scene, plan, task.goal).success
    assert run_command("import-lid", str(path), "--env-id", "all") == 0
    assert len(datagen.load_task_file(path.with_suffix(".jsonl"))) == 6


class _Exploit:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_import_lid_refuses_code_and_bad_structure(tmp_path, capsys):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.p"
    evil.write_bytes(pickle.dumps([{"task_id": 1, "payload": _Exploit(marker)}]))
    assert run_command("import-lid", str(evil)) == 2
    assert "refused to load" in capsys.readouterr().err
    assert not marker.exists() and not evil.with_suffix(".jsonl").exists()
    with pytest.raises(lidpickle.LidPickleError, match="refused"):
        lidpickle.safe_load(pickle.dumps(random.Random(1)))
    wrong = tmp_path / "wrong.p"
    wrong.write_bytes(pickle.dumps([{"task_id": 1, "env_id": 1}]))
    with pytest.raises(lidpickle.LidPickleError, match="sample 0 is not in the LID structure"):
        lidpickle.import_file(wrong)
    (tmp_path / "junk.p").write_bytes(b"not a pickle")
    with pytest.raises(lidpickle.LidPickleError, match="pickle"):
        lidpickle.import_file(tmp_path / "junk.p")
    with pytest.raises(lidpickle.LidPickleError, match="does not exist"):
        lidpickle.import_file(tmp_path / "missing.p")
