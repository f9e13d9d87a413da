"""Prompt text for the MLDT planners: rendering and parsing, byte for byte as the paper's code does it.

This module turns a scene and a goal into the text MLDT's released inference code (`llm_policy.py`)
sends to the model, and turns what the model writes back into VirtualHome script lines:

* `goal_text`: the goal dict as `closed_microwave(id:158): 1,...,` (with the code's trailing comma;
  `goal_label`: one key in that form, which grading and `mldt trace` show unmet goals in),
  `split_goal`: the goal-level rule (group predicates by target id, first-appearance order),
  `location_line`: the `# key object location:` clauses, `goal_prompt` / `action_prompt`: whole prompts
  from the templates in `prompts/`, `demo_content`: a demo as it is stored in a pool;
* `read_answer`: the code's post-processing of one answer (after the prompt, stripped, cut at its
  marker, parsed by `parse_subtasks` or `parse_actions`), keeping every dropped line; the planners,
  their decided check and grading all read answers through it;
* demo retrieval: `match_goal`, `match_task` (the masked strings it compares) and the demo pools
  (`DemoPool`, `load_pool`, `write_pool`: the kit's rapidfuzz stand-in for MLDT's sentence-embedding
  `get_demo`);
* the perfect answers each level would get (`embodied_answer`, `react_answer`, `task_answer`,
  `action_answer`), rendered from the oracle's subtasks, for demo pools, corpora and tests.

It knows scenes only through the `sim.Scene` queries (`class_of`, `ids_of_class`, `location_of`,
`inside_parents`, `node`) and reads only the `prompts/` folder and the demo pools. Quirks of the
paper's code are kept on purpose and named in the constants below.
"""
from __future__ import annotations

import functools
import gzip
import hashlib
import io
import json
import os
import re
from pathlib import Path
from typing import Callable, Iterable, NamedTuple, Sequence

import numpy as np
from rapidfuzz import fuzz, process

import oracle
from kit import DATA_DIR, ROOT, write_atomic

PROMPTS_DIR = ROOT / "prompts"

# ----------------------------------------------------------------------------- quirks (reference 10)

# The code's goal string ends with a comma (`...: 1,`); Embodied, ReAct and MLDT-goal send it so,
# although no example in the paper's released corpora has it. Kept by default; the kit's own demo
# pools and corpora are rendered by this same code, so training and inference prompts agree.
FULL_GOAL_TRAILING_COMMA = True
# The code lists location clauses in goal predicate order; the paper's released full-goal corpora
# list them grouped by subgoal. "predicate" is what inference does; "grouped" rebuilds the corpora.
LOCATION_ORDER = "predicate"
LOCATION_ORDERS = ("predicate", "grouped")

# The parsers run their patterns only on model lines of at most this many characters, so that their
# time stays linear in the text (a subtask line is some 60): the kit's rule, not the paper code's.
MAX_LINE_CHARS = 500

# Truncation markers: everything from the first one on is a hallucinated further example.
GOAL_MARKER = "# key object location:"
ACTION_MARKER = "# task:"

# ----------------------------------------------------------------------------- templates


@functools.lru_cache(maxsize=None)
def template(name: str) -> str:
    """The text of `prompts/<name>.txt`, verbatim."""
    path = PROMPTS_DIR / f"{name}.txt"
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"prompt template {path} is missing; restore it from the repository "
                                f"(prompts/README.md lists the templates)") from None


def action_header() -> str:
    return template("action_header")


def task_header() -> str:
    return template("task_header")


def goal_body(location: str, goal: str) -> str:
    return template("goal_body").format(location=location, goal=goal)


def action_body(subtask: str) -> str:
    return template("action_body").format(task=subtask)


def insert_demos(demos: Sequence[str]) -> str:
    """Demos as the code inserts them: each stripped and followed by a blank line."""
    return "".join(template("demo").format(content=demo.strip()) for demo in demos)


def goal_prompt(header: str, location: str, goal: str, demos: Sequence[str] = ()) -> str:
    return header + insert_demos(demos) + goal_body(location, goal)


def action_prompt(subtask: str, demos: Sequence[str] = ()) -> str:
    return action_header() + insert_demos(demos) + action_body(subtask)


