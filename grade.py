"""Grading course assignments: submissions, feedback, leaderboards, planner plugins, prompt export.

`mldt grade SUBMISSION --dataset D [--method FORMAT]` grades one JSONL submission, one line per task:

    {"task_id": "...", "plan": ["[walk] <kitchen> (50)", ...]}      VirtualHome script lines, or
    {"task_id": "...", "output": "walk('kitchen(id:50)')\\n..."}     raw model text in a method's format

Each task gets executable, success, goal-condition recall, the first failing step with its error type
and message, and the unmet goal predicates; the summary gives SR, Exe and GCR overall, by dataset
and by min-step bin (report.py's metrics, so grades and runs agree). A task's record is made by
`evaluate.run_task`, which records `mldt eval`'s tasks, so it has a run record's fields. Reports are
JSON and Markdown, byte-identical for the same submission: sorted keys, no timings or timestamps, the
file named by its file name.
Grading a folder writes a leaderboard (Markdown, CSV, HTML) ranked by SR, then Exe. The commands
(`mldt grade`, `mldt export`) are in course.py, with assignments and Gradescope's format.

A submission is untrusted data: it is never executed or imported. It is streamed line by line under
`submission.LIMITS`; every malformed, duplicate, unknown, over-long or badly encoded line gets a message with its
line number and the rest of the file is still graded. A task with no usable line counts as failed
(error type `missing` or `invalid`: not executable, unsuccessful, no goal credit), unlike an empty
plan, which the paper counts as executable.

`plugins.load_planner(spec)` (plugins.py) is different on purpose: it imports a student's planner (FILE.py:Class or
module:Class) and so runs that code with the user's rights.
"""
from __future__ import annotations

import csv
import difflib
import html
import io
import json
import math
import os
import sys
import urllib.parse
from dataclasses import asdict
from pathlib import Path
from typing import Any, Sequence

import datagen
import evaluate
from report import metrics, min_step_bins
import mldt
import pages
import prompts
from kit import write_atomic
from backends.llm import ScriptedBackend
from pages import md, visible
from submission import LIMITS, Entry, Limits, Problem, Submission, SubmissionError, read_submission


# Submission format per method: the prompt level whose answers an `output` holds (where a run-on
# answer is cut: prompts.GOAL_MARKER or prompts.ACTION_MARKER).
OUTPUT_FORMATS = {"embodied": "goal", "react": "goal", "mldt-task": "goal", "mldt": "action",
                  "mldt-goal": "action"}
SINGLE_CALL = ("embodied", "react")


class GradeError(Exception):
    """Grading cannot start (no such file or dataset, bad option); the message says what to do."""


# ----------------------------------------------------------------------------- grading

def _split_answers(text: str, marker: str) -> list[str]:
    """Concatenated answers, one per call: a line starting with `marker` begins the next answer."""
    parts, current = [], []
    for line in text.splitlines():
        if line.strip().startswith(marker):
            parts.append("\n".join(current))
            current = []
        else:
            current.append(line)
    return parts + ["\n".join(current)]


def plan_from_output(parts: Sequence[str], method: str,
                     is_list: bool = False) -> tuple[list[str], list[str], int]:
    """Script lines, dropped lines and the number of lines cut off, from an `output`, parsed as
    `method`'s planner parses its calls (`prompts.read_answer`: stripped, cut, `parse_actions`).

    A list holds one model answer per call, each cut where a run-on answer repeats the prompt (at
    `# key object location:` for goal-level formats, `# task:` for action-level ones). A single string
    is one answer for embodied/react; for mldt-task, mldt and mldt-goal it is the answers of all calls
    concatenated, and those marker lines separate the answers."""
    marker = prompts.GOAL_MARKER if OUTPUT_FORMATS[method] == "goal" else prompts.ACTION_MARKER
    answers = parts if is_list or method in SINGLE_CALL else \
        [answer for part in parts for answer in _split_answers(part, marker)]
    plan: list[str] = []
    dropped: list[str] = []
    cut = 0
    for answer in answers:
        read = prompts.read_answer(answer, marker, prompts.parse_actions)
        plan += read.parsed
        dropped += read.dropped
        cut += sum(1 for line in read.cut.split("\n") if line.strip())
    return plan, dropped, cut


