"""The runaway stop (runaway.py): where it cuts, that a live cut is the cut of the full text, and that
the text a model should write is never cut."""
from __future__ import annotations

import gzip
import json
import random
from concurrent.futures import ThreadPoolExecutor

import pytest
from hypothesis import given, settings, strategies as st

import fetch
import backends
from backends import llm
from backends import transcripts
from backends import runaway
from conftest import needs_model, transcript_store
from backends.runaway import MIN_SPAN, loop_end

LINE = "grab plate(id:1) in cabinet(id:2)\n"          # 34 characters


def test_a_repeated_block_is_cut_once_it_spans_the_minimum():
    text = "# plan: " + LINE * 40                        # (a prefix that does not end like LINE)
    end = loop_end(text)
    assert end == len("# plan: ") + MIN_SPAN
    assert loop_end(text[:end - 1]) is None and runaway.cut(text) == (text[:end], True)


def test_a_long_block_must_repeat_three_times():
    block = "".join(chr(ord("a") + i % 26) + str(i) for i in range(90))[:runaway.MAX_BLOCK]
    assert len(block) == runaway.MAX_BLOCK
    assert loop_end(block * 2 + block[:-1]) is None
    assert loop_end(block * 3) == 3 * len(block)


def test_a_stutter_the_model_recovers_from_is_kept():
    stutter = "# the goal is to put one plate in cabinet" + " and switch on stove" * 20 + "\n"
    text = stutter + "grab plate(id:1) in cabinet(id:2)\nput plate(id:1) in cabinet(id:57)\n"
    assert len(stutter) > 400 and loop_end(text) is None
    assert runaway.cut(text) == (text, False)


def test_short_blocks_are_ordinary_text():
    assert loop_end("=" * (MIN_SPAN - 1)) is None
    assert loop_end("ab" * 1000) == MIN_SPAN          # a loop all the same, once it is long enough


WORDS = ["grab ", "plate", "(id:1)", "\n", "x", LINE, "é", "put one "]


@pytest.mark.parametrize("rule", sorted(runaway.RULES))
@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.one_of(st.lists(st.sampled_from(WORDS), max_size=160).map("".join),
                 # a long block (up to 1,100 characters) said 1 to 6 times, between two texts
                 st.tuples(st.text(max_size=40), st.lists(st.sampled_from(WORDS), min_size=8, max_size=60),
                           st.integers(min_value=1, max_value=6), st.text(max_size=40))
                 .map(lambda t: t[0] + "".join(t[1])[:1100] * t[2] + t[3])),
       st.lists(st.integers(min_value=0, max_value=8000), max_size=12))
def test_feeding_the_text_in_pieces_cuts_where_the_whole_text_is_cut(rule, text, splits):
    watch, answers, start = runaway.LoopWatch(rule), [], 0
    for at in sorted(set(min(s, len(text)) for s in splits)) + [len(text)]:
        answers.append(watch.feed(text[start:at]))
        start = at
    found = [a for a in answers if a is not None]
    assert (found[0] if found else None) == loop_end(text, rule)


def test_what_the_demos_show_a_model_is_never_cut():
    """The demo pools hold the answers a perfect model writes (prompts and all): none is a loop."""
    rng = random.Random(0)
    for pool in ("action", "embodied", "goal-action", "react", "task", "task-action"):
        with gzip.open(fetch.ROOT / "data" / "demos" / f"{pool}.jsonl.gz", "rt", encoding="utf-8") as handle:
            demos = [json.loads(line)["content"] for line in handle]
        for demo in rng.sample(demos, 25):
            assert loop_end(demo) is None, (pool, demo[:200])


