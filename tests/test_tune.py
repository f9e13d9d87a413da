"""tune.py, checkpoints.py and lora_gguf.py without the training stack: corpus, splits, schedule, GGUF adapter files.

The GGUF tests need the `gguf` package (the [train] extra) and skip without it; the corpus tests
need the planners (mldt.py), the executor (sim.py) and the scripted backend (llm.py)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tuning import checkpoints
from tuning import corpus
from tuning import tune
from gguf_lora import small_state

ROOT = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------- rotary permutation

def test_rope_permutation_interleaves_each_heads_halves():
    from tuning import lora_gguf
    n_head, head_dim, rank = 3, 8, 2
    rows = np.arange(n_head * head_dim * rank, dtype=np.float32).reshape(n_head * head_dim, rank)
    out = lora_gguf.permute_rows_for_rope(rows, n_head)
    half = head_dim // 2
    for h in range(n_head):
        for j in range(half):
            # Hugging Face row j of a head's first half -> 2j, of its second half -> 2j + 1.
            assert np.array_equal(out[h * head_dim + 2 * j], rows[h * head_dim + j])
            assert np.array_equal(out[h * head_dim + 2 * j + 1], rows[h * head_dim + half + j])


def test_rope_permutation_is_undone_by_the_transformers_gguf_loader():
    pytest.importorskip("transformers")
    from tuning import lora_gguf
    from transformers.modeling_gguf_pytorch_utils import LlamaTensorProcessor

    rows = np.random.default_rng(0).standard_normal((192, 5)).astype(np.float32)
    processor = LlamaTensorProcessor(config={"num_attention_heads": 9, "num_key_value_heads": 3})
    back = processor._reverse_permute_weights(lora_gguf.permute_rows_for_rope(rows, 3), 9, 3)
    assert np.array_equal(back, rows)


def test_rope_permutation_rejects_rows_that_are_not_heads_of_pairs():
    from tuning import lora_gguf
    with pytest.raises(lora_gguf.ExportError, match="rotary pairs"):
        lora_gguf.permute_rows_for_rope(np.zeros((10, 2)), 3)


# ----------------------------------------------------------------------------- names

@pytest.mark.parametrize("peft_name, expected", [
    ("base_model.model.model.layers.3.self_attn.q_proj.lora_A.weight", ("blk.3.attn_q.weight", "a")),
    ("base_model.model.model.layers.0.self_attn.o_proj.lora_B.weight", ("blk.0.attn_output.weight", "b")),
    ("model.layers.29.mlp.down_proj.lora_A.default.weight", ("blk.29.ffn_down.weight", "a")),
    ("base_model.model.model.layers.7.mlp.gate_proj.lora_B.weight", ("blk.7.ffn_gate.weight", "b")),
])
def test_peft_names_map_to_llama_cpp_names(peft_name, expected):
    from tuning import lora_gguf
    assert lora_gguf.gguf_name(peft_name) == expected


@pytest.mark.parametrize("peft_name", [
    "base_model.model.model.embed_tokens.weight",
    "base_model.model.lm_head.weight",
    "base_model.model.model.layers.0.self_attn.rotary.lora_A.weight",
    "base_model.model.model.layers.0.input_layernorm.weight",
])
def test_tensors_llama_cpp_would_refuse_are_rejected_with_the_reason(peft_name):
    from tuning import lora_gguf
    with pytest.raises(lora_gguf.ExportError, match="modules_to_save"):
        lora_gguf.gguf_name(peft_name)


# ----------------------------------------------------------------------------- GGUF files

def test_adapter_file_has_the_metadata_names_and_shapes_llama_cpp_checks(tmp_path):
    from tuning import lora_gguf
    shape = lora_gguf.LlamaShape(n_layer=2, n_head=2, n_head_kv=1)
    state = small_state()
    path = lora_gguf.write_adapter(tmp_path / "a.gguf", state, alpha=4.0, shape=shape,
                                   metadata={"mldt.method": "mldt"})
    metadata, tensors = lora_gguf.read_adapter(path)
    assert metadata["general.architecture"] == "llama"
    assert metadata["general.type"] == "adapter"
    assert metadata["adapter.type"] == "lora"
    assert metadata["adapter.lora.alpha"] == pytest.approx(4.0)
    assert metadata["mldt.method"] == "mldt"
    assert len(tensors) == len(state)
    for layer in range(2):
        a = tensors[f"blk.{layer}.attn_q.weight.lora_a"]
        b = tensors[f"blk.{layer}.attn_q.weight.lora_b"]
        assert a.dtype == np.float16 and a.shape == (2, 16) and b.shape == (16, 2)
        prefix = f"base_model.model.model.layers.{layer}"
        assert np.array_equal(a, state[f"{prefix}.self_attn.q_proj.lora_A.weight"].astype(np.float16))
        # q and k rows follow llama.cpp's rotary layout; the others are copied as they are.
        assert np.array_equal(b, lora_gguf.permute_rows_for_rope(
            state[f"{prefix}.self_attn.q_proj.lora_B.weight"], 2).astype(np.float16))
        assert np.array_equal(tensors[f"blk.{layer}.attn_k.weight.lora_b"], lora_gguf.permute_rows_for_rope(
            state[f"{prefix}.self_attn.k_proj.lora_B.weight"], 1).astype(np.float16))
        assert np.array_equal(tensors[f"blk.{layer}.ffn_down.weight.lora_b"],
                              state[f"{prefix}.mlp.down_proj.lora_B.weight"].astype(np.float16))
        # the product the adapter adds is the same, up to the row order of q
        delta = b.astype(np.float32) @ a.astype(np.float32)
        torch_delta = state[f"{prefix}.self_attn.q_proj.lora_B.weight"] @ state[f"{prefix}.self_attn.q_proj.lora_A.weight"]
        assert np.allclose(delta, lora_gguf.permute_rows_for_rope(torch_delta, 2), atol=0.05)


def test_export_is_deterministic(tmp_path):
    from tuning import lora_gguf
    shape = lora_gguf.LlamaShape(2, 2, 1)
    first = lora_gguf.write_adapter(tmp_path / "1.gguf", small_state(), alpha=4, shape=shape)
    second = lora_gguf.write_adapter(tmp_path / "2.gguf", small_state(), alpha=4, shape=shape)
    assert first.read_bytes() == second.read_bytes()


def test_an_exported_adapter_is_shared_data_like_the_kits_other_files_not_private(tmp_path):
    from tuning import lora_gguf
    path = lora_gguf.write_adapter(tmp_path / "a.gguf", small_state(), alpha=4, shape=lora_gguf.LlamaShape(2, 2, 1))
    assert oct(path.stat().st_mode & 0o777) == "0o644"


@pytest.mark.parametrize("break_state, message", [
    (lambda s: s.pop("base_model.model.model.layers.1.mlp.up_proj.lora_B.weight"), "lacks its lora_B"),
    (lambda s: s.__setitem__("base_model.model.model.layers.0.mlp.up_proj.lora_A.weight",
                             np.zeros((3, 16), np.float32)), "expected A"),
    (lambda s: s.__setitem__("base_model.model.model.layers.0.mlp.up_proj.lora_A.weight",
                             np.full((2, 16), 1e6, np.float32)), "overflows float16"),
    (lambda s: s.__setitem__("base_model.model.lm_head.weight", np.zeros((4, 4))), "lm_head"),
    (lambda s: s.clear(), "no LoRA weights"),
])
def test_a_bad_state_is_refused_and_the_old_file_is_kept(tmp_path, break_state, message):
    from tuning import lora_gguf
    shape = lora_gguf.LlamaShape(2, 2, 1)
    path = lora_gguf.write_adapter(tmp_path / "a.gguf", small_state(), alpha=4, shape=shape)
    good = path.read_bytes()
    state = small_state(seed=1)
    break_state(state)
    with pytest.raises(lora_gguf.ExportError, match=message):
        lora_gguf.write_adapter(path, state, alpha=4, shape=shape)
    assert path.read_bytes() == good
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gguf"]


def test_a_layer_beyond_the_base_model_is_refused(tmp_path):
    from tuning import lora_gguf
    with pytest.raises(lora_gguf.ExportError, match="has 1"):
        lora_gguf.write_adapter(tmp_path / "a.gguf", small_state(n_layer=2), alpha=4,
                                shape=lora_gguf.LlamaShape(1, 2, 1))


# ----------------------------------------------------------------------------- splits, files, schedule

def test_split_is_seeded_disjoint_and_ten_percent():
    ids = [f"train-{i:04d}" for i in range(200)]
    train, dev = corpus.split_tasks(ids, 0.1, seed=0)
    assert len(dev) == 20 and len(train) == 180 and not train & dev and train | dev == set(ids)
    assert corpus.split_tasks(list(reversed(ids)), 0.1, seed=0) == (train, dev)
    assert corpus.split_tasks(ids, 0.1, seed=1)[1] != dev
    assert len(corpus.split_tasks(ids[:3], 0.1, seed=0)[1]) == 1
    with pytest.raises(tune.TuneError, match="dev-fraction"):
        corpus.split_tasks(ids, 1.0, seed=0)


@pytest.mark.parametrize("content, message", [
    ("{", "not valid JSON"),
    ('{"instruction": "x"}', "JSON list"),
    ('[{"instruction": "x", "output": "y"}]', "example 0"),
    ('[{"instruction": "x", "input": "", "output": 3}]', "example 0"),
])
def test_bad_corpus_files_are_refused_with_the_reason(tmp_path, content, message):
    path = tmp_path / "train.json"
    path.write_text(content)
    with pytest.raises(tune.TuneError, match=message):
        tune.load_examples(path)
    with pytest.raises(tune.TuneError, match="mldt corpus"):
        tune.load_examples(tmp_path / "missing.json")


def test_an_edited_corpus_no_longer_matches_its_manifest(tmp_path):
    examples = [{"instruction": "a\ndef task():\n", "input": "", "output": "[walk] <kitchen> (1)"}]
    (tmp_path / "train.json").write_text(json.dumps(examples))
    (tmp_path / "dev.json").write_text("[]")
    manifest = {"sha256": {name: tune.sha256_file(tmp_path / name) for name in ("train.json", "dev.json")}}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    assert corpus.corpus_checksum(tmp_path) == tune.sha256_file(tmp_path / "manifest.json")
    (tmp_path / "train.json").write_text(json.dumps(examples * 2))
    with pytest.raises(tune.TuneError, match="does not match"):
        corpus.corpus_checksum(tmp_path)


def test_source_is_the_bare_instruction_plus_any_input():
    assert tune.example_text({"instruction": "p\n", "input": "", "output": "a"}) == ("p\n", "a")
    assert tune.example_text({"instruction": "p", "input": "x", "output": "a"}) == ("p\nx", "a")


def test_schedule_warms_up_then_decays_by_cosine_to_zero():
    config = tune.TrainConfig(lr=1e-3, warmup_ratio=0.1)
    lrs = [tune.lr_at(step, 100, config) for step in range(100)]
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)
    assert all(a >= b for a, b in zip(lrs[9:], lrs[10:]))
    assert lrs[-1] < 1e-5
    assert tune.lr_at(54, 100, config) == pytest.approx(0.5e-3, rel=0.05)   # half-way through the decay


@pytest.mark.parametrize("change, message", [
    ({"rank": 0}, "rank"), ({"dropout": 1.0}, "dropout"), ({"precision": "fp16"}, "precision"),
    ({"max_len": 4}, "max_len"), ({"grad_accum": 0}, "grad_accum"), ({"pass_tokens": 0}, "pass_tokens"),
    ({"keep_checkpoints": 0}, "keep_checkpoints"),
])
def test_bad_training_settings_are_named(change, message):
    with pytest.raises(tune.TuneError, match=message):
        tune.TrainConfig(**change).check()


def test_a_method_takes_its_own_defaults_under_the_settings_given():
    assert tune.config_for("mldt").grad_accum == 4
    assert tune.config_for("react").grad_accum == 1 and tune.config_for("embodied").grad_accum == 1
    assert tune.config_for("embodied").epochs == 2.0 and tune.config_for("react").epochs == 2.0
    assert tune.config_for("mldt").epochs == 1.0 and tune.config_for("mldt-task").epochs == 1.0
    assert tune.config_for("embodied", epochs=1.0).epochs == 1.0
    assert tune.config_for("react", grad_accum=2, rank=None).grad_accum == 2
    assert tune.config_for("react", rank=None).rank == tune.TrainConfig().rank
    with pytest.raises(tune.TuneError, match="rank"):
        tune.config_for("mldt", rank=0)


def test_the_tune_command_gives_each_method_its_settings(monkeypatch):
    seen = {}
    monkeypatch.setattr(tune, "tune_method", lambda method, config, **_: seen.setdefault(method, config) and None)
    args = _parser().parse_args(["tune", "--method", "all", "--lr", "1e-3", "--pass-tokens", "0"])
    assert args.run(args) == 0
    assert sorted(seen) == sorted(corpus.CORPUS_METHODS)
    assert {config.lr for config in seen.values()} == {1e-3}
    assert all(config.pass_tokens is None for config in seen.values())
    assert seen["mldt"].grad_accum == 4 and seen["mldt-task"].grad_accum == 1
    assert seen["react"].epochs == 2.0 and seen["mldt"].epochs == 1.0


def _parser():
    import argparse

    parser = argparse.ArgumentParser(prog="mldt")
    sub = parser.add_subparsers()
    corpus.register(sub)
    tune.register(sub)
    return parser


def test_commands_are_registered():
    parser = _parser()
    args = parser.parse_args(["tune", "--method", "mldt-goal", "--rank", "4", "--max-steps", "3"])
    assert args.run is tune.cmd_tune and args.rank == 4 and args.max_steps == 3 and args.alpha is None
    args = parser.parse_args(["corpus", "--method", "all", "--teacher", "oracle"])
    assert args.run is corpus.cmd_corpus and args.max_retry == 1 and args.demos == 3


def test_tune_without_a_corpus_says_how_to_build_one(tmp_path, capsys):
    args = _parser().parse_args(["tune", "--method", "react", "--corpus", str(tmp_path)])
    code = args.run(args)
    assert code == 2
    assert "mldt corpus" in capsys.readouterr().err


# ----------------------------------------------------------------------------- the corpus

def _corpus_parts():
    from backends import llm
    import mldt
    import sim
    return llm, mldt, sim


def _tasks(n):
    from conftest import tiny_task
    return [tiny_task(i) for i in range(n)]


@pytest.mark.parametrize("method", corpus.CORPUS_METHODS)
def test_oracle_corpus_pairs_are_demo_free_and_solve_their_tasks(tmp_path, method):
    llm, mldt, sim = _corpus_parts()
    tasks = _tasks(6)
    manifest = corpus.build_corpus(method, tasks=tasks, out_dir=tmp_path, dev_fraction=0.34,
                                 log=lambda _: None)
    train = tune.load_examples(tmp_path / "train.json")
    dev = tune.load_examples(tmp_path / "dev.json")
    assert manifest["tasks"] == manifest["tasks_kept"] == 6 and manifest["tasks_dev"] == 2
    assert manifest["examples"] == {"train": len(train), "dev": len(dev)} and dev
    assert sum(manifest["levels"]["train"].values()) == len(train)
    for name, digest in manifest["sha256"].items():
        assert tune.sha256_file(tmp_path / name) == digest
    answers = {}
    for example in train + dev:
        assert set(example) == {"instruction", "input", "output"} and example["input"] == ""
        assert example["output"] == example["output"].strip() and example["output"]
        answers[example["instruction"]] = example["output"]
    # The corpus alone, answering a demo-free planner, solves every task: the instructions are
    # exactly the prompts the tuned model will be asked.
    backend = llm.ScriptedBackend(answers)
    for task in tasks:
        result = mldt.make_planner(method, demos=0).plan(task, backend)
        assert sim.execute(task.scene, result.plan, task.goal).success, task.task_id
    # the same inputs give the same bytes
    again = tmp_path / "again"
    corpus.build_corpus(method, tasks=tasks, out_dir=again, dev_fraction=0.34, log=lambda _: None)
    for name in ("train.json", "dev.json", "manifest.json"):
        assert (again / name).read_bytes() == (tmp_path / name).read_bytes()


def test_tasks_the_teacher_fails_are_left_out_after_every_retry():
    llm, mldt, sim = _corpus_parts()
    task = _tasks(1)[0]
    silent = llm.ScriptedBackend({}, default="")
    result = corpus.teacher_pairs(task, "embodied", "scripted", backend=silent, demos=0, max_retry=2)
    assert not result.success and result.attempts == 2 and result.pairs == ()
    assert len(silent.calls) >= 2                         # each attempt asked the teacher again
    good = dict((prompt, answer) for _, prompt, answer in mldt.reference_outputs(task, "embodied"))
    ok = corpus.teacher_pairs(task, "embodied", "oracle")
    assert ok.success and ok.attempts == 1 and ok.pairs
    assert [answer for _, _, answer in ok.pairs] == [a.strip() for a in good.values()]


def test_a_capped_micro_batch_is_split_into_passes_within_the_cap_keeping_every_row():
    lengths = [100, 300, 300, 900, 2500]
    assert tune.forward_passes([0, 1, 2, 3], lengths, None) == [[0, 1, 2, 3]]
    assert tune.forward_passes([0, 1, 2, 3], lengths, 1000) == [[0, 1, 2], [3]]
    assert tune.forward_passes([0, 1, 2, 3], lengths, 600) == [[0, 1], [2], [3]]
    assert tune.forward_passes([4, 0], lengths, 1000) == [[4], [0]]          # too long: alone
    for cap in (1, 150, 700, 5000):
        passes = tune.forward_passes([0, 1, 2, 3, 4], lengths, cap)
        assert [i for part in passes for i in part] == [0, 1, 2, 3, 4]
        assert all(len(p) == 1 or len(p) * max(lengths[i] for i in p) <= cap for p in passes)


def test_checkpoints_round_trip_keep_the_last_ones_and_ignore_a_half_written_folder(tmp_path):
    torch = pytest.importorskip("torch")
    pytest.importorskip("safetensors")
    assert checkpoints.latest_checkpoint(tmp_path) is None
    states = {}
    for step in (1, 2, 3):
        lora = {"a": torch.full((2, 3), float(step)), "b": torch.arange(4.0) * step}
        torch.manual_seed(step)                               # a different RNG state per checkpoint
        states[step] = torch.get_rng_state()
        checkpoints.save_checkpoint(tmp_path, checkpoints.Checkpoint(
            step, 100 * step, step + 0.123, lora, {"state": {}, "param_groups": []}, states[step]),
            keep=2)
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["step-000002", "step-000003"]
    (tmp_path / "checkpoints" / "step-000009").mkdir()        # killed before its state.json was written
    saved = checkpoints.latest_checkpoint(tmp_path)
    assert (saved.step, saved.tokens, saved.seconds) == (3, 300, 3.12)
    assert torch.equal(saved.lora["a"], torch.full((2, 3), 3.0))
    assert torch.equal(saved.lora["b"], torch.arange(4.0) * 3)
    assert torch.equal(saved.rng, states[3]) and not torch.equal(saved.rng, states[2])


def test_a_checkpoint_that_would_run_code_or_is_cut_short_is_refused_with_a_clear_error(tmp_path):
    torch = pytest.importorskip("torch")
    pytest.importorskip("safetensors")
    checkpoints.save_checkpoint(tmp_path, checkpoints.Checkpoint(
        1, 100, 1.0, {"a": torch.zeros(2)}, {"state": {}, "param_groups": []}, torch.get_rng_state()), keep=2)
    optimizer = tmp_path / "checkpoints" / "step-000001" / "optimizer.pt"
    ran = tmp_path / "ran"

    class Hostile:                       # unpickling it would create `ran`
        def __reduce__(self):
            return (Path.touch, (ran,))
    torch.save({"optimizer": Hostile(), "rng": torch.get_rng_state()}, optimizer)
    with pytest.raises(checkpoints.TuneError, match="step-000001 cannot be read.*--fresh"):
        checkpoints.latest_checkpoint(tmp_path)
    assert not ran.exists()
    optimizer.write_bytes(b"PK\x03\x04 cut short")
    with pytest.raises(checkpoints.TuneError, match="cannot be read"):
        checkpoints.latest_checkpoint(tmp_path)


def test_a_resume_may_change_how_often_it_checkpoints_but_not_the_training(tmp_path):
    import dataclasses
    identity = lambda **change: {"config": dataclasses.asdict(tune.TrainConfig(**change)), "examples": 3,
                                 "data_sha256": "ab", "total_steps": 9}
    checkpoints.check_or_write_identity(tmp_path, identity())
    checkpoints.check_or_write_identity(tmp_path, identity(checkpoint_every=1, keep_checkpoints=5))
    checkpoints.check_or_write_identity(tmp_path, identity(pass_tokens=1024))   # e.g. after running out of memory
    checkpoints.check_or_write_identity(tmp_path, identity(pass_tokens=None))
    with pytest.raises(tune.TuneError, match="config.lr"):
        checkpoints.check_or_write_identity(tmp_path, identity(lr=1e-3))


def test_select_tasks_keeps_whole_tasks_seeded_and_in_file_order():
    groups = [["t0", 2], ["t1", 1], ["t2", 3], ["t3", 1]]
    examples = [{"i": i} for i in range(7)]
    spans = {"t0": [0, 1], "t1": [2], "t2": [3, 4, 5], "t3": [6]}
    picked = corpus.select_tasks(examples, groups, 2, seed=0)
    assert corpus.select_tasks(examples, groups, 2, seed=0) == picked             # seeded
    ids = [e["i"] for e in picked]
    chosen = [task for task, span in spans.items() if set(span) & set(ids)]
    assert len(chosen) == 2 and ids == [i for task in chosen for i in spans[task]]   # whole tasks, in order
    assert any(corpus.select_tasks(examples, groups, 2, seed=s) != picked for s in range(1, 10))
    assert corpus.select_tasks(examples, groups, None, seed=0) == examples
    assert corpus.select_tasks(examples, groups, 9, seed=0) == examples
    with pytest.raises(corpus.TuneError, match="do not add up"):
        corpus.select_tasks(examples[:-1], groups, 2, seed=0)


def test_auto_precision_follows_the_cpus_bf16_units():
    pytest.importorskip("torch")
    cpuinfo = Path("/proc/cpuinfo")
    if not cpuinfo.exists():
        pytest.skip("reads the CPU flags from /proc/cpuinfo (Linux)")
    flags = set(cpuinfo.read_text().split())
    if tune.cpu_has_bf16():                           # torch never claims units the CPU lacks
        assert flags & {"avx512_bf16", "amx_bf16", "amx_tile"}
    if "avx512_bf16" in flags:
        assert tune.cpu_has_bf16()
    assert tune.resolve_precision("auto") == ("bf16" if tune.cpu_has_bf16() else "fp32")
    assert (tune.resolve_precision("fp32"), tune.resolve_precision("bf16")) == ("fp32", "bf16")
