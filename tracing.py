"""`mldt trace`: a plan read step by step, to see why it failed.

    mldt trace FILE --task ID [--rules R] [--method M] [--oracle] [--html OUT]

FILE is a submission (what `mldt grade` reads), an eval run's `records.jsonl`, or a grade JSON (what
`mldt grade --out` writes). Each task's plan runs again in the executor with a `Recorder` as the
observer of `sim.execute`, so the trace shows what the executor did and holds no second copy of its
rules. At each step: the line and ok or FAIL, the agent's room, what each hand holds, what the agent is
close to, the goal conditions met so far, and what the step changed. At the failing step: each
argument object's states and containers, the executor's `detail` as a hint, and the unmet goals in
the prompt's own form. Flagged: name/id mismatches, empty plans, tasks never run. `--oracle` puts the
oracle's plan beside the student's; `--html OUT` writes one self-contained page with a row per task
that opens into its step table. Without `--task`, every task of the file: one line each (the page has
them all). All text from the file is made inert (pages.py) before it is shown.
"""
from __future__ import annotations

import difflib
import functools
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import evaluate
import grade
import oracle
import pages
import rules
import sim
from kit import DATASETS, write_atomic
from pages import html_text, visible
from submission import SubmissionError, read_submission

CLOSE_SHOWN = 3              # objects named in a step's "close to" (the rest are counted)
HEAD_BYTES = 1 << 20         # the first line read to tell a records file from a submission
GRADE_BYTES = 256 << 20      # a larger file is not read whole as a grade JSON


class TraceError(Exception):
    """The trace cannot be made as asked (no such file or task, output without --method)."""


# ----------------------------------------------------------------------------- the observer

@dataclass
class StepView:
    """What a person reads at one step, in the state after it (a failed step changes nothing)."""
    index: int
    line: str
    step: object                  # sim.Step, or sim.ScriptError for a line that does not parse
    error: tuple | None           # (error type, message) of a failed step
    room: str
    hands: dict[str, str]         # "right"/"left" -> what it holds
    close: list[str]
    met: int
    total: int
    added: list[str] = field(default_factory=list)      # edges the step added, CLOSE ones counted
    removed: list[str] = field(default_factory=list)
    states: list[str] = field(default_factory=list)     # `cabinet(51) CLOSED -> OPEN`
    close_changes: tuple[int, int] = (0, 0)             # CLOSE edges added, removed

    @property
    def changed(self) -> bool:
        return bool(self.added or self.removed or self.states or any(self.close_changes))


class Recorder:
    """The observer `sim.execute(..., observer=)` tells about each line: keeps a StepView per line,
    read from the executor's own state, and that state (`state`, the one where execution stopped)."""

    def __init__(self, goal: dict):
        self.goal, self.steps, self.state = goal, [], None

    def start(self, st: rules.State) -> None:
        self.state, self._nodes = st, st.scene.node_ids()
        self._edges, self._node_states = self._snapshot(st)

    def step(self, index: int, line, step, failure, st: rules.State) -> None:
        view = _view(st, index, line, step, failure, self.goal)
        if failure is None:
            edges, states = self._snapshot(st)
            _changes(st, view, self._edges, edges, self._node_states, states)
            self._edges, self._node_states = edges, states
        self.steps.append(view)

    def _snapshot(self, st: rules.State) -> tuple[set, dict]:
        return set(st.edges()), {n: st.states(n) for n in self._nodes}


def _view(st: rules.State, index: int, line, step, failure, goal: dict) -> StepView:
    held = set(st.held())
    close = [rules.short_name(st, n) for n in st.targets(st.char, "CLOSE")
             if n != st.char and n not in held and "BODY_PART" not in st.props(n)]
    hands = {side: ", ".join(rules.short_name(st, n) for n in st.targets(st.char, rel)) or "-"
             for side, rel in (("right", "HOLDS_RH"), ("left", "HOLDS_LH"))}
    status = sim.check_goal(st, goal)
    room = st.room_of(st.char)
    return StepView(index, str(line), step, failure, rules.short_name(st, room) if room is not None else "-",
                    hands, close, sum(min(m, n) for m, n in status.values()), sum(n for _, n in status.values()))


