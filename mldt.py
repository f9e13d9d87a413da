"""The planners: Embodied, ReAct, MLDT and its two ablations, as MLDT's released code runs them.

A planner is any object with `name: str` and `plan(task, backend) -> PlanResult` (and, optionally,
`settings() -> dict`, which evaluate.py writes into a run's manifest). `make_planner(method, demos)`
builds the kit's own, one per paper mode:

| method      | paper `--mode` | goal level        | task level            | action level           |
| ----------- | -------------- | ----------------- | --------------------- | ---------------------- |
| `embodied`  | embodied       | -                 | -                     | one prompt, whole goal |
| `react`     | react          | -                 | -                     | one prompt, whole goal |
| `mldt`      | multi-layer    | rule (split_goal) | one prompt per subgoal| one prompt per subtask |
| `mldt-goal` | task-action    | -                 | one prompt, whole goal| one prompt per subtask |
| `mldt-task` | goal-action    | rule (split_goal) | -                     | one ReAct prompt per subgoal |
| `oracle`    | -              | the sim oracle's plan, no model (the upper bound) |

Planning is open loop, as in the paper: every task-level call first (subgoal by subgoal), then one
action-level call per subtask in order, and nothing is executed until the whole plan exists.

`stop_when_decided=RULES` stops once the plan written so far can no longer change its outcome under
those rules (its last step fails, the goal holds, or it is MAX_EPISODE_LENGTH long): a long answer
is cut at that newline (llm.Until) and no further call is made, which gives the scores of the full
answers for fewer calls and tokens (docs/interfaces.md). Prompts, parsing and demo pools (N=3 is
the paper's MLDT-ft and GPT setting) are `prompts.py`'s. `reference_outputs(task, method)` gives
each call's prompt with the answer a perfect model would write (rendered from the sim oracle);
`build_demo_pools` turns those into demo pools, and `mldt demos` writes them to `data/demos/`.

Third parties add a planner by implementing the interface above, and may `register_planner` a
factory so that `make_planner` (and the command line) can build it by name.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping, Sequence

import datagen
from backends import grammar
from backends.compat import DecidedKeys
import oracle
import prompts as P
import sim
from kit import METHODS  # noqa: F401  (part of this module's contract)
from prompts import parse_actions, parse_subtasks  # noqa: F401  (part of this module's contract)

PAPER_MODES = {"embodied": "embodied", "react": "react", "mldt": "multi-layer",
               "mldt-goal": "task-action", "mldt-task": "goal-action"}

# Output levels (the `level` of each call): one per prompt kind.
GOAL_LEVELS = ("embodied", "react", "goal-action", "task")
LEVELS = GOAL_LEVELS + ("action",)
# Generation caps per call. The paper allows 32,768 tokens, prompt included; these caps only bound
# run-on generations: the longest perfect answer over the four test sets, in SmolLM2 tokens
# (bench/bench_mldt.py, results/bench/mldt.json), is action 60, embodied 1,694, goal-action 1,415,
# react 3,684, task 1,109, so every cap is at least twice that. SmolLM2's 8,192-token context is the
# tighter bound for ReAct on LongTasks with 3 demos (prompts up to ~5,700 tokens): llama.cpp stops
# there. Override per planner with max_tokens= (an int for every level, or a per-level dict).
MAX_TOKENS = {"embodied": 4096, "react": 8192, "goal-action": 4096, "task": 4096, "action": 256}
# Stop sequences: the paper cuts the answer at the first of these markers (prompts.read_answer), so
# stopping generation there gives the same parsed plan and saves the decode time of the run-on.
STOP = {"embodied": (P.GOAL_MARKER,), "react": (P.GOAL_MARKER,), "goal-action": (P.GOAL_MARKER,),
        "task": (P.GOAL_MARKER,), "action": (P.ACTION_MARKER,)}
# Levels whose answers stop_when_decided cuts while they are written: the long ones. Action-level
# answers are a few lines (capped at 256 tokens), so they are left whole and keep their transcript keys.
CUT_LEVELS = ("embodied", "react", "goal-action")
# Which pool each level of each method retrieves demos from (the paper's files without `.json`).
METHOD_POOLS = {"embodied": {"embodied": "embodied"}, "react": {"react": "react"},
                "mldt-task": {"goal-action": "goal-action"},
                "mldt": {"task": "task", "action": "action"},
                "mldt-goal": {"task": "task-action", "action": "action"}}


@dataclass
class PlanResult:
    """What a planner returns: the plan (script lines), one output per model call, their counts."""
    plan: list[str]
    outputs: list[dict] = field(default_factory=list)
    calls: int = 0
    tokens_in: int = 0
    tokens_out: int = 0
    seconds: float = 0.0
    dropped: list[str] = field(default_factory=list)

    @classmethod
    def from_completion(cls, prompt: str, completion, level: str = "embodied",
                        marker: str = P.GOAL_MARKER) -> "PlanResult":
        """The plan of one model answer (`backend.complete(prompt, ...)`), read as the kit's planners
        read theirs (P.read_answer: cut at `marker`, then script lines), with the call recorded."""
        plan, dropped, _ = P.read_answer(completion.text, marker, parse_actions, prompt)
        output = {"level": level, "prompt": prompt, "text": completion.text, "tokens_in": completion.tokens_in,
                  "tokens_out": completion.tokens_out, "seconds": completion.seconds,
                  "finish_reason": completion.finish_reason, "key": completion.key}
        return cls(plan=plan, outputs=[output], calls=1, tokens_in=completion.tokens_in,
                   tokens_out=completion.tokens_out, seconds=completion.seconds, dropped=dropped)

    def __add__(self, other: "PlanResult") -> "PlanResult":
        """Two parts of one plan, in order (a planner that makes several calls adds their results)."""
        return PlanResult(self.plan + other.plan, self.outputs + other.outputs, self.calls + other.calls,
                          self.tokens_in + other.tokens_in, self.tokens_out + other.tokens_out,
                          self.seconds + other.seconds, self.dropped + other.dropped)


class LLMPlanner:
    """One of the paper's five LLM methods with N retrieved demos per prompt."""

    def __init__(self, method: str, demos: int = 0, grammar: bool = False,
                 max_tokens: int | Mapping[str, int] | None = None,
                 trailing_comma: bool = P.FULL_GOAL_TRAILING_COMMA,
                 location_order: str = P.LOCATION_ORDER, demo_dir=None,
                 stop_when_decided: str | None = None, decided_options: Iterable[str] | None = None):
        if method not in PAPER_MODES:
            raise ValueError(f"unknown method {method!r}; methods are {', '.join(METHODS)}")
        if not isinstance(demos, int) or demos < 0:
            raise ValueError(f"demos must be a whole number >= 0, not {demos!r}")
        if location_order not in P.LOCATION_ORDERS:
            raise ValueError(f"location order {location_order!r}: choose {', '.join(P.LOCATION_ORDERS)}")
        self.name, self.method, self.demos, self.grammar = method, method, demos, bool(grammar)
        self.trailing_comma, self.location_order, self.demo_dir = trailing_comma, location_order, demo_dir
        if stop_when_decided is not None and stop_when_decided not in sim.RULE_SETS:
            raise ValueError(f"stop_when_decided must name a rule set ({', '.join(sim.RULE_SETS)}), "
                             f"not {stop_when_decided!r}")
        unknown = sorted(set(decided_options or ()) - set(sim.OPTIONS))
        if unknown:
            raise ValueError(f"decided_options: unknown rule options {unknown}; options are {', '.join(sim.OPTIONS)}")
        self.stop_when_decided = stop_when_decided
        # the options the decided check executes with: the run's (None: the rule set's defaults)
        self.decided_options = None if decided_options is None else sorted(decided_options)
        self.pools = METHOD_POOLS[method]
        caps = dict(MAX_TOKENS)
        if isinstance(max_tokens, int):
            caps = {level: max_tokens for level in caps}
        elif max_tokens:
            unknown = set(max_tokens) - set(LEVELS)
            if unknown:
                raise ValueError(f"max_tokens: unknown levels {sorted(unknown)}; levels are {LEVELS}")
            caps.update(max_tokens)
        if any(not isinstance(v, int) or v < 1 for v in caps.values()):
            raise ValueError(f"max_tokens must be positive whole numbers, not {caps}")
        self.max_tokens = {level: caps[level] for level in self.pools}

    def settings(self) -> dict:
        out = {"method": self.method, "paper_mode": PAPER_MODES[self.method], "demos": self.demos,
               "grammar": self.grammar, "max_tokens": dict(self.max_tokens),
               "stop": {level: list(STOP[level]) for level in self.pools},
               "full_goal_trailing_comma": self.trailing_comma, "location_order": self.location_order}
        if self.stop_when_decided:
            out["stop_when_decided"] = self.stop_when_decided
            if self.decided_options is not None:
                out["decided_options"] = list(self.decided_options)
        if self.demos:
            out["demo_retrieval"] = {
                "scorer": P.SCORER, "tie_break": P.TIE_BREAK,
                "pools": {pool: self._pool(pool).sha256 for pool in sorted(set(self.pools.values()))}}
        return out

    # ------------------------------------------------------------------ the one flow

    def plan(self, task, backend) -> PlanResult:
        grammars: dict[str, str | None] = {}

        def respond(level, prompt, unit, until=None):
            if level not in grammars:
                grammars[level] = self._grammar(level, task.scene) if self.grammar else None
            kwargs = {"grammar": grammars[level]} if grammars[level] else {}
            if until is not None:
                kwargs["until"] = until
            done = backend.complete(prompt, max_tokens=self.max_tokens[level], stop=STOP[level], **kwargs)
            return {"text": done.text, "tokens_in": done.tokens_in, "tokens_out": done.tokens_out,
                    "seconds": done.seconds, "finish_reason": done.finish_reason,
                    "key": getattr(done, "key", None)}

        plan, outputs = self._flow(task, respond)
        return PlanResult(plan=plan, outputs=outputs, calls=len(outputs),
                          tokens_in=sum(o["tokens_in"] for o in outputs),
                          tokens_out=sum(o["tokens_out"] for o in outputs),
                          seconds=sum(o["seconds"] for o in outputs),
                          dropped=[line for o in outputs for line in o["dropped"]])

    def reference_records(self, task, reference: "Reference | None" = None) -> list[dict]:
        """Every call the method makes on `task` when each answer is the perfect one (see
        `Reference`; pass one to reuse it across methods): the outputs records of `plan`, each
        with `answer` (= `text`) and `pool`."""
        reference = reference or Reference(task)

        def respond(level, prompt, unit, until=None):
            return {"text": reference.answer(level, unit), "tokens_in": 0, "tokens_out": 0,
                    "seconds": 0.0, "finish_reason": "reference", "key": None}

        _, outputs = self._flow(task, respond)
        for output in outputs:
            output["answer"] = output["text"]
        return outputs

    def _flow(self, task, respond) -> tuple[list[str], list[dict]]:
        scene, outputs = task.scene, []
        text = P.goal_text(scene, task.goal)
        decided, until = self._decider(task)
        plan: list[str] = []

        def ask(level, unit, header, render, marker, parse):
            """One call: `render(demos)` is its prompt, with the demos retrieved for `unit`."""
            pool = self.pools[level]
            query = P.match_task(unit) if level == "action" else P.match_goal(unit)
            prompt = render(self._pool(pool).top(query, self.demos) if self.demos else [])
            reply = respond(level, prompt, unit, until(level, prompt, marker, parse, plan))
            parsed, dropped, cut = P.read_answer(reply["text"], marker, parse, prompt)
            outputs.append({"level": level, "prompt": prompt, **reply, "unit": unit, "pool": pool,
                            "header": header, "truncated": bool(cut), "parsed": parsed,
                            "dropped": dropped})
            return parsed

        def goal_call(level, header, unit, parse):
            location = P.location_line(scene, unit, self.location_order)
            return ask(level, unit, header, lambda demos: P.goal_prompt(header, location, unit, demos),
                       P.GOAL_MARKER, parse)

        def action_call(subtask):
            return ask("action", subtask, P.action_header(), lambda demos: P.action_prompt(subtask, demos),
                       P.ACTION_MARKER, parse_actions)

        full = P.full_goal(text, self.trailing_comma)
        if self.method in ("embodied", "react"):
            plan += goal_call(self.method, P.action_header(), full, parse_actions)
        elif self.method == "mldt-task":
            for subgoal in P.split_goal(text):
                if decided(plan):
                    break
                plan += goal_call("goal-action", P.action_header(), subgoal, parse_actions)
        else:
            units = P.split_goal(text) if self.method == "mldt" else [full]
            if self.stop_when_decided:      # subgoal by subgoal, so later task-level calls are saved too
                for unit in units:
                    if decided(plan):
                        break
                    for subtask in goal_call("task", P.task_header(), unit, parse_subtasks):
                        if decided(plan):
                            break
                        plan += action_call(subtask)
            else:
                subtasks: list[str] = []
                for unit in units:
                    subtasks += goal_call("task", P.task_header(), unit, parse_subtasks)
                for subtask in subtasks:
                    plan += action_call(subtask)
        return plan, outputs

    def _decider(self, task):
        """decided(plan) and until(level, prompt, marker, parse, plan so far) for stop_when_decided:
        whether the executor's outcome of a plan can no longer change, and the llm.Until that cuts
        an answer of a CUT_LEVELS level there (None elsewhere and when the option is off)."""
        rules = self.stop_when_decided
        if not rules:
            return (lambda plan: False), (lambda *_: None)
        options = self.decided_options if self.decided_options is not None else sorted(sim.DEFAULT_OPTIONS[rules])
        keys = DecidedKeys(rules, options, sim.OPTIONS, task.goal, task.scene.to_graph())

        def decided(plan: list[str]) -> bool:
            if len(plan) >= sim.MAX_EPISODE_LENGTH:
                return True
            execution = sim.execute(task.scene, plan, task.goal, rules=rules, options=options)
            return not execution.executable or execution.success

        def until(level, prompt, marker, parse, before):
            if level not in CUT_LEVELS:
                return None
            before = list(before)
            return keys.until(level, before,
                              lambda text: decided(before + P.read_answer(text, marker, parse, prompt).parsed))

        return decided, until

    def _pool(self, name: str):
        return P.load_pool(name, self.demo_dir)

    def _grammar(self, level: str, scene) -> str:
        if level == "task":
            return grammar.task_grammar(scene_objects(scene, "GRABBABLE"),
                                        scene_objects(scene, "places"),
                                        scene_objects(scene, "HAS_SWITCH"))
        return grammar.action_grammar(scene_objects(scene), comments=level in ("react", "goal-action"))


