"""The kit's main job: `mldt reproduce` (what `make reproduce` runs) and `mldt report`.

1. **Rebuild** (no model): every shipped run, `data/transcripts/<run>/<dataset>.manifest.json`, is
   replayed from its transcript (`data/transcripts/<model>[+<adapter>].jsonl.gz`, named in the manifest's
   `transcript`) through the same planner and executor into `results/runs/reproduce/<run>/<dataset>/`;
   the oracle rows are recomputed; the report is written to `results/report/`.
2. **Spot check**: a few tasks per test set for MLDT and Embodied (and fine-tuned MLDT where its
   adapter ships) with the real default model. The planner is fed the transcript's completions (so it
   follows the shipped run exactly), and every live completion is compared byte for byte with the
   transcript's; the match rate is printed and reported.
3. **Live** (`--live`, `make reproduce LIVE=1`; live.py): the rows of the plan again with the live
   model, one resumable run directory per dataset x row under `results/runs/live/`; `--ship` writes
   the finished runs' manifests into `data/transcripts/`. Both first retire the runs of an adapter
   retrained since (`live.retire_stale`), so that no row mixes two adapters.

The plan is the shipped run, one `Row` per row of the tables. LIVE_PLAN: the oracle, MLDT, Embodied
and ReAct with N=3 retrieved demos (the paper's MLDT-ft and Table-3 settings, here for a small local
model), then the two MLDT ablations; then `tuned_plan()`: every method fine-tuned, with its shipped
adapter and no demos (the paper's main setting), each adapter with its own transcript store.
"""
from __future__ import annotations

import shutil
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple, Sequence

import datagen
import evaluate
import fetch
import live
from backends import llm
import mldt
import report
import runs
from datagen import DataError
from evaluate import DATASETS, RUNS_DIR, RunError
from kit import LLM_METHODS, METHODS, ROOT
from backends.transcripts import ReplayBackend, TranscriptStore

TRANSCRIPTS_DIR = ROOT / "data" / "transcripts"
REPRODUCE_DIR = RUNS_DIR / "reproduce"
ADAPTERS_DIR = ROOT / "adapters"
SPOT_CALLS = 2          # live calls per spot-checked task of the fine-tuned row


# ----------------------------------------------------------------------------- the plan

@dataclass(frozen=True)
class Row:
    """A row of the tables: `method` with `demos` retrieved demonstrations, on `model` (a fetch.MODELS
    alias or a .gguf path), fine-tuned with the LoRA `adapter` (a .gguf path) or not."""
    method: str
    demos: int = 0
    adapter: str | None = None
    model: str = evaluate.DEFAULT_MODEL

    @property
    def name(self) -> str:
        """Its run name: its folder in data/transcripts/ and results/runs/*/."""
        return runs.run_name(self.method, self.model, self.adapter, self.demos, False, "mldt")


@dataclass(frozen=True)
class Spot:
    """A spot-check entry: the first tasks of `row` on `datasets`, the first `calls` model calls of
    each compared live (None: spot_check's calls_per_task)."""
    row: Row
    datasets: tuple[str, ...] = DATASETS
    calls: int | None = None


class ShippedRun(NamedTuple):
    """A shipped run: its row's run name, its test set, its manifest and its transcript store."""
    name: str
    dataset: str
    manifest: dict
    transcript: Path


LIVE_PLAN = (Row("oracle"), Row("mldt", 3), Row("embodied", 3), Row("react", 3), Row("mldt-goal", 3),
             Row("mldt-task", 3))
TUNED_METHODS = tuple(row.method for row in LIVE_PLAN if row.method in LLM_METHODS)   # in the live plan's order
# The live spot check of `make reproduce`, chosen to cover the model, both demo rows (each set by one
# of them) and the fine-tuned MLDT adapter in about a minute and a half on 2 cores: N=3 prompts are
# prefill-bound at about 2,000 tokens each, the fine-tuned ones short. spot_plan adds the MLDT
# adapter on every set, SPOT_CALLS calls per task.
SPOT_PLAN = (Spot(Row("mldt", 3), ("indistribution", "longtasks"), 1),
             Spot(Row("embodied", 3), ("novelscenes", "noveltasks"), 1))