class _Submitted:
    """A planner whose plan is a submission's, so that grading records each task through
    `evaluate.run_task`, as `mldt eval` does: one record shape for runs and grades."""

    name = "submission"

    def __init__(self, plan: list[str], dropped: list[str]):
        self._result = mldt.PlanResult(plan=plan, dropped=dropped)

    def plan(self, task, backend) -> mldt.PlanResult:
        return self._result


def _record(task, rules: str, status: str, line: int | None, kind: str | None, plan: list[str],
            dropped: list[str], cut: int = 0) -> dict:
    """`evaluate.run_task`'s record of `plan` on the task (no timings: a grade is deterministic),
    plus how the submission gave it: status, line, kind and the lines cut off a run-on answer, and
    each goal key as the prompt writes it (`goal_labels`), for the feedback."""
    record = evaluate.comparable(evaluate.run_task(task, _Submitted(plan, dropped), None, rules))
    return {**record, "status": status, "line": line, "kind": kind, "cut_lines": cut,
            "goal_labels": goal_labels(task)}


def goal_labels(task) -> dict[str, str]:
    """Goal key -> its prompt form (`inside_waterglass_dishwasher(id:35)`), for every key of the task."""
    return {key: prompts.goal_label(task.scene, key) for key in sorted(task.goal)}


def unrun(task, rules: str, status: str, message: str, line: int | None = None,
           kind: str | None = None) -> dict:
    """The record of a task that was not executed, missing or invalid: no plan, not executable,
    every goal condition unmet, in goal order as sim.execute lists them (as PROMPT_TOO_LONG in
    evaluate.run_task, but with no goal credit)."""
    goal = {k: [0, int(c)] for k, c in sorted(task.goal.items())}
    record = _record(task, rules, status, line, kind, plan=[], dropped=[])
    record.update(executable=False, success=False, steps_run=0, failed_step=None, error_type=status,
                  message=message, gcr=0.0, unmet=[k for k, c in task.goal.items() if int(c) > 0],
                  goal_status=goal)
    return record


def grade_entry(task, entry: Entry, method: str | None, rules: str = "mldt",
                limits: Limits = LIMITS) -> dict:
    """Execute one submission line on its task; the task's record."""
    kind = "plan" if entry.plan is not None else "output"
    cut = 0
    if entry.plan is not None:
        plan, dropped = list(entry.plan), []
    elif method is None:
        return unrun(task, rules, "invalid", 'the line holds "output": grade with --method FORMAT '
                      f'({", ".join(OUTPUT_FORMATS)}) to say how to parse it', entry.line, kind)
    else:
        plan, dropped, cut = plan_from_output(entry.output, method, entry.output_is_list)
        if len(plan) > limits.plan_steps:
            return unrun(task, rules, "invalid", f"the output parses to {len(plan)} steps (the limit is "
                          f"{limits.plan_steps})", entry.line, kind)
        longest = max(plan, key=len, default="")
        if len(longest) > limits.step_chars:
            return unrun(task, rules, "invalid", f"the output parses to a step of {len(longest)} "
                          f"characters (the limit is {limits.step_chars})", entry.line, kind)
    return _record(task, rules, "graded", entry.line, kind, plan, dropped, cut)


# Closest-id suggestions for the first this many unknown ids of a file only: each costs a scan of
# every known id (a file of 10,000 near misses took 43 s before this cap).
SUGGESTED_IDS = 20


