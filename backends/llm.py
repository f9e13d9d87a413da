"""Model backends: llama.cpp (GGUF, LoRA adapter, grammar) and scripted; the types every backend shares.

Every backend answers `complete(prompt, max_tokens, stop=(), grammar=None) -> Completion` and describes
itself with `identity()`: a JSON-able dict naming the kind, the model and its sha256, the adapter and its
sha256, and every generation setting. A completion's `key` is the sha256 of (identity, prompt, max_tokens,
stop, grammar); the transcript store (transcripts.py) records completions under that key and replays them,
which is how `make reproduce` rebuilds tables without running a model. `SETTINGS` is the one table of
the settings' ranges, which every backend's constructor checks (`checked`); opening.py opens a backend
by name. This module knows nothing of VirtualHome; llama_cpp is imported only when a llama.cpp model
is opened.

Decoding is greedy (temperature 0) with the seed passed on every call, so an answer does not depend on
the calls before it. `repeat_penalty` (default 1.0) applies llama.cpp's penalty; to mimic Hugging Face's
`repetition_penalty`, which covers the whole context, the prompt tokens are fed to the penalty sampler
too (llama-cpp-python feeds only generated ones) and `penalty_last_n=-1` covers the whole context.
"""
from __future__ import annotations

import atexit
import codecs
import collections
import contextlib
import ctypes
import functools
import inspect
import json
import math
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import fetch
import kit
from backends import prefixes
from backends import runaway
from backends.grammar import GrammarError

DEFAULT_N_CTX = 8192          # SmolLM2's training context; MLDT prompts with demos run 1-3k tokens


class LLMError(RuntimeError):
    """A backend could not answer; the message says what is wrong and what to do."""


class ModelError(LLMError):
    """A model or adapter file is missing, corrupt, or the adapter does not fit the model."""


class PromptTooLong(LLMError):
    """The prompt does not fit the context window. Planners let it propagate; evaluate.py records it."""

    def __init__(self, tokens: int, n_ctx: int, detail: str = ""):
        self.tokens, self.n_ctx = tokens, n_ctx
        super().__init__(detail or f"the prompt has {tokens} tokens but the context window holds {n_ctx} "
                                   "(with room for at least one generated token); use fewer demos or a larger n_ctx")


class TranscriptMissing(LLMError):
    """Replay found no recorded completion for a call and no live fallback was asked for."""


class TranscriptError(LLMError):
    """A transcript file is not readable as one (wrong format, corrupt record)."""


@dataclass(frozen=True)
class Until:
    """Stop generating once the text so far is enough: `check(text)` is asked at every newline the
    model writes, and the first time it says True the completion ends there (the newline kept,
    finish_reason "decided"). Decoding is greedy, so the text is exactly the start of the full
    completion. `name` identifies the check and everything it depends on; it is part of the
    transcript key, so a cut completion is never mistaken for a full one or for another cut.
    `earlier` names older checks over the same completions (a rule set's options changed, say): a
    replay may re-cut what they recorded (transcripts.ReplayBackend), since every recorded cut is the
    start of the same greedy text."""
    name: str
    check: Callable[[str], bool]
    earlier: tuple[str, ...] = ()


def cut_when_decided(text: str, until: "Until", start: int = 0) -> str | None:
    """The start of `text` up to the first newline (at or after `start`) after which `until.check`
    holds, else None."""
    at = text.find("\n", start)
    while at >= 0:
        if until.check(text[:at + 1]):
            return text[:at + 1]
        at = text.find("\n", at + 1)
    return None


@dataclass(frozen=True)
class Completion:
    text: str
    tokens_in: int
    tokens_out: int
    seconds: float
    finish_reason: str
    key: str | None = None


# ----------------------------------------------------------------------------------------------------
# settings

