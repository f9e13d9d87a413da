"""Every parser of model text, and `sim.parse_line`, on generated hostile strings: no exception, the
paper's results on ordinary lines, and linear time, shown by counting work instead of timing it.

How linear time is counted: every compiled pattern of sim.py and prompts.py (and any call through
their `re` module) is replaced by a spy that records how many characters each call is handed. A
backtracking pattern run on a bounded window costs at most a constant, so the parsers pass when
(1) no pattern but the few whose one attempt is linear by their form (LINEAR_BY_FORM) is ever handed
more than MAX_WINDOW characters, and (2) doubling the input at most doubles the number of calls and
the characters handed to the LINEAR_BY_FORM patterns. The spy fails at once on an over-long window,
before the pattern runs (on the old code the cubic one takes seconds on these inputs)."""
from __future__ import annotations

import contextlib
import re

from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import grade
import prompts
import sim
from rules import ARITY

MAX_WINDOW = 500
# Anchored (`^`, or run with .match) or literal-led, with each quantifier stopping at a character
# the next token needs (`\w+` before `\(` or `\]`, `\d+` before `\)` or `>`): one attempt is linear
# in what it is handed, and a literal-led search tries each start once.
LINEAR_BY_FORM = {"prompts._ONE_ARG", "prompts._TWO_ARGS", "prompts._ID", "sim._ACTION_RE", "sim._AGENT_RE"}

SETTINGS = settings(max_examples=300, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])
TOKENS = ["<", ">", "(", ")", "[", "]", "'", '"', ",", ":", " ", "  ", "\t", "\n", "\r", "#", ".", "id:",
          "(id:", "walk", "[walk]", "grab", "put", "putin", "switch on", " in ", " on ", "<char0>", "kitchen",
          "1", "50", "1.319", "\u0665", "\uff15", "\u2028", "\u202e", "\x00", "\ufeff", "\ud800", "\U0001f600",
          "# key object location:", "# task:", "walk('kitchen(id:50)')", "putin('a(id:1)','b(id:2)')",
          "grab cup(id:1) in cabinet(id:2)", "1" * 600, "<a>(" * 40, "grab " * 40]
HOSTILE = (st.lists(st.sampled_from(TOKENS), max_size=40).map("".join) | st.text(max_size=300))


class _Spy:
    """A compiled pattern that records the characters each call is handed."""

    def __init__(self, name: str, pattern: re.Pattern, log: list):
        self._name, self._pattern, self._log = name, pattern, log

    def _record(self, string, pos=0, endpos=None) -> None:
        span = max(0, min(len(string), len(string) if endpos is None else endpos) - pos)
        assert self._name in LINEAR_BY_FORM or span <= MAX_WINDOW, \
            f"{self._name} handed {span} characters: its time is not bounded"
        self._log.append((self._name, span))

    def __getattr__(self, attr):
        method = getattr(self._pattern, attr)
        if attr in ("match", "search", "fullmatch", "finditer", "findall", "split"):
            def call(string, *args):
                self._record(string, *args[:2])
                return method(string, *args)
            return call
        if attr in ("sub", "subn"):
            def replace(repl, string, *args):
                self._record(string)
                return method(repl, string, *args)
            return replace
        return method


class _ReSpy:
    """The `re` module as a parser module sees it: module-level calls go through a spy too."""

    def __init__(self, module: str, log: list):
        self._module, self._log = module, log

    def __getattr__(self, attr):
        function = getattr(re, attr)
        if attr in ("match", "search", "fullmatch", "finditer", "findall", "split", "sub", "subn"):
            def call(pattern, *args, **kwargs):
                return getattr(_Spy(f"{self._module}.re:{pattern}", re.compile(pattern), self._log), attr)(
                    *args, **kwargs)
            return call
        return function


@contextlib.contextmanager
def spied():
    """Spies in place of every pattern of sim and prompts; yields the log of (pattern, characters)."""
    log: list = []
    saved = []
    for module in (sim, prompts):
        for name, value in list(vars(module).items()):
            if isinstance(value, re.Pattern):
                saved.append((module, name, value))
                setattr(module, name, _Spy(f"{module.__name__}.{name}", value, log))
        saved.append((module, "re", module.re))
        module.re = _ReSpy(module.__name__, log)
    cache = dict(sim._PARSE_CACHE)
    sim._PARSE_CACHE.clear()                  # a cached line would hide the work of parsing it
    try:
        yield log
    finally:
        for module, name, value in saved:
            setattr(module, name, value)
        sim._PARSE_CACHE.update(cache)


