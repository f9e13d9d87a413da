"""The planners (mldt.py) and demo pools (prompts.py): end-to-end agreement of rendering, parsing and
execution (a scripted backend answering every prompt with its reference answer reaches 100 % SR and
Exe), the paper's call structure per method, demo retrieval and pool files, and robustness to
whatever a model writes."""
from __future__ import annotations

import gzip
import json

import pytest

import datagen
from backends import llm
import mldt
import oracle
import prompts as P
import sim
from conftest import apartment

LLM_METHODS = [m for m in mldt.METHODS if m != "oracle"]


def _task(objects, goal, task_id="t-0"):
    scene = apartment(objects)
    return sim.Task(task_id, "handmade", scene, goal, oracle.min_steps(scene.to_graph(), goal), {})


def _two_target_task():
    return _task([(332, "cutleryfork", 129), (333, "cutleryfork", 128), (334, "plate", 50),
                  (335, "milk", 149)],
                 {"closed_152": 1, "turnon_152": 1, "inside_cutleryfork_152": 2, "on_milk_123": 1,
                  "inside_plate_152": 1})


def _answer_by_body(references):
    """A scripted model that knows the reference answer of every prompt body, whatever demos
    precede it (the body starts at the last location or task line)."""
    bodies = {}
    for _, prompt, answer in references:
        bodies[_body(prompt)] = answer

    def answer(prompt):
        return bodies.get(_body(prompt), "")
    return answer


def _body(prompt):
    cut = max(prompt.rfind("# key object location:"), prompt.rfind("# task:"))
    return prompt[cut:]


def _run(task, method, backend, **options):
    result = mldt.make_planner(method, **options).plan(task, backend)
    return result, sim.execute(task.scene, result.plan, task.goal, rules="mldt")


# ----------------------------------------------------------------------------- call structure


def test_each_method_makes_the_papers_calls_in_the_papers_order():
    task = _two_target_task()
    levels = {m: [level for level, _, _ in mldt.reference_outputs(task, m)] for m in LLM_METHODS}
    assert levels["embodied"] == ["embodied"] and levels["react"] == ["react"]
    assert levels["mldt-task"] == ["goal-action", "goal-action"]          # one per subgoal
    # MLDT: every task-level call first (one per subgoal), then one action call per subtask.
    assert levels["mldt"] == ["task", "task"] + ["action"] * 9
    assert levels["mldt-goal"] == ["task"] + ["action"] * 9
    mldt_prompts = [p for _, p, _ in mldt.reference_outputs(task, "mldt")]
    assert "# task goal: closed_dishwasher(id:152): 1,turnon_dishwasher(id:152): 1,inside_cutleryfork_" \
           "dishwasher(id:152): 2,inside_plate_dishwasher(id:152): 1\ndef task():\n" in mldt_prompts[0]
    assert mldt_prompts[1].endswith("# task goal: on_milk_kitchentable(id:123): 1\ndef task():\n")
    full = [p for _, p, _ in mldt.reference_outputs(task, "mldt-goal")][0]
    assert full.startswith(P.task_header()) and ": 1,\ndef task():\n" in full     # trailing comma kept


def test_reference_answers_follow_the_papers_formats():
    task = _task([(332, "cutleryfork", 129), (333, "cutleryfork", 128)],
                 {"closed_152": 1, "turnon_152": 1, "inside_cutleryfork_152": 1})
    (_, _, task_answer), *actions = mldt.reference_outputs(task, "mldt")
    # the task-level dev example (reference 2.4, MLDT task level Ex. 1), word for word
    assert task_answer == (
        '# the goal means the task is "put one cutleryfork in dishwasher and switch on dishwasher"\n'
        "# grab the cutleryfork\ngrab cutleryfork(id:332) in kitchencabinet(id:129)\n"
        "# put the cutleryfork in dishwasher\nput cutleryfork(id:332) in dishwasher(id:152)\n"
        "# switch on the dishwasher\nswitch on dishwasher(id:152)")
    assert [a for _, _, a in actions] == [
        "walk('kitchencabinet(id:129)')\nopen('kitchencabinet(id:129)')\ngrab('cutleryfork(id:332)')\n"
        "close('kitchencabinet(id:129)')",
        "walk('dishwasher(id:152)')\nopen('dishwasher(id:152)')\nputin('cutleryfork(id:332)', "
        "'dishwasher(id:152)')\nclose('dishwasher(id:152)')",
        "switchon('dishwasher(id:152)')"]
    (_, _, react), = mldt.reference_outputs(task, "react")
    (_, _, embodied), = mldt.reference_outputs(task, "embodied")
    lines = react.split("\n")
    assert lines[0].startswith('# the goal means the task is "') and lines[-1] == "# done"
    assert "# find the cutleryfork" in lines and "# switch on the dishwasher" in lines
    assert any("is closed, so I should open the kitchencabinet first" in line for line in lines)
    assert any("I should grab only one item at a time" in line for line in lines)
    # Embodied = ReAct minus comments (as in the paper's corpora)
    assert "\n".join(line for line in lines if not line.startswith("#")) == embodied


