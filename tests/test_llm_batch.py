"""Batched decoding (batched.py) and parallel runs (evaluate.run with parallel=K): a real llama.cpp
batch of several shipped prompts gives byte for byte what one call at a time gives, and a run of K
tasks at once writes the sequential run's records in the sequential run's order (replayed from a
shipped transcript, and live on a few tasks with the real model)."""
from __future__ import annotations

import threading
from pathlib import Path

import pytest

import backends
import cli
import datagen
import evaluate
import runs
import fetch
import live
from backends import batched as batching
from backends import llm
from backends import transcripts
import reproduce
from conftest import needs_model

ROOT = Path(__file__).resolve().parents[1]
ADAPTER = ROOT / "adapters" / "smollm2-135m-mldt.gguf"
ROW = "mldt-smollm2-135m-smollm2-135m-mldt-n0"           # the fine-tuned MLDT row: short prompts
needs_adapter = pytest.mark.skipif(not ADAPTER.is_file(), reason="the shipped MLDT adapter is missing")


def shipped_row(dataset: str) -> tuple[dict, Path]:
    found = {(name, d): (manifest, path) for name, d, manifest, path in reproduce.shipped_runs()}
    return found[(ROW, dataset)]


def in_threads(complete, calls: list[tuple]) -> list:
    """complete(*call) for every call, each in its own thread, all started together."""
    out: list = [None] * len(calls)

    def one(index):
        out[index] = complete(*calls[index][:3], **({"until": calls[index][3]} if len(calls[index]) > 3 else {}))

    threads = [threading.Thread(target=one, args=(i,)) for i in range(len(calls))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return out


def fields(c: llm.Completion) -> tuple:
    return c.text, c.tokens_in, c.tokens_out, c.finish_reason, c.key


# ----------------------------------------------------------------------------------------------------
# the real batch

@pytest.fixture(scope="module")
def batched():
    if fetch.verify(fetch.MODELS[fetch.DEFAULT_MODEL]) is not None:
        pytest.skip("default model missing: run `make model`")
    backend = batching.BatchedLlamaBackend(fetch.DEFAULT_MODEL, slots=3)
    yield backend
    backend.close()


@pytest.fixture(scope="module")
def shipped_calls() -> list[dict]:
    """Six shipped action-level calls of the fine-tuned MLDT row (distinct short prompts, no grammar)."""
    store = transcripts.TranscriptStore(reproduce.TRANSCRIPTS_DIR / "smollm2-135m+smollm2-135m-mldt.jsonl.gz")
    records = (store.get(key) for key in sorted(store.keys()))
    calls = [r for r in records if "text" in r and r["max_tokens"] == 256 and r["grammar"] is None]
    return calls[:6]


@pytest.mark.e2e
@needs_model
def test_a_batch_of_shipped_prompts_is_byte_identical_to_one_call_at_a_time(batched, shipped_calls):
    assert batching.IDENTICAL and batched.identity() == batched.sequential.identity()
    calls = [(c["prompt"], 64, c["stop"]) for c in shipped_calls]
    # an `until` cut and an early cap too, so that sequences end in each of the ways LlamaBackend's do
    first_line = llm.Until("first-line", lambda text: True)
    calls += [(shipped_calls[0]["prompt"], 64, [], first_line), (shipped_calls[1]["prompt"], 5, [])]
    before = batched._scheduler.steps
    together = in_threads(batched.complete, calls)          # 8 calls in 3 slots: freed slots are refilled
    alone = [llm.ask(batched.sequential, *call[:3], grammar=None, until=call[3] if len(call) > 3 else None)
             for call in calls]
    assert [fields(c) for c in together] == [fields(c) for c in alone]
    assert together[6].finish_reason == "decided" and together[7].finish_reason == "length"
    decoded = sum(c.tokens_out for c in together)
    assert batched._scheduler.steps - before < decoded * 0.6   # steps decoded several sequences at once


@pytest.mark.e2e
@needs_model
def test_grammar_calls_fall_back_to_sequential_decoding(batched, shipped_calls):
    grammar = 'root ::= "walk" [a-z ]{1,12} "\\n"'
    call = (shipped_calls[0]["prompt"], 24, [])
    before = batched._scheduler.steps
    alone = batched.sequential.complete(*call, grammar=grammar)
    assert fields(batched.complete(*call, grammar=grammar)) == fields(alone)
    assert batched._scheduler.steps == before


@pytest.mark.e2e
@needs_model
@needs_adapter
def test_adapter_calls_are_decoded_one_at_a_time(shipped_calls):
    backend = batching.BatchedLlamaBackend(fetch.DEFAULT_MODEL, slots=2, adapter=str(ADAPTER))
    assert backend._scheduler is None and backend.identity() == backend.sequential.identity()
    calls = [(c["prompt"], c["max_tokens"], c["stop"]) for c in shipped_calls[:2]]
    assert [c.text for c in in_threads(backend.complete, calls)] == [c["text"] for c in shipped_calls[:2]]


# ----------------------------------------------------------------------------------------------------
# parallel runs

def test_parallel_replay_writes_the_sequential_records_in_the_same_order(tmp_path, monkeypatch):
    manifest, transcript = shipped_row("novelscenes")
    tasks = datagen.load_tasks("novelscenes")[:10]

    def replay(run_dir, parallel):
        return runs.evaluate_dataset(
            "novelscenes", "mldt", reproduce.replay_backend(transcript, manifest["backend"]), run_dir,
            model=manifest["settings"]["model"], adapter=manifest["settings"]["adapter"], progress=False,
            load=lambda _: tasks, stop_when_decided=True, parallel=parallel, limit=len(tasks),
            rule_options=evaluate.run_rules(manifest["settings"])[1])

    one = replay(tmp_path / "one", 1)
    # The first task to do is held until the second has finished, so that a record written as its
    # task finishes would come out of order.
    todo = sorted(tasks, key=evaluate.prompt_order(tasks, *_planner_and_backend(manifest, transcript)))
    released, run_task = threading.Event(), evaluate.run_task

    def held(task, *args):
        if task is todo[0]:
            assert released.wait(120), "the second task never finished: the tasks did not run at once"
        record = run_task(task, *args)
        if task is todo[1]:
            released.set()
        return record

    monkeypatch.setattr(evaluate, "run_task", held)
    four = replay(tmp_path / "four", 4)
    assert [evaluate.comparable(r) for r in four] == [evaluate.comparable(r) for r in one]
    lines = lambda d: [evaluate.comparable(r) for r in evaluate.read_records(d / evaluate.RECORDS)]
    assert lines(tmp_path / "four") == lines(tmp_path / "one")          # the same file, line for line
    assert lines(tmp_path / "one")[0]["task_id"] == todo[0].task_id
    assert evaluate.load_run(tmp_path / "four")[0]["backend"] == evaluate.load_run(tmp_path / "one")[0]["backend"]


def _planner_and_backend(manifest, transcript):
    return reproduce.manifest_planner(manifest), reproduce.replay_backend(transcript, manifest["backend"])


def test_a_failing_task_in_a_parallel_run_keeps_the_records_before_it(tmp_path):
    manifest, transcript = shipped_row("noveltasks")
    tasks = datagen.load_tasks("noveltasks")[:6]
    planner, backend = _planner_and_backend(manifest, transcript)
    failing_prompts = {evaluate.first_prompt(tasks[3], planner, backend)}

    class FailsOnTask3:
        def complete(self, prompt, *args, **kwargs):
            if prompt in failing_prompts:
                raise llm.LLMError("the server went away")
            return backend.complete(prompt, *args, **kwargs)

        def __getattr__(self, name):
            return getattr(backend, name)

    settings = {"dataset": "noveltasks", "method": "mldt", "rules": "mldt",
                "rule_options": evaluate.run_rules(manifest["settings"])[1]}    # the row's, as it replays
    with pytest.raises(llm.LLMError, match="went away"):
        evaluate.run(tasks, planner, FailsOnTask3(), tmp_path, settings, progress=False, parallel=3)
    done = [r["task_id"] for r in evaluate.read_records(tmp_path / evaluate.RECORDS)]
    assert done == [t.task_id for t in tasks[:3]]          # as the sequential run stops: before the failing task
    again = evaluate.run(tasks, planner, backend, tmp_path, settings, progress=False, parallel=3)
    assert [r["task_id"] for r in again] == [t.task_id for t in tasks]


def test_parallel_must_be_a_positive_count(tmp_path, capsys):
    with pytest.raises(evaluate.RunError, match="parallel"):
        evaluate.run([], None, None, tmp_path, {}, parallel=0)
    assert cli.main(["eval", "--dataset", "indistribution", "--method", "oracle", "--parallel", "0",
                     "--run", str(tmp_path / "r")]) == 2
    assert "--parallel >= 1" in capsys.readouterr().err
    with pytest.raises(llm.LLMError, match="parallel"):
        backends.open_backend("replay:" + str(tmp_path / "t.jsonl.gz"), parallel="four")


@pytest.mark.e2e
@needs_model
def test_a_live_parallel_run_matches_the_sequential_run(tmp_path):
    """Three tasks of MLDT with the real default model (no demos, short caps to keep it quick): K=3 at
    once, batched, and one at a time."""
    import mldt
    tasks = datagen.load_tasks("indistribution")[:3]
    planner = mldt.make_planner("mldt", max_tokens=32, stop_when_decided="mldt")
    settings = {"dataset": "indistribution", "method": "mldt", "rules": "mldt"}
    records, store = {}, tmp_path / "t.jsonl.gz"
    for parallel in (1, 3):
        backend = evaluate.open_model("mldt", None, parallel=parallel)
        recorder = live.recording_backend(backend, store) if parallel > 1 else backend
        records[parallel] = evaluate.run(tasks, planner, recorder, tmp_path / str(parallel), settings,
                                         progress=False, parallel=parallel)
        if parallel > 1:
            assert type(backend).__name__ == "BatchedLlamaBackend" and backend._scheduler.steps > 0
            backend.close()
    assert [evaluate.comparable(r) for r in records[3]] == [evaluate.comparable(r) for r in records[1]]
    # the threads recorded every call into the one store, whole, and it replays the run
    keys = {o["key"] for r in records[3] for o in r["outputs"]}
    recorded = transcripts.TranscriptStore(store)
    assert len(keys) > 3 and set(recorded.keys()) == keys and recorded.torn_bytes == 0
    replay = transcripts.ReplayBackend(recorded, match={})
    again = evaluate.run(tasks, planner, replay, tmp_path / "replay", settings, progress=False, parallel=3)
    assert [evaluate.comparable(r) for r in again] == [evaluate.comparable(r) for r in records[1]]
