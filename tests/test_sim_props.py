"""Property-based tests (hypothesis): random action sequences on generated scenes never break the
world's invariants, under both rule sets; the oracle always succeeds on generated tasks."""
import copy
import functools
import random

from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import datagen
import oracle
import sim
from rules import ARITY
from conftest import make_graph, make_goal

ACTIONS = sorted(ARITY)
SETTINGS = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def scene_and_plan(draw, max_len=14):
    seed = draw(st.integers(0, 10_000))
    graph = make_graph(random.Random(seed), n_objects=draw(st.integers(1, 10)), cabinets=2)
    ids = [n["id"] for n in graph["nodes"]]
    classes = {n["id"]: n["class_name"] for n in graph["nodes"]}
    plan = []
    for _ in range(draw(st.integers(0, max_len))):
        # mostly the MLDT verbs, so that long stretches of plans succeed
        action = draw(st.sampled_from(["walk", "grab", "open", "close", "putin", "putback", "switchon"] * 3
                                      + ACTIONS))
        args = [draw(st.sampled_from(ids)) for _ in range(ARITY[action])]
        plan.append(sim.format_step(sim.Step(action, tuple((classes[i], i) for i in args))))
    return graph, plan


def _placement_cycle(scene):
    """A node that is ON/INSIDE itself or on an ON/INSIDE cycle through non-rooms, else None."""
    for start in scene.node_ids():
        todo, seen = [p for rel in ("ON", "INSIDE") for p in scene.targets(start, rel)], set()
        while todo:
            x = todo.pop()
            if x == start:
                return start
            if x not in seen and not scene.is_room(x):
                seen.add(x)
                todo.extend(p for rel in ("ON", "INSIDE") for p in scene.targets(x, rel))
    return None


def _invariants(scene, result, placement=True):
    """The world's invariants; with `placement` (mldt, or vh with VH_FIXES) also nothing ON or INSIDE
    itself and no ON/INSIDE cycle (VirtualHome's own rules allow both: tests/test_sim_unity.py)."""
    graph = result.final_graph()
    reloaded = sim.Scene.from_graph(graph)     # no dangling edge, no OPEN+CLOSED, every node in a room
    char = scene.character_id
    held = [t for rel in ("HOLDS_RH", "HOLDS_LH") for t in reloaded.targets(char, rel)]
    assert len(held) <= 2 and len(set(held)) == len(held)
    assert all(len(reloaded.targets(char, rel)) <= 1 for rel in ("HOLDS_RH", "HOLDS_LH"))
    for nid in reloaded.node_ids():
        states = reloaded.states_of(nid)
        assert not {"OPEN", "CLOSED"} <= states and not {"ON", "OFF"} <= states
        if not reloaded.is_room(nid):
            assert nid in held or reloaded.room_of(nid) is not None     # held or somewhere
    for obj in held:
        assert not reloaded.targets(obj, "ON")      # a held object rests on nothing
    if placement:
        assert _placement_cycle(reloaded) is None


MLDT_VERBS = ["walk", "grab", "open", "close", "putin", "putback", "switchon", "find"]


def _draw_step(data, scene, state, rules):
    """One or two random lines, biased (through the current state) towards steps that can succeed, so
    that plans run long: mostly the MLDT verbs, grab things not shut away, put what is held, open what
    is closed, often walking to the target first. Under mldt only its own verbs are drawn."""
    ids = list(scene.node_ids())

    def pick(pred, prefer=lambda i: True):
        pool = [i for i in ids if pred(i)] or ids
        good = [i for i in pool if prefer(i)]
        return data.draw(st.sampled_from(good if good and data.draw(st.integers(0, 4)) != 4 else pool))
    verbs = MLDT_VERBS * 4 + ([] if rules == "mldt" else ACTIONS)
    action = data.draw(st.sampled_from(verbs))
    props = scene.properties_of
    if action in ("putin", "putback") and not state.held() and data.draw(st.integers(0, 3)) != 3:
        action = "grab"
    if action in ("putin", "putback", "pour"):
        held = state.held()
        obj = data.draw(st.sampled_from(held)) if held and data.draw(st.integers(0, 5)) != 5 else pick(
            lambda i: "GRABBABLE" in props(i))
        kind = "CAN_OPEN" if action == "putin" else "SURFACES"
        args = [obj, pick(lambda i: kind in props(i), lambda i: "OPEN" in state.states(i) or kind != "CAN_OPEN")]
        if held and data.draw(st.integers(0, 1)) == 0:        # onto a held object, or itself (defect 11)
            args[1] = data.draw(st.sampled_from(held))
    elif action == "grab":
        args = [pick(lambda i: "GRABBABLE" in props(i), lambda i: not state.inside_closed(i))]
    elif action in ("open", "close"):
        want = "CLOSED" if action == "open" else "OPEN"
        args = [pick(lambda i: "CAN_OPEN" in props(i), lambda i: want in state.states(i))]
    elif action in ("switchon", "switchoff"):
        args = [pick(lambda i: "HAS_SWITCH" in props(i))]
    elif action in ("walk", "find"):
        args = [pick(lambda i: True, lambda i: not state.inside_closed(i))]
    else:
        args = [pick(lambda i: True) for _ in range(ARITY[action])]
    line = sim.format_step(sim.Step(action, tuple((scene.class_of(i), i) for i in args)))
    if args and action not in ("walk", "find", "run") and data.draw(st.integers(0, 2)) != 2:   # walk there first
        return [sim.format_step(sim.Step("walk", ((scene.class_of(args[-1]), args[-1]),))), line]
    return [line]


