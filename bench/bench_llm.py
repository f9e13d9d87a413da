"""Speed of the llama.cpp backend on the default model, and of the transcript store.

Measures prefill and decode tokens per second at 1 and 2 threads (llama.cpp's own timers), the effect
of prompt-prefix reuse across consecutive calls, the kit's overhead per call against a bare
llama-cpp-python call on the same prompts, the cost of the repeat penalty and of a grammar, and how
fast transcripts record and replay. Writes results/bench/llm.json (atomically) and prints a summary.

    .venv/bin/python bench/bench_llm.py [--repeats 2]

On a shared machine the wall-clock figures are noisy: the load average at start and end is recorded
with them. The kit's own work per call (key, tokenization, bookkeeping) is also timed on its own,
which is the stable way to read the overhead.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import fetch  # noqa: E402
import kit  # noqa: E402
from backends import grammar  # noqa: E402
import backends  # noqa: E402
from backends import llm  # noqa: E402
from backends import transcripts  # noqa: E402

OUT = ROOT / "results" / "bench" / "llm.json"
HEADER = ("from actions import walk <obj>, grab <obj>, switchon <obj>, open <obj>, close <obj>, "
          "putin <obj> <obj>, putback <obj> <obj>\n\n")
DEMOS = [
    ("grab plate(id:333) in kitchencabinet(id:131)", ["walk('kitchencabinet(id:131)')", "open('kitchencabinet(id:131)')",
                                                      "grab('plate(id:333)')", "close('kitchencabinet(id:131)')"]),
    ("put wineglass(id:336) on kitchentable(id:123)", ["walk('kitchentable(id:123)')",
                                                        "putback('wineglass(id:336)', 'kitchentable(id:123)')"]),
    ("put cupcake(id:333) in fridge(id:149)", ["walk('fridge(id:149)')", "open('fridge(id:149)')",
                                               "putin('cupcake(id:333)', 'fridge(id:149)')", "close('fridge(id:149)')"]),
    ("grab plate(id:336) in bedroom(id:185)", ["walk('bedroom(id:185)')", "grab('plate(id:336)')"]),
    ("switch on stove(id:150)", ["switchon('stove(id:150)')"]),
    ("grab chicken(id:332) in microwave(id:158)", ["walk('microwave(id:158)')", "open('microwave(id:158)')",
                                                   "grab('chicken(id:332)')", "close('microwave(id:158)')"]),
    ("put plate(id:332) on sink(id:143)", ["walk('sink(id:143)')", "putback('plate(id:332)', 'sink(id:143)')"]),
    ("put pancake(id:332) in stove(id:150)", ["walk('stove(id:150)')", "open('stove(id:150)')",
                                              "putin('pancake(id:332)', 'stove(id:150)')", "close('stove(id:150)')"]),
]
QUERIES = ["grab milk(id:401) in fridge(id:140)", "put milk(id:401) on kitchentable(id:123)",
           "grab cutleryfork(id:332) in kitchencabinet(id:129)", "switch on microwave(id:158)"]
STOP = ["# task:"]


def demo_text(task: str, calls: list[str]) -> str:
    return f"# task: {task}\ndef task():\n" + "".join(f"    {c}\n" for c in calls) + "\n"


def prompt(query: str, demos: int) -> str:
    return HEADER + "".join(demo_text(*d) for d in DEMOS[:demos]) + f"# task: {query}\ndef task():\n"


class Perf:
    """llama.cpp's prompt-eval and eval timers around one call."""

    def __init__(self, llama):
        import llama_cpp
        self.lc, self.ctx = llama_cpp, llama._ctx.ctx

    def __enter__(self):
        self.lc.llama_perf_context_reset(self.ctx)
        return self

    def __exit__(self, *exc):
        data = self.lc.llama_perf_context(self.ctx)
        self.prefill = (data.n_p_eval, data.t_p_eval_ms / 1000)
        self.decode = (data.n_eval, data.t_eval_ms / 1000)


def rate(pairs) -> float:
    tokens, seconds = sum(p[0] for p in pairs), sum(p[1] for p in pairs)
    return round(tokens / seconds, 1) if seconds else float("nan")


def say(text: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)


