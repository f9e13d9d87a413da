"""Executor speed: actions and plans per second executing oracle plans over the kit's test tasks
(mldt rules), the same under vh rules, the real VirtualHome program under vh rules, and the cost
of loading scenes and of the oracle. Writes results/bench/sim.json (atomically) and prints a summary.

    .venv/bin/python bench/bench_sim.py [--tasks 300] [--repeat 10] [--seed 0]

Times are process CPU time (time.process_time), so other work on a shared machine does not distort
them. The tasks are `--tasks` of the 400 test tasks of data/ (all four sets), drawn with `--seed`;
the VirtualHome program is the fixture in tests/fixtures/virtualhome (a data file, read as such).
"""
from __future__ import annotations

import argparse
import json
import platform
import random
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import datagen  # noqa: E402
import kit  # noqa: E402
import oracle  # noqa: E402
import sim  # noqa: E402

FIXTURES = ROOT / "tests" / "fixtures" / "virtualhome"


# CPU time of this process, so that other work on a shared machine does not distort the figures.
clock = time.process_time


def _timed(fn, min_seconds: float = 1.0) -> tuple[float, int]:
    """Run fn() until min_seconds of CPU time have passed; return (seconds, calls)."""
    calls, start = 0, clock()
    while True:
        fn()
        calls += 1
        elapsed = clock() - start
        if elapsed >= min_seconds:
            return elapsed, calls


def vh_plan(scene, plan: list[str]) -> list[str]:
    """The oracle plan made valid under vh rules: `walk <room>; grab <obj>` becomes `walk <obj>; grab`
    (VirtualHome's grab needs the object close; Unity's walks there itself)."""
    out = []
    for line in plan:
        step = sim.parse_line(line)
        if step.action == "grab" and out and sim.parse_line(out[-1]).action == "walk" \
                and scene.is_room(sim.parse_line(out[-1]).args[0][1]):
            out[-1] = sim.format_step(sim.Step("walk", step.args))
        out.append(line)
    return out


def bench(tasks: int, repeat: int, seed: int) -> dict:
    pool = [task for dataset in datagen.DATASETS for task in datagen.load_tasks(dataset)]
    chosen = random.Random(seed).sample(pool, min(tasks, len(pool)))
    tasks = len(chosen)
    graphs = [task.scene.to_graph() for task in chosen]
    goals = [task.goal for task in chosen]

    start = clock()
    scenes = [sim.Scene.from_graph(g) for g in graphs]
    load_s = clock() - start

    start = clock()
    plans = {"mldt": [oracle.oracle_plan(sc, goal) for sc, goal in zip(scenes, goals)]}
    oracle_s = clock() - start
    plans["vh"] = [vh_plan(sc, plan) for sc, plan in zip(scenes, plans["mldt"])]

    out = {"tasks": tasks, "repeat": repeat, "seed": seed,
           "mean_plan_length": sum(map(len, plans["mldt"])) / tasks, "clock": "process CPU time",
           "scene_nodes_mean": sum(len(g["nodes"]) for g in graphs) / tasks,
           "scene_edges_mean": sum(len(g["edges"]) for g in graphs) / tasks,
           "scenes_loaded_per_s": tasks / load_s, "oracle_plans_per_s": tasks / oracle_s}
    for rules in ("mldt", "vh"):
        actions = 0
        start = clock()
        for _ in range(repeat):
            for sc, plan, goal in zip(scenes, plans[rules], goals):
                result = sim.execute(sc, plan, goal, rules=rules)
                if not result.success:
                    raise AssertionError(f"{rules} plan failed: {result.message}")
                actions += result.steps_run
        elapsed = clock() - start
        out[rules] = {"actions_per_s": actions / elapsed, "plans_per_s": repeat * tasks / elapsed,
                      "actions": actions, "seconds": elapsed}

    program_file = FIXTURES / "TrimmedTestScene1_file1003_2_program.txt"
    graph_file = FIXTURES / "TrimmedTestScene1_file1003_2.json"
    if program_file.is_file() and graph_file.is_file():
        graph = json.loads(graph_file.read_text())["init_graph"]
        program = sim.script_lines(program_file.read_text())
        real = sim.Scene.from_graph(graph)
        seconds, calls = _timed(lambda: sim.execute(real, program, rules="vh"))
        load_seconds, loads = _timed(lambda: sim.Scene.from_graph(graph))
        out["virtualhome_fixture_vh"] = {"actions_per_s": calls * len(program) / seconds,
                                         "programs_per_s": calls / seconds,
                                         "scene_loads_per_s": loads / load_seconds,
                                         "edges": len(graph["edges"])}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", type=int, default=300)
    parser.add_argument("--repeat", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "bench" / "sim.json")
    args = parser.parse_args(argv)
    if args.tasks < 1 or args.repeat < 1:
        parser.error("--tasks and --repeat must be at least 1")
    figures = bench(args.tasks, args.repeat, args.seed)
    figures["python"] = platform.python_version()
    figures["machine"] = platform.machine()
    figures["command"] = "python bench/bench_sim.py " + " ".join(
        f"--{k} {getattr(args, k)}" for k in ("tasks", "repeat", "seed"))
    kit.write_atomic(args.out, json.dumps(figures, indent=2, sort_keys=True) + "\n")
    for rules in ("mldt", "vh"):
        f = figures[rules]
        print(f"{rules:5s} rules: {f['actions_per_s']:,.0f} actions/s, {f['plans_per_s']:,.0f} plans/s "
              f"(oracle plans, {figures['mean_plan_length']:.1f} steps, goal checked after every step, "
              f"{args.tasks} tasks x {args.repeat})")
    if "virtualhome_fixture_vh" in figures:
        f = figures["virtualhome_fixture_vh"]
        print(f"real VirtualHome graph ({f['edges']} edges), vh rules: {f['actions_per_s']:,.0f} actions/s, "
              f"{f['scene_loads_per_s']:,.0f} scene loads/s")
    print(f"scene loading: {figures['scenes_loaded_per_s']:,.0f}/s; oracle: {figures['oracle_plans_per_s']:,.0f} plans/s")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
