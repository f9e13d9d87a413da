"""`mldt grade` and `mldt export` on the shipped test sets, and the README's assignment walk-through:
export the prompts, answer them outside the kit, submit the answers, grade, read the feedback."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

import datagen
import grade
import mldt
import sim


def mldt_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="mldt")
    grade.register(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.run(args)


@pytest.fixture(scope="module")
def tasks() -> list:
    return datagen.load_tasks("indistribution")


def write_lines(path: Path, rows) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows), encoding="utf-8")
    return path


def test_grade_prints_json_and_writes_reports(tasks, tmp_path, capsys):
    rows = [{"task_id": t.task_id, "plan": sim.oracle_plan(t.scene, t.goal)} for t in tasks[:3]]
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
    write_lines(folder / "bob.jsonl", [{"task_id": t.task_id, "plan": sim.oracle_plan(t.scene, t.goal)}
                                       for t in tasks[:10]])
    write_lines(folder / "carol.jsonl", [{"task_id": t.task_id, "plan": []} for t in tasks])
    assert mldt_cli(["grade", str(folder), "--dataset", "indistribution"]) == 0
    board = capsys.readouterr().out
    assert board.index("bob.jsonl") < board.index("carol.jsonl")
    assert "| 1 | bob.jsonl | 10.00 | 10.00 |" in board and "| 2 | carol.jsonl | 0.00 | 100.00 |" in board
    assert sorted(p.name for p in (folder / "grades").iterdir()) == [
        "bob.grade.json", "bob.grade.md", "carol.grade.json", "carol.grade.md",
        "leaderboard.csv", "leaderboard.html", "leaderboard.md"]


@pytest.mark.parametrize("argv, fragment", [
    (["grade", "absent.jsonl", "--dataset", "indistribution"], "cannot read submission 'absent.jsonl'"),
    (["grade", "x.jsonl", "--dataset", "indistribution,mars"], "unknown dataset 'mars'"),
    (["export", "--dataset", "indistribution", "--method", "mldt", "--demos", "3"], "cannot be exported ahead"),
])
def test_command_errors_exit_2_with_a_message(tmp_path, monkeypatch, capsys, argv, fragment):
    monkeypatch.chdir(tmp_path)
    assert mldt_cli(argv) == 2
    assert fragment in capsys.readouterr().err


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
    assert not first["success"] and first["dropped_sample"] == ["I am not sure what to do next."]
