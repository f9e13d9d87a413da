"""The kit's main job: `mldt reproduce` (what `make reproduce` runs) and `mldt report`.

1. **Rebuild** (no model): every shipped run, `data/transcripts/<run>/<dataset>.manifest.json`, is
   replayed from its transcript (`data/transcripts/<model>[+<adapter>].jsonl.gz`, named in the manifest's
   `transcript`) through the same planner and executor into `results/runs/reproduce/<run>/<dataset>/`;
   the oracle rows are recomputed; the report is written to `results/report/`.
2. **Spot check**: a few tasks per test set for MLDT and Embodied (and fine-tuned MLDT where its
   adapter ships) with the real default model. The planner is fed the transcript's completions (so it
   follows the shipped run exactly), and every live completion is compared byte for byte with the
   transcript's; the match rate is printed and reported.
3. **Live** (`--live`, `make reproduce LIVE=1`): the whole shipped run again with the live model, one
   resumable run directory per dataset x method under `results/runs/live/`; `--ship` copies the
   finished runs' manifests and the transcript into `data/transcripts/`. Both first retire the runs
   of an adapter retrained since (`retire_stale`), so that no row mixes two adapters.

The live plan is the shipped run. LIVE_PLAN: the oracle, MLDT, Embodied and ReAct with N=3 retrieved
demos (the paper's MLDT-ft and Table-3 settings, here for a small local model), then the two MLDT
ablations; then `tuned_plan()`: every method fine-tuned, with its shipped adapter and no demos (the
paper's main setting), each adapter with its own transcript store. What keeps it fast without changing
an output (decoding is greedy, so a prompt has one answer): all runs of a model share one transcript
store, and a call already in it (the same request made by another task, set or method: MLDT and
MLDT-goal share most action-level calls) is answered from it instead of recomputed; within a run the tasks
are ordered by their first prompt (evaluate.prompt_order), so consecutive prompts share their demos in
the model's KV cache; the planners stop generation at the paper's cut markers; a resumed run replays the
calls a killed task had already made.
"""
from __future__ import annotations

import contextlib
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Sequence

import datagen
import evaluate
import fetch
import llm
import mldt
import report
from datagen import DataError
from evaluate import DATASETS, RUNS_DIR, RunError
from kit import LLM_METHODS, METHODS, ROOT, warn
from transcripts import RecordingBackend, ReplayBackend, TranscriptStore

TRANSCRIPTS_DIR = ROOT / "data" / "transcripts"
REPRODUCE_DIR = RUNS_DIR / "reproduce"
LIVE_DIR = RUNS_DIR / "live"
ADAPTERS_DIR = ROOT / "adapters"
LIVE_PLAN = (("oracle", 0), ("mldt", 3), ("embodied", 3), ("react", 3), ("mldt-goal", 3), ("mldt-task", 3))
TUNED_METHODS = tuple(method for method, _ in LIVE_PLAN if method in LLM_METHODS)   # in the live plan's order
# The live spot check of `make reproduce`, chosen to cover the model, both demo rows (each set by one
# of them) and the fine-tuned MLDT adapter in about a minute and a half on 2 cores: N=3 prompts are
# prefill-bound at about 2,000 tokens each, the fine-tuned ones short. Entries (method, demos,
# datasets, model calls per task); tuned_plan adds the MLDT adapter on every set, 2 calls per task.
SPOT_PLAN = (("mldt", 3, ("indistribution", "longtasks"), 1), ("embodied", 3, ("novelscenes", "noveltasks"), 1))
STOP_WHEN_DECIDED = True   # the live run cuts what cannot change a score (mldt.py); its manifests say so
RESTORE = "restore the shipped file (`git checkout -- data/transcripts`)"
SPOT_CALLS = 2          # live calls per spot-checked task of the fine-tuned row


# ----------------------------------------------------------------------------- backends

def transcript_name(model: str, adapter: str | None = None) -> str:
    """The one transcript store of a model (and adapter): every method, set and demo count."""
    stem = Path(model).name
    stem = stem[:-5] if stem.endswith(".gguf") else stem
    return stem + (f"+{Path(adapter).stem}" if adapter else "") + ".jsonl.gz"


