"""Tests of llm.py: keys, the scripted backend, the transcript store (kill safety included), the
llama.cpp backend on the real default model (adapters, penalty, grammar, errors); the HTTP backend's
are in test_http.py."""
from __future__ import annotations

import gzip
import hashlib
import json
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import backends  # noqa: E402
import fetch  # noqa: E402
import gguf_lora  # noqa: E402
import kit  # noqa: E402
from backends import batched, llm, remote  # noqa: E402
from backends import transcripts  # noqa: E402
from conftest import MODEL, needs_model  # noqa: E402

N_CTX = 2048

PROMPT = textwrap.dedent("""\
    from actions import walk <obj>, grab <obj>, switchon <obj>, open <obj>, close <obj>, putin <obj> <obj>, putback <obj> <obj>

    # task: grab plate(id:333) in kitchencabinet(id:131)
    def task():
        walk('kitchencabinet(id:131)')
        open('kitchencabinet(id:131)')
        grab('plate(id:333)')
        close('kitchencabinet(id:131)')

    # task: grab milk(id:401) in fridge(id:140)
    def task():
    """)


# ----------------------------------------------------------------------------------------------------
# keys and the scripted backend

def test_key_changes_with_every_part_and_is_stable():
    ident = {"kind": "x", "model_sha256": "a", "seed": 0}
    base = llm.transcript_key(ident, "p", 8, ("\n",), None)
    assert base == llm.transcript_key(dict(reversed(list(ident.items()))), "p", 8, ["\n"], None)
    variants = [({**ident, "seed": 1}, "p", 8, ("\n",), None), (ident, "q", 8, ("\n",), None),
                (ident, "p", 9, ("\n",), None), (ident, "p", 8, (), None), (ident, "p", 8, ("\n",), "root ::= \"a\"")]
    keys = {llm.transcript_key(*v) for v in variants}
    assert len(keys) == len(variants) and base not in keys


def test_a_key_hashes_the_request_as_kit_canonical_json_writes_it():
    request = '{"grammar":null,"identity":{"kind":"x","note":"é"},"max_tokens":8,"prompt":"p","stop":["\\n"]}'
    assert kit.canonical_json({"prompt": "p", "identity": {"note": "é", "kind": "x"}, "max_tokens": 8,
                               "stop": ["\n"], "grammar": None}) == request
    assert llm.transcript_key({"kind": "x", "note": "é"}, "p", 8, ("\n",)) == \
        hashlib.sha256(request.encode("utf-8")).hexdigest() == kit.sha256_json(json.loads(request))


def test_scripted_backend_answers_records_and_cuts_at_stop():
    backend = llm.ScriptedBackend({"a": "one two\n\nthree"}, default="none")
    first = backend.complete("a", 16, stop=["\n\n"])
    assert (first.text, first.finish_reason, first.tokens_out) == ("one two", "stop", 2)
    assert backend.complete("b", 16).text == "none"
    assert backend.calls == ["a", "b"]
    assert first.key == backend.key("a", 16, ["\n\n"])
    echo = llm.ScriptedBackend(lambda prompt: prompt.upper())
    assert echo.complete("hi there", 4).text == "HI THERE"


# ----------------------------------------------------------------------------------------------------
# transcripts

def _record_some(path: Path, n: int, identity_seed: int = 0) -> list[llm.Completion]:
    inner = llm.ScriptedBackend(lambda p: f"answer to {p} " * 3)
    inner._identity = {"kind": "scripted", "seed": identity_seed}
    recorder = transcripts.RecordingBackend(inner, transcripts.TranscriptStore(path))
    return [recorder.complete(f"prompt {i}", 32, ["\n\n"]) for i in range(n)]


def test_record_then_replay_gives_the_same_completions(tmp_path):
    path = tmp_path / "t.jsonl.gz"
    recorded = _record_some(path, 20)
    replay = backends.open_backend(f"replay:{path}")
    assert [replay.complete(f"prompt {i}", 32, ["\n\n"]) for i in range(20)] == recorded
    # it is also plain multi-member gzip JSONL
    lines = [json.loads(line) for line in gzip.decompress(path.read_bytes()).splitlines()]
    assert [line["type"] for line in lines] == ["identity"] + ["completion"] * 20
    assert [line["text"] for line in lines[1:]] == [c.text for c in recorded]


