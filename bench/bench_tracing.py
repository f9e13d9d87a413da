"""Benchmark of `mldt trace` and of what its observer costs the executor when tracing is off.

    .venv/bin/python bench/bench_tracing.py [--rounds 7] [--base REV]

* `trace_100_steps`: tracing one 100-step plan (the longest LongTasks oracle plan of at most 100
  steps, walks between two rooms in front), i.e. sim.execute with tracing.Recorder observing, plus
  the failing step's objects; then rendering that trace as text and as a page. Best of 20. The
  target is at most 50 ms.
* `execute_off`: sim.execute with no observer, as every caller runs it, against the sim.py before
  the observer was added (`--base`, default: the newest commit whose sim.py has no observer), loaded
  from git into a module of its own and timed in the same process on the same plans, the two
  alternating every 50 executions (best round of each): the 400 oracle plans and the 400 plans of
  SmolLM2's fine-tuned MLDT row (shipped transcripts, replayed), and every prefix of the latter, as
  stop-when-decided executes them. `ratio` = now / before (1.0: no slower).
Times are process CPU time. Writes results/bench/tracing.json and prints a summary.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import datagen  # noqa: E402
import kit  # noqa: E402
import oracle  # noqa: E402
import reproduce  # noqa: E402
import sim  # noqa: E402
import tracing  # noqa: E402

clock = time.process_time
TUNED_MLDT = "mldt-smollm2-135m-smollm2-135m-mldt-n0"


def base_commit(rev: str | None) -> str:
    """`rev`, or the newest commit whose sim.py has no observer."""
    if rev:
        return rev
    commits = subprocess.run(["git", "log", "--format=%H", "-n", "50", "--", "sim.py"], cwd=ROOT, check=True,
                             capture_output=True, text=True).stdout.split()
    for commit in ["HEAD"] + commits:
        if "observer" not in git_sim(commit):
            return commit
    raise SystemExit("no commit of the last 50 has a sim.py without the observer: give --base REV")


def git_sim(rev: str) -> str:
    return subprocess.run(["git", "show", f"{rev}:sim.py"], cwd=ROOT, check=True, capture_output=True,
                          text=True).stdout


def load_module(name: str, source: str):
    spec = importlib.util.spec_from_loader(name, loader=None)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module                  # dataclasses look their module up while the class is made
    exec(compile(source, f"<{name}>", "exec"), module.__dict__)
    return module


def hundred_steps() -> tuple[sim.Task, list[str]]:
    plans = [(t, oracle.oracle_plan(t.scene, t.goal)) for t in datagen.load_tasks("longtasks")]
    task, plan = max(((t, p) for t, p in plans if len(p) <= 100), key=lambda tp: len(tp[1]))
    rooms = task.scene.rooms[:2]
    walks = [f"[walk] <{task.scene.class_of(r)}> ({r})" for r in rooms]
    return task, [walks[i % 2] for i in range(100 - len(plan))] + plan


def best(fn, times: int) -> float:
    seconds = []
    for _ in range(times):
        start = clock()
        fn()
        seconds.append(clock() - start)
    return min(seconds)


def bench_trace() -> dict:
    task, plan = hundred_steps()
    trace = tracing.build(task, {"plan": plan}, "mldt", None, "bench")
    assert len(trace.steps) == 100 and trace.execution.success, trace.result
    return {"steps": 100, "task": task.task_id, "target_ms": 50,
            "trace_ms": 1000 * best(lambda: tracing.build(task, {"plan": plan}, "mldt", None, "bench"), 20),
            "text_ms": 1000 * best(lambda: tracing.render_text(trace), 20),
            "html_ms": 1000 * best(lambda: tracing.render_html([trace], "bench"), 20)}


def workloads() -> dict[str, list[tuple]]:
    tasks = [t for d in datagen.DATASETS for t in datagen.load_tasks(d)]
    tuned = reproduce.shipped_plans(TUNED_MLDT)
    full = [(t, oracle.oracle_plan(t.scene, t.goal)) for t in tasks] + tuned
    prefixes = [(t, plan[:n]) for t, plan in tuned for n in range(1, len(plan) + 1)]
    return {"full_plans": full, "prefixes": prefixes}


def bench_off(rounds: int, before, chunk: int = 50) -> dict:
    """Per round, the work in chunks of `chunk` executions, each chunk run by both modules in turn
    (which one first alternates), so that a load that drifts on a shared machine falls on both alike."""
    out = {}
    for name, work in workloads().items():
        chunks = [work[i:i + chunk] for i in range(0, len(work), chunk)]
        totals = {"before": [], "now": []}
        for r in range(rounds):
            spent = {"before": 0.0, "now": 0.0}
            for c, part in enumerate(chunks):
                sides = [("before", before), ("now", sim)]
                for side, module in sides if (r + c) % 2 == 0 else sides[::-1]:
                    start = clock()
                    for task, plan in part:
                        module.execute(task.scene, plan, task.goal)
                    spent[side] += clock() - start
            for side in spent:
                totals[side].append(spent[side])
        out[name] = {"executions": len(work), "before_s": min(totals["before"]), "now_s": min(totals["now"]),
                     "ratio": min(totals["now"]) / min(totals["before"]), "rounds": rounds}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--base", default=None, help="the commit whose sim.py is timed as before")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "bench" / "tracing.json")
    args = parser.parse_args(argv)
    figures = {"trace_100_steps": bench_trace(), "clock": "process CPU time",
               "python": platform.python_version(), "machine": platform.machine(),
               "command": f"python bench/bench_tracing.py --rounds {args.rounds}"}
    try:
        base = base_commit(args.base)
        before = load_module("sim_before", git_sim(base))
    except (OSError, subprocess.CalledProcessError):
        print("note: no git history here (or no such --base): sim.execute is not compared with its "
              "version before the observer", file=sys.stderr)
    else:
        figures["execute_off"] = bench_off(args.rounds, before)
        figures["base"] = subprocess.run(["git", "rev-parse", base], cwd=ROOT, capture_output=True,
                                         text=True).stdout.strip()
    kit.write_atomic(args.out, json.dumps(figures, indent=2, sort_keys=True) + "\n")
    t = figures["trace_100_steps"]
    print(f"trace of a 100-step plan: {t['trace_ms']:.1f} ms (target {t['target_ms']} ms); text "
          f"{t['text_ms']:.1f} ms, page {t['html_ms']:.1f} ms")
    for name, f in figures.get("execute_off", {}).items():
        print(f"sim.execute, tracing off, {name} ({f['executions']} executions): {f['now_s']:.3f} s now, "
              f"{f['before_s']:.3f} s before: ratio {f['ratio']:.3f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
