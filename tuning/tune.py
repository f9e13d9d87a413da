"""Instruction tuning for MLDT on a CPU: LoRA training, GGUF export, verification (`mldt tune`).

The corpora it trains on come from corpus.py (`mldt corpus`).

Training (`mldt tune`, the `[train]` extra: torch, transformers, peft, gguf, safetensors). LoRA on
the attention and MLP projections of a registered model (`--model`: SmolLM2-135M by default, or
Gemma 3 270M), which transformers loads by dequantizing its GGUF (no embedding or output layers, so
llama.cpp can load the adapter). The text is the
raw instruction (no chat template, as the paper), the target its answer plus EOS, and the loss is on
the target only. bfloat16 autocast where the CPU has bf16 units, else float32; a fixed seed; a
checkpoint every N steps, and a run started again resumes from the last one and gives the same
weights as one that never stopped; the loss curve is appended to `loss.jsonl` as it trains. The
work folder's files (identity, checkpoints, loss log) are read and written by checkpoints.py.

Export and verification. The adapter is written as a llama.cpp GGUF LoRA by the kit's exporter
(`lora_gguf.py`) and checked: greedy answers of the torch model and of llama.cpp with the adapter
on the quantized base are compared on dev examples, and the number that differ is reported (the
quantized base computes differently from the dequantized torch copy, so a few may).

Shipped adapters: `adapters/<model>-<method>.gguf` with `<model>-<method>.json` (corpus checksum,
hyperparameters, losses, time, verification; for Gemma also the licence and the notice its terms
require, which the GGUF carries too).
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import platform
import random
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from tuning import checkpoints
import fetch
import backends
from tuning import lora_gguf
from tuning.corpus import (CORPUS_DIR, CORPUS_METHODS, TuneError, _methods, corpus_checksum, dump_json,
                    example_text, load_examples, select_tasks, sha256_file)
from kit import ROOT, staged_dir, write_atomic
from tuning.lora_gguf import TARGET_MODULES

ADAPTERS_DIR = ROOT / "adapters"
WORK_DIR = ROOT / "results" / "tune"
BASE_CACHE = ROOT / "results" / "cache" / "hf-base"     # dequantized base models (see load_base)
ADAPTER_SCHEMA = 1
DEFAULT_BASE = "smollm2-135m"


# ----------------------------------------------------------------------------- training setup

@dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters. The paper (7-13B, 8 GPUs): r=64, alpha=128, dropout 0.05, lr 1e-4, 10 epochs,
    cosine, warmup 0.03, batch 32-128, max length 1200. Here (135M, 2 CPU cores) the defaults keep
    alpha/r = 2 but use r=8: a 135M model's projections are 576-1536 wide, so r=8 already adapts a
    few percent of each, and the f16 adapter stays at 4.6 MB. The corpora hold 1-2.5 M tokens per
    epoch, which float32 on 2 threads (53-83 tok/s, bench/bench_tune.py) cannot afford, so 300 of
    the 1,800 training tasks per method (the same number of tasks for every method, as the paper)
    and one epoch (two for Embodied and ReAct) instead of ten (0.2-0.6 M tokens per epoch, 40-120 min per
    adapter and epoch), with a higher lr (3e-4, common for LoRA on small models) and batch 16 for
    more optimizer steps (4 for the methods with about one example per task, METHOD_DEFAULTS). The
    answers are short and formulaic: training the MLDT adapter, the loss fell from 1.3 to 0.63 by
    step 12 of 180 (the loss curve `mldt tune` writes, results/tune/mldt/loss.jsonl). max_len 2048
    SmolLM2 tokens keeps the long ReAct histories whole instead of truncating them as 1200 would;
    pass_tokens 2048 runs a batch of long examples as several forward passes, which is faster and
    needs about a third of the memory (see forward_passes)."""
    rank: int = 8
    alpha: float = 16.0
    dropout: float = 0.05
    lr: float = 3e-4
    epochs: float = 1.0
    batch_size: int = 4              # examples per forward pass
    grad_accum: int = 4              # forward passes per optimizer step (effective batch 16)
    warmup_ratio: float = 0.03
    weight_decay: float = 0.0
    max_len: int = 2048              # prompt + answer + EOS; longer examples are left out, and counted
    seed: int = 0
    precision: str = "auto"          # auto (bf16 where the CPU has bf16 units), bf16, fp32
    max_tasks: int | None = 300      # a seeded sample of whole training tasks (None: all 1,800)
    dev_tasks: int | None = 50       # dev loss over a seeded sample of dev tasks (None: all)
    checkpoint_every: int = 5        # optimizer steps (an Embodied or ReAct epoch is 75 steps at batch 4)
    keep_checkpoints: int = 2
    pass_tokens: int | None = 2048   # rows x padded length per forward pass (None: the whole batch)

    def check(self) -> None:
        problems = []
        if self.rank < 1:
            problems.append(f"rank must be >= 1 (got {self.rank})")
        if self.alpha <= 0:
            problems.append(f"alpha must be > 0 (got {self.alpha})")
        if not 0 <= self.dropout < 1:
            problems.append(f"dropout must be in [0, 1) (got {self.dropout})")
        if self.lr <= 0 or self.epochs <= 0:
            problems.append("lr and epochs must be positive")
        if min(self.batch_size, self.grad_accum, self.checkpoint_every, self.keep_checkpoints) < 1:
            problems.append("batch_size, grad_accum, checkpoint_every and keep_checkpoints must be >= 1")
        if self.pass_tokens is not None and self.pass_tokens < 1:
            problems.append(f"pass_tokens must be >= 1 or unset (got {self.pass_tokens})")
        if self.max_len < 8:
            problems.append(f"max_len must be >= 8 (got {self.max_len})")
        if self.precision not in ("auto", "bf16", "fp32"):
            problems.append(f"precision must be auto, bf16 or fp32 (got {self.precision!r})")
        if problems:
            raise TuneError("bad training settings: " + "; ".join(problems))