def _changes(st, view: StepView, old_edges: set, new_edges: set, old_states: dict, new_states: dict) -> None:
    name = lambda n: rules.short_name(st, n)      # noqa: E731
    for edges, out in ((new_edges - old_edges, view.added), (old_edges - new_edges, view.removed)):
        out += sorted(f"{name(s)} {rel} {name(d)}" for s, rel, d in edges if rel != "CLOSE")
    view.close_changes = (sum(e[1] == "CLOSE" for e in new_edges - old_edges),
                          sum(e[1] == "CLOSE" for e in old_edges - new_edges))
    for node, now in new_states.items():
        before = old_states[node]
        if now is not before and now != before:
            view.states.append(f"{name(node)} {'/'.join(sorted(before - now)) or '-'} -> "
                               f"{'/'.join(sorted(now - before)) or '-'}")


# ----------------------------------------------------------------------------- one task's trace

@dataclass
class Trace:
    task: sim.Task
    plan: list[str]
    rules: str
    options: list[str]
    source: str                   # where the plan came from: `line 3`, `record`, ...
    execution: sim.Execution
    steps: list[StepView]
    objects: list[str]            # the failing step's arguments: states and containers
    unmet: str                    # unmet goals in the prompt's form, met/required
    flags: list[str]
    not_run: str | None           # why the plan's later lines did not run
    unrun: str | None = None      # why the task was never executed (a missing line, a planner error)
    oracle: list[str] | None = None
    oracle_error: str | None = None

    @property
    def result(self) -> str:
        ex = self.execution
        if self.unrun:
            return "not run"
        if ex.success:
            return "success"
        if not ex.executable:
            return f"failed at step {ex.failed_step + 1} of {len(self.plan)}: {ex.error_type}"
        return "empty plan, goal not reached" if not self.plan else "executable, goal not reached"


def trace_plan(task: sim.Task, plan: list[str], rule_set: str = "mldt", options=None) -> tuple[sim.Execution, Recorder]:
    """Execute `plan` as evaluation does (stop at the goal), observed."""
    recorder = Recorder(task.goal)
    options = _options(rule_set, options)
    execution = sim.execute(task.scene, list(plan), task.goal, rules=rule_set, options=options, observer=recorder)
    return execution, recorder


def _options(rule_set: str, options) -> list[str]:
    return sorted(sim.DEFAULT_OPTIONS[rule_set] if options is None else options)


def chain(st: rules.State, node: int) -> str:
    """`plate(80) inside cabinet(51) [CLOSED] inside livingroom(50)`: a node, its states and its
    containers or supports up to the room (the non-room INSIDE parent first, as sim's location_of)."""
    def label(n):
        states = sorted(st.states(n))
        return rules.short_name(st, n) + (f" [{', '.join(states)}]" if states else "")
    parts, seen = [label(node)], {node}
    if st.holding(node):
        parts.append("held by the agent")
    while True:
        up = next(((word, p) for rel, word in (("INSIDE", "inside"), ("ON", "on"))
                   for p in st.targets(node, rel) if not st.is_room(p)), None)
        if up is None or up[1] in seen:
            room = st.room_of(node)
            if room is not None and room != node:
                parts.append(f"inside {label(room)}")
            return " ".join(parts)
        parts.append(f"{up[0]} {label(up[1])}")
        seen.add(up[1])
        node = up[1]


def build(task: sim.Task, record: dict, rule_set: str, options, source: str, with_oracle: bool = False) -> Trace:
    """The trace of a record's plan (a grade's, an eval run's, a submission line's) on its task."""
    plan = [str(line) for line in record["plan"]] if isinstance(record.get("plan"), list) else []
    unrun = _unrun_reason(record)
    execution, recorder = trace_plan(task, [] if unrun else plan, rule_set, options)
    steps = [] if unrun else recorder.steps
    st = recorder.state
    objects = []
    if execution.failed_step is not None and isinstance(steps[-1].step, sim.Step):
        objects = [chain(st, nid) for _, nid in steps[-1].step.args if task.scene.has_node(nid)]
    trace = Trace(task, plan, rule_set, _options(rule_set, options), source,
                  execution, steps, objects, grade.unmet_text(execution.goal_status, grade.goal_labels(task)),
                  _flags(record, plan, execution, rule_set, unrun), None if unrun else _not_run(plan, execution, steps),
                  unrun)
    if with_oracle:
        try:
            trace.oracle = oracle.oracle_plan(task.scene, task.goal)
        except sim.OracleError as err:
            trace.oracle_error = str(err)
    return trace


