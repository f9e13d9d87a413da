"""One test per precondition and effect of the reference (virtualhome-semantics.md sections 2 and 9),
each named by its rule. The scene is conftest.small_graph: the character (3) starts in the
livingroom (2); the kitchen (1) has a kitchentable (10), fridge (11, chicken 21 inside), microwave
(12) and sink (13)."""
import pytest

import sim
from conftest import small_graph

SCENE = sim.Scene.from_graph(small_graph())
L = {  # script lines by short name
    "kitchen": "<kitchen> (1)", "livingroom": "<livingroom> (2)", "kitchentable": "<kitchentable> (10)",
    "fridge": "<fridge> (11)", "microwave": "<microwave> (12)", "sink": "<sink> (13)",
    "coffeetable": "<coffeetable> (14)", "cabinet": "<cabinet> (15)", "bookshelf": "<bookshelf> (16)",
    "plate": "<plate> (20)", "chicken": "<chicken> (21)", "cupcake": "<cupcake> (22)",
    "wineglass": "<wineglass> (23)", "poundcake": "<poundcake> (24)", "pancake": "<pancake> (25)",
    "knife": "<cutleryknife> (26)", "juice": "<juice> (27)", "book": "<book> (28)", "milk": "<milk> (29)",
    "sofa": "<sofa> (30)", "tv": "<tv> (31)", "shirt": "<shirt> (32)", "lamp": "<lamp> (33)",
    "woman": "<woman> (34)", "box": "<box> (35)", "towel": "<towel> (36)", "chair": "<chair> (37)",
    "keyboard": "<keyboard> (38)", "hand": "<hand> (39)",
}


def s(action, *names):
    return " ".join([f"[{action}]"] + [L[n] for n in names])


def run(plan, rules="vh", scene=SCENE, options=None):
    return sim.execute(scene, plan, rules=rules, options=options)


def edges(result):
    return {(e["from_id"], e["relation_type"], e["to_id"]) for e in result.final_graph()["edges"]}


def states(result, node_id):
    return set(next(n for n in result.final_graph()["nodes"] if n["id"] == node_id)["states"])


CHAR = 3
HOLD_TWO = [s("walk", "coffeetable"), s("grab", "plate"), s("grab", "wineglass")]

