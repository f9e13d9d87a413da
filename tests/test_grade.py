"""Grading hand-checked submissions (tests/fixtures/grade/) on the hand-made tasks of world.json.

Every expected result below was worked out by hand from world.json (a kitchen and a living room;
plates 20 in cabinet 11 and 21 on coffeetable 13, cupcakes 22 on the coffeetable and 23 in the
cabinet; microwave 12 starts closed and off). The goal counts per task are 1, 3, 1 and 6 conditions,
11 in all; a closed microwave is met before any step, which is where the 1/3 and 1/6 come from."""
from __future__ import annotations

import csv
import io
import json
import re
import shutil
from pathlib import Path

import pytest

import grade
import oracle
import pages
import plugins
import sim

FIXTURES = Path(__file__).parent / "fixtures" / "grade"
WORLD = json.loads((FIXTURES / "world.json").read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def tasks() -> list:
    scene = sim.Scene.from_graph(WORLD["scene"])
    return [sim.Task(t["task_id"], t["dataset"], scene, t["goal"], oracle.min_steps(WORLD["scene"], t["goal"]))
            for t in WORLD["tasks"]]


def graded(tasks, name: str, method: str | None = None) -> dict:
    return grade.grade_file(FIXTURES / name, tasks, method, dataset="world")


def by_id(report: dict) -> dict[str, dict]:
    return {r["task_id"]: r for r in report["tasks"]}


def outcome(rec: dict) -> tuple:
    return (rec["status"], rec["executable"], rec["success"], rec["failed_step"], rec["error_type"])


def test_world_is_what_the_expectations_assume(tasks):
    assert [(t.task_id, t.dataset, t.min_steps) for t in tasks] == [
        ("kitchen-1", "indistribution", 4), ("kitchen-2", "indistribution", 7),
        ("novel-1", "noveltasks", 6), ("long-1", "longtasks", 25)]


def test_perfect_submission(tasks):
    report = graded(tasks, "perfect.jsonl")
    overall = report["summary"]["overall"]
    assert (overall["sr"], overall["exe"], overall["gcr"]) == (100.0, 100.0, 100.0)
    assert (overall["graded"], overall["missing"], overall["invalid"]) == (4, 0, 0)
    assert report["problems"] == []
    assert [r["task_id"] for r in report["tasks"]] == ["kitchen-1", "kitchen-2", "novel-1", "long-1"]
    recs = by_id(report)
    assert all(outcome(r) == ("graded", True, True, None, None) for r in recs.values())
    assert len(recs["long-1"]["plan"]) == recs["long-1"]["steps_run"] == 25
    assert recs["long-1"]["unmet"] == [] and recs["long-1"]["gcr"] == 1.0
    by_set = report["summary"]["by_dataset"]
    assert list(by_set) == ["indistribution", "noveltasks", "longtasks"]
    assert [by_set[d]["n"] for d in by_set] == [2, 1, 1]
    assert [(b["bin"], b["n"]) for b in report["summary"]["by_min_steps"]] == [("0-9", 3), ("20-29", 1)]


def test_empty_file_means_every_task_missing(tasks):
    report = graded(tasks, "empty.jsonl")
    overall = report["summary"]["overall"]
    assert (overall["sr"], overall["exe"], overall["gcr"]) == (0.0, 0.0, 0.0)
    assert overall["missing"] == 4 and overall["errors"] == {"missing": 4}
    rec = by_id(report)["kitchen-2"]
    assert outcome(rec) == ("missing", False, False, None, "missing")
    assert rec["goal_status"] == {"closed_12": [0, 1], "inside_cupcake_12": [0, 1], "turnon_12": [0, 1]}


def test_empty_plans_are_executable_and_unsuccessful(tasks):
    report = graded(tasks, "empty_plans.jsonl")
    overall = report["summary"]["overall"]
    assert (overall["sr"], overall["exe"]) == (0.0, 100.0)
    assert overall["gcr"] == round(100 * 2 / 11, 4)           # the closed microwave, twice
    recs = by_id(report)
    assert [round(recs[t]["gcr"], 6) for t in recs] == [0.0, round(1 / 3, 6), 0.0, round(1 / 6, 6)]
    assert recs["kitchen-2"]["unmet"] == ["turnon_12", "inside_cupcake_12"]      # in goal order


def test_mistakes_give_the_first_failing_step_and_its_error(tasks):
    report = graded(tasks, "mistakes.jsonl")
    recs = by_id(report)
    assert outcome(recs["kitchen-1"]) == ("graded", False, False, 1, "missing_step")
    assert recs["kitchen-1"]["plan"][1] == "[grab] <plate> (20)"
    assert "<plate> (20) is inside other closed thing" in recs["kitchen-1"]["message"]
    assert outcome(recs["kitchen-2"]) == ("graded", False, False, 3, "affordance")
    assert "not open" in recs["kitchen-2"]["message"]
    assert recs["kitchen-2"]["unmet"] == ["turnon_12", "inside_cupcake_12"]
    assert outcome(recs["novel-1"]) == ("graded", False, False, 1, "unknown_action")
    assert outcome(recs["long-1"]) == ("graded", False, False, 0, "parse")
    assert recs["long-1"]["plan"][0] == "walk to the kitchen" and recs["long-1"]["steps_run"] == 0
    overall = report["summary"]["overall"]
    assert (overall["sr"], overall["exe"], overall["gcr"]) == (0.0, 0.0, round(100 * 2 / 11, 4))
    assert overall["errors"] == {"affordance": 1, "missing_step": 1, "parse": 1, "unknown_action": 1}
    md = grade.render_markdown(report)
    assert "failed at step 2 of 2" in md and "missing\\_step" in md


def test_the_feedback_gives_each_failure_its_context_and_unmet_goals_in_the_prompts_form(tasks):
    """Problems 5 and 6 of issue 47: the message says what failed, `detail` what the state was; unmet
    goals are written as the prompt writes them, with met/required."""
    report = graded(tasks, "mistakes.jsonl")
    recs = by_id(report)
    assert recs["kitchen-1"]["detail"] == ("plate(20) is inside kitchencabinet(11), which is CLOSED: "
                                           "open kitchencabinet(11) first")
    assert recs["kitchen-2"]["detail"] == "microwave(12) is CLOSED: open microwave(12) first"
    assert recs["long-1"]["detail"] is None                    # a parse error: nothing to add
    assert recs["kitchen-2"]["goal_labels"]["inside_cupcake_12"] == "inside_cupcake_microwave(id:12)"
    rows = {line.split(" | ")[0].lstrip("| "): line for line in grade.render_markdown(report).splitlines()
            if line.startswith("| ") and " | world" not in line}
    assert "open kitchencabinet(11) first" in rows["kitchen-1"]
    assert rows["kitchen-2"].endswith("| inside\\_cupcake\\_microwave(id:12): 0/1, turnon\\_microwave(id:12): 0/1 |")
    assert "(0/1)" not in grade.render_markdown(report)


def test_an_empty_plan_is_called_an_empty_plan(tasks):
    md = grade.render_markdown(graded(tasks, "empty_plans.jsonl"))
    assert md.count("| empty plan: no steps to run |") == 4
    assert "executable, goal not reached" not in md


def test_malformed_lines_are_reported_and_the_rest_graded(tasks):
    report = graded(tasks, "malformed.jsonl")           # CRLF line endings throughout
    problems = [(p["line"], p["code"], p["task_id"]) for p in report["problems"]]
    assert problems == [(2, "json", "kitchen-2"), (4, "duplicate", "kitchen-1"), (5, "unknown_task", None),
                        (6, "schema", "novel-1"), (7, "schema", None)]
    assert "did you mean 'kitchen-1' or 'kitchen-2'?" in report["problems"][2]["message"]
    assert "already appears on line 1" in report["problems"][1]["message"]
    recs = by_id(report)
    assert outcome(recs["kitchen-1"]) == ("graded", True, True, None, None)    # the first line wins
    assert outcome(recs["kitchen-2"]) == ("invalid", False, False, None, "invalid")
    assert recs["kitchen-2"]["message"].startswith("line 2: not valid JSON")
    assert recs["novel-1"]["status"] == "invalid" and recs["novel-1"]["line"] == 6
    assert recs["long-1"]["status"] == "missing"
    overall = report["summary"]["overall"]
    assert (overall["sr"], overall["exe"], overall["gcr"]) == (25.0, 25.0, round(100 / 11, 4))


def test_hostile_submission(tasks, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)                     # the output says `touch pwned`
    report = graded(tasks, "hostile.jsonl", "embodied")
    assert not (tmp_path / "pwned").exists()
    recs = by_id(report)
    assert recs["kitchen-1"]["status"] == "graded" and not recs["kitchen-1"]["executable"]
    assert outcome(recs["kitchen-2"]) == ("graded", True, False, None, None)
    assert len(recs["kitchen-2"]["plan"]) == 1 and len(recs["kitchen-2"]["dropped"]) == 3
    assert outcome(recs["novel-1"]) == ("graded", True, False, None, None)    # 1e400 in an unused field
    assert recs["long-1"]["status"] == "invalid" and "digits" in recs["long-1"]["message"]
    assert [(p["line"], p["code"]) for p in report["problems"]] == [
        (3, "unknown_task"), (4, "unknown_task"), (5, "json"), (7, "json"), (8, "unknown_task")]
    md = grade.render_markdown(report)
    for raw in ("<script>", "<img", "<b>", "\x1b", "\u202e"):
        assert raw not in md
    assert "\\[link\\](javascript" in md and not re.search(r"(?<!\\)\]\(javascript", md)   # no live link
    assert "&lt;script&gt;" in md and "\\u202e" in md
    assert json.loads(grade.render_json(report)) == json.loads(json.dumps(report))


def test_markdown_tables_keep_their_columns_whatever_the_content(tasks):
    for name, method in (("hostile.jsonl", "embodied"), ("malformed.jsonl", None), ("mistakes.jsonl", None)):
        md = grade.render_markdown(graded(tasks, name, method))
        for block in re.split(r"\n\n", md):
            rows = [r for r in block.split("\n") if r.startswith("|")]
            widths = {len(re.findall(r"(?<!\\)\|", r)) for r in rows}
            assert len(widths) <= 1, (name, block[:200])


def test_react_outputs_are_parsed_as_the_planner_parses(tasks):
    report = graded(tasks, "react_outputs.jsonl", "react")
    recs = by_id(report)
    # kitchen-1: the put-back comes after a repeated prompt, which the planner cuts off
    assert outcome(recs["kitchen-1"]) == ("graded", True, False, None, None)
    assert len(recs["kitchen-1"]["plan"]) == 3 and len(recs["kitchen-1"]["dropped"]) == 2
    assert recs["kitchen-1"]["cut_lines"] == 4
    # kitchen-2: a double-quoted call is not an action (it is dropped, and shown in the feedback)
    assert outcome(recs["kitchen-2"]) == ("graded", True, False, None, None)
    assert recs["kitchen-2"]["dropped"] == ['switchon("microwave(id:12)")']
    assert recs["kitchen-2"]["unmet"] == ["turnon_12"]
    assert outcome(recs["novel-1"]) == ("graded", False, False, 3, "affordance")
    assert recs["novel-1"]["dropped"] == ["switchoff('microwave(id:12)')"]
    assert recs["long-1"]["status"] == "missing"


def test_the_feedback_names_what_was_dropped_or_cut(tasks):
    rows = {line.split(" | ")[0][2:]: line for line in
            grade.render_markdown(graded(tasks, "react_outputs.jsonl", "react")).splitlines()
            if line.startswith("| kitchen-") or line.startswith("| novel-")}
    assert "(2 output lines were not actions, comments only) (4 lines after a repeated" in rows["kitchen-1"]
    assert '(1 output lines were not actions, e.g. switchon("microwave(id:12)"))' in rows["kitchen-2"]
    assert "| failed at step 4 of 4 | 0.0 | \\[putin\\] &lt;plate&gt; (21)" in rows["novel-1"]


def test_a_grade_record_is_the_record_mldt_eval_writes(tasks):
    """Grading records through evaluate.run_task: the same fields, the same values, for the same plan
    (timings aside), plus how the submission gave the task."""
    import evaluate
    from mldt import PlanResult

    class Fixed:
        name = "fixed"

        def __init__(self, plan, dropped):
            self.result = PlanResult(plan=plan, dropped=dropped)

        def plan(self, task, backend):
            return self.result
    for name, method in (("mistakes.jsonl", None), ("react_outputs.jsonl", "react"), ("empty.jsonl", None)):
        for task, rec in zip(tasks, graded(tasks, name, method)["tasks"]):
            run = evaluate.comparable(evaluate.run_task(task, Fixed(rec["plan"], rec["dropped"]), None))
            given = {k: rec.pop(k) for k in ("status", "line", "kind", "cut_lines", "goal_labels")}
            assert set(rec) == set(run), (name, task.task_id)
            if given["status"] == "graded":
                assert rec == run, (name, task.task_id)
            else:                       # missing or invalid: no goal credit, unlike an empty plan
                assert (rec["executable"], rec["gcr"], rec["error_type"]) == (False, 0.0, given["status"])


def test_outputs_without_method_are_invalid_with_a_hint(tasks):
    report = graded(tasks, "react_outputs.jsonl")
    assert report["summary"]["overall"]["invalid"] == 3
    assert "--method" in by_id(report)["kitchen-1"]["message"]
    assert [p["code"] for p in report["problems"]] == ["method"]


def test_multi_level_outputs_concatenated_or_listed(tasks):
    report = graded(tasks, "mldt_outputs.jsonl", "mldt")
    recs = by_id(report)
    assert outcome(recs["kitchen-2"]) == ("graded", True, True, None, None)   # split at `# task:` lines
    assert outcome(recs["kitchen-1"]) == ("graded", True, True, None, None)   # a list: each answer cut
    assert (recs["kitchen-1"]["cut_lines"], recs["kitchen-2"]["cut_lines"]) == (2, 0)


def test_every_llm_method_of_the_kit_has_an_output_format():
    import kit
    assert sorted(grade.OUTPUT_FORMATS) == sorted(kit.LLM_METHODS)
    assert set(grade.SINGLE_CALL) <= {m for m, level in grade.OUTPUT_FORMATS.items() if level == "goal"}


@pytest.mark.parametrize("method", list(grade.OUTPUT_FORMATS))
def test_submitted_outputs_give_the_planners_plan(tasks, method):
    import mldt
    from backends.llm import ScriptedBackend
    for task in tasks:
        calls = mldt.reference_outputs(task, method)
        marker = grade.OUTPUT_FORMATS[method] == "goal" and "# key object location:" or "# task:"
        # a model that runs on after each answer, repeating the prompt's start with a bad step
        answers = {prompt: f"{answer}\n{marker} x\nwalk('kitchen(id:1)')" for _, prompt, answer in calls}
        expected = mldt.make_planner(method).plan(task, ScriptedBackend(answers)).plan
        texts = [answers[prompt] for _, prompt, _ in calls]
        assert grade.plan_from_output(texts, method, is_list=True)[0] == expected
        clean = [answer for _, _, answer in calls]
        if method not in grade.SINGLE_CALL:
            joined = f"\n{marker} next call\n".join(clean)
            assert grade.plan_from_output([joined], method)[0] == expected
        result = grade.grade_entry(task, grade.Entry(1, task.task_id, None, tuple(texts), True), method)
        assert result["success"], (method, task.task_id)


def test_same_submission_same_bytes_wherever_it_lies(tasks, tmp_path):
    first = grade.render_json(graded(tasks, "malformed.jsonl"))
    copy = tmp_path / "elsewhere" / "malformed.jsonl"
    copy.parent.mkdir()
    shutil.copyfile(FIXTURES / "malformed.jsonl", copy)
    again = grade.grade_file(copy, tasks, dataset="world")
    assert grade.render_json(again) == first
    assert grade.render_markdown(again) == grade.render_markdown(graded(tasks, "malformed.jsonl"))
    assert str(FIXTURES) not in first and str(tmp_path) not in first


def test_folder_leaderboard(tasks, tmp_path):
    folder = tmp_path / "subs"
    folder.mkdir()
    for name in ("perfect", "empty", "empty_plans", "mistakes", "malformed", "hostile"):
        shutil.copyfile(FIXTURES / f"{name}.jsonl", folder / f"{name}.jsonl")
    shutil.copyfile(FIXTURES / "mistakes.jsonl", folder / "=HYPERLINK(1)<b>x.jsonl")
    (folder / "notes.txt").write_text("not a submission")
    (folder / "linked.jsonl").symlink_to(FIXTURES / "perfect.jsonl")      # skipped: not a plain file
    out = tmp_path / "grades"
    rows, unreadable = grade.grade_folder(folder, tasks, out, "embodied", dataset="world")
    assert unreadable == []
    ranking = [(r["rank"], r["submission"], r["sr"], r["exe"]) for r in rows]
    assert ranking == [(1, "perfect.jsonl", 100.0, 100.0), (2, "malformed.jsonl", 25.0, 25.0),
                       (3, "empty_plans.jsonl", 0.0, 100.0), (4, "hostile.jsonl", 0.0, 50.0),
                       (5, "=HYPERLINK(1)<b>x.jsonl", 0.0, 0.0), (5, "empty.jsonl", 0.0, 0.0),
                       (5, "mistakes.jsonl", 0.0, 0.0)]
    written = sorted(p.name for p in out.iterdir())
    assert "leaderboard.md" in written and "perfect.grade.json" in written and "perfect.grade.md" in written
    table = list(csv.reader(io.StringIO((out / "leaderboard.csv").read_text(encoding="utf-8"))))
    columns = list(grade.LEADERBOARD_COLUMNS)
    sets = ("indistribution", "noveltasks", "longtasks")            # the gradebook's per-set columns follow
    assert table[0] == columns + [f"{d}_{k}" for d in sets for k in ("sr", "exe", "gcr")]
    assert table[1][:3] == ["1", "perfect.jsonl", "100.00"] and table[1][len(columns):] == ["100.00"] * 9
    assert table[5][1] == "'=HYPERLINK(1)<b>x.jsonl"      # a spreadsheet will not run it
    page = (out / "leaderboard.html").read_text(encoding="utf-8")
    assert "&lt;b&gt;x.jsonl" in page and "<b>x" not in page
    assert pages.CSS in page
    board = (out / "leaderboard.md").read_text(encoding="utf-8")
    assert "&lt;b&gt;" in board
    rerun, _ = grade.grade_folder(folder, tasks, tmp_path / "again", "embodied", dataset="world")
    assert rerun == rows
    for name in written:
        assert (out / name).read_bytes() == (tmp_path / "again" / name).read_bytes()


def test_folder_without_submissions_is_an_error(tasks, tmp_path):
    with pytest.raises(grade.GradeError, match="no \\*.jsonl"):
        grade.grade_folder(tmp_path, tasks, tmp_path / "out")


def test_unknown_method_is_an_error(tasks):
    with pytest.raises(grade.GradeError, match="unknown --method"):
        graded(tasks, "perfect.jsonl", "gpt-5")


def test_a_student_planner_plugin_is_graded_like_a_built_in(tasks, tmp_path):
    plugin = tmp_path / "my_planner.py"
    plugin.write_text("import mldt\n\nclass Mine:\n    name = 'mine'\n"
                      "    def plan(self, task, backend):\n"
                      "        return mldt.make_planner('oracle').plan(task, backend)\n", encoding="utf-8")
    planner = plugins.load_planner(f"{plugin}:Mine")
    for task in tasks:
        plan = planner.plan(task, None).plan
        rec = grade.grade_entry(task, grade.Entry(1, task.task_id, tuple(plan), None), None)
        assert rec["success"]


def test_the_documented_example_plugin_plans_like_embodied(tasks):
    import mldt
    from backends.llm import ScriptedBackend
    planner = plugins.load_planner(f"{FIXTURES / 'example_planner.py'}:MyPlanner")
    for task in tasks:
        answers = {prompt: answer for _, prompt, answer in mldt.reference_outputs(task, "embodied")}
        result = planner.plan(task, ScriptedBackend(answers))
        assert result.plan == mldt.make_planner("embodied").plan(task, ScriptedBackend(answers)).plan
        rec = grade.grade_entry(task, grade.Entry(1, task.task_id, tuple(result.plan), None), None)
        assert rec["success"], task.task_id
