"""Prefix reuse beyond consecutive calls (prefixes.py, the `prefix_cache=MB` setting): with the real
model, prompts sharing a long prefix asked in non-consecutive order give with saved states restored
what they give without, byte for byte (so the identity stays the same); the MB budget bounds what
is kept; a sliding-window model keeps only states that fit its window; the batched decoder leaves
the saved states alone; bad values are messages."""
from __future__ import annotations

import gzip
import json
import threading
from pathlib import Path

import pytest

import backends
import fetch
from backends import llm
from backends import prefixes
from conftest import needs_model

DEMOS = "".join(f"# task: grab cup(id:{i}) in kitchen(id:{i + 50})\ndef task():\nwalk('kitchen(id:{i + 50})')\n"
                f"grab('cup(id:{i})')\n\n" for i in range(6))
HEADER = "from actions import walk <obj>, grab <obj>, open <obj>, close <obj>\n\n" + DEMOS
OTHER = "from action import grab <obj> in <obj>, put <obj> in <obj>\n\n# task goal: on_cup_table(id:9): 1\n"
TWO_LINES = llm.Until("test-two-lines", lambda text: text.count("\n") >= 2)
# (prompt, until): the header's prompts never follow one another, so only a saved state can serve them
CALLS = [(HEADER + "# task: grab milk(id:5) in fridge(id:6)\ndef task():\n", None), (OTHER + "def task():\n", None),
         (HEADER + "# task: grab pear(id:7) in bowl(id:8)\ndef task():\n", None), (OTHER + "# plan:\n", None),
         (HEADER + "# task: grab pear(id:7) in bowl(id:9)\ndef task():\n", TWO_LINES)]


def fields(c: llm.Completion) -> tuple:
    return c.text, c.tokens_in, c.tokens_out, c.finish_reason, c.key


def answers(backend, calls=CALLS, prefilled: list | None = None) -> list[tuple]:
    """The completions of `calls` from an empty context (the backends share one Llama); the prompt
    tokens each call prefilled (its first Llama.eval) go to `prefilled`."""
    llama, evals = backend.llama, []
    llama.reset()
    out = []
    llama.eval = lambda tokens: (evals.append(len(tokens)), type(llama).eval(llama, tokens))[1]
    try:
        for prompt, until in calls:
            start = len(evals)
            out.append(fields(llm.ask(backend, prompt, 24, ("# task:",), None, until)))
            if prefilled is not None:
                prefilled.append(evals[start])
    finally:
        del llama.eval
    return out


@pytest.fixture(scope="module")
def off():
    return llm.LlamaBackend(fetch.DEFAULT_MODEL, threads=1, prefix_cache=0)


@pytest.fixture(scope="module")
def plain(off):
    """CALLS answered without saved states, and the prompt tokens each prefilled."""
    prefilled: list = []
    return answers(off, prefilled=prefilled), prefilled


@needs_model
def test_restored_prefixes_give_the_same_completions_and_identity(off, plain):
    on = llm.LlamaBackend(fetch.DEFAULT_MODEL, threads=1, prefix_cache=64)
    assert on.llama is off.llama
    plain, plain_prefill = plain
    prefill: list = []
    assert answers(on, prefilled=prefill) == plain
    assert all(text.strip() for text, *_ in plain)
    assert on._prefix.restores == 3          # the 3rd, 4th and 5th calls, from the 1st, 2nd and 3rd states
    header = len(on.tokenize(HEADER))
    assert prefill[:2] == plain_prefill[:2] and all(p < 20 for p in (prefill[2], prefill[4]))
    assert plain_prefill[2] > header and plain_prefill[4] > header
    assert (on.identity() == off.identity()) == prefixes.IDENTICAL


@needs_model
def test_a_state_over_the_budget_is_not_kept(plain):
    # 2 MB: a header call's cells (about 300 tokens, 23 KB each) do not fit, the short call's do
    small = llm.LlamaBackend(fetch.DEFAULT_MODEL, threads=1, prefix_cache=2)
    assert answers(small, CALLS[:3]) == plain[0][:3]
    assert small._prefix.restores == 0
    assert len(small._prefix.saved) == 1 and 0 < small._prefix.size() <= 2 * 2**20


