"""Per-action preconditions and effects of the executor in `sim.py`: the world state and both rule sets.

`State` is the mutable world of one execution. It starts as a copy-on-write view of a `sim.Scene`'s
indexes (nothing is copied until a step changes it) and is changed only by a successful step: every
action function checks all its preconditions first and touches the state only after the last check
passed, so a failed step leaves the state exactly as it was.

An action function is `fn(state, ids, mldt) -> Fail | None`, where `ids` are the resolved node ids of
the step's arguments and `mldt` selects the `mldt` rule set (else `vh`). Checks run in VirtualHome's
order and the first failing one wins. A `Fail` carries the EAI class of the failed check (`M` missing
step, `A` affordance, `S` already satisfied = additional step, `U` unknown), VirtualHome's message
without the ` when executing "..."` suffix, and for `M` the precondition that was missing (a
conjunction of atoms, see `atom_holds`), from which `sim.execute` decides missing step versus wrong
order.

Rule sets (the reference is shared/reference/virtualhome-semantics.md, cited as "ref 2.4" and so on;
the named options and their evidence are in docs/protocol-fidelity.md):

* `vh`: the EAI fork's evolving-graph rules (ref 2, 9) over the whole VirtualHome vocabulary, with
  VirtualHome's final graphs by default (a carried object stays INSIDE the room left, standup keeps the
  seat edge, putobjback restores the remembered relation, self CLOSE edges, objects may go on or in
  held objects) and the bugs of ref 8 fixed that do not change real programs' graphs: the current
  character node is read (sitting blocks walking, standup works); find on a far target walks;
  "already grabbed" also tests the hands; putobjback fails honestly; putoff does not crash; watch
  inside a closed thing fails; lookat_short/long fail as unsupported; steps that VirtualHome lets
  succeed with a message (plugout while on) succeed silently. VH_FIXES (CARRY_TO_NEW_ROOM,
  STANDUP_LEAVES_SEAT, PLACEMENT_CHECKS) are the graph-changing fixes, on request.
* `mldt` (what the paper's Unity runs imply, ref 2.12), only walk/find/open/close/grab/putin/putback/
  switchon, `find` = walk, with VH_FIXES:
  - walk/find: the target must not be inside a closed container (Unity's check_env_bug);
  - grab needs no closeness: Unity walks to the object itself, so grab applies walk(object)'s effects
    and then VirtualHome's grab effects; it still needs GRABBABLE, not held, not inside a closed
    container, and a free hand;
  - putin needs a CAN_OPEN target that is OPEN; putback needs a SURFACES target or a sink; neither
    puts an object in or on itself or on a held object;
  - open/close/putin/putback/switchon need closeness as in VirtualHome; opening a switched-on
    appliance fails (`is still on`), as in VirtualHome.
  - UNITY (not yet a default, see docs/protocol-fidelity.md) relaxes five of these as the paper's
    successful plans require: grabs from a container the agent opened once; lookup by id alone;
    opening a switched-on appliance; a repeated open/close/switch-on is a no-op; open/close/switchon
    from anywhere in the appliance's room.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

ROOMS_CATEGORY = "Rooms"
RELATIONS = ("ON", "INSIDE", "BETWEEN", "CLOSE", "FACING", "HOLDS_RH", "HOLDS_LH", "SITTING")
PROPERTIES = frozenset((
    "SURFACES GRABBABLE SITTABLE LIEABLE HANGABLE DRINKABLE EATABLE RECIPIENT CUTTABLE POURABLE CAN_OPEN "
    "HAS_SWITCH READABLE LOOKABLE CONTAINERS CLOTHES PERSON BODY_PART COVER_OBJECT HAS_PLUG HAS_PAPER "
    "MOVABLE CREAM").split())
STATES = frozenset("CLOSED OPEN ON OFF SITTING DIRTY CLEAN LYING PLUGGED_IN PLUGGED_OUT".split())

# Arity of every action VirtualHome parses (ref 3.1); the executable set is ACTIONS minus UNSUPPORTED.
ARITY = {name: 1 for name in (
    "walk run find grab open close putobjback switchon switchoff sit drink lookat lookat_short "
    "lookat_medium lookat_long turnto pointat wipe puton putoff greet drop release read touch lie type "
    "watch push pull move wash rinse scrub squeeze plugin plugout cut eat").split()}
ARITY.update(putback=2, putin=2, pour=2, standup=0, sleep=0, wakeup=0)
UNSUPPORTED = frozenset(("lookat_short", "lookat_long"))
MLDT_ACTIONS = frozenset(("walk", "find", "open", "close", "grab", "putin", "putback", "switchon"))

SIT_CAPACITY = {"chair": 1, "couch": 4, "bed": 4, "sofa": 4, "loveseat": 2, "toilet": 1,
                "pianobench": 2, "bench": 2}
LIE_CAPACITY = {"couch": 2, "bathtub": 2, "bed": 3, "loveseat": 2, "sofa": 2, "bench": 1}
SQUEEZABLE = frozenset(("cleaning_solution", "tooth_paste", "shampoo", "food_peanut_butter", "dish_soap",
                        "soap", "towel", "rag", "paper", "sponge", "food_lemon", "check"))
_EMPTY: dict = {}
_HANDS = ("HOLDS_RH", "HOLDS_LH")

# Named options (docs/protocol-fidelity.md). The first three are fixes of VirtualHome bugs that change
# final graphs; `vh` runs VirtualHome's own graphs unless they are asked for, `mldt` always has them.
# UNITY is the set of relaxations the paper's successful Unity plans imply (mldt only by default).
CARRY_TO_NEW_ROOM = "carry_to_new_room"        # a carried object moves INSIDE the room walked to
STANDUP_LEAVES_SEAT = "standup_leaves_seat"    # standup removes the character's ON edge to the seat
PLACEMENT_CHECKS = "placement_checks"          # no put on/in a held object, no ON/INSIDE cycle
UNITY = "unity"
VH_FIXES = (CARRY_TO_NEW_ROOM, STANDUP_LEAVES_SEAT, PLACEMENT_CHECKS)
OPTIONS = VH_FIXES + (UNITY,)
DEFAULT_OPTIONS = {"mldt": frozenset(OPTIONS), "vh": frozenset()}
# What a run manifest without `rule_options` was scored with (the defaults before UNITY was on).
LEGACY_OPTIONS = {"mldt": frozenset(VH_FIXES), "vh": frozenset()}


class Fail(NamedTuple):
    """A failed check: EAI class (M, A, S, U), message, missing precondition (atoms, for M)."""
    kind: str
    text: str
    pre: tuple = ()


class State:
    """The world during one execution: copy-on-write over the scene's edge indexes and node states."""

    __slots__ = ("scene", "char", "_out", "_inn", "_owned", "_states", "_states_owned", "memo", "options",
                 "opened")

    def __init__(self, scene, options: frozenset = frozenset()):
        self.scene = scene
        self.char = scene.character_id
        self._out = dict(scene._out)      # relation -> {node: {target: None}}; inner dicts shared
        self._inn = dict(scene._inn)      # relation -> {node: {source: None}}
        self._owned: set = set()          # (relation, node, direction) whose inner dict is ours
        self._states = scene._states      # node -> frozenset of states
        self._states_owned = False
        self.memo: dict[int, tuple[int, str]] = {}   # grab memo: obj -> (support, relation)
        self.options = frozenset(options)
        self.opened: frozenset = frozenset()          # containers the agent has opened (UNITY grabs)

    # ---- reading -------------------------------------------------------------------------------
    def targets(self, node: int, rel: str):
        return self._out[rel].get(node, _EMPTY)

    def sources(self, node: int, rel: str):
        return self._inn[rel].get(node, _EMPTY)

    def has_edge(self, src: int, rel: str, dst: int) -> bool:
        return dst in self._out[rel].get(src, _EMPTY)

    def states(self, node: int) -> frozenset:
        return self._states[node]

    def props(self, node: int) -> frozenset:
        return self.scene._props[node]

    def cls(self, node: int) -> str:
        return self.scene._class[node]

    def is_room(self, node: int) -> bool:
        return node in self.scene._rooms

    def label(self, node: int) -> str:
        return f"<{self.scene._class[node]}> ({node})"

    def room_of(self, node: int) -> int | None:
        """Ref 1.3: the node if a room; with several INSIDE parents the first room; else up the chain."""
        rooms = self.scene._rooms
        seen = set()
        while node not in rooms:
            parents = self._out["INSIDE"].get(node)
            if not parents:
                return None
            if len(parents) > 1:
                return next((p for p in parents if p in rooms), None)
            seen.add(node)
            node = next(iter(parents))
            if node in seen:
                return None
        return node

    def is_close(self, node: int) -> bool:
        """Ref 1.3 loose rule: CLOSE char->n, or CLOSE char->x with CLOSE x->n or ON n->x."""
        near = self._out["CLOSE"].get(self.char, _EMPTY)
        if node in near:
            return True
        for other in (self._inn["CLOSE"].get(node, _EMPTY), self._out["ON"].get(node, _EMPTY)):
            if len(other) < len(near):
                if any(x in near for x in other):
                    return True
            elif any(x in other for x in near):
                return True
        return False

    def is_facing(self, node: int) -> bool:
        facing = self._out["FACING"].get(self.char, _EMPTY)
        return node in facing or any(node in self._out["FACING"].get(x, _EMPTY) for x in facing)

    def held(self) -> list[int]:
        return [h for hand in _HANDS for h in self._out[hand].get(self.char, _EMPTY)]

    def holding(self, node: int) -> bool:
        return any(node in self._out[hand].get(self.char, _EMPTY) for hand in _HANDS)

    def free_hand(self) -> str | None:
        for hand in _HANDS:
            if not self._out[hand].get(self.char):
                return hand
        return None

    def inside_closed(self, node: int, opened=()) -> bool:
        """Ref 1.3: a *direct* INSIDE parent that is not a room and is CLOSED (and not in `opened`)."""
        return any(p not in self.scene._rooms and "CLOSED" in self._states[p] and p not in opened
                   for p in self._out["INSIDE"].get(node, _EMPTY))

    def near(self, node: int) -> bool:
        """Close enough to operate `node`: `is_close`, or under UNITY anywhere in the node's room (the
        paper's plans operate an appliance after walking to another object in its room)."""
        return self.is_close(node) or (UNITY in self.options and self.room_of(node) is not None
                                       and self.room_of(node) == self.room_of(self.char))


    # ---- writing (copy on write) -------------------------------------------------------------
    def _inner(self, table: dict, rel: str, node: int, direction: str) -> dict:
        key = (rel, node, direction)
        if key not in self._owned:
            if (rel, None, direction) not in self._owned:
                table[rel] = dict(table[rel])
                self._owned.add((rel, None, direction))
            table[rel][node] = dict(table[rel].get(node, _EMPTY))
            self._owned.add(key)
        return table[rel][node]

    def add_edge(self, src: int, rel: str, dst: int) -> None:
        if dst in self._out[rel].get(src, _EMPTY):
            return
        self._inner(self._out, rel, src, "o")[dst] = None
        self._inner(self._inn, rel, dst, "i")[src] = None

    def remove_edge(self, src: int, rel: str, dst: int) -> None:
        if dst not in self._out[rel].get(src, _EMPTY):
            return
        del self._inner(self._out, rel, src, "o")[dst]
        del self._inner(self._inn, rel, dst, "i")[src]

    def add_close(self, a: int, b: int) -> None:
        if a != b:
            self.add_edge(a, "CLOSE", b)
            self.add_edge(b, "CLOSE", a)

    def clear_edges(self, node: int, rels) -> None:
        """Delete every edge of these relations touching `node`, in both directions."""
        for rel in rels:
            for dst in list(self._out[rel].get(node, _EMPTY)):
                self.remove_edge(node, rel, dst)
            for src in list(self._inn[rel].get(node, _EMPTY)):
                self.remove_edge(src, rel, node)

    def set_states(self, node: int, drop=(), add=()) -> None:
        if not self._states_owned:
            self._states = dict(self._states)
            self._states_owned = True
        self._states[node] = (self._states[node] - frozenset(drop)) | frozenset(add)

    def edges(self) -> list[tuple[int, str, int]]:
        """Every edge: the scene's surviving edges in scene order, then the new ones (by relation,
        then source and target in the order they were first indexed)."""
        if not self._owned:
            return list(self.scene._edges)
        out, known = self._out, self.scene._edge_set
        kept = [e for e in self.scene._edges if e[2] in out[e[1]].get(e[0], _EMPTY)]
        new = [(src, rel, dst) for rel in RELATIONS for src, dsts in out[rel].items() for dst in dsts
               if (src, rel, dst) not in known]
        return kept + new