def adapter_path(model: str, method: str, adapters: Path = ADAPTERS_DIR) -> Path:
    """Where `mldt tune` puts the adapter of `method` for `model`: `adapters/<model>-<method>.gguf`."""
    return adapters / f"{Path(model).name.removesuffix('.gguf')}-{method}.gguf"


def tuned_plan(model: str = evaluate.DEFAULT_MODEL, adapters: Path = ADAPTERS_DIR) -> tuple[Row, ...]:
    """The fine-tuned rows of the plan: every method of TUNED_METHODS (in that order) whose adapter
    (`adapter_path`) is in `adapters`, with 0 demos."""
    return tuple(Row(method, 0, str(path), model) for method in TUNED_METHODS
                 if (path := adapter_path(model, method, adapters)).is_file())


def live_plan(rows: str = "all", methods: Sequence[str] | None = None, adapters: Path = ADAPTERS_DIR,
              model: str = evaluate.DEFAULT_MODEL) -> tuple[Row, ...]:
    """The rows `mldt reproduce --live` runs for `model`: all, the oracle and the rows with demos
    (LIVE_PLAN), or the fine-tuned rows (`tuned_plan`), keeping only `methods` where given."""
    demos, tuned = tuple(replace(row, model=model) for row in LIVE_PLAN), tuned_plan(model, adapters=adapters)
    plan = {"all": demos + tuned, "demos": demos, "tuned": tuned}[rows]
    if methods:
        plan = tuple(row for row in plan if row.method in methods)
    if not plan:
        raise RunError(f"no {rows} rows for --methods {' '.join(methods)}" if methods else
                       f"no adapters in {_shown(adapters)}: train them (`make finetune`) or run the other rows "
                       f"(--rows demos)")
    return plan


def spot_plan(calls: int | None = None) -> tuple[Spot, ...]:
    """The spot check of the default model: SPOT_PLAN, then fine-tuned MLDT on every set where its
    adapter ships, SPOT_CALLS calls per task; `calls` overrides every entry's."""
    plan = SPOT_PLAN + tuple(Spot(row, DATASETS, SPOT_CALLS) for row in tuned_plan() if row.method == "mldt")
    return plan if calls is None else tuple(replace(spot, calls=calls) for spot in plan)


# The other models' spot check, where the model file is here and rows of it ship (an entry whose row
# does not ship is skipped).
GEMMA = "gemma3-270m"
OTHER_SPOT_PLAN = (
    Spot(Row("mldt", 3, None, GEMMA), ("indistribution",), 1),
    Spot(Row("mldt", 0, str(adapter_path(GEMMA, "mldt")), GEMMA), ("indistribution",), SPOT_CALLS),
    # its fine-tuned baselines and ablations (issue 49), one call each
    Spot(Row("embodied", 0, str(adapter_path(GEMMA, "embodied")), GEMMA), ("novelscenes",), 1),
    Spot(Row("react", 0, str(adapter_path(GEMMA, "react")), GEMMA), ("noveltasks",), 1),
    Spot(Row("mldt-goal", 0, str(adapter_path(GEMMA, "mldt-goal")), GEMMA), ("longtasks",), 1),
    Spot(Row("mldt-task", 0, str(adapter_path(GEMMA, "mldt-task")), GEMMA), ("indistribution",), 1),
)


# ----------------------------------------------------------------------------- backends

def replay_backend(path: Path, identity: dict | None = None):
    """Completions from the transcript at `path`, for the backend `identity` (the run manifest's)."""
    store = _stores.get(path) or _stores.setdefault(path, TranscriptStore(path))
    return ReplayBackend(store, identity=identity)


