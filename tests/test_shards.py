"""`mldt eval --shard I/N` and `mldt merge`: N shards of a replayed row merge into the records of one run."""
from __future__ import annotations

import json

import pytest

import cli
import evaluate
import reproduce
import runs

ROW, DATASET, LIMIT = "mldt-smollm2-135m-smollm2-135m-mldt-n0", "indistribution", 10


@pytest.fixture(scope="module")
def shipped():
    found = {(name, dataset): (manifest, transcript)
             for name, dataset, manifest, transcript in reproduce.shipped_runs()}
    return found[(ROW, DATASET)]


def _run(shipped, run_dir, shard=None):
    manifest, transcript = shipped
    settings = manifest["settings"]
    return runs.evaluate_dataset(
        DATASET, settings["method"], reproduce.replay_backend(transcript, manifest["backend"]), run_dir,
        demos=settings.get("demos", 0), limit=LIMIT, model=settings.get("model"), adapter=settings.get("adapter"),
        progress=False, stop_when_decided=True, shard=shard, rule_options=evaluate.run_rules(settings)[1])


def test_the_shards_split_the_tasks_and_merge_into_one_run(shipped, tmp_path):
    whole = _run(shipped, tmp_path / "whole")
    parts = [_run(shipped, tmp_path / f"part{i}", shard=(i, 3)) for i in (1, 2, 3)]
    ids = [[r["task_id"] for r in part] for part in parts]
    assert sorted(sum(ids, [])) == sorted(r["task_id"] for r in whole) and len(set(sum(ids, []))) == LIMIT
    assert ids[0] == sorted(r["task_id"] for r in whole)[0::3]
    assert json.loads((tmp_path / "part2" / "manifest.json").read_text())["settings"]["shard"] == "2/3"

    merged = runs.merge(tmp_path / "merged", [tmp_path / f"part{i}" for i in (3, 1, 2)])
    assert [evaluate.comparable(r) for r in merged] == \
        [evaluate.comparable(r) for r in sorted(whole, key=lambda r: r["task_id"])]
    before = (tmp_path / "merged" / "records.jsonl").read_bytes()
    again = _run(shipped, tmp_path / "merged")          # the unsharded run resumes it: nothing to do
    assert [r["task_id"] for r in again] == [r["task_id"] for r in whole]
    assert (tmp_path / "merged" / "records.jsonl").read_bytes() == before


def test_merge_refuses_what_is_not_the_n_parts_of_one_run(shipped, tmp_path, capsys):
    for i in (1, 2):
        _run(shipped, tmp_path / f"part{i}", shard=(i, 2))
    _run(shipped, tmp_path / "third", shard=(1, 3))
    _run(shipped, tmp_path / "whole")
    cases = [([tmp_path / "part1"], "give each of the N shards"),
             ([tmp_path / "part1", tmp_path / "part1"], "are both shard 1/2"),
             ([tmp_path / "part1", tmp_path / "third"], "give each of the N shards"),
             ([tmp_path / "part1", tmp_path / "whole"], "is not a shard")]
    for dirs, message in cases:
        code = cli.main(["merge", str(tmp_path / "out"), *map(str, dirs)])
        assert code == 2 and message in capsys.readouterr().err
        assert not (tmp_path / "out" / "manifest.json").exists()
    assert cli.main(["merge", str(tmp_path / "out"), str(tmp_path / "part2"), str(tmp_path / "part1")]) == 0
    assert cli.main(["merge", str(tmp_path / "out"), str(tmp_path / "part1"), str(tmp_path / "part2")]) == 2
    assert "holds a run already" in capsys.readouterr().err


@pytest.mark.parametrize("text", ["0/2", "3/2", "1", "a/b", "1/٢", "1/0"])
def test_a_malformed_shard_is_a_message(text, tmp_path, capsys):
    code = cli.main(["eval", "--dataset", DATASET, "--method", "oracle", "--shard", text, "--run", str(tmp_path / "r")])
    assert code == 2 and "write I/N" in capsys.readouterr().err


def test_the_stores_of_two_shards_merge_into_one_that_replays_the_merged_run(tmp_path):
    """Two machines each run a shard and record into their own store; `mldt merge` joins the run
    directories and `mldt transcripts merge` the stores, and the merged store replays the merged run."""
    import mldt
    from backends import transcripts
    from conftest import SETTINGS, TASKS, reference_backend
    planner = mldt.make_planner("embodied")
    for part in (1, 2):
        store = transcripts.TranscriptStore(tmp_path / f"machine{part}.jsonl.gz")
        recorder = transcripts.RecordingBackend(reference_backend(TASKS, broken={"t003"}), store)
        evaluate.run(runs.shard_tasks(TASKS, (part, 2)), planner, recorder, tmp_path / f"part{part}",
                     {**SETTINGS, "shard": f"{part}/2"}, progress=False)
    merged = runs.merge(tmp_path / "merged", [tmp_path / "part1", tmp_path / "part2"])
    out = tmp_path / "all.jsonl.gz"
    assert cli.main(["transcripts", "merge", str(out), str(tmp_path / "machine1.jsonl.gz"),
                     str(tmp_path / "machine2.jsonl.gz")]) == 0
    replay = transcripts.ReplayBackend(transcripts.TranscriptStore(out), identity={"kind": "scripted"})
    again = evaluate.run(TASKS, planner, replay, tmp_path / "replayed", SETTINGS, progress=False)
    assert [evaluate.comparable(r) for r in again] == [evaluate.comparable(r) for r in merged]
    assert len(transcripts.TranscriptStore(out)) == len(TASKS)
    # a key two machines answered differently is refused, and nothing is written
    other = transcripts.TranscriptStore(tmp_path / "other.jsonl.gz")
    planner.plan(TASKS[0], transcripts.RecordingBackend(reference_backend(TASKS, broken={"t000"}), other))
    assert cli.main(["transcripts", "merge", str(tmp_path / "bad.jsonl.gz"), str(out), str(other.path)]) == 2
    assert not (tmp_path / "bad.jsonl.gz").exists()
    assert cli.main(["transcripts", "merge", str(out), str(other.path)]) == 2      # OUT exists: a new file only
