"""Prompt rendering and output parsing (prompts.py), pinned byte for byte against real examples
from MLDT's released data (quoted in shared/reference/mldt-protocol.md sections 1-4 and its dev.json
files) on small hand-made apartments in VirtualHome's JSON shape."""
from __future__ import annotations

import pytest
from hypothesis import given, settings, strategies as st

import prompts as P
from conftest import apartment

H_ACT = ("from actions import walk <obj>, grab <obj>, switchon <obj>, open <obj>, close <obj>, "
         "putin <obj> <obj>, putback <obj> <obj>\n\n")
H_TASK = "from action import grab <obj> in <obj>, put <obj> in <obj>, put <obj> on <obj>, switch on <obj>\n\n"

# ----------------------------------------------------------------------------- a hand-made apartment


# ----------------------------------------------------------------------------- templates and goal text


def test_headers_are_the_papers_exact_lines():
    assert P.action_header() == H_ACT
    assert P.task_header() == H_TASK          # `action`, singular, as in the code


def test_goal_text_is_set_goal_with_its_trailing_comma():
    scene = apartment([(332, "pancake", 158), (333, "milk", 129)])
    goal = {"closed_158": 1, "turnon_158": 1, "on_milk_123": 3, "inside_pancake_158": 1, "on_plate_123": 0}
    assert P.goal_text(scene, goal) == ("closed_microwave(id:158): 1,turnon_microwave(id:158): 1,"
                                        "on_milk_kitchentable(id:123): 3,inside_pancake_microwave(id:158): 1,")


def test_goal_text_names_a_bad_key():
    scene = apartment([])
    with pytest.raises(ValueError, match="inside_plate_999"):
        P.goal_text(scene, {"inside_plate_999": 1})


def test_split_goal_groups_by_target_in_first_appearance_order():
    text = ("closed_stove(id:150): 1,turnon_stove(id:150): 1,on_milk_kitchentable(id:123): 2,"
            "inside_poundcake_stove(id:150): 3,")
    assert P.split_goal(text) == [
        "closed_stove(id:150): 1,turnon_stove(id:150): 1,inside_poundcake_stove(id:150): 3",
        "on_milk_kitchentable(id:123): 2"]
    # The code drops the last element: without the trailing comma the last predicate is lost.
    assert P.split_goal(text[:-1]) == ["closed_stove(id:150): 1,turnon_stove(id:150): 1",
                                       "on_milk_kitchentable(id:123): 2"]
    assert P.split_goal("") == []


# ----------------------------------------------------------------------------- whole prompts


def test_task_level_prompt_equals_the_dev_example():
    # multi-layer/dev.json task-level Ex. 1 (reference 2.4)
    scene = apartment([(332, "cutleryfork", 129), (333, "cutleryfork", 128)])
    goal = P.split_goal(P.goal_text(scene, {"closed_152": 1, "turnon_152": 1, "inside_cutleryfork_152": 1}))
    assert goal == ["closed_dishwasher(id:152): 1,turnon_dishwasher(id:152): 1,"
                    "inside_cutleryfork_dishwasher(id:152): 1"]
    prompt = P.goal_prompt(P.task_header(), P.location_line(scene, goal[0]), goal[0])
    assert prompt == (
        H_TASK + "# key object location: cutleryfork(id:332) is in kitchencabinet(id:129), "
        "cutleryfork(id:333) is in kitchencabinet(id:128)\n# task goal: closed_dishwasher(id:152): 1,"
        "turnon_dishwasher(id:152): 1,inside_cutleryfork_dishwasher(id:152): 1\ndef task():\n")


REACT_DEV_2 = (  # react/dev.json item 3: the corpus lists locations grouped by subgoal, no trailing comma
    H_ACT + "# key object location: chicken(id:333) is in microwave(id:158), chicken(id:334) is in "
    "fridge(id:149), chicken(id:335) is in fridge(id:149), pancake(id:332) is in microwave(id:158), "
    "milk(id:336) is in kitchencabinet(id:133), milk(id:337) is in kitchencabinet(id:131)\n"
    "# task goal: closed_stove(id:150): 1,turnon_stove(id:150): 1,on_pancake_kitchentable(id:123): 1,"
    "inside_chicken_stove(id:150): 3,on_milk_kitchentable(id:123): 2\ndef task():\n")


