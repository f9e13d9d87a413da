"""The course commands: `mldt grade`, `mldt export`, `mldt assignment`, and what a course needs
around grade.py: assignment files, a page per student, Gradescope's results, rosters, and ranking a
folder of students' planner plugins (`mldt grade --planners DIR`).

`mldt assignment --dataset D (--tasks ID,... | --sample K --seed S) [--method M] --out A.json` writes
an assignment: the task ids and their sets, the output format students submit (`method`), the rule
set and options, and each task's sha256. `mldt export`, `mldt grade` and `mldt eval` take it with
`--assignment A.json` in place of `--dataset`, `--method` and `--rules`, and score over exactly its
tasks; a task whose data changed since the file was written is refused.
"""
from __future__ import annotations

import csv
import json
import random
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import datagen
import evaluate
import grade
from backends import llm
import pages
import plugins
import sim
import tracing
from kit import DATASETS, METHODS, sha256_text, warn, write_atomic
from pages import html_text, visible
from submission import SubmissionError

ASSIGNMENT_SCHEMA = 1
KIND = "mldt-assignment"


class AssignmentError(Exception):
    """An assignment that cannot be made or used; the message says what to do."""


@dataclass(frozen=True)
class Assignment:
    """A loaded assignment: its tasks (loaded from the kit's data and checked), format and rules."""
    path: str
    tasks: tuple
    method: str | None
    rules: str
    rule_options: tuple[str, ...]

    @property
    def datasets(self) -> tuple[str, ...]:
        return tuple(sorted({t.dataset for t in self.tasks}, key=DATASETS.index))


def _test_tasks(dataset: str) -> list:
    if dataset not in DATASETS + ("all",):
        raise AssignmentError(f"unknown dataset {dataset!r}: choose one of {', '.join(DATASETS)}, all")
    sets = DATASETS if dataset == "all" else (dataset,)
    return [task for name in sets for task in datagen.load_tasks(name)]


def choose_tasks(dataset: str, ids: Sequence[str] | None = None, sample: int | None = None,
                 seed: int | None = None) -> list:
    """The tasks an assignment holds: the given ids (in the order given), or `sample` of the set's
    test tasks drawn by `random.Random(seed).sample(sorted ids, sample)`, the same everywhere."""
    tasks = {t.task_id: t for t in _test_tasks(dataset)}
    if (ids is None) == (sample is None):
        raise AssignmentError("give either --tasks ID,... or --sample K --seed S")
    if ids is not None:
        unknown = [i for i in ids if i not in tasks]
        if unknown:
            raise AssignmentError(f"not test tasks of {dataset}: {', '.join(unknown[:5])}"
                                  f"{' ...' if len(unknown) > 5 else ''} (ids look like {next(iter(sorted(tasks)))})")
        if len(set(ids)) != len(ids):
            raise AssignmentError("--tasks names a task twice")
        return [tasks[i] for i in ids]
    if seed is None:
        raise AssignmentError("--sample needs --seed S, so that every copy of the assignment draws the same tasks")
    if not 1 <= sample <= len(tasks):
        raise AssignmentError(f"--sample must be between 1 and {len(tasks)}, the test tasks of {dataset}")
    return [tasks[i] for i in sorted(random.Random(seed).sample(sorted(tasks), sample))]


def make_assignment(tasks: Sequence, method: str | None, rules: str = "mldt",
                    rule_options: Sequence[str] | None = None) -> dict:
    """The assignment file's content for `tasks` (sorted keys when written)."""
    if method is not None and method not in METHODS:
        raise AssignmentError(f"unknown method {method!r}: choose one of {', '.join(METHODS)}")
    if rules not in sim.RULE_SETS:
        raise AssignmentError(f"unknown rules {rules!r}: choose one of {', '.join(sim.RULE_SETS)}")
    options = sorted(sim.DEFAULT_OPTIONS[rules] if rule_options is None else rule_options)
    entries = [{"task_id": t.task_id, "dataset": t.dataset, "task_sha256": evaluate.task_sha256(t)} for t in tasks]
    return {"kind": KIND, "schema": ASSIGNMENT_SCHEMA, "method": method, "rules": rules, "rule_options": options,
            "tasks": entries, "tasks_sha256": sha256_text(evaluate.canonical_json(entries))}


