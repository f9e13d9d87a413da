"""Success rate with repeat penalty 1.0 and 1.1 on a sample of tasks per method: the measurement behind
the default `repeat_penalty` of llm.LlamaBackend. Besides SR, it counts MLDT's calls answered exactly
right when given the perfect upstream answers (where the penalty hurts copying names and ids).

    .venv/bin/python bench/penalty_sweep.py [--tasks 6] [--call-tasks 20] [--methods embodied,react,mldt,mldt-goal,mldt-task] [--demos 3]
                                            [--dataset indistribution] [--model smollm2-135m] [--adapter A.gguf] [--out F]

With `--adapter` (a fine-tuned method, usually `--demos 0 --call-tasks 0`) it measures whether the
penalty stops an adapter's answers from looping: `runaway` counts the calls cut at the cap.

The paper decodes with Hugging Face's repetition_penalty=1.1, over the whole context; the 1.1 run
here does the same (`penalty_last_n=-1`: prompt and generated tokens). Generation is capped per level
(MAX_TOKENS) well above a correct answer's length, to keep runaway outputs cheap. Every completion is recorded
in results/tmp/penalty_sweep.jsonl.gz, so a second run with the same settings replays instantly and
an interrupted run resumes. Writes results/bench/penalty_sweep.json (atomically) and prints a table.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import datagen  # noqa: E402
import evaluate  # noqa: E402
import backends  # noqa: E402
import report  # noqa: E402
from backends import transcripts  # noqa: E402
import mldt  # noqa: E402
import prompts as P  # noqa: E402

OUT = ROOT / "results" / "bench" / "penalty_sweep.json"   # --out to keep another sweep beside it
TRANSCRIPT = ROOT / "results" / "tmp" / "penalty_sweep.jsonl.gz"
PENALTIES = (1.0, 1.1)
# Caps well above a correct answer (Embodied's longest dev answer has 22 lines, ~270 tokens), so only
# runaway generations are cut; the planners' own caps (4096 and more) make a runaway cost minutes.
MAX_TOKENS = {"embodied": 640, "react": 1024, "goal-action": 640, "task": 512, "action": 128}


def sample(tasks: list, n: int) -> list:
    """n tasks spread evenly over the (id-ordered) test set, so every complexity is represented."""
    if n >= len(tasks):
        return list(tasks)
    return [tasks[(i * len(tasks)) // n] for i in range(n)]


def call_accuracy(tasks: list, store, args) -> list[dict]:
    """Per MLDT call, given the perfect upstream answers: does the model's answer parse to the same
    subtasks (task level) or script lines (action level) as the perfect answer? SR needs every call
    right; this counts the calls, where copying names and ids from the prompt is what matters."""
    parsers = {"task": (mldt.parse_subtasks, P.GOAL_MARKER), "action": (mldt.parse_actions, P.ACTION_MARKER)}
    rows = []
    for penalty in PENALTIES:
        backend = open_recorded(args, store, penalty)
        counts = {level: [0, 0] for level in parsers}
        for task in tasks:
            for level, prompt, answer in mldt.reference_outputs(task, "mldt", demos=args.demos, max_tokens=MAX_TOKENS):
                parse, marker = parsers[level]
                text = backend.complete(prompt, MAX_TOKENS[level], stop=mldt.STOP[level]).text
                counts[level][0] += P.read_answer(text, marker, parse, prompt).parsed == parse(answer)[0]
                counts[level][1] += 1
            print(f"  calls penalty {penalty}: {task.task_id} {counts}", file=sys.stderr, flush=True)
        rows += [{"level": level, "repeat_penalty": penalty, "exact": exact, "calls": n}
                 for level, (exact, n) in counts.items()]
    return rows


def open_recorded(args, store, penalty: float):
    """The model (and adapter) at `penalty`, answering from `store` what it already holds."""
    settings = {"adapter": args.adapter} if args.adapter else {}
    live = backends.open_backend(args.model, repeat_penalty=penalty, **settings)
    return transcripts.ReplayBackend(store, fallback=transcripts.RecordingBackend(live, store))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", type=int, default=6, help="tasks per method for SR")
    parser.add_argument("--call-tasks", type=int, default=20, help="tasks for the per-call accuracy")
    parser.add_argument("--methods", default="embodied,react,mldt,mldt-goal,mldt-task")
    parser.add_argument("--demos", type=int, default=3)
    parser.add_argument("--dataset", default="indistribution")
    parser.add_argument("--model", default="smollm2-135m")
    parser.add_argument("--adapter", help="a LoRA adapter (.gguf) for every call")
    parser.add_argument("--out", type=Path, default=OUT, help="the JSON figures (default %(default)s)")
    args = parser.parse_args(argv)
    tasks = sample(datagen.load_tasks(args.dataset), args.tasks)
    store = transcripts.TranscriptStore(TRANSCRIPT)
    started = time.perf_counter()
    rows = []
    for method in args.methods.split(","):
        planner = mldt.make_planner(method, demos=args.demos, max_tokens=MAX_TOKENS)
        for penalty in PENALTIES:
            backend = open_recorded(args, store, penalty)
            records = []
            for task in tasks:
                records.append(evaluate.run_task(task, planner, backend))
                print(f"  {method} penalty {penalty}: {task.task_id} success={records[-1]['success']}",
                      file=sys.stderr, flush=True)
            summary = report.metrics(records)
            rows.append({"method": method, "repeat_penalty": penalty, "tasks": len(records),
                         "successes": sum(bool(r["success"]) for r in records),
                         "executable": sum(bool(r["executable"]) for r in records),
                         "runaway": sum(o.get("finish_reason") == "length" for r in records for o in r["outputs"]),
                         "metrics": summary, "task_ids": [t.task_id for t in tasks]})
    calls = call_accuracy(sample(datagen.load_tasks(args.dataset), args.call_tasks), store, args) \
        if args.call_tasks > 0 else []
    result = {"dataset": args.dataset, "model": args.model, "adapter": args.adapter and Path(args.adapter).name,
              "demos": args.demos, "penalty_last_n": -1,
              "call_tasks": args.call_tasks,
              "max_tokens": MAX_TOKENS,
              "rows": rows, "calls": calls, "seconds": round(time.perf_counter() - started, 1)}
    evaluate.write_json_atomic(args.out, result)
    print("| method | repeat_penalty | SR | executable | GCR % | calls cut at the cap |\n|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['method']} | {row['repeat_penalty']} | {row['successes']}/{row['tasks']} | "
              f"{row['executable']}/{row['tasks']} | {row['metrics']['gcr']:.1f} | {row['runaway']} |")
    if calls:
        print("\n| MLDT call level | repeat_penalty | answers equal to the perfect one |\n|---|---|---|")
    for row in calls:
        print(f"| {row['level']} | {row['repeat_penalty']} | {row['exact']}/{row['calls']} |")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
