"""The runaway stop: end a completion once its text is caught in a loop.

A small model that loses its way often repeats itself until its token cap: the same line, the same
phrase, a counter that never ends. Every character generated after the loop is visible is wasted, and
at long contexts it is the slowest text of all. The rule (`RULE`, part of a backend's identity when it
is on, so its completions are never mixed with full ones):

    the text ends with the same block of MIN_BLOCK..MAX_BLOCK characters repeated REPEATS times in a
    row, and the repeats span at least MIN_SPAN characters (a short block must repeat more often)

Each version of the rule keeps its name and constants in RULES, so that a row keeps the rule it was
run with and a replay cuts as its run did. `loop-v1`, the default (RULE), looks for blocks of up to
256 characters. `loop-v2` (Gemma 3 270M's, fetch.ModelFile.loop_stop) also looks for blocks of up to
1,024, which must repeat five times: Gemma repeats two subgoals' four lines (about 290 characters)
to its 4,096-token cap. It is not the default because it changes some goal-condition recalls: a
completion that loops on a block of actions until its cap leaves a world state that depends on
where in the block the cap falls, and the cut falls elsewhere (docs/results.md, "Runaway stop").

It is checked after every character, so the cut is a property of the text alone, not of how the
model's tokens split it: cutting a full completion afterwards (`loop_end(text)`) gives exactly the text
a live run stops at (`LoopWatch.feed`, chunk by chunk), since greedy decoding makes the live text a
prefix of the full one. Such a completion ends with finish_reason "loop". `bench/runaway_proof.py
--rule NAME` checks on every shipped run whether a rule's cut changes a task's outcome: never for
loop-v1 (docs/results.md).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Rule(NamedTuple):
    """One version of the rule: a block of min_block..max_block characters must repeat `repeats`
    times in a row, spanning min_span characters at least; a block longer than long_block must
    repeat long_repeats times (a plan may say the same long stretch three times and go on)."""
    min_block: int
    max_block: int
    repeats: int
    min_span: int
    long_block: int
    long_repeats: int

    def needs(self) -> tuple[np.ndarray, np.ndarray]:
        """(the block lengths, for each the run of characters equal to those a block before that
        marks a loop: k such characters in a row mean the last k + block characters repeat)."""
        blocks = np.arange(self.min_block, self.max_block + 1)
        repeats = np.where(blocks <= self.long_block, self.repeats, self.long_repeats)
        return blocks, np.maximum((repeats - 1) * blocks, self.min_span - blocks)


# loop-v1's constants (the default rule's)
MIN_BLOCK = 8             # characters: a shorter block is ordinary text ("....", "==")
MAX_BLOCK = 256           # characters: the longest repeated block looked for
REPEATS = 3
MIN_SPAN = 512            # characters: a model may stutter a phrase a few times and then go on
# rule name -> its constants; a name is never reused for other constants
RULES = {"loop-v1": Rule(MIN_BLOCK, MAX_BLOCK, REPEATS, MIN_SPAN, MAX_BLOCK, REPEATS),
         "loop-v2": Rule(MIN_BLOCK, 1024, REPEATS, MIN_SPAN, MAX_BLOCK, 5)}
RULE = "loop-v1"          # the default, and every shipped SmolLM2 row's
# what the backends' `loop_stop` setting takes, for their messages (is_setting)
SETTING = "true, false or a runaway rule (" + ", ".join(sorted(RULES)) + ")"


def is_setting(value) -> bool:
    """Whether `value` is a `loop_stop` setting: True or False, or the name of a rule in RULES."""
    return isinstance(value, bool) or (isinstance(value, str) and value in RULES)


def constants(rule: str) -> Rule:
    """The constants of a rule named in RULES, else a ValueError."""
    if rule not in RULES:
        raise ValueError(f"unknown runaway rule {rule!r}: this kit knows {', '.join(sorted(RULES))}")
    return RULES[rule]


def finds_all(rule: str) -> list[str]:
    """The other rules of RULES whose every loop `rule` finds too, no later: it looks for each of
    their block lengths and needs no longer a run for it. A completion one of them cut (or let run)
    is then a prefix of the full text long enough to cut under `rule` (a replay derives one from the
    other)."""
    blocks, needs = constants(rule).needs()
    need_of = dict(zip(blocks.tolist(), needs.tolist()))
    found = []
    for name in sorted(set(RULES) - {rule}):
        other_blocks, other_needs = RULES[name].needs()
        if all(need_of.get(b, np.inf) <= n for b, n in zip(other_blocks.tolist(), other_needs.tolist())):
            found.append(name)
    return found


class LoopWatch:
    """Watches a text grow and says where it first ends in a loop.

    `feed(piece)` appends `piece` and returns the length of the shortest prefix of the whole text
    that ends with a repeated block, if that prefix ends inside `piece` (else None). Once it has
    answered, the watch is done and answers the same for every later piece."""

    def __init__(self, rule: str = RULE):
        self._codes = np.zeros(1024, dtype=np.int32)
        self._size, self._min_block = 0, constants(rule).min_block
        self._blocks, self._need = constants(rule).needs()
        # _run[i]: how many characters in a row equal the one _blocks[i] characters before them
        self._run = np.zeros(len(self._blocks), dtype=np.int64)
        self.end: int | None = None

    def feed(self, piece: str) -> int | None:
        if self.end is not None:
            return self.end
        for char in piece:
            self._push(ord(char))
            usable = self._blocks[: max(0, min(len(self._blocks), self._size - self._min_block))]
            if not len(usable):
                continue
            n = len(usable)
            same = self._codes[self._size - 1 - usable] == self._codes[self._size - 1]
            self._run[:n] = np.where(same, self._run[:n] + 1, 0)
            if (self._run[:n] >= self._need[:n]).any():
                self.end = self._size
                return self.end
        return None

    def _push(self, code: int) -> None:
        if self._size == len(self._codes):
            self._codes = np.concatenate([self._codes, np.zeros_like(self._codes)])
        self._codes[self._size] = code
        self._size += 1


def loop_end(text: str, rule: str = RULE) -> int | None:
    """The length of the shortest prefix of `text` that ends in a loop under `rule`, or None: what
    LoopWatch finds fed the whole text, computed a block length at a time over the whole text (a
    replay cuts every recorded completion, so this is the fast path; tests/test_runaway.py checks
    they agree)."""
    if len(text) < constants(rule).min_span:          # a loop spans min_span characters at least
        return None
    codes = np.frombuffer(text.encode("utf-32-le"), dtype=np.uint32)
    positions = np.arange(len(codes))
    best = None
    for block, need in zip(*constants(rule).needs()):
        if block >= len(codes):
            break
        same = codes[block:] == codes[:-block]           # same[j]: character j + block repeats j
        # the run of repeats ending at j: j minus the last j' <= j where the character did not repeat
        last_break = np.maximum.accumulate(np.where(same, -1, positions[:len(same)]))
        hits = np.flatnonzero(positions[:len(same)] - last_break >= need)
        if len(hits) and (best is None or hits[0] + block + 1 < best):
            best = int(hits[0] + block + 1)
    return best


def cut(text: str, rule: str = RULE) -> tuple[str, bool]:
    """(text up to where the loop is first visible under `rule`, whether it was cut)."""
    end = loop_end(text, rule)
    return (text, False) if end is None else (text[:end], True)
