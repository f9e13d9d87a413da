"""The world state of the executor in `sim.py`, and its two rule sets: vocabulary, named options, defaults.

`State` is the mutable world of one execution. It starts as a copy-on-write view of a `sim.Scene`'s
indexes (nothing is copied until a step changes it) and is changed only by a successful step: every
action function checks all its preconditions first and touches the state only after the last check
passed, so a failed step leaves the state exactly as it was. The action functions are in `actions.py`.
`failure_detail` words a failed check's context (the closed container, the hands' contents, the
agent's place) from its missing precondition atoms: a record's `detail`, beside VirtualHome's message.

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

from typing import NamedTuple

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

EMPTY: dict = {}                       # what an edge lookup with no edges gives (shared: never written)
HANDS = ("HOLDS_RH", "HOLDS_LH")       # the two hand relations, right first (VirtualHome's order)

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
        self._out = dict(scene.out_edges)     # relation -> {node: {target: None}}; inner dicts shared
        self._inn = dict(scene.in_edges)      # relation -> {node: {source: None}}
        self._owned: set = set()              # (relation, node, direction) whose inner dict is ours
        self._states = scene.node_states      # node -> frozenset of states
        self._states_owned = False
        self.memo: dict[int, tuple[int, str]] = {}   # grab memo: obj -> (support, relation)
        self.options = frozenset(options)
        self.opened: frozenset = frozenset()          # containers the agent has opened (UNITY grabs)

    # ---- reading -------------------------------------------------------------------------------
    def targets(self, node: int, rel: str):
        return self._out[rel].get(node, EMPTY)

    def sources(self, node: int, rel: str):
        return self._inn[rel].get(node, EMPTY)

    def has_edge(self, src: int, rel: str, dst: int) -> bool:
        return dst in self._out[rel].get(src, EMPTY)

    def states(self, node: int) -> frozenset:
        return self._states[node]

    def props(self, node: int) -> frozenset:
        return self.scene.node_props[node]

    def cls(self, node: int) -> str:
        return self.scene.node_class[node]

    def is_room(self, node: int) -> bool:
        return node in self.scene.room_set

    def label(self, node: int) -> str:
        return f"<{self.scene.node_class[node]}> ({node})"

    def room_of(self, node: int) -> int | None:
        """Ref 1.3: the node if a room; with several INSIDE parents the first room; else up the chain."""
        rooms = self.scene.room_set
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

    def location_of(self, node: int) -> int:
        """MLDT's one INSIDE parent: the first non-room INSIDE parent (a container), else the room."""
        for parent in self._out["INSIDE"].get(node, EMPTY):
            if parent not in self.scene.room_set:
                return parent
        room = self.room_of(node)
        if room is None:
            raise KeyError(f"node {node} has no INSIDE path to a room")
        return room

    def is_close(self, node: int) -> bool:
        """Ref 1.3 loose rule: CLOSE char->n, or CLOSE char->x with CLOSE x->n or ON n->x."""
        near = self._out["CLOSE"].get(self.char, EMPTY)
        if node in near:
            return True
        for other in (self._inn["CLOSE"].get(node, EMPTY), self._out["ON"].get(node, EMPTY)):
            if len(other) < len(near):
                if any(x in near for x in other):
                    return True
            elif any(x in other for x in near):
                return True
        return False

    def is_facing(self, node: int) -> bool:
        facing = self._out["FACING"].get(self.char, EMPTY)
        return node in facing or any(node in self._out["FACING"].get(x, EMPTY) for x in facing)

    def held(self) -> list[int]:
        return [h for hand in HANDS for h in self._out[hand].get(self.char, EMPTY)]

    def holding(self, node: int) -> bool:
        return any(node in self._out[hand].get(self.char, EMPTY) for hand in HANDS)

    def free_hand(self) -> str | None:
        for hand in HANDS:
            if not self._out[hand].get(self.char):
                return hand
        return None

    def inside_closed(self, node: int, opened=()) -> bool:
        """Ref 1.3: a *direct* INSIDE parent that is not a room and is CLOSED (and not in `opened`)."""
        return any(p not in self.scene.room_set and "CLOSED" in self._states[p] and p not in opened
                   for p in self._out["INSIDE"].get(node, EMPTY))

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
            table[rel][node] = dict(table[rel].get(node, EMPTY))
            self._owned.add(key)
        return table[rel][node]

    def add_edge(self, src: int, rel: str, dst: int) -> None:
        if dst in self._out[rel].get(src, EMPTY):
            return
        self._inner(self._out, rel, src, "o")[dst] = None
        self._inner(self._inn, rel, dst, "i")[src] = None

    def remove_edge(self, src: int, rel: str, dst: int) -> None:
        if dst not in self._out[rel].get(src, EMPTY):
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
            for dst in list(self._out[rel].get(node, EMPTY)):
                self.remove_edge(node, rel, dst)
            for src in list(self._inn[rel].get(node, EMPTY)):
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
            return list(self.scene.edges)
        out, known = self._out, self.scene.edge_set
        kept = [e for e in self.scene.edges if e[2] in out[e[1]].get(e[0], EMPTY)]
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