def demo_content(prompt: str, header: str, answer: str) -> str:
    """A demo as stored in a pool: the prompt without its header, then the answer, stripped."""
    if not prompt.startswith(header):
        raise ValueError("demo_content: the prompt does not start with the given header")
    return (prompt[len(header):] + answer).strip()


# ----------------------------------------------------------------------------- goal text

_ID = re.compile(r"\(id:(\d+)\)")


def goal_text(scene, goal: dict[str, int]) -> str:
    """The code's `set_goal`: entries with count > 0 in dict order, the trailing id field of each key
    replaced by `<class>(id:<id>)`, then `: <count>,`. Always ends with a comma (when not empty)."""
    return "".join(f"{goal_label(scene, key)}: {count}," for key, count in goal.items() if count > 0)


def goal_label(scene, key: str) -> str:
    """One goal key as the prompt writes it: `inside_waterglass_35` -> `inside_waterglass_dishwasher(id:35)`."""
    field = key.split("_")[-1]
    try:
        target = int(field)
        name = scene.class_of(target)
    except (ValueError, KeyError, IndexError):
        raise ValueError(f"goal key {key!r}: its last field must be the id of a node in the scene "
                         f"(keys look like 'inside_plate_152' or 'closed_152')") from None
    # str.replace as in the code: every occurrence of the id text (only one in real keys).
    return key.replace(field, f"{name}(id:{target})")


def full_goal(text: str, trailing_comma: bool = FULL_GOAL_TRAILING_COMMA) -> str:
    """The full-goal string a prompt shows: the code's string, or without its trailing comma."""
    return text if trailing_comma else text.removesuffix(",")


def split_goal(text: str) -> list[str]:
    """The released goal-level rule: split on `,`, drop the last element (the empty string after
    the trailing comma: without that comma the last predicate is lost, as in the code), group the
    predicates by their first `(id:N)`, groups in first-appearance order, each joined with `,`."""
    groups: dict[str, list[str]] = {}
    for item in text.split(",")[:-1]:
        found = _ID.findall(item)
        if not found:
            raise ValueError(f"split_goal: predicate {item!r} has no (id:N)")
        groups.setdefault(found[0], []).append(item)
    return [",".join(items) for items in groups.values()]


def subgoal_target(subgoal: str) -> int:
    """The id a subgoal of `split_goal` groups its predicates by: its first `(id:N)`."""
    found = _ID.search(subgoal)
    if not found:
        raise ValueError(f"subgoal {subgoal!r} has no (id:N)")
    return int(found.group(1))


def location_clauses(scene, text: str) -> list[str]:
    """The code's `get_goal_obj_message`: every `_`-token of every predicate that equals a class name
    selects all nodes of that class (graph order; a class named twice is listed twice, as in the
    code); each selected node gives `<cls>(id:i) is in <parent>(id:j)` for its INSIDE parent."""
    clauses = []
    for predicate in text.split(","):
        for token in predicate.split("_"):
            for node_id in _ids_of_class(scene, token):
                if not scene.inside_parents(node_id):
                    continue
                parent = scene.location_of(node_id)
                clauses.append(f"{token}(id:{node_id}) is in {scene.class_of(parent)}(id:{parent})")
    return clauses


def location_line(scene, text: str, order: str = LOCATION_ORDER) -> str:
    """The `# key object location:` text for a goal or subgoal string: the clauses joined with
    `, ` (empty when no goal object is in the scene, as in the code)."""
    if order not in LOCATION_ORDERS:
        raise ValueError(f"location order {order!r}: choose one of {', '.join(LOCATION_ORDERS)}")
    if order == "grouped":
        text = ",".join(split_goal(text if text.endswith(",") else text + ","))
    return ", ".join(location_clauses(scene, text))


def _ids_of_class(scene, token: str) -> tuple[int, ...]:
    if not token or "(" in token or " " in token:
        return ()
    try:
        return tuple(scene.ids_of_class(token))
    except KeyError:
        return ()


# ----------------------------------------------------------------------------- retrieval strings


def strip_ids(text: str) -> str:
    return _ID.sub("", text)


