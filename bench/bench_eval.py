"""Benchmark of the evaluation: wall time per task and per dataset for each method with the default
model, and the share of that time spent inside the model versus the kit (planning, retrieval,
parsing, execution, records).

    .venv/bin/python bench/bench_eval.py [--tasks K] [--methods ...] [--demos N] [--model M]

Runs K tasks per test set (default 1) per method in fresh run directories under results/tmp/bench/,
writes results/bench/eval.json and prints a table. Per-dataset figures are means over the K tasks
(the first K by task id); the projection to a whole 100-task set is per-task time x 100. It also
counts, with the tokenizer only, how many first-prompt tokens must be prefilled when the KV cache
keeps the previous prompt: in task-id order versus evaluate.prompt_order (what the live run uses),
and how many calls repeat an earlier request (answered from the shared transcript in the live run);
those two go to results/bench/eval_requests.json (`--no-prefill` skips them).

    .venv/bin/python bench/bench_eval.py --from-runs results/runs/live

computes the same per-task figures, without the model, from the records of the live run (many more
tasks than a bench run can afford), into results/bench/eval_live.json. Model time is each
completion's time when it was computed, also for calls a run answered from the transcript. For each
run it also estimates the hours still to run on this machine: the tasks of a set's 100 (datagen.
TEST_SIZE) not yet done times that set's mean seconds per task so far (a set with no records yet
is not counted).
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import evaluate  # noqa: E402
import runs  # noqa: E402
from backends.batched import common_prefix  # noqa: E402
import report  # noqa: E402

OUT = evaluate.ROOT / "results" / "bench" / "eval.json"
OUT_REQUESTS = evaluate.ROOT / "results" / "bench" / "eval_requests.json"
OUT_LIVE = evaluate.ROOT / "results" / "bench" / "eval_live.json"
SCRATCH = evaluate.ROOT / "results" / "tmp" / "bench"


def dataset_row(records: list[dict], wall: float | None = None) -> dict:
    """Per-task time of one dataset's records, split into model and kit, and what the model read and wrote."""
    n = len(records)
    # llm_seconds: what each completion took when it was computed, also when a run answered it from
    # a transcript (a resumed or rebuilt run), so the figures are the model's cost either way
    model_s = sum(r["llm_seconds"] for r in records)
    task_s = model_s + sum(r["kit_seconds"] for r in records)
    row = {"tasks": n, "seconds_per_task": task_s / n,
           "model_seconds_per_task": model_s / n,
           "kit_seconds_per_task": (task_s - model_s) / n,
           "model_share": model_s / task_s if task_s else 0.0,
           "calls_per_task": sum(r["calls"] for r in records) / n,
           "tokens_in_per_task": sum(r["tokens_in"] for r in records) / n,
           "tokens_out_per_task": sum(r["tokens_out"] for r in records) / n,
           "sr": report.metrics(records)["sr"],
           "projected_seconds_per_100_tasks": 100 * task_s / n}
    if wall is not None:
        row.update(wall_seconds=wall, setup_seconds=wall - task_s)
    return row


def method_entry(rows: dict) -> dict:
    total_task = sum(r["seconds_per_task"] * r["tasks"] for r in rows.values())
    total_model = sum(r["model_seconds_per_task"] * r["tasks"] for r in rows.values())
    count = sum(r["tasks"] for r in rows.values())
    return {"datasets": rows, "seconds_per_task": total_task / count,
            "model_share": total_model / total_task if total_task else 0.0,
            "projected_hours_for_400_tasks": 400 * total_task / count / 3600}


def bench(backend, methods, tasks: int, demos: int, model: str, datasets=evaluate.DATASETS) -> dict:
    shutil.rmtree(SCRATCH, ignore_errors=True)
    results: dict = {"model": model, "demos": demos, "tasks_per_dataset": tasks, "methods": {}}
    for method in methods:
        rows = {}
        for dataset in datasets:
            started = time.perf_counter()
            records = runs.evaluate_dataset(
                dataset, method, None if method == "oracle" else backend, SCRATCH / method / dataset,
                demos=0 if method == "oracle" else demos, limit=tasks, model=model, progress=False)
            rows[dataset] = dataset_row(records, time.perf_counter() - started)
        results["methods"][method] = method_entry(rows)
    shutil.rmtree(SCRATCH, ignore_errors=True)
    return results