def test_ordinals_and_room_objects_in_reference_comments():
    task = _task([(340, "plate", 262), (335, "plate", 132)], {"on_plate_143": 2})
    (_, _, answer), = mldt.reference_outputs(task, "mldt-goal")[:1]
    assert "# grab the first plate\ngrab plate(id:340) in livingroom(id:262)" in answer
    assert "# put the second plate on sink\nput plate(id:335) on sink(id:143)" in answer
    (_, _, react), = mldt.reference_outputs(task, "react")
    assert "# the plate(id:340) is in livingroom(id:262), so I should walk to the livingroom first" in react


# ----------------------------------------------------------------------------- end to end, scripted


def _assert_reference_run_succeeds(task, method, **options):
    references = mldt.reference_outputs(task, method, **options)
    backend = llm.ScriptedBackend({p: a for _, p, a in references})
    result, execution = _run(task, method, backend, **options)
    assert backend.calls == [prompt for _, prompt, _ in references]
    assert result.calls == len(references) == len(result.outputs)
    assert (execution.success and execution.executable), (task.task_id, method, execution.message)
    return result


@pytest.mark.parametrize("method", LLM_METHODS)
def test_reference_answers_reach_the_goal_on_a_handmade_task(method):
    result = _assert_reference_run_succeeds(_two_target_task(), method)
    assert result.plan == oracle.oracle_plan(_two_target_task().scene, _two_target_task().goal)


@pytest.mark.e2e       # all 400 test tasks; the fast tier runs the first 3 of each set (with demos, below)
@pytest.mark.parametrize("dataset", datagen.DATASETS)
def test_reference_answers_reach_100_percent_on_every_test_set(dataset):
    failures = []
    for task in datagen.load_tasks(dataset):
        for method in LLM_METHODS:
            references = mldt.reference_outputs(task, method)
            backend = llm.ScriptedBackend({p: a for _, p, a in references})
            result, execution = _run(task, method, backend)
            if not (execution.success and execution.executable) or result.calls != len(references):
                failures.append(f"{task.task_id} {method}: {execution.error_type} {execution.message}")
    assert failures == []


def test_reference_answers_with_three_demos_reach_the_goal(tmp_path, train_tasks, test_sets):
    train = train_tasks[:60]
    pools = mldt.build_demo_pools(train)
    for name, entries in pools.items():
        P.write_pool(P.pool_path(name, tmp_path), entries)
    for dataset in datagen.DATASETS:
        for task in test_sets[dataset][:3]:
            for method in LLM_METHODS:
                references = mldt.reference_outputs(task, method)
                backend = llm.ScriptedBackend(_answer_by_body(references))
                result, execution = _run(task, method, backend, demos=3, demo_dir=tmp_path)
                assert execution.success, (task.task_id, method)
                for output in result.outputs:
                    demos = output["prompt"][len(output["header"]):].split("\n\n")[:-1]
                    assert len(demos) == 3 and output["prompt"].startswith(output["header"])


def test_oracle_planner_is_the_sim_oracle():
    task = _two_target_task()
    planner = mldt.make_planner("oracle")
    result = planner.plan(task, None)
    assert result.plan == oracle.oracle_plan(task.scene, task.goal) and result.calls == 0
    assert sim.execute(task.scene, result.plan, task.goal).success
    assert planner.settings() == {"method": "oracle"}


# ----------------------------------------------------------------------------- whatever the model writes


