"""Runs, records and resume: the only module that loops over the tasks of a run.

A run is one dataset x method x model (x adapter x demos) in its own directory:

    <run>/manifest.json    every setting and checksum, written atomically before the first task
    <run>/records.jsonl    one JSON line per finished task (sorted keys), appended, flushed and fsynced

`run()` plans each task with a planner (mldt.py), executes the plan in the task's scene (sim.py) and
appends the task's record. Killing a run at any moment and calling `run()` again continues where it
stopped: finished task ids are skipped, a torn last line (a write cut short) is dropped with a note,
and a run directory whose manifest disagrees with the new settings is refused, naming every setting
that differs. Only the timings in a record (`NON_DETERMINISTIC`) vary between runs (`comparable()`).

A `PromptTooLong` from the backend has no counterpart in the paper: the task is recorded as not
executable and unsuccessful with error type `prompt_too_long` and an empty plan, and the run goes on.

The metrics of records are in report.py; a run's name, settings and shards, and the `mldt eval`
command, are in runs.py.
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import backends
import datagen
import fetch
from backends import llm
import mldt
import plugins
import sim
from kit import DATASETS  # noqa: F401  (part of this module's contract)
from kit import RESULTS_DIR, ROOT, canonical_json, sha256_text, write_atomic
from backends.llm import PromptTooLong

RUNS_DIR = RESULTS_DIR / "runs"
RECORD_SCHEMA = 2          # 2: records gain `detail` (schema-1 records, without it, still read)
MANIFEST = "manifest.json"
RECORDS = "records.jsonl"
# Manifest keys that may change between a run and its resumption (dotted paths). `schema`: each
# record carries its own, and schema 2 only added `detail`, so a schema-1 run resumes.
VOLATILE = frozenset({"created", "git_commit", "settings.limit", "schema"})
# Fields of a record that differ between identical runs.
NON_DETERMINISTIC = ("seconds", "llm_seconds", "exec_seconds", "kit_seconds")
PROMPT_TOO_LONG = "prompt_too_long"
# Error types of tasks whose planner gave no plan to execute (a plugin's fault, or a prompt too long).
PLANNER_FAULTS = (plugins.PLANNER_ERROR, plugins.TIMEOUT, PROMPT_TOO_LONG)


class RunError(Exception):
    """A run directory that cannot be used as asked; the message says what to do."""


# ----------------------------------------------------------------------------- checksums & files

def task_sha256(task) -> str:
    """Checksum of everything that defines a task: id, dataset, goal, min-steps, initial graph."""
    return sha256_text(canonical_json({
        "task_id": task.task_id, "dataset": task.dataset, "goal": task.goal,
        "min_steps": task.min_steps, "graph": task.scene.to_graph()}))


def tasks_sha256(tasks: Sequence) -> str:
    return sha256_text(canonical_json([[t.task_id, task_sha256(t)] for t in tasks]))


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    write_atomic(path, json.dumps(obj, sort_keys=True, indent=2, ensure_ascii=False) + "\n")


def kit_version() -> str:
    try:
        from importlib.metadata import version
        return version("mldt-kit")
    except Exception:  # not installed: read pyproject.toml
        for line in (ROOT / "pyproject.toml").read_text().splitlines():
            if line.startswith("version"):
                return line.split("=", 1)[1].strip().strip('"')
        return "unknown"


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                             text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    return out.stdout.strip() or None


# ----------------------------------------------------------------------------- manifest

def backend_identity(backend) -> dict:
    return {"kind": "none"} if backend is None else dict(backend.identity())


def planner_identity(planner) -> dict:
    """The planner's name plus its settings, if it exposes them (`settings()` or `.settings`)."""
    extra = getattr(planner, "settings", None)
    extra = extra() if callable(extra) else extra
    return {"name": planner.name, **(dict(extra) if extra else {})}


