"""GBNF grammars for constrained decoding of MLDT outputs, built per prompt from plain data.

The planners call these builders with objects from the scene; this module knows only strings:
`(name, id)` pairs become the labels `name(id:N)`, and the grammar enumerates exactly those labels,
so a constrained model can only name objects that exist. Three output shapes are covered:

- action calls, one per line (Embodied, the action level of MLDT):
  `walk('kitchencabinet(id:131)')`, `putback('wineglass(id:336)', 'kitchentable(id:123)')`;
- the same with `# ...` comment lines (ReAct, MLDT-task): `action_grammar(..., comments=True)`;
- task-level subtask lines with comments (MLDT task level): `grab plate(id:333) in kitchencabinet(id:131)`,
  `put X(id:a) in|on Y(id:b)`, `switch on Y(id:c)`.

Every line may be indented and ends with a newline; one blank line ends the answer (as between demos).

Two llama.cpp pitfalls shape the text (llama-cpp-notes section 3): an invalid grammar makes llama.cpp
crash the process, and rule names may hold only letters, digits and `-` (no underscore); and a loose
character rule lets special tokens such as `<|im_end|>` or `<filename>` through. So rule names here
are fixed words, labels are enumerated as a prefix tree (few live alternatives per step, which keeps
sampling fast), and comment text excludes `<`, `>` and `|`. `llm.LlamaBackend` also checks every
grammar with llama.cpp's own parser before generating, so a bad grammar is an error, not a crash.
"""
from __future__ import annotations

import os
from itertools import groupby
from typing import Iterable, Sequence

ONE_ARG_VERBS = ("walk", "grab", "switchon", "open", "close")
TWO_ARG_VERBS = ("putin", "putback")
ACTION_VERBS = ONE_ARG_VERBS + TWO_ARG_VERBS
RELATIONS = ("in", "on")

# Printable ASCII without `<` (0x3c), `>` (0x3e) and `|` (0x7c): comments cannot spell special tokens.
COMMENT_CHARS = r"[\x20-\x3b\x3d\x3f-\x7b\x7d\x7e]"
INDENT = r"[ \t]{0,8}"


class GrammarError(ValueError):
    """The data cannot make a grammar (no objects, a bad name, an unknown verb) or llama.cpp rejects one."""


def label(name: str, obj_id: int) -> str:
    """The label MLDT writes for an object: `plate(id:333)`."""
    return f"{name}(id:{obj_id})"


def literal(text: str) -> str:
    """A GBNF string literal for `text`."""
    escaped = text.replace("\\", "\\\\").replace('"', '\\"')
    return f'"{escaped}"'


def alternatives(strings: Iterable[str]) -> str:
    """A GBNF expression matching exactly `strings`, factored as a prefix tree.

    `{"plate(id:333)", "plate(id:336)"}` gives `"plate(id:33" ("3" | "6") ")"`: at each step only the
    branches that share the text so far stay alive in llama.cpp's grammar stacks.
    """
    strings = sorted(set(strings))
    if not strings:
        raise GrammarError("cannot build an alternative of no strings")
    optional = strings[0] == ""
    branches = []
    for _, group in groupby((s for s in strings if s), key=lambda s: s[0]):
        group = list(group)
        prefix = os.path.commonprefix(group)
        rest = [s[len(prefix):] for s in group]
        branches.append(literal(prefix) if rest == [""] else f"{literal(prefix)} {alternatives(rest)}")
    if not branches:
        return '""'
    body = branches[0] if len(branches) == 1 else "(" + " | ".join(branches) + ")"
    if optional:
        body = f"({body})?" if len(branches) == 1 else f"{body}?"
    return body