class OraclePlanner:
    """The sim oracle's plan, no model: the upper bound of every method."""
    name = "oracle"

    def settings(self) -> dict:
        return {"method": "oracle"}

    def plan(self, task, backend=None) -> PlanResult:
        return PlanResult(plan=list(oracle.oracle_plan(task.scene, task.goal)))

    def reference_records(self, task, reference=None) -> list[dict]:
        return []


PLANNERS: dict[str, Callable[..., object]] = {
    **{method: (lambda m: lambda demos=0, **options: LLMPlanner(m, demos, **options))(method)
       for method in PAPER_MODES},
    "oracle": lambda demos=0, **options: OraclePlanner(),
}


def register_planner(name: str, factory: Callable[..., object]) -> None:
    """Make `make_planner(name, demos, **options)` build planners with `factory(demos=..., **options)`."""
    if name in PLANNERS:
        raise ValueError(f"a planner named {name!r} exists already")
    PLANNERS[name] = factory


def make_planner(method: str, demos: int = 0, **options):
    """A planner for one of METHODS (or a registered one). Options of the LLM methods: grammar,
    max_tokens (an int or a per-level dict), trailing_comma, location_order, demo_dir."""
    try:
        factory = PLANNERS[method]
    except KeyError:
        raise ValueError(f"unknown method {method!r}; methods are {', '.join(PLANNERS)}") from None
    return factory(demos=demos, **options)


