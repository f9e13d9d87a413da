"""Prefix reuse beyond consecutive calls (prefixes.py, `prefix_cache=MB`): byte identity and saving.

Takes the shipped MLDT and MLDT-goal N=3 runs (data/transcripts/, the rows whose calls alternate
between task-level and action-level prompts) and, for each of their four test sets, the first
--calls calls of the run in a live run's order: the tasks sorted as `mldt eval` sorts them
(evaluate.prompt_order), each planned by the run's planner on its shipped transcript. Each call is
capped at --max-tokens. All of them are answered twice in this process, method by method as `mldt
eval --dataset all` runs them (the context and the saved states emptied between methods), with the
default model and 1 thread: prefix_cache=0 (only the previous call's KV cells reused, as before) and
prefix_cache=--mb. It counts the completions identical both ways (text, token counts, finish reason,
key), the prompt tokens prefilled each way (the first Llama.eval of each call) and the CPU seconds of
this process each way.

Then, without running the model, it counts the prompt tokens either way would prefill over every
call of every shipped N=3 run (all tasks, in a live run's order), with the same rule as
prefixes.PrefixCache but on states of the prompt tokens alone (the live states also hold the
generated ones), so an estimate; on the calls measured above it is set beside the measured count.
Writes results/bench/prefix_reuse.json.

With --model ALIAS another registry model answers (e.g. gemma3-270m; the prompts are the same text),
written to results/bench/prefix_reuse_ALIAS.json.

    .venv/bin/python bench/prefix_reuse.py [--calls 8] [--max-tokens 64] [--mb 256] [--model ALIAS]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import datagen  # noqa: E402
import evaluate  # noqa: E402
import fetch  # noqa: E402
import kit  # noqa: E402
from backends import llm  # noqa: E402
from backends import prefixes  # noqa: E402
import reproduce  # noqa: E402

OUT = ROOT / "results" / "bench" / "prefix_reuse.json"
MEASURED = ("mldt-smollm2-135m-n3", "mldt-goal-smollm2-135m-n3")


class _Calls(llm.Backend):
    """Answers from another backend and lists the calls (prompt, max_tokens, stop, grammar, until)."""

    def __init__(self, inner: llm.Backend):
        self.inner, self._identity, self.calls = inner, inner.identity(), []

    def complete(self, prompt, max_tokens, stop=(), grammar=None, until=None):
        self.calls.append((prompt, max_tokens, tuple(stop), grammar, until))
        return llm.ask(self.inner, prompt, max_tokens, stop, grammar, until)


def n3_runs() -> dict:
    """{(run name, dataset): the run's calls in a live run's order} for every shipped N=3 run."""
    runs = {}
    order = {name: i for i, name in enumerate(evaluate.DATASETS)}
    shipped = [run for run in reproduce.shipped_runs() if run[0].endswith("-n3")]
    for name, dataset, manifest, path in sorted(shipped, key=lambda run: (run[0], order[run[1]])):
        replay = reproduce.replay_backend(path, manifest["backend"])
        planner, calls = reproduce.manifest_planner(manifest), _Calls(replay)
        tasks = list(datagen.load_tasks(dataset))[:manifest["settings"].get("limit")]
        for task in sorted(tasks, key=evaluate.prompt_order(tasks, planner, replay)):
            planner.plan(task, calls)
        runs[(name, dataset)] = calls.calls
    return runs


def answer(backend: llm.LlamaBackend, runs: dict, cap: int, evals: list) -> dict:
    """Every call of `runs` answered by `backend`, from an empty context at each method's start."""
    out, prefilled, methods = [], [], set()
    cpu, wall = time.process_time(), time.perf_counter()
    for (name, _), calls in runs.items():
        if name not in methods:
            methods.add(name)
            backend.llama.reset()
            if backend._prefix is not None:
                backend._prefix.saved.clear()
        for prompt, max_tokens, stop, grammar, until in calls:
            start = len(evals)
            out.append(llm.ask(backend, prompt, min(max_tokens, cap), stop, grammar, until))
            prefilled.append(evals[start])
    return {"completions": out, "prefilled": prefilled, "cpu_s": time.process_time() - cpu,
            "wall_s": time.perf_counter() - wall}


def simulate(prompts: list[np.ndarray], capacity: float, per_token: float) -> int:
    """Prompt tokens prefilled over `prompts`, one method's calls in order, under PrefixCache's rule
    with states of the prompt tokens alone, `per_token` bytes each (capacity 0: off)."""
    live, saved, prefilled = np.zeros(0, dtype=np.intc), [], 0
    for prompt in prompts:
        shared = prefixes.shared_prefix(live, prompt)
        best = max([prefixes.shared_prefix(held, prompt) for held in saved], default=0)
        if best >= shared + prefixes.MIN_GAIN:
            shared = best
        prefilled += len(prompt) - min(shared, len(prompt) - 1)
        saved = [held for held in saved if prefixes.shared_prefix(held, prompt) < len(held)] + [prompt]
        while sum(len(held) for held in saved) * per_token > capacity:
            saved.pop(0)
        live = prompt
    return prefilled


