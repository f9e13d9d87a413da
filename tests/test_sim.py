"""sim.py core: scene loading and validation, script parsing, mldt execution, goals, oracle, min-steps."""
import copy
import random

import pytest

import oracle
import sim
from conftest import make_graph, make_goal, small_graph


@pytest.fixture
def scene():
    return sim.Scene.from_graph(small_graph())


# ---- scenes -----------------------------------------------------------------------------------------

def test_scene_round_trips_and_indexes(scene):
    graph = small_graph()
    assert scene.to_graph()["edges"] == graph["edges"]
    assert [n["id"] for n in scene.to_graph()["nodes"]] == [n["id"] for n in graph["nodes"]]
    assert scene.character_id == 3
    assert scene.class_of(11) == "fridge"
    assert scene.ids_of_class("plate") == (20,)
    assert scene.inside_parents(21) == (1, 11)
    assert scene.targets(20, "ON") == (14,)
    assert scene.sources(14, "ON") == (20, 23, 28, 38)
    assert scene.rooms == (1, 2)


def test_location_of_gives_container_else_room(scene):
    assert scene.location_of(21) == 11          # chicken inside the fridge
    assert scene.location_of(20) == 2           # plate on the coffeetable in the livingroom
    assert scene.location_of(3) == 2
    assert scene.object_locations(["chicken", "plate"]) == [(21, 11), (20, 2)]


def test_node_returns_a_copy(scene):
    node = scene.node(20)
    node["states"].append("DIRTY")
    assert scene.node(20)["states"] == []


def test_duplicate_edges_merge():
    graph = small_graph()
    graph["edges"].append(dict(graph["edges"][0]))
    assert len(sim.Scene.from_graph(graph).to_graph()["edges"]) == len(small_graph()["edges"])


def test_validation_reports_every_problem_with_its_node_or_edge():
    graph = small_graph()
    graph["nodes"].append({"id": 20, "class_name": "plate", "category": "x", "properties": [], "states": []})
    graph["nodes"].append({"id": 50, "class_name": "ghost", "category": "Props", "properties": ["FLYING"],
                           "states": []})
    graph["nodes"].append({"id": 51, "class_name": "orphan", "category": "Props", "properties": [],
                           "states": ["OPEN", "CLOSED"]})
    graph["edges"].append({"from_id": 20, "relation_type": "UNDER", "to_id": 14})
    graph["edges"].append({"from_id": 20, "relation_type": "ON", "to_id": 999})
    with pytest.raises(sim.SceneError) as err:
        sim.Scene.from_graph(graph)
    problems = err.value.problems
    assert any("duplicate id 20" in p for p in problems)
    assert any("node 50" in p and "FLYING" in p for p in problems)
    assert any("UNDER" in p and p.startswith("edge ") for p in problems)
    assert any("999" in p and "not a node id" in p for p in problems)
    assert any("node 51" in p and "no INSIDE path to a room" in p for p in problems)
    assert any("node 51" in p and "OPEN and CLOSED" in p for p in problems)
    assert len(problems) == 6
    assert isinstance(err.value, ValueError)


def test_validation_of_shape_and_missing_character():
    with pytest.raises(sim.SceneError):
        sim.Scene.from_graph({"nodes": "x"})
    graph = small_graph()
    graph["nodes"] = [n for n in graph["nodes"] if n["class_name"] != "character"]
    graph["edges"] = [e for e in graph["edges"] if 3 not in (e["from_id"], e["to_id"])]
    with pytest.raises(sim.SceneError, match="character"):
        sim.Scene.from_graph(graph)


def test_execute_never_mutates_the_scene(scene):
    before = copy.deepcopy(scene.to_graph())
    result = sim.execute(scene, ["[walk] <fridge> (11)", "[open] <fridge> (11)", "[grab] <chicken> (21)"])
    assert result.executable
    assert scene.to_graph() == before
    assert result.final_graph() != before


# ---- parsing ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("line,step", [
    ("[walk] <kitchen> (1)", sim.Step("walk", (("kitchen", 1),))),
    ("  [WALK]   <kitchen>(1) ", sim.Step("walk", (("kitchen", 1),))),
    ("[putin] <plate> (333) <dishwasher> (152)", sim.Step("putin", (("plate", 333), ("dishwasher", 152)))),
    ("[RUN] <home_office> (1.319)", sim.Step("run", (("home_office", 319),))),
    ("<char0> [grab] <Kitchen Table> (123)", sim.Step("grab", (("kitchen_table", 123),))),
    ("[standup]", sim.Step("standup", ())),
])
def test_parse_line(line, step):
    assert sim.parse_line(line) == step