FAILURES = [  # rule, rules, plan (the last line fails), error type, message before ' when executing'
    ("2.1 walk: the character must not sit", "vh",
     [s("walk", "sofa"), s("sit", "sofa"), s("walk", "kitchen")], "wrong_order", "<character> (3) is sitting"),
    ("2.1 walk (mldt): target not inside a closed container", "mldt",
     [s("walk", "chicken")], "missing_step", "<chicken> (21) is inside other closed thing"),
    ("2.4 grab: GRABBABLE", "vh", [s("walk", "sofa"), s("grab", "sofa")], "affordance",
     "<sofa> (30) is not grabbable"),
    ("2.4 grab: not already grabbed", "mldt", [s("grab", "plate"), s("grab", "plate")], "additional_step",
     "<plate> (20) already grabbed"),
    ("2.4 grab: close", "vh", [s("grab", "poundcake")], "missing_step",
     "<character> (3) is not close to <poundcake> (24)"),
    ("2.4 grab: close, once close is wrong order", "vh",
     [s("walk", "poundcake"), s("walk", "livingroom"), s("grab", "poundcake")], "wrong_order",
     "<character> (3) is not close to <poundcake> (24)"),
    ("2.4 grab: not inside a closed thing", "vh", [s("walk", "fridge"), s("grab", "chicken")],
     "missing_step", "<chicken> (21) is inside other closed thing"),
    ("2.4 grab: a free hand", "vh", HOLD_TWO + [s("grab", "book")], "wrong_order",
     "<character> (3) does not have a free hand"),
    ("2.4 grab (mldt): GRABBABLE", "mldt", [s("grab", "sofa")], "affordance", "<sofa> (30) is not grabbable"),
    ("2.4 grab (mldt): not inside a closed thing", "mldt", [s("grab", "chicken")], "missing_step",
     "<chicken> (21) is inside other closed thing"),
    ("2.4 grab (mldt): a free hand", "mldt", [s("grab", "plate"), s("grab", "wineglass"), s("grab", "book")],
     "wrong_order", "<character> (3) does not have a free hand"),
    ("2.5 open: CAN_OPEN", "vh", [s("walk", "sofa"), s("open", "sofa")], "affordance",
     "<sofa> (30) can not be opened"),
    ("2.5 open: close", "vh", [s("open", "cabinet")], "missing_step",
     "<character> (3) is not close to <cabinet> (15)"),
    ("2.5 close: close", "vh", [s("close", "bookshelf")], "missing_step",
     "<character> (3) is not close to <bookshelf> (16)"),
    ("2.5 open: a free hand", "vh", HOLD_TWO + [s("walk", "cabinet"), s("open", "cabinet")], "wrong_order",
     "<character> (3) does not have a free hand"),
    ("2.5 open: CLOSED", "vh", [s("walk", "bookshelf"), s("open", "bookshelf")], "additional_step",
     "<bookshelf> (16) is not closed"),
    ("2.5 close: OPEN", "vh", [s("walk", "cabinet"), s("close", "cabinet")], "additional_step",
     "<cabinet> (15) is not open"),
    ("2.5 open: not while switched on", "vh",
     [s("walk", "microwave"), s("switchon", "microwave"), s("open", "microwave")], "additional_step",
     "<microwave> (12) is still on"),
    ("2.6 putback: holding the object", "mldt", [s("walk", "coffeetable"), s("putback", "plate", "coffeetable")],
     "missing_step", "<character> (3) is not holding <plate> (20)"),
    ("2.6 putback: close to the destination", "mldt", [s("grab", "plate"), s("putback", "plate", "kitchentable")],
     "missing_step", "<character> (3) is not close to <kitchentable> (10)"),
    ("2.6 putin: close to the destination", "vh",
     [s("walk", "coffeetable"), s("grab", "plate"), s("putin", "plate", "fridge")], "missing_step",
     "<character> (3) is not close to <fridge> (11)"),
    ("2.6 putin: an openable destination must be open", "vh",
     [s("walk", "coffeetable"), s("grab", "plate"), s("walk", "cabinet"), s("putin", "plate", "cabinet")],
     "affordance", "<cabinet> (15) is not open or is not openable"),
    ("2.6 putin (mldt): the destination must be openable", "mldt",
     [s("grab", "plate"), s("walk", "sink"), s("putin", "plate", "sink")], "affordance",
     "<sink> (13) is not open or is not openable"),
    ("2.6 putback (mldt): the destination must be a surface or sink", "mldt",
     [s("grab", "plate"), s("walk", "microwave"), s("putback", "plate", "microwave")], "affordance",
     "<microwave> (12) is not a surface"),
    ("2.6 putback: both ids exist", "mldt", [s("grab", "plate"), "[putback] <plate> (20) <table> (99)"],
     "unknown_object", "<table> (99) cannot be found"),
    ("2.6 putobjback: a grab memo", "vh", [s("putobjback", "plate")], "missing_step", "<plate> (20) not grabbed"),
    ("2.7 switchon: HAS_SWITCH", "mldt", [s("walk", "kitchentable"), s("switchon", "kitchentable")],
     "affordance", "<kitchentable> (10) does not have a switch"),
    ("2.7 switchon: close", "vh", [s("switchon", "tv")], "missing_step",
     "<character> (3) is not close to <tv> (31)"),
    ("2.7 switchon: OFF", "vh", [s("walk", "lamp"), s("switchon", "lamp")], "additional_step",
     "<lamp> (33) is not off"),
    ("2.7 switchon: not unplugged", "vh", [s("walk", "lamp"), s("switchoff", "lamp"), s("switchon", "lamp")],
     "additional_step", "<lamp> (33) is unplugged"),
    ("2.7 switchoff: ON", "vh", [s("walk", "tv"), s("switchoff", "tv")], "additional_step", "<tv> (31) is not on"),
    ("2.7 switchoff: HAS_SWITCH", "vh", [s("walk", "box"), s("switchoff", "box")], "affordance",
     "<box> (35) does not have a switch"),
    ("2.8 sit: close", "vh", [s("sit", "chair")], "missing_step", "<character> (3) is not close to <chair> (37)"),
    ("2.8 sit: not already sitting", "vh", [s("walk", "sofa"), s("sit", "sofa"), s("sit", "sofa")],
     "additional_step", "<character> (3) is sitting"),
    ("2.8 sit: SITTABLE", "vh", [s("walk", "coffeetable"), s("sit", "coffeetable")], "affordance",
     "<coffeetable> (14) is not sittable"),
    ("2.8 sit: capacity", "vh",
     [s("walk", "coffeetable"), s("grab", "plate"), s("walk", "chair"), s("putback", "plate", "chair"),
      s("sit", "chair")], "missing_step", "Too many things on <chair> (37)"),
    ("2.8 standup: sitting or lying", "vh", [s("standup")], "additional_step", "<character> (3) is not sitting"),
    ("2.9 lookat: facing", "vh", [s("lookat", "tv")], "missing_step", "<character> (3) does not face <tv> (31)"),
    ("9.1 pointat: facing", "vh", [s("pointat", "tv")], "missing_step", "<character> (3) does not face <tv> (31)"),
    ("2.10 drink: DRINKABLE or RECIPIENT", "vh", [s("walk", "coffeetable"), s("drink", "book")], "affordance",
     "<book> (28) is not drinkable or not recipient"),
    ("2.10 drink: holding", "vh", [s("walk", "coffeetable"), s("drink", "wineglass")], "missing_step",
     "<character> (3) is not holding <wineglass> (23)"),
    ("2.11 drop: holding", "vh", [s("drop", "plate")], "missing_step", "<character> (3) is not holding <plate> (20)"),
    ("9.1 wipe: close", "vh", [s("wipe", "kitchentable")], "missing_step",
     "<character> (3) is not close to <kitchentable> (10)"),
    ("9.1 wipe: holding something", "vh", [s("walk", "coffeetable"), s("wipe", "coffeetable")], "missing_step",
     "<character> (3) does not hold anything in hands"),
    ("9.1 wash: close", "vh", [s("wash", "poundcake")], "missing_step",
     "<character> (3) is not close to <poundcake> (24)"),
    ("9.1 puton: holding", "vh", [s("walk", "sofa"), s("puton", "shirt")], "missing_step",
     "<character> (3) is not holding <shirt> (32)"),
    ("9.1 puton: CLOTHES", "vh", [s("walk", "coffeetable"), s("grab", "plate"), s("puton", "plate")],
     "affordance", "<plate> (20) is not clothes"),
    ("9.1 putoff: worn", "vh", [s("putoff", "shirt")], "missing_step", "<shirt> (32) is not on <character> (3)"),
    ("9.1 greet: PERSON", "vh", [s("greet", "box")], "affordance", "<box> (35) is not person"),
    ("9.1 read: READABLE", "vh", [s("walk", "coffeetable"), s("grab", "plate"), s("read", "plate")], "affordance",
     "<plate> (20) is not readable"),
    ("9.1 read: holding", "vh", [s("read", "book")], "missing_step", "<character> (3) is not holding <book> (28)"),
    ("9.1 touch: close", "vh", [s("touch", "box")], "missing_step", "<character> (3) is not close to <box> (35)"),
    ("9.1 touch: not inside a closed thing", "vh", [s("walk", "cabinet"), s("touch", "cupcake")], "missing_step",
     "<cupcake> (22) is inside other closed thing"),
    ("9.1 lie: close", "vh", [s("lie", "sofa")], "missing_step", "<character> (3) is not close to <sofa> (30)"),
    ("9.1 lie: not lying", "vh",
     [s("walk", "sofa"), s("grab", "shirt"), s("grab", "towel"), s("lie", "sofa"), s("lie", "sofa")],
     "additional_step", "<character> (3) is lying"),
    ("9.1 lie: LIEABLE", "vh", [s("walk", "chair"), s("lie", "chair")], "affordance", "<chair> (37) is not lieable"),
    ("9.1 lie: capacity", "vh", [s("walk", "sofa"), s("lie", "sofa")], "missing_step", "Too many things on <sofa> (30)"),
    ("9.1 pour: POURABLE or DRINKABLE", "vh", [s("walk", "coffeetable"), s("pour", "plate", "wineglass")],
     "affordance", "<plate> (20) is not pourable or drinkable"),
    ("9.1 pour: RECIPIENT", "vh", [s("walk", "coffeetable"), s("pour", "wineglass", "book")], "affordance",
     "<book> (28) is not recipient"),
    ("9.1 pour: holding", "vh", [s("walk", "coffeetable"), s("pour", "wineglass", "plate")], "missing_step",
     "<character> (3) is not holding <wineglass> (23)"),
    ("9.1 pour: close", "vh",
     [s("walk", "coffeetable"), s("grab", "wineglass"), s("walk", "kitchen"), s("pour", "wineglass", "plate")],
     "missing_step", "<character> (3) is not close to <plate> (20)"),     # never a direct CLOSE edge
    ("7.1 wrong order: a direct CLOSE edge in an earlier state", "vh",
     [s("walk", "plate"), s("grab", "wineglass"), s("walk", "kitchen"), s("pour", "wineglass", "plate")],
     "wrong_order", "<character> (3) is not close to <plate> (20)"),
    ("9.1 type: close", "vh", [s("type", "keyboard")], "missing_step",
     "<character> (3) is not close to <keyboard> (38)"),
    ("9.1 type: HAS_SWITCH unless a keyboard", "vh", [s("walk", "coffeetable"), s("type", "plate")], "affordance",
     "<plate> (20) does not have switch"),
    ("9.1 watch: LOOKABLE", "vh", [s("watch", "box")], "affordance", "<box> (35) not lookable"),
    ("9.1 watch: same room", "vh", [s("walk", "kitchen"), s("watch", "tv")], "affordance",
     "char room <kitchen> (1) is not node room <livingroom> (2)"),
    ("9.1 watch: facing", "vh", [s("watch", "tv")], "missing_step", "<character> (3) does not face <tv> (31)"),
    ("9.1 push: close", "vh", [s("push", "box")], "missing_step", "<character> (3) is not close to <box> (35)"),
    ("9.1 pull: MOVABLE", "vh", [s("walk", "coffeetable"), s("pull", "book")], "affordance",
     "<book> (28) is not movable"),
    ("9.1 push: not inside a closed thing", "vh", [s("walk", "cabinet"), s("push", "cupcake")], "missing_step",
     "<cupcake> (22) is inside other closed thing"),
    ("9.1 move: a free hand", "vh", HOLD_TWO + [s("walk", "box"), s("move", "box")], "wrong_order",
     "<character> (3) does not have a free hand"),
    ("9.1 squeeze: a free hand", "vh", HOLD_TWO + [s("walk", "towel"), s("squeeze", "towel")], "wrong_order",
     "<character> (3) does not have a free hand"),
    ("9.1 squeeze: close", "vh", [s("squeeze", "towel")], "missing_step",
     "<character> (3) is not close to <towel> (36)"),
    ("9.1 squeeze: CLOTHES or a squeezable class", "vh", [s("walk", "coffeetable"), s("squeeze", "plate")],
     "affordance", "<plate> (20) is not clothes"),
    ("9.1 plugin: HAS_PLUG", "vh", [s("walk", "box"), s("plugin", "box")], "affordance",
     "<box> (35) does not have a plug"),
    ("9.1 plugin: close", "vh", [s("plugin", "lamp")], "missing_step", "<character> (3) is not close to <lamp> (33)"),
    ("9.1 plugin: a free hand", "vh", HOLD_TWO + [s("walk", "lamp"), s("plugin", "lamp")], "wrong_order",
     "<character> (3) does not have a free hand"),
    ("9.1 plugin: PLUGGED_OUT", "vh", [s("walk", "tv"), s("plugin", "tv")], "additional_step",
     "<tv> (31) is not plugged_out"),
    ("9.1 plugout: PLUGGED_IN", "vh", [s("walk", "lamp"), s("plugout", "lamp")], "additional_step",
     "<lamp> (33) is not plugged_in"),
    ("9.1 cut: a free hand", "vh", HOLD_TWO + [s("walk", "pancake"), s("cut", "pancake")], "wrong_order",
     "<character> (3) does not have a free hand"),
    ("9.1 cut: close", "vh", [s("cut", "pancake")], "missing_step", "<character> (3) is not close to <pancake> (25)"),
    ("9.1 cut: EATABLE", "vh", [s("walk", "kitchentable"), s("grab", "knife"), s("cut", "juice")], "affordance",
     "<juice> (27) is not eatable"),
    ("9.1 cut: CUTTABLE", "vh", [s("walk", "kitchentable"), s("grab", "knife"), s("cut", "poundcake")],
     "affordance", "<poundcake> (24) is not cuttable"),
    ("9.1 cut: holding a knife", "vh", [s("walk", "kitchentable"), s("cut", "pancake")], "missing_step",
     "<character> (3) is not holding a knife"),
    ("9.1 eat: close", "vh", [s("eat", "poundcake")], "missing_step",
     "<character> (3) is not close to <poundcake> (24)"),
    ("9.1 eat: EATABLE, nothing on it", "vh", [s("walk", "box"), s("eat", "box")], "affordance",
     "<box> (35) is not eatable"),
    ("9.1 eat: EATABLE, nothing eatable on it", "vh", [s("walk", "sofa"), s("eat", "sofa")], "affordance",
     "none of object on <sofa> (30) is eatable"),
    ("9.1 sleep: lying or sitting", "vh", [s("sleep")], "missing_step", "<character> (3) is not lying or sitting"),
    ("9.1 wakeup: lying or sitting", "vh", [s("wakeup")], "missing_step", "<character> (3) is not lying or sitting"),
    ("9.2 lookat_short: not supported", "vh", [s("lookat_short", "tv")], "unknown_action",
     "Execution of LOOKAT_SHORT is not supported"),
    ("3.1 mldt: only the MLDT actions", "mldt", [s("walk", "tv"), s("switchoff", "tv")], "unknown_action",
     'Unknown action "SWITCHOFF"'),
    ("3.2 ids: unknown id", "vh", ["[walk] <table> (99)"], "unknown_object", "<table> (99) cannot be found"),
]


