"""A real VirtualHome scene and program (tests/fixtures/virtualhome/, MIT, see its README): the graph
loads, and the "Write an email" program run under `vh` rules reproduces the fixture's final_graph."""
import json
from pathlib import Path

import pytest

import sim

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "virtualhome"
GRAPHS = FIXTURES / "TrimmedTestScene1_file1003_2.json"
PROGRAM = FIXTURES / "TrimmedTestScene1_file1003_2_program.txt"


@pytest.fixture(scope="module")
def graphs():
    return json.loads(GRAPHS.read_text())


@pytest.fixture(scope="module")
def program():
    return sim.script_lines(PROGRAM.read_text())


def _edges(graph, ids=None):
    return {(e["from_id"], e["relation_type"], e["to_id"]) for e in graph["edges"]
            if ids is None or e["from_id"] in ids or e["to_id"] in ids}


def _states(graph, ids):
    return {n["id"]: set(n["states"]) for n in graph["nodes"] if n["id"] in ids}


def test_real_graph_loads_with_all_edges(graphs):
    scene = sim.Scene.from_graph(graphs["init_graph"])
    assert len(scene.to_graph()["edges"]) == len(graphs["init_graph"]["edges"]) == 5697
    assert len(scene.node_ids()) == 288 and scene.character_id == 65
    assert scene.class_of(319) == "home_office" and scene.is_room(319)
    assert scene.room_of(413) == 319 and scene.location_of(413) == 319


def test_program_under_vh_rules_reproduces_final_graph(graphs, program):
    scene = sim.Scene.from_graph(graphs["init_graph"])
    result = sim.execute(scene, program, rules="vh")
    assert result.executable and not result.skipped and result.steps_run == len(program) == 22
    touched = {sim.parse_line(line).args[0][1] for line in program} | {scene.character_id}
    final, expected = result.final_graph(), graphs["final_graph"]
    assert _edges(final, touched) == _edges(expected, touched)
    assert _states(final, touched) == _states(expected, touched)
    assert _edges(final) == _edges(expected)          # and in fact the whole graph agrees
    assert scene.to_graph()["edges"] == [dict(e) for e in graphs["init_graph"]["edges"]]


def test_program_stops_under_mldt_rules_at_the_first_non_mldt_action(graphs, program):
    scene = sim.Scene.from_graph(graphs["init_graph"])
    result = sim.execute(scene, program)
    assert (result.executable, result.failed_step, result.error_type) == (False, 0, "unknown_action")
    assert result.message.startswith('Unknown action "RUN"')
    result = sim.execute(scene, [program[0].replace("[RUN]", "[WALK]")] + program[1:])
    assert (result.executable, result.failed_step, result.error_type) == (False, 4, "unknown_action")
    assert result.message.startswith('Unknown action "SIT"')


def test_goals_and_queries_on_the_real_graph(graphs, program):
    scene = sim.Scene.from_graph(graphs["init_graph"])
    goal = {"turnoff_417": 1, "holds_mouse_65": 1, "holds_keyboard_65": 1, "close_computer_65": 1}
    assert not sim.execute(scene, [], goal).success
    result = sim.execute(scene, program, goal, rules="vh", stop_at_goal=False)
    assert result.success and result.gcr == 1.0
    assert sim.check_goal(graphs["final_graph"], goal) == result.goal_status
    early = sim.execute(scene, program, {"holds_mouse_65": 1}, rules="vh")
    assert early.success and early.steps_run == 7       # stops right after [GRAB] <mouse>