def _unrun_reason(record: dict) -> str | None:
    """Why a record's task was never executed (missing or invalid line, planner error, prompt too
    long, timeout), or None."""
    status, etype = record.get("status"), record.get("error_type")
    if status in ("missing", "invalid"):
        return f"{status}: {record.get('message')}"
    if etype and etype not in sim.ERROR_TYPES:
        return f"{etype}: {record.get('message')}"
    return None


def _flags(record: dict, plan: list[str], execution: sim.Execution, rule_set: str, unrun: str | None) -> list[str]:
    if unrun:
        return [f"not run: {unrun}"]
    flags = [f"step {i + 1} names <{name}>, but node {nid} is <{cls}>: the {rule_set} rules ran it by id"
             for i, name, nid, cls in execution.name_mismatches]
    if not plan:
        flags.append("empty plan: " + ("the output has no action lines for this task" if record.get("kind") == "output"
                                       else "the plan has no lines for this task"))
    given = record.get("dropped") if isinstance(record.get("dropped"), list) else []
    dropped = [d for d in given if not str(d).startswith("#")]
    if dropped:
        flags.append(f"{len(given)} output lines were not actions, e.g. "
                     + "; ".join(str(d)[:80] for d in dropped[:2]))
    said = (record.get("success"), record.get("executable"), record.get("failed_step"))
    now = (execution.success, execution.executable, execution.failed_step)
    if said[0] is not None and said != now:
        flags.append(f"the record says success={said[0]}, executable={said[1]}, failed_step={said[2]}; "
                     f"executed here: {now[0]}, {now[1]}, {now[2]} (another kit version, or other rules)")
    return flags


def _not_run(plan: list[str], execution: sim.Execution, steps: list[StepView]) -> str | None:
    later = len(plan) - len(steps)
    if later <= 0:
        return None
    lines = "the line" if later == 1 else f"the {later} lines"
    if execution.failed_step is not None:
        return f"{lines} after the failing step {'was' if later == 1 else 'were'} not run"
    if execution.success:
        return f"the goal held after step {len(steps)}: {lines} after it {'was' if later == 1 else 'were'} not run"
    return f"{lines} past the episode's {sim.MAX_EPISODE_LENGTH} steps {'was' if later == 1 else 'were'} not run"


# ----------------------------------------------------------------------------- reading the file

@dataclass
class Source:
    """The records of one FILE, by task id, and the rules each was scored with."""
    kind: str                     # submission | records | grade
    records: dict[str, dict]      # task id -> record (with `plan`)
    rules: dict[str, tuple[str, list[str] | None]]
    where: dict[str, str]
    named: set[str] = field(default_factory=set)    # every task id the file names (a submission: not all graded)


def dataset_of(task_id: str) -> str:
    prefix = task_id.rsplit("-", 1)[0]
    if prefix not in DATASETS:
        raise TraceError(f"task id {visible(task_id, 80)!r} does not start with a dataset name "
                         f"({', '.join(d + '-' for d in DATASETS)})")
    return prefix


def read_source(path: Path, method: str | None, rule_set: str | None, wanted: set[str] | None) -> Source:
    """FILE's records: a grade JSON, an eval run's records.jsonl, or a submission (graded by grade.py
    here, so that its lines are matched and parsed exactly as `mldt grade` does)."""
    try:
        with open(path, "rb") as handle:
            head = handle.readline(HEAD_BYTES)
    except OSError as err:
        raise TraceError(f"cannot read {path.name!r}: {err.strerror or err}") from None
    first = _json_or_none(head)
    if isinstance(first, dict) and evaluate.record_problem(first) is None:
        return _from_records(path, rule_set)
    if first is None and head.strip()[:1] == b"{" and path.stat().st_size <= GRADE_BYTES:
        report = _json_or_none(path.read_bytes())
        if isinstance(report, dict) and isinstance(report.get("tasks"), list) and "submission" in report:
            return _from_grade(report, rule_set)
    return _from_submission(path, method, rule_set or "mldt", wanted)


