"""Hostile and corrupt inputs (issue 32, defects 2-8 and 12): run directories, records, manifests,
transcript stores, task and scene files, LID pickles and `--set` values each end in a clear error
(`error: ...` and exit 2 from the CLI) or a refusal, never in a traceback, a wrong score or lost data."""
from __future__ import annotations

import functools
import json
import pickle
import shutil
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import cli
import datagen
import evaluate
from backends import llm
from backends import transcripts
import mldt
import report
from conftest import SETTINGS, TASKS, held_lock, reference_backend

ROOT = Path(__file__).resolve().parent.parent
STORE = ROOT / "data" / "transcripts" / "smollm2-135m+smollm2-135m-mldt.jsonl.gz"
ORACLE = SETTINGS | {"method": "oracle"}


def run_oracle(run_dir: Path, tasks=TASKS, settings=ORACLE) -> list[dict]:
    return evaluate.run(tasks, mldt.make_planner("oracle"), None, run_dir, settings, progress=False)


def refused(argv: list[str], capsys, *fragments: str, code: int = 2) -> str:
    """Run the CLI: it must end with `error: ...` naming every fragment, and exit `code`."""
    assert cli.main(argv) == code
    err = capsys.readouterr().err
    assert err.startswith("error: ") or "\nerror: " in err, err
    for fragment in fragments:
        assert fragment in err, (fragment, err)
    return err


# ----------------------------------------------------------------------------- defect 2: the race

def test_a_run_refused_for_a_held_lock_writes_no_manifest(tmp_path):
    """The manifest is written under the lock: a second method started on the same empty --run is
    refused without leaving its manifest over the first one's records."""
    with held_lock(tmp_path / "run"), pytest.raises(evaluate.RunError, match="in use by another running"):
        run_oracle(tmp_path / "run")
    assert not (tmp_path / "run" / evaluate.MANIFEST).exists()


def test_records_of_another_method_under_a_manifest_are_refused(tmp_path):
    """A folder left mixed by the race (one method's manifest over another's records) gives no score."""
    run_oracle(tmp_path / "oracle", TASKS[:3])
    evaluate.run(TASKS[:3], mldt.make_planner("embodied"), reference_backend(TASKS, broken={"t001"}),
                 tmp_path / "embodied", SETTINGS, progress=False)
    shutil.copy(tmp_path / "embodied" / evaluate.RECORDS, tmp_path / "oracle" / evaluate.RECORDS)
    with pytest.raises(evaluate.RunError, match="mixes two runs"):
        run_oracle(tmp_path / "oracle", TASKS[:3])
    with pytest.raises(evaluate.RunError, match="method 'embodied'"):
        evaluate.load_run(tmp_path / "oracle")


# ----------------------------------------------------------------------------- defects 3 and 4: stores

def _flipped(tmp_path: Path, byte: int) -> Path:
    data = bytearray(STORE.read_bytes())
    data[byte] ^= 0xFF
    path = tmp_path / STORE.name
    path.write_bytes(bytes(data))
    return path


def test_a_flipped_size_byte_is_named_and_nothing_is_cut(tmp_path, capsys):
    path = _flipped(tmp_path, 371)                   # the top byte of the second record's size
    before = path.read_bytes()
    with pytest.raises(llm.TranscriptError, match="byte 371 is corrupt"):
        transcripts.TranscriptStore(path)
    refused(["transcripts", str(path)], capsys, "byte 371", code=1)
    recorder = f"record={path}"
    refused(["complete", "hi", "--backend", f"replay:{path}", "--set", "live=smollm2-135m"], capsys,
            "byte 371", code=1)
    refused(["complete", "hi", "--backend", "http://127.0.0.1:9/v1", "--set", "model=m", "--set", recorder],
            capsys, "byte 371", code=1)
    assert path.read_bytes() == before


def test_a_record_that_does_not_decompress_refuses_the_next_write(tmp_path):
    """A corrupt record before the last one is corruption: the store writes nothing to the file."""
    path = tmp_path / "t.jsonl.gz"
    recorder = transcripts.RecordingBackend(llm.ScriptedBackend(lambda p: "answer " + p), transcripts.TranscriptStore(path))
    for i in range(3):
        recorder.complete(f"prompt {i}", 8)
    store = transcripts.TranscriptStore(path)
    offset, length = sorted(store._index.values())[0]
    data = bytearray(path.read_bytes())
    data[offset + length - 12] ^= 0x55               # inside the first completion's deflate data
    path.write_bytes(bytes(data))
    store = transcripts.TranscriptStore(path)                # opening reads headers only
    with pytest.raises(llm.TranscriptError, match=f"byte {offset} is corrupt"):
        transcripts.RecordingBackend(llm.ScriptedBackend(lambda p: "x"), store).complete("new prompt", 8)
    assert path.read_bytes() == bytes(data)


