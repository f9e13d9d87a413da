"""Batched llama.cpp decoding: several planner calls at once, one sequence each, in one context.

`BatchedLlamaBackend(model, slots=K, **settings)` takes LlamaBackend's settings and answers
`complete()` from up to K threads at once (evaluate.run with parallel=K, each thread blocking on its
call). One worker thread owns a llama.cpp context of K sequences (`n_seq_max` K, `kv_unified` off,
so that each sequence has a KV stream of its own with n_ctx cells, laid out as a lone sequence's
are). Every step decodes the next token of every active sequence in one llama_batch, one `seq_id`
per sequence, and takes each sequence's greedy argmax (`llama_get_logits_ith`). A call ends where
LlamaBackend's would (its stop string, max_tokens or its `until`); its slot then goes to the next
pending call, the free slot whose cached tokens share the longest prefix with its prompt (the KV
cells past that prefix are removed with `llama_memory_seq_rm`), as LlamaBackend reuses the previous
call's prefix.

Everything but the logits is LlamaBackend's own code: a call runs `LlamaBackend.complete` and
llama-cpp-python's `create_completion` with only the token generator swapped for this module's, so the
text, the stop-string cut, token counts, finish reasons and the `until` cut are theirs by construction.
The logits of a batched step are bit-identical to a lone sequence's, whatever else is in the batch
(the base model's Q4_1 and Q8_0 matmuls give each row the same result for any batch size), so the
completions are byte-identical (`IDENTICAL`, measured by bench/bench_batch.py, pinned by
tests/test_llm_batch.py) and the identity is LlamaBackend's: a transcript may hold both. Were they
not, the identity would carry `"decoding": "batched"`.

Not batched, and answered by the sequential LlamaBackend one call at a time instead: calls with a
LoRA adapter (llama.cpp computes the adapter's F16 matmuls with another kernel for batches of two
or more rows, llamafile's tinyBLAS, so the logits differ in the last bits, the greedy tokens
sometimes, and with the batch's make-up; bench/bench_batch.py --adapter counts it), grammar-
constrained calls, repeat_penalty != 1.0 and temperature > 0.
"""
from __future__ import annotations

import atexit
import collections
import copy
import ctypes
import threading
import types

import numpy as np

import fetch
from backends import llm
# bench/bench_batch.py (results/bench/batch.json): 300 of 300 batched completions of the base model
# byte-identical to sequential ones, 49,842 generated tokens, 8 slots.
IDENTICAL = True
# Tokens a sequence may be decoded ahead of the thread reading it: the worker decodes the next step
# while the callers process the last one; a call that ends wastes at most this many tokens.
LOOKAHEAD = 2


class _Sequence:
    """One call's sequence: its prompt, the tokens in its KV cells, and the tokens sampled for it."""

    def __init__(self, prompt: list[int]):
        self.prompt = prompt
        self.slot: int | None = None
        self.cached: list[int] = []                # the tokens in the slot's KV cells, in position order
        self.last: int | None = None               # sampled, not yet in the KV cells
        self.ready: collections.deque[int] = collections.deque()   # sampled, not yet read by the caller
        self.ended: Exception | None = None        # why no further token will come
        self.closed = False                        # the caller stopped reading


