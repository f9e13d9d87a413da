"""The per-action preconditions and effects of the executor in `sim.py`, under both rule sets.

An action function is `fn(state, ids, mldt) -> Fail | None`, where `ids` are the resolved node ids of
the step's arguments and `mldt` selects the `mldt` rule set (else `vh`). Checks run in VirtualHome's
order and the first failing one wins. A `Fail` carries the EAI class of the failed check (`M` missing
step, `A` affordance, `S` already satisfied = additional step, `U` unknown), VirtualHome's message
without the ` when executing "..."` suffix, and for `M` the precondition that was missing (a conjunction
of atoms, see `rules.atom_holds`), from which `sim.execute` decides missing step versus wrong order.

The rule sets, their named options and the reference they cite ("ref 2.4" and so on) are described
in `rules.py`, which also holds the world state (`State`) these functions read and change.
"""
from __future__ import annotations

from typing import Callable

from rules import CARRY_TO_NEW_ROOM, EMPTY, HANDS, PLACEMENT_CHECKS, STANDUP_LEAVES_SEAT, UNITY, Fail, State

SIT_CAPACITY = {"chair": 1, "couch": 4, "bed": 4, "sofa": 4, "loveseat": 2, "toilet": 1,
                "pianobench": 2, "bench": 2}
LIE_CAPACITY = {"couch": 2, "bathtub": 2, "bed": 3, "loveseat": 2, "sofa": 2, "bench": 1}
SQUEEZABLE = frozenset(("cleaning_solution", "tooth_paste", "shampoo", "food_peanut_butter", "dish_soap",
                        "soap", "towel", "rag", "paper", "sponge", "food_lemon", "check"))


# ---- shared checks ----------------------------------------------------------------------------------

def _not_close(st: State, x: int) -> Fail:
    return Fail("M", f"{st.label(st.char)} is not close to {st.label(x)}", (("CLOSE", x),))


def _no_free_hand(st: State) -> Fail:
    return Fail("M", f"{st.label(st.char)} does not have a free hand", (("HANDS_EMPTY",),))


def _not_holding(st: State, x: int) -> Fail:
    return Fail("M", f"{st.label(st.char)} is not holding {st.label(x)}", (("HOLDS", x),))


def _inside_closed(st: State, x: int) -> Fail:
    return Fail("M", f"{st.label(x)} is inside other closed thing", (("OPEN", x),))


def _sitting(st: State) -> Fail | None:
    if st.states(st.char) & {"SITTING", "LYING"}:
        return Fail("M", f"{st.label(st.char)} is sitting", (("STANDING",),))
    return None


# ---- walk, find, grab -------------------------------------------------------------------------------

def _walk_effects(st: State, target: int, room: int) -> None:
    """Ref 2.1 effects. A carried object goes INSIDE the character's room before the walk, as in
    VirtualHome (its WalkExecutor reads the room before the change), or with CARRY_TO_NEW_ROOM INSIDE
    the room walked to."""
    char = st.char
    carried_to = room if CARRY_TO_NEW_ROOM in st.options else st.room_of(char)
    st.clear_edges(char, ("INSIDE", "CLOSE", "FACING"))
    st.add_edge(char, "INSIDE", room)
    if not st.is_room(target):
        st.add_close(char, target)
        for parent in list(st.targets(target, "INSIDE")):
            if not st.is_room(parent):
                st.add_close(char, parent)
        for part in st.scene.body_parts:
            st.add_close(char, part)
    for obj in st.held():
        st.clear_edges(obj, ("INSIDE", "CLOSE", "FACING"))
        st.add_close(char, obj)
        if carried_to is not None:
            st.add_edge(obj, "INSIDE", carried_to)
    if "CAN_OPEN" in st.props(target):
        for inner in list(st.sources(target, "INSIDE")):
            st.add_close(char, inner)
    for support in list(st.targets(target, "ON")):
        st.add_close(char, support)


