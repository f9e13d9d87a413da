"""The oracle planner and min-steps, over the world of `sim.py`.

* `oracle(scene, goal)`: a shortest plan in MLDT's canonical subtask shapes (one grab and one put per
  object: `walk <room>; grab` or `walk <c>; open; grab; close`, then `walk <t>; putback` or `walk <t>;
  open; putin; close`; `switchon` last in its group), planned group by group (target ids in
  first-appearance order, mldt.py's goal-level rule) on one evolving state and verified by executing
  it under `mldt` rules with ORACLE_OPTIONS (no UNITY). Instances: never one already at its target;
  those not in a container first (4/6 steps instead of 6/8), then those not inside a switchable
  appliance, then by id. Opening a switched-on appliance fails under ORACLE_OPTIONS (as in
  VirtualHome), and the oracle never does it: when a group must take an object out of an appliance
  an earlier group switches on, other group orders are tried, and as a last resort those switch-ons
  move to the end of the plan. `subgoal_plans_compose` says whether per-subgoal oracle plans, each
  planned alone, concatenate to a success under ORACLE_OPTIONS (false exactly in that case).
* `min_steps` is the paper's complexity formula (mldt-protocol 7.5); the oracle plan has that length
  whenever the formula's assumptions hold (containers start closed, no instance at its target or
  inside a switchable appliance, every switched-on target also receives an object).

`sim.OracleError` when no plan exists: too few free instances, a putin target that cannot be opened, a
goal kind other than on/inside/closed/turnon.
"""
from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass

from rules import DEFAULT_OPTIONS, UNITY, State
# The oracle plans with sim's own step runner and goal counting, so that its plans and the executor agree.
from sim import (EDGE_KINDS, GoalKey, OracleError, Scene, execute, goal_count, parse_goal, parse_goal_key, run_line,
                 step_line)

# The oracle and subgoal_plans_compose keep VirtualHome's checks (mldt without UNITY): the oracle's plans,
# and the datagen filter, stay what they were before the Unity relaxations.
ORACLE_OPTIONS = DEFAULT_OPTIONS["mldt"] - {UNITY}


class _OrderError(OracleError):
    """A plan step fails in this order of the subgoals; another order may work."""


@dataclass(frozen=True)
class Subtask:
    """One MLDT subtask. kind `grab` (place = the object's location), `put` (place = target, relation
    `in`/`on`), `switchon` (place = appliance), or `close` (place = container; only when a goal asks
    an initially open container to be closed without putting anything in it, never in LID data)."""
    kind: str
    obj: int | None
    place: int
    relation: str | None
    steps: tuple[str, ...]


def subtask_text(scene: Scene, sub: Subtask) -> str:
    """MLDT's task-level line: `grab plate(id:333) in kitchencabinet(id:131)`, `put ... on ...`,
    `switch on stove(id:150)`, `close fridge(id:149)`."""
    def name(i):
        return f"{scene.class_of(i)}(id:{i})"
    if sub.kind == "grab":
        return f"grab {name(sub.obj)} in {name(sub.place)}"
    if sub.kind == "put":
        return f"put {name(sub.obj)} {sub.relation} {name(sub.place)}"
    if sub.kind == "switchon":
        return f"switch on {name(sub.place)}"
    return f"close {name(sub.place)}"


def goal_groups(goal: Mapping[str, int]) -> list[dict[str, int]]:
    """MLDT's goal-level rule: keys with count > 0 grouped by target id, first-appearance order."""
    groups: dict[int, dict[str, int]] = {}
    for key, count in goal.items():
        if count > 0:
            groups.setdefault(parse_goal_key(key).target, {})[key] = count
    return list(groups.values())


def oracle(scene: Scene, goal: Mapping[str, int]) -> list[Subtask]:
    """A shortest plan in MLDT's canonical shapes that `mldt` rules execute to success."""
    groups = goal_groups(goal)
    for gk, count in parse_goal(goal):
        if count > 0 and gk.kind not in ("on", "inside", "closed", "turnon"):
            raise OracleError(f"the oracle plans on_, inside_, closed_ and turnon_ goals, not {gk.key!r}")
        if count > 0 and not scene.has_node(gk.target):
            raise OracleError(f"goal {gk.key!r} names node {gk.target}, which is not in the scene")
    reason = None
    orders = itertools.islice(itertools.permutations(range(len(groups))), 720)
    attempts = [(order, False) for order in orders] + [(tuple(range(len(groups))), True)]
    for order, defer in attempts:
        try:
            subtasks = _plan_groups(scene, [groups[i] for i in order], defer)
        except _OrderError as err:
            reason = reason or str(err)
            continue
        plan = [s for sub in subtasks for s in sub.steps]
        result = execute(scene, plan, goal, rules="mldt", options=ORACLE_OPTIONS)
        if result.success:
            return subtasks
        reason = reason or f"the plan fails: {result.message or 'goal not reached'}"
    raise OracleError(f"no plan found for goal {dict(goal)}: {reason}")


def oracle_plan(scene: Scene, goal: Mapping[str, int]) -> list[str]:
    return [s for sub in oracle(scene, goal) for s in sub.steps]


def subgoal_plans_compose(scene: Scene, goal: Mapping[str, int]) -> bool:
    """Whether the oracle plans of the subgoals, each planned alone on `scene` and concatenated in
    group order, reach the whole goal. False only when a subgoal has to take an object out of an
    appliance that an earlier subgoal switches on (a datagen filter for per-subgoal planners)."""
    try:
        plan = [line for group in goal_groups(goal) for line in oracle_plan(scene, group)]
    except OracleError:
        return False
    return execute(scene, plan, goal, options=ORACLE_OPTIONS).success


