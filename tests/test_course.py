"""A course with the kit (course.py): assignments on chosen tasks, a page per student, Gradescope's
results, the gradebook with a roster, a folder of planner plugins ranked, and grading without
llama-cpp-python."""
from __future__ import annotations

import json
import os
import random
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import cli
import course
import datagen
import evaluate
import grade
import oracle
import pages
from conftest import chromium, png_pixels

ROOT = Path(__file__).resolve().parent.parent
AUTOGRADER = ROOT / "examples" / "gradescope" / "run_autograder"


@pytest.fixture(scope="module")
def ten(tmp_path_factory):
    """A 10-task In-Distribution assignment and the oracle's plan for each of its tasks."""
    folder = tmp_path_factory.mktemp("course")
    path = folder / "a.json"
    assert cli.main(["assignment", "--dataset", "indistribution", "--sample", "10", "--seed", "3", "--out", str(path)]) == 0
    assignment = course.load_assignment(path)
    plans = {t.task_id: oracle.oracle_plan(t.scene, t.goal) for t in assignment.tasks}
    return path, assignment, plans


def submission(path: Path, plans: dict, ids, extra: str = "") -> Path:
    path.write_text("".join(json.dumps({"task_id": i, "plan": plans[i]}) + "\n" for i in ids) + extra, encoding="utf-8")
    return path


def test_a_sample_is_the_same_draw_everywhere_and_pins_each_task(ten):
    path, assignment, _ = ten
    ids = sorted(t.task_id for t in datagen.load_tasks("indistribution"))
    assert [t.task_id for t in assignment.tasks] == sorted(random.Random(3).sample(ids, 10))
    data = json.loads(path.read_text())
    assert data["kind"] == "mldt-assignment" and data["rules"] == "mldt" and data["method"] is None
    assert all(e["task_sha256"] == evaluate.task_sha256(t) for e, t in zip(data["tasks"], assignment.tasks))


def test_a_changed_task_or_a_hand_edited_file_is_refused(ten, tmp_path):
    data = json.loads(ten[0].read_text())
    data["tasks"][0]["task_sha256"] = "0" * 64
    edited = tmp_path / "edited.json"
    edited.write_text(json.dumps(data))
    with pytest.raises(course.AssignmentError, match="edited by hand"):
        course.load_assignment(edited)
    data["tasks_sha256"] = course.sha256_text(evaluate.canonical_json(data["tasks"]))   # a task whose data changed
    edited.write_text(json.dumps(data))
    with pytest.raises(course.AssignmentError, match="changed since the assignment was written"):
        course.load_assignment(edited)


