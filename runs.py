"""Runs: the `mldt eval` command over evaluate.py's resumable runs, and sharding one row over
several machines (`mldt eval --shard I/N`, `mldt merge`).

Shard I of N takes every N-th task of the set in task-id order, starting with the I-th (after
`--limit`; shard_tasks), so the shards are disjoint, cover the set, and mix easy and hard
tasks alike. Each shard is an ordinary resumable run whose manifest says `"shard": "I/N"`.
`mldt merge OUT SHARD_DIR...` checks that the shards are the N parts of one run (same settings,
model, planner; each part once; every task once) and writes OUT: the manifest without the shard,
and every record, in task-id order. A record depends only on its task (decoding is greedy, each
call is seeded), so OUT holds the same records as one unsharded run (`evaluate.comparable`).
"""
from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Callable, Iterable, Sequence

import backends
import course
import datagen
import evaluate
import mldt
import plugins
import sim
from backends import llm
from backends.grammar import GrammarError
from datagen import DataError
from evaluate import (DEFAULT_MODEL, MANIFEST, RECORDS, RUNS_DIR, RunError, open_model, prompt_order, run, start_over,
                      tasks_sha256)
from kit import DATASETS, METHODS, warn
from report import summary_line
# ----------------------------------------------------------------------------- a run of a test set

def safe_name(model_id: str) -> str:
    """A served model's id as part of a folder name: without a trailing `.gguf`, each run of characters
    other than ASCII letters, digits, `.`, `_` and `-` (a `/` among them) as one `_`, and no leading
    `.` (`models/X.gguf` -> `models_X`, `org/name` -> `org_name`)."""
    stem = model_id[:-5] if model_id.endswith(".gguf") else model_id
    return re.sub(r"[^A-Za-z0-9._-]+", "_", stem).lstrip(".") or "_"


def run_name(method: str, model: str | None, adapter: str | None, demos: int, grammar: bool,
             rules: str, replay: bool = False, uses_model: bool = True, http: bool = False,
             rule_options: Iterable[str] | None = None, assignment: str | None = None,
             shard: tuple[int, int] | None = None) -> str:
    """The default run directory name: results/runs/<name>/<dataset> (a planner that uses no model,
    the oracle or a plugin with `uses_model = False`, is named by the method alone). With `http`,
    `model` is the id a server lists (HTTPBackend's identity), named by `safe_name`, and `-http` ends it.
    Rule options other than the rule set's defaults, an assignment file and a shard each add a part."""
    if method == "oracle" or not uses_model:
        parts = [method]
    elif http:
        parts = [method, safe_name(model)] + ([Path(adapter).stem] if adapter else []) + [f"n{demos}"] \
            + (["grammar"] if grammar else []) + ["http"]
    else:
        stem = Path(model or DEFAULT_MODEL).name
        parts = [method, stem[:-5] if stem.endswith(".gguf") else stem]
        if adapter:
            parts.append(Path(adapter).stem)
        parts.append(f"n{demos}")
        if grammar:
            parts.append("grammar")
        if replay:
            parts.append("replay")
    if rules != "mldt":
        parts.append(rules)
    if rule_options is not None:
        defaults = sim.DEFAULT_OPTIONS[rules]
        parts += [f"no-{o}" for o in sorted(defaults - set(rule_options))] + sorted(set(rule_options) - defaults)
    if assignment:
        parts.append(Path(assignment).stem)
    if shard is not None:
        parts.append(f"shard{shard[0]}of{shard[1]}")
    return "-".join(parts)


def eval_settings(dataset: str, method: str, demos: int, grammar: bool, rules: str, limit: int | None,
                  all_tasks: Sequence, model: str | None, adapter: str | None,
                  rule_options: Iterable[str] | None = None) -> dict:
    """The settings a run's manifest holds (the backend adds its own identity: model, sha256...);
    `rule_options` None: the rule set's defaults."""
    options = sim.DEFAULT_OPTIONS[rules] if rule_options is None else rule_options
    return {"dataset": dataset, "split": "test", "tasks": len(all_tasks), "method": method, "demos": demos,
            "grammar": bool(grammar), "rules": rules, "rule_options": sorted(options), "limit": limit,
            "model": None if method == "oracle" else Path(model or DEFAULT_MODEL).name,
            "adapter": Path(adapter).name if adapter else None,
            "dataset_sha256": tasks_sha256(all_tasks)}


def parse_shard(text: str) -> tuple[int, int]:
    """(I, N) from "I/N", with 1 <= I <= N; a RunError saying what to write otherwise."""
    part, _, count = str(text).partition("/")
    if not (part.isascii() and count.isascii() and part.isdigit() and count.isdigit()) \
            or not 1 <= int(part) <= int(count):
        raise RunError(f"--shard {text!r}: write I/N with 1 <= I <= N, e.g. --shard 2/4")
    return int(part), int(count)


