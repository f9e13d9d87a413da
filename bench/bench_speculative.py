"""Would prompt-lookup speculative decoding speed up the live runs? Measured, not assumed.

llama-cpp-python's `LlamaPromptLookupDecoding` drafts the next tokens by finding the last n-gram of
the text earlier in the prompt, and the model checks the draft in one batch. Greedy answers that copy
their demos accept long drafts, but each check evaluates the whole draft. This benchmark takes:

1. the shipped completions of the default model (`data/transcripts/smollm2-135m.jsonl.gz`, a seeded
   sample), and replays the drafting on their tokens: how many tokens each check accepts and how
   many it evaluates (no model runs; the greedy answers are assumed unchanged, which batched
   evaluation does not even promise bit for bit);
2. the model's time to evaluate a batch of 1..16 tokens after a 3,000-token prompt (the length of a
   3-demo prompt), on the kit's backend (its thread count);

and estimates the decode time per generated token with and without drafting. Writes
results/bench/speculative.json.

    .venv/bin/python bench/bench_speculative.py [--completions 300] [--repeats 6]
"""
from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import fetch  # noqa: E402
import kit  # noqa: E402
import backends  # noqa: E402
from backends import transcripts  # noqa: E402

OUT = ROOT / "results" / "bench" / "speculative.json"
STORE = ROOT / "data" / "transcripts" / "smollm2-135m.jsonl.gz"
SETTINGS = ((2, 10), (3, 5), (2, 4))          # (max n-gram, draft tokens): llama-cpp-python's default first
BATCHES = (1, 2, 4, 8, 11, 16)
CONTEXT = 3000


def sample_completions(count: int) -> list[dict]:
    store = transcripts.TranscriptStore(STORE)
    keys = sorted(store.keys())
    random.Random(0).shuffle(keys)
    records = (store.get(key) for key in keys)
    return [r for r in records if "text" in r][:count]


def drafting(tokens: list[tuple[list[int], list[int]]], ngram: int, draft: int) -> dict:
    """Replay prompt-lookup drafting on (prompt, answer) tokens: checks made, tokens evaluated."""
    import numpy as np
    from llama_cpp.llama_speculative import LlamaPromptLookupDecoding
    checks = evaluated = produced = 0
    for prompt, answer in tokens:
        ids = np.array(prompt + answer, dtype=np.intc)
        at, end = len(prompt), len(prompt) + len(answer)
        while at < end:                          # one check produces ids[at] and the accepted drafts
            guess = LlamaPromptLookupDecoding.find_candidate_pred_tokens(ids[:at + 1], ngram, draft)
            accepted = 0
            while accepted < len(guess) and at + 1 + accepted < end and ids[at + 1 + accepted] == guess[accepted]:
                accepted += 1
            checks, evaluated, at = checks + 1, evaluated + 1 + len(guess), at + 1 + accepted
        produced += len(answer)
    return {"max_ngram": ngram, "draft_tokens": draft, "checks": checks, "tokens_evaluated": evaluated,
            "tokens_produced": produced, "tokens_per_check": produced / checks,
            "mean_batch": evaluated / checks}


def batch_seconds(backend, prompt: str, repeats: int) -> dict[int, float]:
    """Median seconds to evaluate a batch of b tokens after a CONTEXT-token prompt."""
    llama = backend.llama
    tokens = backend.tokenize(prompt)[:CONTEXT]
    llama.reset()
    llama.eval(tokens)
    start, times = llama.n_tokens, {}
    for size in BATCHES:
        spent = []
        for _ in range(repeats):
            llama.n_tokens = start                  # eval drops the cache past n_tokens first
            began = time.perf_counter()
            llama.eval(tokens[100:100 + size])
            spent.append(time.perf_counter() - began)
        times[size] = statistics.median(spent)
    llama.reset()
    return times


def per_token_seconds(draft: dict, times: dict[int, float]) -> float:
    """Decode seconds per produced token with drafting: a check costs a batch of its mean size."""
    sizes = sorted(times)
    mean = draft["mean_batch"]
    lower = max(s for s in sizes if s <= mean)
    upper = min((s for s in sizes if s >= mean), default=sizes[-1])
    cost = times[lower] if upper == lower else times[lower] + (times[upper] - times[lower]) * (
        (mean - lower) / (upper - lower))
    return cost / draft["tokens_per_check"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--completions", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=6)
    args = parser.parse_args(argv)
    if fetch.verify(fetch.MODELS[fetch.DEFAULT_MODEL]) is not None or not STORE.exists():
        print("bench_speculative: skipped: needs the default model (make model) and the shipped transcripts",
              file=sys.stderr)
        return 0
    backend = backends.open_backend(fetch.DEFAULT_MODEL)
    sample = sample_completions(args.completions)
    tokens = [(backend.tokenize(r["prompt"]), backend.llama.tokenize(r["text"].encode("utf-8"), add_bos=False,
                                                                     special=True)) for r in sample]
    longest = max(sample, key=lambda r: len(r["prompt"]))["prompt"]
    times = batch_seconds(backend, longest, args.repeats)
    drafts = [drafting(tokens, ngram, draft) for ngram, draft in SETTINGS]
    for d in drafts:
        d["seconds_per_token"] = per_token_seconds(d, times)
    results = {"benchmark": "bench_speculative", "completions": len(sample), "context_tokens": CONTEXT,
               "threads": backend.threads, "load_average_1min": round(os.getloadavg()[0], 2),
               "batch_seconds": {str(k): v for k, v in times.items()},
               "plain_seconds_per_token": times[1], "drafting": drafts,
               "speedup": {f"{d['max_ngram']}/{d['draft_tokens']}": times[1] / d["seconds_per_token"]
                           for d in drafts}}
    kit.write_atomic(OUT, json.dumps(results, indent=2, sort_keys=True) + "\n")
    print(json.dumps(results, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