class _Scheduler:
    """Owns the batched context; its worker thread prefills new sequences and decodes active ones."""

    def __init__(self, llama, slots: int, n_ctx: int, lora: bool = False):
        import llama_cpp
        self._c = llama_cpp
        params = llama_cpp.llama_context_params.from_buffer_copy(llama.context_params)
        params.n_ctx, params.n_seq_max, params.kv_unified = n_ctx * slots, slots, False
        self.ctx = llama_cpp.llama_init_from_model(llama._model.model, params)
        if not self.ctx:
            raise llm.ModelError(f"llama.cpp could not make a context of {slots} sequences x {n_ctx} tokens "
                                 f"(memory?); use fewer --parallel slots or a smaller n_ctx{llm._recent_log()}")
        if lora:                 # the Llama's adapter too: only bench/bench_batch.py --adapter asks for it
            adapters = (llama_cpp.llama_adapter_lora_p_ctypes * 1)(llama._lora_adapter)
            if llama_cpp.llama_set_adapters_lora(self.ctx, adapters, 1, (ctypes.c_float * 1)(llama.lora_scale)):
                llama_cpp.llama_free(self.ctx)
                raise llm.ModelError(f"llama.cpp could not apply the adapter to the batched context{llm._recent_log()}")
        self.memory = llama_cpp.llama_get_memory(self.ctx)
        self.vocab, self.n_vocab = llama._model.vocab, llama.n_vocab()
        self.n_ctx, self.n_batch = n_ctx, llama.n_batch
        self.batch = llama_cpp.llama_batch_init(max(self.n_batch, slots), 0, 1)
        self.cached: list[list[int]] = [[] for _ in range(slots)]
        self.active: list[_Sequence | None] = [None] * slots
        self.pending: collections.deque[_Sequence] = collections.deque()
        self.cv = threading.Condition()
        self.thread: threading.Thread | None = None
        self.stopping, self.failure = False, None
        self.steps = self.decoded = 0                # decode steps and tokens decoded in them (bench)

    # ---------------------------------------------------------------- the callers' side

    def generate(self, prompt: list[int]):
        """The greedy tokens after `prompt`, one at a time (a stand-in for Llama.generate)."""
        seq = _Sequence(list(prompt))
        with self.cv:
            if self.stopping or self.failure is not None:
                raise llm.LLMError(f"the batched decoder is {'closed' if self.stopping else 'broken'}"
                                   f"{f': {self.failure}' if self.failure else ''}")
            self.pending.append(seq)
            if self.thread is None:
                self.thread = threading.Thread(target=self._work, name="llm-batch", daemon=True)
                self.thread.start()
            self.cv.notify_all()
        try:
            while True:
                with self.cv:
                    while not seq.ready and seq.ended is None:
                        self.cv.wait()
                    if not seq.ready:
                        raise llm.LLMError(str(seq.ended))
                    token = seq.ready.popleft()
                    self.cv.notify_all()
                yield token
        finally:
            with self.cv:
                seq.closed = True
                self.cv.notify_all()

    def close(self) -> None:
        with self.cv:
            self.stopping = True
            self.cv.notify_all()
        if self.thread is not None:
            self.thread.join()
        if self.ctx:
            self._c.llama_batch_free(self.batch)
            self._c.llama_free(self.ctx)
            self.ctx = None

    # ---------------------------------------------------------------- the worker

    def _work(self) -> None:
        try:
            while True:
                with self.cv:
                    self._release()
                    if self.stopping:
                        self._end_all(llm.LLMError("the batched decoder was closed"))
                        return
                    self._admit()
                    active = [seq for seq in self.active if seq is not None and seq.ended is None]
                    fresh = [seq for seq in active if seq.last is None]
                    step = [seq for seq in active if seq.last is not None and len(seq.ready) < LOOKAHEAD]
                    if not fresh and not step:
                        self.cv.wait()
                        continue
                sampled = [(seq, self._prefill(seq)) for seq in fresh] + self._step(step)
                with self.cv:
                    for seq, token in sampled:
                        if seq.last is not None:
                            seq.cached.append(seq.last)
                        seq.last = token
                        seq.ready.append(token)
                        if self._c.llama_vocab_is_eog(self.vocab, token):
                            seq.ended = llm.LLMError("the model ended this generation")
                        elif len(seq.cached) >= self.n_ctx:
                            seq.ended = llm.LLMError(f"the generation filled the context window ({self.n_ctx} "
                                                     "tokens); use a larger n_ctx")
                    self.cv.notify_all()
        except BaseException as err:        # a caller must never wait for a worker that is gone
            with self.cv:
                self.failure = err
                self._end_all(llm.LLMError(f"the batched decoder failed: {err}"))

    def _end_all(self, error: Exception) -> None:
        for seq in [*self.pending, *(s for s in self.active if s is not None)]:
            seq.ended = seq.ended or error
        self.cv.notify_all()

    def _release(self) -> None:
        for slot, seq in enumerate(self.active):
            if seq is not None and seq.closed:
                self.cached[slot], self.active[slot] = seq.cached, None

    def _admit(self) -> None:
        """Pending calls into free slots, each into the one whose cached tokens share its longest prefix."""
        while self.pending and None in self.active:
            seq = self.pending.popleft()
            if seq.closed:
                continue
            free = [slot for slot, held in enumerate(self.active) if held is None]
            shared = {slot: common_prefix(self.cached[slot], seq.prompt) for slot in free}
            slot = max(free, key=lambda s: (shared[s], -s))
            keep = min(shared[slot], len(seq.prompt) - 1)   # the last prompt token is always decoded
            self._c.llama_memory_seq_rm(self.memory, slot, keep, -1)
            seq.slot, seq.cached = slot, seq.prompt[:keep]
            self.active[slot], self.cached[slot] = seq, []

    def _decode(self, entries: list[tuple[int, int, int, bool]]) -> None:
        """Decode (token, position, sequence, wants logits) entries as one llama_batch."""
        batch = self.batch
        for i, (token, pos, seq_id, logits) in enumerate(entries):
            batch.token[i], batch.pos[i], batch.n_seq_id[i] = token, pos, 1
            batch.seq_id[i][0], batch.logits[i] = seq_id, logits
        batch.n_tokens = len(entries)
        code = self._c.llama_decode(self.ctx, batch)
        if code != 0:
            raise llm.LLMError(f"llama_decode returned {code} for a batch of {len(entries)} tokens{llm._recent_log()}")

    def _argmax(self, index: int) -> int:
        import numpy as np
        logits = np.ctypeslib.as_array(self._c.llama_get_logits_ith(self.ctx, index), shape=(self.n_vocab,))
        return int(np.argmax(logits))            # the first of equal maxima, as llama.cpp's greedy sampler

    def _prefill(self, seq: _Sequence) -> int:
        """Decode the prompt past the cached prefix in n_batch chunks (as Llama.eval does); the first token."""
        rest, start = seq.prompt[len(seq.cached):], len(seq.cached)
        for at in range(0, len(rest), self.n_batch):
            chunk = rest[at:at + self.n_batch]
            self._decode([(token, start + at + i, seq.slot, i == len(chunk) - 1) for i, token in enumerate(chunk)])
        seq.cached = list(seq.prompt)
        return self._argmax(len(chunk) - 1)

    def _step(self, step: list[_Sequence]) -> list[tuple[_Sequence, int]]:
        """One token more for every sequence in `step`, in one batch (slots in order: llama.cpp splits a
        batch of separate KV streams where the sequence ids stop being consecutive)."""
        if not step:
            return []
        step = sorted(step, key=lambda seq: seq.slot)
        self._decode([(seq.last, len(seq.cached), seq.slot, True) for seq in step])
        self.steps, self.decoded = self.steps + 1, self.decoded + len(step)
        return [(seq, self._argmax(i)) for i, seq in enumerate(step)]


