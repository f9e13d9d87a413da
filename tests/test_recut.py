"""Replays under a changed decided check (issue 35): a completion cut under one stop_when_decided check
is re-cut for another (llm.Until.earlier, transcripts.derive), never replayed as a cut it is not, and
runs record the rule options they score with."""
from __future__ import annotations

import hashlib

import pytest

import cli
import datagen
import evaluate
import kit
import runs
from backends import compat, llm
import mldt
import oracle
import reproduce
import rules
from backends import runaway
import sim
from backends import transcripts
from conftest import transcript_store
from backends.runaway import MIN_SPAN

IDENTITY = {"kind": "llama.cpp", "model": "m.gguf", "n_ctx": 64}
LINES = "a\nb\nc\nd\n"


def _store(tmp_path, entries, identity=IDENTITY):
    return transcript_store(tmp_path, identity, entries)


def lines_until(count: int, name: str | None = None) -> llm.Until:
    """A check that holds once the text has `count` lines, recorded under `old` as an earlier check."""
    return llm.Until(name or f"lines>={count}", lambda text: text.count("\n") >= count, earlier=("old",))


def test_a_cut_recorded_under_another_check_is_cut_again_where_the_new_check_holds(tmp_path):
    old = llm.Until("old", lambda text: text.count("\n") >= 3)
    store = _store(tmp_path, [("cut", LINES[:6], "decided", old), ("whole", LINES, "stop", old)])
    replay = transcripts.ReplayBackend(store, identity=IDENTITY)
    earlier = replay.complete("cut", 64, until=lines_until(2))
    assert (earlier.text, earlier.finish_reason) == ("a\nb\n", "decided")
    assert earlier.key == replay.key("cut", 64, until=lines_until(2))      # under its own key
    assert replay.complete("cut", 64, until=lines_until(3)).text == "a\nb\nc\n"
    with pytest.raises(llm.TranscriptMissing):       # the new check holds past the recorded cut: unknown text
        replay.complete("cut", 64, until=lines_until(4))
    full = replay.complete("whole", 64, until=lines_until(4))
    assert (full.text, full.finish_reason) == (LINES, "decided")
    never = replay.complete("whole", 64, until=llm.Until("never", lambda text: False, earlier=("old",)))
    assert (never.text, never.finish_reason) == (LINES, "stop")          # the whole completion it was
    with pytest.raises(llm.TranscriptMissing):       # a check that names no earlier one re-cuts nothing
        replay.complete("whole", 64, until=llm.Until("lines>=2", lambda text: text.count("\n") >= 2))


def test_what_the_replay_cannot_derive_goes_to_the_live_fallback(tmp_path):
    old = llm.Until("old", lambda text: text.count("\n") >= 1)
    store = _store(tmp_path, [("cut", "a\n", "decided", old)])
    live = llm.ScriptedBackend({"cut": LINES})
    replay = transcripts.ReplayBackend(store, fallback=live)
    answer = replay.complete("cut", 64, until=lines_until(3))
    assert (answer.text, answer.finish_reason, live.calls) == ("a\nb\nc\n", "decided", ["cut"])