# Embodied and ReAct have one example per task and MLDT-task about 1.3, so one epoch over 300 tasks
# at an effective batch of 16 gave them 19-24 optimizer steps against MLDT's 180: their first
# adapters still wrote one endless line or repeated a comment (docs/finetuning.md, "Optimizer
# steps"). An effective batch of 4 gives them 75-95 steps for the same tokens and time. Embodied
# still fell short at one epoch (SR 0 % on the test sets); two epochs (150 steps, dev loss 0.082 ->
# 0.040) gave it its first successes (docs/results.md, "More epochs: Embodied"), so it trains for
# two. So does ReAct: at one epoch its comments looped to the context limit on a third of the tasks;
# two epochs (dev loss 0.059 -> 0.020) made the loops rare and raised its SR from 2 to 9 of the 62
# test tasks both adapters ran (docs/results.md, "More epochs: ReAct").
METHOD_DEFAULTS: dict[str, dict] = {"embodied": {"grad_accum": 1, "epochs": 2.0},
                                    "react": {"grad_accum": 1, "epochs": 2.0},
                                    "mldt-task": {"grad_accum": 1}}


def config_for(method: str, **given) -> TrainConfig:
    """The training settings of `method`: TrainConfig's defaults, then the method's own
    (METHOD_DEFAULTS), then the `given` ones that are not None."""
    settings = {**METHOD_DEFAULTS.get(method, {}),
                **{name: value for name, value in given.items() if value is not None}}
    config = TrainConfig(**settings)
    config.check()
    return config


def peak_rss_mb() -> int | None:
    """This process's peak resident memory in MB (None where the platform cannot say)."""
    try:
        import resource
    except ImportError:                         # Windows
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(peak / (1024 * 1024 if sys.platform == "darwin" else 1024))   # bytes on macOS, KB on Linux


def require_train_extra() -> None:
    """Raise TuneError saying how to install the [train] extra where it is missing."""
    try:
        import peft  # noqa: F401
        import torch  # noqa: F401
        import transformers  # noqa: F401
    except ImportError as err:
        raise TuneError(f"training needs the [train] extra ({err.name} is missing): "
                        "pip install -e '.[train]' (a CPU-only torch: docs/finetuning.md)") from None


def cpu_has_bf16() -> bool:
    """True where the CPU has native bfloat16 units (AVX512-BF16 or AMX), which make bf16 autocast
    several times faster than float32; elsewhere bf16 is emulated and slower."""
    import torch

    cpu = getattr(torch, "cpu", None)
    checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(bool(getattr(cpu, name, lambda: False)()) for name in checks)


def resolve_precision(precision: str) -> str:
    return ("bf16" if cpu_has_bf16() else "fp32") if precision == "auto" else precision


def base_model_path(base: str = DEFAULT_BASE) -> Path:
    """A registry alias (`smollm2-135m`) or a path to a .gguf file."""

    if base in fetch.MODELS:
        path = fetch.MODELS[base].path
        if not path.exists():
            raise TuneError(f"{path} is missing; run {fetch.fetch_command(base)}")
        return path
    path = Path(base)
    if path.suffix != ".gguf" or not path.exists():
        raise TuneError(f"base model {base!r} is neither a known alias ({', '.join(fetch.MODELS)}) "
                        "nor an existing .gguf file")
    return path