def match_goal(text: str) -> str:
    """The query for goal-style demos: the goal or subgoal text as shown, ids removed."""
    return strip_ids(text)


_TASK_OBJECT = re.compile(r"(grab|put) (.+) (in|on)")


def match_task(subtask: str) -> str:
    """The query for action-level demos: the grabbed/put object replaced by `something` (every
    occurrence of its text, as the code's str.replace does), then ids removed. A subtask longer
    than MAX_LINE_CHARS is not masked (the pattern is quadratic in its length)."""
    found = _TASK_OBJECT.search(subtask) if len(subtask) <= MAX_LINE_CHARS else None
    if found:
        subtask = subtask.replace(found.group(2), "something")
    return strip_ids(subtask)


# ----------------------------------------------------------------------------- demo pools
# A pool is a list of `{"match": str, "content": str}` entries: `content` is a demo as the paper
# stores it (`demo_content`) and `match` its masked key (`match_goal` / `match_task`). Pools live in
# `data/demos/<pool>.jsonl.gz` (one sorted, deduplicated JSON object a line, gzip with a zero
# timestamp, so the same pool gives the same bytes) and are loaded only when a planner with demos
# asks for one (the paper's constructor loaded all six and crashed on the two it did not ship).
# `mldt.build_demo_pools` makes them from the training split.

DEMO_DIR = DATA_DIR / "demos"
POOLS = ("embodied", "react", "task", "task-action", "goal-action", "action")
TOP_K = 3
SCORER = "rapidfuzz.fuzz.ratio"
TIE_BREAK = "descending (score, match, content), as the paper's sort"


class DemoPoolError(RuntimeError):
    """A pool file is missing or unreadable."""


class DemoPool:
    """One pool, indexed for fast retrieval: distinct match strings, each with its contents."""

    def __init__(self, name: str, entries: Iterable[dict], sha256: str | None = None):
        grouped: dict[str, set[str]] = {}
        for entry in entries:
            grouped.setdefault(entry["match"], set()).add(entry["content"])
        self.name, self.sha256 = name, sha256
        self.matches = sorted(grouped)
        self.contents = [sorted(grouped[m], reverse=True) for m in self.matches]
        self.size = sum(len(c) for c in self.contents)

    def top(self, query: str, k: int = TOP_K) -> list[str]:
        """The k contents most similar to `query`, most similar first: every distinct match string
        scored with `rapidfuzz.fuzz.ratio` (normalized InDel similarity, 0-100, no preprocessing),
        ranked by descending (score, match, content), the paper's `scores.sort(reverse=True)`."""
        if k <= 0 or not self.matches:
            return []
        scores = process.cdist([query], self.matches, scorer=fuzz.ratio, workers=1)[0]
        # Only matches scoring at least the k-th best can contribute (each has >= 1 content).
        floor = np.partition(scores, -min(k, len(scores)))[-min(k, len(scores))]
        candidates = sorted((float(scores[i]), self.matches[i], i)
                            for i in np.flatnonzero(scores >= floor))
        found: list[str] = []
        for _, _, index in reversed(candidates):
            for content in self.contents[index]:
                found.append(content)
                if len(found) == k:
                    return found
        return found


def pool_path(name: str, directory: str | os.PathLike | None = None) -> Path:
    if name not in POOLS:
        raise ValueError(f"unknown demo pool {name!r}; pools are {', '.join(POOLS)}")
    return Path(directory or DEMO_DIR) / f"{name}.jsonl.gz"


@functools.lru_cache(maxsize=None)
def _load(path: str) -> DemoPool:
    file = Path(path)
    try:
        data = file.read_bytes()
    except FileNotFoundError:
        raise DemoPoolError(f"demo pool {file} is missing; build the pools with `mldt demos` "
                            f"(or plan with demos=0)") from None
    try:
        lines = gzip.decompress(data).decode("utf-8").splitlines()
        entries = [json.loads(line) for line in lines if line]
        for entry in entries:
            if not isinstance(entry.get("match"), str) or not isinstance(entry.get("content"), str):
                raise ValueError("an entry lacks a string 'match' or 'content'")
    except (OSError, EOFError, UnicodeDecodeError, ValueError) as err:
        raise DemoPoolError(f"demo pool {file} is unreadable ({err}); rebuild it with `mldt demos`") from None
    return DemoPool(file.name.split(".")[0], entries, hashlib.sha256(data).hexdigest())