def _react_scene():
    return apartment([(332, "pancake", 158), (333, "chicken", 158), (334, "chicken", 149),
                      (335, "chicken", 149), (336, "milk", 133), (337, "milk", 131)])


_REACT_GOAL = {"closed_150": 1, "turnon_150": 1, "on_pancake_123": 1, "inside_chicken_150": 3, "on_milk_123": 2}


def test_full_goal_prompt_reproduces_the_corpus_with_corpus_options():
    scene = _react_scene()
    text = P.full_goal(P.goal_text(scene, _REACT_GOAL), trailing_comma=False)
    prompt = P.goal_prompt(P.action_header(), P.location_line(scene, text, "grouped"), text)
    assert prompt == REACT_DEV_2


def test_full_goal_prompt_keeps_the_codes_quirks_by_default():
    scene = _react_scene()
    text = P.full_goal(P.goal_text(scene, _REACT_GOAL))
    prompt = P.goal_prompt(P.action_header(), P.location_line(scene, text), text)
    location, goal_line = prompt.split("\n")[2:4]
    assert goal_line.endswith("on_milk_kitchentable(id:123): 2,")          # trailing comma
    assert location.startswith("# key object location: pancake(id:332) is in microwave(id:158), "
                               "chicken(id:333)")                          # predicate order
    assert sorted(location.split(": ", 1)[1].split(", ")) == sorted(
        REACT_DEV_2.split("\n")[2].split(": ", 1)[1].split(", "))


def test_action_level_prompt_equals_the_dev_example():
    assert P.action_prompt("grab plate(id:333) in kitchencabinet(id:131)") == (
        H_ACT + "# task: grab plate(id:333) in kitchencabinet(id:131)\ndef task():\n")


def test_demos_are_inserted_stripped_with_a_blank_line_most_similar_first():
    demos = ["  # task: a\ndef task():\nwalk('kitchen(id:50)')\n\n", "# task: b\ndef task():\ngrab('x(id:1)')"]
    prompt = P.action_prompt("switch on stove(id:150)", demos)
    assert prompt == (H_ACT + "# task: a\ndef task():\nwalk('kitchen(id:50)')\n\n"
                      "# task: b\ndef task():\ngrab('x(id:1)')\n\n"
                      "# task: switch on stove(id:150)\ndef task():\n")


def test_demo_content_is_body_plus_answer_stripped():
    prompt = P.action_prompt("switch on stove(id:150)")
    assert P.demo_content(prompt, H_ACT, "switchon('stove(id:150)')\n") == (
        "# task: switch on stove(id:150)\ndef task():\nswitchon('stove(id:150)')")
    with pytest.raises(ValueError):
        P.demo_content(prompt, H_TASK, "x")


# ----------------------------------------------------------------------------- location line


def test_location_line_lists_every_instance_with_its_one_inside_parent():
    scene = apartment([(340, "plate", 262), (335, "plate", 132), (336, "plate", 158), (341, "book", 130)])
    # graph node order (the order the nodes were given), each with its container, else its room
    assert P.location_line(scene, "inside_plate_dishwasher(id:152): 2") == (
        "plate(id:340) is in livingroom(id:262), plate(id:335) is in kitchencabinet(id:132), "
        "plate(id:336) is in microwave(id:158)")
    # closed/turnon predicates and target tokens select nothing; no objects -> empty text
    assert P.location_line(scene, "closed_dishwasher(id:152): 1,turnon_dishwasher(id:152): 1") == ""
    assert P.goal_prompt(H_ACT, "", "closed_dishwasher(id:152): 1").startswith(
        H_ACT + "# key object location: \n")


def test_location_line_repeats_a_class_named_twice_as_the_code_does():
    scene = apartment([(335, "plate", 132)])
    text = "on_plate_sink(id:143): 1,inside_plate_dishwasher(id:152): 1,"
    assert P.location_line(scene, text) == ("plate(id:335) is in kitchencabinet(id:132), "
                                            "plate(id:335) is in kitchencabinet(id:132)")