def write_assignment(path: str | Path, assignment: dict) -> None:
    write_atomic(path, json.dumps(assignment, sort_keys=True, indent=2, ensure_ascii=False) + "\n")


def load_assignment(path: str | Path) -> Assignment:
    """An assignment file, its tasks loaded from the kit's data; an AssignmentError for a file that
    is not one, or a task that is gone or whose data changed since the file was written."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise AssignmentError(f"cannot read assignment {path}: {err.strerror or err}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise AssignmentError(f"{path} is not JSON ({err}); write it with `mldt assignment`") from None
    if not isinstance(data, dict) or data.get("kind") != KIND or data.get("schema") != ASSIGNMENT_SCHEMA \
            or not isinstance(data.get("tasks"), list) or not data["tasks"]:
        raise AssignmentError(f"{path} is not an assignment file of this kit (write one with `mldt assignment`)")
    try:
        entries = [(e["task_id"], e["dataset"], e["task_sha256"]) for e in data["tasks"]]
        method, rules, options = data["method"], data["rules"], tuple(data["rule_options"])
    except (KeyError, TypeError):
        raise AssignmentError(f"{path} is missing fields of an assignment; write it again with `mldt assignment`") \
            from None
    if sha256_text(evaluate.canonical_json(data["tasks"])) != data.get("tasks_sha256"):
        raise AssignmentError(f"{path} was edited by hand (its tasks_sha256 does not match its tasks); "
                              f"write it again with `mldt assignment`")
    if method is not None and method not in METHODS or rules not in sim.RULE_SETS \
            or set(options) - set(sim.OPTIONS):
        raise AssignmentError(f"{path}: unknown method, rules or rule options")
    return Assignment(str(path), tuple(_checked_tasks(path, entries)), method, rules, options)


def _checked_tasks(path: Path, entries) -> list:
    loaded: dict[str, dict] = {}
    tasks = []
    for task_id, dataset, sha in entries:
        if dataset not in DATASETS:
            raise AssignmentError(f"{path}: task {task_id} names an unknown set {dataset!r}")
        if dataset not in loaded:
            loaded[dataset] = {t.task_id: t for t in datagen.load_tasks(dataset)}
        task = loaded[dataset].get(task_id)
        if task is None:
            raise AssignmentError(f"{path}: task {task_id} is not a test task of {dataset} in this kit's data")
        if evaluate.task_sha256(task) != sha:
            raise AssignmentError(f"{path}: task {task_id} changed since the assignment was written (its "
                                  f"sha256 differs): grade with the kit's data the assignment was made with, "
                                  f"or write the assignment again")
        tasks.append(task)
    return tasks


def settings_agree(assignment: Assignment, dataset: str | None, method: str | None, rules: str | None) -> str | None:
    """Why --dataset, --method or --rules given beside --assignment disagree with it, or None."""
    clashes = []
    if dataset is not None and set(assignment.datasets) != (set(DATASETS) if dataset == "all" else {dataset}):
        clashes.append(f"--dataset {dataset} (the assignment's: {', '.join(assignment.datasets)})")
    if method is not None and assignment.method is not None and method != assignment.method:
        clashes.append(f"--method {method} (the assignment's: {assignment.method})")
    if rules is not None and rules != assignment.rules:
        clashes.append(f"--rules {rules} (the assignment's: {assignment.rules})")
    return None if not clashes else "--assignment disagrees with " + "; ".join(clashes) + \
        ": leave those out, the assignment sets them"


# ---- Gradescope -------------------------------------------------------------------------------

def goal_in_short(task) -> str:
    """A task's goal in words: `2 plate on sink(27), 1 pancake in fridge(36); close fridge(36)`."""
    scene, moves, states = task.scene, [], []
    for key, count in task.goal.items():
        kind, *middle, target = key.split("_")
        place = f"{scene.class_of(int(target))}({target})" if scene.has_node(int(target)) else target
        if kind in ("inside", "on"):
            moves.append(f"{count} {'_'.join(middle)} {'in' if kind == 'inside' else 'on'} {place}")
        else:
            states.append({"closed": "close", "turnon": "switch on", "open": "open"}.get(kind, kind) + f" {place}")
    return "; ".join(part for part in (", ".join(moves), ", ".join(states)) if part)