def shard_tasks(tasks: Sequence, shard: tuple[int, int]) -> list:
    """The tasks of shard (I, N) (runs.py): every N-th task in task-id order, from the I-th."""
    part, count = shard
    return sorted(tasks, key=lambda task: task.task_id)[part - 1::count]


def evaluate_dataset(dataset: str, method: str, backend, run_dir: Path, *, demos: int = 0,
                     grammar: bool = False, rules: str = "mldt", limit: int | None = None,
                     model: str | None = None, adapter: str | None = None, order: bool = True,
                     progress: bool = True, load: Callable[[str], Sequence] | None = None,
                     planner=None, stop_when_decided: bool = False,
                     shard: tuple[int, int] | None = None, parallel: int = 1,
                     rule_options: Iterable[str] | None = None) -> list[dict]:
    """Load a test set (`load(dataset)`, default datagen's test split), make the planner (or take
    the given one, e.g. a plugin from `plugins.load_planner`) and run it (resumable) into `run_dir`.
    `stop_when_decided`: the kit's planners stop generating once the outcome under `rules` is
    decided (mldt.py), which gives the same scores for a fraction of the calls and tokens.
    `shard` (I, N): only that part of the tasks (`shard_tasks`; runs.py merges the parts).
    `parallel`: tasks planned at once (see `run`). `rule_options`: the options of `rules` the run
    scores (and decides) with, recorded in its manifest (None: the rule set's defaults)."""
    if load is None:
        load = datagen.load_tasks
    all_tasks = list(load(dataset))
    tasks = all_tasks[:limit]
    settings = eval_settings(dataset, method, demos, grammar, rules, limit, all_tasks, model, adapter, rule_options)
    if backend is None:
        settings["model"] = None         # the oracle, or a plugin that uses no model
    if shard is not None:
        tasks = shard_tasks(tasks, shard)
        settings["shard"] = f"{shard[0]}/{shard[1]}"
    if planner is None:
        options = {"stop_when_decided": rules, "decided_options": settings["rule_options"]} \
            if stop_when_decided and method != "oracle" else {}
        planner = mldt.make_planner(method, demos=demos, grammar=grammar, **options)
    else:
        settings["plugin"] = planner.identity if isinstance(planner, plugins.PluginPlanner) \
            else plugins.plugin_identity(planner)               # changed student code: resume refused
    key = prompt_order(tasks, planner, backend) if order and backend is not None else None
    return run(tasks, planner, backend, run_dir, settings, order=key, progress=progress,
               label=f"{dataset}/{method}", parallel=parallel, known=all_tasks)


# ----------------------------------------------------------------------------- mldt eval