def test_a_corrupt_record_type_byte_is_an_error_not_a_traceback(tmp_path, capsys):
    path = _flipped(tmp_path, 372)                   # the second record's type byte
    refused(["eval", "--dataset", "indistribution", "--method", "mldt", "--replay", str(path),
             "--adapter", "adapters/smollm2-135m-mldt.gguf", "--limit", "1", "--run", str(tmp_path / "run")],
            capsys, "byte 372 is corrupt")


# ----------------------------------------------------------------------------- defect 5: one reader

@pytest.mark.parametrize("damage", ["duplicate", "other set"])
def test_report_refuses_the_records_eval_refuses(tmp_path, capsys, damage):
    run_dir = tmp_path / "run"
    run_oracle(run_dir, TASKS[:3])
    path = run_dir / evaluate.RECORDS
    lines = path.read_text().splitlines()
    if damage == "duplicate":
        extra = lines[0]
    else:                                            # a longtasks record pasted into an indistribution run
        extra = json.dumps(json.loads(lines[0]) | {"dataset": "longtasks", "task_id": "longtasks-0007"})
    path.write_text("\n".join(lines + [extra]) + "\n")
    with pytest.raises(evaluate.RunError):
        run_oracle(run_dir, TASKS[:3])
    with pytest.raises(evaluate.RunError):
        report.gather([run_dir])
    refused(["report", "--runs", str(run_dir), "--out", str(tmp_path / "report")], capsys, str(path))
    assert not (tmp_path / "report").exists()


# ----------------------------------------------------------------------------- defect 6: run files

@pytest.mark.parametrize("line", ["42", "[1, 2]", '{"success": true}', '{"task_id": 7}'])
def test_a_record_line_that_is_not_a_task_record_is_an_error(tmp_path, capsys, line):
    run_dir = tmp_path / "run"
    run_oracle(run_dir, TASKS[:2])
    path = run_dir / evaluate.RECORDS
    path.write_text(line + "\n" + path.read_text())
    with pytest.raises(evaluate.RunError, match="line 1 is not a task record"):
        run_oracle(run_dir, TASKS[:2])
    refused(["report", "--runs", str(run_dir), "--out", str(tmp_path / "out")], capsys, "line 1")