def common_prefix(a: list[int], b: list[int]) -> int:
    n = 0
    for x, y in zip(a, b):
        if x != y:
            break
        n += 1
    return n


class _BatchedLlama:
    """The Llama as LlamaBackend.complete sees it, with its tokens from the scheduler: llama-cpp-python's
    own create_completion runs on it, so everything it does with the tokens stays its own."""

    def __init__(self, llama, scheduler: _Scheduler):
        from llama_cpp import Llama
        self._llama, self._scheduler = llama, scheduler
        self.create_completion = types.MethodType(Llama.create_completion, self)
        self._create_completion = types.MethodType(Llama._create_completion, self)
        # create_completion hands a stopping criterion the last row of `_scores` once generation
        # ends; no criterion of the kit's reads the logits, and the shared Llama's rows are not ours
        self._scores = np.zeros((1, 1), dtype=np.single)

    def generate(self, tokens, stopping_criteria=None, **sampling):
        """The scheduler's greedy tokens after `tokens`. `stopping_criteria` (the runaway stop's) is
        asked before each token is handed on, with the tokens so far, as Llama.generate asks it; the
        tokens so far are also this view's `_input_ids`, which create_completion asks it once more."""
        ids = list(tokens)
        try:
            for token in self._scheduler.generate(list(tokens)):
                if stopping_criteria is not None and stopping_criteria(ids, None):
                    return
                ids.append(token)
                yield token
        finally:
            self._input_ids = np.array(ids, dtype=np.intc)

    def set_seed(self, seed: int) -> None:
        """Greedy decoding draws nothing: the shared Llama's seed is left alone."""

    def __getattr__(self, name):
        return getattr(self._llama, name)


class BatchedLlamaBackend(llm.Backend):
    """LlamaBackend's model and settings, serving up to `slots` concurrent calls in one batched context."""

    def __init__(self, model=fetch.DEFAULT_MODEL, slots: int = 4, **settings):
        if not isinstance(slots, int) or slots < 1:
            raise llm.LLMError(f"slots must be a whole number >= 1, not {slots!r}")
        self.sequential = llm.LlamaBackend(model, **settings)     # which checks the settings
        self._identity = self.sequential.identity()
        if not IDENTICAL:
            self._identity["decoding"] = "batched"
        self.slots = slots
        self._batched = (self.sequential.adapter_path is None and self.sequential.sampling["temperature"] == 0.0
                         and self.sequential.sampling["repeat_penalty"] == 1.0)
        self._sequential_lock = threading.Lock()
        self._scheduler = _Scheduler(self.sequential.llama, slots, self.sequential.n_ctx) if self._batched else None
        atexit.register(self.close)       # before llm's atexit frees the model this context uses

    def complete(self, prompt, max_tokens, stop=(), grammar=None, until=None):
        if grammar is not None or not self._batched:
            with self._sequential_lock:
                return llm.ask(self.sequential, prompt, max_tokens, stop, grammar, until)
        view = copy.copy(self.sequential)
        view.llama, view._identity = _BatchedLlama(self.sequential.llama, self._scheduler), self._identity
        view._prefix = None              # the scheduler's slots reuse prefixes; the saved states are the Llama's
        return llm.LlamaBackend.complete(view, prompt, max_tokens, stop, grammar, until)

    def close(self):
        if self._scheduler is not None:
            self._scheduler.close()
            self._scheduler = None
        atexit.unregister(self.close)
        self.sequential.close()
