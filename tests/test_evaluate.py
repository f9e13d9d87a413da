"""evaluate.py: records, manifest, resume after a kill, refusal on changed settings, metrics."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import evaluate
from backends import llm
import report
import mldt
import sim
from conftest import SETTINGS, TASKS, held_lock, reference_backend, tiny_task

ROOT = Path(__file__).resolve().parent.parent


def test_records_are_sorted_json_lines_with_every_field(tmp_path):
    records = evaluate.run(TASKS, mldt.make_planner("embodied"), reference_backend(TASKS, broken={"t001"}),
                           tmp_path, SETTINGS, progress=False)
    lines = (tmp_path / "records.jsonl").read_text().splitlines()
    assert len(lines) == len(TASKS) == len(records)
    for line, task in zip(lines, TASKS):
        record = json.loads(line)
        assert line == json.dumps(record, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
        assert record["task_id"] == task.task_id and record["dataset"] == "indistribution"
        for field in ("plan", "outputs", "executable", "success", "failed_step", "error_type", "message",
                      "gcr", "unmet", "dropped", "calls", "tokens_in", "tokens_out", "seconds",
                      "method", "model", "model_sha256", "adapter", "adapter_sha256", "backend",
                      "backend_sha256", "min_steps", "task_sha256", "goal_status"):
            assert field in record, field
        assert record["method"] == "embodied" and record["calls"] == 1
        assert record["outputs"][0]["text"] is not None and len(record["outputs"][0]["prompt_sha256"]) == 64
    by_id = {r["task_id"]: r for r in records}
    assert by_id["t000"]["success"] and by_id["t000"]["gcr"] == 1.0
    # An empty plan is executable and unsuccessful, as in the paper's code.
    assert by_id["t001"]["plan"] == [] and by_id["t001"]["executable"] and not by_id["t001"]["success"]
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["settings"] == SETTINGS and manifest["planner"]["name"] == "embodied"
    assert manifest["backend"] == json.loads(json.dumps(llm.ScriptedBackend({}).identity()))


def test_resume_skips_done_tasks_and_matches_an_uninterrupted_run(tmp_path):
    planner, backend = mldt.make_planner("oracle"), None
    clean = evaluate.run(TASKS, planner, backend, tmp_path / "clean", SETTINGS, progress=False)
    evaluate.run(TASKS[:2], planner, backend, tmp_path / "resumed", SETTINGS, progress=False)
    resumed = evaluate.run(TASKS, planner, backend, tmp_path / "resumed", SETTINGS, progress=False)
    assert [evaluate.comparable(r) for r in resumed] == [evaluate.comparable(r) for r in clean]
    ids = [json.loads(l)["task_id"] for l in (tmp_path / "resumed" / "records.jsonl").read_text().splitlines()]
    assert sorted(ids) == [t.task_id for t in TASKS]


def test_the_manifest_limit_grows_with_a_resumed_run_and_never_shrinks(tmp_path):
    planner = mldt.make_planner("oracle")
    limit_in_manifest = lambda: json.loads((tmp_path / "manifest.json").read_text())["settings"]["limit"]
    evaluate.run(TASKS[:2], planner, None, tmp_path, SETTINGS | {"limit": 2}, progress=False)
    evaluate.run(TASKS[:4], planner, None, tmp_path, SETTINGS | {"limit": 4}, progress=False)
    assert limit_in_manifest() == 4
    records = evaluate.run(TASKS[:1], planner, None, tmp_path, SETTINGS | {"limit": 1}, progress=False)
    assert limit_in_manifest() == 4 and len(records) == 1
    assert len(evaluate.load_run(tmp_path)[1]) == 4
    evaluate.run(TASKS, planner, None, tmp_path, SETTINGS, progress=False)
    assert limit_in_manifest() is None
    evaluate.run(TASKS[:2], planner, None, tmp_path, SETTINGS | {"limit": 2}, progress=False)
    assert limit_in_manifest() is None


def test_a_torn_last_line_is_dropped_with_a_note_and_rerun(tmp_path, capsys):
    planner = mldt.make_planner("oracle")
    evaluate.run(TASKS[:3], planner, None, tmp_path, SETTINGS, progress=False)
    path = tmp_path / "records.jsonl"
    good = path.read_text()
    torn = json.dumps(json.loads(good.splitlines()[0]) | {"task_id": "t003"}, sort_keys=True)[:40]
    path.write_text(good + torn)
    records = evaluate.run(TASKS, planner, None, tmp_path, SETTINGS, progress=False)
    assert "torn line" in capsys.readouterr().err
    lines = path.read_text().splitlines()
    assert [json.loads(l)["task_id"] for l in lines] == [t.task_id for t in TASKS]
    assert all(r["success"] for r in records)


def test_a_damaged_line_in_the_middle_is_refused(tmp_path):
    evaluate.run(TASKS[:3], mldt.make_planner("oracle"), None, tmp_path, SETTINGS, progress=False)
    path = tmp_path / "records.jsonl"
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0], "{not json", lines[2]]) + "\n")
    with pytest.raises(evaluate.RunError, match="line 2"):
        evaluate.run(TASKS, mldt.make_planner("oracle"), None, tmp_path, SETTINGS, progress=False)


def test_changed_settings_are_refused_naming_each_difference(tmp_path):
    evaluate.run(TASKS[:1], mldt.make_planner("oracle"), None, tmp_path, SETTINGS, progress=False)
    changed = SETTINGS | {"demos": 3, "rules": "vh", "limit": 5}
    with pytest.raises(evaluate.RunError) as err:
        evaluate.run(TASKS, mldt.make_planner("oracle"), None, tmp_path, changed, progress=False)
    message = str(err.value)
    assert "settings.demos: 0 (in the run) -> 3 (now)" in message
    assert "settings.rules: 'mldt' (in the run) -> 'vh' (now)" in message
    assert "limit" not in message           # a run may grow with a larger --limit
    with pytest.raises(evaluate.RunError, match="backend"):
        evaluate.run(TASKS, mldt.make_planner("oracle"), llm.ScriptedBackend({}), tmp_path, SETTINGS,
                     progress=False)
    # Nothing was lost: the refused calls left the run as it was.
    assert len((tmp_path / "records.jsonl").read_text().splitlines()) == 1


def test_changed_task_data_is_refused(tmp_path):
    evaluate.run(TASKS[:1], mldt.make_planner("oracle"), None, tmp_path, SETTINGS, progress=False)
    other = tiny_task(2)
    moved = sim.Task(task_id="t000", dataset="indistribution", scene=other.scene, goal=other.goal,
                     min_steps=other.min_steps, meta={})
    with pytest.raises(evaluate.RunError, match="different task data"):
        evaluate.run([moved], mldt.make_planner("oracle"), None, tmp_path, SETTINGS, progress=False)


def test_prompt_too_long_is_recorded_and_the_run_goes_on(tmp_path):
    reference = reference_backend(TASKS)

    def answer(prompt):
        if prompt == mldt.reference_outputs(TASKS[2], "embodied")[0][1]:
            raise llm.PromptTooLong(9999, 2048)
        return reference.complete(prompt, 256).text

    records = evaluate.run(TASKS, mldt.make_planner("embodied"), llm.ScriptedBackend(answer), tmp_path,
                           SETTINGS, progress=False)
    failed = records[2]
    assert failed["error_type"] == evaluate.PROMPT_TOO_LONG and "9999" in failed["message"]
    assert not failed["executable"] and not failed["success"] and failed["plan"] == []
    assert all(r["success"] for i, r in enumerate(records) if i != 2)
    assert report.metrics(records)["errors"] == {evaluate.PROMPT_TOO_LONG: 1}


def test_tasks_to_do_are_ordered_by_their_first_prompt_and_records_come_back_in_task_order(tmp_path):
    planner, backend = mldt.make_planner("embodied"), reference_backend(TASKS)
    first = {t.task_id: mldt.reference_outputs(t, "embodied")[0][1] for t in TASKS}
    key = evaluate.prompt_order(TASKS, planner, backend)
    assert [t.task_id for t in sorted(TASKS, key=key)] == sorted(first, key=lambda i: (first[i], i))
    assert evaluate.prompt_order(TASKS, mldt.make_planner("oracle"), None)(TASKS[0]) == ("", TASKS[0].task_id)
    records = evaluate.run(TASKS, planner, backend, tmp_path, SETTINGS, order=key, progress=False)
    assert [r["task_id"] for r in records] == [t.task_id for t in TASKS]
    written = [json.loads(line)["task_id"] for line in (tmp_path / "records.jsonl").read_text().splitlines()]
    assert written == sorted(first, key=lambda i: (first[i], i))       # the order they were planned in


def test_a_task_recorded_twice_is_refused(tmp_path):
    planner, backend = mldt.make_planner("embodied"), reference_backend(TASKS)
    evaluate.run(TASKS[:2], planner, backend, tmp_path, SETTINGS, progress=False)
    path = tmp_path / "records.jsonl"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines + lines[:1]) + "\n")          # e.g. two files joined by hand
    with pytest.raises(evaluate.RunError, match=f"has task {TASKS[0].task_id} twice"):
        evaluate.run(TASKS, planner, backend, tmp_path, SETTINGS, progress=False)


def test_prompt_too_long_after_earlier_calls_keeps_what_those_calls_cost(tmp_path):
    reference, task = reference_backend(TASKS, "mldt"), TASKS[0]
    calls = mldt.reference_outputs(task, "mldt")
    assert len(calls) >= 3
    too_long = calls[2][1]                             # the third prompt of the task does not fit

    def answer(prompt):
        if prompt == too_long:
            raise llm.PromptTooLong(9999, 2048)
        return reference.complete(prompt, 256).text
    record = evaluate.run_task(task, mldt.make_planner("mldt"), llm.ScriptedBackend(answer))
    assert record["error_type"] == evaluate.PROMPT_TOO_LONG and record["plan"] == []
    assert record["calls"] == 2 and not record["executable"]         # the two answered calls count


def test_a_backend_failure_mid_run_writes_no_record_for_that_task_and_a_resume_retries_it(tmp_path):
    reference = reference_backend(TASKS)
    failing = TASKS[3].task_id

    def answer(prompt):
        if prompt == mldt.reference_outputs(TASKS[3], "embodied")[0][1]:
            raise llm.TranscriptMissing("no such completion")
        return reference.complete(prompt, 256).text
    with pytest.raises(llm.TranscriptMissing):
        evaluate.run(TASKS, mldt.make_planner("embodied"), llm.ScriptedBackend(answer), tmp_path, SETTINGS,
                     progress=False)
    done = [json.loads(line)["task_id"] for line in (tmp_path / "records.jsonl").read_text().splitlines()]
    assert failing not in done and done == [t.task_id for t in TASKS[:3]]
    resumed = evaluate.run(TASKS, mldt.make_planner("embodied"), reference, tmp_path, SETTINGS, progress=False)
    assert [r["task_id"] for r in resumed] == [t.task_id for t in TASKS] and all(r["success"] for r in resumed)


KILL_SCRIPT = textwrap.dedent("""
    import sys, time
    sys.path[:0] = [{root!r}, {tests!r}]
    import evaluate, mldt
    from backends import llm
    from conftest import TASKS, SETTINGS, reference_backend
    reference = reference_backend(TASKS)
    calls = []
    def blocks_on_the_third_task(prompt):      # Embodied asks once per task
        calls.append(prompt)
        if len(calls) == 3:
            open(sys.argv[2], "w").close()         # tell the test where it stands, then hang
            time.sleep(600)
        return reference.complete(prompt, 256).text
    evaluate.run(TASKS, mldt.make_planner("embodied"), llm.ScriptedBackend(blocks_on_the_third_task),
                 sys.argv[1], SETTINGS, progress=False)
