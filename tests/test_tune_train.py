"""tune.py with the training stack: answer-only loss, training, resume, export to llama.cpp, verification.

Needs the [train] extra (torch, transformers, peft, gguf, safetensors) and the default model; skips
cleanly without them. One base model is loaded for the module (about 10-30 s) and every run is a
tiny LoRA for a few steps on a corpus of three small tasks, so the module takes about a minute.
"""
from __future__ import annotations

import copy
import dataclasses
import importlib.util
import json

import pytest

# Looked up, not imported: importing torch, transformers and peft takes seconds, which every test run
# (and every xdist worker) would pay at collection even where all it runs here is the torch-free test.
_MISSING = [name for name in ("torch", "transformers", "peft", "gguf") if importlib.util.find_spec(name) is None]
if _MISSING:
    pytest.skip(f"needs the [train] extra ({', '.join(_MISSING)} not installed)", allow_module_level=True)

from tuning import checkpoints  # noqa: E402
import fetch  # noqa: E402
from tuning import corpus as corpus_module  # noqa: E402  (`corpus` is the fixture below)
from tuning import tune  # noqa: E402

if not fetch.MODELS[fetch.DEFAULT_MODEL].path.exists():
    pytest.skip("the default model is not fetched (make model)", allow_module_level=True)

TINY = tune.TrainConfig(rank=4, alpha=8.0, dropout=0.05, lr=3e-3, epochs=4.0, batch_size=2,
                        grad_accum=1, checkpoint_every=2, precision="fp32", dev_tasks=None)


@pytest.fixture(scope="module")
def base():
    return tune.load_base()


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """The oracle MLDT corpus (task and action levels) of three tiny kitchen tasks, 2 train and 1
    dev, alike enough (milks from the fridge to the table) that a few steps learn them well."""
    from conftest import tiny_task

    out = tmp_path_factory.mktemp("corpus") / "mldt"
    manifest = corpus_module.build_corpus("mldt", tasks=[tiny_task(i) for i in (0, 2, 4)], out_dir=out,
                                 dev_fraction=0.34, log=lambda _: None)
    assert manifest["tasks_dev"] == 1
    return out


def fresh_copy(base):
    model, tokenizer = base
    return copy.deepcopy(model), tokenizer


def test_loss_is_on_the_answer_and_eos_only(base):
    _, tokenizer = base
    example = {"instruction": "# task: grab milk(id:300) in fridge(id:149)\ndef task():\n", "input": "",
               "output": "walk('fridge(id:149)')\nopen('fridge(id:149)')"}
    ids, labels = tune.encode_example(tokenizer, example, max_len=512)
    prompt = tokenizer(example["instruction"])["input_ids"]
    assert ids[:len(prompt)] == prompt and labels[:len(prompt)] == [-100] * len(prompt)
    assert labels[len(prompt):] == ids[len(prompt):]
    assert labels[-1] == tokenizer.eos_token_id
    assert tokenizer.decode(ids[len(prompt):-1]) == example["output"]
    assert tune.encode_example(tokenizer, example, max_len=len(ids) - 1) is None


def test_batches_are_seeded_cover_every_example_once_and_group_lengths():
    lengths = [(i * 37) % 200 + 10 for i in range(300)]
    config = tune.TrainConfig(batch_size=4)
    batches = tune.epoch_batches(lengths, config, epoch=0)
    assert sorted(i for batch in batches for i in batch) == list(range(300))
    assert tune.epoch_batches(lengths, config, epoch=0) == batches
    assert tune.epoch_batches(lengths, config, epoch=1) != batches
    padded = sum(len(b) * max(lengths[i] for i in b) for b in batches)
    shuffled = [list(range(300))[i:i + 4] for i in range(0, 300, 4)]
    assert padded < sum(len(b) * max(lengths[i] for i in b) for b in shuffled)


def action_examples(corpus):
    """The corpus's short action-level examples: quick to train on, and learned within a few steps."""
    return [e for e in tune.load_examples(corpus / "train.json") if "# task:" in e["instruction"]]


@pytest.fixture(scope="module")
def trained(base, corpus, tmp_path_factory):
    """A straight run of TINY over the action-level examples: (peft model, its work dir)."""
    work = tmp_path_factory.mktemp("straight")
    model = tune.apply_lora(fresh_copy(base)[0], TINY)
    result = tune.train(model, base[1], action_examples(corpus), [], TINY, work, threads=1,
                        log=lambda _: None)
    assert result.steps == result.total_steps >= 4 and result.resumed_from is None
    return model, work


def test_a_resumed_run_gives_the_same_weights_and_curve_as_one_that_never_stopped(base, corpus, tmp_path):
    examples = action_examples(corpus)[:4]
    config = tune.TrainConfig(**{**TINY.__dict__, "epochs": 2.0, "checkpoint_every": 1})
    straight_model = tune.apply_lora(fresh_copy(base)[0], config)
    straight = tune.train(straight_model, base[1], examples, [], config, tmp_path / "a", threads=1,
                          log=lambda _: None)
    assert straight.steps == 4
    first = tune.train(tune.apply_lora(fresh_copy(base)[0], config), base[1], examples, [], config,
                       tmp_path / "b", max_steps=3, threads=1, log=lambda _: None)
    assert first.steps == 3 and first.resumed_from is None
    # as a new process would: a new model, the weights, optimizer and RNG from the checkpoint
    resumed_model = tune.apply_lora(fresh_copy(base)[0], config)
    second = tune.train(resumed_model, base[1], examples, [], config, tmp_path / "b", threads=1,
                        log=lambda _: None)
    assert second.resumed_from == 3 and second.steps == 4

    import torch
    a, b = tune.lora_state(straight_model), tune.lora_state(resumed_model)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    curve = lambda work: [(e["step"], e["lr"], e["loss"], e["tokens"])
                          for e in checkpoints.read_loss_log(work / "loss.jsonl")]
    assert curve(tmp_path / "a") == curve(tmp_path / "b") and len(curve(tmp_path / "b")) == 4
    assert len(list((tmp_path / "b" / "checkpoints").iterdir())) == config.keep_checkpoints