@pytest.mark.parametrize("rule,rules,plan,etype,text", FAILURES, ids=[f[0] for f in FAILURES])
def test_precondition(rule, rules, plan, etype, text):
    result = run(plan, rules)
    k = len(plan)
    suffix = f' when executing "{sim._render(sim.parse_line(plan[-1]), k)}"'
    if etype == "additional_step" and rules == "vh":      # EAI: skipped, execution goes on
        assert result.executable and result.failed_step is None
        assert result.skipped == [(k - 1, etype, text + suffix)]
    else:
        assert (result.executable, result.failed_step, result.error_type) == (False, k - 1, etype)
        assert result.message == text + suffix
        assert result.steps_run == k - 1
    # a failed step leaves the state exactly as the successful prefix left it
    assert result.final_graph() == run(plan[:-1], rules).final_graph()


# ---- effects ------------------------------------------------------------------------------------------

def test_2_1_walk_to_room_leaves_only_the_room():
    r = run([s("walk", "coffeetable"), s("walk", "kitchen")])
    mine = {e for e in edges(r) if CHAR in (e[0], e[2])}
    assert mine == {(CHAR, "INSIDE", 1)}


def test_2_1_walk_to_object_makes_it_its_container_and_body_parts_close():
    r = run([s("walk", "chicken")])                    # vh allows walking to an object in a closed fridge
    e = edges(r)
    for other in (21, 11, 39):
        assert (CHAR, "CLOSE", other) in e and (other, "CLOSE", CHAR) in e
    assert (CHAR, "INSIDE", 1) in e and (CHAR, "INSIDE", 2) not in e


