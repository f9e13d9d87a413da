"""Transcript-key compatibility: the names of the planners' "decided" cuts as the shipped stores
recorded them, and the other names of the same call a replay may re-cut (llm.Until.earlier).

A cut's name hashes the check, the rule set and its options, the level, the goal, the scene and the
plan so far, in the JSON form those names have always been hashed in (`legacy_sha256_json`; new
hashes use kit.sha256_json). A v1 name (OLDER_CHECK) names the rule set without its options. Every
recorded cut is the start of the same greedy text, so a cut under any option set can be re-cut for
another.
"""
from __future__ import annotations

import hashlib
import itertools
import json
from typing import Callable, Iterable, Mapping, Sequence

from backends.llm import Until

DECIDED_CHECK = "decided-v2"
OLDER_CHECK = "decided-v1"


def legacy_sha256_json(value) -> str:
    """sha256 of `json.dumps(value, sort_keys=True)`: default separators and ASCII escapes."""
    return hashlib.sha256(json.dumps(value, sort_keys=True).encode("utf-8")).hexdigest()


class DecidedKeys:
    """The names of one task's decided cuts under `rules` with `options` (of `every_option`, the
    rule options there are): `until(level, plan, check)` is the llm.Until that stops an answer of
    `level` continuing `plan` once `check(text so far)` holds."""

    def __init__(self, rules: str, options: Iterable[str], every_option: Iterable[str], goal: Mapping,
                 graph: Mapping):
        self.rules, self.options, self.goal = rules, sorted(options), dict(goal)
        self.graph = legacy_sha256_json(graph)
        self.others = [sorted(combo) for n in range(len(set(every_option)) + 1)
                       for combo in itertools.combinations(sorted(set(every_option)), n)
                       if sorted(combo) != self.options]

    def until(self, level: str, plan: Sequence[str], check: Callable[[str], bool]) -> Until:
        fields = {"rules": self.rules, "level": level, "goal": self.goal, "graph": self.graph, "plan": list(plan)}
        earlier = [legacy_sha256_json({"check": OLDER_CHECK, **fields})]
        earlier += [legacy_sha256_json({"check": DECIDED_CHECK, "options": other, **fields}) for other in self.others]
        return Until(legacy_sha256_json({"check": DECIDED_CHECK, "options": self.options, **fields}), check,
                     earlier=tuple(earlier))