@pytest.mark.parametrize("line,etype,text", [
    ("walk kitchen", "parse", "Cannot parse action"),
    ("", "parse", "Cannot parse action"),
    ("[fly] <kitchen> (1)", "unknown_action", 'Unknown action "FLY"'),
    ("[walktowards] <kitchen> (1)", "unknown_action", 'Unknown action "WALKTOWARDS"'),
    ("[walk] <kitchen>", "parse", 'Wrong number of parameters for "WALK". Got 0, expected 1'),
    ("[putin] <plate> (3)", "parse", 'Wrong number of parameters for "PUTIN". Got 1, expected 2'),
    ("[walk] <kitchen> (abc)", "parse", 'Cannot parse instance id "abc"'),
])
def test_parse_errors_are_values(line, etype, text):
    err = sim.parse_line(line)
    assert isinstance(err, sim.ScriptError)
    assert (err.error_type, err.message) == (etype, text)


def test_parse_never_raises_on_junk():
    assert isinstance(sim.parse_line(None), sim.ScriptError)
    assert isinstance(sim.parse_line("[walk] <<>> ((1))"), sim.ScriptError)


def test_format_step_round_trips():
    for line in ("[walk] <kitchen> (50)", "[putin] <plate> (333) <dishwasher> (152)", "[standup]"):
        assert sim.format_step(sim.parse_line(line)) == line


# ---- mldt execution ---------------------------------------------------------------------------------

def test_canonical_mldt_shapes_succeed(scene):
    plan = ["[walk] <livingroom> (2)", "[grab] <plate> (20)", "[walk] <sink> (13)",
            "[putback] <plate> (20) <sink> (13)",
            "[walk] <fridge> (11)", "[open] <fridge> (11)", "[grab] <chicken> (21)", "[close] <fridge> (11)",
            "[walk] <microwave> (12)", "[open] <microwave> (12)", "[putin] <chicken> (21) <microwave> (12)",
            "[close] <microwave> (12)", "[switchon] <microwave> (12)"]
    goal = {"on_plate_13": 1, "inside_chicken_12": 1, "closed_12": 1, "turnon_12": 1}
    result = sim.execute(scene, plan, goal)
    assert (result.executable, result.success, result.steps_run) == (True, True, 13)
    assert result.goal_status == {"on_plate_13": (1, 1), "inside_chicken_12": (1, 1), "closed_12": (1, 1),
                                  "turnon_12": (1, 1)}
    assert result.gcr == 1.0 and result.unmet == []


def test_stops_at_first_step_that_satisfies_goal(scene):
    plan = ["[walk] <livingroom> (2)", "[grab] <plate> (20)", "[walk] <sink> (13)",
            "[putback] <plate> (20) <sink> (13)", "[fly] <sink> (13)"]
    result = sim.execute(scene, plan, {"on_plate_13": 1})
    assert result.success and result.executable and result.steps_run == 4
    late = sim.execute(scene, plan, {"on_plate_13": 1}, stop_at_goal=False)
    assert not late.executable and late.failed_step == 4 and late.error_type == "unknown_action"
    assert late.success      # EAI scoring: the goal holds where execution stopped


def test_failure_is_fatal_under_mldt(scene):
    plan = ["[walk] <livingroom> (2)", "[grab] <plate> (20)", "[putback] <plate> (20) <sink> (13)",
            "[walk] <sink> (13)"]
    result = sim.execute(scene, plan, {"on_plate_13": 1})
    assert not result.executable and not result.success
    assert result.failed_step == 2 and result.steps_run == 2
    assert result.error_type == "missing_step"
    assert result.message == ('<character> (3) is not close to <sink> (13) when executing '
                              '"[PUTBACK] <plate> (20) <sink> (13) [3]"')
    assert result.goal_status == {"on_plate_13": (0, 1)} and result.gcr == 0.0
    assert result.unmet == ["on_plate_13"]


def test_empty_plan_is_executable_and_unsuccessful(scene):
    result = sim.execute(scene, [], {"on_plate_13": 1})
    assert result.executable and not result.success and result.steps_run == 0


def test_goal_already_met_before_any_step(scene):
    result = sim.execute(scene, ["[fly] <x> (1)"], {"on_plate_14": 1})
    assert result.success and result.executable and result.steps_run == 0


