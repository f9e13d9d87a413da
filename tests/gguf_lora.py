"""Write small GGUF LoRA adapters for tests (the GGUF v3 layout, standard library and numpy only).

The kit's real adapters come from tune.py; these fixtures are made here so the llama.cpp backend's
adapter handling is tested against llama.cpp itself, without training anything.
"""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

_ALIGN = 32
_UINT32, _FLOAT32, _STRING = 4, 6, 8


def _string(text: str) -> bytes:
    raw = text.encode("utf-8")
    return struct.pack("<Q", len(raw)) + raw


def _value(value) -> bytes:
    if isinstance(value, str):
        return struct.pack("<I", _STRING) + _string(value)
    if isinstance(value, float):
        return struct.pack("<If", _FLOAT32, value)
    return struct.pack("<II", _UINT32, value)


def write_gguf(path: Path, metadata: dict, tensors: dict[str, np.ndarray]) -> Path:
    """A GGUF file with `metadata` and float32 `tensors` (numpy shape (rows, cols) is ggml ne [cols, rows])."""
    out = bytearray(b"GGUF" + struct.pack("<IQQ", 3, len(tensors), len(metadata)))
    for key, value in metadata.items():
        out += _string(key) + _value(value)
    offset, blobs = 0, []
    for name, array in tensors.items():
        array = np.ascontiguousarray(array, dtype=np.float32)
        dims = array.shape[::-1]
        out += _string(name) + struct.pack("<I", len(dims)) + struct.pack(f"<{len(dims)}Q", *dims)
        out += struct.pack("<IQ", 0, offset)                     # type F32, offset in the data section
        blob = array.tobytes()
        blob += b"\0" * (-len(blob) % _ALIGN)
        blobs.append(blob)
        offset += len(blob)
    out += b"\0" * (-len(out) % _ALIGN)
    for blob in blobs:
        out += blob
    path.write_bytes(bytes(out))
    return path


def write_lora(path: Path, layers: dict[str, tuple[int, int]], rank: int = 4, value: float = 0.0,
               arch: str = "llama", alpha: float | None = None, seed: int = 0) -> Path:
    """A LoRA adapter for the named weights, each of ggml shape (n_in, n_out).

    value=0 gives B = 0 (an adapter that changes nothing); otherwise A and B are random with that scale.
    """
    rng = np.random.default_rng(seed)
    tensors = {}
    for name, (n_in, n_out) in layers.items():
        tensors[f"{name}.lora_a"] = rng.standard_normal((rank, n_in)) * (value or 1.0)
        tensors[f"{name}.lora_b"] = rng.standard_normal((n_out, rank)) * value
    metadata = {"general.architecture": arch, "general.type": "adapter", "adapter.type": "lora"}
    if alpha is not None:
        metadata["adapter.lora.alpha"] = float(alpha)
    return write_gguf(path, metadata, tensors)


def small_state(rank=2, n_layer=2, seed=0):
    """A PEFT-style LoRA state for a llama or gemma3 with width 16, 2 heads of 8, 1 KV head, MLP 24."""
    rng = np.random.default_rng(seed)
    dims = {"self_attn.q_proj": (16, 16), "self_attn.k_proj": (16, 8), "self_attn.v_proj": (16, 8),
            "self_attn.o_proj": (16, 16), "mlp.gate_proj": (16, 24), "mlp.up_proj": (16, 24),
            "mlp.down_proj": (24, 16)}
    state = {}
    for layer in range(n_layer):
        for module, (n_in, n_out) in dims.items():
            prefix = f"base_model.model.model.layers.{layer}.{module}"
            state[f"{prefix}.lora_A.weight"] = rng.standard_normal((rank, n_in)).astype(np.float32)
            state[f"{prefix}.lora_B.weight"] = rng.standard_normal((n_out, rank)).astype(np.float32)
    return state