def load_base(base: str = DEFAULT_BASE, cache: bool = True):
    """(model, tokenizer) from the GGUF file, dequantized to float32 by transformers.

    Reading a GGUF through transformers takes 15-60 s on two cores (most of it parsing the
    tokenizer), so the dequantized model and tokenizer are saved once under BASE_CACHE, keyed by the
    GGUF's sha256 and the transformers version, and read back from there in a few seconds."""
    require_train_extra()
    import torch
    import transformers
    from transformers import AutoModelForCausalLM, AutoTokenizer
    from transformers.utils import logging as hf_logging

    path = base_model_path(base)
    base_shape(path)                                   # refuse an unknown architecture before loading
    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()
    cached = BASE_CACHE / f"{_base_sha256(base, path)[:16]}-transformers-{transformers.__version__}"
    if cache and (cached / "complete").exists():
        tokenizer = AutoTokenizer.from_pretrained(str(cached))
        model = AutoModelForCausalLM.from_pretrained(str(cached), dtype=torch.float32)
    else:
        tokenizer = AutoTokenizer.from_pretrained(str(path.parent), gguf_file=path.name)
        model = AutoModelForCausalLM.from_pretrained(str(path.parent), gguf_file=path.name,
                                                     dtype=torch.float32)
        if hasattr(model.config, "quantization_config"):   # the weights are plain float32 now
            del model.config.quantization_config
        if cache:
            _save_base(model, tokenizer, cached)
    model.config.use_cache = False
    return model, tokenizer


def base_shape(path: Path) -> lora_gguf.BaseShape:
    """The exporter's view of the base GGUF (architecture, layers, heads); TuneError for an
    architecture it does not know (lora_gguf.ARCHITECTURES)."""
    try:
        return lora_gguf.BaseShape.from_gguf(path)
    except lora_gguf.ExportError as err:
        raise TuneError(f"{path.name}: {err}; the kit trains {', '.join(fetch.MODELS)}") from None


def licence_metadata(base: str) -> dict[str, str]:
    """GGUF metadata an adapter of `base` must carry: for a model under terms of its own (Gemma's),
    `general.license` as the base GGUF has it and the notice those terms require
    (fetch.ModelFile.notice); nothing for the others, so their adapters stay as they were."""
    entry = fetch.registered(base)
    if entry is None or not entry.notice:
        return {}
    licence = lora_gguf.read_scalars(base_model_path(base)).get("general.license", entry.licence)
    return {"general.license": str(licence), "mldt.notice": entry.notice}


def notice_fields(base: str) -> dict[str, str]:
    """Manifest fields of an adapter of a model under terms of its own: the licence and its notice."""
    entry = fetch.registered(base)
    return {"licence": entry.licence, "notice": entry.notice} if entry and entry.notice else {}


def _base_sha256(base: str, path: Path) -> str:

    return fetch.MODELS[base].sha256 if base in fetch.MODELS else sha256_file(path)


def _save_base(model, tokenizer, folder: Path) -> None:
    from safetensors.torch import save_file

    with staged_dir(folder, prefix=f".{folder.name}.") as tmp:
        # transformers refuses save_pretrained on a model read from GGUF; the weights are plain
        # float32, so write them and the config directly (the tied output layer is the embedding).
        state = model.state_dict()
        if model.config.tie_word_embeddings:
            state.pop("lm_head.weight", None)
        save_file({k: v.contiguous() for k, v in state.items()}, str(tmp / "model.safetensors"),
                  metadata={"format": "pt"})
        model.config.save_pretrained(str(tmp))
        tokenizer.save_pretrained(str(tmp))
        (tmp / "complete").write_text("")


def eos_ids(tokenizer) -> list[int]:
    """Token ids that end an answer: the tokenizer's EOS (what training appends) first."""
    ids = [tokenizer.eos_token_id]
    for token in ("<|endoftext|>", "<|im_end|>", "<end_of_turn>"):
        token_id = tokenizer.convert_tokens_to_ids(token)
        if isinstance(token_id, int) and tokenizer.convert_ids_to_tokens(token_id) == token:
            ids.append(token_id)   # llama.cpp ends generation at these too
    return sorted(set(ids), key=ids.index)


def encode_example(tokenizer, example: dict, max_len: int) -> tuple[list[int], list[int]] | None:
    """(input_ids, labels) with labels -100 on the prompt: loss on the answer and EOS only.

    Prompt and answer are tokenized separately, as at inference (llama.cpp tokenizes the prompt and
    the model generates the answer after it). Returns None when the whole does not fit `max_len`."""
    source, target = example_text(example)
    prompt = tokenizer(source, add_special_tokens=True)["input_ids"]
    answer = tokenizer(target, add_special_tokens=False)["input_ids"] + [tokenizer.eos_token_id]
    if len(prompt) + len(answer) > max_len:
        return None
    return prompt + answer, [-100] * len(prompt) + answer