@pytest.mark.parametrize("method", LLM_METHODS)
def test_an_output_that_parses_to_nothing_is_an_empty_plan(method):
    task = _two_target_task()
    backend = llm.ScriptedBackend({}, default="I am not sure what to do.\n\nprint('hello')")
    result, execution = _run(task, method, backend)
    assert result.plan == [] and execution.executable and not execution.success
    assert "I am not sure what to do." in result.dropped and "print('hello')" in result.dropped
    expected_calls = 1 if method in ("embodied", "react", "mldt-goal") else 2   # no subtasks, no action calls
    assert result.calls == expected_calls == len(result.outputs)


def test_dropped_lines_are_kept_per_output_and_in_the_result():
    task = _task([(332, "plate", 130)], {"on_plate_123": 1})
    answers = {"task": "# comment\ngrab plate(id:332) in kitchencabinet(id:130)\nhmm\n",
               "action": "walk('kitchencabinet(id:130)')\nthen I open it\n"}

    def answer(prompt):
        return answers["task"] if prompt.startswith(P.task_header()) else answers["action"]
    result = mldt.make_planner("mldt").plan(task, llm.ScriptedBackend(answer))
    assert result.plan == ["[walk] <kitchencabinet> (130)"]
    assert result.dropped == ["# comment", "hmm", "then I open it"]
    assert [o["parsed"] for o in result.outputs] == [["grab plate(id:332) in kitchencabinet(id:130)"],
                                                     ["[walk] <kitchencabinet> (130)"]]


def test_stop_sequences_do_not_change_the_parsed_plan():
    """A backend that honours the stop sequences and one that ignores them (and so returns the
    run-on) give the same plans: the planner applies the paper's truncation either way."""
    task = _two_target_task()
    for method in LLM_METHODS:
        references = mldt.reference_outputs(task, method)
        table = {p: a for _, p, a in references}
        runon = {p: a + "\n\n# key object location: x(id:1) is in y(id:2)\n# task: grab x(id:1) in y(id:2)"
                    "\ndef task():\nwalk('y(id:2)')" for p, a in table.items()}

        class IgnoresStops(llm.ScriptedBackend):
            def complete(self, prompt, max_tokens, stop=(), grammar=None):
                return super().complete(prompt, max_tokens, (), grammar)
        cut = mldt.make_planner(method).plan(task, llm.ScriptedBackend(runon))
        raw = mldt.make_planner(method).plan(task, IgnoresStops(runon))
        assert cut.plan == raw.plan == oracle.oracle_plan(task.scene, task.goal)
        assert any(o["truncated"] for o in raw.outputs)


def test_an_answer_that_repeats_its_prompt_is_parsed_after_the_last_copy():
    """The paper keeps what follows the last copy of the prompt (`output.split(prompt)[-1]`). No kit
    backend returns one (the stop marker is in every prompt), so the backend here ignores stops."""
    task = _two_target_task()
    for method in LLM_METHODS:
        table = {p: a for _, p, a in mldt.reference_outputs(task, method)}
        wrong = "walk('bathroom(id:1)')\n"
        repeats = {p: wrong + p + a for p, a in table.items()}

        class IgnoresStops(llm.ScriptedBackend):
            def complete(self, prompt, max_tokens, stop=(), grammar=None):
                return super().complete(prompt, max_tokens, (), grammar)
        result = mldt.make_planner(method).plan(task, IgnoresStops(repeats))
        assert result.plan == oracle.oracle_plan(task.scene, task.goal)
        assert "walk('bathroom(id:1)')" not in result.dropped


def test_prompt_too_long_propagates():
    class TooLong:
        def complete(self, prompt, max_tokens, stop=(), grammar=None):
            raise llm.PromptTooLong(9000, 8192)
    with pytest.raises(llm.PromptTooLong):
        mldt.make_planner("react").plan(_two_target_task(), TooLong())


# ----------------------------------------------------------------------------- settings and options