_stores: dict = {}


class SpotCheck:
    """Answers from the transcript (so the planner follows the shipped run) and compares each live
    completion with it, for at most `budget` calls per task (`next_task()`); `compared`, `matched`
    and the first few `mismatches` are kept."""

    def __init__(self, live, replay, budget: int | None = None):
        self.live, self.replay, self.budget = live, replay, budget
        self.compared = self.matched = self.in_task = 0
        self.mismatches: list[dict] = []

    def next_task(self) -> None:
        self.in_task = 0

    def identity(self) -> dict:
        return self.replay.identity()

    def complete(self, prompt, max_tokens, stop=(), grammar=None, until=None):
        shipped = self.replay.complete(prompt, max_tokens, stop=stop, grammar=grammar, until=until)
        if self.budget is not None and self.in_task >= self.budget:
            return shipped                  # enough live calls for this task: follow the transcript
        fresh = self.live.complete(prompt, max_tokens, stop=stop, grammar=grammar, until=until)
        self.compared, self.in_task = self.compared + 1, self.in_task + 1
        if fresh.text == shipped.text:
            self.matched += 1
        elif len(self.mismatches) < 5:
            self.mismatches.append({"prompt_sha256": evaluate.sha256_text(prompt),
                                    "shipped": shipped.text[:200], "live": fresh.text[:200]})
        return shipped

    def __getattr__(self, name):
        return getattr(self.replay, name)


# ----------------------------------------------------------------------------- shipped transcripts

def shipped_runs(root: Path = TRANSCRIPTS_DIR) -> list[ShippedRun]:
    """Every shipped run in `root`, sorted."""
    found = []
    for manifest_path in sorted(root.glob("*/*.manifest.json")) if root.exists() else []:
        dataset = manifest_path.name[: -len(".manifest.json")]
        manifest = evaluate.read_manifest(manifest_path, live.RESTORE)
        transcript = root / manifest.get("transcript", "")
        if not manifest.get("transcript") or not transcript.is_file():
            raise RunError(f"{manifest_path} names the transcript {manifest.get('transcript')!r}, which is "
                           f"not in {root}; ship again (`mldt reproduce --live --ship`) or restore it")
        found.append(ShippedRun(manifest_path.parent.name, dataset, manifest, transcript))
    return found


def shipped_plans(run: str, transcripts: Path = TRANSCRIPTS_DIR) -> list[tuple]:
    """(task, plan) for every task of the shipped run `run` (a row's name, e.g.
    mldt-smollm2-135m-smollm2-135m-mldt-n0) on every set it ships, replayed with no model."""
    plans = []
    for shipped in shipped_runs(transcripts):
        if shipped.name == run:
            planner, backend = manifest_planner(shipped.manifest), shipped_backend(shipped)
            plans += [(task, planner.plan(task, backend).plan) for task in datagen.load_tasks(shipped.dataset)]
    return plans


def shipped_backend(shipped: ShippedRun):
    """The replay of a shipped run: its transcript's completions for its manifest's backend."""
    return replay_backend(shipped.transcript, shipped.manifest["backend"])


def replay_shipped(out_root: Path = REPRODUCE_DIR, transcripts: Path = TRANSCRIPTS_DIR,
                   progress: bool = True, load=None) -> list[Path]:
    """Replay every shipped run into a run directory under `out_root`; the run directories."""
    dirs = []
    for shipped in shipped_runs(transcripts):
        manifest = shipped.manifest
        settings = manifest["settings"]
        run_dir = out_root / shipped.name / shipped.dataset
        rules, options = evaluate.run_rules(settings)
        runs.evaluate_dataset(
            shipped.dataset, settings["method"], shipped_backend(shipped), run_dir,
            demos=settings.get("demos", 0), grammar=settings.get("grammar", False),
            rules=rules, rule_options=options, limit=settings.get("limit"),
            model=settings.get("model"), adapter=settings.get("adapter"), order=False, progress=progress,
            load=load, stop_when_decided=bool(manifest["planner"].get("stop_when_decided")))
        dirs.append(run_dir)
    return dirs