def bench_threads(repeats: int) -> dict:
    long_prompt = prompt(QUERIES[0], demos=3)
    out = {}
    for threads in (1, 2):
        backend = llm.LlamaBackend(fetch.DEFAULT_MODEL, n_ctx=4096, threads=threads, threads_batch=threads,
                                   prefix_cache=0)    # cold means cold: no saved state restored
        prefill, decode, walls = [], [], []
        for _ in range(repeats):
            say(f"threads={threads}")
            backend.llama.reset()                      # a cold prompt: no prefix in the KV cache
            start = time.perf_counter()
            with Perf(backend.llama) as perf:
                backend.complete(long_prompt, 32)
            walls.append(time.perf_counter() - start)
            prefill.append(perf.prefill)
            decode.append(perf.decode)
        out[str(threads)] = {"prefill_tok_s": rate(prefill), "decode_tok_s": rate(decode),
                             "prompt_tokens": prefill[0][0], "generated_tokens": decode[0][0],
                             "call_seconds_median": round(statistics.median(walls), 3)}
        backend.close()
    return out


def bench_prefix(backend, repeats: int) -> dict:
    prompts = [prompt(q, demos=3) for q in QUERIES]
    result = {}
    for mode in ("cold", "warm"):
        say(f"prefix reuse, {mode}")
        walls, evaluated = [], []
        for _ in range(repeats):
            for text in prompts:
                if mode == "cold":
                    backend.llama.reset()
                start = time.perf_counter()
                with Perf(backend.llama) as perf:
                    backend.complete(text, 32, STOP)
                walls.append(time.perf_counter() - start)
                evaluated.append(perf.prefill[0])
        result[mode] = {"call_seconds_median": round(statistics.median(walls), 3),
                        "prompt_tokens_evaluated_median": statistics.median(evaluated)}
    result["prompt_tokens"] = len(backend.tokenize(prompts[0]))
    return result


def bench_overhead(backend, repeats: int) -> dict:
    prompts = [prompt(q, demos=3) for q in QUERIES]
    llama = backend.llama
    with tempfile.TemporaryDirectory() as tmp:
        recorder = transcripts.RecordingBackend(backend, transcripts.TranscriptStore(Path(tmp) / "t.jsonl.gz"))
        calls = {
            "bare": lambda p: llama.create_completion(p, max_tokens=32, stop=STOP, temperature=0.0, seed=0),
            "kit": lambda p: backend.complete(p, 32, STOP),
            "kit+record": lambda p: recorder.complete(p, 32, STOP),
        }
        times = {name: [] for name in calls}
        say("overhead")
        for _ in range(repeats):
            for name, call in calls.items():           # whole passes, so each sees the same cache state
                start = time.perf_counter()
                for text in prompts:
                    call(text)
                times[name].append((time.perf_counter() - start) / len(prompts))
        # the kit's own work per call, timed alone: key, tokenization, recording
        n = 200
        start = time.perf_counter()
        for i in range(n):
            text = prompts[i % len(prompts)]
            backend.key(text, 32, STOP)
            backend.tokenize(text)
        own = (time.perf_counter() - start) / n
        store = transcripts.TranscriptStore(Path(tmp) / "o.jsonl.gz")
        sample = backend.complete(prompts[0], 32, STOP)
        start = time.perf_counter()
        for i in range(n):
            store.add(f"{i:064x}", "0" * 64, prompts[0], 32, STOP, None, sample)
        record_cost = (time.perf_counter() - start) / n
    median = {name: statistics.median(values) for name, values in times.items()}
    return {
        "call_seconds_median": {k: round(v, 4) for k, v in median.items()},
        "overhead_pct_measured": {k: round(100 * (median[k] / median["bare"] - 1), 1) for k in ("kit", "kit+record")},
        "kit_own_ms_per_call": round(own * 1000, 3),
        "record_ms_per_call": round(record_cost * 1000, 3),
        "overhead_pct_own_work": round(100 * (own + record_cost) / median["bare"], 2),
    }


def bench_decoding_options(backend, repeats: int) -> dict:
    """Wall time per generated token (sampling included, which llama.cpp's eval timer leaves out),
    on a prompt already in the KV cache, plain, with the whole-context penalty and with a grammar."""
    text = prompt(QUERIES[0], demos=3)
    names = "fridge milk kitchencabinet plate kitchentable stove microwave sink cupcake wineglass".split()
    objects = [(name, 100 + 13 * k + i) for k in range(6) for i, name in enumerate(names)]
    penalised = llm.LlamaBackend(fetch.DEFAULT_MODEL, n_ctx=backend.n_ctx, repeat_penalty=1.1, prefix_cache=0)
    variants = {"plain": (backend, None), "repeat_penalty_1.1_whole_context": (penalised, None),
                "grammar_60_objects": (backend, grammar.action_grammar(objects))}
    out = {}
    for name, (chosen, gbnf) in variants.items():
        say(name)
        chosen.complete(text, 48, grammar=gbnf)        # warm: the prompt is then in the KV cache
        seconds = tokens = 0
        for _ in range(repeats):
            start = time.perf_counter()
            done = chosen.complete(text, 48, grammar=gbnf)
            seconds += time.perf_counter() - start
            tokens += done.tokens_out
        out[name] = {"ms_per_token": round(1000 * seconds / tokens, 2), "tokens": tokens}
    history = list(range(2000))                        # feeding a 2,000-token prompt to the penalty
    start = time.perf_counter()
    for _ in range(10):
        penalised._penalised_sampler(history, repeat_penalty=1.1, temp=0.0, grammar=None)
    out["penalty_prompt_feed_ms_per_2000_tokens"] = round((time.perf_counter() - start) * 100, 2)
    return out


