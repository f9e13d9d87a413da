"""End-to-end test with the real default model (SmolLM2-135M-Instruct through llama.cpp): every
method, with 3 retrieved demos, plans the shortest task(s) of each test set and the plan is executed,
whatever the model writes. Marked `e2e`; skipped when the model file or the data are absent.
Generation is capped at E2E_MAX_TOKENS per call and one task per set is planned (MLDT_E2E_TASKS=N
for more) to keep it to a couple of minutes on 2 cores; the caps of real runs are mldt.MAX_TOKENS."""
from __future__ import annotations

import os

import pytest

import datagen
import fetch
import backends
import mldt
import prompts
import sim

pytestmark = pytest.mark.e2e

E2E_MAX_TOKENS = 40
TASKS_PER_SET = int(os.environ.get("MLDT_E2E_TASKS", "1"))
LLM_METHODS = [m for m in mldt.METHODS if m != "oracle"]


def _ready():
    model = fetch.MODELS[fetch.DEFAULT_MODEL].path
    return model.is_file() and all(prompts.pool_path(name).is_file() for name in prompts.POOLS) and all(
        (datagen.DATA_DIR / "tasks" / f"{name}.jsonl").is_file() for name in datagen.DATASETS)


pytestmark = [pytestmark, pytest.mark.skipif(not _ready(), reason="model, data/ or data/demos/ missing")]


@pytest.fixture(scope="module")
def backend():
    model = backends.open_backend("smollm2-135m")
    yield model
    model.close()


def _small_tasks(dataset):
    """The tasks with the fewest min-steps (short prompts), by task id among equals."""
    tasks = datagen.load_tasks(dataset)
    return sorted(tasks, key=lambda t: (t.min_steps, t.task_id))[:TASKS_PER_SET]


# Every method on one test set, every set by at least one method: each N=3 prompt is about 2,000
# tokens of prefill, so all 20 pairs took 9 minutes of a 15-minute suite on 2 cores.
METHOD_SETS = [(method, datagen.DATASETS[i % len(datagen.DATASETS)]) for i, method in enumerate(LLM_METHODS)]


@pytest.mark.parametrize("method, dataset", METHOD_SETS)
def test_every_method_runs_with_the_real_model(backend, method, dataset):
    planned = 0
    for task in _small_tasks(dataset):
        planner = mldt.make_planner(method, demos=3, max_tokens=E2E_MAX_TOKENS)
        result = planner.plan(task, backend)              # the shortest tasks' prompts fit the context
        assert result.calls == len(result.outputs) >= 1
        for output in result.outputs:
            assert output["tokens_out"] <= E2E_MAX_TOKENS
            assert output["prompt"].count("\ndef task():\n") == 4     # 3 demos + the query
            assert output["finish_reason"] in ("stop", "length", "loop")
        for line in result.plan:
            assert not isinstance(sim.parse_line(line), sim.ScriptError), line
        execution = sim.execute(task.scene, result.plan, task.goal, rules="mldt")
        if not result.plan:
            assert execution.executable and not execution.success     # an empty plan, as such
        planned += 1
    assert planned == TASKS_PER_SET


def test_every_method_and_every_set_is_run():
    assert {m for m, _ in METHOD_SETS} == set(LLM_METHODS) and {d for _, d in METHOD_SETS} == set(datagen.DATASETS)


def test_grammar_constrained_decoding_gives_only_calls(backend):
    task = _small_tasks("indistribution")[0]
    result = mldt.make_planner("mldt", demos=3, grammar=True, max_tokens=E2E_MAX_TOKENS).plan(task, backend)
    assert result.outputs[0]["level"] == "task"
    checked = 0
    for output in result.outputs:
        if output["finish_reason"] != "stop":
            continue                                  # cut mid-line by the cap: the last line may be partial
        if output["level"] == "task":                 # only comments and subtask lines can be written
            assert all(line.startswith("#") for line in output["dropped"]), output["text"]
        else:                                         # only calls, and every call parses
            assert output["dropped"] == [], output["text"]
        checked += 1
    assert checked >= 1, [o["finish_reason"] for o in result.outputs]


def test_token_caps_are_twice_the_longest_perfect_answer(backend):
    """mldt.MAX_TOKENS only bounds run-ons: every perfect answer of the longest set fits in half."""
    longest: dict[str, int] = {}
    for method in mldt.PAPER_MODES:
        planner = mldt.make_planner(method)
        for task in datagen.load_tasks("longtasks"):
            for record in planner.reference_records(task):
                tokens = len(backend.tokenize(record["answer"]))
                longest[record["level"]] = max(longest.get(record["level"], 0), tokens)
    assert set(longest) == set(mldt.LEVELS)
    for level, tokens in longest.items():
        assert 2 * tokens <= mldt.MAX_TOKENS[level], (level, tokens)
