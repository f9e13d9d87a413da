"""The kit's own GGUF LoRA exporter: PEFT LoRA weights in, a llama.cpp adapter file out.

llama.cpp applies a GGUF LoRA adapter at run time on any base, quantized or not (`lora_path` in
llama-cpp-python). What it expects, and what this module writes (facts from llama.cpp's
`convert_lora_to_gguf.py`, `convert_hf_to_gguf.py` and `src/llama-adapter.cpp`; the code here is
the kit's own):

* metadata `general.architecture` equal to the base's (read from the base GGUF: `llama` for
  SmolLM2, `gemma3` for Gemma 3), `general.type = "adapter"`, `adapter.type = "lora"`,
  `adapter.lora.alpha` (float32). llama.cpp scales each product by `lora_scale * alpha / rank`,
  the rank read from the tensors: PEFT's `alpha / r`.
* two tensors per adapted base tensor, named after it: `blk.{i}.attn_q.weight.lora_a` and
  `.lora_b`. For a base weight of ggml shape `[n_in, n_out]`, `lora_a` is `[n_in, r]` and `lora_b`
  `[r, n_out]` in ggml order, i.e. PEFT's `lora_A.weight` `(r, n_in)` and `lora_B.weight`
  `(n_out, r)` as row-major arrays, unchanged.
* `convert_lora_to_gguf.py` passes the LoRA halves through the base architecture's own converter
  (`modify_tensors` of its `convert_hf_to_gguf.py` class), so an adapter must follow whatever that
  converter did to the base weight. Per architecture (ARCHITECTURES):
  - `llama` (`LlamaModel`): permutes the rows of `q_proj` and `k_proj` (rotary pairs interleaved
    instead of split in halves); a LoRA product `B @ A` follows if the rows of `B` are permuted the
    same way.
  - `gemma3` (`Gemma3Model`): no permutation; it only adds 1 to the `*norm.weight` tensors (Gemma's
    RMSNorm scales by `1 + w`) and drops out-of-vocabulary embedding rows, neither of which an
    adapter touches. The projections map to the same stems as llama's (`blk.N.attn_q`, `attn_k`,
    `attn_v`, `attn_output`, `ffn_gate`, `ffn_up`, `ffn_down`), and the Hugging Face module names
    are the same (`q_proj` ... `down_proj`).
  Any other architecture is refused (ExportError): its converter may reorder rows too.
* nothing else: no embedding or output layers (llama.cpp refuses unknown names).

The module needs numpy and the `gguf` package (the `[train]` extra), never torch, so an adapter can
be inspected or re-exported without the training stack.
"""
from __future__ import annotations

import os
import re
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

# Hugging Face module (relative to a decoder layer; Llama and Gemma 3 alike) -> llama.cpp tensor stem.
LLAMA_MODULES = {
    "self_attn.q_proj": "attn_q",
    "self_attn.k_proj": "attn_k",
    "self_attn.v_proj": "attn_v",
    "self_attn.o_proj": "attn_output",
    "mlp.gate_proj": "ffn_gate",
    "mlp.up_proj": "ffn_up",
    "mlp.down_proj": "ffn_down",
}
TARGET_MODULES = tuple(name.split(".")[-1] for name in LLAMA_MODULES)
_PEFT_NAME = re.compile(
    r"^(?:base_model\.model\.)?model\.layers\.(\d+)\.(self_attn\.[a-z_]+|mlp\.[a-z_]+)"
    r"\.lora_([AB])(?:\.default)?\.weight$")
DTYPES = ("f16", "f32")


class ExportError(ValueError):
    """The LoRA weights cannot become a llama.cpp adapter; the message names the tensor and why."""


# general.architecture -> whether its converter permuted the q/k rows for llama.cpp's rotary layout
# (convert_hf_to_gguf.py: LlamaModel.modify_tensors permutes them, Gemma3Model.modify_tensors does not)
ARCHITECTURES = {"llama": True, "gemma3": False}
# Hugging Face config.model_type -> general.architecture
MODEL_TYPES = {"llama": "llama", "gemma3_text": "gemma3"}


