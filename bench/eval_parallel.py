"""The live path before and after issue 31, side by side on one fixed sample of every shipped row.

    .venv/bin/python bench/eval_parallel.py [--per-set 2] [--seed 0] [--parallel 4] [--rows NAME ...]
                                            [--model smollm2-135m]

(Hours of model time on 2 cores, so not part of `make bench`; it resumes where it stopped.)

The matrix is the shipped rows of `--model` (default: the kit's default model; another model's figures
go to eval_parallel-<model>.json). The sample: `--per-set` tasks of each set for every such row, drawn
with `--seed` so that tasks with a runaway completion (one that ran to its token cap, or that the
runaway stop cut) are as common in
the sample as in the shipped runs: the runaway picks are spread over the cells by largest remainder
of each cell's share, the rest drawn from the cell's other tasks. Each row's sample is then run twice
with the real model, in this process, one core each (llama.cpp runs one thread here):

- before: one task at a time, every completion in full (`loop_stop=false`, no batching);
- after: the runaway stop on and `--parallel` tasks at once (batched.py decodes their calls
  together; a row with an adapter decodes one call at a time, see batched.py), tasks of all four
  sets in one pool.

Model core-seconds per task are the wall seconds of each pass over its tasks (one thread, so one
core). Both passes must reach the same outcome on every task (success, executability, failing step,
GCR); the figures say where they do not. Each row's two passes are cached in
results/bench/eval_parallel/<row>.json as they finish, so a killed run resumes with the rows left.
results/bench/eval_parallel.json gets, per row, the seconds per task before and after and their
ratio, and for the whole matrix the hours projected on 2 cores (each row's mean x its 400 tasks,
two rows at a time) and `speedup`, the ratio of the projected totals.
"""
from __future__ import annotations

import argparse
import json
import random
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import datagen  # noqa: E402
import evaluate  # noqa: E402
import fetch  # noqa: E402
import reproduce  # noqa: E402
from kit import DATASETS, RESULTS_DIR, write_atomic  # noqa: E402

OUT = RESULTS_DIR / "bench" / "eval_parallel.json"
CACHE = RESULTS_DIR / "bench" / "eval_parallel"
OUTCOME = ("success", "executable", "failed_step", "error_type", "gcr")
CORES = 2


def shipped_rows(model: str) -> dict[str, dict[str, tuple[dict, Path]]]:
    """row name -> set -> (manifest, transcript), for the shipped rows of `model` (the matrix)."""
    rows: dict[str, dict] = {}
    for name, dataset, manifest, transcript in reproduce.shipped_runs():
        if manifest["settings"].get("model") == model:
            rows.setdefault(name, {})[dataset] = (manifest, transcript)
    return dict(sorted(rows.items()))


def runaway_tasks(manifest: dict, transcript: Path, tasks) -> set[str]:
    """The tasks whose shipped run has a runaway completion (replayed, no model): one that ran to its
    cap, or one the runaway stop cut (`loop`, in the runs made since it is on)."""
    planner, shipped = reproduce.manifest_planner(manifest), reproduce.replay_backend(transcript, manifest["backend"])
    rules = manifest["settings"].get("rules", "mldt")
    return {task.task_id for task in tasks
            if any(o["finish_reason"] in ("length", "loop") for o in evaluate.run_task(task, planner, shipped, rules)["outputs"])}


def draw_sample(rows: dict, per_set: int, seed: int) -> dict[str, dict[str, list[str]]]:
    """row -> set -> task ids, runaway tasks as common as in the shipped runs (see the docstring)."""
    cells, runaway = {}, {}
    for name, sets in rows.items():
        for dataset, (manifest, transcript) in sets.items():
            tasks = datagen.load_tasks(dataset)[: manifest["settings"].get("limit")]
            cells[(name, dataset)] = [t.task_id for t in tasks]
            runaway[(name, dataset)] = runaway_tasks(manifest, transcript, tasks)
    shares = {cell: per_set * len(runaway[cell]) / len(ids) for cell, ids in cells.items()}
    quota = {cell: int(share) for cell, share in shares.items()}
    left = round(sum(shares.values())) - sum(quota.values())
    for cell in sorted(shares, key=lambda c: (quota[c] - shares[c], c))[:max(0, left)]:
        quota[cell] += 1
    rng, sample = random.Random(seed), {}
    for cell, ids in sorted(cells.items()):
        loops = sorted(runaway[cell])
        others = sorted(set(ids) - runaway[cell])
        picked = rng.sample(loops, min(quota[cell], len(loops)))
        picked += rng.sample(others, min(per_set - len(picked), len(others)))
        sample.setdefault(cell[0], {})[cell[1]] = sorted(picked)
    return sample


def timed_pass(tasks: list, manifest: dict, backend, parallel: int) -> tuple[float, list[dict]]:
    planner, rules = reproduce.manifest_planner(manifest), manifest["settings"].get("rules", "mldt")
    started = time.perf_counter()
    if parallel > 1:
        with ThreadPoolExecutor(parallel) as pool:
            records = list(pool.map(lambda task: evaluate.run_task(task, planner, backend, rules), tasks))
    else:
        records = [evaluate.run_task(task, planner, backend, rules) for task in tasks]
    return time.perf_counter() - started, records