@needs_model
def test_a_state_holding_the_window_or_more_is_not_kept(plain):
    full = llm.LlamaBackend(fetch.DEFAULT_MODEL, threads=1, prefix_cache=64)
    assert full._prefix.window == 0                      # SmolLM2 attends to the whole context
    header = len(full.tokenize(HEADER))
    full._prefix.window = header                         # as if it attended within the header's length
    assert answers(full) == plain[0]
    assert full._prefix.restores == 1                    # the 4th call, from the 2nd's state; no header state kept
    assert full._prefix.saved and all(len(held) < header for held, _ in full._prefix.saved.values())


GEMMA = fetch.MODELS["gemma3-270m"]
SHIPPED = Path(__file__).resolve().parents[1] / "data" / "transcripts" / "smollm2-135m+smollm2-135m-mldt.jsonl.gz"


@pytest.mark.model
@pytest.mark.skipif(fetch.verify(GEMMA) is not None, reason="Gemma 3 270M absent: `make model MODEL=gemma3-270m`")
def test_a_sliding_window_model_restores_only_states_that_fit_its_window():
    """Gemma 3 attends within 512 tokens in most layers. A saved state of about 600 tokens, restored
    for a prompt sharing only its first few dozen, answered otherwise than a fresh context (with the
    window check off, this fails on the first pair; so did at least 7 calls of a fine-tuned run of
    1,460). So such states are not kept; a state within the window still serves, and answers as a
    fresh context does."""
    import llama_cpp
    lines = (json.loads(line) for line in gzip.open(SHIPPED, "rt", encoding="utf-8"))
    prompts = [r["prompt"] for r in lines if r.get("type") == "completion" and r["prompt"].startswith("from action")][:12]
    backend = llm.LlamaBackend("gemma3-270m", threads=1, n_ctx=2048, prefix_cache=64)
    llama, cache = backend.llama, backend._prefix
    assert cache.window == 512

    def fresh(prompt: str) -> str:
        llama.reset()
        llama_cpp.llama_memory_clear(llama_cpp.llama_get_memory(llama.ctx), True)
        cache.saved.clear()
        return backend.complete(prompt, 40).text

    for first, then in [(1, 2), (3, 5), (6, 7)]:         # action-level prompts, sharing their header
        expected = fresh(prompts[then])
        long, short = prompts[first] + "".join(prompts), prompts[first] + "\n"
        for earlier, restored in [(long, 0), (short, 1)]:
            fresh(earlier)
            llama.reset()                                # the live context shares nothing: only a saved state could
            before = cache.restores
            assert backend.complete(prompts[then], 40).text == expected
            assert cache.restores - before == restored
            assert (len(backend.tokenize(earlier)) >= cache.window) == (restored == 0)


@needs_model
def test_batched_calls_leave_the_saved_states_alone(off):
    from backends import batched
    batched = batched.BatchedLlamaBackend(fetch.DEFAULT_MODEL, slots=2, threads=1, prefix_cache=64)
    try:
        expected = answers(off, [CALLS[1], CALLS[3]])     # leaves cells in the Llama the saved states are of
        out: list = [None, None]

        def one(index):
            out[index] = fields(batched.complete(CALLS[index * 2 + 1][0], 24, ("# task:",)))

        workers = [threading.Thread(target=one, args=(i,)) for i in range(2)]
        for worker in workers:
            worker.start()
        for worker in workers:
            worker.join()
        assert out == expected
        assert not batched.sequential._prefix.saved
    finally:
        batched.close()


@pytest.mark.parametrize("spec, value, fragment", [
    ("smollm2-135m", -1, "prefix_cache=-1 is not allowed: prefix_cache takes an integer from 0"),
    ("smollm2-135m", True, "prefix_cache=true is not allowed"),
    ("http://127.0.0.1:9/v1", 64, "HTTPBackend does not take prefix_cache"),
])
def test_bad_prefix_cache_settings_are_messages(spec, value, fragment):
    with pytest.raises(llm.LLMError, match=fragment):
        backends.open_backend(spec, prefix_cache=value)
    with pytest.raises(llm.LLMError, match="prefix_cache=-5 is not allowed: prefix_cache takes an integer from 0"):
        llm.LlamaBackend(prefix_cache=-5)
