"""`mldt grade` and `mldt export` on the shipped test sets, and docs/grading.md's assignment
walk-through: export the prompts, answer them outside the kit, submit the answers, grade, read the feedback."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

import datagen
import mldt
import oracle
from conftest import mldt_cli, write_lines


@pytest.fixture(scope="module")
def tasks() -> list:
    return datagen.load_tasks("indistribution")


def test_grade_prints_json_and_writes_reports(tasks, tmp_path, capsys):
    rows = [{"task_id": t.task_id, "plan": oracle.oracle_plan(t.scene, t.goal)} for t in tasks[:3]]
    sub = write_lines(tmp_path / "alice.jsonl", rows)
    assert mldt_cli(["grade", str(sub), "--dataset", "indistribution", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    overall = report["summary"]["overall"]
    assert (overall["n"], overall["success"], overall["missing"]) == (100, 3, 97)
    assert (overall["sr"], overall["exe"]) == (3.0, 3.0)
    assert report["submission"] == "alice.jsonl" and report["dataset"] == "indistribution"
    out = tmp_path / "reports"
    assert mldt_cli(["grade", str(sub), "--dataset", "indistribution", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert (out / "alice.grade.md").read_text(encoding="utf-8") == printed
    assert json.loads((out / "alice.grade.json").read_text(encoding="utf-8")) == report


def test_grade_a_folder_prints_the_leaderboard(tasks, tmp_path, capsys):
    folder = tmp_path / "class"
    folder.mkdir()
    write_lines(folder / "bob.jsonl", [{"task_id": t.task_id, "plan": oracle.oracle_plan(t.scene, t.goal)}
                                       for t in tasks[:10]])
    write_lines(folder / "carol.jsonl", [{"task_id": t.task_id, "plan": []} for t in tasks])
    assert mldt_cli(["grade", str(folder), "--dataset", "indistribution"]) == 0
    board = capsys.readouterr().out
    assert board.index("bob.jsonl") < board.index("carol.jsonl")
    assert "| 1 | bob.jsonl | 10.00 | 10.00 |" in board and "| 2 | carol.jsonl | 0.00 | 100.00 |" in board
    assert sorted(p.name for p in (folder / "grades").iterdir()) == [
        "bob.grade.html", "bob.grade.json", "bob.grade.md", "carol.grade.html", "carol.grade.json", "carol.grade.md",
        "leaderboard.csv", "leaderboard.html", "leaderboard.md"]


@pytest.mark.parametrize("argv, fragment", [
    (["grade", "absent.jsonl", "--dataset", "indistribution"], "cannot read submission 'absent.jsonl'"),
    (["grade", "x.jsonl", "--dataset", "indistribution,mars"], "unknown dataset 'mars'"),
    pytest.param(["grade", "/proc/self/mem", "--dataset", "indistribution"], "after 0 bytes: Input/output error",
                 marks=pytest.mark.skipif(not os.path.exists("/proc/self/mem"), reason="no /proc here"),
                 id="read-error"),
    (["export", "--dataset", "indistribution", "--method", "mldt", "--demos", "3"], "cannot be exported ahead"),
    (["export", "--dataset", "indistribution", "--method", "react", "--demos", "-1"], "0 or more"),
])
def test_command_errors_exit_2_with_a_message(tmp_path, monkeypatch, capsys, argv, fragment):
    monkeypatch.chdir(tmp_path)
    assert mldt_cli(argv) == 2
    assert fragment in capsys.readouterr().err


def test_a_folder_with_an_unreadable_file_grades_the_rest_and_exits_1(tasks, tmp_path, monkeypatch, capsys):
    import submission
    folder = tmp_path / "class"
    folder.mkdir()
    write_lines(folder / "bob.jsonl", [{"task_id": tasks[0].task_id, "plan": oracle.oracle_plan(tasks[0].scene, tasks[0].goal)}])
    write_lines(folder / "dave.jsonl", [])
    real_open = open

    def open_refusing_dave(path, *args, **kwargs):   # root reads any file, so refuse this one by hand
        if Path(path).name == "dave.jsonl":
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, *args, **kwargs)
    monkeypatch.setattr(submission, "open", open_refusing_dave, raising=False)
    assert mldt_cli(["grade", str(folder), "--dataset", "indistribution", "--json"]) == 1
    captured = capsys.readouterr()
    assert [row["submission"] for row in json.loads(captured.out)] == ["bob.jsonl"]
    assert "cannot read submission 'dave.jsonl': Permission denied" in captured.err
    assert "not on the leaderboard" in captured.err
    assert (folder / "grades" / "bob.grade.md").exists() and not (folder / "grades" / "dave.grade.md").exists()


def test_reports_that_cannot_be_written_exit_1_with_a_message(tasks, tmp_path, capsys):
    sub = write_lines(tmp_path / "alice.jsonl", [{"task_id": tasks[0].task_id, "plan": []}])
    blocker = tmp_path / "taken"
    blocker.write_text("a file where the reports' folder should be")
    assert mldt_cli(["grade", str(sub), "--dataset", "indistribution", "--out", str(blocker / "grades")]) == 1
    captured = capsys.readouterr()
    assert captured.err.startswith("error: cannot read or write") and captured.out == ""
    assert mldt_cli(["export", "--dataset", "indistribution", "--method", "react",
                     "--out", str(blocker / "tasks.jsonl")]) == 1
    assert "error: cannot write" in capsys.readouterr().err


def test_a_dataset_named_twice_is_graded_once(tasks, tmp_path, capsys):
    sub = write_lines(tmp_path / "alice.jsonl", [{"task_id": tasks[0].task_id, "plan": []}])
    assert mldt_cli(["grade", str(sub), "--dataset", "indistribution,indistribution", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["summary"]["overall"]["n"] == len(tasks)


def test_export_gives_the_planners_first_prompts(tasks, tmp_path):
    out = tmp_path / "tasks.jsonl"
    assert mldt_cli(["export", "--dataset", "indistribution", "--method", "mldt", "--out", str(out)]) == 0
    rows = [json.loads(line) for line in out.read_text(encoding="utf-8").splitlines()]
    assert [r["task_id"] for r in rows] == [t.task_id for t in tasks]
    calls = mldt.reference_outputs(tasks[0], "mldt")
    assert [p["prompt"] for p in rows[0]["prompts"]] == [p for level, p, _ in calls if level == "task"]
    subtasks = [line for level, _, answer in calls if level == "task"
                for line in mldt.parse_subtasks(answer)[0]]
    assert [rows[0]["action_prompt"].replace("{subtask}", s) for s in subtasks] == \
        [p for level, p, _ in calls if level == "action"]
    assert rows[0]["goal"] == dict(sorted(tasks[0].goal.items()))


@pytest.mark.parametrize("method", ["embodied", "react", "mldt-task"])
def test_assignment_walk_through(tasks, tmp_path, capsys, method):
    """Export, answer every prompt with an outside 'model' (here: the perfect answers, but the first
    task answered badly), submit the raw answers, grade, read the feedback."""
    exported = tmp_path / "tasks.jsonl"
    assert mldt_cli(["export", "--dataset", "indistribution", "--method", method, "--out", str(exported)]) == 0
    perfect = {t.task_id: {p: a for _, p, a in mldt.reference_outputs(t, method)} for t in tasks}
    answers = []
    for line in exported.read_text(encoding="utf-8").splitlines():
        row = json.loads(line)
        texts = [perfect[row["task_id"]][p["prompt"]] for p in row["prompts"]]
        if not answers:
            texts = ["walk('kitchen(id:1)')\nI am not sure what to do next."]
        answers.append({"task_id": row["task_id"], "output": texts})
    sub = write_lines(tmp_path / "student.jsonl", answers)
    assert mldt_cli(["grade", str(sub), "--dataset", "indistribution", "--method", method, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["summary"]["overall"]["success"] == 99
    first = report["tasks"][0]
    assert not first["success"] and first["dropped"] == ["I am not sure what to do next."]


def test_mldt_assignment_follows_the_documented_recipe(tasks, tmp_path, capsys):
    """Step 2 of docs/grading.md's assignment for mldt, as written there: the task-level answers give
    the subtasks, each subtask's action-level prompt is asked with `action_stop`; the answers are submitted."""
    import prompts
    exported = tmp_path / "tasks.jsonl"
    assert mldt_cli(["export", "--dataset", "indistribution", "--method", "mldt", "--out", str(exported)]) == 0
    perfect = {p: a for t in tasks for _, p, a in mldt.reference_outputs(t, "mldt")}
    asked = []

    def my_model(prompt, stop):
        asked.append(stop)
        return perfect[prompt]          # a KeyError here: the recipe built a prompt the planner never sends
    rows = []
    for line in exported.read_text(encoding="utf-8").splitlines():
        task = json.loads(line)
        answers = []
        for p in task["prompts"]:
            answer = my_model(p["prompt"], stop=p["stop"])
            kept, _ = prompts.truncate(answer.strip(), prompts.GOAL_MARKER)
            subtasks, _ = prompts.parse_subtasks(kept)
            for subtask in subtasks:
                prompt = task["action_prompt"].replace("{subtask}", subtask)
                answers.append(my_model(prompt, stop=task["action_stop"]))
        rows.append({"task_id": task["task_id"], "output": answers})
    assert [prompts.ACTION_MARKER] in asked
    sub = write_lines(tmp_path / "alice.jsonl", rows)
    assert mldt_cli(["grade", str(sub), "--dataset", "indistribution", "--method", "mldt", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["summary"]["overall"]["success"] == len(tasks)
