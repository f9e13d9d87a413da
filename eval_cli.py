"""`mldt eval`: the command that evaluates a method on test sets, over evaluate.py's resumable runs."""
from __future__ import annotations

import sys
from pathlib import Path

import backends
import llm
import plugins
import sim
from datagen import DataError
from evaluate import (DEFAULT_MODEL, RECORDS, RUNS_DIR, RunError, evaluate_dataset, open_model, parse_shard,
                      run_name)
from grammar import GrammarError
from kit import DATASETS, METHODS
from metrics import summary_line


def register(subparsers) -> None:
    p = subparsers.add_parser("eval", help="evaluate a method on test sets (resumable runs)",
                              description="Plan every task of a test set, execute the plans, and write "
                              "one record per task to <run>/records.jsonl (resumable).")
    p.add_argument("--dataset", required=True, choices=DATASETS + ("all",))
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
    p.set_defaults(run=cmd_eval)


def cmd_eval(args) -> int:
    if args.demos < 0 or (args.limit is not None and args.limit < 1) or args.parallel < 1:
        print("error: --demos must be >= 0, --limit >= 1 and --parallel >= 1", file=sys.stderr)
        return 2
    datasets = DATASETS if args.dataset == "all" else (args.dataset,)
    planner = None
    if args.planner:
        try:
            planner = plugins.load_planner(args.planner)
        except plugins.PlannerLoadError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        args.method = f"plugin-{planner.name}"
    options = rule_options(args.rules, args.rule_options)
    if options is None:
        return 2
    name = run_name(args.method, args.model, args.adapter, args.demos, args.grammar, args.rules,
                    replay=bool(args.replay))
    defaults = sim.DEFAULT_OPTIONS[args.rules]
    name += "".join(f"-no-{o}" for o in sorted(defaults - set(options))) + \
        "".join(f"-{o}" for o in sorted(set(options) - defaults))
    try:
        shard = parse_shard(args.shard) if args.shard else None
        if shard is not None and args.run_dir is None:
            name += f"-shard{shard[0]}of{shard[1]}"
        backend = open_model(args.method, args.model, args.adapter, args.replay, backends.parse_settings(args.set),
                             parallel=args.parallel)
        everything = []
        for dataset in datasets:
            if args.run_dir is None:
                run_dir = RUNS_DIR / name / dataset
            else:
                run_dir = args.run_dir / dataset if args.dataset == "all" else args.run_dir
            records = evaluate_dataset(dataset, args.method, backend, run_dir, demos=args.demos,
                                       grammar=args.grammar, rules=args.rules, limit=args.limit,
                                       model=args.model, adapter=args.adapter, planner=planner,
                                       stop_when_decided=args.stop_when_decided, shard=shard,
                                       parallel=args.parallel, rule_options=options,
                                       order=not (args.no_order or args.planner))  # plugin code runs once
            everything += records
            print(summary_line(f"{dataset}/{args.method}", records) + f"\n  records: {run_dir / RECORDS}")
        if len(datasets) > 1:
            print(summary_line(f"pooled/{args.method}", everything))
    except (RunError, llm.LLMError, GrammarError, DataError, OSError) as err:   # a missing model, corrupt data...
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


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