def parse_everything(text: str) -> None:
    """`text` through every parser of model text, as the planners and the grader use them."""
    for line in [text, *sim.script_lines(text)]:
        assert isinstance(sim.parse_line(line), (sim.Step, sim.ScriptError))
    script, dropped = prompts.parse_actions(text)
    assert all(isinstance(x, str) for x in script + dropped)
    for line in script:
        assert isinstance(sim.parse_line(line), (sim.Step, sim.ScriptError))
    subtasks, dropped = prompts.parse_subtasks(text)
    assert all("\n" not in x and x == x.strip() and x for x in subtasks + dropped)
    for unit in [text, *subtasks]:
        assert isinstance(prompts.match_task(unit), str) and isinstance(prompts.match_goal(unit), str)
    for marker in (prompts.GOAL_MARKER, prompts.ACTION_MARKER):
        kept, cut = prompts.truncate(text, marker)
        assert marker not in kept and cut == (marker in text)
    for method in grade.OUTPUT_FORMATS:
        for is_list in (False, True):
            plan, dropped, cut = grade.plan_from_output([text, text], method, is_list)
            assert all(isinstance(sim.parse_line(step), (sim.Step, sim.ScriptError)) for step in plan)


# ----------------------------------------------------------------------------- no exception, bounded work

@SETTINGS
@given(HOSTILE)
@example("walk('kitchen(id:" + "1" * 5000 + ")')")                      # issue 32, defect 1
@example("[walk] <kitchen> (" + "1" * 5000 + ")")
@example("[walk] " + "<a>(" * 2000)                                     # defect 10: cubic before
@example("grab " * 4000)                                                # defect 10: quadratic before
@example("grab " * 200 + " in " + "x" * 600)
def test_parsers_never_raise_and_hand_patterns_bounded_windows(text):
    with spied():
        parse_everything(text)


def test_parse_line_refuses_what_is_not_a_value():
    for value in (None, 12, b"[walk] <kitchen> (50)", ["[walk]"]):
        assert isinstance(sim.parse_line(value), sim.ScriptError)


FAMILIES = {
    "nested params": lambda n: "[walk] " + "<a>(" * n,
    "unclosed names": lambda n: "[putin] " + "<" * n + ">" * n,
    "grab repeated": lambda n: "grab " * n,
    "one long put": lambda n: "put " + "x " * n + "in",
    "many subtask lines": lambda n: "grab a(id:1) in b(id:2)\n" * n,
    "long id call": lambda n: "walk('kitchen(id:" + "1" * n + ")')",
    "calls and comments": lambda n: ("walk('kitchen(id:50)')\n# think\nputin('a(id:1)','b(id:2)')\n") * n,
    "markers": lambda n: ("# task: " + "<a>(" * 10 + "\n") * n,
    "ids": lambda n: "(id:" * n + "(id:1)" * n,
}


def work(text: str) -> tuple[int, int]:
    """Pattern calls, and characters handed to the LINEAR_BY_FORM patterns, to parse `text`."""
    with spied() as log:
        parse_everything(text)
    return len(log), sum(span for name, span in log if name in LINEAR_BY_FORM)


def test_doubling_the_input_at_most_doubles_the_work():
    for family, make in FAMILIES.items():
        small, large = work(make(1000)), work(make(2000))
        assert large[0] <= 2 * small[0] + 8, (family, small, large)
        assert large[1] <= 2 * small[1] + 64, (family, small, large)


# ----------------------------------------------------------------------------- the paper's results

_VH_PARAM = re.compile(r"<(.+?)>\s*\((.+?)\)")          # VirtualHome's pattern, as the old code ran it