""")


def test_killing_a_run_and_starting_again_loses_and_repeats_nothing(tmp_path):
    script = tmp_path / "kill_me.py"
    script.write_text(KILL_SCRIPT.format(root=str(ROOT), tests=str(ROOT / "tests")))
    run_dir, blocked = tmp_path / "run", tmp_path / "blocked"
    proc = subprocess.Popen([sys.executable, str(script), str(run_dir), str(blocked)])
    records = run_dir / "records.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not blocked.exists() and proc.poll() is None:
        time.sleep(0.05)
    assert blocked.exists(), "the child never reached its third task"
    os.kill(proc.pid, signal.SIGKILL)                 # killed in the middle of the third task
    proc.wait()
    assert len(records.read_text().splitlines()) == 2
    resumed = evaluate.run(TASKS, mldt.make_planner("embodied"), reference_backend(TASKS), run_dir, SETTINGS,
                           progress=False)
    clean = evaluate.run(TASKS, mldt.make_planner("embodied"), reference_backend(TASKS), tmp_path / "clean",
                         SETTINGS, progress=False)
    assert [evaluate.comparable(r) for r in resumed] == [evaluate.comparable(r) for r in clean]
    assert sorted(json.loads(l)["task_id"] for l in records.read_text().splitlines()) == \
        [t.task_id for t in TASKS]


# ----------------------------------------------------------------------------- metrics

def record(success, executable, status=(), min_steps=10, error=None, **extra):
    return {"success": success, "executable": executable, "error_type": error, "min_steps": min_steps,
            "goal_status": {f"k{i}": list(s) for i, s in enumerate(status)},
            "gcr": (sum(min(m, r) for m, r in status) / sum(r for _, r in status)) if status else 1.0,
            "calls": extra.get("calls", 1), "tokens_in": 10, "tokens_out": 5, "seconds": 1.0,
            "llm_seconds": 0.5}


def test_metrics_follow_the_papers_definitions():
    records = [record(True, True, [(1, 1)]), record(False, True, [(0, 2)]),        # empty plan: executable
               record(False, False, [(1, 2), (3, 1)], error="affordance"),
               record(False, False, [(0, 1)], error="prompt_too_long")]
    m = report.metrics(records)
    assert (m["sr"], m["exe"]) == (25.0, 50.0)
    assert m["errors"] == {"affordance": 1, "prompt_too_long": 1}
    # Micro recall caps surplus objects at the required count: (1 + 0 + 1 + 1 + 0) / (1 + 2 + 2 + 1 + 1).
    assert m["gcr"] == pytest.approx(100 * 3 / 7)
    assert m["llm_seconds"] == 0.5 and m["calls"] == 1.0


def test_a_task_is_runaway_when_any_completion_ran_to_its_token_cap():
    capped = [{"finish_reason": "stop"}, {"finish_reason": "length"}, {"finish_reason": "length"}]
    records = [dict(record(False, True), outputs=capped),
               dict(record(True, True), outputs=[{"finish_reason": "stop"}, {"finish_reason": "decided"}]),
               dict(record(False, False, error="missing_step"), outputs=[{"finish_reason": "length"}]),
               record(True, True)]                                    # a record without an outputs field
    assert report.metrics(records)["runaway"] == 2


def test_only_executable_tasks_with_no_step_count_as_empty_plans():
    records = [dict(record(False, True), plan=[]), dict(record(True, True), plan=["[walk] <sink> (1)"]),
               dict(record(False, False, error="prompt_too_long"), plan=[]), record(False, True)]
    assert report.metrics(records)["empty_plans"] == 1


def test_pooled_rates_over_400_tasks_are_multiples_of_a_quarter():
    records = [record(i % 7 == 0, i % 3 != 0) for i in range(400)]
    m = report.metrics(records)
    assert (m["sr"], m["exe"]) == (14.5, 66.5)        # 58 and 266 of the 400 tasks


def test_min_step_bins_cover_every_record_once():
    records = [record(s % 2 == 0, True, min_steps=s) for s in (4, 9, 10, 25, 61, 130)]
    bins = report.sr_by_min_steps(records)
    assert sum(b["n"] for b in bins) == len(records)
    assert [b["bin"] for b in bins] == ["0-9", "10-19", "20-29", "60-79", "100+"]
    assert bins[0]["sr"] == 50.0


def test_progress_line_reports_done_sr_and_eta():
    import io
    stream = io.StringIO()
    progress = evaluate.Progress(4, [{"success": True}], "indistribution/mldt", stream=stream)
    progress.update({"success": False})
    progress.finish()
    out = stream.getvalue()
    assert "resuming, 1/4 tasks already done" in out
    assert "2/4 tasks, SR 50.0 %" in out and "ETA" in out


def test_a_run_directory_in_use_by_another_process_is_refused(tmp_path):
    evaluate.run(TASKS[:1], mldt.make_planner("oracle"), None, tmp_path, SETTINGS, progress=False)
    with held_lock(tmp_path), pytest.raises(evaluate.RunError, match="in use by another running evaluation"):
        evaluate.run(TASKS, mldt.make_planner("oracle"), None, tmp_path, SETTINGS, progress=False)
    assert len(evaluate.run(TASKS, mldt.make_planner("oracle"), None, tmp_path, SETTINGS, progress=False)) == 6


def test_a_run_of_record_schema_1_still_loads_and_resumes(tmp_path):
    """Schema 2 added `detail` beside `message`: a run written before (manifest and records of schema
    1, without `detail`) loads, is counted, and resumes, its new records of schema 2."""
    planner = mldt.make_planner("oracle")
    evaluate.run(TASKS[:2], planner, None, tmp_path, SETTINGS, progress=False)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    (tmp_path / "manifest.json").write_text(json.dumps({**manifest, "schema": 1}))
    old = [json.loads(line) for line in (tmp_path / "records.jsonl").read_text().splitlines()]
    (tmp_path / "records.jsonl").write_text("".join(
        json.dumps({**{k: v for k, v in r.items() if k != "detail"}, "schema": 1}) + "\n" for r in old))
    assert [r["schema"] for r in evaluate.load_run(tmp_path)[1]] == [1, 1]
    records = evaluate.run(TASKS, planner, None, tmp_path, SETTINGS, progress=False)
    assert [r["schema"] for r in records] == [1, 1] + [evaluate.RECORD_SCHEMA] * (len(TASKS) - 2)
    assert evaluate.RECORD_SCHEMA == 2 and "detail" not in records[0] and records[-1]["detail"] is None
    assert report.metrics(records)["n"] == len(TASKS)