def walk(st: State, ids, mldt: bool) -> Fail | None:
    (target,) = ids
    if not mldt:
        fail = _sitting(st)
        if fail:
            return fail
    room = st.room_of(target)
    if room is None:
        return Fail("M", f"{st.label(target)} is not in any room")
    if mldt and st.inside_closed(target):
        return _inside_closed(st, target)
    _walk_effects(st, target, room)
    if target == st.char and not mldt:
        st.add_edge(target, "CLOSE", target)       # VirtualHome's walk to the character itself
    return None


def find(st: State, ids, mldt: bool) -> Fail | None:
    (target,) = ids
    if mldt:
        return walk(st, ids, mldt)
    if (st.has_edge(target, "ON", st.char) or "BODY_PART" in st.props(target) or st.is_close(target)):
        if not st.is_close(target):
            return _not_close(st, target)
        for dst in list(st.targets(st.char, "FACING")):
            st.remove_edge(st.char, "FACING", dst)
        st.add_close(st.char, target)
        return None
    return walk(st, ids, mldt)


def grab(st: State, ids, mldt: bool) -> Fail | None:
    (obj,) = ids
    if "GRABBABLE" not in st.props(obj) and st.cls(obj) not in ("water", "child"):
        return Fail("A", f"{st.label(obj)} is not grabbable")
    if st.holding(obj) or (not mldt and obj in st.memo):
        return Fail("S", f"{st.label(obj)} already grabbed")
    if not mldt and not st.is_close(obj):
        return _not_close(st, obj)
    if st.inside_closed(obj, st.opened if UNITY in st.options else ()):
        return _inside_closed(st, obj)
    hand = st.free_hand()
    if hand is None:
        return _no_free_hand(st)
    if mldt:
        room = st.room_of(obj)
        if room is None:
            return Fail("M", f"{st.label(obj)} is not in any room")
        _walk_effects(st, obj, room)
    char = st.char
    support = remembered_support(st, obj, mldt)
    st.clear_edges(obj, ("ON", "INSIDE", "CLOSE", "HOLDS_LH", "HOLDS_RH"))
    st.add_close(char, obj)
    st.add_edge(char, hand, obj)
    room = st.room_of(char)
    if room is not None:
        st.add_edge(obj, "INSIDE", room)
    if support is not None:
        if support[0] == char and not mldt:
            st.add_edge(char, "CLOSE", char)        # VirtualHome's AddEdges does add this self edge
        st.add_close(char, support[0])
        st.memo = {**st.memo, obj: support}
    return None


def remembered_support(st: State, obj: int, mldt: bool = False) -> tuple[int, str] | None:
    """What grab remembers for putobjback, VirtualHome's `_find_first_node_from`: the first non-room
    target of an ON, then INSIDE, then CLOSE edge of `obj`, "first" in the iteration order of the
    Python set that VirtualHome's EnvironmentState.get_nodes_from builds: the targets of the edges
    added during the episode, then `.update()` with the scene graph's targets (a dict keys view, in
    edge order), less the removed ones. A set of ints iterates in an order fixed by its ids and this
    construction, so the choice is deterministic and, on EAI's 518 programs, VirtualHome's. `mldt`
    keeps the kit's earlier rule (the first in edge order), so that its shipped rows replay unchanged."""
    for rel in ("ON", "INSIDE", "CLOSE"):
        now, original = st.targets(obj, rel), st.scene.out_edges[rel].get(obj, EMPTY)
        if mldt:
            found = next((x for x in now if not st.is_room(x)), None)
            if found is not None:
                return found, rel
            continue
        ids = {x for x in now if x not in original}
        ids.update(original.keys())
        ids.difference_update([x for x in original if x not in now])
        for x in ids:
            if not st.is_room(x):
                return x, rel
    return None


# ---- open, close, switches, plugs -------------------------------------------------------------------

def _openable(st: State, x: int) -> Fail | None:
    if "CAN_OPEN" not in st.props(x) and st.cls(x) not in ("desk", "window"):
        return Fail("A", f"{st.label(x)} can not be opened")
    if not st.near(x):
        return _not_close(st, x)
    return None