def test_unknown_id_is_unknown_object_and_a_name_mismatch_only_under_vh(scene):
    plan = ["[walk] <livingroom> (2)", "[grab] <apple> (20)"]
    for rules in ("mldt", "vh"):
        r = sim.execute(scene, ["[walk] <apple> (999)"], rules=rules)
        assert (r.error_type, r.failed_step) == ("unknown_object", 0)
        assert r.message.startswith("<apple> (999) cannot be found")
    r = sim.execute(scene, plan, rules="vh")
    assert r.error_type == "unknown_object" and r.failed_step == 1
    assert "node 20 is <plate>" in r.message and r.name_mismatches == []
    r = sim.execute(scene, plan, options=sim.OPTIONS)    # mldt + UNITY: by id alone, as the paper's code
    assert r.executable and r.name_mismatches == [(1, "apple", 20, "plate")]
    assert sim.check_goal(r, {"holds_plate_3": 1}) == {"holds_plate_3": (1, 1)}
    r = sim.execute(scene, plan, options=oracle.ORACLE_OPTIONS)
    assert r.error_type == "unknown_object" and r.failed_step == 1


def test_mldt_rejects_actions_outside_its_seven(scene):
    r = sim.execute(scene, ["[walk] <sofa> (30)", "[sit] <sofa> (30)"])
    assert r.error_type == "unknown_action" and r.message.startswith('Unknown action "SIT"')
    assert sim.execute(scene, ["[walk] <sofa> (30)", "[sit] <sofa> (30)"], rules="vh").executable


def test_parse_error_in_plan(scene):
    r = sim.execute(scene, ["[walk] <kitchen> (1)", "walk to the kitchen"])
    assert (r.executable, r.failed_step, r.error_type) == (False, 1, "parse")


def test_unknown_rule_set(scene):
    with pytest.raises(ValueError, match="mldt, vh"):
        sim.execute(scene, [], rules="unity")


# ---- goals ------------------------------------------------------------------------------------------

def test_goal_counts_are_class_level_and_include_existing(scene):
    status = sim.check_goal(scene, {"on_plate_14": 1, "on_wineglass_14": 2, "inside_chicken_11": 1,
                                    "closed_11": 1, "turnon_11": 1, "open_16": 1, "turnoff_12": 1,
                                    "offon_plate_14": 1, "offinside_cupcake_11": 1, "holds_plate_3": 1,
                                    "close_plate_3": 1, "sit_3_30": 1, "on_plate_10": 0})
    assert status == {"on_plate_14": (1, 1), "on_wineglass_14": (1, 2), "inside_chicken_11": (1, 1),
                      "closed_11": (1, 1), "turnon_11": (0, 1), "open_16": (1, 1), "turnoff_12": (1, 1),
                      "offon_plate_14": (0, 1), "offinside_cupcake_11": (1, 1), "holds_plate_3": (0, 1),
                      "close_plate_3": (0, 1), "sit_3_30": (0, 1), "on_plate_10": (0, 0)}
    assert not sim.goal_met(status)
    assert sim.goal_met({k: v for k, v in status.items() if v[0] >= v[1]})
    assert sim.check_goal(scene.to_graph(), {"on_wineglass_14": 2}) == {"on_wineglass_14": (1, 2)}


def test_gcr_is_fraction_of_required_counts(scene):
    plan = ["[walk] <livingroom> (2)", "[grab] <plate> (20)", "[walk] <sink> (13)",
            "[putback] <plate> (20) <sink> (13)"]
    r = sim.execute(scene, plan, {"on_plate_13": 1, "on_wineglass_13": 2, "closed_11": 1})
    assert r.executable and not r.success
    assert r.gcr == pytest.approx(2 / 4)
    assert r.unmet == ["on_wineglass_13"]


def test_bad_goal_key():
    with pytest.raises(sim.GoalError):
        sim.parse_goal_key("onto_plate_3")
    assert sim.parse_goal_key("on_kitchen_counter_7") == sim.GoalKey("on_kitchen_counter_7", "on",
                                                                     "kitchen_counter", None, 7)


def test_goal_groups_follow_first_appearance():
    goal = {"closed_150": 1, "turnon_150": 1, "on_milk_123": 2, "inside_poundcake_150": 3, "on_x_9": 0}
    assert oracle.goal_groups(goal) == [{"closed_150": 1, "turnon_150": 1, "inside_poundcake_150": 3},
                                     {"on_milk_123": 2}]


# ---- oracle and min-steps ---------------------------------------------------------------------------