def load_pool(name: str, directory: str | os.PathLike | None = None) -> DemoPool:
    """The named pool, read once per process and cached."""
    return _load(str(pool_path(name, directory).resolve()))


def encode_pool(entries: Iterable[dict]) -> bytes:
    """The file bytes of a pool: entries deduplicated and sorted, one JSON object a line, gzipped
    without timestamp or file name, so equal pools give equal bytes."""
    unique = sorted({(e["match"], e["content"]) for e in entries})
    text = "".join(json.dumps({"match": m, "content": c}, ensure_ascii=False, sort_keys=True) + "\n"
                   for m, c in unique)
    buffer = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=buffer, mtime=0, compresslevel=9) as handle:
        handle.write(text.encode("utf-8"))
    return buffer.getvalue()


def write_pool(path: str | os.PathLike, entries: Sequence[dict]) -> Path:
    """Write a pool atomically (temp file in the same folder, then os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, encode_pool(entries))
    _load.cache_clear()
    return path


# ----------------------------------------------------------------------------- parsing


def after_prompt(text: str, prompt: str) -> str:
    """The paper's `output.split(prompt)[-1]` for a backend that returns only the continuation: the
    text after the last copy of `prompt` in prompt + text, which is `text.split(prompt)[-1]` (the
    leftmost copy in prompt + text is the prompt itself). A backend that honours the stop sequences
    never returns a copy, since every prompt holds its level's marker (bench/prompt_repeat.py)."""
    return text.split(prompt)[-1] if prompt else text


def truncate(text: str, marker: str) -> tuple[str, bool]:
    """The answer up to the first `marker` (the code cuts run-on generations there), and whether
    anything was cut."""
    if marker in text:
        return text.split(marker)[0], True
    return text, False


_SUBTASK_PUT = re.compile(r"(grab|put) (.+) (in|on) (.+)")
_SUBTASK_SWITCH = re.compile(r"switch on (.+)")


def parse_subtasks(text: str) -> tuple[list[str], list[str]]:
    """The task-level filter: a stripped, non-empty line not starting with `#`, whose first word is
    grab/put/switch and which contains `(grab|put) X (in|on) Y` or `switch on X`, is kept verbatim.
    Returns (subtasks, dropped non-empty lines). `read_answer` cuts the answer first.
    A line longer than MAX_LINE_CHARS is dropped unmatched (the patterns are quadratic in its length)."""
    subtasks, dropped = [], []
    for line in text.split("\n"):
        line = line.strip()
        if not line:
            continue
        if (len(line) <= MAX_LINE_CHARS and not line.startswith("#")
                and line.split(" ")[0] in ("grab", "put", "switch")
                and (_SUBTASK_PUT.search(line) or _SUBTASK_SWITCH.search(line))):
            subtasks.append(line)
        else:
            dropped.append(line)
    return subtasks, dropped


_ONE_ARG = re.compile(r"(walk|find|open|grab|close|switchon)\('(\w+)\(id:(\d+)\)'\)")
_TWO_ARGS = re.compile(r"(putback|putin)\('(\w+)\(id:(\d+)\)','(\w+)\(id:(\d+)\)'\)")


def parse_actions(text: str) -> tuple[list[str], list[str]]:
    """The code's `context_analysis`: every space removed from a line, then a match anchored at its
    start (anything after the call is ignored): `verb('name(id:n)')` for walk/find/open/grab/close/
    switchon (`find` becomes `walk`) or `verb('a(id:n)','b(id:m)')` for putback/putin. Returns
    (script lines such as `[walk] <kitchen> (50)`, dropped non-empty lines as written)."""
    script, dropped = [], []
    for raw in text.split("\n"):
        line = raw.replace(" ", "")
        one = _ONE_ARG.match(line)
        two = _TWO_ARGS.match(line)
        if one:
            verb = "walk" if one.group(1) == "find" else one.group(1)
            script.append(f"[{verb}] <{one.group(2)}> ({one.group(3)})")
        elif two:
            script.append(f"[{two.group(1)}] <{two.group(2)}> ({two.group(3)}) "
                          f"<{two.group(4)}> ({two.group(5)})")
        elif raw.strip():
            dropped.append(raw.strip())
    return script, dropped


