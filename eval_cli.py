"""`mldt eval`: the command that evaluates a method on test sets, over evaluate.py's resumable runs."""
from __future__ import annotations

import sys
from pathlib import Path

import backends
import course
import llm
import plugins
import sim
from datagen import DataError
from evaluate import (DEFAULT_MODEL, RECORDS, RUNS_DIR, RunError, evaluate_dataset, open_model, parse_shard, run_name,
                      start_over)
from grammar import GrammarError
from kit import DATASETS, METHODS, warn
from metrics import summary_line


def register(subparsers) -> None:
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
    defaults = sim.DEFAULT_OPTIONS[args.rules]
    suffix = "".join(f"-no-{o}" for o in sorted(defaults - set(options))) + \
        "".join(f"-{o}" for o in sorted(set(options) - defaults))
    try:
        backend = None
        if uses_model and str(model).startswith(("http://", "https://")) and not args.replay:
            backend = open_model(args.method, model, args.adapter, None, backends.parse_settings(args.set),
                                 parallel=args.parallel)
            model = backend.identity()["model"]   # a server's run is named by the model it serves
        name = run_name(args.method, model, args.adapter if uses_model else None, args.demos, args.grammar,
                        args.rules, replay=bool(args.replay) and uses_model, uses_model=uses_model,
                        http=backend is not None) + suffix
        if args.assignment:
            name += f"-{Path(args.assignment).stem}"
        shard = parse_shard(args.shard) if args.shard else None
        if shard is not None and args.run_dir is None:
            name += f"-shard{shard[0]}of{shard[1]}"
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