def register(subparsers) -> None:
    register_merge(subparsers)
    p = subparsers.add_parser("eval", help="evaluate a method on test sets (resumable runs)",
                              description="Plan every task of a test set, execute the plans, and write "
                              "one record per task to <run>/records.jsonl (resumable).")
    p.add_argument("--dataset", choices=DATASETS + ("all",), help="the test set (or all); or --assignment")
    p.add_argument("--assignment", metavar="A.json", help="only an assignment's tasks (mldt assignment), "
                   "scored under its rules; the run is named after the file")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--method", choices=METHODS)
    which.add_argument("--planner", metavar="FILE.py:Class|module:Class",
                       help="a planner plugin; this IMPORTS AND RUNS that code with your rights "
                            "(see docs/grading.md: run students' code in a throwaway container or account)")
    p.add_argument("--model", help=f"a model alias, a .gguf path or an http(s):// URL (default {DEFAULT_MODEL}); "
                                   "with --replay, it picks one backend of a file that recorded several")
    p.add_argument("--adapter", help="LoRA adapter (.gguf)")
    p.add_argument("--demos", type=int, default=0, help="retrieved demos per prompt (N)")
    p.add_argument("--limit", type=int, help="only the first K tasks (by task id); may grow on resume")
    p.add_argument("--grammar", action="store_true", help="grammar-constrained decoding")
    p.add_argument("--rules", choices=("mldt", "vh"), default="mldt", help="executor rules")
    p.add_argument("--rule-options", metavar="NAMES", help=f"comma-separated rule options ({', '.join(sim.OPTIONS)}) "
                   "instead of the rule set's defaults, or 'none' (docs/protocol-fidelity.md); e.g. the "
                   "rules before unity: --rule-options " + ",".join(sim.VH_FIXES))
    p.add_argument("--stop-when-decided", action="store_true",
                   help="stop generating once the executor's outcome is decided: the same SR, Exe, "
                        "GCR and errors for a fraction of the calls and tokens (mldt.py)")
    p.add_argument("--run", dest="run_dir", type=Path,
                   help="run directory (with --dataset all: one subfolder per set)")
    p.add_argument("--replay", help="replay completions from this transcript file instead of a model")
    p.add_argument("--no-order", action="store_true", help="keep task-id order (no KV-cache ordering)")
    p.add_argument("--shard", metavar="I/N", help="only shard I of N of the tasks (every N-th task by id, "
                   "from the I-th), so that N machines share a row; `mldt merge` joins the N run directories")
    p.add_argument("--parallel", type=int, default=1, metavar="K",
                   help="plan K tasks at once; a local model decodes their calls together in one batch "
                        "(the same records as K=1, in the same order)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="a backend setting, e.g. repeat_penalty=1.1 (the paper's) or threads=2; those that "
                        "change the answers are recorded in the run's manifest, so a run made without them "
                        "refuses them")
    p.add_argument("--task-timeout", type=float, metavar="S",
                   help=f"a plugin's time limit per task in seconds (default {plugins.DEFAULT_TIMEOUT:.0f}; 0: none); "
                        "a task past it is recorded with error type timeout")
    p.add_argument("--fresh", action="store_true",
                   help="start the run directory over (with --dataset all, each set's folder); only a "
                        "directory holding a kit manifest.json is removed")
    p.set_defaults(run=cmd_eval)


def cmd_eval(args) -> int:
    if args.demos < 0 or (args.limit is not None and args.limit < 1) or args.parallel < 1:
        print("error: --demos must be >= 0, --limit >= 1 and --parallel >= 1", file=sys.stderr)
        return 2
    if args.task_timeout is not None and (not 0 <= args.task_timeout < 1e9 or not args.planner):
        print("error: --task-timeout takes seconds >= 0 and applies to --planner plugins only", file=sys.stderr)
        return 2
    try:
        args.tasks_of = _tasks_of(args)
    except (course.AssignmentError, DataError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    options = rule_options(args.rules, args.rule_options)
    if options is None:
        return 2
    planner = None
    if args.planner:
        timeout = plugins.DEFAULT_TIMEOUT if args.task_timeout is None else args.task_timeout
        try:
            planner = plugins.PluginPlanner(args.planner, timeout=timeout)
        except plugins.PlannerLoadError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        args.method = f"plugin-{planner.name}"
    try:
        return _evaluate(args, planner, options)
    finally:
        if planner is not None:
            planner.close()


def _tasks_of(args):
    """With --assignment, a loader of each set's assignment tasks (and the rules and sets set from it);
    else None (each set's test tasks)."""
    if not args.assignment:
        if not args.dataset:
            raise course.AssignmentError("give --dataset D (or all), or --assignment A.json")
        return None
    assignment = course.load_assignment(args.assignment)
    clash = course.settings_agree(assignment, args.dataset, None, None)
    if clash:
        raise course.AssignmentError(clash)
    args.rules, args.sets = assignment.rules, assignment.datasets
    return lambda dataset: [t for t in assignment.tasks if t.dataset == dataset]


def _evaluate(args, planner, options: list[str]) -> int:
    datasets = args.sets if args.assignment else DATASETS if args.dataset == "all" else (args.dataset,)
    uses_model = planner is None or planner.uses_model
    if not uses_model and (args.model or args.adapter or args.replay):
        warn(f"{planner.name} sets uses_model = False: --model, --adapter and --replay are not used")
    model = args.model if uses_model else None
    try:
        backend = None
        if uses_model and str(model).startswith(("http://", "https://")) and not args.replay:
            backend = open_model(args.method, model, args.adapter, None, backends.parse_settings(args.set),
                                 parallel=args.parallel)
            model = backend.identity()["model"]   # a server's run is named by the model it serves
        shard = parse_shard(args.shard) if args.shard else None
        name = run_name(args.method, model, args.adapter if uses_model else None, args.demos, args.grammar,
                        args.rules, replay=bool(args.replay) and uses_model, uses_model=uses_model,
                        http=backend is not None, rule_options=options, assignment=args.assignment, shard=shard)
        run_dirs = [_run_dir(args, name, dataset) for dataset in datasets]
        if args.fresh:
            for run_dir in run_dirs:
                start_over(run_dir)
        if backend is None and uses_model:
            backend = open_model(args.method, model, args.adapter, args.replay, backends.parse_settings(args.set),
                                 parallel=args.parallel)
        everything = []
        for dataset, run_dir in zip(datasets, run_dirs):
            records = evaluate_dataset(dataset, args.method, backend, run_dir, demos=args.demos,
                                       grammar=args.grammar, rules=args.rules, limit=args.limit,
                                       model=model, adapter=args.adapter if uses_model else None,
                                       planner=planner, stop_when_decided=args.stop_when_decided, shard=shard,
                                       parallel=args.parallel, rule_options=options, load=args.tasks_of,
                                       order=not (args.no_order or args.planner))  # plugin code runs once
            everything += records
            print(summary_line(f"{dataset}/{args.method}", records) + f"\n  records: {run_dir / RECORDS}")
        if len(datasets) > 1:
            print(summary_line(f"pooled/{args.method}", everything))
    except (RunError, llm.LLMError, GrammarError, DataError, OSError, plugins.PlannerLoadError) as err:
        print(f"error: {err}", file=sys.stderr)       # a missing model, corrupt data, a changed plugin...
        return 2
    return 0


def _run_dir(args, name: str, dataset: str) -> Path:
    if args.run_dir is None:
        return RUNS_DIR / name / dataset
    several = args.dataset == "all" or (args.assignment and len(args.sets) > 1)
    return args.run_dir / dataset if several else args.run_dir


def rule_options(rules: str, text: str | None) -> list[str] | None:
    """The rule options --rule-options names (the rule set's defaults without it), or None after an
    error message naming the unknown ones."""
    if text is None:
        return sorted(sim.DEFAULT_OPTIONS[rules])
    names = [] if text.strip() == "none" else [n.strip() for n in text.split(",") if n.strip()]
    unknown = sorted(set(names) - set(sim.OPTIONS))
    if unknown:
        print(f"error: --rule-options: unknown {', '.join(unknown)}; the options are {', '.join(sim.OPTIONS)} "
              "(or 'none')", file=sys.stderr)
        return None
    return sorted(set(names))

def merge(out_dir: Path, shard_dirs: Sequence[Path]) -> list[dict]:
    """Merge the run directories of the N shards of one run into `out_dir`; its records."""
    if (out_dir / MANIFEST).exists() or (out_dir / RECORDS).exists():
        raise RunError(f"{out_dir} holds a run already; merge into a new directory")
    loaded = [(Path(d), *evaluate.load_run(d)) for d in shard_dirs]
    parts, first = {}, None
    for run_dir, manifest, records in loaded:
        shard = manifest["settings"].get("shard")
        if shard is None:
            raise RunError(f"{run_dir} is not a shard (its manifest has no settings.shard)")
        part, count = parse_shard(shard)
        whole = {**manifest, "settings": {k: v for k, v in manifest["settings"].items() if k != "shard"}}
        if first is None:
            first = whole
        elif differences := evaluate.manifest_differences(first, whole):
            raise RunError(f"{run_dir} is a shard of another run than {loaded[0][0]}:\n  " + "\n  ".join(differences))
        if parts and count != next(iter(parts.values()))[1]:
            raise RunError(f"{run_dir} is shard {shard}, of another split than {loaded[0][0]} "
                           f"({loaded[0][1]['settings']['shard']}): give each of the N shards of the run once")
        if part in parts:
            raise RunError(f"{run_dir} and {parts[part][0]} are both shard {shard}")
        parts[part] = (run_dir, count, records)
    if set(parts) != set(range(1, count + 1)):
        found = ", ".join(f"{p}/{count}" for p in sorted(parts))
        raise RunError(f"the shards given are {found}: give each of the N shards of the run once")
    records, seen = [], {}
    for run_dir, _, shard_records in parts.values():
        for record in shard_records:
            if record["task_id"] in seen:
                raise RunError(f"task {record['task_id']} is in both {seen[record['task_id']]} and {run_dir}")
            seen[record["task_id"]] = run_dir
            records.append(record)
    records.sort(key=lambda record: record["task_id"])
    out_dir.mkdir(parents=True, exist_ok=True)
    evaluate.write_atomic(out_dir / RECORDS, "".join(evaluate.canonical_json(r) + "\n" for r in records).encode())
    evaluate.write_json_atomic(out_dir / MANIFEST, first)     # last: a merge cut short leaves no run
    return records


def register_merge(subparsers) -> None:
    p = subparsers.add_parser("merge", help="merge the run directories of the shards of one run (eval --shard)",
                              description="Merge the run directories of the N shards of one run into one run.")
    p.add_argument("out", type=Path, help="the new run directory")
    p.add_argument("shards", type=Path, nargs="+", help="the shards' run directories (eval --shard I/N --run DIR)")
    p.set_defaults(run=cmd_merge)


def cmd_merge(args) -> int:
    try:
        records = merge(args.out, args.shards)
    except (RunError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(summary_line(f"merged {len(args.shards)} shards", records) + f"\n  records: {args.out / RECORDS}")
    return 0