def test_2_1_walk_to_openable_makes_its_contents_close_even_when_closed():
    e = edges(run([s("walk", "fridge")]))
    assert (CHAR, "CLOSE", 21) in e and "CLOSED" in states(run([s("walk", "fridge")]), 11)


def test_2_1_walk_to_object_makes_its_surface_close_not_its_neighbours():
    e = edges(run([s("walk", "plate")]))
    assert (CHAR, "CLOSE", 14) in e and (CHAR, "CLOSE", 23) not in e


def test_2_1_walk_leaves_held_objects_in_the_old_room_unless_fixed():
    plan = [s("walk", "coffeetable"), s("grab", "plate"), s("walk", "kitchen")]
    e = edges(run(plan))
    assert (20, "INSIDE", 2) in e and (20, "INSIDE", 1) not in e      # VirtualHome: the old room
    assert (CHAR, "CLOSE", 20) in e and (20, "CLOSE", CHAR) in e
    for fixed in (run(plan, options=[sim.rules.CARRY_TO_NEW_ROOM]), run(plan, "mldt")):
        assert (20, "INSIDE", 1) in edges(fixed) and (20, "INSIDE", 2) not in edges(fixed)


def test_2_1_walk_clears_facing():
    e = edges(run([s("turnto", "tv"), s("walk", "kitchen")]))
    assert not any(x[0] == CHAR and x[1] == "FACING" for x in e)