def build_manifest(settings: dict, planner, backend) -> dict:
    return {"schema": RECORD_SCHEMA, "kit_version": kit_version(), "git_commit": git_commit(),
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "settings": dict(settings), "planner": planner_identity(planner),
            "backend": backend_identity(backend)}


def _flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(obj, dict):
        flat: dict[str, Any] = {}
        for key in sorted(obj):
            flat.update(_flatten(obj[key], f"{prefix}{key}."))
        return flat or {prefix[:-1]: {}}
    return {prefix[:-1]: json.loads(canonical_json(obj))}


def manifest_differences(old: dict, new: dict) -> list[str]:
    """Every non-volatile setting that differs, as `key: old -> new` lines."""
    a, b = _flatten(old), _flatten(new)
    lines = []
    for key in sorted(set(a) | set(b)):
        if key in VOLATILE or a.get(key, "<absent>") == b.get(key, "<absent>"):
            continue
        lines.append(f"{key}: {a.get(key, '<absent>')!r} (in the run) -> {b.get(key, '<absent>')!r} (now)")
    return lines


def grown_limit(old: int | None, new: int | None) -> int | None:
    """A run's --limit after a resume: it may grow (None: every task) but never shrink, since the
    records of a larger run stay in its directory."""
    return None if old is None or new is None else max(old, new)


def read_manifest(path: Path, remedy: str) -> dict:
    """A run's manifest.json, or a RunError saying it is damaged and what to do (`remedy`)."""
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise RunError(f"{path} is not valid JSON ({err}); {remedy}") from None
    except OSError as err:
        raise RunError(f"{path} cannot be read ({err.strerror or err}); {remedy}") from None
    sections = manifest if isinstance(manifest, dict) else {}
    wrong = [key for key in ("settings", "planner", "backend") if not isinstance(sections.get(key), dict)]
    if not wrong:
        wrong = [f"{part}.{key}" for part, fields in MANIFEST_FIELDS.items() for key, fits in fields.items()
                 if (key in manifest[part] or key == "name") and not fits(manifest[part].get(key))]
    if wrong:
        raise RunError(f"{path} is not a run manifest (missing or malformed: {', '.join(wrong)}); {remedy}")
    return manifest


def _count(low: int) -> Callable[[Any], bool]:
    return lambda value: isinstance(value, int) and not isinstance(value, bool) and value >= low


def _text_or_none(value: Any) -> bool:
    return value is None or isinstance(value, str)


# The manifest fields the kit reads, each checked where present (planner.name always): what they may hold.
MANIFEST_FIELDS = {
    "settings": {"limit": lambda v: v is None or _count(1)(v), "demos": _count(0), "tasks": _count(0),
                 "dataset": lambda v: isinstance(v, str), "method": lambda v: isinstance(v, str),
                 "rules": lambda v: isinstance(v, str), "grammar": lambda v: isinstance(v, bool),
                 "model": _text_or_none, "adapter": _text_or_none},
    "planner": {"name": lambda v: isinstance(v, str) and v != ""},
    "backend": {key: _text_or_none for key in ("kind", "model", "model_sha256", "adapter", "adapter_sha256")},
}