def oracle_runs(out_root: Path, progress: bool = True, load=None) -> list[Path]:
    dirs = []
    for dataset in DATASETS:
        run_dir = out_root / "oracle" / dataset
        runs.evaluate_dataset(dataset, "oracle", None, run_dir, progress=progress, load=load)
        dirs.append(run_dir)
    return dirs


def manifest_planner(manifest: dict):
    """The planner a run's manifest describes: method, demos, grammar and stop_when_decided (deciding
    with the run's rule options)."""
    settings, cut = manifest["settings"], manifest["planner"].get("stop_when_decided")
    decide = {"stop_when_decided": cut, "decided_options": evaluate.run_rules(settings)[1]} if cut else {}
    return mldt.make_planner(settings["method"], demos=settings.get("demos", 0),
                             grammar=settings.get("grammar", False), **decide)


def spot_check(tasks_per_dataset: int = 1, plan: Sequence[Spot] | None = None, backend=None,
               transcripts: Path = TRANSCRIPTS_DIR, progress: bool = True, load=None,
               calls_per_task: int | None = None) -> dict:
    """Rerun the first few tasks of each shipped run that an entry of `plan` (default `spot_plan()`)
    names live (each model and adapter opened once; `backend` stands in for every model), the first
    calls of each task (the entry's, else `calls_per_task`; all when both are None), and compare every
    live completion byte for byte with the transcript's."""
    if load is None:
        load = datagen.load_tasks
    if plan is None:
        plan = spot_plan(calls_per_task)
    shipped = {(run.name, run.dataset): run for run in shipped_runs(transcripts)}
    totals = {"compared": 0, "matched": 0, "tasks": 0, "mismatches": [], "runs": []}
    backends = {}
    for spot in plan:
        row, calls = spot.row, calls_per_task if spot.calls is None else spot.calls
        for dataset in spot.datasets:
            if (row.name, dataset) not in shipped:
                continue
            run = shipped[(row.name, dataset)]
            # compare with the model under the run's runaway stop: full completions with full ones
            opened = (row.model, row.adapter, run.manifest["backend"].get("loop_stop", False))
            if opened not in backends:
                backends[opened] = backend or evaluate.open_model(row.method, row.model, row.adapter,
                                                               settings={"loop_stop": opened[2]})
            checker = SpotCheck(backends[opened], shipped_backend(run), calls)
            planner = manifest_planner(run.manifest)
            for task in list(load(dataset))[:tasks_per_dataset]:
                checker.next_task()
                planner.plan(task, checker)
                totals["tasks"] += 1
            totals["compared"] += checker.compared
            totals["matched"] += checker.matched
            totals["mismatches"] += checker.mismatches[: max(0, 5 - len(totals["mismatches"]))]
            totals["runs"].append(f"{row.name}/{dataset}")
            if progress:
                print(f"spot check {row.name}/{dataset}: {checker.matched}/{checker.compared} completions match",
                      file=sys.stderr)
    return totals


def spot_check_models(tasks_per_dataset: int = 1, calls_per_task: int | None = None,
                      transcripts: Path = TRANSCRIPTS_DIR) -> dict:
    """`spot_check` of the default model, then of each model of OTHER_SPOT_PLAN that is fetched and
    verified (`make model MODEL=...`; skipped otherwise), one model at a time, their figures added up."""
    totals = spot_check(tasks_per_dataset, calls_per_task=calls_per_task, transcripts=transcripts)
    for model in dict.fromkeys(spot.row.model for spot in OTHER_SPOT_PLAN):
        if fetch.verify(fetch.MODELS[model]) is not None:
            continue
        plan = tuple(spot for spot in OTHER_SPOT_PLAN if spot.row.model == model)
        more = spot_check(tasks_per_dataset, plan, transcripts=transcripts)
        for field in ("compared", "matched", "tasks", "runs"):
            totals[field] += more[field]
        totals["mismatches"] += more["mismatches"][: max(0, 5 - len(totals["mismatches"]))]
    return totals