# ---- context for a failed check (a record's `detail`) --------------------------------------------------

def short_name(st: State, node: int) -> str:
    """`plate(80)`: how details and traces name a node."""
    return f"{st.scene.node_class.get(node, '?')}({node})"


def _names(st: State, nodes) -> str:
    return ", ".join(short_name(st, n) for n in nodes)


def placement(st: State, node: int) -> str:
    """Where a node is: its first non-room INSIDE parent, else ON parent, else its room (`inside cabinet(51)`)."""
    for rel, word in (("INSIDE", "inside"), ("ON", "on")):
        for parent in st.targets(node, rel):
            if not st.is_room(parent):
                return f"{word} {short_name(st, parent)}"
    room = st.room_of(node)
    return f"in {short_name(st, room)}" if room is not None else "in no room"


def agent_at(st: State) -> int | None:
    """What the agent walked to last: walking clears the character's CLOSE edges and adds the target
    first, so it is the first object it is close to (body parts and held objects aside)."""
    held = set(st.held())
    for node in st.targets(st.char, "CLOSE"):
        if node != st.char and node not in held and "BODY_PART" not in st.props(node):
            return node
    return None


def _not_close_detail(st: State, x: int) -> str:
    at, here, there = agent_at(st), st.room_of(st.char), st.room_of(x)
    elsewhere = there is not None and there != here
    room = f" in {short_name(st, here)}" if here is not None else " in no room"
    where = f"at {short_name(st, at)}{room if elsewhere else ''}" if at is not None else room.lstrip()
    text = f"the agent is {where}, not close to {short_name(st, x)}"
    return text + (f", which is in {short_name(st, there)}" if elsewhere else "")


def _hands_detail(st: State) -> str:
    held = st.held()
    if not held:
        return "both hands are empty"
    return f"both hands hold: {_names(st, held)}" if len(held) > 1 else f"one hand holds: {_names(st, held)}"


def _closed_detail(st: State, x: int) -> str | None:
    opened = st.opened if UNITY in st.options else ()
    closed = [p for p in st.targets(x, "INSIDE")
              if not st.is_room(p) and "CLOSED" in st.states(p) and p not in opened]
    return "; ".join(f"{short_name(st, x)} is inside {short_name(st, p)}, which is CLOSED: open "
                     f"{short_name(st, p)} first" for p in closed) or None


def _atom_detail(st: State, atom: tuple) -> str | None:
    kind = atom[0]
    if kind == "CLOSE":
        return _not_close_detail(st, atom[1])
    if kind in ("HANDS_EMPTY", "HOLDS_ANY"):
        return _hands_detail(st)
    if kind == "HOLDS":
        return f"{_hands_detail(st)}; {short_name(st, atom[1])} is {placement(st, atom[1])}"
    if kind == "OPEN":
        return _closed_detail(st, atom[1])
    if kind in ("STANDING", "LYING"):
        posture = sorted(st.states(st.char) & {"SITTING", "LYING"})
        return f"the agent is {', '.join(posture) or 'standing'}"
    if kind == "FACING":
        facing = list(st.targets(st.char, "FACING"))
        return f"the agent faces {_names(st, facing) if facing else 'nothing'}"
    if kind == "ON_CHAR":
        return f"{short_name(st, atom[1])} is not worn by the agent"
    return None


def _object_detail(st: State, x: int, kind: str) -> str | None:
    """The acted-on object's side of a check without atoms: for an affordance (A) its properties,
    else its states."""
    name, states = short_name(st, x), sorted(st.states(x))
    if st.holding(x):
        return _hands_detail(st)
    if st.is_room(x):
        return f"{name} is a room"
    if "CLOSED" in states and "CAN_OPEN" in st.props(x):
        return f"{name} is CLOSED: open {name} first"
    if kind == "A":
        return f"{name} has properties {', '.join(sorted(st.props(x))) or 'none'}"
    return f"{name} is {', '.join(states)}" if states else None


def failure_detail(st: State, fail: Fail, ids) -> str | None:
    """A short sentence of context for a failed check, read in the state where it failed: the closed
    container, what the hands hold, where the agent is. From the check's missing precondition atoms
    where it has them, else the object acted on (a two-argument action's target): its properties for
    an affordance, else its states."""
    parts = [text for text in (_atom_detail(st, atom) for atom in fail.pre) if text]
    if not parts and ids:
        parts = [text for text in [_object_detail(st, ids[-1], fail.kind)] if text]
    return "; ".join(parts) or None