CONFIGURATIONS = [("mldt", None), ("vh", None), ("vh", sim.VH_FIXES), ("mldt", oracle.ORACLE_OPTIONS)]


@SETTINGS
@given(st.integers(0, 10_000), st.integers(1, 10), st.sampled_from(CONFIGURATIONS), st.data())
def test_random_plans_keep_invariants(seed, n_objects, configuration, data):
    rules, options = configuration
    placement = options is not None or rules == "mldt"
    scene = sim.Scene.from_graph(make_graph(random.Random(seed), n_objects=n_objects, cabinets=2))
    before = copy.deepcopy(scene.to_graph())
    plan: list[str] = []
    run = functools.partial(sim.execute, rules=rules, options=options)
    previous = run(scene, plan)
    queue: list[str] = []
    for k in range(data.draw(st.integers(1, 30))):
        if not queue:
            queue = _draw_step(data, scene, previous._state, rules)
        plan.append(queue.pop(0))
        result = run(scene, plan)
        _invariants(scene, result, placement)
        failed_here = result.failed_step == k or any(i == k for i, _, _ in result.skipped)
        if failed_here:
            assert result.final_graph() == previous.final_graph()   # a failed step changes nothing
        else:
            assert result.steps_run == k + 1
        if not result.executable:
            assert result.error_type in sim.ERROR_TYPES
            assert rules == "mldt" or result.error_type != "additional_step"
            break
        previous = result
    final = run(scene, plan)
    again = run(scene, plan)                                        # deterministic
    assert again.final_graph() == final.final_graph()
    assert (again.executable, again.failed_step, again.message, again.skipped) == \
        (final.executable, final.failed_step, final.message, final.skipped)
    assert scene.to_graph() == before                               # the scene is never mutated
    event("rules=%s executable=%s" % (rules, final.executable))
    event("successful steps >= 5: %s" % (final.steps_run - len(final.skipped) >= 5))


@SETTINGS
@given(scene_and_plan(max_len=20))
def test_mldt_failures_are_fatal_and_vh_skips_only_additional_steps(case):
    graph, plan = case
    scene = sim.Scene.from_graph(graph)
    mldt = sim.execute(scene, plan)
    assert mldt.skipped == []
    assert mldt.executable == (mldt.failed_step is None) == (mldt.error_type is None)
    if not mldt.executable:
        assert mldt.steps_run == mldt.failed_step and mldt.message
    vh = sim.execute(scene, plan, rules="vh")
    assert all(etype == "additional_step" for _, etype, _ in vh.skipped)
    assert vh.error_type != "additional_step"


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 100_000))
def test_oracle_plans_succeed_and_goal_status_is_consistent(seed):
    rng = random.Random(seed)
    graph = make_graph(rng)
    scene = sim.Scene.from_graph(graph)
    goal = make_goal(rng, graph)
    plan = oracle.oracle_plan(scene, goal)
    result = sim.execute(scene, plan, goal)
    assert result.success and result.executable and result.gcr == 1.0
    assert result.goal_status == sim.check_goal(result.final_graph(), goal)
    assert sim.goal_met(result.goal_status)
    # a truncated oracle plan never succeeds: the oracle wastes no step
    if plan:
        assert not sim.execute(scene, plan[:-1], goal).success
    assert oracle.oracle_plan(scene, goal) == plan                          # deterministic


TASK_SCENES = [t.scene for t in datagen.load_tasks("indistribution")[:10]]


@SETTINGS
@given(st.sampled_from(TASK_SCENES), st.sampled_from(CONFIGURATIONS), st.data())
def test_random_put_plans_never_place_an_object_on_itself_or_in_a_cycle(scene, configuration, data):
    """Random grabs and puts among the goal objects of real task scenes (plates are grabbable
    surfaces: defect 11): under mldt and vh with VH_FIXES the placement invariants hold and no object
    is ever in two hands; under VirtualHome's own vh rules only the hands invariant is asserted."""
    rules, options = configuration
    things = [i for i in scene.node_ids() if "GRABBABLE" in scene.properties_of(i)]
    things = [i for i in things if "SURFACES" in scene.properties_of(i)][:3] + things[:2]
    containers = [i for i in scene.node_ids() if "CAN_OPEN" in scene.properties_of(i)][:3]
    plan = []
    for _ in range(data.draw(st.integers(2, 16))):
        action = data.draw(st.sampled_from(["grab", "grab", "putback", "putin", "open"]))
        obj = data.draw(st.sampled_from(things if action != "open" else containers))
        args = (obj, data.draw(st.sampled_from(things))) if action in ("putback", "putin") else (obj,)
        plan += [sim.format_step(sim.Step("walk", ((scene.class_of(args[-1]), args[-1]),))),
                 sim.format_step(sim.Step(action, tuple((scene.class_of(i), i) for i in args)))]
    result = sim.execute(scene, plan, rules=rules, options=options)
    _invariants(scene, result, placement=options is not None or rules == "mldt")
    event("rules=%s options=%s executable=%s" % (rules, options is not None, result.executable))
