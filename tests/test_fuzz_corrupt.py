"""Corrupted copies (random byte flips and truncations, fixed seeds) of a transcript store, a run
directory and a scene: each gives a clear error (the kit's own exception type) or a refusal to
write, and nothing readable is lost: a refused write leaves the file byte for byte as it was, and
a write that goes ahead keeps every record that could be read before it (issue 32)."""
from __future__ import annotations

import contextlib
import io
import json
import random
import shutil
import warnings
from pathlib import Path

import pytest

import cli
import datagen
import evaluate
from backends import llm
from backends import transcripts
import mldt
from conftest import SETTINGS, TASKS

ROOT = Path(__file__).resolve().parent.parent
SHIPPED_STORE = ROOT / "data" / "transcripts" / "smollm2-135m+smollm2-135m-mldt.jsonl.gz"
ORACLE = SETTINGS | {"method": "oracle"}


def corruptions(data: bytes, seed: int, flips: int, cuts: int) -> list[tuple[str, bytes]]:
    """`flips` copies with one byte replaced by another value and `cuts` copies cut short."""
    rng, out = random.Random(seed), []
    for _ in range(flips):
        at = rng.randrange(len(data))
        copy = bytearray(data)
        copy[at] = (copy[at] + rng.randrange(1, 256)) % 256
        out.append((f"byte {at} set to {copy[at]}", bytes(copy)))
    for _ in range(cuts):
        at = rng.randrange(1, len(data))
        out.append((f"cut at byte {at}", data[:at]))
    return out


# ----------------------------------------------------------------------------- transcript stores

def _open(path: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")              # a cut-off last record is reported by a warning
        return transcripts.TranscriptStore(path)


def check_store(path: Path, originals: dict[str, dict]) -> str:
    """Summarise, open, read and write the store at `path`; what happened: refused, refused to
    write, written. `mldt transcripts` fails exactly where a write is refused."""
    before = path.read_bytes()
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), \
            contextlib.redirect_stderr(io.StringIO()) as err:
        warnings.simplefilter("ignore")
        summary = cli.main(["transcripts", str(path)])
    assert summary in (0, 1) and (summary == 0 or err.getvalue().startswith("error: ")), err.getvalue()
    try:
        store = _open(path)
    except llm.TranscriptError:
        assert path.read_bytes() == before and summary == 1
        return "refused"
    readable = {}
    for key, record in originals.items():
        try:
            found = store.get(key)
        except llm.TranscriptError:
            continue
        if found is not None:
            assert found == record                   # never another record than the one written
            readable[key] = found
    try:
        store.identities()
    except llm.TranscriptError:
        pass
    new = llm.Completion("new text", 1, 2, 0.0, "stop")
    try:
        store.add("ff" * 32, "ee" * 32, "a new prompt", 8, (), None, new)
    except llm.TranscriptError:
        assert path.read_bytes() == before and summary == 1
        return "refused to write"
    assert summary == 0
    after = _open(path)
    assert after.torn_bytes == 0 and after.get("ff" * 32)["text"] == "new text"
    for key, record in readable.items():
        assert after.get(key) == record
    return "written"


def _small_store(path: Path) -> dict[str, dict]:
    recorder = transcripts.RecordingBackend(llm.ScriptedBackend(lambda p: f"walk to the {p}\n" * 3),
                                    transcripts.TranscriptStore(path))
    for room in ("kitchen", "bathroom", "bedroom", "livingroom", "hallway"):
        recorder.complete(room, 16, ["\n\n"])
    store = transcripts.TranscriptStore(path)
    return {key: store.get(key) for key in store.keys()}


def test_random_flips_and_cuts_of_a_store_are_refused_or_lose_nothing(tmp_path):
    original = tmp_path / "original.jsonl.gz"
    records = _small_store(original)
    outcomes: dict[str, int] = {}
    for number, (what, data) in enumerate(corruptions(original.read_bytes(), seed=32, flips=300, cuts=100)):
        path = tmp_path / f"copy{number}.jsonl.gz"
        path.write_bytes(data)
        try:
            outcome = check_store(path, records)
        except AssertionError as err:
            raise AssertionError(f"{what}: {err}") from None
        outcomes[outcome] = outcomes.get(outcome, 0) + 1
        path.unlink()
    # every kind of outcome occurs: corruption found on opening, before writing, and cut-off writes
    assert set(outcomes) == {"refused", "refused to write", "written"}, outcomes


