"""`mldt grade` on hostile submissions and folders (issue 32, defects 1, 9 and 13): a clear problem
for the file at fault, the class still ranked, nothing written through a link, every odd entry
reported, untrusted text inert in the Markdown reports, and suggestions at a bounded cost."""
from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest

import datagen
import grade
import oracle
import report
import sim
from conftest import mldt_cli, write_lines

HUGE_ID = "walk('kitchen(id:" + "1" * 5000 + ")')"


@pytest.fixture(scope="module")
def tasks() -> list:
    return datagen.load_tasks("indistribution")


def oracle_rows(tasks, n: int) -> list[dict]:
    return [{"task_id": t.task_id, "plan": oracle.oracle_plan(t.scene, t.goal)} for t in tasks[:n]]


def test_a_huge_id_makes_its_task_invalid_instead_of_a_traceback(tasks, tmp_path, capsys):
    assert isinstance(sim.parse_line("[walk] <kitchen> (" + "1" * 5000 + ")"), sim.ScriptError)
    assert tasks[0].task_id == "indistribution-0003"         # the example
    sub = write_lines(tmp_path / "mallory.jsonl", oracle_rows(tasks[1:], 2) + [
        {"task_id": tasks[0].task_id, "output": HUGE_ID}])
    assert mldt_cli(["grade", str(sub), "--dataset", "indistribution", "--method", "embodied", "--json"]) == 0
    records = {r["task_id"]: r for r in json.loads(capsys.readouterr().out)["tasks"]}
    bad = records[tasks[0].task_id]
    assert (bad["status"], bad["executable"], bad["line"]) == ("invalid", False, 3)
    assert bad["message"] == "the output parses to a step of 5019 characters (the limit is 500)"
    assert records[tasks[1].task_id]["success"] and records[tasks[2].task_id]["success"]


def test_a_folder_with_a_hostile_file_still_gets_its_leaderboard(tasks, tmp_path, capsys):
    folder = tmp_path / "class"
    folder.mkdir()
    write_lines(folder / "bob.jsonl", oracle_rows(tasks, 10))
    write_lines(folder / "mallory.jsonl", [
        {"task_id": tasks[0].task_id, "output": HUGE_ID},
        {"task_id": tasks[1].task_id, "plan": ["[walk] " + "<a>(" * 120]},        # 487 characters
        {"task_id": tasks[2].task_id, "output": "grab " * 4000}])
    assert mldt_cli(["grade", str(folder), "--dataset", "indistribution", "--method", "embodied"]) == 0
    board = (folder / "grades" / "leaderboard.md").read_text(encoding="utf-8")
    assert "| 1 | bob.jsonl | 10.00 | 10.00 |" in board and "| 2 | mallory.jsonl | 0.00 | 1.00 |" in board
    feedback = (folder / "grades" / "mallory.grade.md").read_text(encoding="utf-8")
    assert "the output parses to a step of 5019 characters (the limit is 500)" in feedback
    assert "Wrong number of parameters for \"WALK\". Got 0, expected 1" in feedback


def test_a_kit_bug_on_one_file_leaves_the_others_ranked(tasks, tmp_path, monkeypatch, capsys):
    folder = tmp_path / "class"
    folder.mkdir()
    write_lines(folder / "bob.jsonl", oracle_rows(tasks, 1))
    write_lines(folder / "carol.jsonl", oracle_rows(tasks, 2))
    real = grade.grade_file

    def failing_on_carol(path, *args, **kwargs):    # the real code has no such bug left to trigger
        if Path(path).name == "carol.jsonl":
            raise ValueError("Exceeds the limit (4300 digits)\x1b[2J")
        return real(path, *args, **kwargs)
    monkeypatch.setattr(grade, "grade_file", failing_on_carol)
    assert mldt_cli(["grade", str(folder), "--dataset", "indistribution", "--json"]) == 1
    captured = capsys.readouterr()
    assert [row["submission"] for row in json.loads(captured.out)] == ["bob.jsonl"]
    assert "grading 'carol.jsonl' failed: ValueError: Exceeds the limit (4300 digits)\\u001b[2J" in captured.err
    assert "\x1b" not in captured.err and (folder / "grades" / "leaderboard.md").exists()