AMX_CHECK = """
import hashlib, json, sys
sys.path.insert(0, {root!r})
if sys.argv[1] == "no-extra-bufts":                    # the notes' AMX workaround
    import llama_cpp.llama_cpp as lc
    default = lc.llama_model_default_params
    def patched():
        params = default(); params.use_extra_bufts = False; return params
    lc.llama_model_default_params = patched
from backends import llm
text = backends.open_backend("smollm2-135m", n_ctx=1024).complete({prompt!r}, 48).text
print(json.dumps(hashlib.sha256(text.encode()).hexdigest()))
"""


def bench_amx_check() -> dict:
    """Does this build run Q4_1 correctly without the AMX workaround? Same greedy text with and without."""
    import subprocess
    script = AMX_CHECK.format(root=str(ROOT), prompt=prompt(QUERIES[0], demos=3))
    out = {}
    for mode in ("default", "no-extra-bufts"):
        run = subprocess.run([sys.executable, "-c", script, mode], capture_output=True, text=True, timeout=600)
        out[mode] = {"returncode": run.returncode,
                     "text_sha256": json.loads(run.stdout.strip().splitlines()[-1]) if run.returncode == 0 else None}
    out["same_output"] = out["default"]["text_sha256"] == out["no-extra-bufts"]["text_sha256"] is not None
    return out


def bench_transcripts(n: int = 10_000) -> dict:
    scripted = llm.ScriptedBackend(lambda p: "walk('kitchen(id:50)')\n" * 8)
    prompts = [prompt(QUERIES[i % 4], demos=3) + f"# {i}\n" for i in range(n)]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "t.jsonl.gz"
        recorder = transcripts.RecordingBackend(scripted, transcripts.TranscriptStore(path))
        start = time.perf_counter()
        for text in prompts:
            recorder.complete(text, 64, STOP)
        write = time.perf_counter() - start
        start = time.perf_counter()
        replay = backends.open_backend(f"replay:{path}")
        opened = time.perf_counter() - start
        start = time.perf_counter()
        for text in prompts:
            replay.complete(text, 64, STOP)
        read = time.perf_counter() - start
        size = path.stat().st_size
    return {"records": n, "bytes_per_record": round(size / n), "record_per_s": round(n / write),
            "open_seconds": round(opened, 3), "replay_per_s": round(n / read)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)
    problem = fetch.verify(fetch.MODELS[fetch.DEFAULT_MODEL])
    if problem:
        print(f"error: {problem}; run `make model`", file=sys.stderr)
        return 1
    load_start = os.getloadavg()[0]
    started = time.perf_counter()
    results = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                           "load_average_start": round(load_start, 2)},
               "model": fetch.DEFAULT_MODEL}
    import llama_cpp
    results["llama_cpp_python"] = llama_cpp.__version__
    say("AMX check")
    results["amx_check"] = bench_amx_check()
    results["threads"] = bench_threads(args.repeats)
    say("transcripts")
    results["transcripts"] = bench_transcripts()
    backend = llm.LlamaBackend(fetch.DEFAULT_MODEL, n_ctx=4096, prefix_cache=0)   # the previous call's prefix only
    results["default_threads"] = backend.threads
    results["prefix_reuse"] = bench_prefix(backend, args.repeats)
    results["overhead"] = bench_overhead(backend, args.repeats)
    results["decoding_options"] = bench_decoding_options(backend, args.repeats)
    results["machine"]["load_average_end"] = round(os.getloadavg()[0], 2)
    results["seconds"] = round(time.perf_counter() - started, 1)
    kit.write_atomic(OUT, json.dumps(results, indent=2, sort_keys=True) + "\n")
    print(json.dumps(results, indent=2, sort_keys=True))
    print(f"wrote {OUT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