def test_oracle_prefers_instances_outside_containers_and_gives_subtasks(scene):
    graph = small_graph()
    graph["nodes"].append({"id": 40, "class_name": "chicken", "category": "placable_objects",
                           "properties": ["GRABBABLE"], "states": []})
    graph["edges"] += [{"from_id": 40, "relation_type": "INSIDE", "to_id": 2},
                       {"from_id": 40, "relation_type": "ON", "to_id": 14}]
    scene = sim.Scene.from_graph(graph)
    subtasks = oracle.oracle(scene, {"closed_12": 1, "turnon_12": 1, "inside_chicken_12": 2})
    assert [(s.kind, s.obj, s.place, s.relation) for s in subtasks] == [
        ("grab", 40, 2, None), ("put", 40, 12, "in"), ("grab", 21, 11, None), ("put", 21, 12, "in"),
        ("switchon", None, 12, None)]
    assert subtasks[0].steps == ("[walk] <livingroom> (2)", "[grab] <chicken> (40)")
    assert subtasks[2].steps == ("[walk] <fridge> (11)", "[open] <fridge> (11)", "[grab] <chicken> (21)",
                                 "[close] <fridge> (11)")
    assert subtasks[4].steps == ("[switchon] <microwave> (12)",)
    assert oracle.subtask_text(scene, subtasks[2]) == "grab chicken(id:21) in fridge(id:11)"
    assert oracle.subtask_text(scene, subtasks[1]) == "put chicken(id:40) in microwave(id:12)"
    assert oracle.subtask_text(scene, subtasks[4]) == "switch on microwave(id:12)"
    plan = oracle.oracle_plan(scene, {"closed_12": 1, "turnon_12": 1, "inside_chicken_12": 2})
    assert len(plan) == 15 == oracle.min_steps(graph, {"closed_12": 1, "turnon_12": 1, "inside_chicken_12": 2})


def test_oracle_skips_instances_already_at_target_and_met_goals(scene):
    assert oracle.oracle_plan(scene, {"on_plate_14": 1}) == []
    plan = oracle.oracle_plan(scene, {"on_wineglass_14": 1, "on_plate_10": 1})
    assert plan == ["[walk] <livingroom> (2)", "[grab] <plate> (20)", "[walk] <kitchentable> (10)",
                    "[putback] <plate> (20) <kitchentable> (10)"]


def test_oracle_rejects_what_it_cannot_plan(scene):
    with pytest.raises(sim.OracleError, match="only 1"):
        oracle.oracle(scene, {"on_plate_10": 2})
    with pytest.raises(sim.OracleError, match="putin"):
        oracle.oracle(scene, {"inside_plate_13": 1})
    with pytest.raises(sim.OracleError, match="holds"):
        oracle.oracle(scene, {"holds_plate_3": 1})
    with pytest.raises(sim.OracleError, match="not in the scene"):
        oracle.oracle(scene, {"on_plate_777": 1})


def test_oracle_handles_appliances_holding_each_others_objects():
    graph = small_graph()       # the cupcake is in the microwave, the chicken in the fridge
    for e in graph["edges"]:
        if e["from_id"] == 22 and e["to_id"] == 15:
            e["to_id"] = 12
    graph["nodes"][4]["states"] = ["CLOSED", "OFF"]
    scene = sim.Scene.from_graph(graph)
    goal = {"closed_12": 1, "turnon_12": 1, "inside_chicken_12": 1, "closed_11": 1, "turnon_11": 1,
            "inside_cupcake_11": 1}
    plan = oracle.oracle_plan(scene, goal)
    assert sim.execute(scene, plan, goal).success
    assert len(plan) == 19          # one switch-on waits until its cupcake is out, and needs a walk
    assert oracle.min_steps(graph, goal) == 18


def test_oracle_on_generated_tasks_succeeds_and_per_subgoal_plans_concatenate():
    rng = random.Random(7)
    for _ in range(150):
        graph = make_graph(rng)
        scene = sim.Scene.from_graph(graph)
        goal = make_goal(rng, graph)
        plan = oracle.oracle_plan(scene, goal)
        result = sim.execute(scene, plan, goal)
        assert result.success, (goal, plan, result.message)
        assert result.steps_run == len(plan)   # no wasted steps: the last one reaches the goal
        groups = oracle.goal_groups(goal)
        per_group = [oracle.oracle(scene, group) for group in groups]
        concatenated = [s for subs in per_group for sub in subs for s in sub.steps]
        composed = sim.execute(scene, concatenated, goal, options=oracle.ORACLE_OPTIONS)
        assert composed.success == oracle.subgoal_plans_compose(scene, goal)
        assert sim.execute(scene, concatenated, goal, options=sim.OPTIONS).success   # Unity opens it when on
        switched_before = set()     # appliances an earlier subgoal switches on
        conflict = False
        for group, subs in zip(groups, per_group):
            conflict |= any(sub.kind == "grab" and sub.place in switched_before for sub in subs)
            switched_before |= {sim.parse_goal_key(k).target for k in group if k.startswith("turnon")}
        assert composed.success != conflict, (goal, composed.message)