def test_settings_carry_generation_caps_and_stops_per_level():
    settings = mldt.make_planner("mldt").settings()
    assert settings["max_tokens"] == {"task": mldt.MAX_TOKENS["task"], "action": mldt.MAX_TOKENS["action"]}
    assert settings["stop"] == {"task": ["# key object location:"], "action": ["# task:"]}
    assert settings["paper_mode"] == "multi-layer" and settings["demos"] == 0
    json.dumps(settings)
    seen = []

    class Recorder(llm.ScriptedBackend):
        def complete(self, prompt, max_tokens, stop=(), grammar=None):
            seen.append((max_tokens, tuple(stop)))
            return super().complete(prompt, max_tokens, stop, grammar)
    task = _two_target_task()
    mldt.make_planner("mldt", max_tokens={"action": 99}).plan(
        task, Recorder({p: a for _, p, a in mldt.reference_outputs(task, "mldt")}))
    assert seen[0] == (mldt.MAX_TOKENS["task"], ("# key object location:",))
    assert seen[-1] == (99, ("# task:",))


def test_bad_options_are_refused_clearly():
    with pytest.raises(ValueError, match="unknown method"):
        mldt.make_planner("planner-x")
    with pytest.raises(ValueError, match="demos"):
        mldt.make_planner("mldt", demos=-1)
    with pytest.raises(ValueError, match="unknown levels"):
        mldt.make_planner("mldt", max_tokens={"goal": 5})


def test_third_party_planners_plug_in_by_name():
    class Nothing:
        name = "nothing"

        def plan(self, task, backend):
            return mldt.PlanResult(plan=[])
    mldt.register_planner("nothing-test", lambda demos=0, **options: Nothing())
    try:
        assert mldt.make_planner("nothing-test").plan(_two_target_task(), None).plan == []
        with pytest.raises(ValueError, match="exists already"):
            mldt.register_planner("mldt", lambda **k: Nothing())
    finally:
        del mldt.PLANNERS["nothing-test"]


def test_grammar_option_passes_a_scene_grammar_to_the_backend():
    task = _two_target_task()
    seen = {}

    class Recorder(llm.ScriptedBackend):
        def complete(self, prompt, max_tokens, stop=(), grammar=None):
            seen.setdefault(prompt.split("\n", 1)[0], grammar)
            return super().complete(prompt, max_tokens, stop, grammar)
    references = mldt.reference_outputs(task, "mldt")
    result = mldt.make_planner("mldt", grammar=True).plan(task, Recorder({p: a for _, p, a in references}))
    from backends import grammar
    objects = mldt.scene_objects(task.scene)
    assert ("cutleryfork", 332) in objects and ("kitchen", 50) in objects
    assert all(name != "character" for name, _ in objects)
    assert ("dishwasher", 152) in mldt.scene_objects(task.scene, "HAS_SWITCH")
    assert ("kitchencabinet", 129) in mldt.scene_objects(task.scene, "places")
    assert ("cutleryfork", 332) not in mldt.scene_objects(task.scene, "places")
    assert seen[P.action_header().strip()] == grammar.action_grammar(objects)
    assert seen[P.task_header().strip()] == grammar.task_grammar(
        mldt.scene_objects(task.scene, "GRABBABLE"), mldt.scene_objects(task.scene, "places"),
        mldt.scene_objects(task.scene, "HAS_SWITCH"))
    assert result.plan == oracle.oracle_plan(task.scene, task.goal)
    assert mldt.make_planner("react", grammar=True).settings()["grammar"] is True


# ----------------------------------------------------------------------------- demo pools and retrieval


def test_retrieval_ranks_by_score_then_match_then_content_descending():
    pool = P.DemoPool("action", [
        {"match": "put something on kitchentable", "content": "b"},
        {"match": "put something on kitchentable", "content": "a"},
        {"match": "put something on kitchentable", "content": "b"},            # duplicate
        {"match": "put something in fridge", "content": "c"},
        {"match": "switch on stove", "content": "d"}])
    assert pool.size == 4
    assert pool.top("put something on kitchentable", 3) == ["b", "a", "c"]
    assert pool.top("switch on stove", 1) == ["d"]
    assert pool.top("switch on stove", 0) == [] and len(pool.top("x", 10)) == 4
    # equal scores: the larger match string wins (descending order, as the paper's sort)
    tie = P.DemoPool("task", [{"match": "ab", "content": "1"}, {"match": "ac", "content": "2"}])
    assert tie.top("a", 2) == ["2", "1"]


