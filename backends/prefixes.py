"""Prefix reuse beyond consecutive calls: saved KV states of a llama.cpp context, restored by prefix.

llama-cpp-python keeps the KV cells of the previous call and prefills only what a new prompt does
not share with it (`Llama.generate`). In an MLDT run the calls alternate between prompt families
(the task-level header and demos, then the action-level ones, then the next task's task-level
prompt), so the previous call often shares only a few tokens with the next one although an earlier
call shares hundreds. `PrefixCache(llama, megabytes)` keeps the KV cells of sequence 0 after each
of the last calls, as many as fit in that many MB, the least recently used dropped first
(`llama_state_seq_get_data`: the cells only, 23 KB per token for SmolLM2-135M, so 256 MB hold about
11,000 tokens), and before a call restores the saved state that shares the longest prefix with its
prompt (`llama_state_seq_set_data`), when that beats the live context by MIN_GAIN tokens. It then
sets the Llama's token bookkeeping to the restored tokens, so `Llama.generate` removes the cells
past the shared prefix and prefills the rest, exactly as it does for the previous call's cells.

The restored cells hold the same values at the same positions as a cold prefill's (a token's K and
V depend only on the tokens before it), so the greedy completions are the same:
bench/prefix_reuse.py compares them byte for byte (IDENTICAL) and tests/test_llm_prefix.py pins it.

Not so for a model with sliding-window attention (Gemma 3: `llama_model_n_swa`, 512 tokens) once a
state holds more tokens than the window: restoring it gave another answer than a fresh context's
(tests/test_llm_prefix.py reproduces it; so did at least 7 of 1,460 calls of a fine-tuned Gemma
run, 6 of them then running into runaway text). Such a model keeps only saved states that fit in
its window (`PrefixCache.window`); the live context's own cells, reused by `Llama.generate`, answer
as a fresh context does.
"""
from __future__ import annotations

import ctypes
from collections import OrderedDict

import numpy as np

# bench/prefix_reuse.py (results/bench/prefix_reuse.json): 64 of 64 shipped N=3 calls byte-identical
# with 256 MB and with none, so the backend identity does not carry the setting. Were they not, it
# would hold "prefix_cache" and the default would be 0.
IDENTICAL = True
# The default budget, about 11,000 tokens of cells: with it the MLDT N=3 row prefills 41 % fewer tokens.
DEFAULT_MB = 256
# A restore copies the whole saved state (tens of MB for a 2,000-token prompt, a few ms): not worth
# it for a handful of tokens of prefill.
MIN_GAIN = 16


def shared_prefix(a: np.ndarray, b: np.ndarray) -> int:
    """How many leading tokens `a` and `b` share."""
    n = min(len(a), len(b))
    differ = np.flatnonzero(a[:n] != b[:n])
    return int(differ[0]) if len(differ) else n


class PrefixCache:
    """Saved KV states of `llama`'s sequence 0, keyed by the tokens they hold, at most `megabytes` MB
    of them (least recently used dropped first), each holding fewer tokens than `window`, the
    model's attention window (0 for full attention: no bound)."""

    def __init__(self, llama, megabytes: int):
        import llama_cpp
        self._c, self.llama, self.capacity = llama_cpp, llama, int(megabytes) * 2**20
        self.window = llama_cpp.llama_model_n_swa(llama._model.model)
        self.saved: OrderedDict[bytes, tuple[np.ndarray, ctypes.Array]] = OrderedDict()
        self.restores = self.restored_tokens = 0          # counted for bench/prefix_reuse.py

    def restore(self, tokens: list[int]) -> int:
        """Load the saved state sharing the longest prefix with `tokens` into the context, if it shares
        MIN_GAIN more tokens than the live context does; the tokens it holds that `tokens` shares."""
        llama, prompt = self.llama, np.asarray(tokens, dtype=np.intc)
        live = shared_prefix(llama._input_ids, prompt)
        best, best_shared = None, live
        for name, (held, _) in self.saved.items():
            shared = shared_prefix(held, prompt)
            if shared > best_shared:
                best, best_shared = name, shared
        if best is None or best_shared < live + MIN_GAIN:
            return 0
        held, data = self.saved[best]
        self.saved.move_to_end(best)
        if self._c.llama_state_seq_set_data(llama._ctx.ctx, data, len(data), 0) != len(data):
            llama.reset()              # llama.cpp cleared the sequence; Llama.eval starts from position 0
            llama._ctx.kv_cache_clear()
            return 0
        llama.input_ids[:len(held)] = held
        llama.n_tokens = len(held)
        llama._requires_eval = True
        self.restores, self.restored_tokens = self.restores + 1, self.restored_tokens + best_shared
        return best_shared

    def save(self) -> None:
        """Save the context's cells (the tokens now in it), dropping saved states they extend; not
        when they are as many as the window or more (their restore would lose the cells before it)."""
        llama = self.llama
        held = llama._input_ids.copy()
        if len(held) == 0 or 0 < self.window <= len(held):
            return                     # nothing to keep, or past the window (before sizing: a dry-run write)
        size = self._c.llama_state_seq_get_size(llama._ctx.ctx, 0)
        if size > self.capacity or any(shared_prefix(old, held) == len(held) for old, _ in self.saved.values()):
            return                     # too big, or a saved state holds these tokens already
        data = (ctypes.c_uint8 * size)()
        if self._c.llama_state_seq_get_data(llama._ctx.ctx, data, size, 0) != size:
            return
        for name in [name for name, (old, _) in self.saved.items() if shared_prefix(old, held) == len(old)]:
            del self.saved[name]       # every prompt shares at least as much with the longer one
        self.saved[held.tobytes()] = (held, data)
        while self.size() > self.capacity:
            self.saved.popitem(last=False)

    def size(self) -> int:
        """Bytes of saved state."""
        return sum(len(data) for _, data in self.saved.values())