def open_run_dir(run_dir: str | os.PathLike, manifest: dict) -> dict:
    """Create the run directory with `manifest`, or check an existing one agrees with it. Call it
    holding `exclusive(run_dir)`, so that no other process writes or reads the manifest meanwhile."""
    run_dir = Path(run_dir)
    path = run_dir / MANIFEST
    if path.exists():
        old = read_manifest(path, "move the run directory away or choose another --run")
        diff = manifest_differences(old, manifest)
        if diff and old["backend"].get("kind") == "openai-http" and "top_k" not in old["backend"]:
            raise RunError(f"run directory {run_dir} was made by an older kit's HTTP backend, which left some "
                           "sampling settings to the server's defaults (llama-cpp-python's repeat_penalty 1.1), "
                           "so its answers are not this kit's; it cannot be resumed: start it over with --fresh "
                           "or choose another --run directory (docs/serving.md)")
        if diff:
            raise RunError(f"run directory {run_dir} was made with different settings:\n  "
                           + "\n  ".join(diff)
                           + "\nresume it with its own settings, start it over with --fresh, or choose "
                             "another --run directory")
        limit = grown_limit(old["settings"].get("limit"), manifest["settings"].get("limit"))
        if limit != old["settings"].get("limit"):     # the manifest says how far the run reaches
            old = {**old, "settings": {**old["settings"], "limit": limit}}
            write_json_atomic(path, old)
        return old
    if (run_dir / RECORDS).exists():
        raise RunError(f"{run_dir} has {RECORDS} but no {MANIFEST}; its settings are unknown, so it "
                       f"cannot be resumed: move it away or choose another --run directory")
    write_json_atomic(path, manifest)
    return manifest


# ----------------------------------------------------------------------------- records

def start_over(run_dir: str | os.PathLike) -> None:
    """Remove a run directory so that a run starts over (`mldt eval --fresh`). Only a directory whose
    manifest.json is a kit manifest is removed; an empty or missing one is left as it is."""
    run_dir = Path(run_dir)
    if not run_dir.exists() or (run_dir.is_dir() and not any(run_dir.iterdir())):
        return
    if not (run_dir / MANIFEST).is_file():
        raise RunError(f"--fresh: {run_dir} holds no {MANIFEST}, so it is not a kit run directory and is left "
                       f"alone; choose another --run directory")
    with exclusive(run_dir):         # never under a run that is still writing
        read_manifest(run_dir / MANIFEST, "--fresh removes only kit run directories: move it away by hand")
        shutil.rmtree(run_dir)


def read_records(path: str | os.PathLike, repair: bool = False) -> list[dict]:
    """The records of a records.jsonl. A torn last line (no newline, or not JSON) is dropped with a
    note on stderr, and with `repair` the file is rewritten without it; a bad line elsewhere is an error."""
    path = Path(path)
    if not path.exists():
        return []
    try:
        data = path.read_bytes()
    except OSError as err:
        raise RunError(f"{path} cannot be read ({err.strerror or err}); it must be the run's file of "
                       f"records: move it away and run again") from None
    lines = data.split(b"\n")
    complete, tail = lines[:-1], lines[-1]
    records, good_bytes = [], 0
    for number, line in enumerate(complete, 1):
        try:
            record = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            if number == len(complete) and not tail:
                tail = line          # the last line is the torn one
                break
            raise RunError(f"{path} line {number} is not a JSON record; the file was edited or "
                           f"damaged: fix or remove that line, then resume") from None
        problem = record_problem(record)
        if problem:
            raise RunError(f"{path} line {number} is not a task record ({problem}); the file was edited "
                           f"or damaged: fix or remove that line, then resume")
        records.append(record)
        good_bytes += len(line) + 1
    if tail.strip():
        print(f"note: {path} ended with a torn line ({len(tail)} bytes, a write cut short); "
              f"dropping it, that task will be run again", file=sys.stderr)
        if repair:
            write_atomic(path, data[:good_bytes])
    return records


# What metrics(), the report and a resume read from every record.
RECORD_FIELDS = {"task_id": str, "success": bool, "executable": bool, "min_steps": int, "goal_status": dict}


def record_problem(record: Any) -> str | None:
    """What makes a decoded line unusable as a task record, or None."""
    if not isinstance(record, dict):
        return f"a JSON {type(record).__name__}, not an object"
    wrong = [f for f, kind in RECORD_FIELDS.items() if not isinstance(record.get(f), kind)
             or (kind is int and isinstance(record.get(f), bool))]
    if not wrong and not all(isinstance(v, list) and len(v) == 2 and all(_count(0)(n) for n in v)
                             for v in record["goal_status"].values()):
        wrong = ["goal_status"]
    return f"missing or malformed: {', '.join(wrong)}" if wrong else None