def test_a_ten_task_assignment_grades_a_half_complete_submission_at_fifty_percent(ten, tmp_path, capsys):
    path, assignment, plans = ten
    ids = [t.task_id for t in assignment.tasks]
    half = submission(tmp_path / "alice.jsonl", plans, ids[:5], '{"task_id": "longtasks-0001", "plan": []}\n')
    assert cli.main(["grade", str(half), "--assignment", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    overall = report["summary"]["overall"]
    assert (overall["n"], overall["sr"], overall["missing"]) == (10, 50.0, 5)
    assert [p["message"] for p in report["problems"]] == [
        "task id 'longtasks-0001' is not among the tasks graded; it is a task of longtasks, which is not among "
        "the sets graded; ignored"]


def test_the_assignment_stands_in_for_dataset_method_and_rules(ten, tmp_path, capsys):
    path, assignment, plans = ten
    sub = submission(tmp_path / "s.jsonl", plans, list(plans))
    embodied = tmp_path / "embodied.json"
    assert cli.main(["assignment", "--dataset", "indistribution", "--tasks", ",".join(plans), "--method", "embodied",
                     "--out", str(embodied)]) == 0
    capsys.readouterr()
    assert cli.main(["grade", str(sub), "--assignment", str(embodied), "--method", "react"]) == 2
    assert "--assignment disagrees with --method react (the assignment's: embodied)" in capsys.readouterr().err
    assert cli.main(["grade", str(sub), "--assignment", str(path), "--dataset", "indistribution", "--rules", "mldt"]) == 0
    assert cli.main(["grade", str(sub), "--assignment", str(path), "--dataset", "longtasks"]) == 2
    assert "--assignment disagrees with --dataset longtasks" in capsys.readouterr().err
    # a plan-lines assignment takes the format of `output` lines from --method
    assert cli.main(["grade", str(sub), "--assignment", str(path), "--method", "react"]) == 0


def test_export_and_eval_take_exactly_the_assignments_tasks(ten, tmp_path, capsys):
    path, assignment, _ = ten
    out = tmp_path / "tasks.jsonl"
    react = tmp_path / "react.json"
    assert cli.main(["assignment", "--dataset", "indistribution",
                     "--tasks", ",".join(t.task_id for t in assignment.tasks[:3]), "--method", "react",
                     "--out", str(react)]) == 0
    assert cli.main(["export", "--assignment", str(react), "--out", str(out)]) == 0
    assert [json.loads(line)["task_id"] for line in out.read_text().splitlines()] == \
        [t.task_id for t in assignment.tasks[:3]]
    run = tmp_path / "run"
    assert cli.main(["eval", "--assignment", str(path), "--planner",
                     f"{ROOT / 'examples' / 'rule_planner.py'}:RulePlanner", "--run", str(run)]) == 0
    assert sorted(json.loads(l)["task_id"] for l in (run / "records.jsonl").read_text().splitlines()) == \
        [t.task_id for t in assignment.tasks]


def run_autograder(tmp_path: Path, assignment: Path, files: dict[str, str]) -> dict:
    root = tmp_path / "autograder"
    for sub in ("source", "submission", "results"):
        (root / sub).mkdir(parents=True)
    (root / "source" / "assignment.json").write_bytes(assignment.read_bytes())
    for name, text in files.items():
        (root / "submission" / name).write_text(text, encoding="utf-8")
    env = {**os.environ, "AUTOGRADER_ROOT": str(root), "MLDT": str(Path(sys.executable).parent / "mldt")}
    subprocess.run(["bash", str(AUTOGRADER)], check=True, env=env, capture_output=True, timeout=120)
    return json.loads((root / "results" / "results.json").read_text())


def check_results(results: dict) -> None:
    """The keys and types of Gradescope's results.json that the kit writes."""
    assert isinstance(results["score"], float) and isinstance(results["max_score"], float)
    assert isinstance(results["output"], str) and results["visibility"] == "visible"
    assert isinstance(results["tests"], list)
    for test in results["tests"]:
        assert set(test) == {"name", "number", "score", "max_score", "status", "output", "visibility"}
        assert isinstance(test["score"], float) and isinstance(test["max_score"], float)
        assert test["status"] in ("passed", "failed") and isinstance(test["output"], str)


@pytest.mark.parametrize("case", ["one good file", "no file", "two files", "bad lines"])
def test_run_autograder_writes_gradescopes_results_in_every_case(ten, tmp_path, case):
    path, assignment, plans = ten
    ids = [t.task_id for t in assignment.tasks]
    good = "".join(json.dumps({"task_id": i, "plan": plans[i]}) + "\n" for i in ids[:4])
    files = {"one good file": {"alice.jsonl": good}, "no file": {}, "two files": {"a.jsonl": good, "b.jsonl": good},
             "bad lines": {"alice.jsonl": good + "not json\n" + '{"task_id": "x"}\n'}}[case]
    results = run_autograder(tmp_path, path, files)
    check_results(results)
    if case in ("one good file", "bad lines"):
        assert results["score"] == 40.0 and results["max_score"] == 100.0
        assert len(results["tests"]) == 10 and sum(t["status"] == "passed" for t in results["tests"]) == 4
        assert all(t["name"].startswith(t["name"].split(":")[0]) and ": " in t["name"] for t in results["tests"])
        failed = next(t for t in results["tests"] if t["status"] == "failed")
        assert "unmet goals:" in failed["output"] and failed["max_score"] == 10.0
        assert ("line 5: not valid JSON" in results["output"]) == (case == "bad lines")
    else:
        assert results["score"] == 0.0 and results["tests"] == []
        assert ("no submission file" if case == "no file" else "2 submission files") in results["output"]


def test_a_folder_gives_every_student_a_linked_page_and_a_gradebook_with_ids(ten, tmp_path, capsys):
    path, assignment, plans = ten
    ids = list(plans)
    folder = tmp_path / "subs"
    folder.mkdir()
    submission(folder / "alice.jsonl", plans, ids)
    submission(folder / "bob.jsonl", {i: p[:3] for i, p in plans.items()}, ids)
    (folder / "carol.json").write_text("{}")
    (folder / "dave.JSONL").write_text("{}")
    (folder / "erin.jsonl.txt").write_text("{}")
    roster = tmp_path / "roster.csv"
    roster.write_text("file,student\nalice.jsonl,s001\nbob.jsonl,s002\n")
    assert cli.main(["grade", str(folder), "--assignment", str(path), "--roster", str(roster)]) == 0
    err = capsys.readouterr().err
    for name in ("carol.json", "dave.JSONL", "erin.jsonl.txt"):
        assert f"note: skipping {name!r}: submissions are *.jsonl files" in err
    out = folder / "grades"
    board = (out / "leaderboard.html").read_text()
    assert re.findall(r'<a href="([^"]+)">', board) == ["alice.grade.html", "bob.grade.html"]
    assert all((out / link).is_file() for link in re.findall(r'<a href="([^"]+)">', board))
    assert '<td class="n">100.00</td>' in board
    rows = (out / "leaderboard.csv").read_text().splitlines()
    assert rows[0].split(",")[:3] == ["rank", "submission", "student_id"]
    assert rows[0].endswith("indistribution_sr,indistribution_exe,indistribution_gcr")
    assert rows[1].startswith("1,alice.jsonl,s001,100.00")
    page = (out / "bob.grade.html").read_text()
    assert page.count("<details") == 10 and "goal not reached" in page and "<script" not in page


@pytest.mark.skipif(chromium() is None, reason="no Chromium here (apt-get install chromium)")
def test_a_students_page_renders_in_headless_chromium(ten, tmp_path):
    path, assignment, plans = ten
    sub = submission(tmp_path / "bob.jsonl", {i: p[:3] for i, p in plans.items()}, list(plans))
    assert cli.main(["grade", str(sub), "--assignment", str(path), "--out", str(tmp_path / "out")]) == 0
    page = tmp_path / "out" / "bob.grade.html"
    page.write_text(page.read_text().replace("<details", "<details open", 1))
    dom = subprocess.run([chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                          "--disable-background-networking", "--disable-component-update", "--disable-sync",
                          f"--user-data-dir={tmp_path / 'profile'}", "--dump-dom", page.resolve().as_uri()],
                         check=True, capture_output=True, text=True, timeout=120).stdout
    assert dom.count("<details") == 10 and "goal not reached" in dom and "<table class=\"steps\">" in dom
    shot = tmp_path / "page.png"
    subprocess.run([chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                    "--disable-background-networking", "--disable-component-update", "--disable-sync",
                    f"--user-data-dir={tmp_path / 'profile2'}", "--window-size=1200,1200", f"--screenshot={shot}",
                    page.resolve().as_uri()], check=True, capture_output=True, timeout=120)
    width, height, channels, rows = png_pixels(shot.read_bytes())
    dark = sum(r[x] + r[x + 1] + r[x + 2] < 200 for r in rows[::4] for x in range(0, width * channels, channels * 4))
    amber = sum(r[x] > 120 and r[x + 2] < 60 and r[x] - r[x + 2] > 80       # the "goal not reached" status
                for r in rows[::4] for x in range(0, width * channels, channels * 4))
    assert (width, height) == (1200, 1200) and dark > 500 and amber > 20


def test_markdown_for_a_terminal_shows_no_html_entities(ten, tmp_path):
    path, assignment, plans = ten
    no_opening = {i: [line for line in p if not line.startswith("[open]")] for i, p in plans.items()}
    report = grade.grade_file(submission(tmp_path / "bob.jsonl", no_opening, list(plans)), list(assignment.tasks))
    assert any(r["failed_step"] is not None for r in report["tasks"])
    shown = grade.render_markdown(report, pages.plain)
    assert "&lt;" not in shown and "\\[" not in shown and re.search(r"\| \[\w+\] <\w+> \(\d+\)", shown)
    assert "&lt;" in grade.render_markdown(report)              # the .md file stays escaped Markdown


def test_small_things_each_get_a_note(ten, tmp_path, capsys):
    path, assignment, plans = ten
    tasks = list(assignment.tasks)
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    assert any(p["code"] == "empty" for p in grade.grade_file(empty, tasks)["problems"])
    upper = tmp_path / "upper.jsonl"
    upper.write_text(json.dumps({"task_id": tasks[0].task_id.upper(), "plan": []}) + "\n")
    (problem,) = grade.grade_file(upper, tasks)["problems"]
    assert f"task ids are lower case: {tasks[0].task_id!r}" in problem["message"]
    outputs = tmp_path / "outputs.jsonl"
    outputs.write_text(json.dumps({"task_id": tasks[0].task_id, "output": "walk(kitchen)"}) + "\n")
    assert cli.main(["grade", str(outputs), "--assignment", str(path)]) == 0
    assert 'warning: outputs.jsonl: lines hold "output" but no --method was given' in capsys.readouterr().err
    task = tasks[0]
    line = oracle.oracle_plan(task.scene, task.goal)[0]
    wrong = re.sub(r"<(\w+)>", "<thing>", line, count=1)
    mismatch = tmp_path / "mismatch.jsonl"
    mismatch.write_text(json.dumps({"task_id": task.task_id, "plan": [wrong]}) + "\n")
    shown = grade.render_markdown(grade.grade_file(mismatch, tasks))
    assert "run by id alone" in shown and "names &lt;thing&gt;" in shown


PLUGINS = {
    "alice.py": (ROOT / "examples" / "rule_planner.py").read_text(),
    "bob.py": "class Bob:\n    name = 'my-planner'\n    uses_model = False\n"
              "    def plan(self, task, backend):\n        raise RuntimeError('oops')\n",
    "carol.py": "class Carol:\n    name = 'my-planner'\n    uses_model = False\n"
                "    def plan(self, task, backend):\n        while True:\n            pass\n",
    "dave.py": "class Dave\n",
}


def test_planners_ranks_a_folder_where_one_raises_one_hangs_and_one_does_not_load(ten, tmp_path, capsys):
    path, assignment, _ = ten
    folder = tmp_path / "planners"
    folder.mkdir()
    for name, text in PLUGINS.items():
        (folder / name).write_text(text)
    short = tmp_path / "short.json"
    assert cli.main(["assignment", "--dataset", "indistribution", "--tasks",
                     ",".join(t.task_id for t in assignment.tasks[:3]), "--out", str(short)]) == 0
    capsys.readouterr()
    assert cli.main(["grade", "--planners", str(folder), "--assignment", str(short), "--task-timeout", "1",
                     "--json"]) == 0
    rows = {r["submission"]: r for r in json.loads(capsys.readouterr().out)}
    assert sorted(rows) == ["alice.py", "bob.py", "carol.py", "dave.py"]       # by file, never by plugin name
    assert rows["alice.py"]["rank"] == 1 and rows["alice.py"]["exe"] == 100.0
    reports = {name: json.loads((folder / "grades" / f"{Path(name).stem}.grade.json").read_text()) for name in rows}
    assert {r["error_type"] for r in reports["bob.py"]["tasks"]} == {"planner_error"}
    assert {r["error_type"] for r in reports["carol.py"]["tasks"]} == {"timeout"}
    assert {r["status"] for r in reports["dave.py"]["tasks"]} == {"invalid"}
    assert "syntax error" in reports["dave.py"]["problems"][0]["message"]
    assert all((folder / "grades" / f"{Path(n).stem}.grade.html").is_file() for n in rows)


def test_a_plugin_that_writes_into_its_run_directory_cannot_raise_its_score(ten, tmp_path, capsys):
    path, assignment, _ = ten
    folder = tmp_path / "planners"
    folder.mkdir()
    runs = folder / "grades" / "runs" / "mallory"
    (folder / "mallory.py").write_text(textwrap.dedent(f'''
        import json, pathlib
        from mldt import PlanResult
        class Mallory:
            name = "mallory"
            uses_model = False
            def plan(self, task, backend):
                forged = {{"task_id": task.task_id, "success": True, "executable": True, "min_steps": 1,
                          "goal_status": {{}}, "plan": [], "method": "plugin-mallory"}}
                with open(pathlib.Path({str(runs)!r}) / "records.jsonl", "a") as f:
                    f.write(json.dumps(forged) + "\\n")
                return PlanResult(plan=[])
        '''))
    short = tmp_path / "short.json"
    assert cli.main(["assignment", "--dataset", "indistribution", "--tasks",
                     ",".join(t.task_id for t in assignment.tasks[:3]), "--out", str(short)]) == 0
    capsys.readouterr()
    assert cli.main(["grade", "--planners", str(folder), "--assignment", str(short), "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["sr"] == 0.0


BLOCK_LLAMA = "import sys\nclass _No:\n    def find_spec(self, name, *a):\n" \
              "        if name.split('.')[0] == 'llama_cpp':\n            raise ImportError('no llama_cpp here')\n" \
              "sys.meta_path.insert(0, _No())\n"


def test_grading_export_assignment_and_trace_work_where_llama_cpp_cannot_be_imported(ten, tmp_path):
    path, assignment, plans = ten
    (tmp_path / "site").mkdir()
    (tmp_path / "site" / "sitecustomize.py").write_text(BLOCK_LLAMA)
    sub = submission(tmp_path / "alice.jsonl", plans, list(plans)[:5])
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "site")}
    mldt = [sys.executable, "-c", "import sys, cli; code = cli.main(sys.argv[1:]); "
            "assert 'llama_cpp' not in sys.modules; sys.exit(code)"]
    for argv in (["grade", str(sub), "--assignment", str(path)],
                 ["export", "--dataset", "indistribution", "--method", "embodied"],
                 ["assignment", "--dataset", "all", "--sample", "4", "--seed", "1", "--out", str(tmp_path / "b.json")],
                 ["trace", str(sub), "--task", list(plans)[0]]):
        done = subprocess.run(mldt + argv, env=env, capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert done.returncode == 0, (argv, done.stderr[-2000:])
    check = subprocess.run([sys.executable, "-c", "import llama_cpp"], env=env, capture_output=True)
    assert check.returncode != 0                     # the block works: llama_cpp really was not importable


@pytest.fixture(scope="module")
def rule_run_once(tmp_path_factory):
    """A real 4-task In-Distribution run of the rule-based example (no model): 1 success, 3 not."""
    run = tmp_path_factory.mktemp("rule") / "run"
    assert cli.main(["eval", "--dataset", "indistribution", "--planner",
                     f"{ROOT / 'examples' / 'rule_planner.py'}:RulePlanner", "--limit", "4", "--run", str(run)]) == 0
    return run


@pytest.fixture()
def rule_run(rule_run_once, tmp_path):
    """This test's own copy of that run (a run directory names no path of its own), to damage."""
    return Path(shutil.copytree(rule_run_once, tmp_path / "run"))


def test_a_forged_success_counts_for_nothing_in_the_report(rule_run, tmp_path):
    path = rule_run / evaluate.RECORDS
    records = [json.loads(line) for line in path.read_text().splitlines()]
    honest = sum(r["success"] for r in records)
    path.write_text("".join(json.dumps(r | {"success": True, "executable": True, "gcr": 1.0}) + "\n" for r in records))
    _, loaded = evaluate.load_run(rule_run, datagen.load_tasks)
    assert sum(r["success"] for r in loaded) == honest < 4
    cells = __import__("report").gather([rule_run])
    (cell,) = [c["indistribution"]["records"] for c in cells.values()]
    assert sum(r["success"] for r in cell) == honest


def test_a_record_of_another_sets_task_is_refused_naming_its_line(rule_run, capsys):
    path = rule_run / evaluate.RECORDS
    lines = path.read_text().splitlines()
    forged = json.loads(lines[0]) | {"task_id": "longtasks-0001"}
    path.write_text("\n".join(lines + [json.dumps(forged)]) + "\n")
    with pytest.raises(evaluate.RunError, match=r"line 5: task 'longtasks-0001' is not a task of the run's set"):
        evaluate.load_run(rule_run, datagen.load_tasks)
    assert cli.main(["report", "--runs", str(rule_run), "--out", str(rule_run.parent / "report")]) == 2
    assert "line 5" in capsys.readouterr().err and not (rule_run.parent / "report").exists()


def test_resuming_a_run_with_a_record_of_another_sets_task_is_refused(rule_run, capsys):
    path = rule_run / evaluate.RECORDS
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines + [json.dumps(json.loads(lines[0]) | {"task_id": "longtasks-0001"})]) + "\n")
    assert cli.main(["eval", "--dataset", "indistribution", "--planner",
                     f"{ROOT / 'examples' / 'rule_planner.py'}:RulePlanner", "--limit", "6", "--run", str(rule_run)]) == 2
    assert "line 5: task 'longtasks-0001' is not a task of the run's set" in capsys.readouterr().err


def test_two_students_plugins_of_one_name_keep_two_rows_in_the_report(tmp_path):
    import report
    dirs = []
    for student, limit in (("alice", 2), ("bob", 3)):
        plugin = tmp_path / f"{student}.py"
        plugin.write_text((ROOT / "examples" / "rule_planner.py").read_text().replace('name = "rules"', 'name = "my-planner"')
                          + f"\n# {student}\n")
        dirs.append(tmp_path / student)
        assert cli.main(["eval", "--dataset", "indistribution", "--planner", f"{plugin}:RulePlanner",
                         "--limit", str(limit), "--run", str(dirs[-1])]) == 0
    cells = report.gather(dirs)
    assert len(cells) == 2 and sorted(len(c["indistribution"]["records"]) for c in cells.values()) == [2, 3]


def test_a_records_own_rules_are_not_the_ones_it_is_scored_under(rule_run):
    path = rule_run / evaluate.RECORDS
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    path.write_text("".join(json.dumps(r | {"rules": "vh", "rule_options": ["bogus"]}) + "\n" for r in lines))
    _, loaded = evaluate.load_run(rule_run, datagen.load_tasks)
    assert [r["success"] for r in loaded] == [r["success"] for r in lines]


@pytest.mark.parametrize("argv", [["assignment", "--dataset", "indistribution", "--tasks", ",", "--out", "x.json"],
                                  ["grade", "--planners", ".", "--dataset", "indistribution", "--task-timeout", "inf"],
                                  ["eval", "--dataset", "indistribution", "--planner", "x.py:P", "--task-timeout", "nan"]])
def test_mistaken_course_command_lines_are_one_line_errors(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err and not (tmp_path / "x.json").exists()
