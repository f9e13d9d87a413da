"""Batched decoding (batched.py) against one call at a time: byte identity and speed.

Takes N shipped prompts, a seeded sample of the fine-tuned MLDT row's action-level calls (short
prompts, short answers: the calls the fine-tuned rows make most), and answers each twice with the
default model: one at a time with LlamaBackend, and with BatchedLlamaBackend from K threads that
each make one call at a time (as `mldt eval --parallel K` does). It counts the completions whose
text, token counts, finish reason and key are identical both ways, and the generated tokens per
second of wall time and per CPU-second of this process, both ways. Writes results/bench/batch.json.

With --adapter, both ways use the row's own LoRA adapter (the shipped answers are then the
sequential ones too), and the adapter's calls are batched although BatchedLlamaBackend does not
batch them: this counts what batching them would change (results/bench/batch_adapter.json).

With --model ALIAS (e.g. gemma3-270m) the same prompts go to another registry model, one at a time
and batched, without an adapter (results/bench/batch_ALIAS.json).

    .venv/bin/python bench/bench_batch.py [--prompts 300] [--slots 8] [--seed 0] [--adapter] [--model ALIAS]
"""
from __future__ import annotations

import argparse
import json
import queue
import random
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import fetch  # noqa: E402
import kit  # noqa: E402
from backends import llm  # noqa: E402
from backends import transcripts  # noqa: E402
from backends import batched as batching  # noqa: E402

OUT = ROOT / "results" / "bench" / "batch.json"
STORE = ROOT / "data" / "transcripts" / "smollm2-135m+smollm2-135m-mldt.jsonl.gz"
ADAPTER = ROOT / "adapters" / "smollm2-135m-mldt.gguf"
ACTION_CAP = 256                 # mldt.MAX_TOKENS["action"]: the action-level calls


def sample_calls(count: int, seed: int) -> list[dict]:
    """`count` shipped action-level calls (distinct prompts, no grammar), drawn with `seed`."""
    store = transcripts.TranscriptStore(STORE)
    records = (store.get(key) for key in sorted(store.keys()))
    calls = [r for r in records if "text" in r and r["max_tokens"] == ACTION_CAP and r["grammar"] is None]
    random.Random(seed).shuffle(calls)
    if len(calls) < count:
        raise SystemExit(f"error: {STORE.name} has {len(calls)} action-level calls, fewer than --prompts {count}")
    return calls[:count]


def answer(complete, calls: list[dict], threads: int) -> tuple[list[llm.Completion], float, float]:
    """The completions of `calls` from `threads` threads making one call at a time; wall and CPU seconds."""
    jobs: queue.Queue = queue.Queue()
    for index, call in enumerate(calls):
        jobs.put((index, call))
    out: list = [None] * len(calls)

    def work():
        while True:
            try:
                index, call = jobs.get_nowait()
            except queue.Empty:
                return
            out[index] = complete(call["prompt"], call["max_tokens"], call["stop"])

    wall, cpu = time.perf_counter(), time.process_time()
    workers = [threading.Thread(target=work) for _ in range(threads)]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def fields(completion: llm.Completion) -> tuple:
    return completion.text, completion.tokens_in, completion.tokens_out, completion.finish_reason, completion.key


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prompts", type=int, default=300)
    parser.add_argument("--slots", type=int, default=8, help="sequences decoded together (K)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-tokens", type=int, default=None,
                        help="cap every call at this many tokens (default: the call's own, 256)")
    parser.add_argument("--adapter", action="store_true", help="with the row's adapter, batched anyway")
    parser.add_argument("--model", default=fetch.DEFAULT_MODEL, choices=sorted(fetch.MODELS),
                        help="the registry model that answers (default: the default model)")
    parser.add_argument("--out", type=Path, default=None,
                        help=f"default {OUT.name} (batch_adapter.json, batch_ALIAS.json)")
    args = parser.parse_args(argv)
    other = args.model != fetch.DEFAULT_MODEL
    if other and args.adapter:
        print("error: --adapter is the default model's MLDT adapter; leave out --model", file=sys.stderr)
        return 2
    out = args.out or (OUT.with_name("batch_adapter.json") if args.adapter
                       else OUT.with_name(f"batch_{args.model}.json") if other else OUT)
    if fetch.verify(fetch.MODELS[args.model]) is not None or (args.adapter and not ADAPTER.is_file()):
        print(f"error: the model {args.model} (or with --adapter the MLDT adapter) is missing: run "
              f"{fetch.fetch_command(args.model)}", file=sys.stderr)
        return 2
    calls = sample_calls(args.prompts, args.seed)
    if args.max_tokens:
        calls = [{**call, "max_tokens": min(call["max_tokens"], args.max_tokens)} for call in calls]
    batched = batching.BatchedLlamaBackend(args.model, slots=args.slots,
                                           **({"adapter": str(ADAPTER)} if args.adapter else {}))
    sequential = batched.sequential
    if args.adapter:          # batch the adapter's calls anyway, to count what that would change
        batched._scheduler = batching._Scheduler(sequential.llama, args.slots, sequential.n_ctx, lora=True)
        batched._batched = True
    one, one_wall, one_cpu = answer(sequential.complete, calls, 1)
    many, many_wall, many_cpu = answer(batched.complete, calls, args.slots)
    scheduler = batched._scheduler
    tokens = sum(c.tokens_out for c in one)
    identical = sum(fields(a) == fields(b) for a, b in zip(one, many))
    results = {
        "model": args.model, "prompts": len(calls), "slots": args.slots, "seed": args.seed, "store": STORE.name,
        "max_tokens": args.max_tokens or ACTION_CAP,
        "adapter": ADAPTER.name if args.adapter else None, "identical": identical,
        "identical_line": f"{identical} of {len(calls)} batched completions identical to sequential ones",
        "generated_tokens": tokens, "prompt_tokens": sum(c.tokens_in for c in one),
        "sequential": {"wall_s": round(one_wall, 2), "cpu_s": round(one_cpu, 2),
                       "tokens_per_s": round(tokens / one_wall, 2), "tokens_per_cpu_s": round(tokens / one_cpu, 2)},
        "batched": {"wall_s": round(many_wall, 2), "cpu_s": round(many_cpu, 2),
                    "tokens_per_s": round(tokens / many_wall, 2), "tokens_per_cpu_s": round(tokens / many_cpu, 2),
                    "decode_steps": scheduler.steps, "mean_batch": round(scheduler.decoded / max(1, scheduler.steps), 2)},
        "speedup_wall": round(one_wall / many_wall, 2), "speedup_cpu": round(one_cpu / many_cpu, 2),
        "threads": sequential.threads, "identity_unchanged": batched.identity() == sequential.identity(),
    }
    if args.adapter:
        for name, got in (("sequential", one), ("batched", many)):
            results[f"{name}_identical_to_shipped"] = sum(c.text == call["text"] for c, call in zip(got, calls))
    batched.close()
    kit.write_atomic(out, json.dumps(results, indent=2, sort_keys=True) + "\n")
    print(json.dumps(results, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