def _json_or_none(data: bytes):
    try:
        return json.loads(data.decode("utf-8-sig"))
    except (ValueError, UnicodeDecodeError, RecursionError):
        return None


def _from_records(path: Path, rule_set: str | None) -> Source:
    try:
        records = evaluate.read_records(path)
    except evaluate.RunError as err:
        raise TraceError(str(err).replace(str(path), path.name)) from None
    manifest_rules = None
    if (path.parent / evaluate.MANIFEST).is_file():
        try:
            manifest_rules = evaluate.run_rules(evaluate.read_manifest(path.parent / evaluate.MANIFEST, "")["settings"])
        except evaluate.RunError:
            pass
    out = Source("records", {}, {}, {})
    for number, record in enumerate(records, 1):
        tid = record["task_id"]
        own = (record.get("rules"), record.get("rule_options"))
        if own[1] is None:          # a record older than rule_options: its run's, as evaluate reads them
            own = manifest_rules or evaluate.run_rules({"rules": own[0] or "mldt"})
        out.records[tid], out.where[tid] = record, f"record {number} of {path.name}"
        out.rules[tid] = _chosen(own, rule_set)
    return out


def _from_grade(report: dict, rule_set: str | None) -> Source:
    out = Source("grade", {}, {}, {})
    for record in report["tasks"]:
        if isinstance(record, dict) and isinstance(record.get("task_id"), str):
            tid = record["task_id"]
            out.records[tid] = record
            out.rules[tid] = _chosen((record.get("rules") or report.get("rules") or "mldt",
                                      record.get("rule_options")), rule_set)
            line = f", line {record['line']}" if record.get("line") else ""
            out.where[tid] = f"the grade of {visible(report['submission'], 80)}{line}"
    return out


def _chosen(own: tuple, rule_set: str | None) -> tuple[str, list[str] | None]:
    """The record's rules and options, or --rules (with its own default options where it differs)."""
    if rule_set is not None and rule_set != own[0]:
        return rule_set, None
    if own[0] not in sim.RULE_SETS or not isinstance(own[1], (list, type(None))) \
            or not set(own[1] or ()) <= set(sim.OPTIONS):
        raise TraceError(f"a record names rules {visible(own[0], 40)!r} with options {visible(own[1], 200)}, which "
                         f"this kit does not know; give --rules ({', '.join(sim.RULE_SETS)}) to score with its own")
    return own[0], own[1]


def _from_submission(path: Path, method: str | None, rule_set: str, wanted: set[str] | None) -> Source:
    try:
        sub = read_submission(path)
    except SubmissionError as err:
        raise TraceError(str(err)) from None
    ids = {e.task_id for e in sub.entries} | {p.task_id for p in sub.problems if p.task_id}
    ids = ids & wanted if wanted is not None else ids
    tasks = [t for t in _tasks({i for i in ids if i.rsplit("-", 1)[0] in DATASETS}) if t.task_id in ids]
    report = grade.grade(sub, tasks, method, rule_set)
    out = Source("submission", {}, {}, {}, {e.task_id for e in sub.entries})
    for record in report["tasks"]:
        if record["kind"] == "output" and method is None:
            raise TraceError(f"task {record['task_id']} (line {record['line']}) holds \"output\": give --method "
                             f"FORMAT ({', '.join(grade.OUTPUT_FORMATS)}) to say how to parse it, as for mldt grade")
        out.records[record["task_id"]] = record
        out.rules[record["task_id"]] = (rule_set, None)
        out.where[record["task_id"]] = f"line {record['line']} of {path.name}" if record["line"] else path.name
    return out


def _tasks(ids: set[str]) -> list:
    return [t for d in sorted({dataset_of(i) for i in ids}) for t in _dataset(d)]


@functools.lru_cache(maxsize=None)
def _dataset(name: str) -> tuple:
    try:
        return tuple(grade.load_dataset(name))
    except grade.GradeError as err:
        raise TraceError(str(err)) from None