def test_a_recut_with_the_runaway_stop_ends_at_the_loop_when_it_comes_first(tmp_path):
    looped = "x\n" + "abcdefg\n" * (MIN_SPAN // 8 + 4) + "end\n"
    old = llm.Until("old", lambda text: text.endswith("end\n"))
    store = _store(tmp_path, [("p", looped, "decided", old)])
    replay = transcripts.ReplayBackend(store, identity={**IDENTITY, "loop_stop": runaway.RULE})
    never = llm.Until("never", lambda text: False, earlier=("old",))
    cut = replay.complete("p", 64, until=never)
    assert (cut.text, cut.finish_reason) == (looped[:runaway.loop_end(looped)], "loop")
    first = replay.complete("p", 64, until=lines_until(1))              # decided before the loop
    assert (first.text, first.finish_reason) == ("x\n", "decided")


def test_derive_keeps_whole_completions_and_refuses_unknown_continuations():
    record = {"text": LINES, "finish_reason": "length", "tokens_in": 1, "tokens_out": 2, "seconds": 0.5}
    assert transcripts.derive(record, None, loop=False) == record
    assert transcripts.derive({**record, "finish_reason": "decided"}, None, loop=False)["text"] == LINES
    assert transcripts.derive({**record, "finish_reason": "loop"}, None, loop=False) is None
    assert transcripts.derive({**record, "finish_reason": "decided"}, lines_until(5), loop=False) is None


# ----------------------------------------------------------------------------- the planners' check

TASK = datagen.load_tasks("indistribution")[0]


def _until_names(options):
    planner = mldt.make_planner("embodied", stop_when_decided="mldt", decided_options=options)
    _, until = planner._decider(TASK)
    made = until("embodied", "prompt", "# x", lambda text: ([], []), [])
    return made.name, made.earlier


def test_decided_names_hash_the_json_form_the_shipped_stores_were_recorded_with():
    value = {"plan": ["[walk] <kitchen> (1)"], "goal": {"on_plate_é": 1}}
    legacy = '{"goal": {"on_plate_\\u00e9": 1}, "plan": ["[walk] <kitchen> (1)"]}'
    assert compat.legacy_sha256_json(value) == hashlib.sha256(legacy.encode()).hexdigest() != kit.sha256_json(value)
    keys = compat.DecidedKeys("mldt", ["b"], ["a", "b"], {"closed_1": 1}, {"nodes": []})
    until = keys.until("react", ["x"], lambda text: True)
    fields = {"rules": "mldt", "level": "react", "goal": {"closed_1": 1}, "plan": ["x"],
              "graph": compat.legacy_sha256_json({"nodes": []})}
    assert until.name == compat.legacy_sha256_json({"check": "decided-v2", "options": ["b"], **fields})
    assert until.earlier == tuple(compat.legacy_sha256_json(named) for named in (
        {"check": "decided-v1", **fields}, *({"check": "decided-v2", "options": other, **fields}
                                             for other in ([], ["a"], ["a", "b"]))))


def test_the_decided_check_is_named_by_its_rule_options_and_names_every_other_option_set():
    legacy, unity = sorted(sim.LEGACY_OPTIONS["mldt"]), sorted(sim.OPTIONS)
    (name_legacy, earlier_legacy), (name_unity, earlier_unity) = _until_names(legacy), _until_names(unity)
    assert name_legacy != name_unity
    assert name_unity in earlier_legacy and name_legacy in earlier_unity
    assert len(set(earlier_unity)) == 2 ** len(sim.OPTIONS)           # v1 plus the 15 other option sets
    assert _until_names(None)[0] == name_unity                      # None: the rule set's defaults


def _damaged(task, method, kind: int):
    """Reference answers with an open repeated (kind 0: the legacy rules fail there, UNITY takes it as a
    no-op) or a line naming an object the scene lacks (kind 1: both fail there)."""
    answers = {}
    for _, prompt, answer in mldt.reference_outputs(task, method):
        lines = answer.split("\n")
        at = next((i for i, line in enumerate(lines) if line.startswith("open(")), None)
        if kind == 0 and at is not None:
            lines.insert(at, lines[at])
        elif kind == 1:
            lines.insert(2, "grab('ghost(id:99999)')")
        answers[prompt] = "\n".join(lines) + "\n"
    return answers


@pytest.mark.parametrize("method", ["embodied", "react", "mldt-task"])
def test_a_row_replayed_under_new_rule_options_plans_what_a_live_run_under_them_plans(tmp_path, method):
    """Record a row under the legacy options, replay it under UNITY with the model as fallback: every
    plan is the one a live run under UNITY makes, and the fallback is asked only where a recorded
    cut ends before UNITY's decision."""
    tasks = [t for d in datagen.DATASETS for t in datagen.load_tasks(d)[:4]]
    legacy, unity = sorted(sim.LEGACY_OPTIONS["mldt"]), sorted(sim.OPTIONS)
    store = transcripts.TranscriptStore(tmp_path / "t.jsonl.gz")
    from_store = asked_live = 0
    for index, task in enumerate(tasks):
        answers = _damaged(task, method, index % 2)
        recorder = transcripts.RecordingBackend(llm.ScriptedBackend(answers), store)
        mldt.make_planner(method, stop_when_decided="mldt", decided_options=legacy).plan(task, recorder)
        want = mldt.make_planner(method, stop_when_decided="mldt", decided_options=unity).plan(
            task, llm.ScriptedBackend(answers))
        fallback = llm.ScriptedBackend(answers)
        replay = transcripts.ReplayBackend(store, fallback=fallback)
        got = mldt.make_planner(method, stop_when_decided="mldt", decided_options=unity).plan(task, replay)
        assert got.plan == want.plan, task.task_id
        from_store += got.calls - len(fallback.calls)
        asked_live += len(fallback.calls)
    assert from_store > 0 and asked_live > 0


# ----------------------------------------------------------------------------- runs record their options

def test_a_run_records_its_rule_options_and_a_manifest_without_them_replays_under_the_legacy_ones(tmp_path):
    assert evaluate.run_rules({"rules": "mldt"}) == ("mldt", sorted(sim.LEGACY_OPTIONS["mldt"]))
    assert evaluate.run_rules({"rules": "vh", "rule_options": ["unity"]}) == ("vh", ["unity"])
    plan = oracle.oracle_plan(TASK.scene, TASK.goal)
    opened = next(i for i, line in enumerate(plan) if line.startswith("[open]"))
    again = plan[:opened + 1] + [plan[opened]] + plan[opened + 1:]      # an open repeated: UNITY's no-op

    class Fixed:
        name = "fixed"

        def plan(self, task, backend=None):
            return mldt.PlanResult(plan=list(again))

    legacy = evaluate.run_task(TASK, Fixed(), None, options=sorted(sim.LEGACY_OPTIONS["mldt"]))
    unity = evaluate.run_task(TASK, Fixed(), None)
    assert (legacy["rule_options"], legacy["executable"]) == (sorted(sim.LEGACY_OPTIONS["mldt"]), False)
    assert (unity["rule_options"], unity["success"]) == (sorted(sim.OPTIONS), True)
    runs.evaluate_dataset("indistribution", "oracle", None, tmp_path / "run", limit=1, progress=False)
    manifest, _ = evaluate.load_run(tmp_path / "run")
    assert manifest["settings"]["rule_options"] == sorted(rules.DEFAULT_OPTIONS["mldt"])


def test_manifest_planner_decides_with_the_manifests_options():
    shipped = {name: manifest for name, _, manifest, _ in reproduce.shipped_runs()}
    manifest = next(m for m in shipped.values() if m["planner"].get("stop_when_decided"))
    planner = reproduce.manifest_planner(manifest)
    assert planner.decided_options == evaluate.run_rules(manifest["settings"])[1]


def test_mldt_eval_takes_rule_options_and_records_them(tmp_path, capsys):
    legacy = ",".join(sorted(sim.LEGACY_OPTIONS["mldt"]))
    assert cli.main(["eval", "--dataset", "indistribution", "--method", "oracle", "--limit", "1",
                     "--rule-options", legacy, "--run", str(tmp_path / "run")]) == 0
    manifest, records = evaluate.load_run(tmp_path / "run")
    assert manifest["settings"]["rule_options"] == records[0]["rule_options"] == sorted(legacy.split(","))
    assert cli.main(["eval", "--dataset", "indistribution", "--method", "oracle", "--rule-options", "unity,fast"]) == 2
    assert "unknown fast" in capsys.readouterr().err
