"""lora_gguf.py by architecture, without a model: what the base's `general.architecture` changes in an
adapter (the q/k row order), an architecture it does not know, the header reader, and the shipped
SmolLM2 adapters, which must re-export to the same bytes. Needs the `gguf` package (the [train] extra)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tuning import lora_gguf
from tuning import tune
from gguf_lora import small_state, write_gguf

gguf = pytest.importorskip("gguf")

ROOT = Path(__file__).resolve().parent.parent
SMOLLM2 = lora_gguf.BaseShape(n_layer=30, n_head=9, n_head_kv=3, arch="llama")   # its GGUF's metadata


def test_a_gemma3_adapter_names_its_architecture_and_keeps_the_q_and_k_rows_as_peft_has_them(tmp_path):
    state = small_state(n_layer=1)
    path = lora_gguf.write_adapter(tmp_path / "g.gguf", state, alpha=4.0,
                                   shape=lora_gguf.BaseShape(1, 2, 1, "gemma3"))
    metadata, tensors = lora_gguf.read_adapter(path)
    assert metadata["general.architecture"] == "gemma3"
    prefix = "base_model.model.model.layers.0.self_attn"
    for stem, module in (("attn_q", "q_proj"), ("attn_k", "k_proj")):
        peft_b = state[f"{prefix}.{module}.lora_B.weight"]
        assert np.array_equal(tensors[f"blk.0.{stem}.weight.lora_b"], peft_b.astype(np.float16))
    # the same state for a llama base has its q rows permuted: the switch is what keeps them
    _, llama = lora_gguf.read_adapter(lora_gguf.write_adapter(
        tmp_path / "l.gguf", state, alpha=4.0, shape=lora_gguf.BaseShape(1, 2, 1, "llama")))
    assert not np.array_equal(llama["blk.0.attn_q.weight.lora_b"], tensors["blk.0.attn_q.weight.lora_b"])
    assert np.array_equal(llama["blk.0.attn_v.weight.lora_b"], tensors["blk.0.attn_v.weight.lora_b"])


def test_an_architecture_the_exporter_does_not_know_is_refused_by_name(tmp_path):
    with pytest.raises(lora_gguf.ExportError, match="'qwen2' is not one the exporter knows"):
        lora_gguf.BaseShape(1, 2, 1, "qwen2")
    base = write_gguf(tmp_path / "qwen.gguf", {"general.architecture": "qwen2", "qwen2.block_count": 2,
                                               "qwen2.attention.head_count": 2}, {})
    with pytest.raises(lora_gguf.ExportError, match="qwen2"):
        lora_gguf.BaseShape.from_gguf(base)
    with pytest.raises(tune.TuneError, match="qwen2.*the kit trains smollm2-135m, gemma3-270m"):
        tune.base_shape(base)
    headless = write_gguf(tmp_path / "headless.gguf", {"general.architecture": "gemma3"}, {})
    with pytest.raises(lora_gguf.ExportError, match="lacks gemma3.block_count"):
        lora_gguf.BaseShape.from_gguf(headless)
    not_gguf = tmp_path / "x.gguf"
    not_gguf.write_bytes(b"GGML" + bytes(20))
    with pytest.raises(lora_gguf.ExportError, match="not a GGUF"):
        lora_gguf.read_scalars(not_gguf)


def test_the_shape_is_read_from_the_base_gguf_header(tmp_path):
    base = write_gguf(tmp_path / "g.gguf", {"general.architecture": "gemma3", "gemma3.block_count": 18,
                                            "gemma3.attention.head_count": 4,
                                            "gemma3.attention.head_count_kv": 1}, {})
    assert lora_gguf.BaseShape.from_gguf(base) == lora_gguf.BaseShape(18, 4, 1, "gemma3")
    config = {"model_type": "gemma3_text", "num_hidden_layers": 18, "num_attention_heads": 4,
              "num_key_value_heads": 1}
    assert lora_gguf.BaseShape.from_config(config) == lora_gguf.BaseShape.from_gguf(base)


def test_the_header_reader_gives_the_scalars_gguf_reader_gives_skipping_arrays(tmp_path):
    path = tmp_path / "m.gguf"
    writer = gguf.GGUFWriter(str(path), "gemma3")
    writer.add_uint32("gemma3.block_count", 18)
    writer.add_array("tokenizer.ggml.tokens", ["<pad>", "<eos>", "héllo"] * 50)
    writer.add_array("tokenizer.ggml.scores", [0.5] * 7)
    writer.add_float32("gemma3.rope.freq_base", 1e6)
    writer.add_bool("tokenizer.ggml.add_bos_token", True)
    writer.add_string("general.license", "gemma")
    writer.add_tensor("x", np.zeros((2, 3), np.float32))
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()
    fields = gguf.GGUFReader(str(path)).fields
    expected = {key: field.contents() for key, field in fields.items()
                if not key.startswith("GGUF.") and field.types[0] != gguf.GGUFValueType.ARRAY}
    assert lora_gguf.read_scalars(path) == expected
    assert expected["gemma3.block_count"] == 18 and expected["general.license"] == "gemma"


SHIPPED = sorted((ROOT / "adapters").glob("smollm2-135m-*.gguf"))
STEMS = {stem: module for module, stem in lora_gguf.LLAMA_MODULES.items()}


def unpermute_rows(rows: np.ndarray, n_head: int) -> np.ndarray:
    """llama.cpp's rotary row order back to Hugging Face's (the inverse of permute_rows_for_rope)."""
    half = rows.shape[0] // n_head // 2
    return rows.reshape(n_head, half, 2, *rows.shape[1:]).swapaxes(1, 2).reshape(rows.shape)


@pytest.mark.parametrize("adapter", SHIPPED, ids=lambda p: p.stem)
def test_a_shipped_smollm2_adapter_re_exports_to_the_same_bytes(adapter, tmp_path):
    metadata, tensors = lora_gguf.read_adapter(adapter)
    state = {}
    for name, array in tensors.items():
        blk, layer, stem, _, half = name.split(".")
        rows = array.astype(np.float32)
        if half == "lora_b" and stem in ("attn_q", "attn_k"):
            rows = unpermute_rows(rows, SMOLLM2.n_head if stem == "attn_q" else SMOLLM2.n_head_kv)
        state[f"base_model.model.model.layers.{layer}.{STEMS[stem]}.lora_{half[-1].upper()}.weight"] = rows
    again = lora_gguf.write_adapter(
        tmp_path / adapter.name, state, alpha=metadata["adapter.lora.alpha"], shape=SMOLLM2,
        name=metadata["general.name"], metadata={k: v for k, v in metadata.items() if k.startswith("mldt.")})
    assert again.read_bytes() == adapter.read_bytes()
    assert not tune.licence_metadata("smollm2-135m") and not tune.notice_fields("smollm2-135m")


def test_there_are_shipped_adapters_to_re_export():
    assert SHIPPED        # else the test above runs for none
