"""Tests of grammar.py: each grammar's language (checked through a regex translation of the GBNF),
its errors, and a real constrained generation with llama.cpp for every kind of grammar the kit builds,
in a subprocess (an invalid grammar would crash the process running it)."""
from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from backends import grammar  # noqa: E402
from conftest import needs_model  # noqa: E402

FIXTURE = ROOT / "tests" / "fixtures" / "virtualhome" / "TrimmedTestScene1_file1003_2.json"
OBJECTS = [("kitchencabinet", 131), ("plate", 333), ("plate", 336), ("kitchen", 50), ("kitchentable", 123),
           ("wineglass", 336), ("fridge", 149), ("dishwasher", 152)]
TOKEN = re.compile(r'\s*("(?:\\.|[^"\\])*"|\[(?:\\.|[^\]\\])*\]|[A-Za-z0-9-]+|\{\d*,?\d*\}|[()|?*+])')


def to_regex(gbnf: str) -> re.Pattern:
    """Translate one of grammar.py's (non-recursive) GBNF texts into an equivalent Python regex."""
    rules = {}
    for line in gbnf.strip().splitlines():
        name, body = line.split(" ::= ", 1)
        rules[name] = body

    def expr(name: str) -> str:
        out, body, pos = [], rules[name], 0
        while pos < len(body):
            match = TOKEN.match(body, pos)
            assert match, f"cannot read {body[pos:]!r}"
            token, pos = match.group(1), match.end()
            if token.startswith('"'):
                out.append(re.escape(json.loads(token)) if token != '""' else "")
            elif token.startswith("["):
                out.append(token)                      # GBNF classes here use regex syntax (\xHH, ranges)
            elif token[0].isalnum():
                out.append(f"(?:{expr(token)})")
            elif token == "(":
                out.append("(?:")
            else:
                out.append(token)
        return "".join(out)

    return re.compile(expr("root"), re.DOTALL)


def lines_of(text: str) -> str:
    return "".join(line + "\n" for line in text.splitlines())


# ----------------------------------------------------------------------------------------------------
# languages

names = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12)
objects = st.lists(st.tuples(names, st.integers(0, 999)), min_size=1, max_size=25)


@settings(max_examples=60, deadline=None)
@given(objects, st.data())
def test_labels_are_enumerated_exactly(objs, data):
    pattern = re.compile(to_regex(f"root ::= {grammar.alternatives(grammar.label(n, i) for n, i in objs)}").pattern)
    labels = {grammar.label(n, i) for n, i in objs}
    assert all(pattern.fullmatch(text) for text in labels)
    name, obj_id = data.draw(st.sampled_from(objs))
    near = [grammar.label(name, obj_id + 1000), grammar.label(name + "x", obj_id), grammar.label(name, obj_id)[:-1],
            name, grammar.label(name, obj_id) + ")"]
    assert not any(pattern.fullmatch(text) for text in near if text not in labels)


def test_action_grammar_accepts_the_paper_formats_and_nothing_else():
    plain = to_regex(grammar.action_grammar(OBJECTS))
    react = to_regex(grammar.action_grammar(OBJECTS, comments=True))
    good = ["walk('kitchencabinet(id:131)')", "    open('kitchencabinet(id:131)')", "\tgrab('plate(id:333)')",
            "putback('wineglass(id:336)', 'kitchentable(id:123)')", "putin('plate(id:336)', 'dishwasher(id:152)')",
            "switchon('dishwasher(id:152)')", "close('fridge(id:149)')"]
    for line in good:
        assert plain.fullmatch(line + "\n") and react.fullmatch(line + "\n"), line
    answer = lines_of("\n".join(good)) + "\n"               # a blank line ends the answer
    assert plain.fullmatch(answer)
    comment = "# the plate(id:333) is in kitchencabinet(id:131), so I should open it first; \"quotes\" ok"
    assert react.fullmatch(comment + "\n") and not plain.fullmatch(comment + "\n")
    bad = ["walk('plate(id:334)')", "walk('sofa(id:1)')", "find('plate(id:333)')", "walk(plate(id:333))",
           "putback('plate(id:333)')", "walk('plate(id:333)') # trailing", "", "walk('plate(id:333)')"]
    for line in bad[:-1]:
        assert not react.fullmatch(line + "\n"), line
    assert not plain.fullmatch(bad[-1])                     # every line ends with a newline
    for special in ("# done <|im_end|>", "# <filename>", "# a | b"):
        assert not react.fullmatch(special + "\n"), special


def test_action_grammar_honours_the_verbs():
    walk_only = to_regex(grammar.action_grammar(OBJECTS, verbs=["walk"]))
    assert walk_only.fullmatch("walk('plate(id:333)')\n")
    assert not walk_only.fullmatch("grab('plate(id:333)')\n")
    assert not walk_only.fullmatch("putin('plate(id:333)', 'fridge(id:149)')\n")
    puts = to_regex(grammar.action_grammar(OBJECTS, verbs=["putin"]))
    assert puts.fullmatch("putin('plate(id:333)', 'fridge(id:149)')\n") and not puts.fullmatch("walk('plate(id:333)')\n")


