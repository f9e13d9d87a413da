"""The `mldt` rules as lenient as the paper's Unity runs (rules.UNITY, issue 35) and the placement checks
(issue 32, defect 11), each pinned by a plan of the shape the paper's successful demonstrations have.
The scene is conftest.small_graph plus a second chicken (40) in the fridge (11)."""
import datagen
import oracle
import rules
import sim
from conftest import DEFECT_11, small_graph

OLD = oracle.ORACLE_OPTIONS - {rules.PLACEMENT_CHECKS}       # mldt before the relaxations and the checks
UNITY = oracle.ORACLE_OPTIONS | {rules.UNITY}


def _scene():
    graph = small_graph()
    graph["nodes"].append({"id": 40, "class_name": "chicken", "category": "placable_objects",
                           "properties": ["GRABBABLE"], "states": []})
    graph["edges"] += [{"from_id": 40, "relation_type": rel, "to_id": to} for rel, to in (("INSIDE", 1),
                                                                                         ("INSIDE", 11))]
    return sim.Scene.from_graph(graph)


SCENE = _scene()


def run(plan, options, goal=None):
    return sim.execute(SCENE, plan, goal, rules="mldt", options=options)


def test_mldt_default_is_unity_and_older_manifests_keep_the_rules_they_were_scored_with():
    # a shipped row whose manifest names no rule_options replays under LEGACY_OPTIONS until it is
    # rerun (docs/protocol-fidelity.md); the oracle keeps the paper's canonical plans (no UNITY)
    assert sim.DEFAULT_OPTIONS["mldt"] == UNITY == frozenset(rules.OPTIONS)
    assert sim.LEGACY_OPTIONS["mldt"] == oracle.ORACLE_OPTIONS == frozenset(sim.VH_FIXES)
    assert sim.DEFAULT_OPTIONS["vh"] == sim.LEGACY_OPTIONS["vh"] == frozenset()


def test_1_grab_from_a_container_the_plan_opened_then_closed():
    plan = ["[walk] <fridge> (11)", "[open] <fridge> (11)", "[grab] <chicken> (21)", "[close] <fridge> (11)",
            "[walk] <kitchentable> (10)", "[putback] <chicken> (21) <kitchentable> (10)",
            "[walk] <fridge> (11)", "[grab] <chicken> (40)"]
    goal = {"holds_chicken_3": 1, "on_chicken_10": 1}
    assert run(plan, UNITY, goal).success
    old = run(plan, OLD, goal)
    assert (old.failed_step, old.error_type) == (7, "missing_step")
    assert "inside other closed thing" in old.message
    never = ["[walk] <cabinet> (15)", "[grab] <cupcake> (22)"]         # never opened: still refused
    assert run(never, UNITY).error_type == "missing_step"
    initially_open_then_closed = ["[walk] <bookshelf> (16)", "[close] <bookshelf> (16)", "[grab] <milk> (29)"]
    assert not run(initially_open_then_closed, UNITY).executable       # the agent never opened it


def test_2_a_name_that_is_not_the_ids_class_runs_by_id_and_is_noted():
    plan = ["[walk] <fridge> (11)", "[open] <fridge> (11)", "[grab] <cutleryfork> (21)"]
    r = run(plan, UNITY, {"holds_chicken_3": 1})
    assert r.success and r.name_mismatches == [(2, "cutleryfork", 21, "chicken")]
    r = run(plan, OLD)
    assert (r.failed_step, r.error_type) == (2, "unknown_object") and r.name_mismatches == []


def test_3_open_an_appliance_the_plan_switched_on():
    plan = ["[walk] <microwave> (12)", "[switchon] <microwave> (12)", "[open] <microwave> (12)"]
    r = run(plan, UNITY, {"turnon_12": 1, "open_12": 1})
    assert r.executable and r.goal_status == {"turnon_12": (1, 1), "open_12": (1, 1)}
    assert run(plan, OLD).message.startswith("<microwave> (12) is still on")


def test_4_repeating_open_close_switchon_is_a_no_op():
    for plan in (["[walk] <bookshelf> (16)", "[open] <bookshelf> (16)"],
                 ["[walk] <cabinet> (15)", "[close] <cabinet> (15)"],
                 ["[walk] <microwave> (12)", "[switchon] <microwave> (12)", "[switchon] <microwave> (12)"],
                 ["[walk] <fridge> (11)", "[open] <fridge> (11)", "[open] <fridge> (11)"]):
        r, once = run(plan, UNITY), run(plan[:-1], UNITY)
        assert r.executable and r.final_graph() == once.final_graph(), plan
        assert run(plan, OLD).error_type == "additional_step", plan
    assert run(["[walk] <lamp> (33)", "[switchoff] <lamp> (33)"], UNITY).executable is False   # not mldt's