def test_grouped_order_follows_the_subgoal_groups():
    scene = apartment([(332, "milk", 133), (333, "poundcake", 150)])
    text = "closed_stove(id:150): 1,on_milk_kitchentable(id:123): 1,inside_poundcake_stove(id:150): 1,"
    assert P.location_line(scene, text) == ("milk(id:332) is in kitchencabinet(id:133), "
                                            "poundcake(id:333) is in stove(id:150)")
    assert P.location_line(scene, text, "grouped") == ("poundcake(id:333) is in stove(id:150), "
                                                       "milk(id:332) is in kitchencabinet(id:133)")
    with pytest.raises(ValueError, match="location order"):
        P.location_line(scene, text, "alphabetical")


# ----------------------------------------------------------------------------- retrieval strings


def test_match_strings_mask_ids_and_the_object():
    assert P.match_goal("closed_dishwasher(id:152): 1,turnon_dishwasher(id:152): 1,"
                        "inside_cutleryfork_dishwasher(id:152): 1") == (
        "closed_dishwasher: 1,turnon_dishwasher: 1,inside_cutleryfork_dishwasher: 1")
    assert P.match_task("grab plate(id:333) in kitchencabinet(id:131)") == "grab something in kitchencabinet"
    assert P.match_task("put wineglass(id:336) on kitchentable(id:123)") == "put something on kitchentable"
    assert P.match_task("switch on stove(id:150)") == "switch on stove"


# ----------------------------------------------------------------------------- parsing real outputs

ACTION_DEV = ("walk('kitchencabinet(id:131)')\nopen('kitchencabinet(id:131)')\ngrab('plate(id:333)')\n"
              "close('kitchencabinet(id:131)')")
GOAL_ACTION_DEV = ('# the goal means the task is "put one plate on sink"\n# find the plate\n'
                   "walk('kitchen(id:50)')\ngrab('plate(id:332)')\nwalk('sink(id:143)')\n"
                   "putback('plate(id:332)', 'sink(id:143)')\n# done")
TASK_DEV = ('# the goal means the task is "put one cutleryfork in dishwasher and switch on dishwasher"\n'
            "# grab the cutleryfork\ngrab cutleryfork(id:332) in kitchencabinet(id:129)\n"
            "# put the cutleryfork in dishwasher\nput cutleryfork(id:332) in dishwasher(id:152)\n"
            "# switch on the dishwasher\nswitch on dishwasher(id:152)")


def test_parse_actions_on_real_outputs():
    assert P.parse_actions(ACTION_DEV) == (
        ["[walk] <kitchencabinet> (131)", "[open] <kitchencabinet> (131)", "[grab] <plate> (333)",
         "[close] <kitchencabinet> (131)"], [])
    plan, dropped = P.parse_actions(GOAL_ACTION_DEV)
    assert plan == ["[walk] <kitchen> (50)", "[grab] <plate> (332)", "[walk] <sink> (143)",
                    "[putback] <plate> (332) <sink> (143)"]
    assert dropped == ['# the goal means the task is "put one plate on sink"', "# find the plate", "# done"]


def test_parse_actions_quirks_of_the_code():
    text = ("  find ( 'sink(id:143)' )\n"            # spaces removed, find -> walk
            "grab('plate(id:1)') # and more\n"       # anchored at the start only
            'grab("plate(id:1)")\n'                   # double quotes: dropped
            "switchoff('tv(id:3)')\n"                 # verb outside the list: dropped
            "put('a(id:1)', 'b(id:2)')\n"             # not putin/putback: dropped
            "def task():\n\n"                         # blank lines are not counted
            "putin('a(id:1)','b(id:2)')trailing")
    assert P.parse_actions(text) == (
        ["[walk] <sink> (143)", "[grab] <plate> (1)", "[putin] <a> (1) <b> (2)"],
        ['grab("plate(id:1)")', "switchoff('tv(id:3)')", "put('a(id:1)', 'b(id:2)')", "def task():"])


def test_parse_subtasks_on_a_real_output():
    subtasks, dropped = P.parse_subtasks(TASK_DEV)
    assert subtasks == ["grab cutleryfork(id:332) in kitchencabinet(id:129)",
                        "put cutleryfork(id:332) in dishwasher(id:152)", "switch on dishwasher(id:152)"]
    assert len(dropped) == 4 and all(line.startswith("#") for line in dropped)


def test_parse_subtasks_filter_rules():
    text = "  grab x in y  \nput a on\nswitch on\nswitch off tv\ngrabbing a in b\nput 1 2 in 3 4\n# put a in b"
    assert P.parse_subtasks(text) == (["grab x in y", "put 1 2 in 3 4"],
                                      ["put a on", "switch on", "switch off tv", "grabbing a in b",
                                       "# put a in b"])