def test_task_grammar_accepts_subtask_lines_with_comments():
    gbnf = grammar.task_grammar([("plate", 333), ("wineglass", 336)],
                                [("kitchencabinet", 131), ("kitchentable", 123), ("bedroom", 185), ("dishwasher", 152)],
                                [("dishwasher", 152)])
    pattern = to_regex(gbnf)
    answer = lines_of("""\
        # the goal means the task is "put one plate in dishwasher and switch on dishwasher"
        # grab the plate
        grab plate(id:333) in kitchencabinet(id:131)
        put plate(id:333) in dishwasher(id:152)
        put wineglass(id:336) on kitchentable(id:123)
        grab wineglass(id:336) in bedroom(id:185)
        switch on dishwasher(id:152)""")
    assert pattern.fullmatch(answer)
    for line in ["grab plate(id:333) on kitchentable(id:123)", "put plate(id:333) under kitchentable(id:123)",
                 "switch on kitchentable(id:123)", "grab kitchentable(id:123) in kitchen(id:50)",
                 "walk('plate(id:333)')", "switch off dishwasher(id:152)"]:
        assert not pattern.fullmatch(line + "\n"), line
    silent = to_regex(grammar.task_grammar([("plate", 333)], [("sink", 143)], comments=False))
    assert silent.fullmatch("put plate(id:333) on sink(id:143)\n")
    assert not silent.fullmatch("# grab the plate\n") and not silent.fullmatch("switch on sink(id:143)\n")


def test_grammars_are_deterministic_and_use_safe_rule_names():
    texts = [grammar.action_grammar(OBJECTS, comments=True), grammar.task_grammar(OBJECTS, OBJECTS, OBJECTS)]
    assert texts[0] == grammar.action_grammar(list(reversed(OBJECTS)) + OBJECTS[:2], comments=True)
    for text in texts:
        for line in text.splitlines():
            assert re.fullmatch(r"[a-z]+ ::= .+", line), line     # letters only: llama.cpp-safe names


@pytest.mark.parametrize("call, match", [
    (lambda: grammar.action_grammar([]), "no objects"),
    (lambda: grammar.action_grammar([("plate", -1)]), "bad id"),
    (lambda: grammar.action_grammar([("plate", True)]), "bad id"),
    (lambda: grammar.action_grammar([("pla'te", 1)]), "bad object name"),
    (lambda: grammar.action_grammar([("plate",)]), "pairs"),
    (lambda: grammar.action_grammar(OBJECTS, verbs=["fly"]), "subset"),
    (lambda: grammar.task_grammar(OBJECTS, []), "no objects"),
    (lambda: grammar.task_grammar(OBJECTS, OBJECTS, relations=["under"]), "subset"),
])
def test_bad_data_is_a_clear_error(call, match):
    with pytest.raises(grammar.GrammarError, match=match):
        call()


# ----------------------------------------------------------------------------------------------------
# every kind of grammar, generated with the real model

H_ACT = ("from actions import walk <obj>, grab <obj>, switchon <obj>, open <obj>, close <obj>, "
         "putin <obj> <obj>, putback <obj> <obj>\n\n")
H_TASK = "from action import grab <obj> in <obj>, put <obj> in <obj>, put <obj> on <obj>, switch on <obj>\n\n"
GOAL_BODY = ("# key object location: plate(id:333) is in kitchencabinet(id:131), plate(id:336) is in kitchen(id:50)\n"
             "# task goal: inside_plate_dishwasher(id:152): 1\ndef task():\n")


def _fixture_objects() -> list[tuple[str, int]]:
    graph = json.loads(FIXTURE.read_text())["init_graph"]
    return [(node["class_name"], node["id"]) for node in graph["nodes"] if node["class_name"] != "character"]


def _cases() -> dict[str, tuple[str, str]]:
    places = [("kitchencabinet", 131), ("kitchen", 50), ("dishwasher", 152), ("kitchentable", 123)]
    cases = {
        "action": (H_ACT + "# task: grab plate(id:333) in kitchencabinet(id:131)\ndef task():\n",
                   grammar.action_grammar(OBJECTS)),
        "react": (H_ACT + GOAL_BODY, grammar.action_grammar(OBJECTS, comments=True)),
        "task": (H_TASK + GOAL_BODY, grammar.task_grammar([("plate", 333), ("plate", 336)], places, [("dishwasher", 152)])),
        "task-silent": (H_TASK + GOAL_BODY, grammar.task_grammar([("plate", 333)], places, comments=False)),
    }
    scene = _fixture_objects()
    cases["virtualhome-scene"] = (H_ACT + GOAL_BODY, grammar.action_grammar(scene, comments=True))
    cases["virtualhome-task"] = (H_TASK + GOAL_BODY, grammar.task_grammar(scene, scene, scene))
    return cases


@needs_model
def test_every_grammar_generates_with_llama_cpp(tmp_path):
    cases = _cases()
    (tmp_path / "cases.json").write_text(json.dumps(cases))
    script = textwrap.dedent(f"""
        import json, sys
        sys.path.insert(0, {str(ROOT)!r})
        import backends
        backend = backends.open_backend("smollm2-135m", n_ctx=1024)
        cases = json.load(open({str(tmp_path / "cases.json")!r}))
        print(json.dumps({{name: backend.complete(prompt, 40, grammar=gbnf).text
                          for name, (prompt, gbnf) in cases.items()}}))
        """)
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, f"generation crashed (rc {run.returncode}): {run.stderr[-2000:]}"
    texts = json.loads(run.stdout.strip().splitlines()[-1])
    assert set(texts) == set(cases)
    for name, text in texts.items():
        lines = [line for line in text.split("\n")]
        whole = [line + "\n" for line in lines[:-1] if line]       # the last line may be cut by max_tokens
        assert whole, f"{name}: no whole line generated: {text!r}"
        pattern = to_regex(cases[name][1])
        for line in whole:
            assert pattern.fullmatch(line), f"{name}: {line!r} is outside the grammar"
        assert "<" not in text and "|" not in text