def test_5_operate_an_appliance_from_elsewhere_in_its_room():
    plan = ["[walk] <fridge> (11)", "[open] <fridge> (11)", "[grab] <chicken> (21)",
            "[walk] <kitchentable> (10)", "[grab] <poundcake> (24)", "[close] <fridge> (11)"]
    goal = {"closed_11": 1, "holds_chicken_3": 1, "holds_poundcake_3": 1}
    assert run(plan, UNITY, goal).success
    assert (run(plan, OLD, goal).failed_step, run(plan, OLD, goal).error_type) == (5, "wrong_order")
    other_room = plan[:3] + ["[walk] <coffeetable> (14)", "[close] <fridge> (11)"]
    r = run(other_room, UNITY)
    assert (r.failed_step, r.error_type) == (4, "wrong_order")       # it was close before
    assert run(["[walk] <kitchentable> (10)", "[switchon] <microwave> (12)"], UNITY).executable




def _on_in(result, ids):
    return {(e["from_id"], e["relation_type"], e["to_id"]) for e in result.final_graph()["edges"]
            if e["relation_type"] in ("ON", "INSIDE") and e["from_id"] in ids and e["to_id"] in ids}


def test_defect_11_two_plates_each_on_the_other():
    task = next(t for t in datagen.load_tasks("indistribution") if t.task_id == "indistribution-0005")
    r = sim.execute(task.scene, DEFECT_11)
    assert (r.failed_step, r.error_type) == (6, "affordance")
    assert r.message.startswith("<plate> (80) is held by <character>")
    # vh: VirtualHome's evolving graph executes it (checked against its ScriptExecutor in
    # tests/test_vh_peers.py), and so does the kit; PLACEMENT_CHECKS refuses it there too.
    r = sim.execute(task.scene, DEFECT_11, rules="vh")
    assert r.executable and _on_in(r, {80, 81}) == {(81, "ON", 80), (80, "ON", 81)}
    r = sim.execute(task.scene, DEFECT_11, rules="vh", options=[rules.PLACEMENT_CHECKS])
    assert (r.failed_step, r.error_type) == (6, "affordance")


def test_defect_11_nothing_on_or_in_itself():
    for put in ("[putback] <plate> (20) <plate> (20)", "[putin] <plate> (20) <plate> (20)"):
        plan = ["[walk] <plate> (20)", "[grab] <plate> (20)", put]
        assert run(plan, UNITY).error_type == "affordance"
        assert sim.execute(SCENE, plan, rules="vh", options=sim.VH_FIXES).error_type == "affordance"
        assert sim.execute(SCENE, plan, rules="vh").executable          # VirtualHome lets it through


def test_with_unity_as_the_default_the_reference_answers_and_oracle_plans_still_succeed(monkeypatch, train_tasks,
                                                                                          test_sets):
    """What the flip of DEFAULT_OPTIONS["mldt"] must keep: the demos (rendered from the reference
    answers of the training split) and the reference answers of the test sets reach their goals with
    the same calls, and the oracle's plans are the same plans."""
    from backends import llm
    import mldt
    tasks = list(train_tasks[:10]) + [
        t for d in datagen.DATASETS for t in test_sets[d][:10]]
    before = {t.task_id: oracle.oracle_plan(t.scene, t.goal) for t in tasks}
    monkeypatch.setitem(sim.DEFAULT_OPTIONS, "mldt", UNITY)
    for task in tasks:
        assert oracle.oracle_plan(task.scene, task.goal) == before[task.task_id]
        assert sim.execute(task.scene, before[task.task_id], task.goal).success
        for method in ("embodied", "react", "mldt", "mldt-goal", "mldt-task"):
            references = mldt.reference_outputs(task, method)
            result = mldt.make_planner(method).plan(task, llm.ScriptedBackend({p: a for _, p, a in references}))
            assert result.calls == len(references), (task.task_id, method)
            assert sim.execute(task.scene, result.plan, task.goal).success, (task.task_id, method)