def _task_output(rec: dict) -> str:
    """What a student reads under one task on Gradescope: grade.py's words for the outcome."""
    if rec["success"]:
        return "success: the goal was reached."
    head = grade.result_text(rec)
    lines = [f"{head}: {grade.failed_line(rec)}" if rec["failed_step"] is not None else head]
    if rec["error_type"] and rec["message"]:
        lines.append(f"error: {rec['error_type']}: {rec['message']}")
    if rec.get("detail"):
        lines.append(f"detail: {rec['detail']}")
    unmet = grade.unmet_text(rec["goal_status"], rec.get("goal_labels", {}))
    if unmet:
        lines.append("unmet goals: " + unmet)
    return "\n".join(lines)


def gradescope_results(report: dict, tasks: Sequence, points: float = 100.0, problems: Sequence[str] = ()) -> dict:
    """Gradescope's autograder results (results.json) for a grade report over `tasks`: each task is a
    test worth points/K if its plan succeeds and 0 otherwise; `score` is their sum. `problems` are
    file-level notes (no file, two files) shown above the tests."""
    by_id = {t.task_id: t for t in tasks}
    share = points / len(tasks) if tasks else 0.0
    tests = []
    for number, rec in enumerate(report["tasks"], 1):
        task = by_id[rec["task_id"]]
        tests.append({"name": f"{rec['task_id']}: {goal_in_short(task)}", "number": str(number),
                      "score": round(share if rec["success"] else 0.0, 4), "max_score": round(share, 4),
                      "status": "passed" if rec["success"] else "failed",
                      "output": _task_output(rec), "visibility": "visible"})
    notes = list(problems) + [f"line {p['line']}: {p['message']}" if p.get("line") else p["message"]
                              for p in report["problems"]]
    overall = report["summary"]["overall"]
    summary = (f"{overall['success']} of {overall['n']} tasks succeed (SR {overall['sr']:.2f} %, "
               f"Exe {overall['exe']:.2f} %, GCR {overall['gcr'] or 0:.2f} %)")
    return {"score": round(sum(t["score"] for t in tests), 4), "max_score": round(points, 4),
            "output": "\n".join([summary] + (["problems in the submission:"] + notes if notes else [])),
            "visibility": "visible", "stdout_visibility": "hidden", "tests": tests}


def empty_results(points: float, message: str) -> dict:
    """results.json for a submission that could not be graded at all (no file, two files)."""
    return {"score": 0.0, "max_score": round(points, 4), "output": message, "visibility": "visible",
            "stdout_visibility": "hidden", "tests": []}


# ---- a student's page --------------------------------------------------------------------------

