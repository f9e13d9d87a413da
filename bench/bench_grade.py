"""Benchmark of grading: how long `mldt grade` takes on the four test sets (400 tasks).

    .venv/bin/python bench/bench_grade.py [--repeat R]

Writes submissions into results/tmp/bench_grade/ and times, best of R (default 3):
* `plans`: the oracle's plans for all 400 tasks (`plan` lines), read, executed, summarized and
  rendered (JSON + Markdown), i.e. everything `mldt grade SUB --dataset all` does after loading;
* `react_outputs`: the perfect ReAct answers for all 400 tasks (`output` lines, `--method react`);
* `mldt_outputs`: MLDT's perfect action-level answers, one list item per call (`--method mldt`);
* `garbage_at_limit`: a file of 16 MiB (the byte limit) of lines that are not JSON, which must be
  rejected line by line quickly and in bounded memory;
* `longest_plans`: the worst case the limits allow to execute, 400 plans of 1,000 valid steps
  (walking between two rooms), timed once, memory not traced;
* `load_tasks`: loading the 400 tasks (datagen), paid once per command.
Writes results/bench/grade.json (seconds and peak memory of each) and prints a table.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import evaluate  # noqa: E402
import grade  # noqa: E402
import submission  # noqa: E402

OUT = evaluate.ROOT / "results" / "bench" / "grade.json"
SCRATCH = evaluate.ROOT / "results" / "tmp" / "bench_grade"


def write_submissions(tasks) -> dict[str, tuple[Path, str | None]]:
    import mldt
    import oracle
    SCRATCH.mkdir(parents=True, exist_ok=True)
    lines: dict[str, list[str]] = {"plans": [], "react_outputs": [], "mldt_outputs": []}
    for task in tasks:
        lines["plans"].append(json.dumps({"task_id": task.task_id, "plan": oracle.oracle_plan(task.scene, task.goal)}))
        react = [answer for _, _, answer in mldt.reference_outputs(task, "react")]
        lines["react_outputs"].append(json.dumps({"task_id": task.task_id, "output": react[0]}))
        calls = [answer for _, _, answer in mldt.reference_outputs(task, "mldt")]
        lines["mldt_outputs"].append(json.dumps({"task_id": task.task_id, "output": calls}))
    files = {}
    for name, method in (("plans", None), ("react_outputs", "react"), ("mldt_outputs", "mldt")):
        path = SCRATCH / f"{name}.jsonl"
        path.write_text("\n".join(lines[name]) + "\n", encoding="utf-8")
        files[name] = (path, method)
    garbage = SCRATCH / "garbage_at_limit.jsonl"
    row = b'{"task_id": "x", "plan": [' + b"0" * 2000 + b"\n"     # not JSON, ~2 KB a line
    with open(garbage, "wb") as handle:
        written = 0
        while written < submission.LIMITS.file_bytes:
            handle.write(row)
            written += len(row)
    files["garbage_at_limit"] = (garbage, None)
    longest = SCRATCH / "longest_plans.jsonl"
    with open(longest, "w", encoding="utf-8") as handle:
        for task in tasks:
            rooms = [n for n in task.scene.to_graph()["nodes"] if n["category"] == "Rooms"][:2]
            plan = [f"[walk] <{rooms[i % 2]['class_name']}> ({rooms[i % 2]['id']})"
                    for i in range(submission.LIMITS.plan_steps)]
            handle.write(json.dumps({"task_id": task.task_id, "plan": plan}) + "\n")
    files["longest_plans"] = (longest, None)
    return files


def timed(fn, repeat: int, memory: bool = True) -> tuple[float, float | None, object]:
    best, result = float("inf"), None
    for _ in range(repeat):
        started = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - started)
    if not memory:
        return best, None, result
    tracemalloc.start()          # a separate, untimed run: tracing slows Python down
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return best, peak / 2**20, result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=3, help="timed repetitions, best kept (default 3)")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    tasks = grade.load_dataset("all")
    load_seconds = time.perf_counter() - started
    files = write_submissions(tasks)
    results: dict = {"tasks": len(tasks), "repeat": args.repeat, "load_tasks_seconds": load_seconds,
                     "limits": dataclasses.asdict(submission.LIMITS), "cases": {}}
    for name, (path, method) in files.items():
        def run(path=path, method=method):
            report = grade.grade_file(path, tasks, method, dataset="all")
            grade.render_json(report)
            grade.render_markdown(report)
            return report
        worst = name == "longest_plans"
        seconds, peak_mib, report = timed(run, 1 if worst else args.repeat, memory=not worst)
        overall = report["summary"]["overall"]
        results["cases"][name] = {"bytes": path.stat().st_size, "seconds": seconds, "peak_mib": peak_mib,
                                  "tasks_per_second": len(tasks) / seconds, "sr": overall["sr"],
                                  "graded": overall["graded"], "problems": len(report["problems"])}
    shutil.rmtree(SCRATCH, ignore_errors=True)
    evaluate.write_json_atomic(OUT, results)
    print(f"load_tasks (400 tasks): {load_seconds:.2f} s")
    print(f"{'case':<18} {'MB':>6} {'seconds':>8} {'tasks/s':>8} {'peak MiB':>9} {'SR %':>6} {'problems':>8}")
    for name, row in results["cases"].items():
        print(f"{name:<18} {row['bytes'] / 1e6:6.2f} {row['seconds']:8.3f} {row['tasks_per_second']:8.0f} "
              f"{'-' if row['peak_mib'] is None else format(row['peak_mib'], '9.1f'):>9} {row['sr']:6.1f} "
              f"{row['problems']:8d}")
    print(f"written to {OUT.relative_to(evaluate.ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