def from_runs(root: Path) -> dict:
    """The same figures from the run directories under `root` (the live run's), one entry per run
    name; model time as `dataset_row` counts it, and the hours left to finish each set's
    datagen.TEST_SIZE test tasks at its mean time per task so far (a set not started yet at the
    run's mean over the sets it has, times `set_scales`: how much slower that set runs elsewhere)."""
    import datagen
    grouped: dict = {}
    for run_dir in evaluate.find_runs(root):
        _, records = evaluate.load_run(run_dir)
        if records:
            row = dataset_row(records)
            row["seconds_left"] = max(datagen.TEST_SIZE - row["tasks"], 0) * row["seconds_per_task"]
            grouped.setdefault(run_dir.parent.name, {})[run_dir.name] = row
    methods, scales = {}, set_scales(grouped)
    for name, rows in sorted(grouped.items()):
        entry = methods[name] = method_entry(rows)
        entry["unstarted_sets"] = [d for d in evaluate.DATASETS if d not in rows]
        entry["unstarted_scale"] = {d: scales.get(d, 1.0) for d in entry["unstarted_sets"]}
        unstarted_s = sum(entry["unstarted_scale"].values()) * datagen.TEST_SIZE * entry["seconds_per_task"]
        entry["hours_left"] = (sum(r["seconds_left"] for r in rows.values()) + unstarted_s) / 3600
    return {"runs": str(root.relative_to(evaluate.ROOT)) if root.is_relative_to(evaluate.ROOT) else root.name,
            "load_average": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
            "methods": methods}


def set_scales(grouped: dict) -> dict:
    """dataset -> its time per task over the mean of the other sets of the same run, averaged over
    the runs that have it and another set (LongTasks run several times slower than the rest)."""
    ratios: dict = {}
    for rows in grouped.values():
        for dataset, row in rows.items():
            others = {d: r for d, r in rows.items() if d != dataset}
            if others:
                mean = method_entry(others)["seconds_per_task"]
                if mean > 0:
                    ratios.setdefault(dataset, []).append(row["seconds_per_task"] / mean)
    return {d: sum(values) / len(values) for d, values in sorted(ratios.items())}


def ordering_savings(backend, methods, demos: int) -> dict:
    """Prompt tokens to prefill for every task's first prompt when the KV cache keeps the previous
    prompt: in task-id order versus evaluate.prompt_order (no generation; tokenizer only)."""
    import datagen
    import mldt
    out = {}
    for method in methods:
        if method == "oracle":
            continue
        planner = mldt.make_planner(method, demos=demos)
        for dataset in evaluate.DATASETS:
            tasks = datagen.load_tasks(dataset)
            tokens = {t.task_id: backend.tokenize(evaluate.first_prompt(t, planner, backend)) for t in tasks}
            key = evaluate.prompt_order(tasks, planner, backend)

            def prefill(order):
                previous, total = [], 0
                for task in order:
                    total += len(tokens[task.task_id]) - common_prefix(tokens[task.task_id], previous)
                    previous = tokens[task.task_id]
                return total
            out[f"{method}/{dataset}"] = {"prompt_tokens": sum(map(len, tokens.values())),
                                          "prefill_task_order": prefill(tasks),
                                          "prefill_sorted_order": prefill(sorted(tasks, key=key))}
    return out


def duplicate_requests(demos: int) -> dict:
    """How many model calls the shared transcript saves, estimated on the perfect answers'
    call sequences (mldt.reference_outputs): calls, distinct prompts, per method and pooled."""
    import datagen
    import mldt
    out, pooled = {}, []
    for method in ("mldt", "mldt-goal", "mldt-task", "embodied", "react"):
        prompts = [p for d in evaluate.DATASETS for t in datagen.load_tasks(d)
                   for _, p, _ in mldt.reference_outputs(t, method, demos=demos)]
        pooled += prompts
        out[method] = {"calls": len(prompts), "distinct": len(set(prompts))}
    out["all methods"] = {"calls": len(pooled), "distinct": len(set(pooled))}
    return out