def _plan_groups(scene: Scene, groups: list[dict[str, int]], defer_switchon: bool = False) -> list[Subtask]:
    """Plan the groups in order on one evolving state. `defer_switchon` (the last resort, when appliances
    that get switched on hold each other's goal objects) moves to the end of the plan every switch-on
    whose appliance holds an object a later group will take."""
    st = State(scene, ORACLE_OPTIONS)
    subtasks: list[Subtask] = []
    deferred: list[int] = []

    def emit(kind, obj, place, relation, steps):
        for line in steps:
            fail = run_line(st, line, 0, True, [])
            if fail is not None:
                raise _OrderError(f"{kind} subtask step {line!r} fails: {fail[1]}")
        subtasks.append(Subtask(kind, obj, place, relation, tuple(steps)))

    for pos, group in enumerate(groups):
        keys = parse_goal(group)
        for gk, count in keys:
            if gk.kind in ("on", "inside"):
                for obj in _choose(st, gk, count):
                    emit("grab", obj, *_grab_shape(st, obj))
                    emit("put", obj, gk.target, "in" if gk.kind == "inside" else "on",
                         _put_shape(st, obj, gk.target, gk.kind))
        for gk, count in keys:
            target = gk.target
            if gk.kind == "closed" and "CLOSED" not in st.states(target):
                walk = [] if st.is_close(target) else [step_line("walk", scene, target)]
                emit("close", None, target, None, walk + [step_line("close", scene, target)])
        now = [gk.target for gk, _ in keys if gk.kind == "turnon"]
        if defer_switchon:
            later = {st.location_of(obj) for g in groups[pos + 1:] for gk, count in parse_goal(g)
                     if gk.kind in ("on", "inside") for obj in _choose(st, gk, count)}
            deferred.extend(t for t in now if t in later)
            now = [t for t in now if t not in later]
        _switch_on(st, now, emit)
    _switch_on(st, deferred, emit)
    return subtasks


def _switch_on(st: State, targets: list[int], emit) -> None:
    for target in targets:
        if "ON" not in st.states(target):
            walk = [] if st.is_close(target) else [step_line("walk", st.scene, target)]
            emit("switchon", None, target, None, walk + [step_line("switchon", st.scene, target)])
    targets.clear()


def _choose(st: State, gk: GoalKey, count: int) -> list[int]:
    rel = EDGE_KINDS[gk.kind]
    need = count - goal_count(st, gk, count)[0]
    if need <= 0:
        return []
    free = [o for o in st.scene.ids_of_class(gk.cls)
            if o != gk.target and not st.has_edge(o, rel, gk.target) and not st.holding(o)]

    def cost(obj):
        loc = st.location_of(obj)
        contained = not st.is_room(loc)
        return (contained, contained and "HAS_SWITCH" in st.props(loc), obj)
    free.sort(key=cost)
    if len(free) < need:
        raise OracleError(f"{gk.key} needs {need} more {gk.cls} but only {len(free)} are not already there")
    return free[:need]


def _grab_shape(st: State, obj: int) -> tuple[int, None, list[str]]:
    scene, loc = st.scene, st.location_of(obj)
    if not st.is_room(loc) and "CLOSED" in st.states(loc):
        steps = [step_line("walk", scene, loc), step_line("open", scene, loc), step_line("grab", scene, obj),
                 step_line("close", scene, loc)]
    else:
        steps = [step_line("walk", scene, loc), step_line("grab", scene, obj)]
    return loc, None, steps


def _put_shape(st: State, obj: int, target: int, kind: str) -> list[str]:
    scene = st.scene
    walk = step_line("walk", scene, target)
    if kind == "on":
        return [walk, step_line("putback", scene, obj, target)]
    if "CAN_OPEN" not in st.props(target):
        raise OracleError(f"{scene.class_of(target)} ({target}) cannot be opened, so mldt rules reject putin")
    opening = [step_line("open", scene, target)] if "CLOSED" in st.states(target) else []
    return [walk] + opening + [step_line("putin", scene, obj, target), step_line("close", scene, target)]


def min_steps(graph, goal: Mapping[str, int]) -> int:
    """The paper's complexity formula (`compute_task_complexity`) on the raw graph (or a Scene).

    turn* +1; inside n: 6 per "outside" instance, 8 per further one; on: 4 and 6; closed 0. An instance
    is "outside" when, scanning its outgoing edges last to first, the first INSIDE/ON edge is ON.
    The key kind is found by substring ('turn', then 'inside', then 'on'), as the original does; keys
    with count 0 add nothing.
    """
    if isinstance(graph, Scene):
        graph = graph.to_graph()
    classes: dict[str, list[int]] = {}
    for node in graph["nodes"]:
        classes.setdefault(node["class_name"], []).append(node["id"])
    last_rel: dict[int, str] = {}
    for edge in graph["edges"]:            # the last INSIDE/ON edge wins = first scanning backwards
        if edge["relation_type"] in ("INSIDE", "ON"):
            last_rel[edge["from_id"]] = edge["relation_type"]
    total = 0
    for key, count in goal.items():
        if count <= 0:
            continue
        if "turn" in key:
            total += 1
            continue
        if "inside" in key:
            near, far = 6, 8
        elif "on" in key:
            near, far = 4, 6
        else:
            continue
        cls = "_".join(key.split("_")[1:-1])
        outside = sum(1 for i in classes.get(cls, ()) if last_rel.get(i) == "ON")
        total += near * count if count <= outside else near * outside + far * (count - outside)
    return total
