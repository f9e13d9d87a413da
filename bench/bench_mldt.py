"""Benchmark of the planners' text side: demo retrieval speed, and how long perfect answers and
prompts are in the default model's tokens (which is what the per-level caps mldt.MAX_TOKENS must
cover, and what the context window must hold).

    .venv/bin/python bench/bench_mldt.py [--queries N]

Writes results/bench/mldt.json and prints it. Retrieval: N queries per pool (the masked units of the
test sets' reference calls, cycled), wall time on one core. Lengths: every reference call of every
method on the four test sets, without demos (answers) and with 3 demos (prompts), tokenized with
SmolLM2-135M's tokenizer (llama.cpp, vocabulary only).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import datagen  # noqa: E402
import mldt  # noqa: E402
import prompts as P  # noqa: E402

OUT = Path(__file__).resolve().parent.parent / "results" / "bench" / "mldt.json"


def _tokenizer():
    import fetch
    from llama_cpp import Llama
    model = Llama(model_path=str(fetch.MODELS[fetch.DEFAULT_MODEL].path), vocab_only=True, verbose=False)
    return lambda text: len(model.tokenize(text.encode("utf-8"), add_bos=False, special=False))


def bench(queries: int) -> dict:
    tasks = [t for name in datagen.DATASETS for t in datagen.load_tasks(name)]
    count = _tokenizer()
    answers: dict[str, int] = {}
    prompts_3: dict[str, int] = {}
    units: dict[str, list[str]] = {}
    started = time.perf_counter()
    for method in mldt.PAPER_MODES:
        plain, shown = mldt.make_planner(method), mldt.make_planner(method, demos=3)
        for task in tasks:
            for record in plain.reference_records(task):
                level = record["level"]
                answers[level] = max(answers.get(level, 0), count(record["answer"]))
                query = P.match_task(record["unit"]) if level == "action" else P.match_goal(record["unit"])
                units.setdefault(record["pool"], []).append(query)
            for record in shown.reference_records(task):
                prompts_3[record["level"]] = max(prompts_3.get(record["level"], 0), count(record["prompt"]))
    lengths_seconds = time.perf_counter() - started
    retrieval = {}
    for name in P.POOLS:
        pool = P.load_pool(name)
        todo = [units[name][i % len(units[name])] for i in range(queries)]
        started = time.perf_counter()
        for query in todo:
            pool.top(query, 3)
        seconds = time.perf_counter() - started
        retrieval[name] = {"entries": pool.size, "distinct_matches": len(pool.matches),
                           "queries": queries, "seconds": round(seconds, 3),
                           "queries_per_minute": round(queries / seconds * 60)}
    return {"tasks": len(tasks), "max_answer_tokens": answers, "max_tokens_caps": mldt.MAX_TOKENS,
            "max_prompt_tokens_with_3_demos": prompts_3, "retrieval": retrieval,
            "lengths_seconds": round(lengths_seconds, 1), "tokenizer": "SmolLM2-135M-Instruct (llama.cpp)"}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=2000)
    args = parser.parse_args()
    result = bench(args.queries)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    temp = OUT.with_suffix(".json.partial")
    temp.write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    temp.replace(OUT)
    print(json.dumps(result, indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