class Answer(NamedTuple):
    """One answer as read: its parsed lines, the non-empty lines the parser dropped, and the text
    cut off from the marker on ('' when the marker is not in it)."""
    parsed: list[str]
    dropped: list[str]
    cut: str


def read_answer(text: str, marker: str, parse: Callable = parse_actions, prompt: str = "") -> Answer:
    """The paper's post-processing of one answer (llm_policy.py): the text after the last copy of
    `prompt` (`after_prompt`; all of it without one), stripped, cut at the first `marker`, then
    `parse`d (`parse_actions` or `parse_subtasks`)."""
    answer = after_prompt(text, prompt).strip()
    kept, _ = truncate(answer, marker)
    parsed, dropped = parse(kept)
    return Answer(parsed, dropped, answer[len(kept):])


# ----------------------------------------------------------------------------- perfect answers

_STEP = re.compile(r"^\[(\w+)\]((?:\s*<[^>]+>\s*\(\d+\))+)\s*$")
_ARG = re.compile(r"<([^>]+)>\s*\((\d+)\)")


def step_call(line: str) -> str:
    """A script line as the call a model writes: `[walk] <kitchen> (50)` -> `walk('kitchen(id:50)')`,
    `[putin] <a> (1) <b> (2)` -> `putin('a(id:1)', 'b(id:2)')`."""
    found = _STEP.match(line.strip())
    if not found:
        raise ValueError(f"not a script line: {line!r}")
    args = ", ".join(f"'{name}(id:{ident})'" for name, ident in _ARG.findall(found.group(2)))
    return f"{found.group(1)}({args})"


def action_answer(steps: Iterable[str]) -> str:
    """The action-level answer: one call per step, nothing else."""
    return "\n".join(step_call(step) for step in steps)


def subtask_line(scene, subtask) -> str:
    """The task-level line for an oracle subtask (`oracle.subtask_text`): `grab a(id:1) in b(id:2)`,
    `put a(id:1) on t(id:3)`, `switch on t(id:3)` (and `close t(id:3)`, which the paper's subtask
    filter drops: the oracle emits it only for goals outside the paper's data)."""
    return oracle.subtask_text(scene, subtask)


def embodied_answer(subtasks) -> str:
    """Embodied: every step as a call, no comments (= ReAct without its comments)."""
    return "\n".join(step_call(step) for sub in subtasks for step in sub.steps)


def react_answer(scene, text: str, subtasks) -> str:
    """ReAct (and MLDT-task per subgoal): the calls interleaved with reasoning comments in the
    paper's fixed style, ending with `# done`. The words are the kit's own."""
    lines = [f'# the goal means the task is "{describe_goal(text)}"']
    ordinal = _ordinals(scene, subtasks)
    for sub in subtasks:
        cls_p, place = scene.class_of(sub.place), _named(scene, sub.place)
        opens = any(_verb(step) == "open" for step in sub.steps)
        if sub.kind == "grab":
            cls = scene.class_of(sub.obj)
            lines.append(f"# find the {ordinal[sub.obj]}{cls}")
            if opens:
                lines.append(f"# the {_named(scene, sub.obj)} is in {place}, the {cls_p} is closed, "
                             f"so I should open the {cls_p} first")
            else:
                lines.append(f"# the {_named(scene, sub.obj)} is in {place}, "
                             f"so I should walk to the {cls_p} first")
        elif sub.kind == "put":
            cls = scene.class_of(sub.obj)
            lines.append(f"# I have grabbed the {cls}, I should grab only one item at a time, "
                         f"so put the {cls} {sub.relation} the {cls_p} first")
            tail = f", the {cls_p} is closed, so I should open the {cls_p} first" if opens else ""
            lines.append(f"# I should put the {_named(scene, sub.obj)} {sub.relation} {place}{tail}")
        elif sub.kind == "switchon":
            lines.append(f"# switch on the {cls_p}")
            lines.append(f"# when I switch on the {cls_p}, make sure it is closed")
        else:
            lines.append(f"# the goal needs the {cls_p} closed, so I should close the {cls_p}")
        lines.extend(step_call(step) for step in sub.steps)
    lines.append("# done")
    return "\n".join(lines)