def _formula_assumptions_hold(scene, graph, goal):
    """Containers start closed, nothing at its target, every turnon target gets a put, no instance of a
    goal class sits in a switchable appliance."""
    puts = {}
    for key, n in goal.items():
        gk = sim.parse_goal_key(key)
        if gk.kind in ("on", "inside"):
            puts[gk.target] = True
            for obj in scene.ids_of_class(gk.cls):
                loc = scene.location_of(obj)
                if obj in scene.sources(gk.target, "ON") + scene.sources(gk.target, "INSIDE"):
                    return False
                if not scene.is_room(loc) and "HAS_SWITCH" in scene.properties_of(loc):
                    return False
    return all(sim.parse_goal_key(k).target in puts for k in goal if k.startswith("turnon"))


def test_min_steps_agrees_with_oracle_where_formula_assumptions_hold():
    rng = random.Random(11)
    checked = 0
    for _ in range(300):
        graph = make_graph(rng)
        scene = sim.Scene.from_graph(graph)
        goal = make_goal(rng, graph)
        if not _formula_assumptions_hold(scene, graph, goal):
            continue
        checked += 1
        assert len(oracle.oracle_plan(scene, goal)) == oracle.min_steps(graph, goal), goal
    assert checked >= 30


def test_min_steps_formula_by_hand_counts():
    graph = small_graph()
    # plate and wineglass are ON (outside), cupcake INSIDE the cabinet, chicken INSIDE the fridge
    assert oracle.min_steps(graph, {"on_plate_10": 1}) == 4
    assert oracle.min_steps(graph, {"on_cupcake_10": 1}) == 6
    assert oracle.min_steps(graph, {"inside_plate_12": 1, "closed_12": 1, "turnon_12": 1}) == 7
    assert oracle.min_steps(graph, {"inside_chicken_12": 3}) == 24
    assert oracle.min_steps(graph, {"on_wineglass_13": 0, "turnon_12": 0}) == 0
    assert oracle.min_steps(sim.Scene.from_graph(graph), {"on_cupcake_10": 2}) == 12


def test_min_steps_depends_on_edge_order():
    graph = small_graph()     # the plate: INSIDE room, ON table -> "outside"; reversed -> "inside"
    assert oracle.min_steps(graph, {"on_plate_10": 1}) == 4
    plate_edges = [e for e in graph["edges"] if e["from_id"] == 20 and e["relation_type"] != "CLOSE"]
    others = [e for e in graph["edges"] if e not in plate_edges]
    graph["edges"] = others + plate_edges[::-1]
    assert oracle.min_steps(graph, {"on_plate_10": 1}) == 6


def test_task_is_a_frozen_value(scene):
    task = sim.Task("t1", "indistribution", scene, {"on_plate_13": 1}, 4, {})
    with pytest.raises(Exception):
        task.task_id = "t2"
    assert task.meta == {} and task.scene is scene


def test_script_lines_skip_titles_and_comments():
    text = "Write an email\ngo to the office\n\n[WALK] <desk> (1.357)\n# [GRAB] <x> (1)\n  [TYPE] <keyboard> (415)\n"
    assert sim.script_lines(text) == ["[WALK] <desk> (1.357)", "[TYPE] <keyboard> (415)"]


def test_plan_may_hold_steps_and_max_steps_caps_it(scene):
    plan = [sim.parse_line("[walk] <livingroom> (2)"), "[grab] <plate> (20)", "[walk] <sink> (13)",
            "[putback] <plate> (20) <sink> (13)"]
    assert sim.execute(scene, plan, {"on_plate_13": 1}).success
    capped = sim.execute(scene, plan, {"on_plate_13": 1}, max_steps=3)
    assert capped.executable and not capped.success and capped.steps_run == 3


def test_final_scene_and_check_goal_on_an_execution(scene):
    plan = ["[walk] <livingroom> (2)", "[grab] <plate> (20)", "[walk] <sink> (13)",
            "[putback] <plate> (20) <sink> (13)"]
    result = sim.execute(scene, plan)
    assert result.goal_status == {} and not result.success
    assert sim.check_goal(result, {"on_plate_13": 1}) == {"on_plate_13": (1, 1)}
    after = result.final_scene()
    assert after.location_of(20) == 1 and after.targets(20, "ON") == (13,)
    assert oracle.oracle_plan(after, {"on_plate_13": 1}) == []