def reference_outputs(task, method: str, **options) -> list[tuple[str, str, str]]:
    """(level, prompt, perfect answer) for every call `method` makes on `task`; a backend answering
    each prompt with its answer makes the planner reproduce the oracle's plan (100 % SR)."""
    planner = make_planner(method, **options)
    return [(o["level"], o["prompt"], o["answer"]) for o in planner.reference_records(task)]


# ----------------------------------------------------------------------------- perfect answers


class Reference:
    """The answers a perfect model would write for a task, at every level and unit, rendered from
    the sim oracle's subtasks: the whole goal in the oracle's order (its first choice is the
    goal-level order), each subgoal with the subtasks serving its target id."""

    def __init__(self, task):
        scene, self.scene = task.scene, task.scene
        self.text = P.goal_text(scene, task.goal)
        self.everything = list(oracle.oracle(scene, task.goal))
        self.by_unit = dict(group_subtasks(self.text, self.everything, task.task_id))
        self.steps: dict[str, tuple[str, ...]] = {}
        for sub in self.everything:
            line = P.subtask_line(scene, sub)
            if self.steps.setdefault(line, tuple(sub.steps)) != tuple(sub.steps):
                raise RuntimeError(f"the oracle gives two different step lists for {line!r}")

    def subtasks(self, unit: str):
        if unit in (self.text, self.text.removesuffix(",")):
            return self.everything
        try:
            return self.by_unit[unit]
        except KeyError:
            raise KeyError(f"no reference for goal text {unit!r}") from None

    def answer(self, level: str, unit: str) -> str:
        if level == "action":
            try:
                return P.action_answer(self.steps[unit])
            except KeyError:
                raise KeyError(f"no reference for subtask {unit!r}") from None
        subs = self.subtasks(unit)
        if level == "embodied":
            return P.embodied_answer(subs)
        if level in ("react", "goal-action"):
            return P.react_answer(self.scene, unit, subs)
        if level == "task":
            return P.task_answer(self.scene, unit, subs)
        raise ValueError(f"unknown level {level!r}")