def task_answer(scene, text: str, subtasks) -> str:
    """The task level: the goal-means line, then each subtask line under its comment."""
    lines = [f'# the goal means the task is "{describe_goal(text)}"']
    ordinal = _ordinals(scene, subtasks)
    for sub in subtasks:
        cls_p = scene.class_of(sub.place)
        if sub.kind == "grab":
            lines.append(f"# grab the {ordinal[sub.obj]}{scene.class_of(sub.obj)}")
        elif sub.kind == "put":
            lines.append(f"# put the {ordinal[sub.obj]}{scene.class_of(sub.obj)} {sub.relation} {cls_p}")
        else:
            lines.append(f"# {'switch on' if sub.kind == 'switchon' else 'close'} the {cls_p}")
        lines.append(subtask_line(scene, sub))
    return "\n".join(lines)


NUMBER_WORDS = ("zero one two three four five six seven eight nine ten eleven twelve".split())
ORDINAL_WORDS = ("zeroth first second third fourth fifth sixth seventh eighth ninth tenth eleventh "
                 "twelfth").split()
# Class names that read as mass nouns in the paper's goal sentences ("two milk").
MASS_NOUNS = frozenset({"milk"})


def describe_goal(text: str) -> str:
    """The goal sentence of the `# the goal means the task is "..."` line, e.g.
    `put three cutleryforks and one plate in dishwasher and switch on dishwasher`. Built from the
    goal or subgoal text, groups in the goal-level order."""
    phrases = []
    for group in split_goal(text if text.endswith(",") else text + ","):
        puts: dict[str, list[str]] = {}
        switch = closed = None
        for predicate in group.split(","):
            head, _, count = predicate.rpartition(": ")
            tokens = head.split("_")
            target = _ID.sub("", tokens[-1])
            if tokens[0] in ("on", "inside") and len(tokens) == 3:
                relation = "on" if tokens[0] == "on" else "in"
                puts.setdefault(f"{relation} {target}", []).append(_quantity(int(count), tokens[1]))
            elif tokens[0] == "turnon":
                switch = f"switch on {target}"
            elif tokens[0] == "closed":
                closed = f"close {target}"
            else:
                phrases.append(head)
        for where, objects in puts.items():
            phrases.append(f"put {_series(objects)} {where}")
        if closed and not any(where.startswith("in ") for where in puts):
            phrases.append(closed)
        if switch:
            phrases.append(switch)
    return " and ".join(phrases)


def _quantity(count: int, cls: str) -> str:
    word = NUMBER_WORDS[count] if count < len(NUMBER_WORDS) else str(count)
    if count == 1 or cls in MASS_NOUNS:
        return f"{word} {cls}"
    return f"{word} {cls}es" if cls.endswith(("s", "x", "ch", "sh")) else f"{word} {cls}s"


def _series(items: list[str]) -> str:
    if len(items) <= 2:
        return " and ".join(items)
    return ", ".join(items[:-1]) + ", and " + items[-1]


def _ordinals(scene, subtasks) -> dict[int, str]:
    """`first `, `second `... for each object id, by class, in order of appearance; empty for a
    class fetched once (`# grab the plate`)."""
    by_class: dict[str, list[int]] = {}
    for sub in subtasks:
        if sub.obj is not None and sub.kind in ("grab", "put"):
            ids = by_class.setdefault(scene.class_of(sub.obj), [])
            if sub.obj not in ids:
                ids.append(sub.obj)
    names = {}
    for ids in by_class.values():
        for index, obj in enumerate(ids, 1):
            if len(ids) == 1:
                names[obj] = ""
            else:
                names[obj] = (ORDINAL_WORDS[index] if index < len(ORDINAL_WORDS) else f"{index}th") + " "
    return names


def _named(scene, node_id: int) -> str:
    return f"{scene.class_of(node_id)}(id:{node_id})"


def _verb(step: str) -> str:
    found = _STEP.match(step.strip())
    return found.group(1) if found else ""