def test_transcripts_command_summarises_a_store_and_refuses_a_missing_file(tmp_path, capsys):
    import cli
    path = tmp_path / "t.jsonl.gz"
    _record_some(path, 3)
    assert cli.main(["transcripts", str(path)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{path}: 3 completions, 1 backend(s)\n")
    assert '"kind": "scripted"' in out
    assert cli.main(["transcripts", str(tmp_path / "typo.jsonl.gz")]) == 1
    captured = capsys.readouterr()
    assert "no such transcript file" in captured.err and captured.out == ""
    assert not (tmp_path / "typo.jsonl.gz").exists()


@pytest.mark.parametrize("argv, code, fragment", [
    (["complete", "hi", "--set", "threads"], 2, "write NAME=VALUE"),
    (["complete", "hi", "--grammar", "absent.gbnf"], 2, "cannot read the grammar file absent.gbnf"),
    pytest.param(["complete", "hi", "--grammar", "bad.gbnf"], 1, "rejected the grammar",   # the real default model
                 marks=needs_model),
])
def test_complete_command_errors_are_messages(tmp_path, monkeypatch, capsys, argv, code, fragment):
    import cli
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bad.gbnf").write_text("root ::= (")
    assert cli.main(argv) == code
    captured = capsys.readouterr()
    assert captured.err.startswith("error: ") and fragment in captured.err and captured.out == ""


def test_replay_miss_is_a_clear_error_unless_live(tmp_path):
    path = tmp_path / "t.jsonl.gz"
    _record_some(path, 2)
    replay = backends.open_backend(f"replay:{path}")
    with pytest.raises(llm.TranscriptMissing, match="live=SPEC"):
        replay.complete("prompt 2", 32, ["\n\n"])
    with pytest.raises(llm.TranscriptMissing):                 # another max_tokens is another key
        replay.complete("prompt 1", 33, ["\n\n"])
    live = llm.ScriptedBackend(lambda p: "live " + p)
    store = transcripts.TranscriptStore(path)
    both = transcripts.ReplayBackend(store, fallback=transcripts.RecordingBackend(live, store))
    assert both.complete("new", 8).text == "live new"
    assert live.calls == ["new"]
    assert both.complete("new", 8).text == "live new" and live.calls == ["new"]   # now replayed
    assert transcripts.TranscriptStore(path).get(both.key("new", 8))["text"] == "live new"


@needs_model
def test_prompt_too_long_is_recorded_and_replayed(tmp_path):
    small = backends.open_backend("smollm2-135m", n_ctx=32)              # the real model, a tiny context
    long_prompt = "walk to the kitchen and open the fridge, " * 8
    path = tmp_path / "t.jsonl.gz"
    recorder = transcripts.RecordingBackend(small, transcripts.TranscriptStore(path))
    with pytest.raises(llm.PromptTooLong) as live:
        recorder.complete(long_prompt, 8)
    assert live.value.n_ctx == 32 and live.value.tokens == len(small.tokenize(long_prompt)) > 32
    short = recorder.complete("# task:", 4)
    replay = backends.open_backend(f"replay:{path}")
    with pytest.raises(llm.PromptTooLong, match="holds 32") as caught:
        replay.complete(long_prompt, 8)
    assert (caught.value.tokens, caught.value.n_ctx) == (live.value.tokens, 32)
    assert replay.complete("# task:", 4).text == short.text


def test_replay_picks_among_recorded_backends(tmp_path):
    path = tmp_path / "t.jsonl.gz"
    _record_some(path, 1, identity_seed=0)
    _record_some(path, 1, identity_seed=1)
    with pytest.raises(llm.TranscriptError, match="2 recorded backends match"):
        backends.open_backend(f"replay:{path}")
    assert backends.open_backend(f"replay:{path}", seed=1).identity() == {"kind": "scripted", "seed": 1}
    with pytest.raises(llm.TranscriptError, match="no recorded completions"):
        backends.open_backend(f"replay:{tmp_path / 'absent.jsonl.gz'}")


def test_a_replay_takes_the_identity_a_live_run_with_the_same_settings_would_have(tmp_path):
    """A store holding a row with the runaway stop and without it, and one at repeat_penalty 1.1: no
    setting picks the live default (1.0, the stop on); a remaining choice names the settings that differ."""
    store = transcripts.TranscriptStore(tmp_path / "t.jsonl.gz")
    base = {"kind": "llama.cpp", "model": "m.gguf", "model_sha256": "d" * 64, "repeat_penalty": 1.0, "seed": 0}
    for ident in (base, {**base, "loop_stop": "loop-v1"}, {**base, "repeat_penalty": 1.1}):
        store.add_identity(ident)
    assert backends.open_backend(f"replay:{store.path}").identity() == {**base, "loop_stop": "loop-v1"}
    assert backends.open_backend(f"replay:{store.path}", loop_stop=False).identity() == base
    assert backends.open_backend(f"replay:{store.path}", repeat_penalty=1.1).identity() == \
        {**base, "repeat_penalty": 1.1, "loop_stop": "loop-v1"}
    assert backends.open_backend(f"replay:{store.path}", loop_stop="loop-v2").identity() == {**base, "loop_stop": "loop-v2"}
    store.add_identity({**base, "model": "n.gguf"})
    with pytest.raises(llm.TranscriptError, match="2 recorded backends match .*they differ in model: \"m.gguf\", "
                                                  "\"n.gguf\": pass one of these settings"):
        backends.open_backend(f"replay:{store.path}")


def test_a_cut_at_any_byte_keeps_every_whole_record(tmp_path):
    path = tmp_path / "t.jsonl.gz"
    recorded = _record_some(path, 3)
    data = path.read_bytes()
    whole = transcripts.TranscriptStore(path)
    ends = sorted(offset + size for offset, size in whole._index.values())
    for cut in range(ends[0] - 3, len(data)):                  # every byte of the last two records
        path.write_bytes(data[:cut])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            store = transcripts.TranscriptStore(path)
        kept = sum(end <= cut for end in ends)
        assert len(store) == kept
        assert bool(caught) == (cut not in ends)
    path.write_bytes(data[:ends[1] + 7])                        # a torn third record ...
    with pytest.warns(UserWarning, match="cut-off last record"):
        store = transcripts.TranscriptStore(path)
    store.add("ab" * 32, "00" * 32, "p", 1, (), None, recorded[2])    # ... is cut off before appending
    reread = transcripts.TranscriptStore(path)
    assert reread.torn_bytes == 0 and len(reread) == 3
    assert reread.get("ab" * 32)["text"] == recorded[2].text


def test_a_killed_writer_leaves_a_readable_file(tmp_path):
    path = tmp_path / "t.jsonl.gz"
    writer = textwrap.dedent(f"""
        import sys; sys.path.insert(0, {str(ROOT)!r})
        from backends import llm, transcripts
        store = transcripts.TranscriptStore({str(path)!r})
        backend = transcripts.RecordingBackend(llm.ScriptedBackend(lambda p: p * 200), store)
        i = 0
        while True:
            backend.complete(f"prompt {{i}} ", 8); i += 1
            if i == 50: print("ready", flush=True)
        """)
    proc = subprocess.Popen([sys.executable, "-c", writer], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        store = transcripts.TranscriptStore(path)
    assert len(store) >= 50
    for key in store.keys():
        record = store.get(key)
        assert record["text"] == record["prompt"] * 200


def test_a_foreign_file_is_refused(tmp_path):
    path = tmp_path / "t.jsonl.gz"
    path.write_bytes(gzip.compress(b'{"a": 1}\n'))
    with pytest.raises(llm.TranscriptError, match="not a kit transcript"):
        transcripts.TranscriptStore(path)


def test_open_backend_rejects_unknown_specs_and_settings():
    with pytest.raises(llm.LLMError, match="unknown backend"):
        backends.open_backend("no-such-model")
    with pytest.raises(llm.LLMError, match="does not take colour"):
        backends.open_backend("http://127.0.0.1:9/v1", model="m", colour="red")


@pytest.mark.parametrize("name, value, allowed", [
    ("penalty_last_n", 0, "an integer of at least -1 other than 0"),
    ("repeat_penalty", 0.001, "a number from 0.01 to 100"),
    ("n_ctx", 8, "an integer from 16 to 131072"),
    ("temperature", -1, "a number from 0 to 100"),
    ("prefix_cache", True, "an integer from 0 to 1048576"),
])
def test_a_setting_is_refused_alike_by_open_backend_and_by_the_backend_itself(name, value, allowed):
    """One table of ranges (llm.SETTINGS): a constructor called directly refuses what --set refuses."""
    message = f"setting {name}={json.dumps(value)} is not allowed: {name} takes {allowed}"
    ways = [(lambda: backends.open_backend(fetch.DEFAULT_MODEL, **{name: value}), message),
            (lambda: llm.LlamaBackend(**{name: value}), message),
            (lambda: batched.BatchedLlamaBackend(fetch.DEFAULT_MODEL, slots=2, **{name: value}), message)]
    if name in ("penalty_last_n", "repeat_penalty", "temperature"):      # null is its default there
        ways.append((lambda: remote.HTTPBackend("http://127.0.0.1:9/v1", model="m", **{name: value}),
                     message + " (or null for the default)"))
    for way, expected in ways:
        with pytest.raises(llm.LLMError) as refused:
            way()
        assert str(refused.value) == expected


# ----------------------------------------------------------------------------------------------------
# llama.cpp on the real model

@pytest.fixture(scope="module")
def backend():
    if fetch.verify(MODEL) is not None:
        pytest.skip("default model missing: run `make model`")
    return backends.open_backend("smollm2-135m", n_ctx=N_CTX)


@needs_model
def test_identity_names_model_checksum_and_settings(backend):
    ident = backend.identity()
    assert ident["model"] == MODEL.filename and ident["model_sha256"] == MODEL.sha256
    assert (ident["n_ctx"], ident["temperature"], ident["repeat_penalty"], ident["adapter"]) == (N_CTX, 0.0, 1.0, None)
    assert backends.open_backend(str(MODEL.path), n_ctx=N_CTX).identity() == ident      # a path = the alias
    assert backends.open_backend("smollm2-135m", n_ctx=N_CTX).llama is backend.llama    # one Llama per process


@needs_model
def test_greedy_completion_matches_bare_llama_and_ignores_call_order(backend):
    first = backend.complete(PROMPT, 12)
    bare = backend.llama.create_completion(PROMPT, max_tokens=12, temperature=0.0, seed=0)
    assert first.text == bare["choices"][0]["text"]
    assert first.tokens_in == bare["usage"]["prompt_tokens"] == len(backend.tokenize(PROMPT))
    assert (first.tokens_out, first.finish_reason) == (12, "length")
    backend.complete("An unrelated prompt about cats.", 6)
    again = backend.complete(PROMPT, 12)
    assert (again.text, again.key) == (first.text, first.key)
    stopped = backend.complete(PROMPT, 24, stop=["("])
    assert stopped.finish_reason == "stop" and "(" not in stopped.text and first.text.startswith(stopped.text)


@needs_model
def test_prompt_longer_than_the_context_is_a_clear_error(backend):
    with pytest.raises(llm.PromptTooLong, match="context window holds 2048") as caught:
        backend.complete("walk kitchen " * 2000, 8)
    assert caught.value.tokens > N_CTX
    assert backend.complete(PROMPT, 4).tokens_out == 4          # the backend still works


@needs_model
def test_repeat_penalty_covers_the_prompt_like_hugging_face(backend):
    prompt_tokens = set(backend.tokenize(PROMPT))
    plain = backend.tokenize(backend.complete(PROMPT, 1).text)[-1]
    assert plain in prompt_tokens                               # the answer copies from the prompt
    stock = backend.llama.create_completion(PROMPT, max_tokens=1, temperature=0.0, repeat_penalty=50.0)
    assert backend.tokenize(stock["choices"][0]["text"])[-1] == plain    # llama-cpp-python: generated only
    penalised = backends.open_backend("smollm2-135m", n_ctx=N_CTX, repeat_penalty=50.0)
    assert penalised.llama is backend.llama
    first = penalised.tokenize(penalised.complete(PROMPT, 1).text)[-1]
    assert first not in prompt_tokens                           # the kit: prompt tokens are penalised too
    assert penalised.identity()["repeat_penalty"] == 50.0 and penalised.key(PROMPT, 1) != backend.key(PROMPT, 1)
    assert backend.tokenize(backend.complete(PROMPT, 1).text)[-1] == plain   # the shared Llama is unchanged


@needs_model
def test_grammar_constrains_and_a_bad_grammar_is_an_error_not_a_crash(backend):
    from backends import grammar
    text = grammar.action_grammar([("fridge", 140), ("milk", 401)], verbs=["walk", "grab"])
    out = backend.complete(PROMPT, 24, grammar=text)
    lines = [line.strip() for line in out.text.splitlines() if line.strip()]
    allowed = {f"{v}('{o}')" for v in ("walk", "grab") for o in ("fridge(id:140)", "milk(id:401)")}
    assert lines and set(lines) <= allowed
    with pytest.raises(grammar.GrammarError, match="expecting"):
        backend.complete(PROMPT, 4, grammar='root ::= two_words\ntwo_words ::= "a"')
    assert backend.complete(PROMPT, 4).tokens_out == 4


@needs_model
def test_missing_and_corrupt_models_are_clear_errors(tmp_path):
    with pytest.raises(llm.ModelError, match="not found"):
        llm.LlamaBackend(tmp_path / "absent.gguf")
    (tmp_path / "text.gguf").write_text("not a model")
    with pytest.raises(llm.ModelError, match="not a GGUF file"):
        llm.LlamaBackend(tmp_path / "text.gguf")
    with pytest.raises(llm.ModelError, match="expected 0000"):
        llm.LlamaBackend(MODEL.path, expected_sha256="0" * 64)
    truncated = tmp_path / "truncated.gguf"
    with open(MODEL.path, "rb") as src:
        truncated.write_bytes(src.read(3_000_000))
    with pytest.raises(llm.ModelError, match="could not load"):
        llm.LlamaBackend(truncated, n_ctx=256)


@needs_model
def test_adapters_apply_and_misfits_are_refused(backend, tmp_path):
    layers = {f"blk.{i}.attn_q.weight": (576, 576) for i in range(30)}
    zero = gguf_lora.write_lora(tmp_path / "zero.gguf", layers, value=0.0)
    strong = gguf_lora.write_lora(tmp_path / "strong.gguf", layers, value=0.5)
    base_text = backend.complete(PROMPT, 8).text
    for path, same in ((zero, True), (strong, False)):
        adapted = backends.open_backend("smollm2-135m", n_ctx=N_CTX, adapter=path)
        try:
            ident = adapted.identity()
            assert (ident["adapter"], ident["adapter_sha256"]) == (path.name, llm.file_sha256(path))
            assert (adapted.complete(PROMPT, 8).text == base_text) is same
        finally:
            adapted.close()
    misfits = {"incorrect shape": {"blk.0.attn_q.weight": (100, 576)}, "does not exist": {"blk.0.none.weight": (576, 576)}}
    for said, layer in misfits.items():
        with pytest.raises(llm.ModelError, match=f"does not fit(.|\\n)*{said}"):
            backends.open_backend("smollm2-135m", n_ctx=N_CTX, adapter=gguf_lora.write_lora(tmp_path / "bad.gguf", layer))
    with pytest.raises(llm.ModelError, match="arch mismatch"):
        backends.open_backend("smollm2-135m", n_ctx=N_CTX, adapter=gguf_lora.write_lora(tmp_path / "q.gguf", layers, arch="qwen2"))


@needs_model
def test_recorded_llama_completions_replay_without_the_model(backend, tmp_path):
    path = tmp_path / "t.jsonl.gz"
    live = transcripts.RecordingBackend(backend, transcripts.TranscriptStore(path)).complete(PROMPT, 6, ["\n\n"])
    replay = backends.open_backend(f"replay:{path}", model="smollm2-135m")
    assert replay.identity() == backend.identity()
    assert replay.complete(PROMPT, 6, ["\n\n"]) == live


@needs_model
def test_until_stops_a_real_generation_where_the_full_text_would_be_cut(backend):
    prompt = "A shopping list, one item per line:\n- apples\n- bread\n"
    full = backend.complete(prompt, 64)
    assert full.text.count("\n") >= 3, full.text          # enough lines for a cut in the middle
    until = llm.Until("third-line", lambda text: text.count("\n") >= 3)
    cut = backend.complete(prompt, 64, until=until)
    assert cut.text == llm.cut_when_decided(full.text, until) and cut.text.count("\n") == 3
    assert cut.finish_reason == "decided" and 0 < cut.tokens_out < full.tokens_out
    assert cut.key != full.key and cut.key == backend.key(prompt, 64, until=until)
    # with a stop sequence that begins like a newline, the held-back text still cuts at the same place
    stop = ["\n\n"]
    assert backend.complete(prompt, 64, stop=stop, until=until).text == \
        llm.cut_when_decided(backend.complete(prompt, 64, stop=stop).text, until)
    never = backend.complete(prompt, 64, until=llm.Until("never", lambda text: False))
    assert (never.text, never.finish_reason) == (full.text, full.finish_reason)


def test_until_is_part_of_the_key_and_replays_from_a_transcript(tmp_path):
    until = llm.Until("two-lines", lambda text: text.count("\n") >= 2)
    scripted = llm.ScriptedBackend({"p": "a\nb\nc\nd\n"})
    assert scripted.key("p", 8) == llm.transcript_key({"kind": "scripted"}, "p", 8)   # old keys unchanged
    assert scripted.key("p", 8, until=until) != scripted.key("p", 8)
    store = transcripts.TranscriptStore(tmp_path / "t.jsonl.gz")
    recorded = transcripts.RecordingBackend(scripted, store).complete("p", 8, until=until)
    assert (recorded.text, recorded.finish_reason) == ("a\nb\n", "decided")
    replay = transcripts.ReplayBackend(transcripts.TranscriptStore(tmp_path / "t.jsonl.gz"), identity={"kind": "scripted"})
    assert replay.complete("p", 8, until=until).text == "a\nb\n"
    with pytest.raises(llm.TranscriptMissing):
        replay.complete("p", 8)                          # the full answer was never recorded
    assert llm.cut_when_decided("a\nb", until) is None   # a last line without newline is never judged


def test_a_missing_registry_model_names_the_command_that_fetches_it(tmp_path, monkeypatch):
    import fetch
    monkeypatch.setattr(fetch, "MODELS_DIR", tmp_path)
    with pytest.raises(llm.ModelError, match=r"Run `make model MODEL=gemma3-270m` \(or `python fetch.py gemma3-270m`\)"):
        llm.LlamaBackend("gemma3-270m")
    with pytest.raises(llm.ModelError, match=r"Run `make model` \(or `python fetch.py smollm2-135m`\)"):
        llm.LlamaBackend("smollm2-135m")


def test_loading_without_repack_turns_it_off_for_that_load_only():
    import llama_cpp.llama as module
    defaults = module.llama_cpp.llama_model_default_params
    with llm._model_params(repack=False):
        assert module.llama_cpp.llama_model_default_params().use_extra_bufts is False
    assert module.llama_cpp.llama_model_default_params is defaults
    assert defaults().use_extra_bufts is True                    # llama.cpp's default, kept for SmolLM2
    with pytest.raises(RuntimeError), llm._model_params(repack=False):
        raise RuntimeError("a failed load")
    assert module.llama_cpp.llama_model_default_params is defaults
    assert [m.alias for m in fetch.MODELS.values() if not m.repack] == ["gemma3-270m"]


GEMMA = fetch.MODELS["gemma3-270m"]


@pytest.mark.model
@pytest.mark.skipif(fetch.verify(GEMMA) is not None, reason="Gemma 3 270M absent: `make model MODEL=gemma3-270m`")
def test_gemma_answers_do_not_depend_on_what_the_kv_cache_held_before():
    """With repacked Q4_K weights, llama.cpp's answer to a prompt depended on the prompt before it
    (the shared prefix kept in the cache, the rest prefilled in other batches): 2 of these 12
    fine-tuned MLDT prompts came out otherwise than from an empty cache. Loaded without repacking,
    none does, so Gemma's transcripts replay and spot-check like SmolLM2's."""
    import llama_cpp
    store = ROOT / "data" / "transcripts" / "smollm2-135m+smollm2-135m-mldt.jsonl.gz"
    lines = (json.loads(line) for line in gzip.open(store, "rt", encoding="utf-8"))
    records = [r for r in lines if r.get("type") == "completion"][:12]
    backend = llm.LlamaBackend("gemma3-270m", threads=1, n_ctx=2048, prefix_cache=0)
    in_turn = [backend.complete(r["prompt"], 24).text for r in records]
    empty = []
    for r in records:
        backend.llama.reset()
        llama_cpp.llama_memory_clear(llama_cpp.llama_get_memory(backend.llama.ctx), True)
        empty.append(backend.complete(r["prompt"], 24).text)
    assert in_turn == empty
    assert backend.identity()["repack"] is False
    assert backend.identity()["loop_stop"] == GEMMA.loop_stop == "loop-v2"      # the model's own rule