def group_subtasks(text: str, subtasks: Sequence, task_id: str = "") -> list[tuple[str, list]]:
    """Subtasks grouped by subgoal: [(subgoal text, its subtasks)] in goal-level order. A grab
    belongs to the subgoal of the next put of the same object, everything else to its place."""
    subgoals = P.split_goal(text)
    index = {P.subgoal_target(subgoal): n for n, subgoal in enumerate(subgoals)}
    groups: list[list] = [[] for _ in subgoals]
    for position, sub in enumerate(subtasks):
        target = sub.place
        if sub.kind == "grab":
            target = next((later.place for later in subtasks[position + 1:]
                           if later.kind == "put" and later.obj == sub.obj), None)
        if target not in index:
            raise RuntimeError(f"task {task_id}: oracle subtask {sub} serves no target of the goal")
        groups[index[target]].append(sub)
    return list(zip(subgoals, groups))


def scene_objects(scene, kind: str | None = None) -> list[tuple[str, int]]:
    """(class name, id) of the scene's nodes in graph order, the character left out, for backends/grammar.py:
    all of them, those with a property (`GRABBABLE`, `HAS_SWITCH`), or `places` (rooms, containers
    and surfaces: where a task-level line can say an object is or goes)."""
    chosen = []
    for node in scene.to_graph()["nodes"]:
        properties = set(node.get("properties") or ())
        if node["class_name"] == "character":
            continue
        if kind == "places":
            keep = node.get("category") == "Rooms" or bool(properties & {"CONTAINERS", "SURFACES"})
        else:
            keep = kind is None or kind in properties
        if keep:
            chosen.append((node["class_name"], node["id"]))
    return chosen