# ----------------------------------------------------------------------------- commands

def tasks_for_table1() -> dict:
    return {d: datagen.load_tasks(d, "test") for d in DATASETS}


def register(subparsers) -> None:
    """`mldt report` and `mldt reproduce`."""
    p = subparsers.add_parser("report", help="tables, SVG figures and report.html from run directories")
    p.add_argument("--runs", type=Path, nargs="+", default=[RUNS_DIR],
                   help="run directories or folders holding them (default results/runs)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default results/report)")
    p.set_defaults(run=cmd_report)
    p = subparsers.add_parser("reproduce", help="rebuild the paper's tables from the shipped transcripts "
                              "and spot-check them live (the main job)")
    p.add_argument("--live", action="store_true", help="rerun everything live (hours; resumable)")
    p.add_argument("--spot", type=int, default=1, help="tasks per test set in the live spot check (0: none)")
    p.add_argument("--spot-calls", type=int, default=None,
                   help="live model calls compared per spot-checked task (default: 1 for the rows with "
                        f"demos, {SPOT_CALLS} for fine-tuned MLDT; see reproduce.SPOT_PLAN)")
    p.add_argument("--limit", type=int, help="with --live: only the first K tasks per set")
    p.add_argument("--model", default=evaluate.DEFAULT_MODEL,
                   help=f"with --live: the model alias (default {evaluate.DEFAULT_MODEL}; e.g. gemma3-270m, "
                        "whose rows get their own transcript store)")
    p.add_argument("--rows", choices=("all", "demos", "tuned"), default="all",
                   help="with --live: every row (default), only the oracle and the rows with N=3 demos "
                        "(LIVE_PLAN), or only the fine-tuned rows (the shipped adapters, no demos)")
    p.add_argument("--methods", nargs="+", choices=METHODS, metavar="METHOD",
                   help="with --live: only these methods' rows (e.g. one per core: `--methods react` "
                        "beside `--methods mldt embodied`)")
    p.add_argument("--parallel", type=int, default=1, metavar="K",
                   help="with --live: plan K tasks at once, their model calls decoded together in one "
                        "batch (the same records as K=1)")
    p.add_argument("--datasets", nargs="+", choices=DATASETS, default=None,
                   help="with --live: only these test sets (default all four); two runs of one row on "
                        "different sets may run at once, in one checkout: they share its store")
    p.add_argument("--shard", metavar="I/N", help="with --live: only shard I of N of each row's tasks (1-based; "
                   "docs/serving.md: a job array, and gathering the shards)")
    p.add_argument("--ship", action="store_true", help="copy finished live transcripts into data/transcripts "
                   "(with --live or alone; both first retire the runs of adapters retrained since)")
    p.add_argument("--no-report", action="store_true",
                   help="with --live: do not rebuild the report from the live rows (for chained runs)")
    p.add_argument("--out", type=Path, default=None, help="report folder (default results/report)")
    p.set_defaults(run=cmd_reproduce)



def _shown(path: Path) -> Path:
    """`path` relative to the kit, where it is inside it."""
    try:
        return path.relative_to(ROOT)
    except ValueError:
        return path


def _spans_sets(run_dir: Path) -> bool:
    """Whether a run is of an assignment that spans sets (`mldt grade --planners`): no row of the
    paper's tables. A manifest that cannot be read is left for load_run to report."""
    try:
        settings = evaluate.read_manifest(run_dir / evaluate.MANIFEST, "").get("settings")
    except RunError:
        return False
    return isinstance(settings, dict) and settings.get("dataset") is None and "assignment" in settings