def traces(path: Path, task_id: str | None, method: str | None = None, rule_set: str | None = None,
           with_oracle: bool = False) -> list[Trace]:
    """The traces of FILE's tasks (only `task_id`'s where given), in task-id order."""
    if task_id is not None:
        known = [t.task_id for t in _tasks({task_id})]
        if task_id not in known:
            close = difflib.get_close_matches(task_id, known, n=1)
            raise TraceError(f"unknown task id {visible(task_id, 80)!r}: not a test task of {dataset_of(task_id)}"
                             + (f"; did you mean {close[0]!r}?" if close else ""))
    source = read_source(path, method, rule_set, None if task_id is None else {task_id})
    if task_id is not None and task_id not in source.records:
        known = sorted(source.named | set(source.records))
        close = difflib.get_close_matches(task_id, known, n=1)
        raise TraceError(f"task {visible(task_id, 80)!r} is not in {path.name!r} ({len(known)} tasks there"
                         + (f"; did you mean {close[0]!r}?)" if close else ")"))
    ids = [task_id] if task_id is not None else sorted(i for i in source.records if i.rsplit("-", 1)[0] in DATASETS)
    by_id = {t.task_id: t for t in _tasks(set(ids))}
    ids = [i for i in ids if i in by_id]       # records of another split name tasks that are not here
    if not ids:
        raise TraceError(f"{path.name!r} holds no test task of the kit's sets")
    return [build(by_id[i], source.records[i], *source.rules[i], source.where[i], with_oracle) for i in ids]


# ----------------------------------------------------------------------------- text

def _close_text(close: list[str]) -> str:
    shown = ", ".join(close[:CLOSE_SHOWN])
    return (shown + (f" (+{len(close) - CLOSE_SHOWN} more)" if len(close) > CLOSE_SHOWN else "")) or "-"


def change_text(view: StepView) -> str:
    parts = [f"+ {e}" for e in view.added] + [f"- {e}" for e in view.removed] + view.states
    plus, minus = view.close_changes
    if plus or minus:
        parts.append(f"CLOSE edges +{plus}/-{minus}")
    return "; ".join(parts) or "nothing"


def _result_word(view: StepView, trace: Trace) -> str:
    if view.error is None:
        return "ok"
    return "FAIL" if view.index == trace.execution.failed_step else "skipped"


def headline(trace: Trace) -> str:
    """The hint or flag that says most about a task's result (its one-line summary's parenthesis)."""
    flags = [f for f in trace.flags if not (f.startswith("empty plan") and trace.result.startswith("empty plan"))]
    return trace.execution.detail or (flags[0] if flags else "")


def summary(trace: Trace) -> str:
    """One line: the task, its result, and its headline."""
    extra = headline(trace)
    return visible(f"{trace.task.task_id}: {trace.result}" + (f" ({extra})" if extra else ""), 400)


def render_text(trace: Trace) -> str:
    t, ex = trace, trace.execution
    out = [visible(f"task {t.task.task_id} ({t.task.dataset}), from {t.source}; rules {t.rules} "
                   f"[{', '.join(t.options) or 'no options'}]", None),
           visible(f"goal: {goal_line(t.task)}", None),
           f"result: {t.result}"]
    out += [visible(f"flag: {flag}", None) for flag in t.flags]
    if t.steps:
        out.append("")
    for view in t.steps:
        out.append(visible(f"{view.index + 1:>3} {_result_word(view, t):<7} {view.line}", None))
        out.append(visible(f"      room {view.room} | right hand {view.hands['right']} | left hand "
                           f"{view.hands['left']} | close to {_close_text(view.close)} | goals {view.met}/{view.total}",
                           None))
        said = f"error: {view.error[1]}" if view.error else f"changed: {change_text(view)}"
        out.append(visible(f"      {said}", None))
    if ex.failed_step is not None:
        out += ["", visible(f"FAILED at step {ex.failed_step + 1} of {len(t.plan)}: {ex.error_type}", None),
                visible(f"  message: {ex.message}", None)]
        if ex.detail:
            out.append(visible(f"  hint: {ex.detail}", None))
        out += [visible(f"  object: {o}", None) for o in t.objects]
    if t.not_run:
        out.append(t.not_run)
    if t.unmet:
        out.append(visible(f"unmet goals: {t.unmet}", None))
    if t.oracle is not None:
        out += ["", f"the oracle's plan ({len(t.oracle)} steps):"]
        first = _first_difference(t)
        out += [visible(f"{i + 1:>3} {line}" + ("   <- the plan differs from here" if i == first else ""), None)
                for i, line in enumerate(t.oracle)]
    elif t.oracle_error:
        out.append(visible(f"the oracle has no plan: {t.oracle_error}", None))
    return "\n".join(out) + "\n"