# ----------------------------------------------------------------------------- demo pools


def build_demo_pools(tasks: Iterable) -> dict[str, list[dict]]:
    """Demo pools from (training) tasks: each method's reference calls as `{"match", "content"}`
    entries, per pool, deduplicated and sorted. The action pool takes MLDT's and MLDT-goal's
    action-level pairs (the same pairs, as in the paper)."""
    pools: dict[str, set[tuple[str, str]]] = {name: set() for name in P.POOLS}
    planners = [LLMPlanner(method) for method in PAPER_MODES]
    for task in tasks:
        try:
            reference = Reference(task)
        except sim.OracleError as err:
            raise ValueError(f"task {task.task_id}: no reference answers, the oracle cannot plan it "
                             f"({err}); fix or drop the task") from None
        for planner in planners:
            for record in planner.reference_records(task, reference):
                unit = record["unit"]
                match = P.match_task(unit) if record["level"] == "action" else P.match_goal(unit)
                content = P.demo_content(record["prompt"], record["header"], record["answer"])
                pools[record["pool"]].add((match, content))
    return {name: [{"match": m, "content": c} for m, c in sorted(entries)]
            for name, entries in pools.items()}


# ----------------------------------------------------------------------------- command line


def register(subparsers) -> None:
    demos_cmd = subparsers.add_parser(
        "demos", help="build the demo pools (data/demos/) from the training split",
        description="Render every method's perfect answers on the training tasks and write the six "
                    "demo pools as data/demos/<pool>.jsonl.gz (deterministic bytes, atomic writes).")
    demos_cmd.add_argument("--dataset", default="train", help="dataset of the source tasks (train)")
    demos_cmd.add_argument("--split", default="train", help="split of the source tasks (train)")
    demos_cmd.add_argument("--out", default=None, help="output folder (default data/demos)")
    demos_cmd.add_argument("--limit", type=int, default=None, help="use only the first N tasks")
    demos_cmd.set_defaults(run=_demos_command)

    show = subparsers.add_parser(
        "prompts", help="print a method's prompts and perfect answers for one task",
        description="Print every prompt a method sends on one task, each with the answer a perfect "
                    "model would write (what the demo pools and the training corpora hold).")
    show.add_argument("--dataset", default="indistribution")
    show.add_argument("--split", default="test")
    show.add_argument("--task", default=None, help="task id (default: the first task)")
    show.add_argument("--method", default="mldt", choices=list(PAPER_MODES))
    show.add_argument("--demos", type=int, default=0)
    show.set_defaults(run=_prompts_command)


def _demos_command(args) -> int:
    try:
        tasks = datagen.load_tasks(args.dataset, args.split)[:args.limit]
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    started = time.perf_counter()
    try:
        pools = build_demo_pools(tasks)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for name in P.POOLS:
        path = P.write_pool(P.pool_path(name, args.out), pools[name])
        print(f"{path}: {len(pools[name])} demos, {path.stat().st_size} bytes")
    print(f"built from {len(tasks)} {args.dataset}/{args.split} tasks in {time.perf_counter() - started:.1f} s")
    return 0


def _prompts_command(args) -> int:
    try:
        tasks = datagen.load_tasks(args.dataset, args.split)
        task = next(t for t in tasks if args.task in (None, t.task_id))
    except StopIteration:
        print(f"error: no task {args.task!r} in {args.dataset}/{args.split}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, P.DemoPoolError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for level, prompt, answer in reference_outputs(task, args.method, demos=args.demos):
        print(f"===== {level} prompt =====\n{prompt}===== perfect answer =====\n{answer}\n")
    return 0