def cmd_report(args) -> int:
    dirs = sorted({d for root in args.runs for d in ([root] if (root / evaluate.MANIFEST).exists()
                                                     else evaluate.find_runs(root))})
    spanning = [d for d in dirs if _spans_sets(d)]
    if spanning:
        print(f"note: left out {len(spanning)} run(s) of an assignment across sets, which are no row of the "
              f"paper's tables ({', '.join(map(str, spanning[:3]))}{', ...' if len(spanning) > 3 else ''}); "
              "`mldt grade` reports them", file=sys.stderr)
        dirs = [d for d in dirs if d not in spanning]
    if not dirs:
        print(f"error: no run directories under {', '.join(map(str, args.runs))}; run `mldt eval` "
              f"or `mldt reproduce` first", file=sys.stderr)
        return 2
    try:
        path = report.build_report(dirs, args.out or report.REPORT_DIR, tasks_for_table1())
    except (RunError, DataError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"report: {path}")
    return 0


def _ship() -> None:
    """`--ship`: the finished live runs into data/transcripts/ (live.ship)."""
    shipped = live.ship(live.LIVE_DIR, TRANSCRIPTS_DIR)
    print(f"shipped {len(shipped)} finished runs into {_shown(TRANSCRIPTS_DIR)}")


def cmd_reproduce(args) -> int:
    started = time.monotonic()
    try:
        if args.no_report and not args.live:
            raise RunError("--no-report goes with --live (the other commands exist to build the report)")
        if args.datasets and not args.live:
            raise RunError("--datasets goes with --live (the rebuild replays every shipped set)")
        if args.shard and not args.live:
            raise RunError("--shard goes with --live (the rebuild replays every shipped row whole)")
        shard = runs.parse_shard(args.shard) if args.shard else None
        if args.parallel < 1:
            raise RunError(f"--parallel {args.parallel}: give a whole number of tasks >= 1")
        plan = live_plan(args.rows, args.methods, model=args.model) if args.live else None
        if args.live or args.ship:
            adapters = None if plan is None else [row.adapter for row in plan if row.adapter]
            for path in live.retire_stale(live.LIVE_DIR, TRANSCRIPTS_DIR, ADAPTERS_DIR, only=adapters):
                print(f"retired {_shown(path)}: made with an adapter retrained since")
        if args.ship and not args.live:
            _ship()
            return 0
        if args.live:
            dirs = live.live_run(plan, TRANSCRIPTS_DIR, limit=args.limit, parallel=args.parallel,
                                 datasets=[d for d in DATASETS if d in (args.datasets or DATASETS)], shard=shard)
            check = None
            if args.ship:
                _ship()
            if args.no_report:
                print(f"done ({time.monotonic() - started:.0f} s); report not rebuilt (--no-report)")
                return 0
        else:
            shutil.rmtree(REPRODUCE_DIR, ignore_errors=True)
            dirs = oracle_runs(REPRODUCE_DIR) + replay_shipped(REPRODUCE_DIR)
            check = spot_check_models(args.spot, calls_per_task=args.spot_calls) if args.spot > 0 else None
    except (RunError, llm.LLMError, DataError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    path = report.build_report(dirs, args.out or report.REPORT_DIR, tasks_for_table1(), spot_check=check)
    print(f"report: {_shown(path)}  ({time.monotonic() - started:.0f} s)")
    if check is not None:
        print("spot check: " + (report.spot_check_line(check) if check["compared"] else
                                "no shipped transcripts of the default model to compare with"))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """`python reproduce.py [--live] [--ship] ...`: the same as `mldt reproduce`."""
    import argparse
    parser = argparse.ArgumentParser(prog="reproduce.py")
    sub = parser.add_subparsers(dest="command")
    register(sub)
    args = parser.parse_args(["reproduce", *(sys.argv[1:] if argv is None else argv)])
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