def test_action_level_demos_are_retrieved_with_the_masked_subtask(tmp_path):
    P.write_pool(P.pool_path("action", tmp_path), [
        {"match": "grab something in fridge", "content": "# task: grab milk(id:1) in fridge(id:2)\ndef task():\nA"},
        {"match": "put something on sink", "content": "# task: put plate(id:3) on sink(id:4)\ndef task():\nB"},
        {"match": "switch on stove", "content": "# task: switch on stove(id:5)\ndef task():\nC"}])
    P.write_pool(P.pool_path("task", tmp_path), [{"match": "on_plate_kitchentable: 1", "content": "T"}])
    task = _task([(332, "plate", 149)], {"on_plate_123": 1})
    prompts_seen = []
    references = mldt.reference_outputs(task, "mldt")

    def answer(prompt):
        prompts_seen.append(prompt)
        return _answer_by_body(references)(prompt)
    result = mldt.make_planner("mldt", demos=1, demo_dir=tmp_path).plan(task, llm.ScriptedBackend(answer))
    assert prompts_seen[0] == P.task_header() + "T\n\n" + _body(references[0][1])
    assert prompts_seen[1].startswith(P.action_header() + "# task: grab milk(id:1) in fridge(id:2)\ndef task():\nA\n\n")
    assert sim.execute(task.scene, result.plan, task.goal).success


def test_pools_load_lazily_and_a_missing_one_is_named(tmp_path):
    P.write_pool(P.pool_path("task", tmp_path), [{"match": "m", "content": "T"}])
    P.write_pool(P.pool_path("action", tmp_path), [{"match": "m", "content": "A"}])
    task = _two_target_task()
    references = mldt.reference_outputs(task, "mldt")
    backend = llm.ScriptedBackend(_answer_by_body(references))
    assert mldt.make_planner("mldt", demos=3, demo_dir=tmp_path).plan(task, backend).plan
    mldt.make_planner("react", demo_dir=tmp_path).plan(task, backend)            # demos=0: no pool read
    with pytest.raises(P.DemoPoolError, match=r"react\.jsonl\.gz is missing.*mldt demos"):
        mldt.make_planner("react", demos=3, demo_dir=tmp_path).plan(task, backend)
    settings = mldt.make_planner("mldt", demos=3, demo_dir=tmp_path).settings()
    assert set(settings["demo_retrieval"]["pools"]) == {"task", "action"}


def test_a_damaged_pool_is_a_clear_error(tmp_path):
    path = P.pool_path("action", tmp_path)
    path.write_bytes(b"not gzip")
    with pytest.raises(P.DemoPoolError, match="unreadable"):
        P.load_pool("action", tmp_path)


def test_pools_are_deterministic_deduplicated_and_written_atomically(tmp_path):
    tasks = [_two_target_task(), _task([(340, "plate", 262), (335, "plate", 132)], {"on_plate_143": 2}, "t-1")]
    pools = mldt.build_demo_pools(tasks + tasks)
    assert set(pools) == set(P.POOLS)
    assert pools == mldt.build_demo_pools(tasks)                         # duplicates merged
    assert len(pools["embodied"]) == len(pools["react"]) == len(pools["task-action"]) == 2
    assert len(pools["task"]) == len(pools["goal-action"]) == 3           # 2 + 1 subgoals
    for name, entries in pools.items():
        assert entries == sorted(entries, key=lambda e: (e["match"], e["content"]))
    path = P.write_pool(tmp_path / "action.jsonl.gz", pools["action"])
    first = path.read_bytes()
    P.write_pool(path, list(reversed(pools["action"])))
    assert path.read_bytes() == first == P.encode_pool(pools["action"])
    assert [p.name for p in tmp_path.iterdir()] == ["action.jsonl.gz"]   # no temp file left
    lines = gzip.decompress(first).decode().splitlines()
    assert [json.loads(line) for line in lines] == pools["action"]
    # the stored demo is the prompt body plus the answer, and its match the masked unit
    entry = next(e for e in pools["action"] if e["content"].startswith("# task: grab plate(id:340)"))
    assert entry["match"] == "grab something in livingroom"
    embodied = pools["embodied"][0]
    assert embodied["content"].startswith("# key object location: ") and "(id:" not in embodied["match"]


@pytest.mark.e2e       # the whole split; the fast tier checks a sample of it (tests/test_shipped.py)
def test_shipped_pools_are_what_the_training_split_renders(train_tasks):
    """data/demos/ is byte for byte what `mldt demos` builds from the training split today, so a
    change of rendering or of the training data that leaves the pools stale is caught."""
    pools = mldt.build_demo_pools(train_tasks)
    stale = [name for name in P.POOLS if P.pool_path(name).read_bytes() != P.encode_pool(pools[name])]
    assert stale == [], f"stale demo pools {stale}: rebuild them with `mldt demos`"


