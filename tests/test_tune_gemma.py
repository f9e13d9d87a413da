"""tune.py and lora_gguf.py for the second model, Gemma 3 270M (`gemma3-270m`).

The first tests need no model: the command line, the names and the licence notice. The others need the
[train] extra and the Gemma GGUF (`python fetch.py gemma3-270m`; CI does not fetch it, so they skip
there): transformers' dequantized copy must tokenize and answer as llama.cpp's quantized base does,
and a random LoRA exported for it must load in llama.cpp and move its logits the way it moves torch's.
One base load (about 20 s from the dequantized cache, 80 s the first time) for the module.
"""
from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pytest

import fetch
from tuning import lora_gguf
from tuning import tune
GEMMA = fetch.MODELS["gemma3-270m"]
pytestmark = pytest.mark.model
needs_gemma = pytest.mark.skipif(not GEMMA.path.exists(),
                                 reason="Gemma 3 270M is not fetched (python fetch.py gemma3-270m)")


def parse(*argv):
    parser = argparse.ArgumentParser()
    tune.register(parser.add_subparsers())
    return parser.parse_args(["tune", *argv])


def test_the_model_option_takes_an_alias_and_base_still_works():
    assert parse("--method", "mldt", "--model", "gemma3-270m").base == "gemma3-270m"
    assert parse("--method", "mldt", "--base", "gemma3-270m").base == "gemma3-270m"
    assert parse("--method", "mldt").base == tune.DEFAULT_BASE == "smollm2-135m"


def test_a_gemma_adapter_and_its_run_are_named_after_the_model():
    assert tune.adapter_stem("gemma3-270m", "mldt") == "gemma3-270m-mldt"
    assert tune.work_name("gemma3-270m", "mldt") == "gemma3-270m-mldt"
    assert tune.work_name("smollm2-135m", "mldt") == "mldt"         # the default model's runs stay put


def test_a_gemma_adapter_manifest_carries_the_terms_notice():
    fields = tune.notice_fields("gemma3-270m")
    assert fields == {"licence": "Gemma Terms of Use", "notice": GEMMA.notice}
    assert "ai.google.dev/gemma/terms" in fields["notice"]
    assert tune.notice_fields(str(GEMMA.path)) == fields                # the model given by its path
    assert tune.notice_fields("smollm2-135m") == {}


# ----------------------------------------------------------------------------- with the model

# an action-level MLDT prompt as `mldt corpus` writes it (data/corpus/mldt/dev.json)
PROMPTS = ["def task():\n",
           "from actions import walk <obj>, grab <obj>, switchon <obj>, open <obj>, close <obj>, putin <obj> "
           "<obj>, putback <obj> <obj>\n\n# task: put pancake(id:72) on kitchentable(id:41)\ndef task():\n"]


@pytest.fixture(scope="module")
def gemma():
    torch = pytest.importorskip("torch")
    pytest.importorskip("peft")
    torch.set_num_threads(1)
    return tune.load_base("gemma3-270m")


def llama_logits(backend, prompt: str) -> np.ndarray:
    """llama.cpp's next-token logits after `prompt` (the Llama object is the backend's own)."""
    import llama_cpp

    llama = backend.llama
    llama.reset()
    llama.eval(backend.tokenize(prompt))
    return np.ctypeslib.as_array(llama_cpp.llama_get_logits_ith(llama.ctx, -1),
                                 shape=(llama.n_vocab(),)).copy()


def torch_logits(model, tokenizer, prompt: str) -> np.ndarray:
    import torch

    ids = tokenizer(prompt, add_special_tokens=True, return_tensors="pt")["input_ids"]
    with torch.no_grad():
        return model(input_ids=ids).logits[0, -1].float().numpy()


@needs_gemma
def test_transformers_reads_gemma_as_llama_cpp_does(gemma):
    import backends

    model, tokenizer = gemma
    assert model.config.model_type == "gemma3_text"
    assert tune.base_shape(GEMMA.path) == lora_gguf.BaseShape(18, 4, 1, "gemma3")
    plain = backends.open_backend("gemma3-270m", prefix_cache=0)
    for prompt in PROMPTS:
        ids = tokenizer(prompt, add_special_tokens=True)["input_ids"]
        assert ids == plain.tokenize(prompt) and ids[0] == tokenizer.bos_token_id == 2
    # Gemma stores its norm weights as 1 + w; a loader that did not undo it would compute otherwise.
    # The float32 copy and the quantized base agree on the next-token logits (measured cosine 0.997
    # and 0.998, the same top token); with every norm weight 1 too high, 0.17 and 0.26.
    for prompt in PROMPTS:
        ours, theirs = torch_logits(model, tokenizer, prompt), llama_logits(plain, prompt)
        assert cosine(ours, theirs) > 0.99 and ours.argmax() == theirs.argmax(), prompt
    assert tune.eos_ids(tokenizer) == [1, 106]                       # <eos>, <end_of_turn>


def cosine(a, b):
    """Of two logit changes, each less its mean (a shift of all logits changes no probability)."""
    a, b = a - a.mean(), b - b.mean()
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


@needs_gemma
def test_a_random_gemma_lora_moves_llama_cpp_as_it_moves_torch(gemma, tmp_path, monkeypatch):
    import copy

    import backends
    import torch

    model, tokenizer = gemma
    config = dataclasses.replace(tune.TrainConfig(), rank=4, alpha=8.0, dropout=0.0)
    peft_model = tune.apply_lora(copy.deepcopy(model), config)
    generator = torch.Generator().manual_seed(0)
    for name, param in peft_model.named_parameters():
        if "lora_B" in name:                   # PEFT starts B at zero; a random B makes the LoRA act
            param.data = torch.randn(param.shape, generator=generator) * 0.02
    peft_model.eval()
    path = tune.export_adapter(peft_model, tmp_path / "gemma3-270m-random.gguf", config, base="gemma3-270m")
    metadata, tensors = lora_gguf.read_adapter(path)
    assert metadata["general.architecture"] == "gemma3" and len(tensors) == 18 * 7 * 2
    assert metadata["general.license"] == "gemma" and metadata["mldt.notice"] == GEMMA.notice

    plain = backends.open_backend("gemma3-270m")
    tuned = backends.open_backend("gemma3-270m", adapter=str(path))    # llama.cpp refuses a misfit
    prompt = PROMPTS[1]
    with peft_model.disable_adapter():
        torch_base = torch_logits(peft_model, tokenizer, prompt)
    torch_delta = torch_logits(peft_model, tokenizer, prompt) - torch_base
    llama_base = llama_logits(plain, prompt)
    llama_delta = llama_logits(tuned, prompt) - llama_base
    assert np.linalg.norm(torch_delta) > 0.02 * np.linalg.norm(torch_base)   # the LoRA does act
    assert cosine(torch_delta, llama_delta) > 0.9            # measured 0.955

    # the same LoRA with the q/k rows permuted as for a llama base: llama.cpp must tell them apart
    monkeypatch.setitem(lora_gguf.ARCHITECTURES, "gemma3", True)
    permuted = tune.export_adapter(peft_model, tmp_path / "permuted.gguf", config, base="gemma3-270m")
    wrong = backends.open_backend("gemma3-270m", adapter=str(permuted))
    # measured 0.753: the v, o and MLP halves still agree, the q and k ones no longer do
    assert cosine(torch_delta, llama_logits(wrong, prompt) - llama_base) < cosine(torch_delta, llama_delta) - 0.1