def goal_line(task: sim.Task) -> str:
    """The goal as the prompt writes it, `inside_waterglass_dishwasher(id:35): 3, ...`."""
    labels = grade.goal_labels(task)
    return ", ".join(f"{labels[key]}: {count}" for key, count in task.goal.items() if count > 0)


def _first_difference(trace: Trace) -> int | None:
    for i, line in enumerate(trace.oracle or []):
        if i >= len(trace.plan) or trace.plan[i].strip() != line:
            return i
    return None


# ----------------------------------------------------------------------------- HTML

CSS = """
details{border:1px solid #ccc;border-radius:3px;margin:0.3em 0;padding:0.2em 0.6em}
summary{cursor:pointer;font-size:14px}.ok{color:#17631a}.bad{color:#a40000}.half{color:#8a5a00}
tr.fail td{background:#ffd6d6;font-weight:bold}tr.skip td{background:#fff1c2}
td.changed{background:#f3fbf3}span.add{background:#cdf3cd}span.del{background:#f7cccc}span.st{background:#d6e4ff}
.side{display:flex;gap:2em;align-items:flex-start}.box{border-left:4px solid #a40000;padding:0.2em 0.8em;margin:0.5em 0}
code{font-size:12px}"""


def _status_class(trace: Trace) -> str:
    ex = trace.execution
    return "ok" if ex.success else "bad" if not ex.executable or trace.result == "not run" else "half"


def _step_rows(trace: Trace) -> str:
    rows = []
    for view in trace.steps:
        word = _result_word(view, trace)
        cls = {"FAIL": ' class="fail"', "skipped": ' class="skip"'}.get(word, "")
        if view.error:
            change = f"<td>{html_text(view.error[1], None)}</td>"
        else:
            spans = ([f'<span class="add">+ {html_text(e)}</span>' for e in view.added]
                     + [f'<span class="del">- {html_text(e)}</span>' for e in view.removed]
                     + [f'<span class="st">{html_text(s)}</span>' for s in view.states])
            plus, minus = view.close_changes
            if plus or minus:
                spans.append(f"CLOSE edges +{plus}/-{minus}")
            change = f'<td class="changed">{"<br>".join(spans)}</td>' if spans else "<td>nothing</td>"
        rows.append(f"<tr{cls}><td>{view.index + 1}</td><td><code>{html_text(view.line)}</code></td><td>{word}</td>"
                    f"<td>{html_text(view.room)}</td><td>{html_text(view.hands['right'])}</td>"
                    f"<td>{html_text(view.hands['left'])}</td>"
                    f'<td title="{html_text(", ".join(view.close), None)}">{html_text(_close_text(view.close))}</td>'
                    f"<td>{view.met}/{view.total}</td>{change}</tr>")
    head = ("<tr><th>#</th><th>step</th><th>result</th><th>room</th><th>right hand</th><th>left hand</th>"
            "<th>close to</th><th>goals</th><th>what changed</th></tr>")
    return f'<table class="steps">{head}\n' + "\n".join(rows) + "</table>" if rows else "<p>No step was run.</p>"