@pytest.mark.parametrize("byte", [371, 372])       # the second record's size (top byte) and type
def test_the_two_bytes_of_the_issue_on_a_shipped_store(tmp_path, byte):
    data = bytearray(SHIPPED_STORE.read_bytes())
    data[byte] ^= 0xFF
    path = tmp_path / SHIPPED_STORE.name
    path.write_bytes(bytes(data))
    with pytest.raises(llm.TranscriptError, match=f"byte {byte} is corrupt"):
        transcripts.TranscriptStore(path)
    assert check_store(path, {}) == "refused"


# ----------------------------------------------------------------------------- run directories

def _lines(path: Path) -> list[bytes]:
    return path.read_bytes().split(b"\n") if path.exists() else []


def test_random_flips_and_cuts_of_a_run_directory_are_refused_or_lose_nothing(tmp_path):
    original = tmp_path / "original"
    evaluate.run(TASKS[:4], mldt.make_planner("oracle"), None, original, ORACLE, progress=False)
    files = {name: (original / name).read_bytes() for name in (evaluate.MANIFEST, evaluate.RECORDS)}
    cases = [(name, what, data) for name, good in sorted(files.items())
             for what, data in corruptions(good, seed=len(name), flips=60, cuts=20)]
    outcomes: dict[str, int] = {}
    for number, (name, what, data) in enumerate(cases):
        run_dir = tmp_path / f"copy{number}"
        shutil.copytree(original, run_dir)
        (run_dir / name).write_bytes(data)
        before = {n: (run_dir / n).read_bytes() for n in files}
        try:
            evaluate.load_run(run_dir)
            records = evaluate.run(TASKS[:4], mldt.make_planner("oracle"), None, run_dir, ORACLE, progress=False)
        except evaluate.RunError:
            assert {n: (run_dir / n).read_bytes() for n in files} == before, f"{name}, {what}"
            outcomes["refused"] = outcomes.get("refused", 0) + 1
            continue
        untouched = set(files[evaluate.RECORDS].split(b"\n")) & set(before[evaluate.RECORDS].split(b"\n"))
        assert untouched - {b""} <= set(_lines(run_dir / evaluate.RECORDS)), f"{name}, {what}: a record was lost"
        assert sorted(r["task_id"] for r in records) == [t.task_id for t in TASKS[:4]]
        outcomes["resumed"] = outcomes.get("resumed", 0) + 1
        shutil.rmtree(run_dir)
    assert set(outcomes) == {"refused", "resumed"}, outcomes


# ----------------------------------------------------------------------------- scenes

def test_random_flips_and_cuts_of_a_scene_are_refused_or_load_a_valid_scene(tmp_path):
    tasks = [r for r in datagen.read_records("indistribution") if r["split"] == "test"
             and r["layout"] == "layout00"][:2]
    scene = (datagen.DATA_DIR / "scenes" / "layout00.json").read_bytes()
    classes = (datagen.DATA_DIR / "classes.json").read_bytes()
    task_file = "".join(json.dumps(r) + "\n" for r in tasks).encode()
    outcomes: dict[str, int] = {}
    for number, (what, data) in enumerate(corruptions(scene, seed=6, flips=150, cuts=30)):
        root = tmp_path / f"data{number}"
        (root / "scenes").mkdir(parents=True)
        (root / "tasks").mkdir()
        (root / "scenes" / "layout00.json").write_bytes(data)
        (root / "classes.json").write_bytes(classes)
        (root / "tasks" / "indistribution.jsonl").write_bytes(task_file)
        try:
            loaded = datagen.load_tasks("indistribution", root=root)
        except datagen.DataError:
            outcomes["refused"] = outcomes.get("refused", 0) + 1
            continue
        finally:
            assert (root / "scenes" / "layout00.json").read_bytes() == data
        try:                                          # a scene that loads is one the executor can use
            evaluate.run(loaded, mldt.make_planner("oracle"), None, root / "run", ORACLE, progress=False)
        except evaluate.RunError as err:
            assert "no plan reaches its goal" in str(err), f"{what}: {err}"
        outcomes["loaded"] = outcomes.get("loaded", 0) + 1
        shutil.rmtree(root)
    assert set(outcomes) == {"refused", "loaded"}, outcomes