def test_reports_are_never_written_through_a_link(tasks, tmp_path, capsys):
    folder, elsewhere = tmp_path / "class", tmp_path / "teacher"
    folder.mkdir()
    elsewhere.mkdir()
    (elsewhere / "leaderboard.md").write_text("the real leaderboard")
    write_lines(folder / "bob.jsonl", oracle_rows(tasks, 1))
    (folder / "grades").symlink_to(elsewhere, target_is_directory=True)
    assert mldt_cli(["grade", str(folder), "--dataset", "indistribution"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: the output folder 'grades' is a symbolic link") and "--out" in err
    assert sorted(p.name for p in elsewhere.iterdir()) == ["leaderboard.md"]
    assert (elsewhere / "leaderboard.md").read_text() == "the real leaderboard"
    assert mldt_cli(["grade", str(folder / "bob.jsonl"), "--dataset", "indistribution",
                     "--out", str(folder / "grades")]) == 2
    assert sorted(p.name for p in elsewhere.iterdir()) == ["leaderboard.md"]
    # a link in place of one report is replaced by the report, its target left alone
    out = tmp_path / "out"
    out.mkdir()
    (out / "leaderboard.md").symlink_to(elsewhere / "leaderboard.md")
    assert mldt_cli(["grade", str(folder), "--dataset", "indistribution", "--out", str(out)]) == 0
    assert not (out / "leaderboard.md").is_symlink()
    assert (elsewhere / "leaderboard.md").read_text() == "the real leaderboard"


def test_entries_that_are_not_submissions_are_reported(tasks, tmp_path, capsys):
    folder = tmp_path / "class"
    folder.mkdir()
    write_lines(folder / "bob.jsonl", oracle_rows(tasks, 1))
    write_lines(folder / ".jsonl", oracle_rows(tasks, 2))
    (folder / "sub.jsonl").mkdir()
    (folder / "notes.txt").write_text("not a submission, not reported")
    if hasattr(os, "mkfifo"):
        os.mkfifo(folder / "pipe.jsonl")           # would block the grader if it were opened
    assert mldt_cli(["grade", str(folder), "--dataset", "indistribution", "--json"]) == 0
    captured = capsys.readouterr()
    assert [row["submission"] for row in json.loads(captured.out)] == ["bob.jsonl"]
    notes = [line for line in captured.err.splitlines() if line.startswith("note: skipping")]
    expected = ["note: skipping '.jsonl': no name before .jsonl (rename it NAME.jsonl)",
                "note: skipping 'sub.jsonl': not a regular file"]
    if hasattr(os, "mkfifo"):
        expected.insert(1, "note: skipping 'pipe.jsonl': not a regular file")
    assert notes == expected


INERT = "\u061c\u2028\u2029\u200e\u200f\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069\x85\x0b\x0c\x1c"


def test_line_separators_and_bidi_marks_are_escaped_in_markdown():
    for char in INERT:
        text = f"kitchen{char}-1 | x"
        assert char not in grade.md(text) and f"\\u{ord(char):04x}" in grade.md(text), repr(char)
        table = report.markdown_table(["method"], [[f"plugin{char}name\nnext"]])
        assert char not in table and "\n" not in table.split("\n", 2)[2].rstrip("\n"), repr(char)
    # every character that ends a line for str.splitlines is shown as an escape or a space
    breaks = [chr(c) for c in range(0x3000) if len(f"a{chr(c)}b".splitlines()) == 2]
    assert all(len(grade.md(f"a{char}b").splitlines()) == 1 for char in breaks)


def test_report_tables_are_unchanged_for_ordinary_cells():
    assert report.markdown_table(["a", "b|c"], [["x", 1.5]]) == "| a | b\\|c |\n|---|---|\n| x | 1.5 |\n"


def test_unknown_ids_get_suggestions_for_the_first_ones_only(tasks, tmp_path):
    near = [{"task_id": f"{tasks[i].task_id}x", "plan": []} for i in range(30)]    # suggestions: the first 20
    sub = write_lines(tmp_path / "typos.jsonl", near)
    problems = grade.grade_file(sub, tasks, dataset="indistribution")["problems"]
    assert [p["code"] for p in problems] == ["unknown_task"] * len(near)
    hinted = ["did you mean" in p["message"] for p in problems]
    assert hinted == [True] * 20 + [False] * 10
    assert f"did you mean {tasks[0].task_id!r}" in problems[0]["message"]
    assert all(re.search(r"is not among the tasks graded; ignored$", p["message"]) for p in problems[-10:])