def student_page(report: dict, tasks: Sequence) -> str:
    """NAME.grade.html: the summary, the per-set table, and a row per task that opens into its steps
    (tracing's step view, from the executor itself). Self-contained; every text escaped."""
    by_id = {t.task_id: t for t in tasks}
    found = [tracing.build(by_id[r["task_id"]], r, r.get("rules") or report["rules"], r.get("rule_options"),
                           f"{report['submission']}" + (f", line {r['line']}" if r.get("line") else ""))
             for r in report["tasks"] if r["task_id"] in by_id]
    s = report["summary"]
    rows = "".join(f"<tr><td>{html_text(name)}</td><td class=\"n\">{row['n']}</td>"
                   + "".join(f"<td class=\"n\">{grade.percent_text(row[k])}</td>" for k in ("sr", "exe", "gcr"))
                   + f"<td class=\"n\">{row['graded']}</td><td class=\"n\">{row['missing']}</td>"
                   f"<td class=\"n\">{row['invalid']}</td></tr>\n"
                   for name, row in [("all", s["overall"]), *s["by_dataset"].items()])
    table = ('<table><tr><th>set</th><th class="n">tasks</th><th class="n">SR %</th><th class="n">Exe %</th>'
             f'<th class="n">GCR %</th><th class="n">graded</th><th class="n">missing</th><th class="n">invalid</th></tr>\n'
             f"{rows}</table>")
    problems = "".join(f"<li>{'line ' + str(q['line']) + ': ' if q['line'] else ''}{html_text(q['message'], 400)}</li>"
                       for q in report["problems"])
    intro = (f'<p class="note">{html_text(report["submission"])}: {report["bytes"]} bytes, sha256 '
             f'<code>{report["sha256"]}</code>; rules {html_text(report["rules"])}; output format '
             f'{html_text(report["method"] or "plan lines")}.</p>')
    body = "\n".join([intro, table, f"<h2>Problems in the file ({len(report['problems'])})</h2>",
                      f"<ul>{problems}</ul>" if problems else "<p>None.</p>", "<h2>Tasks</h2>",
                      tracing.task_sections(found)])
    return pages.html_page(f"Grade: {visible(report['submission'], 120)}", body, tracing.CSS)


# ---- the commands ------------------------------------------------------------------------------

class CourseError(Exception):
    """A grading command that cannot start as asked; the message says what to do."""


def _scope(args) -> tuple[list, str | None, str, str]:
    """(tasks, output format, rules, label) from --assignment or --dataset/--method/--rules."""
    if args.assignment:
        assignment = load_assignment(args.assignment)
        clash = settings_agree(assignment, args.dataset, getattr(args, "method", None), getattr(args, "rules", None))
        if clash:
            raise CourseError(clash)
        method = assignment.method or getattr(args, "method", None)    # plan lines: any format may be given
        return list(assignment.tasks), method, assignment.rules, Path(args.assignment).stem
    if not args.dataset:
        raise CourseError("give --dataset D (or all), or --assignment A.json")
    return (grade.load_dataset(args.dataset, args.split), getattr(args, "method", None),
            getattr(args, "rules", None) or "mldt", args.dataset)