MAX_N_CTX = 131072   # SmolLM2 has 8192; far more only fails to allocate the KV cache, which looks like a bad model
_INT, _NUMBER, _TEXT = "an integer", "a number", "a string"
_LOOP = runaway.SETTING
# Backend setting -> (kind, lowest, highest, refused value or None); None bounds are open. Every
# backend's constructor checks its arguments against this one table (`checked`), and open_backend
# the settings that reach no constructor; null passes where the constructor's default is null.
SETTINGS = {
    "n_ctx": (_INT, 16, MAX_N_CTX, None), "n_batch": (_INT, 1, MAX_N_CTX, None),
    "threads": (_INT, 1, 1024, None), "threads_batch": (_INT, 1, 1024, None),
    "temperature": (_NUMBER, 0, 100, None), "top_k": (_INT, 0, None, None), "top_p": (_NUMBER, 0, 1, None),
    "min_p": (_NUMBER, 0, 1, None), "repeat_penalty": (_NUMBER, 0.01, 100, None),
    "penalty_last_n": (_INT, -1, None, 0),          # -1: the whole context; 0 would penalise nothing
    "seed": (_INT, 0, 2**32 - 1, None), "adapter_scale": (_NUMBER, -100, 100, None),
    "timeout": (_NUMBER, 0.001, None, None), "retries": (_INT, 0, 100, None), "backoff": (_NUMBER, 0, None, None),
    "max_backoff": (_NUMBER, 0, None, None), "parallel": (_INT, 1, 256, None),
    "prefix_cache": (_INT, 0, 1048576, None), "loop_stop": (_LOOP, None, None, None),
    **{name: (_TEXT, None, None, None) for name in (
        "model", "adapter", "api", "api_key_env", "model_sha256", "expected_sha256", "record", "live",
        "dialect", "adapter_sha256")},
}


def check_setting(name: str, value: Any, null_ok: bool = False) -> None:
    """An LLMError naming the setting and what it takes, unless `value` fits SETTINGS[name]."""
    if name not in SETTINGS or (value is None and null_ok):
        return
    kind, low, high, refused = SETTINGS[name]
    if kind == _TEXT:
        fits = isinstance(value, (str, os.PathLike)) and str(value) != ""
        allowed = "a non-empty string"
    elif kind == _LOOP:
        fits, allowed = runaway.is_setting(value), _LOOP
    else:
        fits = isinstance(value, (int, float) if kind == _NUMBER else int) and not isinstance(value, bool) \
            and math.isfinite(value) and (low is None or value >= low) and (high is None or value <= high) \
            and value != refused
        allowed = f"{kind} " + (f"from {low} to {high}" if high is not None else f"of at least {low}") \
            + (f" other than {refused}" if refused is not None else "")
    if not fits:
        raise LLMError(f"setting {name}={json.dumps(value, default=str)} is not allowed: {name} takes {allowed}"
                       + (" (or null for the default)" if null_ok else ""))


def checked(init: Callable) -> Callable:
    """A backend's `__init__` that first checks each argument it is given against SETTINGS."""
    signature = inspect.signature(init)

    @functools.wraps(init)
    def check_then_init(self, *args, **kwargs):
        for name, value in signature.bind(self, *args, **kwargs).arguments.items():
            if name in SETTINGS:
                check_setting(name, value, null_ok=signature.parameters[name].default is None)
        init(self, *args, **kwargs)
    return check_then_init


# ----------------------------------------------------------------------------------------------------
# keys, checksums

def transcript_key(identity: Mapping, prompt: str, max_tokens: int, stop: Sequence[str] = (),
                   grammar: str | None = None, until: Until | None = None) -> str:
    """The sha256 naming one completion: backend identity, prompt and every request parameter
    (`until` only when given, so the keys of full completions are what they always were)."""
    request = {"identity": dict(identity), "prompt": prompt, "max_tokens": int(max_tokens),
               "stop": list(stop), "grammar": grammar}
    if until is not None:
        request["until"] = until.name
    return kit.sha256_json(request)