def store_loop_rule(transcripts: Path, store: str) -> str | bool:
    """The runaway rule (runaway.py) of the shipped rows recorded in `store`, so that a live run that
    grows them keeps their rule: one backend serves every row of a store. True (the model's own
    rule, fetch.ModelFile.loop_stop) where no shipped row names the store; False where its rows ran
    without the stop; a RunError where they ran under several rules (one live backend cannot grow
    them all)."""
    rules = {manifest["backend"].get("loop_stop", False)
             for _, _, manifest, path in shipped_runs(transcripts) if path.name == store}
    if len(rules) > 1:
        raise RunError(f"the shipped rows of {store} ran under several runaway rules "
                       f"({', '.join(sorted(map(str, rules)))}): grow them with `mldt eval --set loop_stop=...` "
                       "one rule at a time")
    return rules.pop() if rules else True


def recording_backend(backend, path: Path):
    """A live backend that records every completion in the transcript at `path` and answers from it
    the requests already there (same identity, prompt and parameters), so nothing is computed twice."""
    path.parent.mkdir(parents=True, exist_ok=True)
    store = TranscriptStore(path, fsync=True)   # on disk before the task's record references it
    return ReplayBackend(store, fallback=RecordingBackend(backend, store))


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
        live = self.live.complete(prompt, max_tokens, stop=stop, grammar=grammar, until=until)
        self.compared, self.in_task = self.compared + 1, self.in_task + 1
        if live.text == shipped.text:
            self.matched += 1
        elif len(self.mismatches) < 5:
            self.mismatches.append({"prompt_sha256": evaluate.sha256_text(prompt),
                                    "shipped": shipped.text[:200], "live": live.text[:200]})
        return shipped

    def __getattr__(self, name):
        return getattr(self.replay, name)


# ----------------------------------------------------------------------------- shipped transcripts

def shipped_runs(root: Path = TRANSCRIPTS_DIR) -> list[tuple[str, str, dict, Path]]:
    """(run name, dataset, manifest, transcript path) for every shipped run, sorted."""
    found = []
    for manifest_path in sorted(root.glob("*/*.manifest.json")) if root.exists() else []:
        dataset = manifest_path.name[: -len(".manifest.json")]
        manifest = evaluate.read_manifest(manifest_path, RESTORE)
        transcript = root / manifest.get("transcript", "")
        if not manifest.get("transcript") or not transcript.is_file():
            raise RunError(f"{manifest_path} names the transcript {manifest.get('transcript')!r}, which is "
                           f"not in {root}; ship again (`mldt reproduce --live --ship`) or restore it")
        found.append((manifest_path.parent.name, dataset, manifest, transcript))
    return found


def shipped_plans(run: str, transcripts: Path = TRANSCRIPTS_DIR) -> list[tuple]:
    """(task, plan) for every task of the shipped run `run` (a row's name, e.g.
    mldt-smollm2-135m-smollm2-135m-mldt-n0) on every set it ships, replayed with no model."""
    plans = []
    for name, dataset, manifest, transcript in shipped_runs(transcripts):
        if name == run:
            planner, backend = manifest_planner(manifest), replay_backend(transcript, manifest["backend"])
            plans += [(task, planner.plan(task, backend).plan) for task in datagen.load_tasks(dataset)]
    return plans