def print_table(results: dict) -> None:
    print(f"{'method':<34} {'dataset':<16} {'s/task':>8} {'model s':>8} {'kit s':>8} {'model %':>8} {'calls':>6} {'tok in':>7}")
    for method, entry in results["methods"].items():
        for dataset, row in entry["datasets"].items():
            print(f"{method:<34} {dataset:<16} {row['seconds_per_task']:8.3f} {row['model_seconds_per_task']:8.3f} "
                  f"{row['kit_seconds_per_task']:8.3f} {100 * row['model_share']:8.1f} {row['calls_per_task']:6.1f} "
                  f"{row['tokens_in_per_task']:7.0f}")
        print(f"{method:<34} {'(all, per task)':<16} {entry['seconds_per_task']:8.3f}   model share "
              f"{100 * entry['model_share']:.1f} %, ~{entry['projected_hours_for_400_tasks']:.2f} h for 400 tasks"
              + (f", ~{entry['hours_left']:.2f} h left" if "hours_left" in entry else "")
              + (f" (not started: {', '.join(entry['unstarted_sets'])})" if entry.get("unstarted_sets") else ""))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", type=int, default=1,
                        help="tasks per test set (default 1; 0: only the prefill analysis)")
    parser.add_argument("--methods", nargs="+", default=["oracle", "mldt", "embodied", "react"])
    parser.add_argument("--demos", type=int, default=3)
    parser.add_argument("--model", default=evaluate.DEFAULT_MODEL)
    parser.add_argument("--datasets", nargs="+", default=list(evaluate.DATASETS), choices=evaluate.DATASETS)
    parser.add_argument("--no-prefill", action="store_true", help="skip the first-prompt prefill analysis")
    parser.add_argument("--from-runs", type=Path, metavar="DIR",
                        help="no model: the same figures from the run directories under DIR (e.g. "
                             "results/runs/live), written to results/bench/eval_live.json")
    args = parser.parse_args(argv)
    if args.from_runs:
        results = from_runs(args.from_runs.resolve())
        evaluate.write_json_atomic(OUT_LIVE, results)
        print_table(results)
        print(f"wrote {OUT_LIVE.relative_to(evaluate.ROOT)}")
        return 0
    started = time.perf_counter()
    backend = evaluate.open_model("mldt", args.model)
    load_seconds = time.perf_counter() - started
    results = {"model": args.model, "demos": args.demos, "tasks_per_dataset": 0, "methods": {}}
    if args.tasks > 0:
        results = bench(backend, args.methods, args.tasks, args.demos, args.model, args.datasets)
        results["model_load_seconds"] = load_seconds
        results["load_average"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
        evaluate.write_json_atomic(OUT, results)
    if not args.no_prefill:
        results["first_prompt_prefill"] = ordering_savings(backend, args.methods, args.demos)
        results["duplicate_requests"] = duplicate_requests(args.demos)
        evaluate.write_json_atomic(OUT_REQUESTS, {k: results[k] for k in
                                                  ("model", "demos", "first_prompt_prefill", "duplicate_requests")})
    print_table(results)
    for name, row in results.get("first_prompt_prefill", {}).items():
        print(f"first-prompt prefill {name:<26} {row['prompt_tokens']:>7} tokens; with the previous prompt "
              f"cached: task-id order {100 * row['prefill_task_order'] / row['prompt_tokens']:.0f} %, "
              f"prompt order {100 * row['prefill_sorted_order'] / row['prompt_tokens']:.0f} %")
    for method, row in results.get("duplicate_requests", {}).items():
        print(f"reference calls {method:<12} {row['calls']:>6}, distinct {row['distinct']:>6} "
              f"({100 * (1 - row['distinct'] / row['calls']):.0f} % answered from the shared transcript)")
    print("wrote " + " and ".join(str(p.relative_to(evaluate.ROOT)) for p, done in
                                  ((OUT, args.tasks > 0), (OUT_REQUESTS, not args.no_prefill)) if done))
    return 0


if __name__ == "__main__":
    sys.exit(main())