@functools.lru_cache(maxsize=64)
def _sha256_cached(path: str, size: int, mtime_ns: int) -> str:
    return kit.sha256_file(Path(path))


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 of a file, computed once per process for a given (path, size, mtime)."""
    stat = os.stat(path)
    return _sha256_cached(str(Path(path).resolve()), stat.st_size, stat.st_mtime_ns)


def default_threads() -> int:
    """Threads for llama.cpp: 1 on a 2-CPU machine, else half the logical CPUs (the physical cores).

    Measured on 2 vCPUs shared with other work (bench/bench_llm.py): 2 threads made calls 5 to 20
    times slower than 1, because each thread waits for the other at every barrier; on an idle
    machine they gain little (notes: prefill +10 %, decode up to 1.5x).
    """
    cpus = os.cpu_count() or 1
    return 1 if cpus <= 2 else cpus // 2


def _cut_at_stop(text: str, stop: Sequence[str]) -> str:
    cuts = [text.find(s) for s in stop if s and s in text]
    return text[:min(cuts)] if cuts else text


class Backend:
    """What every backend offers; subclasses set `_identity` and implement `complete`."""

    _identity: dict

    def identity(self) -> dict:
        return json.loads(json.dumps(self._identity))      # a deep copy callers may keep

    def key(self, prompt: str, max_tokens: int, stop: Sequence[str] = (), grammar: str | None = None,
            until: Until | None = None) -> str:
        return transcript_key(self._identity, prompt, max_tokens, stop, grammar, until)

    def complete(self, prompt: str, max_tokens: int, stop: Sequence[str] = (),
                 grammar: str | None = None, until: Until | None = None) -> Completion:
        raise NotImplementedError

    def close(self) -> None:
        """Release what the backend holds (nothing by default)."""


# ----------------------------------------------------------------------------------------------------
# scripted

class ScriptedBackend(Backend):
    """Answers from a function or a prompt -> text mapping (`default` when a prompt is not in it).

    Stop sequences cut the answer as they would a model's; token counts are whitespace word counts.
    `.calls` lists the prompts asked, in order.
    """

    def __init__(self, answer: Callable[[str], str] | Mapping[str, str], default: str = ""):
        self._answer, self._default = answer, default
        self._identity = {"kind": "scripted"}
        self.calls: list[str] = []

    def complete(self, prompt, max_tokens, stop=(), grammar=None, until=None):
        self.calls.append(prompt)
        if callable(self._answer):
            text = self._answer(prompt)
        else:
            text = self._answer.get(prompt, self._default)
        text, reason = _cut_at_stop(str(text), stop), "stop"
        if until is not None and (cut := cut_when_decided(text, until)) is not None:
            text, reason = cut, "decided"
        return Completion(text, len(prompt.split()), len(text.split()), 0.0, reason,
                          self.key(prompt, max_tokens, stop, grammar, until))


# ----------------------------------------------------------------------------------------------------
# llama.cpp

_LLAMAS: dict[tuple, Any] = {}                   # one Llama per model configuration and process
_LOG = collections.deque(maxlen=30)              # llama.cpp's recent warnings and errors, for messages
_LOG_SINK = None


def _silence_llama_logging() -> None:
    """Route llama.cpp's log into `_LOG` (warnings and errors only) instead of stderr."""
    global _LOG_SINK
    if _LOG_SINK is not None:
        return
    import llama_cpp

    state = {"keep": False}

    @llama_cpp.llama_log_callback
    def sink(level, text, user_data):
        if level != 5:                           # ggml: 3 warn, 4 error, 5 continues the previous line
            state["keep"] = level in (3, 4)
        if state["keep"]:
            _LOG.append(text.decode("utf-8", "replace"))

    _LOG_SINK = sink                             # keep a reference: C holds only the pointer
    llama_cpp.llama_log_set(sink, ctypes.c_void_p(0))


def _close_all() -> None:
    """Free the cached models at exit, while llama_cpp still exists (its __del__ fails later)."""
    while _LLAMAS:
        _LLAMAS.popitem()[1].close()