def test_a_records_file_replaced_by_a_directory_is_an_error(tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_oracle(run_dir, TASKS[:2])
    (run_dir / evaluate.RECORDS).unlink()
    (run_dir / evaluate.RECORDS).mkdir()
    refused(["report", "--runs", str(run_dir), "--out", str(tmp_path / "out")], capsys, "cannot be read")
    with pytest.raises(evaluate.RunError, match="cannot be read"):
        run_oracle(run_dir, TASKS[:2])


@pytest.mark.parametrize("limit", ["x", 0, [3], True])
def test_a_malformed_limit_in_the_manifest_is_an_error(tmp_path, capsys, limit):
    run_dir = tmp_path / "run"
    run_oracle(run_dir, TASKS[:2], ORACLE | {"limit": 2})
    path = run_dir / evaluate.MANIFEST
    manifest = json.loads(path.read_text())
    manifest["settings"]["limit"] = limit
    path.write_text(json.dumps(manifest))
    with pytest.raises(evaluate.RunError, match="settings.limit"):
        run_oracle(run_dir, TASKS[:4], ORACLE | {"limit": 4})
    refused(["report", "--runs", str(run_dir), "--out", str(tmp_path / "out")], capsys, "settings.limit")


# ----------------------------------------------------------------------------- defect 6: the data

@pytest.fixture()
def data_root(tmp_path, monkeypatch):
    """A copy of data/ holding three In-Distribution test tasks, which `eval` and `grade` load."""
    root = tmp_path / "data"
    (root / "tasks").mkdir(parents=True)
    shutil.copytree(datagen.DATA_DIR / "scenes", root / "scenes")
    shutil.copy(datagen.DATA_DIR / "classes.json", root / "classes.json")
    tests = [r for r in datagen.read_records("indistribution") if r["split"] == "test"][:3]
    (root / "tasks" / "indistribution.jsonl").write_text("".join(json.dumps(r) + "\n" for r in tests))
    monkeypatch.setattr(datagen, "load_tasks", functools.partial(datagen.load_tasks, root=root))
    return root


def _edit_task(root: Path, edit) -> Path:
    path = root / "tasks" / "indistribution.jsonl"
    records = [json.loads(line) for line in path.read_text().splitlines()]
    edit(records[1])
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    return path


def _edit_scene(root: Path, edit) -> Path:
    path = root / "tasks" / "indistribution.jsonl"
    layout = json.loads(path.read_text().splitlines()[0])["layout"]
    scene = root / "scenes" / f"{layout}.json"
    scene.write_text(json.dumps(edit(json.loads(scene.read_text()))))
    return scene


def _duplicate_node(scene: dict) -> dict:
    scene["nodes"].append(dict(scene["nodes"][3]))
    return scene


def _edge_to_nowhere(scene: dict) -> dict:
    scene["edges"].append({"from_id": scene["nodes"][3]["id"], "relation_type": "INSIDE", "to_id": 99999})
    return scene


DATA_DAMAGE = {
    "truncated task file": (lambda root: _truncate(root / "tasks" / "indistribution.jsonl", 0.6),
                            "is not a JSON task record"),
    "garbage task file": (lambda root: (root / "tasks" / "indistribution.jsonl").write_bytes(b"\x00garbage\n"),
                          "not a JSON task record"),
    "invalid UTF-8": (lambda root: (root / "tasks" / "indistribution.jsonl").write_bytes(
        (root / "tasks" / "indistribution.jsonl").read_bytes().replace(b"{", b"{\xff", 1)), "not UTF-8"),
    "truncated scene": (lambda root: _truncate(root / "scenes" / "layout00.json", 0.5, every=True), "not valid JSON"),
    "a task without goal": (lambda root: _edit_task(root, lambda r: r.pop("goal")), "'goal'"),
    "an unknown goal key": (lambda root: _edit_task(root, lambda r: r["goal"].update(bogus=1)), "'bogus'"),
    "a scene without edges": (lambda root: _edit_scene(root, lambda s: {"nodes": s["nodes"]}), "'edges' list"),
    "a scene that is a list": (lambda root: _edit_scene(root, lambda s: s["nodes"]), "'edges' list"),
    "an empty task file": (lambda root: (root / "tasks" / "indistribution.jsonl").write_text(""), "holds no tasks"),
    "an edge to a missing node": (lambda root: _edit_scene(root, _edge_to_nowhere), "99999 is not a node id"),
    "a duplicate node id": (lambda root: _edit_scene(root, _duplicate_node), "duplicate id"),
}


def _truncate(path: Path, share: float, every: bool = False) -> None:
    targets = sorted(path.parent.glob("*.json")) if every else [path]
    for target in targets:                           # every scene: whichever the tasks use
        data = target.read_bytes()
        target.write_bytes(data[:int(len(data) * share)])


@pytest.mark.parametrize("damage", sorted(DATA_DAMAGE))
def test_damaged_task_and_scene_files_are_refused_by_eval_and_grade(data_root, tmp_path, capsys, damage):
    make, fragment = DATA_DAMAGE[damage]
    make(data_root)
    refused(["eval", "--dataset", "indistribution", "--method", "oracle", "--run", str(tmp_path / "run")],
            capsys, fragment)
    assert not (tmp_path / "run" / evaluate.RECORDS).exists()
    submission = tmp_path / "plans.jsonl"
    submission.write_text(json.dumps({"task_id": "indistribution-0000", "plan": []}) + "\n")
    refused(["grade", str(submission), "--dataset", "indistribution"], capsys, fragment)


def test_a_damaged_training_file_is_refused_by_corpus(data_root, tmp_path, capsys):
    (data_root / "tasks" / "train.jsonl").write_bytes(b"\x00garbage\n")
    refused(["corpus", "--method", "mldt", "--teacher", "oracle", "--limit", "2", "--out", str(tmp_path / "c")],
            capsys, "not a JSON task record")
    assert not (tmp_path / "c").exists()


def test_the_intact_copy_of_the_data_loads_and_grades(data_root, tmp_path, capsys):
    """The fixture itself is sound: the damage, not the copy, is what the test above refuses."""
    assert cli.main(["eval", "--dataset", "indistribution", "--method", "oracle", "--run",
                     str(tmp_path / "run")]) == 0
    assert "SR 100.00 %" in capsys.readouterr().out


def test_a_task_the_oracle_cannot_plan_is_a_run_error_naming_it(tmp_path):
    """A goal of a valid kind that no plan reaches (here: hold a milk, which the oracle does not plan)
    is faulty task data: a RunError naming the task, not an OracleError traceback."""
    task = TASKS[0]
    faulty = task.__class__(task.task_id, task.dataset, task.scene, {"holds_milk_1": 1}, 4, {})
    with pytest.raises(evaluate.RunError, match=f"task {task.task_id} .*no plan reaches its goal"):
        run_oracle(tmp_path / "run", [faulty])
    assert not (tmp_path / "run" / evaluate.RECORDS).exists()


# ----------------------------------------------------------------------------- defect 7

def test_a_refused_second_eval_leaves_the_manifest_as_it_was(tmp_path):
    run_dir = tmp_path / "run"
    run_oracle(run_dir, TASKS[:2], ORACLE | {"limit": 2})
    before = (run_dir / evaluate.MANIFEST).read_bytes()
    with held_lock(run_dir), pytest.raises(evaluate.RunError, match="in use"):
        run_oracle(run_dir, TASKS[:4], ORACLE | {"limit": 4})
    assert (run_dir / evaluate.MANIFEST).read_bytes() == before


# ----------------------------------------------------------------------------- defect 8: import-lid

def _lid_pickle(tmp_path: Path, task_id=101, goal=None, raw_task_id: bytes | None = None) -> Path:
    """A one-sample LID pickle built from a shipped task; `raw_task_id` splices pickle opcodes in
    place of the task id (for structures the pickler itself cannot write)."""
    record = next(r for r in datagen.read_records("indistribution") if r["split"] == "test")
    graph = datagen.task_graph(record)
    sample = {"task_id": task_id, "task_name": "setup_table", "env_id": 1, "init_rooms": ["kitchen"],
              "init_graph": graph, "task_goal": {0: goal or record["goal"], 1: goal or record["goal"]}}
    data = pickle.dumps([sample], protocol=2)
    if raw_task_id is not None:
        marker = b"J" + struct.pack("<i", 987654321)
        assert task_id == 987654321 and data.count(marker) == 1
        data = data.replace(marker, raw_task_id)
    path = tmp_path / "InDistributation.p"
    path.write_bytes(data)
    return path


def test_import_lid_refuses_a_pickle_bomb(tmp_path, capsys):
    bomb = ["x"]
    for _ in range(22):                              # 4 million leaves from a few hundred bytes
        bomb = [bomb, bomb]
    path = _lid_pickle(tmp_path, task_id=bomb)
    assert path.stat().st_size < 100_000
    refused(["import-lid", str(path)], capsys, "pickle bomb")
    assert not path.with_suffix(".jsonl").exists()


def test_import_lid_refuses_a_task_id_nested_100000_deep(tmp_path, capsys):
    nested = b"]" * 100_001 + b"a" * 100_000          # EMPTY_LIST x n+1, then APPEND x n
    path = _lid_pickle(tmp_path, task_id=987654321, raw_task_id=nested)
    refused(["import-lid", str(path)], capsys, "deep")
    assert not path.with_suffix(".jsonl").exists()


def test_import_lid_refuses_an_unknown_goal_key(tmp_path, capsys):
    path = _lid_pickle(tmp_path, goal={"bogus": 1})
    refused(["import-lid", str(path)], capsys, "sample 0", "'bogus'")
    assert not path.with_suffix(".jsonl").exists()


def test_import_lid_refuses_a_forged_memo_index_without_allocating(tmp_path):
    """Six bytes whose memo index makes the C unpickler allocate 32 GB: under a 2 GB address-space
    limit the import still ends in a clear error."""
    pytest.importorskip("resource")
    path = tmp_path / "memo.p"
    path.write_bytes(b"\x80\x02N" + b"r\xff\xff\xff\x7f" + b".")   # LONG_BINPUT 2**31 - 1
    limit = 2 << 30
    code = textwrap.dedent(f"""
        import resource, sys
        sys.path.insert(0, {str(ROOT)!r})
        resource.setrlimit(resource.RLIMIT_AS, ({limit}, {limit}))
        import cli
        sys.exit(cli.main(["import-lid", {str(path)!r}]))
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert (done.returncode, done.stderr.splitlines()[-1:]) == (2, ["error: expected a list of task dicts, "
                                                                    "found NoneType"])


# ----------------------------------------------------------------------------- defect 12: --set

@pytest.mark.parametrize("setting, fragment", [
    ("n_ctx=abc", 'n_ctx="abc" is not allowed: n_ctx takes an integer from 16 to 131072'),
    ("repeat_penalty=null", "repeat_penalty takes a number from 0.01 to 100"),
    ("threads=[1]", "threads takes an integer from 1 to 1024"),
    ("n_ctx=1000000000", "n_ctx takes an integer from 16 to 131072"),
    ("top_p=NaN", "top_p takes a number from 0 to 1"),
    ("seed=true", "seed takes an integer"),
    ("record=5", "record takes a non-empty string"),
])
def test_set_values_are_checked_naming_the_setting_and_its_range(tmp_path, capsys, setting, fragment):
    refused(["eval", "--dataset", "indistribution", "--method", "mldt", "--limit", "1", "--set", setting,
             "--run", str(tmp_path / "run")], capsys, fragment)
    refused(["complete", "hi", "--set", setting], capsys, fragment, code=1)
    assert not (tmp_path / "run").exists()