def test_2_1_walk_needs_a_room():
    graph = small_graph()
    graph["nodes"].append({"id": 60, "class_name": "ghost", "category": "Props", "properties": [], "states": []})
    scene = sim.Scene.from_graph(graph, validate=False)
    r = run(["[walk] <ghost> (60)"], scene=scene)
    assert r.error_type == "missing_step" and r.message.startswith("<ghost> (60) is not in any room")


def test_2_2_find_close_target_only_adds_closeness():
    r = run([s("walk", "coffeetable"), s("turnto", "tv"), s("find", "plate")])
    e = edges(r)
    assert (CHAR, "CLOSE", 20) in e and (CHAR, "CLOSE", 14) in e
    assert not any(x[0] == CHAR and x[1] == "FACING" for x in e)


def test_2_2_find_far_target_walks():
    assert edges(run([s("find", "poundcake")])) == edges(run([s("walk", "poundcake")]))


def test_2_2_find_in_mldt_is_walk():
    assert edges(run([s("find", "kitchen")], "mldt")) == edges(run([s("walk", "kitchen")], "mldt"))


def test_2_4_grab_effects():
    r = run([s("walk", "coffeetable"), s("grab", "plate"), s("grab", "wineglass")])
    e = edges(r)
    assert (CHAR, "HOLDS_RH", 20) in e and (CHAR, "HOLDS_LH", 23) in e      # right hand first
    assert not any(x[0] == 20 and x[1] in ("ON", "CLOSE") and x[2] != CHAR for x in e)
    assert (20, "INSIDE", 2) in e and (CHAR, "CLOSE", 14) in e


def test_2_4_grab_deletes_edges_of_things_resting_on_the_object():
    plan = [s("walk", "coffeetable"), s("grab", "book"), s("putback", "book", "plate"), s("grab", "plate")]
    e = edges(run(plan))
    assert (28, "ON", 20) not in e and (28, "INSIDE", 2) in e


def test_2_4_grab_mldt_walks_to_the_object_across_rooms():
    r = run([s("grab", "poundcake")], "mldt")
    e = edges(r)
    assert r.executable and (CHAR, "HOLDS_RH", 24) in e and (CHAR, "INSIDE", 1) in e
    assert (24, "INSIDE", 1) in e and (CHAR, "CLOSE", 10) in e


def test_2_4_grab_memo_blocks_regrab_after_puton_vh():
    plan = [s("walk", "sofa"), s("grab", "shirt"), s("puton", "shirt"), s("grab", "shirt")]
    r = run(plan)
    assert r.skipped and r.skipped[0][2].startswith("<shirt> (32) already grabbed")


def test_2_5_open_and_close_swap_states_and_keep_contents():
    r = run([s("walk", "cabinet"), s("open", "cabinet")])
    assert {"OPEN"} <= states(r, 15) and "CLOSED" not in states(r, 15)
    r2 = run([s("walk", "cabinet"), s("open", "cabinet"), s("close", "cabinet")])
    assert "CLOSED" in states(r2, 15) and (22, "INSIDE", 15) in edges(r2)