def open_(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    fail = _openable(st, x)
    if fail:
        return fail
    if st.free_hand() is None:
        return _no_free_hand(st)
    unity = UNITY in st.options
    if "CLOSED" not in st.states(x):
        if unity and "OPEN" in st.states(x):
            return None                             # opening what is open: a no-op under UNITY
        return Fail("S", f"{st.label(x)} is not closed")
    if "ON" in st.states(x) and not unity:
        return Fail("S", f"{st.label(x)} is still on")
    st.set_states(x, ("CLOSED",), ("OPEN",))
    st.opened = st.opened | {x}
    return None


def close(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    fail = _openable(st, x)
    if fail:
        return fail
    if "OPEN" not in st.states(x):
        if UNITY in st.options and "CLOSED" in st.states(x):
            return None
        return Fail("S", f"{st.label(x)} is not open")
    st.set_states(x, ("OPEN",), ("CLOSED",))
    return None


def switchon(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    if "HAS_SWITCH" not in st.props(x):
        return Fail("A", f"{st.label(x)} does not have a switch")
    if not st.near(x):
        return _not_close(st, x)
    if "OFF" not in st.states(x):
        if UNITY in st.options and "ON" in st.states(x):
            return None
        return Fail("S", f"{st.label(x)} is not off")
    if "PLUGGED_OUT" in st.states(x):
        return Fail("S", f"{st.label(x)} is unplugged")
    st.set_states(x, ("OFF",), ("ON",))
    return None


def switchoff(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    if "HAS_SWITCH" not in st.props(x):
        return Fail("A", f"{st.label(x)} does not have a switch")
    if not st.is_close(x):
        return _not_close(st, x)
    if "ON" not in st.states(x):
        return Fail("S", f"{st.label(x)} is not on")
    st.set_states(x, ("ON",), ("OFF",))
    return None


def _plug(st: State, x: int, need: str, other: str) -> Fail | None:
    if "HAS_PLUG" not in st.props(x):
        return Fail("A", f"{st.label(x)} does not have a plug")
    if not st.is_close(x):
        return _not_close(st, x)
    if st.free_hand() is None:
        return _no_free_hand(st)
    if need not in st.states(x):
        return Fail("S", f"{st.label(x)} is not {need.lower()}")
    st.set_states(x, (need,), (other,))
    return None


def plugin(st: State, ids, mldt: bool) -> Fail | None:
    return _plug(st, ids[0], "PLUGGED_OUT", "PLUGGED_IN")


def plugout(st: State, ids, mldt: bool) -> Fail | None:
    return _plug(st, ids[0], "PLUGGED_IN", "PLUGGED_OUT")


# ---- putting things down ----------------------------------------------------------------------------

def _put(st: State, obj: int, dest: int, rel: str) -> None:
    for hand in HANDS:
        st.remove_edge(st.char, hand, obj)
    st.add_close(st.char, dest)
    st.add_close(obj, dest)
    if obj == dest:                     # only vh without PLACEMENT_CHECKS: VirtualHome adds the self edge
        st.add_edge(obj, "CLOSE", obj)
    st.add_edge(obj, rel, dest)
    if obj in st.memo:
        st.memo = {k: v for k, v in st.memo.items() if k != obj}


def _misplaced(st: State, obj: int, dest: int) -> Fail | None:
    """PLACEMENT_CHECKS: the target must not be held (so not the object itself). That also rules out
    every ON/INSIDE cycle: grab removes whatever rests on or in the object it takes, so while the
    object is held nothing rests on it, and a cycle could only close through a held target."""
    if PLACEMENT_CHECKS in st.options and st.holding(dest):
        return Fail("A", f"{st.label(dest)} is held by {st.label(st.char)}")
    return None


def _rests_in(st: State, obj: int, container: int) -> bool:
    """Whether `obj` is `container` or rests on or in it through a chain of ON/INSIDE edges. Pour
    nests a held object in another held one, so `_misplaced` does not cover it."""
    todo, seen = [obj], set()
    while todo:
        x = todo.pop()
        if x == container:
            return True
        if x not in seen and not st.is_room(x):
            seen.add(x)
            todo.extend(t for rel in ("ON", "INSIDE") for t in st.targets(x, rel))
    return False


def putback(st: State, ids, mldt: bool) -> Fail | None:
    obj, dest = ids
    if not st.holding(obj):
        return _not_holding(st, obj)
    if not st.is_close(dest):
        return _not_close(st, dest)
    if mldt and "SURFACES" not in st.props(dest) and st.cls(dest) != "sink":
        return Fail("A", f"{st.label(dest)} is not a surface")
    if mldt and obj == dest:
        return Fail("A", f"{st.label(obj)} cannot be put on itself")
    fail = _misplaced(st, obj, dest)
    if fail:
        return fail
    _put(st, obj, dest, "ON")
    return None


def putin(st: State, ids, mldt: bool) -> Fail | None:
    obj, dest = ids
    if not st.holding(obj):
        return _not_holding(st, obj)
    if not st.is_close(dest):
        return _not_close(st, dest)
    openable = "CAN_OPEN" in st.props(dest)
    if (mldt and not openable) or (openable and "OPEN" not in st.states(dest)):
        return Fail("A", f"{st.label(dest)} is not open or is not openable")
    if mldt and obj == dest:
        return Fail("A", f"{st.label(obj)} cannot be put in itself")
    fail = _misplaced(st, obj, dest)
    if fail:
        return fail
    _put(st, obj, dest, "INSIDE")
    return None


def putobjback(st: State, ids, mldt: bool) -> Fail | None:
    (obj,) = ids
    if obj not in st.memo or not st.holding(obj):
        return Fail("M", f"{st.label(obj)} not grabbed", (("HOLDS", obj),))
    support, rel = st.memo[obj]
    # VirtualHome's PutBackExecutor puts it back with the remembered relation (ON, INSIDE or CLOSE),
    # after its _check_puttable (whose failure it turns into a silent success: here a failure).
    if not st.is_close(support):
        return _not_close(st, support)
    if rel == "INSIDE" and "CAN_OPEN" in st.props(support) and "OPEN" not in st.states(support):
        return Fail("A", f"{st.label(support)} is not open or is not openable")
    if support == st.char and not mldt:
        st.add_edge(st.char, "CLOSE", st.char)
    _put(st, obj, support, rel)
    return None


def drop(st: State, ids, mldt: bool) -> Fail | None:
    (obj,) = ids
    if not st.holding(obj):
        return _not_holding(st, obj)
    for hand in HANDS:
        st.remove_edge(st.char, hand, obj)
    room = st.room_of(st.char)
    if room is not None:
        st.add_edge(obj, "INSIDE", room)
    if obj in st.memo:
        st.memo = {k: v for k, v in st.memo.items() if k != obj}
    return None


# ---- sitting, lying, facing -------------------------------------------------------------------------

def sit(st: State, ids, mldt: bool) -> Fail | None:
    (seat,) = ids
    char = st.char
    if not st.is_close(seat):
        return _not_close(st, seat)
    if "SITTING" in st.states(char):
        return Fail("S", f"{st.label(char)} is sitting")
    if "SITTABLE" not in st.props(seat):
        return Fail("A", f"{st.label(seat)} is not sittable")
    if len(st.sources(seat, "ON")) >= SIT_CAPACITY.get(st.cls(seat), 1):
        return Fail("M", f"Too many things on {st.label(seat)}")
    st.add_edge(char, "ON", seat)
    for faced in list(st.targets(seat, "FACING")):
        st.add_edge(char, "FACING", faced)
    st.set_states(char, ("LYING",), ("SITTING",))
    return None


def lie(st: State, ids, mldt: bool) -> Fail | None:
    (bed,) = ids
    char = st.char
    if not st.is_close(bed):
        return _not_close(st, bed)
    if "LYING" in st.states(char):
        return Fail("S", f"{st.label(char)} is lying")
    if "LIEABLE" not in st.props(bed):
        return Fail("A", f"{st.label(bed)} is not lieable")
    if len(st.sources(bed, "ON")) >= LIE_CAPACITY.get(st.cls(bed), 1):
        return Fail("M", f"Too many things on {st.label(bed)}")
    st.add_edge(char, "ON", bed)
    st.set_states(char, ("SITTING",), ("LYING",))
    return None


def standup(st: State, ids, mldt: bool) -> Fail | None:
    char = st.char
    if not st.states(char) & {"SITTING", "LYING"}:
        return Fail("S", f"{st.label(char)} is not sitting")
    if STANDUP_LEAVES_SEAT in st.options:         # VirtualHome keeps the character ON the seat
        for seat in list(st.targets(char, "ON")):
            st.remove_edge(char, "ON", seat)
    st.set_states(char, ("SITTING", "LYING"))
    return None


def turnto(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    for dst in list(st.targets(st.char, "FACING")):
        st.remove_edge(st.char, "FACING", dst)
    st.add_edge(st.char, "FACING", x)
    return None


def lookat(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    if not st.is_facing(x):
        return Fail("M", f"{st.label(st.char)} does not face {st.label(x)}", (("FACING", x),))
    return None


def watch(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    char = st.char
    if "LOOKABLE" not in st.props(x):
        return Fail("A", f"{st.label(x)} not lookable")
    r_char, r_x = st.room_of(char), st.room_of(x)
    if r_x is None or r_char != r_x:
        where = st.label(r_x) if r_x is not None else "None"
        here = st.label(r_char) if r_char is not None else "None"
        return Fail("A", f"char room {here} is not node room {where}")
    if not st.is_facing(x):
        return Fail("M", f"{st.label(char)} does not face {st.label(x)}", (("FACING", x),))
    if (st.cls(x) != "computer" and st.states(char) & {"SITTING", "LYING"}
            and not st.has_edge(char, "FACING", x)):
        return Fail("M", f"{st.label(char)} is not facing {st.label(x)} while sitting", (("FACING", x),))
    if st.inside_closed(x):
        return _inside_closed(st, x)
    return None


# ---- actions that only test (ref 9.1), and the few with small effects -------------------------------

def wipe(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    if not st.is_close(x):
        return _not_close(st, x)
    if not st.held():
        return Fail("M", f"{st.label(st.char)} does not hold anything in hands", (("HOLDS_ANY",),))
    st.set_states(x, ("DIRTY",), ("CLEAN",))
    return None


def wash(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    if not st.is_close(x):
        return _not_close(st, x)
    st.set_states(x, ("DIRTY",), ("CLEAN",))
    return None


def puton(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    if not st.holding(x):
        return _not_holding(st, x)
    if "CLOTHES" not in st.props(x):
        return Fail("A", f"{st.label(x)} is not clothes")
    st.add_edge(x, "ON", st.char)
    for hand in HANDS:
        st.remove_edge(st.char, hand, x)
    return None


def putoff(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    if not st.has_edge(x, "ON", st.char):
        return Fail("M", f"{st.label(x)} is not on {st.label(st.char)}", (("ON_CHAR", x),))
    if "CLOTHES" not in st.props(x):
        return Fail("A", f"{st.label(x)} is not clothes")
    st.remove_edge(x, "ON", st.char)
    return None


def greet(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    if "PERSON" not in st.props(x):
        return Fail("A", f"{st.label(x)} is not person")
    return None


def read(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    if "READABLE" not in st.props(x):
        return Fail("A", f"{st.label(x)} is not readable")
    if not st.holding(x):
        return _not_holding(st, x)
    return None


def touch(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    if not st.is_close(x):
        return _not_close(st, x)
    if st.inside_closed(x):
        return _inside_closed(st, x)
    return None


def drink(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    if not st.props(x) & {"DRINKABLE", "RECIPIENT"}:
        return Fail("A", f"{st.label(x)} is not drinkable or not recipient")
    if not st.holding(x):
        return _not_holding(st, x)
    return None


def pour(st: State, ids, mldt: bool) -> Fail | None:
    src, dst = ids
    if not st.props(src) & {"POURABLE", "DRINKABLE"}:
        return Fail("A", f"{st.label(src)} is not pourable or drinkable")
    if "RECIPIENT" not in st.props(dst) and st.cls(dst) not in ("hands_both", "sponge", "face"):
        return Fail("A", f"{st.label(dst)} is not recipient")
    if not st.holding(src):
        return _not_holding(st, src)
    if not st.is_close(dst):
        return _not_close(st, dst)
    if PLACEMENT_CHECKS in st.options and _rests_in(st, dst, src):
        return Fail("A", f"{st.label(dst)} is {st.label(src)} or inside it: pouring would nest it in itself")
    st.add_edge(src, "INSIDE", dst)
    if st.cls(src) == "water":
        for hand in HANDS:
            st.remove_edge(st.char, hand, src)
    return None


def type_(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    if not st.is_close(x):
        return _not_close(st, x)
    if st.cls(x) != "keyboard" and "HAS_SWITCH" not in st.props(x):
        return Fail("A", f"{st.label(x)} does not have switch")
    return None


def _push_like(action: str):
    def push(st: State, ids, mldt: bool) -> Fail | None:
        (x,) = ids
        if ("MOVABLE" not in st.props(x) and action != "push" and st.cls(x) != "button"
                and st.cls(x) not in ("chair", "curtain")):
            return Fail("A", f"{st.label(x)} is not movable")
        if not st.is_close(x):
            return _not_close(st, x)
        if st.inside_closed(x):
            return _inside_closed(st, x)
        if st.free_hand() is None:
            return _no_free_hand(st)
        return None
    return push


def squeeze(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    if st.free_hand() is None:
        return _no_free_hand(st)
    if not st.is_close(x):
        return _not_close(st, x)
    if "CLOTHES" not in st.props(x) and st.cls(x) not in SQUEEZABLE:
        return Fail("A", f"{st.label(x)} is not clothes")
    return None


def cut(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    if st.free_hand() is None:
        return _no_free_hand(st)
    if not st.is_close(x):
        return _not_close(st, x)
    if "EATABLE" not in st.props(x):
        return Fail("A", f"{st.label(x)} is not eatable")
    if "CUTTABLE" not in st.props(x):
        return Fail("A", f"{st.label(x)} is not cuttable")
    if not any("knife" in st.cls(h) for h in st.held()):
        return Fail("M", f"{st.label(st.char)} is not holding a knife")
    return None


def eat(st: State, ids, mldt: bool) -> Fail | None:
    (x,) = ids
    if not st.is_close(x):
        return _not_close(st, x)
    if "EATABLE" in st.props(x):
        return None
    on_x = st.sources(x, "ON")
    if not on_x:
        return Fail("A", f"{st.label(x)} is not eatable")
    if not any("EATABLE" in st.props(y) for y in on_x):
        return Fail("A", f"none of object on {st.label(x)} is eatable")
    return None


def sleep(st: State, ids, mldt: bool) -> Fail | None:
    if not st.states(st.char) & {"SITTING", "LYING"}:
        return Fail("M", f"{st.label(st.char)} is not lying or sitting", (("LYING",),))
    return None


ACTIONS: dict[str, Callable] = {
    "walk": walk, "run": walk, "find": find, "grab": grab, "open": open_, "close": close,
    "switchon": switchon, "switchoff": switchoff, "putback": putback, "putin": putin,
    "putobjback": putobjback, "drop": drop, "release": drop, "sit": sit, "lie": lie, "standup": standup,
    "turnto": turnto, "lookat": lookat, "lookat_medium": lookat, "pointat": lookat, "watch": watch,
    "wipe": wipe, "wash": wash, "rinse": wash, "scrub": wash, "puton": puton, "putoff": putoff,
    "greet": greet, "read": read, "touch": touch, "drink": drink, "pour": pour, "type": type_,
    "push": _push_like("push"), "pull": _push_like("pull"), "move": _push_like("move"),
    "squeeze": squeeze, "plugin": plugin, "plugout": plugout, "cut": cut, "eat": eat,
    "sleep": sleep, "wakeup": sleep,
}