def test_demos_command_writes_every_pool(tmp_path, train_tasks):
    import argparse
    parser = argparse.ArgumentParser()
    mldt.register(parser.add_subparsers())
    args = parser.parse_args(["demos", "--out", str(tmp_path), "--limit", "3"])
    assert args.run(args) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{n}.jsonl.gz" for n in P.POOLS)
    pools = mldt.build_demo_pools(train_tasks[:3])
    for name in P.POOLS:
        assert P.pool_path(name, tmp_path).read_bytes() == P.encode_pool(pools[name])


def test_a_training_task_the_oracle_cannot_plan_is_named():
    impossible = _task([(335, "plate", 132)], {"on_plate_143": 2}, "t-impossible")
    with pytest.raises(ValueError, match="t-impossible.*oracle"):
        mldt.build_demo_pools([impossible])


# ----------------------------------------------------------------------------- stop_when_decided

def _perturbed_backend(task, method, seed):
    """Reference answers damaged as small models damage them (lines dropped, swapped, repeated,
    ids changed, whole answers run on), seeded, so plans fail, succeed early and run past the goal."""
    import random
    rng = random.Random(seed)
    answers = {}
    for _, prompt, answer in mldt.reference_outputs(task, method):
        lines = answer.split("\n")
        for _ in range(rng.randrange(3)):
            kind, at = rng.randrange(5), rng.randrange(len(lines))
            if kind == 0 and len(lines) > 1:
                del lines[at]
            elif kind == 1:
                other = rng.randrange(len(lines))
                lines[at], lines[other] = lines[other], lines[at]
            elif kind == 2:
                lines.insert(at, lines[at])
            elif kind == 3:
                lines[at] = lines[at].replace("(id:", f"(id:{rng.randrange(10)}", 1)
            else:
                lines = lines + lines[:at + 1] * rng.randrange(1, 4)
        answers[prompt] = "\n".join(lines) + ("\n" if rng.randrange(2) else "")
    return llm.ScriptedBackend(answers)


OUTCOME = ("executable", "success", "steps_run", "failed_step", "error_type", "message", "gcr", "goal_status")


@pytest.mark.parametrize("rules", ["mldt", "vh"])
@pytest.mark.parametrize("method", LLM_METHODS)
def test_stopping_when_decided_keeps_every_score_and_saves_calls(method, rules, test_sets):
    full_calls = cut_calls = full_tokens = cut_tokens = decided = 0
    for dataset in datagen.DATASETS:
        for index, task in enumerate(test_sets[dataset][:6]):
            for seed in range(3):
                backend = _perturbed_backend(task, method, seed * 1000 + index)
                full = mldt.make_planner(method).plan(task, backend)
                cut = mldt.make_planner(method, stop_when_decided=rules).plan(task, backend)
                want = sim.execute(task.scene, full.plan, task.goal, rules=rules)
                got = sim.execute(task.scene, cut.plan, task.goal, rules=rules)
                assert [getattr(got, f) for f in OUTCOME] == [getattr(want, f) for f in OUTCOME], \
                    (task.task_id, seed)
                assert cut.plan == full.plan[:len(cut.plan)]           # the start of the same plan
                full_calls, cut_calls = full_calls + full.calls, cut_calls + cut.calls
                full_tokens, cut_tokens = full_tokens + full.tokens_out, cut_tokens + cut.tokens_out
                decided += sum(o["finish_reason"] == "decided" for o in cut.outputs)
    assert cut_calls <= full_calls and cut_tokens < full_tokens
    if method in ("embodied", "react", "mldt-task"):
        assert decided > 0                                # long answers were cut while written
    else:
        assert cut_calls < full_calls                     # calls after a decided plan were not made


def test_stop_when_decided_is_a_named_setting():
    assert "stop_when_decided" not in mldt.make_planner("mldt").settings()    # old manifests still match
    assert mldt.make_planner("react", stop_when_decided="vh").settings()["stop_when_decided"] == "vh"
    with pytest.raises(ValueError, match="rule set"):
        mldt.make_planner("mldt", stop_when_decided="unity")