def replay_shipped(out_root: Path = REPRODUCE_DIR, transcripts: Path = TRANSCRIPTS_DIR,
                   progress: bool = True, load=None) -> list[Path]:
    """Replay every shipped run into a run directory under `out_root`; the run directories."""
    dirs = []
    for name, dataset, manifest, transcript in shipped_runs(transcripts):
        settings = manifest["settings"]
        run_dir = out_root / name / dataset
        rules, options = evaluate.run_rules(settings)
        evaluate.evaluate_dataset(
            dataset, settings["method"], replay_backend(transcript, manifest["backend"]), run_dir,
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
        evaluate.evaluate_dataset(dataset, "oracle", None, run_dir, progress=progress, load=load)
        dirs.append(run_dir)
    return dirs


def manifest_planner(manifest: dict):
    """The planner a run's manifest describes: method, demos, grammar and stop_when_decided (deciding
    with the run's rule options)."""
    settings, cut = manifest["settings"], manifest["planner"].get("stop_when_decided")
    decide = {"stop_when_decided": cut, "decided_options": evaluate.run_rules(settings)[1]} if cut else {}
    return mldt.make_planner(settings["method"], demos=settings.get("demos", 0),
                             grammar=settings.get("grammar", False), **decide)


def spot_plan(model: str = evaluate.DEFAULT_MODEL, calls: int | None = None) -> tuple:
    """The spot check's entries (method, demos, adapter, datasets, calls per task): SPOT_PLAN, then
    fine-tuned MLDT on every set where its adapter ships; `calls` overrides every entry's."""
    plan = tuple((method, demos, None, datasets, n) for method, demos, datasets, n in SPOT_PLAN)
    plan += tuple((method, demos, adapter, DATASETS, SPOT_CALLS)
                  for method, demos, adapter in tuned_plan(model) if method == "mldt")
    return plan if calls is None else tuple(entry[:4] + (calls,) for entry in plan)


def spot_check(tasks_per_dataset: int = 1, model: str = evaluate.DEFAULT_MODEL, live=None,
               transcripts: Path = TRANSCRIPTS_DIR, methods: Sequence[tuple] | None = None,
               progress: bool = True, load=None, calls_per_task: int | None = None) -> dict:
    """Rerun the first few tasks of each shipped run named in `methods` (entries (method, demos[,
    adapter[, datasets[, calls per task]]]), default `spot_plan()`) of `model` live (`live`, or each
    model and adapter opened once), the first calls of each task (`calls_per_task` where an entry
    gives none; all when both are None), and compare every live completion byte for byte with the
    transcript's."""
    if load is None:
        load = datagen.load_tasks
    if methods is None:
        methods = spot_plan(model, calls_per_task)
    shipped = {(name, dataset): (manifest, path) for name, dataset, manifest, path in shipped_runs(transcripts)}
    totals = {"compared": 0, "matched": 0, "tasks": 0, "mismatches": [], "runs": []}
    backends = {}
    for method, demos, *rest in methods:
        adapter = rest[0] if rest else None
        datasets = rest[1] if len(rest) > 1 else DATASETS
        calls = rest[2] if len(rest) > 2 else calls_per_task
        name = evaluate.run_name(method, model, adapter, demos, False, "mldt")
        for dataset in datasets:
            if (name, dataset) not in shipped:
                continue
            manifest, transcript = shipped[(name, dataset)]
            # compare with the model under the run's runaway stop: full completions with full ones
            opened = (adapter, manifest["backend"].get("loop_stop", False))
            if opened not in backends:
                backends[opened] = live or evaluate.open_model(method, model, adapter,
                                                               settings={"loop_stop": opened[1]})
            checker = SpotCheck(backends[opened], replay_backend(transcript, manifest["backend"]), calls)
            planner = manifest_planner(manifest)
            for task in list(load(dataset))[:tasks_per_dataset]:
                checker.next_task()
                planner.plan(task, checker)
                totals["tasks"] += 1
            totals["compared"] += checker.compared
            totals["matched"] += checker.matched
            totals["mismatches"] += checker.mismatches[: max(0, 5 - len(totals["mismatches"]))]
            totals["runs"].append(f"{name}/{dataset}")
            if progress:
                print(f"spot check {name}/{dataset}: {checker.matched}/{checker.compared} completions match",
                      file=sys.stderr)
    return totals


# The other models' spot check, where the model file is here and rows of it ship: entries as spot_plan's
# (an entry whose row does not ship is skipped).
OTHER_SPOT_PLANS = {"gemma3-270m": (("mldt", 3, None, ("indistribution",), 1),
                                    ("mldt", 0, str(ADAPTERS_DIR / "gemma3-270m-mldt.gguf"), ("indistribution",),
                                     SPOT_CALLS),
                                    # its fine-tuned baselines and ablations (issue 49), one call each
                                    ("embodied", 0, str(ADAPTERS_DIR / "gemma3-270m-embodied.gguf"),
                                     ("novelscenes",), 1),
                                    ("react", 0, str(ADAPTERS_DIR / "gemma3-270m-react.gguf"), ("noveltasks",), 1),
                                    ("mldt-goal", 0, str(ADAPTERS_DIR / "gemma3-270m-mldt-goal.gguf"),
                                     ("longtasks",), 1),
                                    ("mldt-task", 0, str(ADAPTERS_DIR / "gemma3-270m-mldt-task.gguf"),
                                     ("indistribution",), 1))}


def spot_check_models(tasks_per_dataset: int = 1, calls_per_task: int | None = None,
                      transcripts: Path = TRANSCRIPTS_DIR) -> dict:
    """`spot_check` of the default model, then of each model of OTHER_SPOT_PLANS that is fetched and
    verified (`make model MODEL=...`; skipped otherwise), their figures added up."""
    totals = spot_check(tasks_per_dataset, calls_per_task=calls_per_task, transcripts=transcripts)
    for model, plan in OTHER_SPOT_PLANS.items():
        if fetch.verify(fetch.MODELS[model]) is not None:
            continue
        more = spot_check(tasks_per_dataset, model=model, methods=plan, transcripts=transcripts)
        for field in ("compared", "matched", "tasks", "runs"):
            totals[field] += more[field]
        totals["mismatches"] += more["mismatches"][: max(0, 5 - len(totals["mismatches"]))]
    return totals


# ----------------------------------------------------------------------------- live run

def tuned_plan(model: str = evaluate.DEFAULT_MODEL, adapters: Path = ADAPTERS_DIR) -> tuple:
    """The fine-tuned rows of the live plan: (method, 0 demos, adapter) for every method whose adapter
    `adapters/<model>-<method>.gguf` (`mldt tune`) is there, in TUNED_METHODS order."""
    stem = Path(model).name.removesuffix(".gguf")
    return tuple((method, 0, str(path)) for method in TUNED_METHODS
                 if (path := adapters / f"{stem}-{method}.gguf").is_file())


def live_plan(rows: str = "all", methods: Sequence[str] | None = None, adapters: Path = ADAPTERS_DIR,
              model: str = evaluate.DEFAULT_MODEL) -> tuple:
    """The rows `mldt reproduce --live` runs: all, the oracle and the rows with demos (LIVE_PLAN), or
    the fine-tuned rows (`tuned_plan`: the adapters of `model`), keeping only `methods` where given."""
    tuned = tuned_plan(model, adapters=adapters)
    plan = {"all": LIVE_PLAN + tuned, "demos": LIVE_PLAN, "tuned": tuned}[rows]
    if methods:
        plan = tuple(entry for entry in plan if entry[0] in methods)
    if not plan:
        raise RunError(f"no {rows} rows for --methods {' '.join(methods)}" if methods else
                       f"no adapters in {_shown(adapters)}: train them (`make finetune`) or run the other rows "
                       f"(--rows demos)")
    return plan


def live_run(plan: Sequence[tuple] | None = None, model: str = evaluate.DEFAULT_MODEL,
             out_root: Path = LIVE_DIR, limit: int | None = None, progress: bool = True,
             backend=None, load=None, transcripts: Path = TRANSCRIPTS_DIR, parallel: int = 1,
             datasets: Sequence[str] = DATASETS, shard: tuple[int, int] | None = None) -> list[Path]:
    """Run the live plan (resumable) on `datasets`: entries (method, demos) or (method, demos,
    adapter); the default is LIVE_PLAN then `tuned_plan()`. Every completion is recorded in the
    transcript store of its model and adapter in `transcripts` (the shipped folder itself: the store
    is committed as it grows, so a run resumed on a fresh clone answers every call made before from
    it and goes on live where it stopped). `backend` stands in for every model (tests); by default each model and
    adapter is opened once, with the runaway rule of the rows shipped from its store
    (store_loop_rule). `parallel`: tasks planned at once, their calls decoded together (evaluate.run;
    the same records and transcript entries as one at a time). `shard` (I, N): only that part of each
    row's tasks (evaluate.shard_tasks), in `<run>-shardIofN/` (docs/serving.md gathers the parts)."""
    plan = LIVE_PLAN + tuned_plan(model) if plan is None else plan
    dirs, stores = [], {}
    for at, (method, demos, *rest) in enumerate(plan):
        adapter = rest[0] if rest else None
        name = evaluate.run_name(method, model, adapter, demos, False, "mldt") + \
            (f"-shard{shard[0]}of{shard[1]}" if shard else "")
        live = None
        if method != "oracle":
            if adapter not in stores:
                store = transcripts / transcript_name(model, adapter)
                rule = store_loop_rule(transcripts, store.name)
                live_backend = backend or evaluate.open_model(method, model, adapter, parallel=parallel,
                                                              settings={"loop_stop": rule})
                stores[adapter] = recording_backend(live_backend, store)
            live = stores[adapter]
        for dataset in datasets:
            run_dir = out_root / name / dataset
            evaluate.evaluate_dataset(dataset, method, live, run_dir, demos=demos, limit=limit, model=model,
                                      adapter=adapter, progress=progress, load=load,
                                      stop_when_decided=STOP_WHEN_DECIDED, parallel=parallel, shard=shard)
            dirs.append(run_dir)
        later = {entry[2] if len(entry) > 2 else None for entry in plan[at + 1:] if entry[0] != "oracle"}
        if backend is None and parallel > 1 and live is not None and adapter not in later:
            stores.pop(adapter).close()      # a batched context holds parallel x n_ctx KV cells: free it
    return dirs


def _covers(shipped: dict, manifest: dict) -> bool:
    """True where a shipped manifest is the same run as `manifest` and reaches as far or further (a
    larger --limit; its transcript holds those calls, since a store only grows). Rewriting it would
    change only its date and commit, or lose tasks."""
    old, new = shipped["settings"].get("limit"), manifest["settings"].get("limit")
    same = not evaluate.manifest_differences({k: v for k, v in shipped.items() if k != "transcript"}, manifest)
    return same and evaluate.grown_limit(old, new) == old


def _retrained(backend, adapters: Path) -> str | None:
    """The adapter's file name where `backend` (a manifest's or a transcript identity's) names an
    adapter of `adapters` that has been retrained since (the file of that name is there with another
    sha256), else None. A run whose adapter file is not in `adapters` (not yet trained, or trained
    elsewhere under another name) is left alone; manifests record the adapter's file name only, so the
    live runs, which take their adapters from `adapters`, are the ones this is for."""
    backend = backend if isinstance(backend, dict) else {}
    name, recorded = Path(backend.get("adapter") or "").name, backend.get("adapter_sha256")
    path = adapters / name
    if name and recorded and path.is_file() and llm.file_sha256(path) != recorded:
        return name
    return None


def _backend_of(path: Path) -> dict | None:
    """The `backend` of the manifest at `path`, or None (with a warning) where it cannot be read."""
    try:
        return json.loads(path.read_text(encoding="utf-8")).get("backend")
    except (OSError, ValueError, AttributeError) as err:
        warn(f"{path} left alone: it cannot be read ({err})")
        return None


def retire_stale(live_root: Path = LIVE_DIR, out_root: Path = TRANSCRIPTS_DIR, adapters: Path = ADAPTERS_DIR,
                 only: Sequence[str] | None = None) -> list[Path]:
    """Remove what a retrained adapter made stale, so that no row mixes two adapters: the live run
    directories and the shipped manifests made with an older file of the same name in `adapters`, and
    the transcript stores in `out_root` that only such older files recorded into. `only` (adapter file
    names) limits it to those adapters' rows, so that a live run touches no other row. An adapter with
    a run directory that another process is evaluating is left alone, store and all. The paths
    removed, sorted."""
    removed, busy = [], set()
    wanted = None if only is None else {Path(name).name for name in only}

    def stale(backend) -> str | None:
        name = _retrained(backend, adapters)
        return name if name and (wanted is None or name in wanted) and name not in busy else None

    runs: dict[str, list[Path]] = {}
    for run_dir in evaluate.find_runs(live_root) if live_root.exists() else []:
        if name := stale(_backend_of(run_dir / evaluate.MANIFEST)):
            runs.setdefault(name, []).append(run_dir)
    for name, run_dirs in sorted(runs.items()):
        with contextlib.ExitStack() as locks:
            try:
                for run_dir in run_dirs:
                    locks.enter_context(evaluate.exclusive(run_dir))
            except RunError as err:
                busy.add(name)
                warn(f"the runs of {name} left alone: {err}")
                continue
            for run_dir in run_dirs:
                shutil.rmtree(run_dir)
                removed.append(run_dir)
                with contextlib.suppress(OSError):
                    run_dir.parent.rmdir()            # where it was the run's last set
    for manifest_path in sorted(out_root.glob("*/*.manifest.json")) if out_root.exists() else []:
        if stale(_backend_of(manifest_path)):
            manifest_path.unlink(missing_ok=True)
            removed.append(manifest_path)
            with contextlib.suppress(OSError):
                manifest_path.parent.rmdir()
    for store in sorted(out_root.glob("*+*.jsonl.gz")) if out_root.exists() else []:
        try:
            identities = list(TranscriptStore(store).identities().values())
        except (OSError, llm.TranscriptError) as err:
            warn(f"{store} left alone: {err}")
            continue
        if identities and all(stale(identity) for identity in identities):
            store.unlink(missing_ok=True)
            removed.append(store)
    return sorted(removed)


def ship(live_root: Path = LIVE_DIR, out_root: Path = TRANSCRIPTS_DIR) -> list[Path]:
    """Write the finished live runs' manifests into data/transcripts/, each naming its transcript
    store. The live run records its store there already (`live_run`); a store found only under
    `live_root` (an older run layout) is copied in."""
    shipped, stores = [], set()
    for run_dir in evaluate.find_runs(live_root):
        manifest, records = evaluate.load_run(run_dir)
        settings = manifest["settings"]
        if manifest["backend"].get("kind") == "none" or not records or \
                len(records) < min(settings.get("limit") or settings["tasks"], settings["tasks"]):
            continue                    # the oracle needs no transcript; unfinished runs wait
        store = transcript_name(settings["model"], settings.get("adapter"))
        if not (out_root / store).is_file() and not (live_root / store).is_file():
            continue
        stores.add(store)
        target = out_root / run_dir.parent.name / f"{settings['dataset']}.manifest.json"
        if target.is_file() and _covers(evaluate.read_manifest(target, RESTORE), manifest):
            continue                    # shipped already, or a fresh clone's run to a smaller --limit
        evaluate.write_json_atomic(target, {**manifest, "transcript": store})
        shipped.append(target)
    for store in sorted(stores):
        if not (out_root / store).is_file():
            tmp = out_root / f".{store}.tmp"
            shutil.copyfile(live_root / store, tmp)
            tmp.replace(out_root / store)
    return shipped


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


def cmd_report(args) -> int:
    dirs = sorted({d for root in args.runs for d in ([root] if (root / evaluate.MANIFEST).exists()
                                                     else evaluate.find_runs(root))})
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


def cmd_reproduce(args) -> int:
    started = time.monotonic()
    try:
        if args.no_report and not args.live:
            raise RunError("--no-report goes with --live (the other commands exist to build the report)")
        if args.datasets and not args.live:
            raise RunError("--datasets goes with --live (the rebuild replays every shipped set)")
        if args.shard and not args.live:
            raise RunError("--shard goes with --live (the rebuild replays every shipped row whole)")
        shard = evaluate.parse_shard(args.shard) if args.shard else None
        if args.parallel < 1:
            raise RunError(f"--parallel {args.parallel}: give a whole number of tasks >= 1")
        plan = live_plan(args.rows, args.methods, model=args.model) if args.live else None
        if args.live or args.ship:
            adapters = None if plan is None else [entry[2] for entry in plan if len(entry) > 2]
            for path in retire_stale(only=adapters):
                print(f"retired {_shown(path)}: made with an adapter retrained since")
        if args.ship and not args.live:
            print(f"shipped {len(ship())} finished runs into {_shown(TRANSCRIPTS_DIR)}")
            return 0
        if args.live:
            dirs = live_run(plan, model=args.model, limit=args.limit, parallel=args.parallel,
                            datasets=[d for d in DATASETS if d in (args.datasets or DATASETS)],
                            **({"shard": shard} if shard else {}))
            check = None
            if args.ship:
                print(f"shipped {len(ship())} finished runs into {_shown(TRANSCRIPTS_DIR)}")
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