def read_roster(path: str | Path) -> dict[str, str]:
    """A roster CSV: rows of (submission file name, student id), a header row allowed."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as handle:
            rows = [row for row in csv.reader(handle) if row and any(cell.strip() for cell in row)]
    except (OSError, UnicodeDecodeError) as err:
        raise CourseError(f"cannot read the roster {Path(path).name!r}: {getattr(err, 'strerror', None) or err}") \
            from None
    if rows and rows[0][0].strip().lower() in ("file", "submission", "filename", "file name"):
        rows = rows[1:]
    if any(len(row) < 2 for row in rows):
        raise CourseError(f"the roster {Path(path).name!r} needs two columns: submission file name, student id")
    return {row[0].strip(): row[1].strip() for row in rows}


def _warn_unparsed(report: dict) -> None:
    if any(p["code"] == "method" for p in report["problems"]):
        warn(f"{report['submission']}: lines hold \"output\" but no --method was given; those tasks count as "
             "invalid")


def _gradescope(args, tasks, method, rules, label) -> int:
    """--gradescope OUT: one submission (a file, or the one file of a folder) as Gradescope results."""
    target, files = Path(args.submission), []
    if target.is_dir():
        files = grade.submission_files(target)
        if len(files) != 1:
            why = ("no submission file (*.jsonl) was handed in" if not files else
                   f"{len(files)} submission files were handed in ({', '.join(f.name for f in files)}); hand in one")
            write_atomic(args.gradescope, json.dumps(empty_results(args.points, why), indent=1) + "\n")
            print(f"Gradescope results written to {args.gradescope}: score 0 ({why})", file=sys.stderr)
            return 0
        target = files[0]
    report = grade.grade_file(target, tasks, method, rules, label)
    results = gradescope_results(report, tasks, args.points)
    write_atomic(args.gradescope, json.dumps(results, indent=1, sort_keys=True) + "\n")
    print(f"Gradescope results written to {args.gradescope}: {results['score']} of {results['max_score']}",
          file=sys.stderr)
    return 0


def _grade_folder(args, tasks, method, rules, label) -> int:
    target = Path(args.submission)
    out = Path(args.out) if args.out else target / "grades"
    roster = read_roster(args.roster) if args.roster else None
    rows, unreadable = grade.grade_folder(target, tasks, out, method, rules, label,
                                          page=lambda report: student_page(report, tasks), roster=roster)
    sys.stdout.write(json.dumps(rows, indent=2, sort_keys=True) + "\n" if args.json
                     else grade.leaderboard_markdown(rows, f"Leaderboard: {label}", _cell_for_stdout()))
    print(f"reports, pages and leaderboard.{{md,csv,html}} written to {out}", file=sys.stderr)
    for reason in unreadable:
        print(f"error: {reason}; it is not on the leaderboard: make it readable and grade again", file=sys.stderr)
    return 1 if unreadable else 0


def _cell_for_stdout():
    """Markdown cells as a terminal should show them (no HTML entities), or escaped when redirected."""
    return pages.plain if sys.stdout.isatty() else pages.md


def _cmd_grade(args) -> int:
    try:
        tasks, method, rules, label = _scope(args)
        if args.planners:
            return _grade_planners(args, tasks, rules, label)
        if not args.submission:
            raise CourseError("give a submission file or folder, or --planners DIR")
        target = Path(args.submission)
        if args.gradescope:
            return _gradescope(args, tasks, method, rules, label)
        if target.is_dir():
            return _grade_folder(args, tasks, method, rules, label)
        report = grade.grade_file(target, tasks, method, rules, label)
        _warn_unparsed(report)
        if args.out:
            grade.write_reports(grade.output_folder(args.out), report, lambda r: student_page(r, tasks))
    except (CourseError, AssignmentError, grade.GradeError, SubmissionError, datagen.DataError,
            evaluate.RunError, llm.LLMError) as err:        # llm: a model for --planners that does not open
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        where = f" {Path(err.filename).name!r}" if err.filename else ""
        print(f"error: cannot read or write{where}: {err.strerror or err}", file=sys.stderr)
        return 1
    sys.stdout.write(grade.render_json(report) if args.json else grade.render_markdown(report, _cell_for_stdout()))
    return 0


def _cmd_export(args) -> int:
    try:
        tasks, method, _, _ = _scope(args)
        if method is None:
            raise CourseError("give --method M: the format whose prompts to export")
        text = grade.export_jsonl(grade.export_tasks(tasks, method, args.demos))
    except (CourseError, AssignmentError, grade.GradeError, datagen.DataError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.out:
        try:
            write_atomic(Path(args.out), text)
        except OSError as err:
            print(f"error: cannot write {args.out}: {err.strerror or err}", file=sys.stderr)
            return 1
        print(f"{text.count(chr(10))} tasks written to {args.out}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def _cmd_assignment(args) -> int:
    try:
        ids = [i.strip() for i in args.tasks.split(",") if i.strip()] if args.tasks is not None else None
        if ids == []:
            raise AssignmentError("--tasks names no task id (give ID,ID,...)")
        tasks = choose_tasks(args.dataset, ids, args.sample, args.seed)
        write_assignment(args.out, make_assignment(tasks, args.method, args.rules))
    except (AssignmentError, datagen.DataError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    sets = sorted({t.dataset for t in tasks}, key=DATASETS.index)
    print(f"{args.out}: {len(tasks)} tasks of {', '.join(sets)}; format {args.method or 'plan lines'}, "
          f"rules {args.rules}")
    return 0


# ---- a folder of plugins -----------------------------------------------------------------------

WORKER_MEMORY = 16 << 30         # address space per plugin worker: room for a model's mmap and torch


def _grade_planners(args, tasks, rules, label) -> int:
    """--planners DIR: each student's plugin file in workers of its own (the per-task timeout, a CPU
    budget and a memory limit), its plans executed here on the tasks as loaded; one row each."""
    folder = Path(args.planners)
    if args.submission or args.gradescope:
        raise CourseError("--planners grades a folder of plugins: give no submission and no --gradescope with it")
    if args.task_timeout is not None and not 0 <= args.task_timeout < 1e9:
        raise CourseError("--task-timeout takes seconds >= 0 (0: none)")
    roster = read_roster(args.roster) if args.roster else None
    if not folder.is_dir():
        raise CourseError(f"--planners {folder.name!r} is not a folder of plugin files (*.py)")
    files = sorted(p for p in folder.iterdir() if p.suffix == ".py" and p.is_file() and not p.is_symlink())
    if not files:
        raise CourseError(f"no plugin files (*.py) in {folder.name!r}")
    out = grade.output_folder(args.out or folder / "grades")
    timeout = plugins.DEFAULT_TIMEOUT if args.task_timeout is None else args.task_timeout
    limits = plugins.Limits(cpu_seconds=int((timeout or plugins.DEFAULT_TIMEOUT) * len(tasks)) + 60,
                            memory_bytes=WORKER_MEMORY)
    backend, reports = [], []
    for path in files:
        report = _plugin_report(path, tasks, rules, label, out, timeout, limits, backend, args)
        grade.write_reports(out, report, lambda r: student_page(r, tasks))
        reports.append(report)
        o = report["summary"]["overall"]
        print(f"{path.name}: SR {grade.percent_text(o['sr'])} %, Exe {grade.percent_text(o['exe'])} %", file=sys.stderr)
    rows = grade.leaderboard(reports, roster)
    grade.write_leaderboard(out, rows, f"Leaderboard: {label} (planners)")
    sys.stdout.write(json.dumps(rows, indent=2, sort_keys=True) + "\n" if args.json
                     else grade.leaderboard_markdown(rows, f"Leaderboard: {label} (planners)", _cell_for_stdout()))
    print(f"reports, pages and leaderboard.{{md,csv,html}} written to {out}", file=sys.stderr)
    return 0


def _plugin_report(path: Path, tasks, rules, label, out: Path, timeout, limits, backend: list, args) -> dict:
    """One plugin's grade report; a plugin that does not load gets every task invalid, with the reason."""
    source = path.read_bytes()
    sha = plugins.hashlib.sha256(source).hexdigest()
    try:
        planner = plugins.PluginPlanner(str(path), timeout=timeout, limits=limits)
    except plugins.PlannerLoadError as err:
        records = [grade.unrun(t, rules, "invalid", f"the plugin did not load: {err}") for t in tasks]
        return {**grade.report_from_run(path.name, sha, len(source), [], tasks, rules, label),
                "summary": grade.summarize(records), "tasks": records,
                "problems": [{"line": None, "code": "load", "message": str(err), "task_id": None}]}
    try:
        if planner.uses_model and not backend:
            backend.append(evaluate.open_model("plugin", args.model, args.adapter))
        run_dir = out / "runs" / path.stem
        evaluate.start_over(run_dir)          # a grading pass is never a resume
        settings = {"method": f"plugin-{path.stem}", "rules": rules, "rule_options": sorted(sim.DEFAULT_OPTIONS[rules]),
                    "tasks": len(tasks), "assignment": label, "plugin": planner.identity}
        records = evaluate.run(tasks, planner, backend[0] if planner.uses_model else None, run_dir, settings,
                               progress=False)
    finally:
        planner.close()
    return grade.report_from_run(path.name, sha, len(source), records, tasks, rules, label)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "grade", help="grade a submission (JSONL: plans or model outputs), a folder of them, or plugins",
        description="Grade a JSONL submission (one {task_id, plan | output} object per line), every *.jsonl "
                    "file in a folder (a page per student and a leaderboard), or a folder of planner plugins "
                    "(--planners). Submissions are read as data, never executed.")
    p.add_argument("submission", nargs="?", help="a .jsonl file, or a folder of them")
    p.add_argument("--dataset", help="indistribution, novelscenes, noveltasks, longtasks, a comma-separated "
                   "list, or all")
    p.add_argument("--assignment", metavar="A.json", help="grade over an assignment's tasks (mldt assignment), "
                   "with its format and rules, instead of --dataset/--method/--rules")
    p.add_argument("--split", default="test", help="dataset split (default: test)")
    p.add_argument("--method", choices=list(grade.OUTPUT_FORMATS), default=None,
                   help="how to parse `output` lines: the method whose output format they hold")
    p.add_argument("--rules", choices=sim.RULE_SETS, default=None, help="executor rules (default: mldt)")
    p.add_argument("--out", default=None, help="folder to write NAME.grade.{json,md,html} into (a folder "
                   "submission: also the leaderboard; default DIR/grades)")
    p.add_argument("--json", action="store_true", help="print the JSON report instead of the Markdown one")
    p.add_argument("--gradescope", metavar="results.json", help="write Gradescope's autograder results for "
                   "one submission (a file, or a folder holding exactly one)")
    p.add_argument("--points", type=float, default=100.0, help="the assignment's points on Gradescope "
                   "(default 100): each task is worth points/K")
    p.add_argument("--roster", metavar="FILE.csv", help="submission file name -> student id, for the gradebook")
    p.add_argument("--planners", metavar="DIR", help="a folder of students' planner plugins (*.py): each runs "
                   "in processes of its own, with --task-timeout and resource limits, and gets its row")
    p.add_argument("--task-timeout", type=float, metavar="S", help=f"with --planners: seconds per task "
                   f"(default {plugins.DEFAULT_TIMEOUT:.0f}; 0: none)")
    p.add_argument("--model", help="with --planners: the model the plugins' calls go to (default: the kit's)")
    p.add_argument("--adapter", help="with --planners: a LoRA adapter for that model")
    p.set_defaults(run=_cmd_grade)

    e = subparsers.add_parser(
        "export", help="write tasks and their prompts as JSONL, for planning outside the kit",
        description="One JSON line per task: id, dataset, goal, min-steps and the prompts the method's "
                    "planner sends (for mldt/mldt-goal, the task-level prompts and the action-level "
                    "template). Plan with any model, then submit the answers as `output` lines to "
                    "`mldt grade --method M`.")
    e.add_argument("--dataset", help="a dataset, a comma-separated list, or all")
    e.add_argument("--assignment", metavar="A.json", help="export an assignment's tasks in its format")
    e.add_argument("--split", default="test", help="dataset split (default: test)")
    e.add_argument("--method", choices=list(grade.OUTPUT_FORMATS))
    e.add_argument("--demos", type=int, default=0, help="retrieved demos per prompt (default 0)")
    e.add_argument("--out", default=None, help="file to write (default: standard output)")
    e.set_defaults(run=_cmd_export)

    a = subparsers.add_parser("assignment", help="write an assignment file: chosen tasks, pinned by checksum",
                              description="Write an assignment: chosen test tasks, the format students submit "
                              "and the rules; `mldt export/grade/eval --assignment A.json` use exactly those tasks.")
    a.add_argument("--dataset", required=True, choices=DATASETS + ("all",))
    which = a.add_mutually_exclusive_group(required=True)
    which.add_argument("--tasks", metavar="ID,...", help="the task ids, comma-separated")
    which.add_argument("--sample", type=int, metavar="K", help="K tasks drawn at random (needs --seed)")
    a.add_argument("--seed", type=int, help="the draw's seed: random.Random(S).sample(sorted ids, K)")
    a.add_argument("--method", choices=METHODS, help="the output format students submit (default: plan lines)")
    a.add_argument("--rules", choices=sim.RULE_SETS, default="mldt")
    a.add_argument("--out", required=True, type=Path, help="the assignment file to write (A.json)")
    a.set_defaults(run=_cmd_assignment)