@dataclass(frozen=True)
class BaseShape:
    """What the exporter needs to know about the base model."""
    n_layer: int
    n_head: int
    n_head_kv: int
    arch: str = "llama"

    def __post_init__(self):
        if self.arch not in ARCHITECTURES:
            raise ExportError(f"architecture {self.arch!r} is not one the exporter knows "
                              f"({', '.join(ARCHITECTURES)}); its converter may lay out the "
                              "attention weights differently, so no adapter is written for it")

    @classmethod
    def from_config(cls, config: Mapping) -> "BaseShape":
        """From a Hugging Face config (a dict or a `PretrainedConfig`)."""
        get = config.get if isinstance(config, Mapping) else lambda key: getattr(config, key, None)
        n_head = get("num_attention_heads")
        model_type = get("model_type") or "llama"
        return cls(get("num_hidden_layers"), n_head, get("num_key_value_heads") or n_head,
                   MODEL_TYPES.get(model_type, model_type))

    @classmethod
    def from_gguf(cls, path: str | os.PathLike) -> "BaseShape":
        """From the metadata of a base model's GGUF file (`general.architecture`, `{arch}.block_count`,
        `{arch}.attention.head_count[_kv]`)."""
        metadata = read_scalars(path)
        arch = metadata.get("general.architecture")
        if not arch:
            raise ExportError(f"{Path(path).name} has no general.architecture: not a GGUF model file")
        n_layer, n_head = (metadata.get(f"{arch}.{key}") for key in ("block_count", "attention.head_count"))
        shape = cls(n_layer, n_head, metadata.get(f"{arch}.attention.head_count_kv") or n_head, arch)
        if not isinstance(n_layer, int) or not isinstance(n_head, int):
            raise ExportError(f"{Path(path).name} lacks {arch}.block_count or {arch}.attention.head_count")
        return shape


LlamaShape = BaseShape    # the name before Gemma 3

# GGUF value types (gguf-py's GGUFValueType): struct formats of the scalars, 8 string, 9 array
_SCALARS = {0: "B", 1: "b", 2: "H", 3: "h", 4: "I", 5: "i", 6: "f", 7: "?", 10: "Q", 11: "q", 12: "d"}
_STRING, _ARRAY = 8, 9


def read_scalars(path: str | os.PathLike) -> dict[str, object]:
    """The scalar and string metadata of a GGUF file, arrays skipped, read from its header only.

    gguf's GGUFReader also parses every array (Gemma's 262,144 tokens: 17 s on one core); this
    reads what the exporter needs in well under a second."""
    with open(path, "rb") as f:
        read = lambda fmt: struct.unpack("<" + fmt, f.read(struct.calcsize(fmt)))[0]
        text = lambda: f.read(read("Q")).decode("utf-8", "replace")
        if f.read(4) != b"GGUF" or read("I") < 2:
            raise ExportError(f"{Path(path).name} is not a GGUF v2/v3 file")
        read("Q")                                        # tensor count
        metadata = {}
        for _ in range(read("Q")):
            key, kind = text(), read("I")
            if kind == _ARRAY:
                item, count = read("I"), read("Q")
                if item == _STRING:
                    for _ in range(count):
                        f.seek(read("Q"), os.SEEK_CUR)
                elif item in _SCALARS:
                    f.seek(count * struct.calcsize(_SCALARS[item]), os.SEEK_CUR)
                else:
                    raise ExportError(f"{Path(path).name}: metadata {key} is an array of arrays")
            elif kind == _STRING:
                metadata[key] = text()
            elif kind in _SCALARS:
                metadata[key] = read(_SCALARS[kind])
            else:
                raise ExportError(f"{Path(path).name}: metadata {key} has unknown type {kind}")
    return metadata


def permute_rows_for_rope(rows: np.ndarray, n_head: int) -> np.ndarray:
    """Reorder the output rows of a q/k projection from the Hugging Face layout to llama.cpp's.

    Hugging Face keeps each head's rotary pairs as (first half, second half) of the head; llama.cpp
    interleaves them: row `j` of the first half goes to `2j`, row `j` of the second half to `2j+1`.
    """
    n_rows = rows.shape[0]
    if n_rows % (2 * n_head):
        raise ExportError(f"{n_rows} rows cannot be split into {n_head} heads of rotary pairs")
    half = n_rows // n_head // 2
    return (rows.reshape(n_head, 2, half, *rows.shape[1:])
            .swapaxes(1, 2)
            .reshape(rows.shape))


def gguf_name(peft_name: str) -> tuple[str, str]:
    """`base_model.model.model.layers.3.self_attn.q_proj.lora_A.weight` ->
    (`blk.3.attn_q.weight`, `a`). Raises ExportError for anything llama.cpp would not load."""
    match = _PEFT_NAME.match(peft_name)
    if not match or match.group(2) not in LLAMA_MODULES:
        raise ExportError(
            f"tensor {peft_name!r} is not a LoRA A/B weight of an attention or MLP projection; "
            "llama.cpp adapters may not carry embeddings, the output layer or other extra tensors "
            f"(train with target_modules={list(TARGET_MODULES)} and no modules_to_save)")
    layer, module, which = match.groups()
    return f"blk.{layer}.{LLAMA_MODULES[module]}.weight", which.lower()