def test_truncation_cuts_at_the_first_marker():
    text = "walk('a(id:1)')\n# task: grab b(id:2) in c(id:3)\ndef task():\ngrab('b(id:2)')"
    assert P.truncate(text, P.ACTION_MARKER) == ("walk('a(id:1)')\n", True)
    assert P.truncate("x", P.GOAL_MARKER) == ("x", False)


def test_read_answer_takes_the_text_after_the_prompt_strips_it_cuts_it_and_parses_it():
    prompt = P.action_prompt("grab a(id:1) in b(id:2)")
    text = f"junk\n{prompt}  walk('b(id:2)')\nhello\n# task: grab c(id:3) in d(id:4)\nwalk('d(id:4)')\n\n"
    read = P.read_answer(text, P.ACTION_MARKER, P.parse_actions, prompt)
    assert read == (["[walk] <b> (2)"], ["hello"], "# task: grab c(id:3) in d(id:4)\nwalk('d(id:4)')")
    assert P.read_answer("  grab x in y\n# x\n", P.GOAL_MARKER, P.parse_subtasks) == (["grab x in y"], ["# x"], "")
    assert P.read_answer(prompt, P.ACTION_MARKER).parsed == []          # a bare copy of the prompt is nothing


def test_after_prompt_keeps_the_text_after_the_last_copy_as_the_papers_split_does():
    prompt = P.action_prompt("grab a(id:1) in b(id:2)")
    text = f"walk('x(id:9)')\n{prompt}walk('y(id:8)')\n{prompt}walk('b(id:2)')"
    assert P.after_prompt(text, prompt) == "walk('b(id:2)')"
    assert P.after_prompt("walk('b(id:2)')", prompt) == "walk('b(id:2)')"
    # the paper splits prompt + output from the left: a prompt that overlaps itself is no rsplit
    for prompt, text in (("aa", "aaa"), ("aba", "bababa"), ("x", "")):
        assert P.after_prompt(text, prompt) == (prompt + text).split(prompt)[-1]
    assert P.after_prompt("aaa", "aa") == "a"


def test_goal_sentences_match_the_corpus():
    assert P.describe_goal("closed_dishwasher(id:152): 1,turnon_dishwasher(id:152): 1,"
                           "inside_cutleryfork_dishwasher(id:152): 3,inside_wineglass_dishwasher(id:152): 3") == (
        "put three cutleryforks and three wineglasses in dishwasher and switch on dishwasher")
    assert P.describe_goal("closed_dishwasher(id:152): 1,turnon_dishwasher(id:152): 1,inside_wineglass_"
                           "dishwasher(id:152): 3,inside_plate_dishwasher(id:152): 1,inside_cutleryfork_"
                           "dishwasher(id:152): 1,on_waterglass_sink(id:143): 1,") == (
        "put three wineglasses, one plate, and one cutleryfork in dishwasher and switch on dishwasher "
        "and put one waterglass on sink")
    assert P.describe_goal("on_milk_kitchentable(id:123): 2") == "put two milk on kitchentable"


# ----------------------------------------------------------------------------- properties

_names = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_0123456789", min_size=1, max_size=12)
_ids = st.integers(min_value=0, max_value=10**6)
_steps = st.one_of(
    st.builds(lambda v, n, i: f"[{v}] <{n}> ({i})",
              st.sampled_from(["walk", "open", "grab", "close", "switchon"]), _names, _ids),
    st.builds(lambda v, a, i, b, j: f"[{v}] <{a}> ({i}) <{b}> ({j})",
              st.sampled_from(["putin", "putback"]), _names, _ids, _names, _ids))


@settings(max_examples=200, deadline=None)
@given(st.lists(_steps, max_size=12))
def test_calls_rendered_from_a_plan_parse_back_to_it(plan):
    assert P.parse_actions(P.action_answer(plan)) == (plan, [])


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=300))
def test_parsers_never_raise_and_account_for_every_line(text):
    plan, dropped = P.parse_actions(text)
    lines = [line for line in text.split("\n") if line.strip()]
    assert len(plan) + len(dropped) == len(lines)
    subtasks, dropped = P.parse_subtasks(text)
    assert len(subtasks) + len(dropped) == len(lines)