def test_2_5_close_needs_no_free_hand():
    plan = HOLD_TWO + [s("walk", "bookshelf"), s("close", "bookshelf")]
    assert run(plan).executable and "CLOSED" in states(run(plan), 16)


def test_2_6_putback_effects():
    plan = [s("walk", "coffeetable"), s("grab", "plate"), s("walk", "kitchentable"),
            s("putback", "plate", "kitchentable")]
    e = edges(run(plan))
    assert (20, "ON", 10) in e and (20, "CLOSE", 10) in e and (10, "CLOSE", 20) in e
    assert (CHAR, "CLOSE", 10) in e and (CHAR, "HOLDS_RH", 20) not in e
    assert (20, "INSIDE", 2) in e                     # carried from the livingroom (VirtualHome)
    assert (20, "INSIDE", 1) in edges(run(plan, options=sim.VH_FIXES))


def test_2_6_putin_effects_and_memo_cleared():
    plan = [s("walk", "coffeetable"), s("grab", "plate"), s("walk", "fridge"), s("open", "fridge"),
            s("putin", "plate", "fridge"), s("grab", "plate")]
    r = run(plan)
    assert r.executable and not r.skipped             # the memo was cleared: it can be grabbed again
    e = edges(run(plan[:-1]))
    assert (20, "INSIDE", 11) in e and (20, "INSIDE", 2) in e
    assert sim.check_goal(run(plan[:-1]), {"inside_plate_11": 1}) == {"inside_plate_11": (1, 1)}


def test_2_6_vh_puts_check_nothing_about_the_destination():
    plan = [s("walk", "coffeetable"), s("grab", "plate"), s("walk", "microwave"),
            s("putback", "plate", "microwave")]
    assert run(plan).executable and not run(plan, "mldt").executable
    plan = [s("walk", "coffeetable"), s("grab", "plate"), s("walk", "sink"), s("putin", "plate", "sink")]
    assert run(plan).executable and not run(plan, "mldt").executable


def test_2_6_mldt_putback_on_sink():
    plan = [s("grab", "plate"), s("walk", "sink"), s("putback", "plate", "sink")]
    assert sim.execute(SCENE, plan, {"on_plate_13": 1}).success


def test_2_6_putobjback_returns_the_object_to_its_support():
    e = edges(run([s("walk", "coffeetable"), s("grab", "plate"), s("putobjback", "plate")]))
    assert (20, "ON", 14) in e and (CHAR, "HOLDS_RH", 20) not in e


def test_2_6_putobjback_restores_the_remembered_relation():
    e = edges(run([s("walk", "bookshelf"), s("grab", "milk"), s("putobjback", "milk")]))
    assert (29, "INSIDE", 16) in e and (29, "ON", 16) not in e
    # only CLOSE to the character: VirtualHome remembers (character, CLOSE), adds character CLOSE
    # character at the grab, and puts it back CLOSE to the character, not ON it
    plan = [s("walk", "coffeetable"), s("grab", "plate"), s("drop", "plate"), s("walk", "plate"),
            s("grab", "plate")]
    assert (CHAR, "CLOSE", CHAR) in edges(run(plan))
    e = edges(run(plan + [s("putobjback", "plate")]))
    assert {(20, "CLOSE", CHAR), (CHAR, "CLOSE", 20), (CHAR, "CLOSE", CHAR)} <= e and (20, "ON", CHAR) not in e
    assert (CHAR, "CLOSE", CHAR) not in edges(run(plan, "mldt"))


def test_2_7_switchon_effect_and_no_open_closed_interaction():
    plan = [s("walk", "microwave"), s("open", "microwave"), s("switchon", "microwave")]
    r = run(plan, "mldt")
    assert r.executable and {"ON", "OPEN"} <= states(r, 12) and "OFF" not in states(r, 12)


def test_2_7_switchoff_effect():
    r = run([s("walk", "lamp"), s("switchoff", "lamp")])
    assert "OFF" in states(r, 33) and "ON" not in states(r, 33)


def test_2_8_sit_effects_and_standup():
    r = run([s("walk", "sofa"), s("sit", "sofa")])
    e = edges(r)
    assert (CHAR, "ON", 30) in e and (CHAR, "FACING", 31) in e and "SITTING" in states(r, CHAR)
    assert run([s("walk", "sofa"), s("sit", "sofa"), s("lookat", "tv")]).executable
    r = run([s("walk", "sofa"), s("sit", "sofa"), s("standup")])
    assert "SITTING" not in states(r, CHAR) and (CHAR, "ON", 30) in edges(r)   # VirtualHome keeps it
    r = run([s("walk", "sofa"), s("sit", "sofa"), s("standup")], options=[sim.rules.STANDUP_LEAVES_SEAT])
    assert "SITTING" not in states(r, CHAR) and (CHAR, "ON", 30) not in edges(r)


def test_2_9_turnto_sets_facing_and_lookat_then_passes():
    r = run([s("turnto", "tv"), s("lookat", "tv"), s("pointat", "tv")])
    assert r.executable and (CHAR, "FACING", 31) in edges(r)