def _recent_log() -> str:
    text = "".join(_LOG).strip()
    _LOG.clear()
    return f"\nllama.cpp said: {text[-1500:]}" if text else ""


@contextlib.contextmanager
def _captured_stderr():
    """Collect what C code writes to file descriptor 2 meanwhile (the list gets one string)."""
    said: list[str] = []
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield said
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            said.append(sink.read().decode("utf-8", "replace"))


_PARAMS_LOCK = threading.Lock()


@contextlib.contextmanager
def _model_params(repack: bool):
    """Load a model with llama.cpp's weight repacking on or off. llama-cpp-python 0.3.36's `Llama`
    takes no argument for `use_extra_bufts`: it fills its model parameters from
    `llama_model_default_params()`, so that function is wrapped while the model loads."""
    if repack:
        yield
        return
    import llama_cpp.llama as module

    with _PARAMS_LOCK:
        default = module.llama_cpp.llama_model_default_params

        def without_repack():
            params = default()
            params.use_extra_bufts = False
            return params
        module.llama_cpp.llama_model_default_params = without_repack
        try:
            yield
        finally:
            module.llama_cpp.llama_model_default_params = default


def _check_gguf(path: Path, what: str, hint: str) -> None:
    if not path.is_file():
        raise ModelError(f"{what} {path} not found.{hint}")
    with open(path, "rb") as handle:
        magic = handle.read(4)
    if magic != b"GGUF":
        raise ModelError(f"{what} {path} is not a GGUF file (it starts with {magic!r}).{hint}")


def _resolve_model(model: str | os.PathLike, expected_sha256: str | None) -> tuple[Path, str | None, str]:
    """(path, expected sha256, hint for error messages) for an alias or a path."""
    name = str(model)
    if name in fetch.MODELS:
        entry = fetch.MODELS[name]
        return entry.path, expected_sha256 or entry.sha256, f" Run {fetch.fetch_command(name)}."
    return Path(name).expanduser(), expected_sha256, " Pass an existing .gguf path or one of: " + \
        ", ".join(sorted(fetch.MODELS)) + "."


