"""Rerunning table rows with the live model and shipping them (`mldt reproduce --live --ship`).

`live_run` runs rows (reproduce.Row: method, demos, adapter, model) into one resumable run directory
per row and test set under `results/runs/live/`, recording every completion in the transcript store of
its model and adapter in the shipped folder, `<model>[+<adapter>].jsonl.gz` (`transcript_name`); `ship`
writes the finished runs' manifests beside the stores, each naming its store; `retire_stale` removes
what an adapter retrained since made, so that no row mixes two adapters. The caller (reproduce.py's
command) names the folders: the shipped transcripts, the adapters.

What keeps a live run fast without changing an output (decoding is greedy, so a prompt has one
answer): all rows of a store share it, and a call already in it (the same request made by another
task, set or method: MLDT and MLDT-goal share most action-level calls) is answered from it instead of
recomputed; within a run the tasks are ordered by their first prompt (evaluate.prompt_order), so
consecutive prompts share their demos in the model's KV cache; the planners stop generation at the
paper's cut markers; a resumed run replays the calls a killed task had already made.
"""
from __future__ import annotations

import contextlib
import json
import shutil
from pathlib import Path
from typing import Sequence

import evaluate
import runs
from backends import llm
from backends.transcripts import RecordingBackend, ReplayBackend, TranscriptStore
from evaluate import DATASETS, RUNS_DIR, RunError
from kit import warn

LIVE_DIR = RUNS_DIR / "live"
STOP_WHEN_DECIDED = True   # the live run cuts what cannot change a score (mldt.py); its manifests say so
RESTORE = "restore the shipped file (`git checkout -- data/transcripts`)"


def transcript_name(model: str, adapter: str | None = None) -> str:
    """The one transcript store of a model (and adapter): every method, set and demo count."""
    stem = Path(model).name
    stem = stem[:-5] if stem.endswith(".gguf") else stem
    return stem + (f"+{Path(adapter).stem}" if adapter else "") + ".jsonl.gz"


def store_loop_rule(transcripts: Path, store: str) -> str | bool:
    """The runaway rule (backends/runaway.py) of the shipped rows in `transcripts` recorded in `store`, so that
    a live run that grows them keeps their rule: one backend serves every row of a store. True (the
    model's own rule, fetch.ModelFile.loop_stop) where no shipped row names the store; False where its
    rows ran without the stop; a RunError where they ran under several rules (one live backend cannot
    grow them all)."""
    paths = sorted(transcripts.glob("*/*.manifest.json")) if transcripts.exists() else []
    manifests = (evaluate.read_manifest(path, RESTORE) for path in paths)
    rules = {manifest["backend"].get("loop_stop", False) for manifest in manifests
             if Path(manifest.get("transcript", "")).name == store}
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


def live_run(plan: Sequence, transcripts: Path, out_root: Path = LIVE_DIR, *, limit: int | None = None,
             progress: bool = True, backend=None, load=None, parallel: int = 1,
             datasets: Sequence[str] = DATASETS, shard: tuple[int, int] | None = None) -> list[Path]:
    """Run the rows of `plan` (resumable) on `datasets`, each into `out_root/<row name>/<dataset>/`.
    Every completion is recorded in the store of its row's model and adapter in `transcripts` (the
    shipped folder itself: the store is committed as it grows, so a run resumed on a fresh clone
    answers every call made before from it and goes on live where it stopped). `backend` stands in for
    every model (tests); by default each store's model and adapter is opened once, with the runaway
    rule of the rows shipped from it (store_loop_rule). `parallel`: tasks planned at once, their calls
    decoded together (evaluate.run; the same records and transcript entries as one at a time). `shard`
    (I, N): only that part of each row's tasks (runs.shard_tasks), in `<run>-shardIofN/`
    (docs/serving.md gathers the parts). The run directories, in plan order."""
    dirs, stores = [], {}
    for at, row in enumerate(plan):
        name = runs.run_name(row.method, row.model, row.adapter, row.demos, False, "mldt", shard=shard)
        store = transcript_name(row.model, row.adapter)
        recorder = None
        if row.method != "oracle":
            if store not in stores:
                rule = store_loop_rule(transcripts, store)
                opened = backend or evaluate.open_model(row.method, row.model, row.adapter, parallel=parallel,
                                                        settings={"loop_stop": rule})
                stores[store] = recording_backend(opened, transcripts / store)
            recorder = stores[store]
        for dataset in datasets:
            run_dir = out_root / name / dataset
            runs.evaluate_dataset(dataset, row.method, recorder, run_dir, demos=row.demos, limit=limit,
                                      model=row.model, adapter=row.adapter, progress=progress, load=load,
                                      stop_when_decided=STOP_WHEN_DECIDED, parallel=parallel, shard=shard)
            dirs.append(run_dir)
        later = {transcript_name(r.model, r.adapter) for r in plan[at + 1:] if r.method != "oracle"}
        if backend is None and parallel > 1 and recorder is not None and store not in later:
            stores.pop(store).close()      # a batched context holds parallel x n_ctx KV cells: free it
    return dirs


def _covers(shipped: dict, manifest: dict) -> bool:
    """True where a shipped manifest is the same run as `manifest` and reaches as far or further (a
    larger --limit; its transcript holds those calls, since a store only grows). Rewriting it would
    change only its date and commit, or lose tasks."""
    old, new = shipped["settings"].get("limit"), manifest["settings"].get("limit")
    same = not evaluate.manifest_differences({k: v for k, v in shipped.items() if k != "transcript"}, manifest)
    return same and evaluate.grown_limit(old, new) == old


def ship(live_root: Path, out_root: Path) -> list[Path]:
    """Write the finished live runs under `live_root` into the shipped folder `out_root`, each manifest
    naming its transcript store. The live run records its store there already (`live_run`); a store
    found only under `live_root` (an older run layout) is copied in. The manifests written."""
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


# ----------------------------------------------------------------------------- retired adapters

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


def retire_stale(live_root: Path, out_root: Path, adapters: Path, only: Sequence[str] | None = None) -> list[Path]:
    """Remove what a retrained adapter made stale, so that no row mixes two adapters: the live run
    directories under `live_root` and the shipped manifests in `out_root` made with an older file of
    the same name in `adapters`, and the transcript stores in `out_root` that only such older files
    recorded into. `only` (adapter file names) limits it to those adapters' rows, so that a live run
    touches no other row. An adapter with a run directory that another process is evaluating is left
    alone, store and all. The paths removed, sorted."""
    removed, busy = [], set()
    wanted = None if only is None else {Path(name).name for name in only}

    def stale(backend) -> str | None:
        name = _retrained(backend, adapters)
        return name if name and (wanted is None or name in wanted) and name not in busy else None

    by_adapter: dict[str, list[Path]] = {}
    for run_dir in evaluate.find_runs(live_root) if live_root.exists() else []:
        if name := stale(_backend_of(run_dir / evaluate.MANIFEST)):
            by_adapter.setdefault(name, []).append(run_dir)
    for name, run_dirs in sorted(by_adapter.items()):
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