def _did_you_mean(task_id: str, known: set[str]) -> str:
    lowered = task_id.lower()
    if lowered != task_id and lowered in known:
        return f"; task ids are lower case: {lowered!r}"
    prefix = lowered.rsplit("-", 1)[0]
    if prefix in datagen.DATASETS and not any(k.startswith(prefix + "-") for k in known):
        return f"; it is a task of {prefix}, which is not among the sets graded"
    close = difflib.get_close_matches(task_id, sorted(known), n=3)
    close.sort(key=lambda k: (-difflib.SequenceMatcher(None, task_id, k).ratio(), k))
    return f"; did you mean {' or '.join(repr(k) for k in close)}?" if close else ""


def _match(submission: Submission, tasks: Sequence) -> tuple[dict[str, Entry], list[Problem]]:
    """The first valid line of each task; unknown and duplicate lines become problems."""
    known = {t.task_id for t in tasks}
    chosen: dict[str, Entry] = {}
    problems = list(submission.problems)
    unknown = 0
    for entry in submission.entries:
        if entry.task_id not in known:
            unknown += 1
            hint = _did_you_mean(entry.task_id, known) if unknown <= SUGGESTED_IDS else ""
            problems.append(Problem(entry.line, "unknown_task", f"task id {entry.task_id[:80]!r} is not "
                                    f"among the tasks graded{hint}; ignored"))
        elif entry.task_id in chosen:
            problems.append(Problem(entry.line, "duplicate", f"task {entry.task_id!r} already appears on "
                                    f"line {chosen[entry.task_id].line}; the first one is graded, this "
                                    f"one ignored", entry.task_id))
        else:
            chosen[entry.task_id] = entry
    problems.sort(key=lambda p: (p.line is not None, p.line or 0, p.code))
    return chosen, problems


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return None if math.isnan(value) or math.isinf(value) else round(value, 4)
    return value


def summary_row(records: Sequence[dict]) -> dict:
    """SR, Exe and GCR (report.metrics' definitions, percent) plus how many tasks were graded,
    missing or invalid, and tasks per error type."""
    m = metrics(records)
    row = {k: _finite(m[k]) for k in ("n", "success", "executable", "sr", "exe", "gcr", "gcr_mean")}
    row["errors"] = m["errors"]
    for status in ("graded", "missing", "invalid"):
        row[status] = sum(r["status"] == status for r in records)
    return row


def summarize(records: Sequence[dict]) -> dict:
    datasets = list(dict.fromkeys(r["dataset"] for r in records))
    bins = [{"bin": label, **summary_row(inside)} for label, _, inside in min_step_bins(records)]
    return {"overall": summary_row(records),
            "by_dataset": {d: summary_row([r for r in records if r["dataset"] == d]) for d in datasets},
            "by_min_steps": bins}


def grade(submission: Submission, tasks: Sequence, method: str | None = None, rules: str = "mldt",
          dataset: str = "", limits: Limits = LIMITS) -> dict:
    """The report of a submission on `tasks` (every task is graded, in task order)."""
    if method is not None and method not in OUTPUT_FORMATS:
        raise GradeError(f"unknown --method {method!r}; choose one of {', '.join(OUTPUT_FORMATS)}")
    chosen, problems = _match(submission, tasks)
    rejected: dict[str, Problem] = {}
    for problem in problems:
        if problem.task_id and problem.task_id not in chosen:
            rejected.setdefault(problem.task_id, problem)
    records = []
    for task in tasks:
        entry = chosen.get(task.task_id)
        if entry is not None:
            records.append(grade_entry(task, entry, method, rules, limits))
        elif task.task_id in rejected:
            bad = rejected[task.task_id]
            records.append(unrun(task, rules, "invalid", f"line {bad.line}: {bad.message}", bad.line))
        else:
            records.append(unrun(task, rules, "missing", "no line for this task in the submission"))
    if submission.bytes_read == 0:
        problems.append(Problem(None, "empty", "the file is empty: no line to grade, so every task counts as "
                                "missing"))
    if method is None and any(r["kind"] == "output" for r in records):
        problems.append(Problem(None, "method", 'lines hold "output" but no --method was given; those '
                                f'tasks count as invalid (choose one of {", ".join(OUTPUT_FORMATS)})'))
    return {"submission": submission.name, "sha256": submission.sha256, "bytes": submission.bytes_read,
            "dataset": dataset, "method": method, "rules": rules, "limits": asdict(limits),
            "problems": [p.to_json() for p in problems], "summary": summarize(records),
            "tasks": records}