def test_capping_the_forward_passes_keeps_the_objective(base, corpus, tmp_path):
    """Without dropout, a run whose micro-batches are split into one-row passes has the same loss
    curve, up to float rounding, and ends with nearly the same weights as one that is not split."""
    examples = action_examples(corpus)[:4]
    config = tune.TrainConfig(**{**TINY.__dict__, "dropout": 0.0, "epochs": 2.0})
    runs = {}
    for cap in (None, 1):
        model = tune.apply_lora(fresh_copy(base)[0], dataclasses.replace(config, pass_tokens=cap))
        tune.train(model, base[1], examples, [], dataclasses.replace(config, pass_tokens=cap),
                   tmp_path / str(cap), threads=1, log=lambda _: None)
        runs[cap] = (tune.lora_state(model), checkpoints.read_loss_log(tmp_path / str(cap) / "loss.jsonl"))
    import torch
    (whole, whole_curve), (split, split_curve) = runs[None], runs[1]
    # Adam magnifies rounding in near-zero gradients (measured: 2e-4 at most, on weights up to 0.05)
    assert all(torch.allclose(whole[k], split[k], rtol=0, atol=1e-3) for k in whole)
    assert [e["tokens"] for e in whole_curve] == [e["tokens"] for e in split_curve]
    assert [e["loss"] for e in whole_curve] == pytest.approx([e["loss"] for e in split_curve], rel=1e-5)


def test_resuming_with_other_settings_is_refused_by_name(base, corpus, trained):
    model, work = trained
    other = tune.TrainConfig(**{**TINY.__dict__, "lr": 1e-3})
    with pytest.raises(tune.TuneError, match="config.lr"):
        tune.train(model, base[1], action_examples(corpus), [], other, work, threads=1,
                   log=lambda _: None)


def test_the_exported_adapter_answers_in_llama_cpp_as_the_torch_model_does(base, corpus, trained, tmp_path):
    import backends

    model, _ = trained
    adapter = tune.export_adapter(model, tmp_path / "tiny.gguf", TINY)
    examples = action_examples(corpus)[:3]
    result = tune.verify_adapter(model, base[1], adapter, examples, max_tokens=48)
    # learned examples have confident answers, which the quantized base must not change
    assert result["identical"] == result["examples"] == 3, result["differences"]
    assert result["backend"]["adapter_sha256"] == tune.sha256_file(adapter)
    plain = backends.open_backend("smollm2-135m")
    assert all(plain.complete(e["instruction"], max_tokens=48).text.strip() != e["output"]
               for e in examples)                       # without the adapter the model does not know


def test_tune_method_writes_the_adapter_and_a_manifest_saying_where_it_came_from(base, corpus, tmp_path):
    from tuning import lora_gguf
    config = tune.TrainConfig(**{**TINY.__dict__, "epochs": 0.5})
    manifest = tune.tune_method("mldt", config, corpus_dir=corpus, work_dir=tmp_path / "work",
                                out_dir=tmp_path, threads=1, verify_examples=1, verify_tokens=16,
                                base_model=fresh_copy(base), log=lambda _: None)
    adapter = tmp_path / "smollm2-135m-mldt.gguf"
    assert manifest["adapter"] == adapter.name
    assert manifest["adapter_sha256"] == tune.sha256_file(adapter)
    assert manifest["corpus_manifest_sha256"] == tune.sha256_file(corpus / "manifest.json")
    assert manifest["hyperparameters"]["rank"] == 4 and manifest["precision"] == "fp32"
    curve = [e for e in checkpoints.read_loss_log(tmp_path / "work" / "loss.jsonl") if "split" not in e]
    assert manifest["steps"] == len(curve) >= 1 and manifest["train_tokens"] == curve[-1]["tokens"]
    assert manifest["train_seconds"] > 0
    assert manifest["dev_loss"] > 0 and manifest["final_train_loss"] > 0
    verification = manifest["verification"]
    assert verification["examples"] == 1
    # one example, compared both ways: a difference is described where the two answers part
    assert len(verification["differences"]) == verification["differ"] == 1 - verification["identical"]
    assert all(0 <= d["first_difference"] <= min(len(d["torch"]), len(d["llama_cpp"]))
               and d["torch"][:d["first_difference"]] == d["llama_cpp"][:d["first_difference"]]
               for d in verification["differences"])
    assert verification["backend"]["adapter_sha256"] == manifest["adapter_sha256"]
    assert verification["base_identical"] in (0, 1)     # the control, without the adapter, was run
    assert json.loads((tmp_path / "smollm2-135m-mldt.json").read_text()) == manifest
    metadata, tensors = lora_gguf.read_adapter(adapter)
    assert metadata["adapter.lora.alpha"] == pytest.approx(8.0)
    assert metadata["mldt.corpus_sha256"] == manifest["corpus_manifest_sha256"]
    assert len(tensors) == 30 * 7 * 2
    assert tensors["blk.0.ffn_down.weight.lora_a"].shape == (4, 1536)
    assert tensors["blk.0.attn_k.weight.lora_b"].shape == (192, 4)
    text = json.dumps(manifest)
    assert "/work/" not in text and "/tmp" not in text and "/root/" not in text