def test_2_10_drink_passes_when_holding():
    assert run([s("walk", "kitchentable"), s("grab", "juice"), s("drink", "juice")]).executable


def test_2_11_drop_leaves_the_object_in_the_room():
    e = edges(run([s("walk", "coffeetable"), s("grab", "plate"), s("walk", "kitchen"), s("drop", "plate")]))
    assert (20, "INSIDE", 1) in e and (CHAR, "HOLDS_RH", 20) not in e and not any(
        x[0] == 20 and x[1] == "ON" for x in e)
    e = edges(run([s("walk", "coffeetable"), s("grab", "plate"), s("release", "plate")]))
    assert (CHAR, "HOLDS_RH", 20) not in e


def test_9_1_wipe_and_wash_clean():
    r = run([s("walk", "towel"), s("grab", "shirt"), s("wipe", "towel")])
    assert "CLEAN" in states(r, 36) and "DIRTY" not in states(r, 36)
    for action in ("wash", "rinse", "scrub"):
        r = run([s("walk", "towel"), s(action, "towel")])
        assert "CLEAN" in states(r, 36) and "DIRTY" not in states(r, 36)


def test_9_1_puton_and_putoff():
    r = run([s("walk", "sofa"), s("grab", "shirt"), s("puton", "shirt")])
    e = edges(r)
    assert (32, "ON", CHAR) in e and (CHAR, "HOLDS_RH", 32) not in e
    e = edges(run([s("walk", "sofa"), s("grab", "shirt"), s("puton", "shirt"), s("putoff", "shirt")]))
    assert (32, "ON", CHAR) not in e


def test_9_1_putoff_needs_clothes():
    graph = small_graph()
    graph["edges"].append({"from_id": 35, "relation_type": "ON", "to_id": CHAR})
    r = run([s("putoff", "box")], scene=sim.Scene.from_graph(graph))
    assert r.error_type == "affordance" and r.message.startswith("<box> (35) is not clothes")


def test_9_1_lie_effects():
    r = run([s("walk", "sofa"), s("grab", "shirt"), s("grab", "towel"), s("lie", "sofa")])
    assert "LYING" in states(r, CHAR) and (CHAR, "ON", 30) in edges(r)
    assert run([s("walk", "sofa"), s("grab", "shirt"), s("grab", "towel"), s("lie", "sofa"),
                s("sleep"), s("wakeup"), s("standup")]).executable


def test_9_1_lying_character_cannot_walk():
    r = run([s("walk", "sofa"), s("grab", "shirt"), s("grab", "towel"), s("lie", "sofa"), s("walk", "kitchen")])
    assert r.error_type == "wrong_order" and r.message.startswith("<character> (3) is sitting")


def test_9_1_pour_puts_the_source_inside_until_the_next_walk():
    plan = [s("walk", "coffeetable"), s("grab", "wineglass"), s("pour", "wineglass", "plate")]
    assert (23, "INSIDE", 20) in edges(run(plan))
    assert (23, "INSIDE", 20) not in edges(run(plan + [s("walk", "kitchen")]))
    assert (CHAR, "HOLDS_RH", 23) in edges(run(plan))


def test_9_1_tests_that_pass_without_effects():
    ok = [
        [s("greet", "woman")],
        [s("walk", "coffeetable"), s("grab", "book"), s("read", "book")],
        [s("walk", "box"), s("touch", "box"), s("push", "box"), s("pull", "box"), s("move", "box")],
        [s("walk", "coffeetable"), s("push", "book")],          # push accepts any object
        [s("walk", "coffeetable"), s("type", "keyboard")],
        [s("walk", "sofa"), s("sit", "sofa"), s("watch", "tv")],
        [s("walk", "towel"), s("squeeze", "towel")],
        [s("walk", "kitchentable"), s("grab", "knife"), s("cut", "pancake")],
        [s("walk", "kitchentable"), s("eat", "poundcake")],
        [s("walk", "kitchentable"), s("grab", "juice"), s("drink", "juice")],
    ]
    for plan in ok:
        r = run(plan)
        assert r.executable and not r.skipped, (plan, r.message)
        assert r.final_graph() == run(plan[:-1]).final_graph(), plan


def test_9_1_plugout_and_plugin_swap_plug_states():
    r = run([s("walk", "tv"), s("plugout", "tv")])
    assert "PLUGGED_OUT" in states(r, 31) and "PLUGGED_IN" not in states(r, 31)
    r = run([s("walk", "tv"), s("switchon", "tv"), s("plugout", "tv")])
    assert r.executable and {"ON", "PLUGGED_OUT"} <= states(r, 31)      # succeeds, silently
    r = run([s("walk", "lamp"), s("plugin", "lamp")])
    assert "PLUGGED_IN" in states(r, 33)