def virtualhome_parse(line: str):
    """The old `sim._parse`: a Step, or (error type, message)."""
    text = sim._AGENT_RE.sub("", line.strip())
    match = sim._ACTION_RE.match(text)
    if not match:
        return "parse", "Cannot parse action"
    action = match.group(1).lower()
    if action not in ARITY:
        return "unknown_action", f'Unknown action "{action.upper()}"'
    args = []
    for param in _VH_PARAM.finditer(text, match.end()):
        found = sim._ID_RE.fullmatch(param.group(2).strip())
        if not found:
            return "parse", f'Cannot parse instance id "{param.group(2)}"'
        args.append((param.group(1).strip().lower().replace(" ", "_"), int(found.group(1))))
    if len(args) != ARITY[action]:
        return "parse", (f'Wrong number of parameters for "{action.upper()}". '
                         f"Got {len(args)}, expected {ARITY[action]}")
    return sim.Step(action, tuple(args))


SCRIPT_TOKENS = ["<", ">", "(", ")", " ", "\t", "\r", "\u2028", "\u3000", "[walk]", "[putin]", "[grab]",
                 "[open]", "[fly]", "<char0>", "kitchen", "a b", "1", "50", "1.319", ".", "\u0665", "x"]


@settings(max_examples=1500, deadline=None, derandomize=True, database=None)
@given(st.lists(st.sampled_from(SCRIPT_TOKENS), max_size=14).map("".join))
@example("[putin] <plate> (333) <dishwasher> (152)")
@example("[walk] <a>(x<b> (1)")
@example("[walk] <a> (1) trailing <b> (2")
def test_parse_line_reads_what_virtualhome_reads(line):
    got = sim.parse_line(line)
    expected = virtualhome_parse(line)
    assert (got if isinstance(got, sim.Step) else (got.error_type, got.message)) == expected


def paper_subtasks(text: str) -> tuple[list[str], list[str]]:
    subtasks, dropped = [], []
    for line in text.split("\n"):
        line = line.strip()
        if not line:
            continue
        if (not line.startswith("#") and line.split(" ")[0] in ("grab", "put", "switch")
                and (re.search(r"(grab|put) (.+) (in|on) (.+)", line) or re.search(r"switch on (.+)", line))):
            subtasks.append(line)
        else:
            dropped.append(line)
    return subtasks, dropped


def paper_match_task(subtask: str) -> str:
    found = re.findall(r"(grab|put) (.+) (in|on)", subtask)
    if found:
        subtask = subtask.replace(found[0][1], "something")
    return re.sub(r"\(id:\d+\)", "", subtask)


TASK_TOKENS = ["grab", "put", "switch", "switch on", " ", "in", "on", " in ", " on ", "cup(id:1)", "(id:",
               "12)", "#", "\n", "a", "something"]


@settings(max_examples=1500, deadline=None, derandomize=True, database=None)
@given(st.lists(st.sampled_from(TASK_TOKENS), max_size=16).map("".join))
def test_subtask_filter_and_demo_query_are_the_papers(text):
    assert prompts.parse_subtasks(text) == paper_subtasks(text)
    assert prompts.match_task(text) == paper_match_task(text)
    assert prompts.match_goal(text) == re.sub(r"\(id:\d+\)", "", text)


def test_over_long_lines_are_no_subtasks_nor_script_lines():
    line = "grab cup(id:1) in cabinet(id:2) " + "x" * prompts.MAX_LINE_CHARS
    assert prompts.parse_subtasks(line) == ([], [line.strip()])
    assert prompts.match_task(line) == line.replace("(id:1)", "").replace("(id:2)", "")
    step = sim.parse_line("[walk] <" + "k" * sim.MAX_LINE_CHARS + "> (1)")
    assert isinstance(step, sim.ScriptError) and step.error_type == "parse"
    assert isinstance(sim.parse_line("[walk] <kitchen>\n(1)"), sim.ScriptError)


def test_other_digits_are_ids_as_in_virtualhome():
    """`\\d` also matches Arabic-Indic and fullwidth digits; the paper's regex does, so the kit keeps it."""
    assert sim.parse_line("[walk] <kitchen> (\u0665\u0660)") == sim.Step("walk", (("kitchen", 50),))
    assert sim.parse_line("[walk] <kitchen> (\uff15\uff10)") == sim.Step("walk", (("kitchen", 50),))
    assert prompts.parse_actions("walk('kitchen(id:\u0665\u0660)')")[0] == ["[walk] <kitchen> (\u0665\u0660)"]