def measure_row(name: str, sets: dict, chosen: dict[str, list[str]], parallel: int) -> dict:
    manifest = next(iter(sets.values()))[0]
    settings = manifest["settings"]
    method, adapter = settings["method"], settings.get("adapter")
    adapter_path = str(reproduce.ADAPTERS_DIR / adapter) if adapter else None
    by_set = {dataset: {t.task_id: t for t in datagen.load_tasks(dataset)} for dataset in chosen}
    tasks = [(dataset, by_set[dataset][task_id]) for dataset in DATASETS for task_id in chosen.get(dataset, [])]
    result = {"tasks": {dataset: ids for dataset, ids in chosen.items()}, "adapter": adapter}
    for path, settings_, k in (("before", {"loop_stop": False}, 1), ("after", {}, parallel)):
        backend = evaluate.open_model(method, None, adapter_path, settings=settings_, parallel=k)
        seconds, records = timed_pass([task for _, task in tasks], manifest, backend, k)
        backend.close()
        result[path] = {"seconds": seconds, "per_task": seconds / len(tasks), "parallel": k,
                        "outcomes": {r["task_id"]: [r[f] for f in OUTCOME] for r in records},
                        "by_set": {d: sum(r["llm_seconds"] for (ds, _), r in zip(tasks, records) if ds == d)
                                   for d in chosen}}
    result["same_outcomes"] = result["before"]["outcomes"] == result["after"]["outcomes"]
    result["ratio"] = result["before"]["seconds"] / result["after"]["seconds"]
    return result


def summarize(rows: dict, done: dict, args) -> dict:
    per_row, before_h, after_h = {}, 0.0, 0.0
    # projected model hours of a whole row (all its sets' tasks, shipped or not yet) at its sample's
    # mean per task
    tasks_in_row = sum(len(datagen.load_tasks(d)) for d in DATASETS)
    for name, result in done.items():
        n = sum(len(ids) for ids in result["tasks"].values())
        before = result["before"]["seconds"] / n * tasks_in_row / 3600
        after = result["after"]["seconds"] / n * tasks_in_row / 3600
        before_h, after_h = before_h + before, after_h + after
        per_row[name] = {"sample_tasks": n, "before_s_per_task": round(result["before"]["per_task"], 1),
                         "after_s_per_task": round(result["after"]["per_task"], 1),
                         "ratio": round(result["ratio"], 2), "same_outcomes": result["same_outcomes"],
                         "parallel": result["after"]["parallel"]}
    return {"command": "python bench/eval_parallel.py " + " ".join(
                f"--{k.replace('_', '-')} {getattr(args, k)}" for k in ("per_set", "seed", "parallel")),
            "rows_measured": len(done), "rows": len(rows), "complete": len(done) == len(rows),
            "per_row": per_row,
            "matrix_hours_on_2_cores": {"before": round(before_h / CORES, 2), "after": round(after_h / CORES, 2)},
            "speedup": round(before_h / after_h, 2) if after_h else None}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--per-set", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--parallel", type=int, default=4)
    parser.add_argument("--rows", nargs="*", help="measure only these rows (the figures still take in every "
                        "row already cached)")
    parser.add_argument("--model", default=fetch.DEFAULT_MODEL, help="whose rows make the matrix")
    args = parser.parse_args(argv)
    rows = shipped_rows(args.model)
    suffix = "" if args.model == fetch.DEFAULT_MODEL else f"-{args.model}"
    sample_path = CACHE / f"sample-{args.per_set}-{args.seed}{suffix}.json"
    if sample_path.is_file():
        sample = json.loads(sample_path.read_text())
    else:
        sample = draw_sample(rows, args.per_set, args.seed)
        write_atomic(sample_path, json.dumps(sample, indent=1, sort_keys=True) + "\n")
    done = {}
    for name in rows:
        cached = CACHE / f"{name}.json"
        if cached.is_file():
            done[name] = json.loads(cached.read_text())
            continue
        if args.rows and name not in args.rows:
            continue
        print(f"{name}: {sum(map(len, sample[name].values()))} tasks, before and after ...", file=sys.stderr)
        done[name] = measure_row(name, rows[name], sample[name], args.parallel)
        write_atomic(cached, json.dumps(done[name], indent=1, sort_keys=True) + "\n")
        print(f"  {done[name]['ratio']:.2f}x ({done[name]['before']['per_task']:.1f} -> "
              f"{done[name]['after']['per_task']:.1f} s per task)", file=sys.stderr)
    figures = summarize(rows, done, args)
    write_atomic(OUT.with_name(f"eval_parallel{suffix}.json"), json.dumps(figures, indent=2, sort_keys=True) + "\n")
    print(json.dumps({k: figures[k] for k in ("rows_measured", "rows", "matrix_hours_on_2_cores", "speedup")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