def simulated_rows(runs: dict, tokenize, capacity: float, per_token: float) -> dict:
    """{method: {prompt_tokens, prefilled_off, prefilled_on}} over `runs` (sets of a method in turn)."""
    rows: dict = {}
    for name in dict.fromkeys(name for name, _ in runs):
        prompts = [np.asarray(tokenize(call[0]), dtype=np.intc)
                   for (run, _), calls in runs.items() if run == name for call in calls]
        off, on = simulate(prompts, 0, per_token), simulate(prompts, capacity, per_token)
        rows[name] = {"calls": len(prompts), "prompt_tokens": int(sum(map(len, prompts))),
                      "prefilled_off": off, "prefilled_on": on, "saved": round(1 - on / off, 3)}
    return rows


def fields(completion: llm.Completion) -> tuple:
    return completion.text, completion.tokens_in, completion.tokens_out, completion.finish_reason, completion.key


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=8, help="first calls of each measured run")
    parser.add_argument("--max-tokens", type=int, default=64, help="cap on every call's max_tokens")
    parser.add_argument("--mb", type=int, default=256, help="prefix_cache of the measured backend (MB)")
    parser.add_argument("--model", default=fetch.DEFAULT_MODEL, choices=sorted(fetch.MODELS))
    parser.add_argument("--out", type=Path, default=None, help=f"default {OUT.name} (prefix_reuse_ALIAS.json)")
    args = parser.parse_args(argv)
    out = args.out or (OUT if args.model == fetch.DEFAULT_MODEL else OUT.with_name(f"prefix_reuse_{args.model}.json"))
    if args.calls < 1 or args.max_tokens < 1 or args.mb < 1:
        print("error: --calls, --max-tokens and --mb must be >= 1", file=sys.stderr)
        return 2
    if fetch.verify(fetch.MODELS[args.model]) is not None:
        print(f"error: the model {args.model} is missing: run {fetch.fetch_command(args.model)}", file=sys.stderr)
        return 2
    runs = n3_runs()
    measured = {run: calls[:args.calls] for run, calls in runs.items() if run[0] in MEASURED}
    off = llm.LlamaBackend(args.model, threads=1, prefix_cache=0)
    on = llm.LlamaBackend(args.model, threads=1, prefix_cache=args.mb)
    llama, evals = off.llama, []                      # one Llama: both backends use the same context
    plain_eval = llama.eval
    llama.eval = lambda tokens: (evals.append(len(tokens)), plain_eval(tokens))[1]
    got = {"off": answer(off, measured, args.max_tokens, evals)}
    got["on"] = answer(on, measured, args.max_tokens, evals)
    sizes = [(len(held), len(data)) for held, data in on._prefix.saved.values()]
    per_token = sum(size for _, size in sizes) / max(1, sum(n for n, _ in sizes))
    identical = sum(fields(a) == fields(b) for a, b in zip(got["off"]["completions"], got["on"]["completions"]))
    calls = len(got["off"]["completions"])
    tokenize = off.tokenize
    measured_sim = simulated_rows(measured, tokenize, args.mb * 2**20, per_token)
    results = {
        "model": args.model, "calls": calls, "runs": [f"{name}/{dataset}" for name, dataset in measured], "max_tokens": args.max_tokens,
        "prefix_cache_mb": args.mb, "threads": 1, "identical": identical,
        "identical_line": f"{identical} of {calls} completions with prefix_cache={args.mb} identical to prefix_cache=0",
        "prompt_tokens": sum(c.tokens_in for c in got["off"]["completions"]),
        "generated_tokens": sum(c.tokens_out for c in got["off"]["completions"]),
        "restores": on._prefix.restores, "restored_tokens": on._prefix.restored_tokens,
        "state_bytes_per_token": round(per_token),
        "simulated_measured_calls": {"prefilled_off": sum(r["prefilled_off"] for r in measured_sim.values()),
                                     "prefilled_on": sum(r["prefilled_on"] for r in measured_sim.values())},
    }
    for mode in ("off", "on"):
        results[mode] = {"prefilled_tokens": sum(got[mode]["prefilled"]), "cpu_s": round(got[mode]["cpu_s"], 1),
                         "wall_s": round(got[mode]["wall_s"], 1),
                         "cpu_s_per_call": round(got[mode]["cpu_s"] / calls, 2)}
    results["prefill_saved"] = round(1 - results["on"]["prefilled_tokens"] / results["off"]["prefilled_tokens"], 3)
    results["cpu_ratio_off_over_on"] = round(got["off"]["cpu_s"] / got["on"]["cpu_s"], 2)
    results["wall_ratio_off_over_on"] = round(got["off"]["wall_s"] / got["on"]["wall_s"], 2)
    results["rows_simulated"] = simulated_rows(runs, tokenize, args.mb * 2**20, per_token)
    kit.write_atomic(out, json.dumps(results, indent=2, sort_keys=True) + "\n")
    print(json.dumps(results, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