def apply_lora(model, config: TrainConfig):
    """Wrap the base in a PEFT LoRA on q/k/v/o/gate/up/down, seeded; returns the PeftModel."""
    import torch
    from peft import LoraConfig, get_peft_model


    torch.manual_seed(config.seed)
    lora = LoraConfig(r=config.rank, lora_alpha=config.alpha, lora_dropout=config.dropout,
                      target_modules=list(TARGET_MODULES), bias="none", task_type="CAUSAL_LM")
    return get_peft_model(model, lora)


def lora_state(peft_model) -> dict:
    """The trainable LoRA tensors as {peft name: float32 CPU tensor}."""
    from peft import get_peft_model_state_dict

    state = get_peft_model_state_dict(peft_model, save_embedding_layers=False)
    return {name: tensor.detach().float().cpu().contiguous() for name, tensor in state.items()}


def load_lora_state(peft_model, state: dict) -> None:
    from peft import set_peft_model_state_dict

    result = set_peft_model_state_dict(peft_model, state)
    unexpected = getattr(result, "unexpected_keys", [])
    if unexpected:
        raise TuneError(f"checkpoint holds tensors the model lacks: {unexpected[:3]}")


# ----------------------------------------------------------------------------- training loop

BUCKET_BATCHES = 32   # micro-batches per length bucket


def epoch_batches(lengths: Sequence[int], config: TrainConfig, epoch: int) -> list[list[int]]:
    """Example indices per forward pass for one epoch, seeded by (seed, epoch).

    Shuffled, then sorted by length within buckets of BUCKET_BATCHES micro-batches so that a batch
    holds examples of similar length (padding would otherwise cost up to half the compute on the
    MLDT corpora, whose lengths run from 40 to 800 tokens), then the batches are shuffled again."""
    rng = random.Random(f"mldt-tune:{config.seed}:{epoch}")
    order = list(range(len(lengths)))
    rng.shuffle(order)
    bucket = config.batch_size * BUCKET_BATCHES
    batches = []
    for start in range(0, len(order), bucket):
        chunk = sorted(order[start:start + bucket], key=lambda i: (lengths[i], i))
        batches += [chunk[i:i + config.batch_size] for i in range(0, len(chunk), config.batch_size)]
    rng.shuffle(batches)
    return batches


def forward_passes(batch: list[int], lengths: Sequence[int], pass_tokens: int | None) -> list[list[int]]:
    """The forward passes of one micro-batch: the whole batch, or, where `pass_tokens` is set, runs of
    its rows whose padded size (rows x longest row) stays within it; a row longer than the cap goes
    alone. The loss is summed over the passes and divided by the step's answer tokens either way, so
    the objective and the batches are unchanged: only the dropout draws and float rounding differ.
    Activation memory grows faster than the padded size, and so does the time: on the four longest
    ReAct examples (4 x 1,707 tokens) one micro-batch took 19 GB and 112 s whole in bfloat16, and
    5.7 GB and 48 s in passes of 2,048 tokens (bench/bench_tune_memory.py)."""
    if pass_tokens is None:
        return [batch]
    passes, current = [], []
    for index in batch:
        width = max([lengths[i] for i in current] + [lengths[index]])
        if current and (len(current) + 1) * width > pass_tokens:
            passes.append(current)
            current = []
        current.append(index)
    passes.append(current)
    return passes


def _collate(encoded: list[tuple[list[int], list[int]]], pad_id: int):
    import torch

    width = max(len(ids) for ids, _ in encoded)
    input_ids = torch.full((len(encoded), width), pad_id, dtype=torch.long)
    labels = torch.full((len(encoded), width), -100, dtype=torch.long)
    mask = torch.zeros((len(encoded), width), dtype=torch.long)
    for row, (ids, labs) in enumerate(encoded):
        input_ids[row, :len(ids)] = torch.tensor(ids)
        labels[row, :len(labs)] = torch.tensor(labs)
        mask[row, :len(ids)] = 1
    return input_ids, labels, mask


def answer_loss_sum(peft_model, input_ids, labels, mask):
    """Summed cross-entropy over the answer tokens, computing the (49k-wide) output layer only where
    there is a label: the prompt positions cost the transformer but not the vocabulary projection."""
    import torch

    base = peft_model.get_base_model()
    hidden = base.model(input_ids=input_ids, attention_mask=mask).last_hidden_state
    targets = labels[:, 1:]
    keep = targets != -100
    logits = base.lm_head(hidden[:, :-1][keep])
    return torch.nn.functional.cross_entropy(logits.float(), targets[keep], reduction="sum")


