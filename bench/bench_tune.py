"""Training throughput of the LoRA recipe on the CPU, and the wall time of each adapter.

For each method's corpus, trains the default LoRA (tune.TrainConfig) for a fixed time slice on its
training examples and reports tokens per second (all tokens of the forward pass, prompt and
answer, no padding), per precision: float32 always, bfloat16 autocast where the CPU has bf16 units
(`--bf16` forces it elsewhere, where it is emulated and slow). From the measured rate and the corpus
(the examples of `max_tasks` tasks, times the epochs) it projects each adapter's training time, and
it adds the measured time of every shipped adapter (adapters/*.json) beside it.

    .venv/bin/python bench/bench_tune.py [--seconds 20] [--threads 2] [--methods mldt react]

Writes results/bench/tune.json. Nothing here is a test: the figures depend on the machine and its load.
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tuning import tune  # noqa: E402


def measure(base, examples: list[dict], config: tune.TrainConfig, precision: str, seconds: float,
            threads: int) -> dict:
    """Training micro-batches (forward, backward, an optimizer step every grad_accum) on `examples`
    until `seconds` have passed, after one warm-up micro-batch."""
    import torch

    torch.set_num_threads(threads)
    model, tokenizer = base
    peft_model = tune.apply_lora(copy.deepcopy(model), config)
    encoded = [item for item in (tune.encode_example(tokenizer, ex, config.max_len) for ex in examples)
               if item is not None]
    batches = tune.epoch_batches([len(ids) for ids, _ in encoded], config, epoch=0)
    params = [p for p in peft_model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=config.lr)
    pad = tokenizer.eos_token_id
    peft_model.train()
    micro = tokens = 0
    elapsed = 0.0
    optimizer.zero_grad(set_to_none=True)
    for index, batch in enumerate(batches):
        started = time.perf_counter()
        input_ids, labels, mask = tune._collate([encoded[i] for i in batch], pad)
        n = int((labels[:, 1:] != -100).sum())
        with tune._autocast(precision):
            loss = tune.answer_loss_sum(peft_model, input_ids, labels, mask)
        (loss / max(n, 1)).backward()
        if (index + 1) % config.grad_accum == 0:
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
        if index == 0:
            continue                     # warm-up: oneDNN and allocator set-up
        elapsed += time.perf_counter() - started
        micro += 1
        tokens += int(mask.sum())
        if elapsed >= seconds:
            break
    return {"precision": precision, "micro_batches": micro, "tokens": tokens,
            "seconds": round(elapsed, 2),
            "tokens_per_second": round(tokens / elapsed, 1) if elapsed else None}


def corpus_tokens(tokenizer, corpus_dir: Path, config: tune.TrainConfig) -> dict:
    manifest = json.loads((corpus_dir / "manifest.json").read_text())
    examples = tune.select_tasks(tune.load_examples(corpus_dir / "train.json"),
                                 manifest["task_examples"]["train"], config.max_tasks, config.seed)
    lengths = [len(item[0]) for item in (tune.encode_example(tokenizer, ex, config.max_len)
                                         for ex in examples) if item is not None]
    return {"examples": len(examples), "tokens_per_epoch": sum(lengths),
            "mean_length": round(sum(lengths) / max(1, len(lengths)), 1), "max_length": max(lengths)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="timed training per measurement")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--methods", nargs="+", default=list(tune.CORPUS_METHODS))
    parser.add_argument("--bf16", action="store_true", help="measure bf16 even without bf16 units")
    parser.add_argument("--out", default=str(ROOT / "results" / "bench" / "tune.json"))
    args = parser.parse_args(argv)
    try:
        tune.require_train_extra()
    except tune.TuneError as err:        # `make bench` goes on with the other benchmarks
        print(f"bench_tune: skipped: {err}", file=sys.stderr)
        return 0

    config = tune.TrainConfig()                 # the defaults; each method's own are in its entry
    base = tune.load_base()
    precisions = ["fp32"] + (["bf16"] if args.bf16 or tune.cpu_has_bf16() else [])
    results = {}
    for method in args.methods:
        corpus_dir = tune.CORPUS_DIR / method
        if not (corpus_dir / "manifest.json").exists():
            print(f"{method}: no corpus (mldt corpus --method {method}); skipped", file=sys.stderr)
            continue
        own = tune.config_for(method)           # the settings `mldt tune --method` trains with
        size = corpus_tokens(base[1], corpus_dir, own)
        examples = tune.load_examples(corpus_dir / "train.json")
        entry = {"corpus": size, "method_defaults": tune.METHOD_DEFAULTS.get(method, {}), "measured": []}
        for precision in precisions:
            rate = measure(base, examples, own, precision, args.seconds, args.threads)
            rate["projected_adapter_seconds"] = (
                round(own.epochs * size["tokens_per_epoch"] / rate["tokens_per_second"])
                if rate["tokens_per_second"] else None)
            entry["measured"].append(rate)
            print(f"{method} {precision}: {rate['tokens_per_second']} tok/s over {rate['micro_batches']} micro-batches; "
                  f"adapter ~{rate['projected_adapter_seconds']} s "
                  f"({own.epochs:g} epochs x {size['tokens_per_epoch']} tokens)", flush=True)
        shipped = tune.ADAPTERS_DIR / f"{tune.DEFAULT_BASE}-{method}.json"
        if shipped.exists():
            manifest = json.loads(shipped.read_text())
            entry["shipped"] = {k: manifest.get(k) for k in (
                "train_seconds", "tokens_per_second", "train_tokens", "steps", "precision", "threads")}
        results[method] = entry
        _write(args, config, results)          # after every method, so a cut-short run keeps its figures
    if not results:                            # no corpus: keep the figures already there
        print("bench_tune: no method measured (build the corpora with `mldt corpus --method all`); "
              f"{args.out} left as it was", file=sys.stderr)
        return 0
    path = _write(args, config, results)
    print(f"wrote {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}")
    return 0


def _write(args, config, results) -> Path:
    report = {
        "benchmark": "bench_tune",
        "config": {k: v for k, v in config.__dict__.items()},
        "threads": args.threads,
        "seconds_per_measurement": args.seconds,
        "cpu_bf16": tune.cpu_has_bf16(),
        "machine": {"processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                    "load_average_1min": round(os.getloadavg()[0], 2)},
        "versions": tune.versions(),
        "methods": results,
    }
    tune.write_atomic(Path(args.out), tune.dump_json(report))
    return Path(args.out)


if __name__ == "__main__":
    sys.exit(main())
