"""Peak memory of LoRA training, and how `--pass-tokens` lowers it.

For each method's corpus (the examples `mldt tune` trains on: `max_tasks` tasks), takes the worst
micro-batch, the `batch_size` longest examples that fit `max_len`, and trains on it alone for one
optimizer step of `tune.train` (forward, backward, update) in a fresh process per precision and cap on
the forward passes (`tune.forward_passes`): no cap, the default, then smaller ones; float32, and
bfloat16 autocast where the CPU has bf16 units (`mldt tune` picks it there). Each child reports
its peak resident memory (ru_maxrss), so the figure is what `mldt tune` needs at most on that
corpus, and the seconds the step took (comparable only within one run on a quiet machine).
The first row, without training, is the loaded model alone.

    .venv/bin/python bench/bench_tune_memory.py [--methods react mldt] [--caps 4096 2048 1024] [--out FILE]

Writes results/bench/tune_memory.json. Nothing here is a test: the figures depend on the machine.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tuning import tune  # noqa: E402


def worst_batch(tokenizer, method: str, config: tune.TrainConfig) -> list[dict]:
    """The `batch_size` longest training examples of the method's corpus that fit max_len."""
    corpus_dir = tune.CORPUS_DIR / method
    manifest = json.loads((corpus_dir / "manifest.json").read_text())
    examples = tune.select_tasks(tune.load_examples(corpus_dir / "train.json"),
                                 manifest["task_examples"]["train"], config.max_tasks, config.seed)
    lengths = {id(ex): len(item[0]) for ex in examples
               if (item := tune.encode_example(tokenizer, ex, config.max_len)) is not None}
    return sorted((ex for ex in examples if id(ex) in lengths), key=lambda ex: -lengths[id(ex)])[:config.batch_size]


def child(method: str, cap: int | None, train: bool, precision: str) -> dict:
    """One measurement, in its own process: the peak RSS of loading the base, and with `train` of
    one optimizer step of `tune.train` over the worst micro-batch alone."""
    config = tune.TrainConfig(pass_tokens=cap, precision=precision, grad_accum=1, epochs=1.0)
    model, tokenizer = tune.load_base()
    batch = worst_batch(tokenizer, method, config)
    lengths = [len(tune.encode_example(tokenizer, ex, config.max_len)[0]) for ex in batch]
    result = {"method": method, "pass_tokens": cap, "trained": train, "precision": precision,
              "rows": len(batch), "longest": max(lengths)}
    if train:
        with tempfile.TemporaryDirectory() as work:
            done = tune.train(tune.apply_lora(model, config), tokenizer, batch, [], config, Path(work),
                              threads=1, log=lambda _: None)
        passes = tune.forward_passes(list(range(len(batch))), sorted(lengths), cap)
        result.update(passes=len(passes), seconds=round(done.seconds, 1))
    result["peak_rss_mb"] = tune.peak_rss_mb()
    return result


def measure(method: str, cap: int | None, train: bool, precision: str) -> dict:
    command = [sys.executable, __file__, "--child", method, "none" if cap is None else str(cap),
               "train" if train else "load", precision]
    done = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
    if done.returncode != 0:     # e.g. killed for memory: say so and keep the other figures
        tail = done.stderr.strip().splitlines()[-1:] or [f"exit status {done.returncode}"]
        return {"method": method, "pass_tokens": cap, "trained": train, "precision": precision,
                "error": tail[0]}
    return json.loads(done.stdout.strip().splitlines()[-1])


def parse_cap(text: str) -> int | None:
    return None if text == "none" else int(text)


def main(argv=None) -> int:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "--child":
        method, cap, mode, precision = sys.argv[2:6]
        print(json.dumps(child(method, parse_cap(cap), mode == "train", precision)))
        return 0
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--methods", nargs="+", default=["react", "mldt"],
                        help="corpora to measure (react has the longest examples)")
    # no "none" by default: ReAct's worst micro-batch in one pass needs over 22 GB in float32
    parser.add_argument("--caps", nargs="+", default=["4096", "2048", "1024"])
    parser.add_argument("--precisions", nargs="+", choices=["fp32", "bf16"], default=None,
                        help="default: fp32, and bf16 where the CPU has bf16 units (as mldt tune picks)")
    parser.add_argument("--out", default=str(ROOT / "results" / "bench" / "tune_memory.json"))
    args = parser.parse_args(argv)
    try:
        tune.require_train_extra()
    except tune.TuneError as err:        # `make bench` goes on with the other benchmarks
        print(f"bench_tune_memory: skipped: {err}", file=sys.stderr)
        return 0

    precisions = args.precisions or ["fp32"] + (["bf16"] if tune.cpu_has_bf16() else [])
    rows = []
    for method in args.methods:
        if not (tune.CORPUS_DIR / method / "manifest.json").exists():
            print(f"{method}: no corpus (mldt corpus --method {method}); skipped", file=sys.stderr)
            continue
        runs = [(None, False, "fp32")] + [(parse_cap(c), True, p) for p in precisions for c in args.caps]
        for cap, train, precision in runs:
            row = measure(method, cap, train, precision)
            rows.append(row)
            print(json.dumps(row), flush=True)
    out = Path(args.out)
    if not rows:                               # no corpus: keep the figures already there
        print(f"bench_tune_memory: nothing measured; {out} left as it was", file=sys.stderr)
        return 0
    config = tune.TrainConfig()
    figures = {"benchmark": "bench_tune_memory", "threads": 1, "cpu_bf16": tune.cpu_has_bf16(),
               "config": {k: getattr(config, k) for k in ("batch_size", "max_len", "max_tasks", "precision")},
               "machine": {"processor": platform.processor() or platform.machine(), "cpus": os.cpu_count()},
               "versions": tune.versions(), "rows": rows}
    tune.write_atomic(out, tune.dump_json(figures))
    print(f"wrote {out.relative_to(ROOT) if out.is_relative_to(ROOT) else out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