def lr_at(step: int, total_steps: int, config: TrainConfig) -> float:
    """Linear warmup then cosine decay to zero, as a function of the optimizer step (0-based)."""
    warmup = math.ceil(config.warmup_ratio * total_steps)
    if step < warmup:
        return config.lr * (step + 1) / warmup
    progress = (step - warmup) / max(1, total_steps - warmup)
    return config.lr * 0.5 * (1.0 + math.cos(math.pi * progress))


@dataclass
class TrainResult:
    steps: int
    total_steps: int
    train_tokens: int
    seconds: float
    final_train_loss: float | None
    dev_loss: float | None
    resumed_from: int | None
    skipped_too_long: int
    examples: int
    precision: str
    threads: int
    log: Path


def evaluate_loss(peft_model, encoded: list, config: TrainConfig, pad_id: int,
                  precision: str) -> float | None:
    """Mean cross-entropy per answer token over `encoded`, without dropout or gradients."""
    import torch

    if not encoded:
        return None
    peft_model.eval()
    total, count = 0.0, 0
    with torch.no_grad(), _autocast(precision):
        for i in range(0, len(encoded), config.batch_size):
            input_ids, labels, mask = _collate(encoded[i:i + config.batch_size], pad_id)
            total += float(answer_loss_sum(peft_model, input_ids, labels, mask))
            count += int((labels[:, 1:] != -100).sum())
    peft_model.train()
    return total / count