# ----------------------------------------------------------------------------- rendering

def percent_text(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def result_text(rec: dict) -> str:
    """A task record's outcome in words: success, empty plan, failed at step K of N, not run ..."""
    if rec["status"] != "graded":
        return rec["status"]
    if rec["success"]:
        return "success"
    if rec["executable"] and not rec["plan"]:
        return "empty plan: " + ("the output has no action lines" if rec["kind"] == "output" else "no steps to run")
    if rec["executable"]:
        return "executable, goal not reached"
    if rec["failed_step"] is None:          # no plan ran: a plugin's fault (planner_error, timeout)
        return f"not run: {rec['error_type']}"
    return f"failed at step {rec['failed_step'] + 1} of {len(rec['plan'])}"


def failed_line(rec: dict) -> str:
    """The plan line a record failed at ('' when none)."""
    failed, plan = rec["failed_step"], rec["plan"]
    return plan[failed] if failed is not None and failed < len(plan) else ""


def _dropped_sample(rec: dict) -> list[str]:
    """Up to three dropped lines worth showing: comments and the `def task():` line are not."""
    return [d[:120] for d in rec["dropped"] if not d.startswith("#") and d != "def task():"][:3]


def unmet_text(goal_status: dict, labels: dict[str, str]) -> str:
    """Unmet goals in the prompt's form with met/required: `inside_waterglass_dishwasher(id:35): 0/3`
    (a key without a label, as in a report written before labels, as the key)."""
    return ", ".join(f"{labels.get(k, k)}: {m}/{r}" for k, (m, r) in goal_status.items() if m < r)


def render_markdown(report: dict, cell=md) -> str:
    """The report as Markdown; `cell` makes untrusted text safe for a table cell (pages.md for a .md
    file, pages.plain for a terminal, which shows no HTML entities or escapes)."""
    s = report["summary"]
    out = [f"# Grade: {cell(report['submission'], 120)}", "",
           f"- dataset: {cell(report['dataset'] or '-')}, {s['overall']['n']} tasks; rules `{report['rules']}`",
           f"- output format: {cell(report['method'] or 'none given (plan lines only)')}",
           f"- file: {report['bytes']} bytes, sha256 `{report['sha256']}`", "",
           "## Summary", "",
           "| set | tasks | SR % | Exe % | GCR % | graded | missing | invalid |",
           "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, row in [("all", s["overall"]), *s["by_dataset"].items()]:
        out.append(f"| {cell(name)} | {row['n']} | {percent_text(row['sr'])} | {percent_text(row['exe'])} | {percent_text(row['gcr'])} "
                   f"| {row['graded']} | {row['missing']} | {row['invalid']} |")
    out += ["", "By min-steps (the shortest plan's length):", "",
            "| min steps | tasks | SR % | Exe % | GCR % |", "| --- | ---: | ---: | ---: | ---: |"]
    out += [f"| {b['bin']} | {b['n']} | {percent_text(b['sr'])} | {percent_text(b['exe'])} | {percent_text(b['gcr'])} |"
            for b in s["by_min_steps"]]
    errors = s["overall"]["errors"]
    if errors:
        out += ["", "Tasks that did not execute, by error type: "
                + ", ".join(f"{cell(k)} {v}" for k, v in errors.items()) + "."]
    out += ["", f"## Problems in the file ({len(report['problems'])})", ""]
    if report["problems"]:
        out += ["| line | problem |", "| ---: | --- |"]
        out += [f"| {p['line'] if p['line'] is not None else '-'} | {cell(p['message'], 400)} |"
                for p in report["problems"]]
    else:
        out.append("None.")
    out += ["", "## Tasks", "",
            "GCR is goal-condition recall; a failing step is numbered from 1; GCR and unmet goals "
            "are read in the state where execution stopped.", "",
            "| task | set | min steps | result | GCR % | failing step | error | message | unmet goals (met/required) |",
            "| --- | --- | ---: | --- | ---: | --- | --- | --- | --- |"]
    for rec in report["tasks"]:
        step = cell(failed_line(rec), 120)
        notes = [rec["message"] or "", f"({rec['detail']})" if rec.get("detail") else ""]
        if rec["dropped"] and rec["kind"] == "output":
            shown = "; ".join(_dropped_sample(rec))
            notes.append(f"({len(rec['dropped'])} output lines were not actions"
                         + (f", e.g. {shown})" if shown else ", comments only)"))
        if rec.get("name_mismatches"):
            shown = ", ".join(f"step {i + 1} names <{name}> but node {nid} is <{cls}>"
                              for i, name, nid, cls in rec["name_mismatches"][:3])
            notes.append(f"(run by id alone, as the paper's code does: {shown})")
        if rec["cut_lines"]:
            notes.append(f"({rec['cut_lines']} lines after a repeated prompt line were cut off, as the "
                         f"planner cuts a run-on answer)")
        note = " ".join(n for n in notes if n)
        out.append(f"| {cell(rec['task_id'], 80)} | {cell(rec['dataset'])} | {rec['min_steps']} "
                   f"| {result_text(rec)} | {100 * rec['gcr']:.1f} | {step} | {cell(rec['error_type'] or '')} "
                   f"| {cell(note, 500)} | {cell(unmet_text(rec['goal_status'], rec.get('goal_labels', {})))} |")
    return "\n".join(out) + "\n"


def render_json(report: dict) -> str:
    return json.dumps(report, sort_keys=True, indent=1, ensure_ascii=True) + "\n"


# ----------------------------------------------------------------------------- leaderboards

def leaderboard(reports: Sequence[dict], roster: dict[str, str] | None = None) -> list[dict]:
    """Rows ranked by SR, then Exe (ties share a rank; name order within a tie), each with its
    per-set figures and, given a roster (file name -> student id), the student's id."""
    rows = []
    for rep in reports:
        o = rep["summary"]["overall"]
        rows.append({"submission": rep["submission"], "tasks": o["n"], "sr": o["sr"] or 0.0,
                     "exe": o["exe"] or 0.0, "gcr": o["gcr"], "graded": o["graded"],
                     "missing": o["missing"], "invalid": o["invalid"],
                     "problems": len(rep["problems"]), "sha256": rep["sha256"],
                     "by_set": {d: {k: row[k] for k in ("sr", "exe", "gcr")}
                                for d, row in rep["summary"]["by_dataset"].items()}})
        if roster is not None:
            rows[-1]["student_id"] = roster.get(rep["submission"], "")
    rows.sort(key=lambda r: (-r["sr"], -r["exe"], r["submission"]))
    for i, row in enumerate(rows):
        same = i and (row["sr"], row["exe"]) == (rows[i - 1]["sr"], rows[i - 1]["exe"])
        row["rank"] = rows[i - 1]["rank"] if same else i + 1
    return rows


LEADERBOARD_COLUMNS = ("rank", "submission", "sr", "exe", "gcr", "tasks", "graded", "missing",
                       "invalid", "problems", "sha256")
_HEADINGS = {"sr": "SR %", "exe": "Exe %", "gcr": "GCR %"}
_TEXT_COLUMNS = ("submission", "student_id", "sha256")


def _cell(row: dict, key: str) -> str:
    return percent_text(row[key]) if key in _HEADINGS else str(row[key])


def _columns(rows: Sequence[dict]) -> tuple[str, ...]:
    return LEADERBOARD_COLUMNS[:2] + (("student_id",) if rows and "student_id" in rows[0] else ()) \
        + LEADERBOARD_COLUMNS[2:]


def leaderboard_markdown(rows: Sequence[dict], title: str, cell=md) -> str:
    cols = _columns(rows)[:-1]
    out = [f"# {cell(title)}", "", "Ranked by SR, then Exe.", "",
           "| " + " | ".join(_HEADINGS.get(c, c) for c in cols) + " |",
           "| " + " | ".join("---" if c in _TEXT_COLUMNS else "---:" for c in cols) + " |"]
    out += ["| " + " | ".join(cell(_cell(r, c), 120) for c in cols) + " |" for r in rows]
    return "\n".join(out) + "\n"


def leaderboard_csv(rows: Sequence[dict]) -> str:
    """The gradebook: the leaderboard's columns, then SR, Exe and GCR of each set graded."""
    def safe(text: str) -> str:      # a spreadsheet would run a cell starting like a formula
        text = visible(text, 200)
        return "'" + text if text[:1] in ("=", "+", "-", "@") else text
    sets = list(dict.fromkeys(d for row in rows for d in row["by_set"]))
    per_set = [(d, k) for d in sets for k in ("sr", "exe", "gcr")]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(_columns(rows) + tuple(f"{d}_{k}" for d, k in per_set))
    for row in rows:
        writer.writerow([safe(row[c]) if c in ("submission", "student_id") else _cell(row, c) for c in _columns(rows)]
                        + [percent_text(row["by_set"].get(d, {}).get(k)) for d, k in per_set])
    return buffer.getvalue()


def page_name(submission: str) -> str:
    """The file name of a submission's own page beside the leaderboard."""
    return f"{Path(submission).stem}.grade.html"


def leaderboard_html(rows: Sequence[dict], title: str) -> str:
    """The leaderboard page: every name links to its own page (page_name), numbers right-aligned."""
    cols = _columns(rows)[:-1]
    numeric = ' class="n"'
    head = "".join(f"<th{'' if c in _TEXT_COLUMNS else numeric}>{html.escape(_HEADINGS.get(c, c))}</th>" for c in cols)

    def td(row, c):
        if c == "submission":
            link = urllib.parse.quote(page_name(row["submission"]))
            return f'<td><a href="{link}">{pages.html_text(row[c], 120)}</a></td>'
        return f"<td{'' if c in _TEXT_COLUMNS else numeric}>{pages.html_text(_cell(row, c), 120)}</td>"
    body = "".join("<tr>" + "".join(td(r, c) for c in cols) + "</tr>\n" for r in rows)
    note = ('<p class="note">Ranked by SR, then Exe (ties share a rank); a name opens its page. SR: tasks whose '
            "goal was reached; Exe: tasks whose plan ran without a failing step (an empty plan counts); GCR: goal "
            "conditions met over all goal conditions. Missing and invalid tasks count as failed.</p>")
    return pages.html_page(title, f"{note}\n<table>\n<tr>{head}</tr>\n{body}</table>")


# ----------------------------------------------------------------------------- files and datasets

def load_dataset(spec: str, split: str = "test") -> list:
    """Tasks of one dataset, a comma-separated list of them, or `all` (the four test sets)."""
    names = list(datagen.DATASETS) if spec == "all" else list(dict.fromkeys(n.strip() for n in spec.split(",")
                                                                               if n.strip()))
    unknown = [n for n in names if n not in datagen.DATASETS]
    if unknown or not names:
        raise GradeError(f"unknown dataset {', '.join(unknown) or spec!r}; choose from "
                         f"{', '.join(datagen.DATASETS)} or all")
    try:
        tasks = [t for n in names for t in datagen.load_tasks(n, split)]
    except (FileNotFoundError, ValueError) as err:
        raise GradeError(f"cannot load dataset {spec!r} (split {split!r}): {err}") from None
    seen: set[str] = set()
    for t in tasks:
        if t.task_id in seen:
            raise GradeError(f"task id {t.task_id!r} occurs in more than one dataset; grade them one by one")
        seen.add(t.task_id)
    return tasks


def output_folder(out: str | os.PathLike) -> Path:
    """`out`, refused when it is a symbolic link: a link inside a student's folder must not take the
    reports (and a leaderboard) anywhere else."""
    out = Path(out)
    if out.is_symlink():
        raise GradeError(f"the output folder {out.name!r} is a symbolic link; reports are never written "
                         f"through a link: remove it, or give --out a real folder")
    return out


def report_from_run(name: str, sha256: str, size: int, records: Sequence[dict], tasks: Sequence,
                    rules: str = "mldt", dataset: str = "") -> dict:
    """A grade report of a plugin's run (`mldt grade --planners`): each task's plan, as the worker
    returned it, executed here again on the task as loaded; a plugin's fault (planner_error, timeout,
    prompt_too_long) leaves the task unrun, with the run's message."""
    by_id = {r["task_id"]: r for r in records}
    graded = []
    for task in tasks:
        run = by_id.get(task.task_id)
        if run is None:
            graded.append(unrun(task, rules, "missing", "the planner did not plan this task"))
        elif run["error_type"] in evaluate.PLANNER_FAULTS:
            rec = unrun(task, rules, "graded", run["message"] or run["error_type"])
            graded.append({**rec, "error_type": run["error_type"]})
        else:
            graded.append(_record(task, rules, "graded", None, "plan", list(run["plan"]), list(run["dropped"])))
    return {"submission": name, "sha256": sha256, "bytes": size, "dataset": dataset, "method": None,
            "rules": rules, "limits": asdict(LIMITS), "problems": [], "summary": summarize(graded), "tasks": graded}


def grade_file(path: str | os.PathLike, tasks: Sequence, method: str | None = None, rules: str = "mldt",
               dataset: str = "", limits: Limits = LIMITS) -> dict:
    return grade(read_submission(path, limits), tasks, method, rules, dataset, limits)


def submission_files(folder: str | os.PathLike) -> list[Path]:
    """The `*.jsonl` files of `folder` (not its subfolders), sorted; every other entry that looks
    meant as a submission (a link, a folder, `.json`, `.JSONL`, `.jsonl.txt`, a bare `.jsonl`) is
    skipped with a note saying how to have it graded."""
    files = []
    for path in sorted(Path(folder).iterdir()):
        name, lowered = path.name, path.name.lower()
        if not (lowered.endswith((".jsonl", ".json", ".jsonl.txt", ".json.txt"))):
            continue
        skip = ("a symbolic link (copy the file itself to grade it)" if path.is_symlink() else
                "not a regular file" if not path.is_file() else
                "no name before .jsonl (rename it NAME.jsonl)" if name == ".jsonl" else
                None if name.endswith(".jsonl") else
                f"submissions are *.jsonl files (rename it {name.split('.')[0] or 'NAME'}.jsonl to grade it)")
        if skip:
            print(f"note: skipping {name!r}: {skip}", file=sys.stderr)
        else:
            files.append(path)
    return files


def grade_folder(folder: str | os.PathLike, tasks: Sequence, out: str | os.PathLike, method: str | None = None,
                 rules: str = "mldt", dataset: str = "", limits: Limits = LIMITS, page=None,
                 roster: dict[str, str] | None = None) -> tuple[list[dict], list[str]]:
    """Grade every submission file of `folder` (submission_files), write each report (JSON, Markdown,
    and `page(report)` as NAME.grade.html where given) and the leaderboard into `out`; the leaderboard
    rows, and why each file that could not be read (and is not on the leaderboard) was left out.
    `out` must not be a symbolic link."""
    folder, out = Path(folder), output_folder(out)
    files = submission_files(folder)
    if not files:
        raise GradeError(f"no *.jsonl submissions in folder {folder.name!r}")
    reports, unreadable = [], []
    for path in files:
        try:
            report = grade_file(path, tasks, method, rules, dataset, limits)
        except SubmissionError as err:          # one unreadable file must not stop the class's grading
            unreadable.append(str(err))
            continue
        except GradeError:
            raise
        except Exception as err:                # nor one that trips a bug of the kit's
            unreadable.append(f"grading {path.name!r} failed: {type(err).__name__}: {visible(err, 200)} "
                              f"(a bug in the kit: please report it with the file)")
            continue
        write_reports(out, report, page)
        reports.append(report)
    rows = leaderboard(reports, roster)
    title = f"Leaderboard: {dataset}" + (f" ({method} outputs)" if method else "")
    write_leaderboard(out, rows, title)
    return rows, unreadable


def write_reports(out: Path, report: dict, page=None) -> None:
    """NAME.grade.json and NAME.grade.md (and NAME.grade.html from `page(report)`) in `out`."""
    stem = Path(report["submission"]).stem
    write_atomic(out / f"{stem}.grade.json", render_json(report))
    write_atomic(out / f"{stem}.grade.md", render_markdown(report))
    if page is not None:
        write_atomic(out / page_name(report["submission"]), page(report))


def write_leaderboard(out: Path, rows: Sequence[dict], title: str) -> None:
    write_atomic(out / "leaderboard.md", leaderboard_markdown(rows, title))
    write_atomic(out / "leaderboard.csv", leaderboard_csv(rows))
    write_atomic(out / "leaderboard.html", leaderboard_html(rows, title))


# ----------------------------------------------------------------------------- export

def export_tasks(tasks: Sequence, method: str, demos: int = 0) -> list[dict]:
    """Each task with the prompts `method`'s planner sends first, rendered by that planner itself
    (asked through a backend that answers nothing), for students who plan outside the kit.

    For mldt and mldt-goal only the task-level prompts are known ahead; the action-level prompt of
    each subtask is `action_prompt` with `{subtask}` replaced (demos would depend on the subtask, so
    those two methods export with demos=0 only)."""
    if method not in OUTPUT_FORMATS:
        raise GradeError(f"unknown --method {method!r}; choose one of {', '.join(OUTPUT_FORMATS)}")
    if demos < 0:
        raise GradeError(f"--demos {demos}: give the number of retrieved demos per prompt, 0 or more")
    if demos and OUTPUT_FORMATS[method] == "action":
        raise GradeError(f"{method} with demos: its action-level prompts retrieve demos for each subtask "
                         f"the model writes, so they cannot be exported ahead; export with --demos 0, "
                         f"or write a planner plugin (mldt eval --planner)")
    planner = mldt.make_planner(method, demos=demos)
    rows = []
    for task in tasks:
        result = planner.plan(task, ScriptedBackend({}, default=""))
        row = {"task_id": task.task_id, "dataset": task.dataset, "min_steps": task.min_steps,
               "method": method, "demos": demos, "goal": dict(sorted(task.goal.items())),
               "prompts": [{"level": o["level"], "prompt": o["prompt"], "stop": list(mldt.STOP[o["level"]])}
                           for o in result.outputs]}
        if OUTPUT_FORMATS[method] == "action":
            row["action_prompt"] = prompts.action_header() + prompts.action_body("{subtask}")
            row["action_stop"] = list(mldt.STOP["action"])
        rows.append(row)
    return rows


def export_jsonl(rows: Sequence[dict]) -> str:
    return "".join(json.dumps(row, sort_keys=True, ensure_ascii=False) + "\n" for row in rows)


# ----------------------------------------------------------------------------- command line