class LlamaBackend(Backend):
    """A GGUF model (optionally with a GGUF LoRA adapter) through llama-cpp-python.

    `model` is an alias from fetch.MODELS (its sha256 is checked) or a path. `threads` is used for
    decoding and `threads_batch` for prompt processing (default: `default_threads()`, and
    threads_batch follows threads). Thread counts and n_batch do not change greedy outputs, so they
    are not part of the identity; nor does `prefix_cache` (MB of saved KV states restored by prefix,
    prefixes.py; 0 turns it off), measured byte-identical. A registry model whose entry turns
    weight repacking off (Gemma 3, `fetch.ModelFile.repack`; found by sha256, so a path works too)
    is loaded without it and says so in its identity (`repack: false`). `loop_stop`: the runaway
    stop (runaway.py), True for the registry model's rule (`fetch.ModelFile.loop_stop`; runaway.RULE
    for a model not in it), a name of runaway.RULES for that rule, False off.
    """

    @checked
    def __init__(self, model: str | os.PathLike = fetch.DEFAULT_MODEL, adapter: str | os.PathLike | None = None,
                 adapter_scale: float = 1.0, n_ctx: int = DEFAULT_N_CTX, threads: int | None = None,
                 threads_batch: int | None = None, n_batch: int = 512, temperature: float = 0.0,
                 top_k: int = 40, top_p: float = 0.95, min_p: float = 0.05, repeat_penalty: float = 1.0,
                 penalty_last_n: int = -1, seed: int = 0, expected_sha256: str | None = None,
                 loop_stop: bool | str = True, prefix_cache: int = prefixes.DEFAULT_MB):
        path, expected, hint = _resolve_model(model, expected_sha256)
        _check_gguf(path, "model file", hint)
        sha = file_sha256(path)
        if expected and sha != expected:
            raise ModelError(f"model file {path} has sha256 {sha}, expected {expected}: it is corrupt, "
                             f"truncated or another file. Delete it and fetch it again.{hint}")
        adapter_path = adapter_sha = None
        if adapter is not None:
            adapter_path = Path(adapter).expanduser()
            _check_gguf(adapter_path, "adapter file", " Pass the path of a GGUF LoRA adapter (see tune.py).")
            adapter_sha = file_sha256(adapter_path)
        self.threads = max(1, threads or default_threads())
        self.threads_batch = max(1, threads_batch or self.threads)
        self.model_path, self.adapter_path = path, adapter_path
        self.n_ctx, self.seed = int(n_ctx), int(seed)
        self.sampling = {"temperature": float(temperature), "top_k": int(top_k), "top_p": float(top_p),
                         "min_p": float(min_p), "repeat_penalty": float(repeat_penalty)}
        self.penalty_last_n = int(penalty_last_n)
        self._identity = {
            "kind": "llama.cpp", "model": path.name, "model_sha256": sha,
            "adapter": adapter_path.name if adapter_path else None, "adapter_sha256": adapter_sha,
            "adapter_scale": float(adapter_scale) if adapter_path else None,
            "n_ctx": self.n_ctx, **self.sampling, "penalty_last_n": self.penalty_last_n, "seed": self.seed,
        }
        registered = next((m for m in fetch.MODELS.values() if m.sha256 == sha), None)
        self.repack = registered.repack if registered else True
        if not self.repack:                # absent when on: llama.cpp's default, every shipped SmolLM2 run
            self._identity["repack"] = False
        model_rule = registered.loop_stop if registered else runaway.RULE
        self.loop_stop = model_rule if loop_stop is True else loop_stop or None
        if self.loop_stop:                 # absent when off: the identities recorded before it existed
            self._identity["loop_stop"] = self.loop_stop
        self.llama = self._load(path, adapter_path, float(adapter_scale), int(n_batch))
        self._grammars: dict[str, Any] = {}
        # saved KV states restored by prefix (prefixes.py); in the identity only if they could change answers
        self._prefix = prefixes.PrefixCache(self.llama, prefix_cache) if prefix_cache else None
        if prefix_cache and not prefixes.IDENTICAL:
            self._identity["prefix_cache"] = prefix_cache

    def _load(self, path: Path, adapter: Path | None, scale: float, n_batch: int):
        load_key = (str(path.resolve()), str(adapter.resolve()) if adapter else None, scale, self.n_ctx,
                    self.threads, self.threads_batch, n_batch, self.repack)
        if load_key in _LLAMAS:
            return _LLAMAS[load_key]
        try:
            import llama_cpp  # noqa: F401
        except ImportError:
            raise ModelError("llama-cpp-python is not installed here (a grading install leaves it out): "
                             "`make install` in the kit's folder installs it (docs/grading.md)") from None
        _silence_llama_logging()
        from llama_cpp import Llama
        _LOG.clear()
        try:
            with _model_params(repack=self.repack):
                llama = Llama(model_path=str(path), lora_path=str(adapter) if adapter else None, lora_scale=scale,
                              n_ctx=self.n_ctx, n_batch=min(n_batch, self.n_ctx), n_threads=self.threads,
                              n_threads_batch=self.threads_batch, seed=self.seed, verbose=False)
        except (ValueError, RuntimeError) as err:
            if adapter and "LoRA" in str(err):
                raise ModelError(f"adapter {adapter} does not fit model {path.name} (another base model, "
                                 f"architecture or shape; train it on this model with tune.py).{_recent_log()}") from None
            raise ModelError(f"llama.cpp could not load {path}: it is corrupt, truncated or of an "
                             f"unsupported architecture, or its context of n_ctx={self.n_ctx} tokens does not fit "
                             f"in memory (try a smaller n_ctx).{_recent_log()}") from None
        if adapter and not llama._lora_adapter:
            # llama-cpp-python 0.3.36 tests the adapter pointer against None, so a NULL one (an adapter
            # llama.cpp refused) passes silently and the base model runs alone. Catch it here.
            reason = _recent_log()
            llama.close()
            raise ModelError(f"adapter {adapter} does not fit model {path.name} (made for another base model, "
                             f"architecture or shape; train it on this model with tune.py).{reason}")
        if not _LLAMAS:
            atexit.register(_close_all)
        _LLAMAS[load_key] = llama
        return llama

    def tokenize(self, text: str) -> list[int]:
        """The prompt tokens exactly as a completion sees them (BOS included where the model wants it)."""
        return self.llama.tokenize(text.encode("utf-8"), add_bos=True, special=True)

    def _grammar(self, text: str):
        """A LlamaGrammar for `text`, checked with llama.cpp's own parser (a bad one would crash it)."""
        if text not in self._grammars:
            import llama_cpp
            with _captured_stderr() as said:       # llama.cpp prints parse errors straight to fd 2
                probe = llama_cpp.llama_sampler_init_grammar(self.llama._model.vocab, text.encode("utf-8"), b"root")
            if not probe:
                reason = said[0].split("\n\n")[0].strip() if said else ""
                raise GrammarError(f"llama.cpp rejected the grammar ({reason or 'no reason given'}); rule names "
                                   f"may hold only letters, digits and '-'. Grammar:\n{text[:2000]}")
            llama_cpp.llama_sampler_free(probe)
            if len(self._grammars) >= 256:
                self._grammars.clear()
            self._grammars[text] = llama_cpp.LlamaGrammar.from_string(text, verbose=False)
        return self._grammars[text]

    def _penalised_sampler(self, history: list[int], **kwargs):
        """llama-cpp-python's sampler chain, with the prompt tokens fed to the penalty (as HF does)."""
        import llama_cpp
        from llama_cpp import _internals
        llama = self.llama
        last_n = llama.n_ctx() if self.penalty_last_n < 0 else self.penalty_last_n
        chain = _internals.LlamaSampler()
        penalties = llama_cpp.llama_sampler_init_penalties(llama.n_vocab(), last_n, kwargs["repeat_penalty"], 0.0, 0.0)
        for token in history[-last_n:]:
            llama_cpp.llama_sampler_accept(penalties, token)
        llama_cpp.llama_sampler_chain_add(chain.sampler, penalties)
        if kwargs.get("grammar") is not None:
            chain.add_grammar(llama._model, kwargs["grammar"])
        if kwargs["temp"] == 0.0:
            chain.add_greedy()
        else:
            chain.add_top_k(kwargs["top_k"])
            chain.add_top_p(kwargs["top_p"], 1)
            chain.add_min_p(kwargs["min_p"], 1)
            chain.add_temp(kwargs["temp"])
            chain.add_dist(llama._seed)
        return chain

    def complete(self, prompt, max_tokens, stop=(), grammar=None, until=None):
        if max_tokens < 1:
            raise LLMError(f"max_tokens must be >= 1, got {max_tokens}")
        start = time.perf_counter()
        key = self.key(prompt, max_tokens, stop, grammar, until)
        tokens = self.tokenize(prompt)
        if len(tokens) >= self.n_ctx:
            raise PromptTooLong(len(tokens), self.n_ctx)
        compiled = self._grammar(grammar) if grammar else None
        llama = self.llama
        if self.sampling["repeat_penalty"] != 1.0:
            llama._init_sampler = functools.partial(self._penalised_sampler, tokens)
        request = dict(max_tokens=max_tokens, stop=list(stop), seed=self.seed, grammar=compiled,
                       temperature=self.sampling["temperature"], top_k=self.sampling["top_k"],
                       top_p=self.sampling["top_p"], min_p=self.sampling["min_p"],
                       repeat_penalty=self.sampling["repeat_penalty"])
        if self._prefix is not None:
            self._prefix.restore(tokens)
        try:
            if until is not None:
                text, reason = self._stream(tokens, request, until)
                done = len(self.llama.tokenize(text.encode("utf-8"), add_bos=False)) if text else 0
                return Completion(text, len(tokens), done, time.perf_counter() - start, reason, key)
            if self.loop_stop:
                from llama_cpp import StoppingCriteriaList
                request["stopping_criteria"] = StoppingCriteriaList([self._loop_seen(len(tokens), stop)])
            out = llama.create_completion(tokens, **request)
        finally:
            llama.__dict__.pop("_init_sampler", None)
            if self._prefix is not None:
                self._prefix.save()
        choice, usage = out["choices"][0], out["usage"]
        text, reason = choice["text"], choice["finish_reason"] or "stop"
        if self.loop_stop and (end := runaway.loop_end(text, self.loop_stop)) is not None:
            text, reason = text[:end], "loop"
        return Completion(text, usage["prompt_tokens"], usage["completion_tokens"],
                          time.perf_counter() - start, reason, key)

    def _loop_seen(self, prompt_tokens: int, stop: Sequence[str]) -> Callable:
        """A llama-cpp-python stopping criterion that ends generation once the text so far holds a
        loop (runaway.py) whose end no stop sequence can still come before: it fires only when the
        loop ends at least one stop sequence's length before the end of the text, and no stop
        sequence lies in between. `complete` then cuts the text where the loop ends, which is exactly
        where the rule cuts the full completion (the text is a prefix of it)."""
        watch, decoder = runaway.LoopWatch(self.loop_stop), codecs.getincrementaldecoder("utf-8")(errors="ignore")
        state = {"seen": prompt_tokens, "text": ""}
        margin = max((len(s) for s in stop), default=1) - 1

        def criterion(input_ids, logits) -> bool:
            new = [int(token) for token in input_ids[state["seen"]:]]
            state["seen"] = len(input_ids)
            piece = decoder.decode(self.llama.detokenize(new)) if new else ""
            state["text"] += piece
            end = watch.feed(piece)
            text = state["text"]
            return end is not None and end + margin <= len(text) and _cut_at_stop(text[:end + margin], stop) == \
                text[:end + margin]
        return criterion

    def _stream(self, tokens: list[int], request: dict, until: Until | None) -> tuple[str, str]:
        """Stream the completion and stop at the first newline after which `until` holds, or where
        the runaway rule first sees a loop (with `loop_stop`), whichever comes first. The streamed
        pieces join to the text a plain call returns (llama-cpp-python holds back what could begin a
        stop sequence), so the cut is the one `cut_when_decided` and `runaway.loop_end` find in it."""
        stream = self.llama.create_completion(tokens, stream=True, **request)
        watch = runaway.LoopWatch(self.loop_stop) if self.loop_stop else None
        text, reason, checked = "", "stop", 0
        try:
            for chunk in stream:
                choice = chunk["choices"][0]
                text += choice["text"]
                reason = choice.get("finish_reason") or reason
                decided = cut_when_decided(text, until, checked) if until is not None else None
                loop = watch.feed(choice["text"]) if watch is not None else None
                if decided is not None and (loop is None or len(decided) <= loop):
                    return decided, "decided"
                if loop is not None:
                    return text[:loop], "loop"
                checked = text.rfind("\n") + 1
        finally:
            stream.close()
        return text, reason

    def close(self):
        self._prefix = None
        for load_key, llama in list(_LLAMAS.items()):
            if llama is self.llama:
                del _LLAMAS[load_key]
                llama.close()


def ask(backend: Backend, prompt, max_tokens, stop=(), grammar=None, until=None) -> Completion:
    """`backend.complete`, passing `until` only when there is one (backends written before it existed
    take four arguments)."""
    if until is None:
        return backend.complete(prompt, max_tokens, stop, grammar)
    return backend.complete(prompt, max_tokens, stop, grammar, until=until)