# ---- atoms of recorded preconditions (EAI's temporal-order check) ----------------------------------

def atom_holds(st: State, atom: tuple) -> bool:
    """Evaluate one recorded precondition atom on a state (edge atoms are direct edges, as in EAI)."""
    kind, char = atom[0], st.char
    if kind == "CLOSE":
        return st.has_edge(char, "CLOSE", atom[1])
    if kind == "FACING":
        return st.has_edge(char, "FACING", atom[1])
    if kind == "HOLDS":
        return st.holding(atom[1])
    if kind == "HOLDS_ANY":
        return bool(st.held())
    if kind == "HANDS_EMPTY":
        return not st.held()
    if kind == "STANDING":
        return not (st.states(char) & {"SITTING", "LYING"})
    if kind == "LYING":
        return "LYING" in st.states(char)
    if kind == "ON_CHAR":
        return st.has_edge(atom[1], "ON", char)
    if kind == "OPEN":
        return "OPEN" in st.states(atom[1])
    raise ValueError(f"unknown precondition atom {atom!r}")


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
        for part in st.scene._body_parts:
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
        now, original = st.targets(obj, rel), st.scene._out[rel].get(obj, _EMPTY)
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
    for hand in _HANDS:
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
    for hand in _HANDS:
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
    for hand in _HANDS:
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
    st.add_edge(src, "INSIDE", dst)
    if st.cls(src) == "water":
        for hand in _HANDS:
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