def _labels(objects: Sequence[tuple[str, int]], what: str) -> list[str]:
    labels = []
    for item in objects:
        try:
            name, obj_id = item
        except (TypeError, ValueError):
            raise GrammarError(f"{what}: expected (name, id) pairs, got {item!r}") from None
        if not isinstance(name, str) or not name or not name.isprintable() or "'" in name:
            raise GrammarError(f"{what}: bad object name {name!r} (need printable text without quotes)")
        if isinstance(obj_id, bool) or not isinstance(obj_id, int) or obj_id < 0:
            raise GrammarError(f"{what}: bad id {obj_id!r} for {name!r} (need an integer >= 0)")
        labels.append(label(name, obj_id))
    if not labels:
        raise GrammarError(f"{what}: no objects given; a grammar needs at least one to enumerate")
    return labels


def _document(line_rules: list[str], comments: bool, rules: list[str]) -> str:
    body = " | ".join(line_rules + (["comment"] if comments else []))
    head = [
        'root ::= line+ "\\n"?',
        f'line ::= ind ({body}) "\\n"',
        f"ind ::= {INDENT}",
    ]
    if comments:
        head.append(f'comment ::= "#" {COMMENT_CHARS}*')
    return "\n".join(head + rules) + "\n"


def action_grammar(objects: Sequence[tuple[str, int]], verbs: Sequence[str] = ACTION_VERBS,
                   comments: bool = False) -> str:
    """Lines of action calls on the enumerated objects, e.g. `grab('plate(id:333)')`.

    `verbs` is any subset of ACTION_VERBS; `comments=True` also allows `# ...` lines (ReAct style).
    """
    unknown = sorted(set(verbs) - set(ACTION_VERBS))
    if unknown or not verbs:
        raise GrammarError(f"verbs must be a non-empty subset of {', '.join(ACTION_VERBS)}; got {list(verbs)}")
    labels = _labels(objects, "action grammar")
    one = [v for v in ACTION_VERBS if v in verbs and v in ONE_ARG_VERBS]
    two = [v for v in ACTION_VERBS if v in verbs and v in TWO_ARG_VERBS]
    calls, rules = [], []
    if one:
        calls.append("single")
        rules.append("single ::= verb \"('\" obj \"')\"")
        rules.append(f"verb ::= {' | '.join(literal(v) for v in one)}")
    if two:
        calls.append("double")
        rules.append("double ::= verbtwo \"('\" obj \"', '\" obj \"')\"")
        rules.append(f"verbtwo ::= {' | '.join(literal(v) for v in two)}")
    rules.append(f"obj ::= {alternatives(labels)}")
    return _document(calls, comments, rules)


def task_grammar(objects: Sequence[tuple[str, int]], places: Sequence[tuple[str, int]],
                 switchable: Sequence[tuple[str, int]] = (), comments: bool = True,
                 relations: Sequence[str] = RELATIONS) -> str:
    """Task-level subtask lines: `grab OBJ in PLACE`, `put OBJ in|on PLACE`, `switch on APPLIANCE`.

    `objects` are what may be grabbed and put, `places` where they are or go (containers, surfaces,
    rooms), `switchable` the appliances (none: no `switch on` lines). `comments=True` (the MLDT
    task level always has them) also allows `# ...` lines.
    """
    unknown = sorted(set(relations) - set(RELATIONS))
    if unknown or not relations:
        raise GrammarError(f"relations must be a non-empty subset of {RELATIONS}; got {list(relations)}")
    rules = [
        'grab ::= "grab " obj " in " place',
        'put ::= "put " obj " " rel " " place',
        f"rel ::= {' | '.join(literal(r) for r in RELATIONS if r in relations)}",
        f"obj ::= {alternatives(_labels(objects, 'task grammar objects'))}",
        f"place ::= {alternatives(_labels(places, 'task grammar places'))}",
    ]
    lines = ["grab", "put"]
    if switchable:
        lines.append("switch")
        rules.insert(2, 'switch ::= "switch on " appliance')
        rules.append(f"appliance ::= {alternatives(_labels(switchable, 'task grammar switchable'))}")
    return _document(lines, comments, rules)