def test_9_1_watch_inside_closed_thing_fails():
    graph = small_graph()
    graph["nodes"].append({"id": 61, "class_name": "drawing", "category": "Decor", "properties": ["LOOKABLE"],
                           "states": []})
    graph["edges"] += [{"from_id": 61, "relation_type": "INSIDE", "to_id": 2},
                       {"from_id": 61, "relation_type": "INSIDE", "to_id": 15}]
    r = run(["[turnto] <drawing> (61)", "[watch] <drawing> (61)"], scene=sim.Scene.from_graph(graph))
    assert r.error_type == "missing_step" and r.message.startswith("<drawing> (61) is inside other closed thing")


def test_9_1_watch_while_sitting_needs_direct_facing():
    graph = small_graph()
    graph["nodes"].append({"id": 62, "class_name": "drawing", "category": "Decor", "properties": ["LOOKABLE"],
                           "states": []})
    graph["edges"] += [{"from_id": 62, "relation_type": "INSIDE", "to_id": 2},
                       {"from_id": 31, "relation_type": "FACING", "to_id": 62}]
    r = run([s("walk", "sofa"), s("sit", "sofa"), "[watch] <drawing> (62)"], scene=sim.Scene.from_graph(graph))
    assert r.error_type == "missing_step"
    assert r.message.startswith("<character> (3) is not facing <drawing> (62) while sitting")


def test_7_additional_steps_are_skipped_and_counted_in_vh():
    plan = [s("walk", "cabinet"), s("close", "cabinet"), s("open", "cabinet"), s("open", "cabinet")]
    r = run(plan)
    assert r.executable and r.steps_run == 4 and [k for k, _, _ in r.skipped] == [1, 3]
    assert "OPEN" in states(r, 15)


def _with(extra_nodes, extra_edges):
    graph = small_graph()
    graph["nodes"] += extra_nodes
    graph["edges"] += extra_edges
    return sim.Scene.from_graph(graph)


def _node(nid, cls, props=(), states=()):
    return {"id": nid, "class_name": cls, "category": "Props", "properties": list(props), "states": list(states)}


def _in(nid, holder):
    return {"from_id": nid, "relation_type": "INSIDE", "to_id": holder}


def test_2_5_desk_and_window_open_without_can_open():
    scene = _with([_node(70, "desk", states=["CLOSED"]), _node(71, "window", states=["OPEN"])],
                  [_in(70, 2), _in(71, 2)])
    r = run(["[walk] <desk> (70)", "[open] <desk> (70)", "[walk] <window> (71)", "[close] <window> (71)"],
            scene=scene)
    assert r.executable and "OPEN" in states(r, 70) and "CLOSED" in states(r, 71)


def test_2_4_water_is_grabbable_and_pouring_water_empties_the_hand():
    scene = _with([_node(72, "water", ["POURABLE"])], [_in(72, 2)])
    plan = ["[walk] <water> (72)", "[grab] <water> (72)", "[walk] <plate> (20)", "[pour] <water> (72) <plate> (20)"]
    r = run(plan, scene=scene)
    assert r.executable
    e = edges(r)
    assert (72, "INSIDE", 20) in e and (CHAR, "HOLDS_RH", 72) not in e


def test_2_4_a_held_object_without_support_cannot_be_grabbed_again():
    scene = _with([_node(73, "ball", ["GRABBABLE"])], [_in(73, 2)])     # no ON/INSIDE/CLOSE support: no memo
    r = run(["[walk] <ball> (73)", "[grab] <ball> (73)", "[grab] <ball> (73)"], scene=scene)
    assert r.skipped and r.skipped[0][2].startswith("<ball> (73) already grabbed")
    assert (CHAR, "HOLDS_LH", 73) not in edges(r)


def test_9_1_eat_from_a_plate_with_food_on_it():
    plan = [s("walk", "kitchentable"), s("grab", "poundcake"), s("walk", "coffeetable"),
            s("putback", "poundcake", "plate"), s("eat", "plate")]
    assert run(plan).executable


def test_9_1_watch_target_without_room_fails_cleanly():
    graph = small_graph()
    graph["nodes"].append(_node(74, "poster", ["LOOKABLE"]))
    r = run(["[watch] <poster> (74)"], scene=sim.Scene.from_graph(graph, validate=False))
    assert r.error_type == "affordance" and r.message.startswith("char room <livingroom> (2) is not node room None")


def test_9_2_aliases_run_and_lookat_medium():
    assert edges(run([s("run", "kitchen")])) == edges(run([s("walk", "kitchen")]))
    assert run([s("turnto", "tv"), s("lookat_medium", "tv")]).executable


def test_mldt_walk_to_room_and_to_a_held_object():
    r = run([s("walk", "kitchen"), s("grab", "plate"), s("walk", "plate")], "mldt")
    assert r.executable and (CHAR, "INSIDE", 2) in edges(r) and (CHAR, "HOLDS_RH", 20) in edges(r)


def test_mldt_put_never_on_or_in_itself():
    r = run([s("grab", "plate"), s("putback", "plate", "plate")], "mldt")
    assert r.error_type == "affordance" and r.message.startswith("<plate> (20) cannot be put on itself")