def test_a_replay_with_the_stop_answers_from_full_completions_cut(tmp_path):
    full = {"kind": "llama.cpp", "model": "m.gguf", "n_ctx": 64}
    looped = "# plan\n" + LINE * 40
    decided_at_loop = "abcdefg\n" * (MIN_SPAN // 8)       # the loop ends with the newline that decides
    until = llm.Until("u", lambda text: False)
    store = transcript_store(tmp_path, full, [("p1", looped, "length", None), ("p2", "walk kitchen\n", "stop", None),
                                         ("p3", decided_at_loop, "decided", until)])
    replay = transcripts.ReplayBackend(store, identity={**full, "loop_stop": runaway.RULE})
    cut = replay.complete("p1", 64)
    assert (cut.text, cut.finish_reason) == (looped[:loop_end(looped)], "loop")
    assert cut.key == replay.key("p1", 64) != llm.transcript_key(full, "p1", 64)
    assert (replay.complete("p2", 64).text, replay.complete("p2", 64).finish_reason) == ("walk kitchen\n", "stop")
    assert loop_end(decided_at_loop) == len(decided_at_loop)
    assert replay.complete("p3", 64, until=until).finish_reason == "decided"
    with pytest.raises(llm.TranscriptMissing):      # a backend without the stop never gets cut answers
        transcripts.ReplayBackend(store, identity={**full, "n_ctx": 32, "loop_stop": runaway.RULE}).complete("p1", 64)
    assert transcripts.ReplayBackend(store, identity=full).complete("p1", 64).text == looped


@pytest.fixture(scope="module")
def pair():
    if fetch.verify(fetch.MODELS[fetch.DEFAULT_MODEL]) is not None:
        pytest.skip("default model missing: run `make model`")
    return (backends.open_backend("smollm2-135m", n_ctx=2048),
            backends.open_backend("smollm2-135m", n_ctx=2048, loop_stop=False))


@needs_model
def test_the_live_stop_ends_where_the_rule_cuts_the_full_completion(pair):
    on, off = pair
    prompt, stop = LINE * 8, ("\n\n",)
    assert on.identity()["loop_stop"] == runaway.RULE and "loop_stop" not in off.identity()
    full = off.complete(prompt, 300, stop=stop)
    end = loop_end(full.text)
    assert end is not None and full.finish_reason == "length"
    cut = on.complete(prompt, 300, stop=stop)
    assert (cut.text, cut.finish_reason) == (full.text[:end], "loop")
    assert cut.tokens_out < full.tokens_out
    streamed = on.complete(prompt, 300, stop=stop, until=llm.Until("never", lambda text: False))
    assert (streamed.text, streamed.finish_reason) == (full.text[:end], "loop")


@needs_model
def test_an_answer_without_a_loop_is_the_same_with_the_stop(pair):
    on, off = pair
    prompt = "grab milk(id:401) in fridge(id:140)\n"
    first, second = on.complete(prompt, 24), off.complete(prompt, 24)
    assert (first.text, first.tokens_out, first.finish_reason) == (second.text, second.tokens_out, second.finish_reason)


def test_the_setting_takes_true_false_or_a_rule_name():
    for value in (False, True, "loop-v1", runaway.RULE):
        backends.check_setting("loop_stop", value)
    for value in (1, "loop-v9", ["loop-v1"]):
        with pytest.raises(llm.LLMError, match=r"loop_stop takes true, false or a runaway rule \(loop-v1, loop-v2\)"):
            backends.check_setting("loop_stop", value)


# Gemma 3 270M's runaway: two subgoals' four lines, 290 characters, again and again to the token cap
SUBGOALS = ("# grab the first poundcake\ngrab poundcake(id:98) in kitchen(id:32)\n"
            "# put the first poundcake in fridge\nput poundcake(id:98) in fridge(id:32)\n"
            "# grab the second poundcake\ngrab poundcake(id:99) in kitchen(id:32)\n"
            "# put the second poundcake in fridge\nput poundcake(id:99) in fridge(id:32)\n")


def test_each_rule_keeps_its_constants_and_v2_finds_the_longer_loops():
    looped = "# the goal: " + SUBGOALS * 12
    assert runaway.RULES["loop-v1"] == (8, 256, 3, 512, 256, 3) and runaway.RULE == "loop-v1"
    assert len(SUBGOALS) > 256 and loop_end(looped) is None
    assert loop_end(looped, "loop-v2") == len("# the goal: ") + 5 * len(SUBGOALS)    # a long block: 5 times
    assert type(loop_end(looped, "loop-v2")) is int                                  # not numpy's: it goes to JSON
    short = "# plan: " + LINE * 40                      # a loop both rules find, at the same place
    assert loop_end(short, "loop-v1") == loop_end(short, "loop-v2") is not None
    assert runaway.finds_all("loop-v2") == ["loop-v1"] and runaway.finds_all("loop-v1") == []
    watch = runaway.LoopWatch("loop-v2")
    assert [watch.feed(looped[i:i + 100]) for i in range(0, len(looped), 100)][-1] == loop_end(looped, "loop-v2")
    with pytest.raises(ValueError, match="unknown runaway rule 'loop-v9'"):
        runaway.LoopWatch("loop-v9")


def test_a_v2_replay_answers_from_what_v1_recorded(tmp_path):
    """A v1 run's completions (cut by v1, or let run) are prefixes of the full text long enough for
    v2's cut, so a replay under v2 derives its answers from them; never the other way round."""
    full = {"kind": "llama.cpp", "model": "m.gguf", "n_ctx": 64}
    v1 = {**full, "loop_stop": "loop-v1"}
    looped = "# the goal: " + SUBGOALS * 12            # v1 let it run to its cap
    short = "# plan: " + LINE * 40
    store = transcript_store(tmp_path, v1, [("p1", looped, "length", None),
                                            ("p2", short[:loop_end(short, "loop-v1")], "loop", None)])
    replay = transcripts.ReplayBackend(store, identity={**full, "loop_stop": "loop-v2"})
    first, second = replay.complete("p1", 64), replay.complete("p2", 64)
    assert (first.text, first.finish_reason) == (looped[:loop_end(looped, "loop-v2")], "loop")
    assert (second.text, second.finish_reason) == (short[:loop_end(short, "loop-v2")], "loop")
    with pytest.raises(llm.TranscriptMissing):
        transcripts.ReplayBackend(store, identity={**full, "loop_stop": "loop-v9"}).complete("p1", 64)
    v2_store = transcript_store(tmp_path / "v2", {**full, "loop_stop": "loop-v2"},
                                [("p1", looped[:loop_end(looped, "loop-v2")], "loop", None)])
    with pytest.raises(llm.TranscriptMissing):         # a v2 cut is too short for what v1 would write
        transcripts.ReplayBackend(v2_store, identity=v1).complete("p1", 64)


@needs_model
def test_the_batched_backend_stops_a_loop_where_one_call_at_a_time_does(pair):
    from backends import batched
    on, _ = pair
    prompts = [LINE * 8, "# the goal\n" + "put one plate in cabinet(id:57), " * 3]
    alone = [on.complete(p, 300, stop=("\n\n",)) for p in prompts]
    batched = batched.BatchedLlamaBackend("smollm2-135m", slots=2, n_ctx=2048)
    try:
        with ThreadPoolExecutor(2) as pool:
            together = list(pool.map(lambda p: batched.complete(p, 300, stop=("\n\n",)), prompts))
    finally:
        batched.close()
    fields = lambda c: (c.text, c.tokens_in, c.tokens_out, c.finish_reason)
    assert [fields(c) for c in together] == [fields(c) for c in alone]
    assert all(c.finish_reason == "loop" and c.tokens_out < 300 for c in together)


@pytest.mark.parametrize("value", [0, "", ["loop-v1"], "loop-v9"])
def test_a_backend_refuses_a_loop_stop_it_does_not_know(value):
    with pytest.raises(llm.LLMError, match="loop_stop takes true, false or a runaway rule"):
        llm.LlamaBackend("smollm2-135m", loop_stop=value)


def test_every_registry_model_names_a_rule_of_the_kit():
    assert {m.alias: m.loop_stop for m in fetch.MODELS.values()} == {"smollm2-135m": "loop-v1",
                                                                      "gemma3-270m": "loop-v2"}
    assert all(m.loop_stop in runaway.RULES for m in fetch.MODELS.values())