def append_record(path: Path, record: dict) -> None:
    with open(path, "a", encoding="utf-8") as handle:
        handle.write(canonical_json(record) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def comparable(record: dict) -> dict:
    """A record without its non-deterministic fields, for byte comparisons between runs."""
    return {k: v for k, v in record.items() if k not in NON_DETERMINISTIC}


class _Meter:
    """Wraps a backend to count the calls and tokens made for one task, even if planning fails."""

    def __init__(self, backend):
        self._backend, self.calls, self.tokens_in, self.tokens_out, self.seconds = backend, 0, 0, 0, 0.0
        self.wall = 0.0              # time inside the backend, as measured here (replays are fast)

    def complete(self, *args, **kwargs):
        started = time.perf_counter()
        try:
            completion = self._backend.complete(*args, **kwargs)
        finally:
            self.wall += time.perf_counter() - started
        self.calls += 1
        self.tokens_in += completion.tokens_in
        self.tokens_out += completion.tokens_out
        self.seconds += completion.seconds
        return completion

    def __getattr__(self, name):
        return getattr(self._backend, name)


def _output_entry(output: dict) -> dict:
    entry = {k: output.get(k) for k in ("level", "key", "text", "tokens_in", "tokens_out", "finish_reason")}
    entry["prompt_sha256"] = sha256_text(output.get("prompt") or "")
    return entry


def run_task(task, planner, backend, rules: str = "mldt", options: Iterable[str] | None = None) -> dict:
    """Plan, execute and score one task under `rules` with `options` (None: the rule set's defaults);
    the record (without run-level fields). A prompt too long for the model's context leaves no plan:
    the task is recorded as not executable (PROMPT_TOO_LONG)."""
    started = time.perf_counter()
    meter = _Meter(backend)              # counts the calls even when planning fails part-way
    too_long = fault = None
    try:
        result = planner.plan(task, meter if backend is not None else None)
    except sim.OracleError as err:       # the oracle's own plan: valid task data always has one
        raise RunError(f"task {task.task_id} ({task.dataset}): no plan reaches its goal ({err}); the task "
                       f"data is faulty: regenerate or fix it") from None
    except PromptTooLong as err:
        too_long, result = err, mldt.PlanResult(plan=[])
    except plugins.PlannerFault as err:  # only a plugin raises it: its fault ends this task alone
        fault, result = err, mldt.PlanResult(plan=[])
    if too_long or fault or isinstance(planner, plugins.PluginPlanner):   # the kit's own count, not a claim
        result = dataclasses.replace(result, calls=meter.calls, tokens_in=meter.tokens_in,
                                     tokens_out=meter.tokens_out, seconds=meter.seconds)
    exec_started = time.perf_counter()
    options = sorted(sim.DEFAULT_OPTIONS[rules] if options is None else options)
    failure = None if too_long is None and fault is None else \
        (PROMPT_TOO_LONG, str(too_long)) if too_long is not None else (fault.error_type, fault.message)
    record: dict[str, Any] = {
        "dataset": task.dataset, "task_id": task.task_id, "min_steps": task.min_steps,
        "task_sha256": task_sha256(task), "rules": rules, "rule_options": options,
        "plan": list(result.plan), "outputs": [_output_entry(o) for o in result.outputs],
        "dropped": list(result.dropped), "calls": result.calls, "tokens_in": result.tokens_in,
        "tokens_out": result.tokens_out, "llm_seconds": result.seconds,
        **outcome(task, list(result.plan), rules, options, failure),
        "exec_seconds": 0.0 if failure else time.perf_counter() - exec_started}
    record["seconds"] = time.perf_counter() - started
    record["kit_seconds"] = record["seconds"] - meter.wall
    return record


def outcome(task, plan: list, rules: str, options: Sequence[str], failure: tuple[str, str] | None = None) -> dict:
    """A record's outcome fields: `plan` executed on `task` under `rules` with `options`. `failure`
    (error type, message): the planner gave no plan to run (PLANNER_FAULTS), so the task is not
    executable whatever the empty plan's execution says. The one place records' outcomes come from."""
    execution = sim.execute(task.scene, list(plan), task.goal, rules=rules, options=options)
    fields = {
        "executable": bool(execution.executable), "success": bool(execution.success),
        "steps_run": execution.steps_run, "failed_step": execution.failed_step,
        "error_type": execution.error_type, "message": execution.message, "detail": execution.detail,
        "gcr": execution.gcr, "unmet": list(execution.unmet), "skipped": [list(s) for s in execution.skipped],
        "name_mismatches": [list(m) for m in execution.name_mismatches],   # diagnostic: mldt runs them by id
        "goal_status": {k: list(v) for k, v in sorted(execution.goal_status.items())}}
    if failure is not None:
        fields.update(executable=False, success=False, error_type=failure[0], message=failure[1])
    return fields


def rescored(record: dict, task, rules: str, options: Sequence[str]) -> dict:
    """`record` with its outcome taken from executing its plan on `task` as loaded, never from its own
    fields (a forged `"success": true` counts for nothing); RunError if it was made from other task data."""
    if record.get("task_sha256") != task_sha256(task):
        raise RunError(f"the record of task {task.task_id} was made from other task data than the kit's "
                       f"(its task_sha256 differs): rerun it with this kit's data")
    failure = (record["error_type"], record.get("message") or "") if record.get("error_type") in PLANNER_FAULTS \
        else None
    return {**record, **outcome(task, record.get("plan") or [], rules, options, failure)}


def run_fields(manifest: dict) -> dict:
    """The run-level fields every record of a run carries (method, model, adapter, backend)."""
    backend = manifest["backend"]
    return {"method": manifest["planner"]["name"], "demos": manifest["settings"].get("demos", 0),
            "model": backend.get("model"), "model_sha256": backend.get("model_sha256"),
            "adapter": backend.get("adapter"), "adapter_sha256": backend.get("adapter_sha256"),
            "backend": backend.get("kind"), "backend_sha256": sha256_text(canonical_json(backend)),
            "schema": RECORD_SCHEMA}


def run(tasks: Sequence, planner, backend, run_dir: str | os.PathLike, settings: dict, *,
        order: Callable[[Any], Any] | None = None, progress: bool = True,
        label: str | None = None, parallel: int = 1, known: Sequence | None = None) -> list[dict]:
    """Evaluate `tasks` into `run_dir`, resuming what is there; the records of `tasks`, in task order.
    `known`: every task of the run's set; a resume then refuses a record of any other task and takes
    the outcomes of the records there from executing their plans again (run_records).

    `settings` holds every setting that defines the run (dataset, method, demos, rules, ...; `limit`
    may change on resumption). `order` sorts the tasks still to do (e.g. by first prompt, so that
    consecutive prompts share a prefix in the model's KV cache); records are keyed by task id, so
    the order never changes a number. `parallel` tasks are planned at once, in threads (`_planned`):
    the backend must take concurrent calls (batched.BatchedLlamaBackend batches them), and the
    records are the sequential run's, written in the same order."""
    if not isinstance(parallel, int) or parallel < 1:
        raise RunError(f"parallel must be a whole number >= 1, not {parallel!r}")
    run_dir = Path(run_dir)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise RunError(f"cannot make the run directory {run_dir} ({err.strerror or err}); "
                       f"choose another --run") from None
    with exclusive(run_dir):         # first: a refused or concurrent run must not touch the manifest
        manifest = open_run_dir(run_dir, build_manifest(settings, planner, backend))
        return _run_locked(tasks, planner, backend, run_dir, settings, manifest, order, progress, label,
                           parallel, known)


class exclusive:
    """Holds an exclusive lock on a run directory, so two processes never append to one run."""

    def __init__(self, run_dir: Path):
        self.path, self.handle = run_dir / ".lock", None

    def __enter__(self):
        self.handle = open(self.path, "a")
        try:
            import fcntl
        except ImportError:                     # Windows: a single process per run is assumed
            return self
        try:
            fcntl.flock(self.handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self.handle.close()
            raise RunError(f"{self.path.parent} is in use by another running evaluation; wait for it "
                           f"to finish or stop it, then start again (it resumes)") from None
        return self

    def __exit__(self, *exc):
        self.handle.close()                     # closing releases the lock


def _run_locked(tasks, planner, backend, run_dir: Path, settings: dict, manifest: dict, order, progress,
                label, parallel: int = 1, known: Sequence | None = None) -> list[dict]:
    records_path = run_dir / RECORDS
    known_ids = None if known is None else {t.task_id: t for t in known}
    done = {record["task_id"]: record for record in run_records(run_dir, manifest, repair=True, tasks=known_ids)}
    by_id = {t.task_id: t for t in tasks}
    for task_id, record in done.items():
        if task_id in by_id and record.get("task_sha256") != task_sha256(by_id[task_id]):
            raise RunError(f"task {task_id} in {records_path} was made from different task data; the "
                           f"dataset changed since: start a new --run directory")
    todo = [t for t in tasks if t.task_id not in done]
    if order is not None:
        todo.sort(key=order)
    fields, (rules, options) = run_fields(manifest), run_rules(settings)
    meter = Progress(len(tasks), [done[t.task_id] for t in tasks if t.task_id in done],
                     label or f"{settings.get('dataset', '')}/{planner.name}", enabled=progress)
    for task, record in _planned(todo, planner, backend, rules, options, parallel):
        record = {**record, **fields}
        append_record(records_path, record)
        done[task.task_id] = record
        meter.update(record)
    meter.finish()
    return [done[t.task_id] for t in tasks]


def run_rules(settings: Mapping) -> tuple[str, list[str]]:
    """(rule set, rule options) a run's settings score with; a manifest written before runs recorded
    their options was scored with the rule set's LEGACY_OPTIONS."""
    rules = settings.get("rules", "mldt")
    options = settings.get("rule_options")
    return rules, sorted(sim.LEGACY_OPTIONS[rules] if options is None else options)


def _planned(todo: Sequence, planner, backend, rules: str, options: Sequence[str], parallel: int = 1):
    """(task, record of run_task) for each task of `todo`, in its order. With parallel > 1 that many
    tasks run at once in threads, each blocking on its backend calls, and a finished task waits until
    every task before it has been yielded. When the caller stops early (an error, Ctrl-C), the tasks
    not started are dropped and those running fail at their next backend call."""
    if parallel <= 1 or len(todo) <= 1:
        for task in todo:
            yield task, run_task(task, planner, backend, rules, options)
        return
    from concurrent.futures import ThreadPoolExecutor
    gate = _Gate(backend) if backend is not None else None
    pool = ThreadPoolExecutor(parallel, thread_name_prefix="mldt-task")
    try:
        yield from zip(todo, pool.map(lambda task: run_task(task, planner, gate, rules, options), todo))
    finally:
        if gate is not None:
            gate.closed = True
        if isinstance(planner, plugins.PluginPlanner):
            planner.abandon()            # a worker mid-task would otherwise hold its thread to its timeout
        pool.shutdown(wait=True, cancel_futures=True)


class _Gate:
    """Passes calls to a backend until `closed` (a parallel run that is ending), then refuses them."""

    def __init__(self, backend):
        self._backend, self.closed = backend, False

    def complete(self, *args, **kwargs):
        if self.closed:
            raise RunError("the run is stopping: this task is dropped and runs again on resume")
        return self._backend.complete(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._backend, name)


def load_run(run_dir: str | os.PathLike, load: Callable[[str], Sequence] | None = None) -> tuple[dict, list[dict]]:
    """A run directory's manifest and records. With `load` (a set's name -> its tasks, e.g.
    datagen.load_tasks), the records are checked against the run's set and their outcomes executed
    again (run_records), as the report does."""
    run_dir = Path(run_dir)
    path = run_dir / MANIFEST
    if not path.exists():
        raise RunError(f"{run_dir} has no {MANIFEST}: not a run directory")
    manifest = read_manifest(path, "the run directory was edited or damaged: rerun it, or leave it out (--runs)")
    tasks = None
    if load is not None:
        dataset = manifest["settings"].get("dataset")
        try:
            tasks = {t.task_id: t for t in load(dataset)}
        except (ValueError, datagen.DataError) as err:
            raise RunError(f"{run_dir}: its set {dataset!r} cannot be loaded to check its records ({err})") from None
    return manifest, run_records(run_dir, manifest, tasks=tasks)


def run_records(run_dir: Path, manifest: dict, repair: bool = False, tasks: Mapping | None = None) -> list[dict]:
    """The records of a run directory, checked against its manifest as `mldt eval` and `mldt report`
    both need them: each task once, each of the run's dataset and method. Given `tasks` (task id ->
    task, the run's set as loaded), every record must be of one of them, and its outcome is executed
    again from its plan (`rescored`)."""
    path = Path(run_dir) / RECORDS
    records, seen = read_records(path, repair), set()
    if tasks is not None:
        rules, options = run_rules(manifest["settings"])
        for number, record in enumerate(records, 1):
            task = tasks.get(record["task_id"])
            if task is None:
                raise RunError(f"{path} line {number}: task {str(record['task_id'])[:80]!r} is not a task of the "
                               f"run's set {manifest['settings'].get('dataset')!r}: the file was edited or mixes "
                               f"runs; remove that line, then resume")
            try:
                records[number - 1] = rescored(record, task, rules, options)   # the run's rules, not the line's
            except RunError as err:
                raise RunError(f"{path} line {number}: {err}") from None
    expected = {"dataset": manifest["settings"].get("dataset"), "method": manifest["planner"]["name"]}
    for number, record in enumerate(records, 1):
        if record["task_id"] in seen:
            raise RunError(f"{path} has task {record['task_id']} twice; remove one line, then resume")
        seen.add(record["task_id"])
        for field, value in expected.items():
            if value is not None and record.get(field) != value:
                raise RunError(f"{path} line {number} (task {record['task_id']}) is a record of {field} "
                               f"{record.get(field)!r}, but the run's manifest says {value!r}: the run directory "
                               f"mixes two runs; move it away and run it again")
    return records


def find_runs(root: str | os.PathLike = RUNS_DIR) -> list[Path]:
    """Every run directory under `root` (those holding a manifest), sorted."""
    root = Path(root)
    return sorted(p.parent for p in root.rglob(MANIFEST)) if root.exists() else []


class Progress:
    """One progress line on stderr: tasks done, SR so far, seconds per task, ETA. `s/task` is wall time
    over the tasks done since the start (what the ETA needs); `each` is a task's own time, the mean of
    its records' `seconds`, which is what the summary line's `s per task` means: with --parallel K, K
    tasks run at once, so each takes up to K times the wall time per task."""

    def __init__(self, total: int, previous: Iterable[dict], label: str, enabled: bool = True,
                 stream=None):
        previous = list(previous)
        self.total, self.label, self.enabled = total, label, enabled
        self.stream = stream or sys.stderr
        self.done, self.successes = len(previous), sum(bool(r["success"]) for r in previous)
        self.started, self.new, self.last_print, self.shown = time.monotonic(), 0, 0.0, -1
        self.own_seconds = 0.0
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        if self.enabled and self.done:
            print(f"{label}: resuming, {self.done}/{total} tasks already done", file=self.stream)

    def line(self) -> str:
        elapsed = time.monotonic() - self.started
        per_task = elapsed / self.new if self.new else 0.0
        eta = per_task * (self.total - self.done)
        sr = 100.0 * self.successes / self.done if self.done else 0.0
        each = self.own_seconds / self.new if self.new else 0.0
        return (f"{self.label}: {self.done}/{self.total} tasks, SR {sr:.1f} %, "
                f"{per_task:.2f} s/task wall ({each:.2f} s each), ETA {format_duration(eta)}")

    def update(self, record: dict) -> None:
        self.done, self.new = self.done + 1, self.new + 1
        self.own_seconds += float(record.get("seconds") or 0.0)
        self.successes += bool(record["success"])
        now = time.monotonic()
        if not self.enabled or (not self.tty and now - self.last_print < 10 and self.done < self.total):
            return
        self.last_print, self.shown = now, self.done
        print(("\r" if self.tty else "") + self.line(), end="" if self.tty else "\n",
              file=self.stream, flush=True)

    def finish(self) -> None:
        if self.enabled and self.new and (self.tty or self.shown != self.done):
            print(("\r" if self.tty else "") + self.line(), file=self.stream, flush=True)


def format_duration(seconds: float) -> str:
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    return f"{hours}h{rest // 60:02d}m" if hours else f"{rest // 60}m{rest % 60:02d}s"


# ----------------------------------------------------------------------------- task order

class _FirstPrompt(Exception):
    def __init__(self, prompt: str):
        super().__init__("first prompt captured")
        self.prompt = prompt


class _CapturingBackend:
    """Stops a planner at its first model call and hands back the prompt (for ordering tasks)."""

    def __init__(self, backend):
        self._backend = backend

    def complete(self, prompt: str, *args, **kwargs):
        raise _FirstPrompt(prompt)

    def __getattr__(self, name):
        return getattr(self._backend, name)


def first_prompt(task, planner, backend) -> str:
    """The first prompt `planner` would send for `task` ('' if it makes no call); no model runs."""
    if backend is None:
        return ""
    try:
        planner.plan(task, _CapturingBackend(backend))
    except _FirstPrompt as captured:
        return captured.prompt
    return ""


def prompt_order(tasks: Sequence, planner, backend) -> Callable[[Any], Any]:
    """A sort key putting tasks whose first prompts share the longest prefixes next to each other
    (lexicographic order), so the model's KV cache reuses the shared demos; ties by task id."""
    prompts = {t.task_id: first_prompt(t, planner, backend) for t in tasks}
    return lambda task: (prompts.get(task.task_id, ""), task.task_id)


# ----------------------------------------------------------------------------- opening the parts

DEFAULT_MODEL = fetch.DEFAULT_MODEL


def open_model(method: str, model: str | None, adapter: str | None = None, replay: str | None = None,
               settings: dict | None = None, parallel: int = 1):
    """The backend for a method: None for the oracle, a transcript replay, or a live model; `settings`
    go to the backend (backends.open_backend), and its identity in the run's manifest records them.
    `parallel` > 1: a local model decodes that many calls at once (batched.py)."""
    if method == "oracle":
        return None
    settings = dict(settings or {})
    if parallel > 1:
        settings["parallel"] = parallel
    taken = sorted({"model", "adapter"} & set(settings))
    if taken:
        raise llm.LLMError(f"--set {taken[0]}=...: give the {taken[0]} with --{taken[0]}")
    if replay:       # a model or adapter named picks one backend of a file that recorded several
        match = {name: value for name, value in (("model", model), ("adapter", adapter)) if value}
        return backends.open_backend(f"replay:{replay}", **match, **settings)
    return backends.open_backend(model or DEFAULT_MODEL, **({"adapter": adapter} if adapter else {}), **settings)