def pair_lora_tensors(state: Mapping[str, np.ndarray], shape: BaseShape
                      ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """PEFT state dict -> {gguf base tensor name: (A (r, n_in), B' (n_out, r))}, with B' already in
    llama.cpp's row order. Checks every pair: both halves present, 2-D, matching rank."""
    halves: dict[str, dict[str, np.ndarray]] = {}
    for name in sorted(state):
        base, which = gguf_name(name)
        halves.setdefault(base, {})[which] = np.asarray(state[name], dtype=np.float32)
    pairs = {}
    for base in sorted(halves, key=_tensor_order):
        a, b = halves[base].get("a"), halves[base].get("b")
        if a is None or b is None:
            raise ExportError(f"LoRA pair for {base} lacks its lora_{'A' if a is None else 'B'} weight")
        if a.ndim != 2 or b.ndim != 2 or a.shape[0] != b.shape[1]:
            raise ExportError(f"LoRA pair for {base} has shapes A {a.shape} and B {b.shape}; "
                              "expected A (r, n_in) and B (n_out, r)")
        layer = int(base.split(".")[1])
        if layer >= shape.n_layer:
            raise ExportError(f"{base} names layer {layer}, but the base model has {shape.n_layer}")
        stem = base.split(".")[2]
        if ARCHITECTURES[shape.arch] and stem in ("attn_q", "attn_k"):
            b = permute_rows_for_rope(b, shape.n_head if stem == "attn_q" else shape.n_head_kv)
        pairs[base] = (a, b)
    if not pairs:
        raise ExportError("the state dict holds no LoRA weights")
    return pairs


def _tensor_order(base: str) -> tuple[int, str]:
    parts = base.split(".")
    return int(parts[1]), parts[2]


def write_adapter(path: str | os.PathLike, state: Mapping[str, np.ndarray], *, alpha: float,
                  shape: BaseShape, dtype: str = "f16",
                  name: str = "", metadata: Mapping[str, str] | None = None) -> Path:
    """Write a PEFT LoRA state dict (numpy arrays) as a llama.cpp GGUF adapter, atomically.

    `metadata` adds string keys (for example `mldt.corpus_sha256`) so the file says where it came
    from. `general.architecture` is `shape.arch`. Returns the path written."""
    import gguf

    if dtype not in DTYPES:
        raise ExportError(f"dtype {dtype!r} is not one of {DTYPES}")
    if not alpha or alpha <= 0:
        raise ExportError(f"lora alpha must be positive, got {alpha!r}")
    pairs = pair_lora_tensors(state, shape)
    np_dtype = np.float16 if dtype == "f16" else np.float32
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        writer = gguf.GGUFWriter(tmp, shape.arch)
        writer.add_type(gguf.GGUFType.ADAPTER)
        writer.add_string(gguf.Keys.Adapter.TYPE, "lora")
        writer.add_float32(gguf.Keys.Adapter.LORA_ALPHA, float(alpha))
        if name:
            writer.add_name(name)
        for key, value in sorted((metadata or {}).items()):
            writer.add_string(key, str(value))
        for base, (a, b) in pairs.items():
            for suffix, array in (("lora_a", a), ("lora_b", b)):
                with np.errstate(over="ignore"):
                    data = np.ascontiguousarray(array.astype(np_dtype))
                if dtype == "f16" and not np.all(np.isfinite(data)):
                    raise ExportError(f"{base}.{suffix} overflows float16; export with dtype='f32'")
                writer.add_tensor(f"{base}.{suffix}", data)
        writer.write_header_to_file()
        writer.write_kv_data_to_file()
        writer.write_tensors_to_file()
        writer.close()
        os.chmod(tmp, 0o644)            # as kit.write_atomic: mkstemp's file is private, an adapter is shared data
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def read_adapter(path: str | os.PathLike) -> tuple[dict[str, object], dict[str, np.ndarray]]:
    """(metadata, tensors) of a GGUF adapter. Tensors come back in numpy's row-major order, i.e.
    `lora_a` as (r, n_in) and `lora_b` as (n_out, r), as written."""
    import gguf

    reader = gguf.GGUFReader(str(path))
    metadata = {}
    for key, field in reader.fields.items():
        if not key.startswith("GGUF."):
            metadata[key] = field.contents()
    tensors = {}
    for tensor in reader.tensors:
        shape = tuple(int(n) for n in reversed(tensor.shape))   # ggml order -> numpy order
        tensors[tensor.name] = np.array(tensor.data).reshape(shape)
    return metadata, tensors