def _autocast(precision: str):

    import torch

    if precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def train(peft_model, tokenizer, train_examples: list[dict], dev_examples: list[dict],
          config: TrainConfig, work_dir: Path, max_steps: int | None = None, threads: int = 2,
          log: Callable[[str], None] = print) -> TrainResult:
    """Train the LoRA in `peft_model` (from `apply_lora`) on `train_examples` and return the result.

    `work_dir` holds `config.json`, `loss.jsonl` and `checkpoints/step-NNNNNN/`. A work dir with
    checkpoints is resumed from the last one (and must have been made with the same settings and
    data); `max_steps` stops early (the schedule still spans all epochs), e.g. to split a long run
    over sessions."""
    import torch

    config.check()
    torch.set_num_threads(max(1, threads))
    precision = resolve_precision(config.precision)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    encoded = [encode_example(tokenizer, ex, config.max_len) for ex in train_examples]
    skipped = sum(item is None for item in encoded)
    encoded = [item for item in encoded if item is not None]
    dev_encoded = [item for item in (encode_example(tokenizer, ex, config.max_len)
                                     for ex in dev_examples) if item is not None]
    if not encoded:
        raise TuneError(f"no training example fits max_len={config.max_len} tokens")
    batches_per_epoch = math.ceil(len(encoded) / config.batch_size)
    steps_per_epoch = math.ceil(batches_per_epoch / config.grad_accum)
    total_steps = max(1, math.ceil(config.epochs * steps_per_epoch))
    pad_id = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id

    run_identity = {"config": dataclasses.asdict(config), "examples": len(encoded),
                    "data_sha256": _encoded_digest(encoded), "total_steps": total_steps}
    checkpoints.check_or_write_identity(work_dir, run_identity)
    params = [p for p in peft_model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    step, tokens_done, seconds_before, resumed_from = 0, 0, 0.0, None
    saved = checkpoints.latest_checkpoint(work_dir)
    if saved is not None:
        load_lora_state(peft_model, saved.lora)
        optimizer.load_state_dict(saved.optimizer)
        torch.set_rng_state(saved.rng)
        step, tokens_done, seconds_before = saved.step, saved.tokens, saved.seconds
        resumed_from = step
        del saved                         # its LoRA tensors are a copy of the model's
        log(f"resuming from step {step} of {total_steps}")
    checkpoints.truncate_log(work_dir / "loss.jsonl", step)
    last = total_steps if max_steps is None else min(total_steps, step + max_steps)

    lengths = [len(ids) for ids, _ in encoded]
    batches_of_epoch: dict[int, list[list[int]]] = {}
    peft_model.train()
    started = time.monotonic()
    with open(work_dir / "loss.jsonl", "a", encoding="utf-8") as loss_log:
        while step < last:
            epoch, index = divmod(step, steps_per_epoch)
            if epoch not in batches_of_epoch:
                batches_of_epoch = {epoch: epoch_batches(lengths, config, epoch)}
            batches = batches_of_epoch[epoch]
            group = batches[index * config.grad_accum:(index + 1) * config.grad_accum]
            micro = [_collate([encoded[i] for i in part], pad_id) for batch in group
                     for part in forward_passes(batch, lengths, config.pass_tokens)]
            n_targets = sum(int((labels[:, 1:] != -100).sum()) for _, labels, _ in micro)
            lr = lr_at(step, total_steps, config)
            for group_ in optimizer.param_groups:
                group_["lr"] = lr
            optimizer.zero_grad(set_to_none=True)
            loss_total = 0.0
            for input_ids, labels, mask in micro:
                with _autocast(precision):
                    loss = answer_loss_sum(peft_model, input_ids, labels, mask)
                (loss / n_targets).backward()
                loss_total += loss.item()
                tokens_done += int(mask.sum())
            optimizer.step()
            step += 1
            elapsed = seconds_before + time.monotonic() - started
            loss_log.write(json.dumps({"step": step, "epoch": round(step / steps_per_epoch, 4),
                                       "lr": lr, "loss": loss_total / n_targets,
                                       "tokens": tokens_done, "seconds": round(elapsed, 2)}) + "\n")
            loss_log.flush()
            if step % config.checkpoint_every == 0 or step == last:
                checkpoint = checkpoints.Checkpoint(step, tokens_done, elapsed, lora_state(peft_model),
                                                    optimizer.state_dict(), torch.get_rng_state())
                checkpoints.save_checkpoint(work_dir, checkpoint, config.keep_checkpoints)
            if step % max(1, steps_per_epoch // 4) == 0 or step == last:
                log(f"step {step}/{total_steps} loss {loss_total / n_targets:.4f} "
                    f"lr {lr:.2e} {tokens_done / max(elapsed, 1e-9):.0f} tok/s")
        dev_loss = None
        if step == total_steps:
            dev_loss = evaluate_loss(peft_model, dev_encoded, config, pad_id, precision)
            if dev_loss is not None:
                loss_log.write(json.dumps({"step": step, "split": "dev", "loss": dev_loss}) + "\n")
    elapsed = seconds_before + time.monotonic() - started
    return TrainResult(step, total_steps, tokens_done, elapsed,
                       checkpoints.final_train_loss(work_dir / "loss.jsonl", steps_per_epoch), dev_loss,
                       resumed_from, skipped, len(encoded), precision, threads,
                       work_dir / "loss.jsonl")


def _encoded_digest(encoded: list) -> str:
    digest = hashlib.sha256()
    for ids, labels in encoded:
        digest.update(json.dumps([ids, labels]).encode())
    return digest.hexdigest()


# ----------------------------------------------------------------------------- export & verify

def export_adapter(peft_model, path: Path, config: TrainConfig,
                   metadata: dict[str, str] | None = None, base: str = DEFAULT_BASE) -> Path:
    """The trained LoRA of `peft_model` as a llama.cpp GGUF adapter (f16), through lora_gguf, for
    the architecture and shape of the base GGUF, with the licence metadata it must carry."""

    state = {name: tensor.numpy() for name, tensor in lora_state(peft_model).items()}
    shape = base_shape(base_model_path(base))
    config_shape = lora_gguf.BaseShape.from_config(peft_model.get_base_model().config)
    if config_shape != shape:
        raise TuneError(f"the torch model ({config_shape}) is not the base {base} ({shape})")
    return lora_gguf.write_adapter(path, state, alpha=config.alpha, shape=shape, name=Path(path).stem,
                                   metadata={**licence_metadata(base), **(metadata or {})})


def torch_greedy(peft_model, tokenizer, prompt: str, max_tokens: int) -> str:
    """Greedy answer of the torch model in float32, up to an end-of-answer token or `max_tokens`."""
    import torch

    stops = eos_ids(tokenizer)
    ids = tokenizer(prompt, add_special_tokens=True, return_tensors="pt")["input_ids"]
    peft_model.eval()
    with torch.no_grad():
        out = peft_model.generate(input_ids=ids, attention_mask=torch.ones_like(ids),
                                  max_new_tokens=max_tokens, do_sample=False, eos_token_id=stops,
                                  pad_token_id=stops[0], top_p=None, top_k=None, temperature=None)
    peft_model.train()
    answer = out[0, ids.shape[1]:].tolist()
    while answer and answer[-1] in stops:
        answer.pop()
    return tokenizer.decode(answer, skip_special_tokens=False)


def verify_adapter(peft_model, tokenizer, adapter_path: Path, examples: Sequence[dict],
                   base: str = DEFAULT_BASE, max_tokens: int = 96, adapter_scale: float = 1.0,
                   control: bool = True) -> dict:
    """Greedy answers of the torch model vs llama.cpp with the GGUF adapter on the quantized base.

    Returns counts (`examples`, `identical`, `differ`, and how many of each side reproduce the
    reference answer) and, per differing example, both answers and where they part. Exact string
    comparison: nothing is normalised away. With `control`, the same comparison without the adapter
    (`base_identical`): llama.cpp multiplies Q4_1 weights with 8-bit-quantized activations, so the
    quantized base and its float32 torch copy disagree on some answers already, adapter or not."""

    tuned = backends.open_backend(base, adapter=str(adapter_path), adapter_scale=adapter_scale)
    plain = backends.open_backend(base) if control else None
    details, identical, base_identical, torch_exact, llama_exact = [], 0, 0, 0, 0
    for index, example in enumerate(examples):
        source, target = example_text(example)
        ours = torch_greedy(peft_model, tokenizer, source, max_tokens)
        theirs = tuned.complete(source, max_tokens=max_tokens).text
        torch_exact += ours.strip() == target.strip()
        llama_exact += theirs.strip() == target.strip()
        if control:
            with peft_model.disable_adapter():
                base_ours = torch_greedy(peft_model, tokenizer, source, max_tokens)
            base_identical += base_ours == plain.complete(source, max_tokens=max_tokens).text
        if ours == theirs:
            identical += 1
            continue
        split = next((i for i, (a, b) in enumerate(zip(ours, theirs)) if a != b),
                     min(len(ours), len(theirs)))
        details.append({"index": index, "torch": ours, "llama_cpp": theirs, "first_difference": split})
    return {"examples": len(examples), "identical": identical, "differ": len(examples) - identical,
            "base_identical": base_identical if control else None,
            "torch_matches_reference": torch_exact, "llama_cpp_matches_reference": llama_exact,
            "max_tokens": max_tokens, "backend": tuned.identity(), "differences": details}


# ----------------------------------------------------------------------------- the whole job

def adapter_stem(base: str, method: str) -> str:
    """`<model>-<method>`: the name of the adapter and its manifest (`gemma3-270m-mldt`)."""
    return f"{base if base in fetch.MODELS else Path(base).stem}-{method}"


def work_name(base: str, method: str) -> str:
    """The work folder of a run under the work root: the method's name for the default model (as
    before there was a second model), `<model>-<method>` for the others, so that two models' runs
    never share checkpoints."""
    return method if base == DEFAULT_BASE else adapter_stem(base, method)


def versions() -> dict[str, str]:
    from importlib import metadata

    found = {"python": platform.python_version()}
    for name in ("torch", "transformers", "peft", "gguf", "safetensors", "llama_cpp_python"):
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "missing"
    return found


def tune_method(method: str, config: TrainConfig, corpus_dir: Path | None = None,
                work_dir: Path | None = None, out_dir: Path | None = None,
                base: str = DEFAULT_BASE, fresh: bool = False, max_steps: int | None = None,
                threads: int = 2, verify_examples: int = 8, verify_tokens: int = 96,
                base_model=None,
                log: Callable[[str], None] = print) -> dict | None:
    """Train (or resume) the adapter of one method, export it, verify it and write its manifest.

    `base_model` is an already loaded (model, tokenizer) of `base` to use instead of loading it
    (its model gets the LoRA layers). Returns the manifest, or None when `max_steps` stopped the
    run before its end (run it again to go on)."""

    corpus_dir = Path(corpus_dir or CORPUS_DIR / method)
    work_dir = Path(work_dir or WORK_DIR / work_name(base, method))
    out_dir = Path(out_dir or ADAPTERS_DIR)
    checksum = corpus_checksum(corpus_dir)
    groups = json.loads((corpus_dir / "manifest.json").read_text(encoding="utf-8"))["task_examples"]
    train_examples = select_tasks(load_examples(corpus_dir / "train.json"), groups["train"],
                                  config.max_tasks, config.seed)
    dev_examples = select_tasks(load_examples(corpus_dir / "dev.json"), groups["dev"],
                                config.dev_tasks, config.seed)
    if fresh and work_dir.exists():
        shutil.rmtree(work_dir)
    model, tokenizer = base_model or load_base(base)
    peft_model = apply_lora(model, config)
    result = train(peft_model, tokenizer, train_examples, dev_examples, config, work_dir,
                   max_steps=max_steps, threads=threads, log=log)
    if result.steps < result.total_steps:
        log(f"stopped at step {result.steps} of {result.total_steps}; run again to resume")
        return None
    stem = adapter_stem(base, method)
    adapter_path = out_dir / f"{stem}.gguf"
    export_adapter(peft_model, adapter_path, config,
                   metadata={"mldt.method": method, "mldt.corpus_sha256": checksum}, base=base)
    sample = dev_examples[:verify_examples] if verify_examples else []
    verification = verify_adapter(peft_model, tokenizer, adapter_path, sample, base,
                                  max_tokens=verify_tokens) if sample else None
    base_path = base_model_path(base)
    manifest = {
        "schema": ADAPTER_SCHEMA,
        "method": method,
        "adapter": adapter_path.name,
        "adapter_sha256": sha256_file(adapter_path),
        "adapter_bytes": adapter_path.stat().st_size,
        "base_model": base_path.name,
        "base_model_sha256": sha256_file(base_path),
        **notice_fields(base),
        "corpus": str(corpus_dir.relative_to(ROOT)) if corpus_dir.is_relative_to(ROOT) else corpus_dir.name,
        "corpus_manifest_sha256": checksum,
        "hyperparameters": dataclasses.asdict(config),
        "lora_targets": list(TARGET_MODULES),
        "precision": result.precision,
        "threads": result.threads,
        "train_examples": result.examples,
        "skipped_too_long": result.skipped_too_long,
        "steps": result.steps,
        "train_tokens": result.train_tokens,
        "train_seconds": round(result.seconds, 1),
        "tokens_per_second": round(result.train_tokens / max(result.seconds, 1e-9), 1),
        "final_train_loss": result.final_train_loss,
        "dev_loss": result.dev_loss,
        "verification": verification,
        "versions": versions(),
        "machine": {"processor": platform.processor() or platform.machine(),
                    "cpu_bf16": cpu_has_bf16()},
        "peak_rss_mb": peak_rss_mb(),          # the whole process: training, export and verification
    }
    write_atomic(out_dir / f"{stem}.json", dump_json(manifest))
    if verification:
        log(f"verify: {verification['identical']}/{verification['examples']} greedy answers identical "
            f"between torch and llama.cpp ({verification['differ']} differ)")
    return manifest


# ----------------------------------------------------------------------------- commands

def cmd_tune(args) -> int:
    given = {name: getattr(args, name) for name in CONFIG_OPTIONS}
    no_cap = given["pass_tokens"] == 0                  # 0 on the command line: no cap
    if no_cap:
        given["pass_tokens"] = None
    try:
        for method in _methods(args.method):
            config = config_for(method, **given)
            if no_cap:
                config = dataclasses.replace(config, pass_tokens=None)
            manifest = tune_method(
                method, config, corpus_dir=Path(args.corpus) / method if args.corpus else None,
                work_dir=Path(args.work) / work_name(args.base, method) if args.work else None,
                out_dir=Path(args.out) if args.out else None, base=args.base, fresh=args.fresh,
                max_steps=args.max_steps, threads=args.threads, verify_examples=args.verify)
            if manifest:
                print(f"adapter {manifest['adapter']}: train loss {manifest['final_train_loss']:.4f}, "
                      f"dev loss {manifest['dev_loss'] if manifest['dev_loss'] is None else round(manifest['dev_loss'], 4)}, "
                      f"{manifest['train_seconds']} s")
    except TuneError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


CONFIG_OPTIONS = ("rank", "alpha", "lr", "epochs", "batch_size", "grad_accum", "max_len", "seed",
                  "max_tasks", "dev_tasks", "checkpoint_every", "pass_tokens", "precision")
HELP = {"pass_tokens": "cap on rows x padded tokens per forward pass (0: none); lower it to fit "
                       "less memory (docs/results.md gives measured peaks)"}


def register(subparsers) -> None:
    tune = subparsers.add_parser(
        "tune", help="LoRA-tune a model on a method's corpus and export a GGUF adapter",
        description="Needs the [train] extra. Resumes from the last checkpoint in the work folder.")
    defaults = TrainConfig()
    tune.add_argument("--method", required=True, choices=list(CORPUS_METHODS) + ["all"])
    tune.add_argument("--model", "--base", dest="base", metavar="MODEL", default=DEFAULT_BASE,
                      help=f"base model: an alias ({', '.join(fetch.MODELS)}) or a .gguf path "
                           f"(default {DEFAULT_BASE}); adapters are named <model>-<method>.gguf")
    tune.add_argument("--corpus", default=None, help="corpus root (default data/corpus)")
    tune.add_argument("--work", default=None, help="checkpoints and loss curves (default results/tune)")
    tune.add_argument("--out", default=None, help="adapter folder (default adapters)")
    tune.add_argument("--fresh", action="store_true", help="discard checkpoints and start over")
    tune.add_argument("--max-steps", type=int, default=None,
                      help="stop after this many more steps (resume later)")
    tune.add_argument("--threads", type=int, default=2)
    tune.add_argument("--verify", type=int, default=8, help="dev examples to compare (0: skip)")
    for name in CONFIG_OPTIONS:
        value = getattr(defaults, name)
        own = "".join(f"; {method} {settings[name]}"
                      for method, settings in sorted(METHOD_DEFAULTS.items()) if name in settings)
        help_text = " ".join(filter(None, [HELP.get(name), f"(default {value}{own})"]))
        if name == "precision":
            tune.add_argument("--precision", choices=["auto", "bf16", "fp32"], help=help_text)
        else:
            kind = float if isinstance(value, float) else int
            tune.add_argument("--" + name.replace("_", "-"), type=kind, default=None, help=help_text)
    tune.set_defaults(run=cmd_tune)