def _task_html(trace: Trace, opened: bool) -> str:
    t, ex = trace, trace.execution
    hint = f" ({html_text(headline(t))})" if headline(t) else ""
    where = f"from {t.source}; rules {t.rules} [{', '.join(t.options)}]"
    parts = [f'<p class="note">{html_text(where, None)}</p>',
             f"<p>goal: <code>{html_text(goal_line(t.task), None)}</code></p>"]
    parts += [f'<p class="half">flag: {html_text(flag, None)}</p>' for flag in t.flags]
    if ex.failed_step is not None:
        box = [f"<b>failed at step {ex.failed_step + 1} of {len(t.plan)}: {html_text(ex.error_type)}</b>",
               f"message: {html_text(ex.message, None)}"]
        box += [f"hint: {html_text(ex.detail, None)}"] if ex.detail else []
        box += [f"object: <code>{html_text(o, None)}</code>" for o in t.objects]
        parts.append('<div class="box">' + "<br>".join(box) + "</div>")
    tables = [_step_rows(t)]
    if t.oracle is not None:
        first = _first_difference(t)
        marked = ' class="skip"'
        rows = "".join(f"<tr{marked if i == first else ''}><td>{i + 1}</td><td><code>{html_text(line)}"
                       f"</code></td></tr>" for i, line in enumerate(t.oracle))
        tables.append(f'<table class="oracle"><tr><th>#</th><th>the oracle\'s plan</th></tr>{rows}</table>')
    elif t.oracle_error:
        tables.append(f"<p>the oracle has no plan: {html_text(t.oracle_error)}</p>")
    parts.append('<div class="side">' + "".join(tables) + "</div>")
    for line in filter(None, [t.not_run, f"unmet goals: {t.unmet}" if t.unmet else None]):
        parts.append(f"<p>{html_text(line, None)}</p>")
    return (f'<details id="{html_text(t.task.task_id, 200)}"{" open" if opened else ""}><summary><b>'
            f"{html_text(t.task.task_id)}</b>: <span class=\"{_status_class(t)}\">{html_text(t.result)}</span>{hint}"
            f"</summary>\n" + "\n".join(parts) + "\n</details>")


def task_sections(all_traces: list[Trace]) -> str:
    """The traces as HTML: a note, then a row per task that opens into its step table (CSS styles it)."""
    ok = sum(t.execution.success for t in all_traces)
    note = (f'<p class="note">{len(all_traces)} tasks, {ok} reached their goal. Open a task for its steps: the '
            "failing step is shaded red, what each step changed is marked (+ added, - removed, states).</p>")
    return note + "\n" + "\n".join(_task_html(t, len(all_traces) == 1) for t in all_traces)


def render_html(all_traces: list[Trace], title: str) -> str:
    return pages.html_page(title, task_sections(all_traces), CSS)


# ----------------------------------------------------------------------------- command line

def _cmd_trace(args) -> int:
    path = Path(args.file)
    try:
        if not path.is_file():
            raise TraceError(f"no such file: {path.name!r}" if not path.exists() else f"{path.name!r} is not a file")
        found = traces(path, args.task, args.method, args.rules, args.oracle)
    except TraceError as err:
        return _error(err)
    except OSError as err:
        return _error(f"cannot read {path.name!r}: {err.strerror or err}")
    if args.html:
        try:
            write_atomic(Path(args.html), render_html(found, f"Trace: {path.name}"))
        except OSError as err:
            return _error(f"cannot write {Path(args.html).name!r}: {err.strerror or err}")
    if args.task:
        sys.stdout.write(render_text(found[0]))
    else:
        sys.stdout.write("".join(summary(t) + "\n" for t in found))
        print("give --task ID for a task's steps" + ("" if args.html else ", or --html OUT for a page of all"),
              file=sys.stderr)
    if args.html:
        print(f"the page is written to {args.html}", file=sys.stderr)
    return 0


def _error(why) -> int:
    print(f"error: {visible(why, None)}", file=sys.stderr)
    return 2


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "trace", help="a plan step by step: why it failed (a submission, records.jsonl or a grade JSON)",
        description="Run a task's plan again in the executor and show each step: the agent's room, "
                    "hands and surroundings, the goals met, what changed, and at the failing step the "
                    "objects' containers and a hint. FILE is a submission (as for mldt grade), an eval "
                    "run's records.jsonl or a grade JSON.")
    p.add_argument("file", metavar="FILE", help="a submission .jsonl, a run's records.jsonl, or NAME.grade.json")
    p.add_argument("--task", metavar="ID", help="the task to trace, e.g. novelscenes-0001 (default: every "
                   "task of the file, one line each)")
    p.add_argument("--rules", choices=sim.RULE_SETS, default=None, help="executor rules (default: the "
                   "records' own; mldt for a submission)")
    p.add_argument("--method", choices=list(grade.OUTPUT_FORMATS), default=None,
                   help="how to parse a submission's `output` lines, as for mldt grade")
    p.add_argument("--oracle", action="store_true", help="show the oracle's plan beside the plan traced")
    p.add_argument("--html", metavar="OUT", help="also write one self-contained page (a row per task)")
    p.set_defaults(run=_cmd_trace)
