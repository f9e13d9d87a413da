"""The world: VirtualHome scene graphs, script lines, the plan executor, goal checking.

Everything else measures plans with this module. It knows nothing of LLMs or files.

* `Scene.from_graph(graph)` loads a graph in VirtualHome's JSON shape (`nodes` with id, class_name,
  category, properties, states; `edges` with from_id, relation_type, to_id), validates it (every
  problem is reported at once in `SceneError.problems`, each naming the node or edge at fault) and
  indexes it (per node and relation, outgoing and incoming, in edge order). A Scene is immutable;
  `to_graph()` gives the JSON back. Duplicate edges are merged, as VirtualHome's edge set does.
* `parse_line` reads one script line (`[walk] <kitchen> (50)`, `[putin] <plate> (333) <dishwasher>
  (152)`, ids also in the dataset form `(1.319)`, an optional leading `<char0>`) into a `Step`, or
  returns a `ScriptError`; it never raises and runs in linear time. Lines over 500 characters are
  parse errors; ids are `\\d` digits as in VirtualHome's regex, so Arabic-Indic and fullwidth ones count.
* `execute(scene, plan, goal, rules)` runs a plan under one of two rule sets (the per-action rules are
  in `actions.py`; `rules.py`'s docstring lists every relaxation and bug fix):
  - `mldt` (default): what the paper's numbers mean, VirtualHome's rules with the relaxations the
    paper's Unity runs imply; only the 7 MLDT actions (+ `find` = walk); any failed step ends the plan
    as not executable;
  - `vh`: VirtualHome's evolving-graph rules (EAI fork), its final graphs, with the known bugs fixed
    that do not change them, and the whole vocabulary; failures typed as the Embodied Agent Interface
    does: an `additional_step` failure is skipped and execution goes on, every other failure is fatal.
  - `options` (rules.OPTIONS) overrides a rule set's DEFAULT_OPTIONS: VH_FIXES, UNITY
    (docs/protocol-fidelity.md).
  The goal is checked before the first step and after every successful step; with `stop_at_goal` the
  run stops as soon as it holds (the paper's protocol), so later lines never run. The scene is never
  mutated: execution works on a copy-on-write `rules.State`.
* Error types: `parse`, `unknown_action`, `unknown_object` (unknown id, or a name that does not match
  the id's class: `[grab] <apple> (12)` where 12 is a plate; under UNITY only noted in
  `name_mismatches`), `affordance`, `missing_step`,
  `wrong_order` (a missing precondition that held in some earlier state, the initial one included),
  `additional_step`. Messages are VirtualHome's, with its ` when executing "[GRAB] <tea> (2000) [2]"`
  suffix (k = 1-based plan line); `Execution.detail` adds what they lack (the closed container, the
  hands' contents, the agent's place: `rules.failure_detail`). An `observer` (tracing.py's) is told
  about each line run and reads the state after it: `mldt trace` is built on it.
* Goals are LID dicts (`inside_pancake_158: 1`, `on_plate_123: 2`, `closed_158: 1`, `turnon_158: 1`,
  and `offon_`, `offinside_`, `holds_`, `close_`, `sit_`, `open_`, `turnoff_`), counted as MLDT's
  `check_progress` does: class-level, over any instance, pre-existing placements included. A class
  name may contain `_` (VirtualHome 1.0 names): the kind is the first field, the id the last.
  `goal_status` maps key -> (met, required); the negated kinds (`offon_`, `offinside_`) give
  (1, 1) when no such edge exists and (0, 1) otherwise. GCR = sum(min(met, required)) /
  sum(required), 1.0 when nothing is required.
* The oracle planner and min-steps are in `oracle.py`; `OracleError`, raised when the oracle finds no
  plan, stays here with the other error types.
# CORE READY
"""
from __future__ import annotations

import copy
import re
from dataclasses import dataclass, field
from collections.abc import Iterable, Iterator, Mapping
from typing import NamedTuple, Union

import actions
import rules
from rules import (ARITY, DEFAULT_OPTIONS, LEGACY_OPTIONS, MLDT_ACTIONS, OPTIONS, PROPERTIES, RELATIONS,  # noqa: F401
                   ROOMS_CATEGORY, STATES, UNITY, UNSUPPORTED, VH_FIXES, State)

RULE_SETS = ("mldt", "vh")
ERROR_TYPES = ("parse", "unknown_action", "unknown_object", "affordance", "missing_step", "wrong_order",
               "additional_step")
_EAI_TYPE = {"A": "affordance", "S": "additional_step", "U": "unknown_object", "M": "missing_step"}
MAX_EPISODE_LENGTH = 1000   # MLDT's max_episode_length


class SceneError(ValueError):
    """A graph that cannot be loaded; `.problems` lists every problem, each naming its node or edge."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        shown = "; ".join(self.problems[:10])
        more = f" (and {len(self.problems) - 10} more)" if len(self.problems) > 10 else ""
        super().__init__(f"invalid scene graph: {len(self.problems)} problem(s): {shown}{more}")


class OracleError(ValueError):
    """The oracle cannot plan this goal on this scene (the message says why)."""


class GoalError(ValueError):
    """A goal key that is not one of the LID/MLDT kinds."""


# ---- scenes -------------------------------------------------------------------------------------------

class Scene:
    """An immutable, indexed VirtualHome environment graph. Build it with `Scene.from_graph`.

    Its indexes are plain attributes, read (never written) by the executor's `rules.State` and
    `actions.py`, whose every step reads them: `edges` (the (source, relation, target) triples, in
    edge order) and `edge_set`, `out_edges` / `in_edges` (relation -> node -> {target / source:
    None}, in edge order), `node_states`, `node_props` (id -> frozenset), `node_class` (id -> class
    name), `room_set` (the room ids), `body_parts` (the BODY_PART ids, in node order)."""

    __slots__ = ("_nodes", "_index", "edges", "out_edges", "in_edges", "node_states", "node_props", "node_class",
                 "room_set", "body_parts", "_by_class", "character_id", "edge_set")

    def __init__(self):
        raise TypeError("use Scene.from_graph(graph)")

    @classmethod
    def from_graph(cls, graph: Mapping, validate: bool = True) -> "Scene":
        """Load and index `graph`; raise SceneError listing every problem unless `validate` is False."""
        problems: list[str] = []
        if not isinstance(graph, Mapping) or not isinstance(graph.get("nodes"), list) \
                or not isinstance(graph.get("edges"), list):
            raise SceneError(["the graph must be a dict with a 'nodes' list and an 'edges' list"])
        nodes, index = [], {}
        for pos, raw in enumerate(graph["nodes"]):
            node = _normalize_node(raw, pos, problems if validate else None)
            if node is None:
                continue
            if node["id"] in index:
                problems.append(f"node {node['id']} ({node['class_name']}): duplicate id {node['id']} "
                                f"(nodes[{pos}] repeats nodes[{index[node['id']]}])")
                continue
            index[node["id"]] = len(nodes)
            nodes.append(node)
        edges: dict[tuple, None] = {}
        for pos, raw in enumerate(graph["edges"]):
            edge = _normalize_edge(raw, pos, index, problems if validate else None)
            if edge is not None:
                edges[edge] = None
        scene = object.__new__(cls)
        scene._build(tuple(nodes), index, tuple(edges))
        if validate:
            problems.extend(scene._structure_problems())
            if problems:
                raise SceneError(problems)
        return scene

    def _build(self, nodes: tuple, index: dict, edges: tuple) -> None:
        self._nodes, self._index, self.edges = nodes, index, edges
        self.edge_set = frozenset(edges)
        out: dict[str, dict] = {rel: {} for rel in RELATIONS}
        inn: dict[str, dict] = {rel: {} for rel in RELATIONS}
        for src, rel, dst in edges:
            out[rel].setdefault(src, {})[dst] = None
            inn[rel].setdefault(dst, {})[src] = None
        self.out_edges, self.in_edges = out, inn
        self.node_states = {n["id"]: frozenset(n["states"]) for n in nodes}
        self.node_props = {n["id"]: frozenset(n["properties"]) for n in nodes}
        self.node_class = {n["id"]: n["class_name"] for n in nodes}
        self.room_set = frozenset(n["id"] for n in nodes if n.get("category") == ROOMS_CATEGORY)
        self.body_parts = tuple(n["id"] for n in nodes if "BODY_PART" in n["properties"])
        by_class: dict[str, list] = {}
        for n in nodes:
            by_class.setdefault(n["class_name"], []).append(n["id"])
        self._by_class = {k: tuple(v) for k, v in by_class.items()}
        chars = sorted(n["id"] for n in nodes if n["class_name"] == "character")
        self.character_id = chars[0] if chars else None

    def _structure_problems(self) -> list[str]:
        problems = []
        if self.character_id is None:
            problems.append("no node has class_name 'character' (the agent)")
        if not self.room_set:
            problems.append("no node has category 'Rooms'")
        state = State(self)
        for n in self._nodes:
            nid, states = n["id"], self.node_states[n["id"]]
            if {"OPEN", "CLOSED"} <= states:
                problems.append(f"node {nid} ({n['class_name']}): states has both OPEN and CLOSED")
            if {"ON", "OFF"} <= states:
                problems.append(f"node {nid} ({n['class_name']}): states has both ON and OFF")
            if nid not in self.room_set and state.room_of(nid) is None:
                problems.append(f"node {nid} ({n['class_name']}): no INSIDE path to a room")
        return problems

    # ---- queries ------------------------------------------------------------------------------------
    def to_graph(self) -> dict:
        """The VirtualHome JSON (a fresh copy): nodes in graph order, edges in edge order."""
        return {"nodes": [_copy_node(n) for n in self._nodes],
                "edges": [{"from_id": s, "relation_type": r, "to_id": t} for s, r, t in self.edges]}

    def has_node(self, node_id: int) -> bool:
        return node_id in self._index

    def node(self, node_id: int) -> dict:
        """A copy of the node's dict (KeyError if there is no such id)."""
        return _copy_node(self._nodes[self._index[node_id]])

    def node_ids(self) -> tuple[int, ...]:
        return tuple(n["id"] for n in self._nodes)

    def class_of(self, node_id: int) -> str:
        return self.node_class[node_id]

    def states_of(self, node_id: int) -> frozenset:
        return self.node_states[node_id]

    def properties_of(self, node_id: int) -> frozenset:
        return self.node_props[node_id]

    def ids_of_class(self, class_name: str) -> tuple[int, ...]:
        """Every node of the class, in graph node order."""
        return self._by_class.get(class_name, ())

    @property
    def rooms(self) -> tuple[int, ...]:
        return tuple(n["id"] for n in self._nodes if n["id"] in self.room_set)

    def is_room(self, node_id: int) -> bool:
        return node_id in self.room_set

    def targets(self, node_id: int, relation: str) -> tuple[int, ...]:
        """Nodes that `node_id` has a `relation` edge to, in edge order."""
        return tuple(self.out_edges[relation].get(node_id, ()))

    def sources(self, node_id: int, relation: str) -> tuple[int, ...]:
        """Nodes with a `relation` edge to `node_id`, in edge order."""
        return tuple(self.in_edges[relation].get(node_id, ()))

    def inside_parents(self, node_id: int) -> tuple[int, ...]:
        return self.targets(node_id, "INSIDE")

    def room_of(self, node_id: int) -> int | None:
        return State(self).room_of(node_id)

    def location_of(self, node_id: int) -> int:
        """MLDT's one INSIDE parent: the first non-room INSIDE parent (a container), else the room."""
        return State(self).location_of(node_id)

    def object_locations(self, classes: Iterable[str]) -> list[tuple[int, int]]:
        """(instance, location_of) for every instance of each class, classes in the order given."""
        st = State(self)
        return [(obj, st.location_of(obj)) for c in classes for obj in self.ids_of_class(c)]

    def __repr__(self) -> str:
        return f"<Scene: {len(self._nodes)} nodes, {len(self.edges)} edges, character {self.character_id}>"


def _copy_node(node: dict) -> dict:
    out = dict(node)
    out["properties"], out["states"] = list(node["properties"]), list(node["states"])
    return out


def _normalize_node(raw, pos: int, problems: list | None) -> dict | None:
    if type(raw) is not dict and not isinstance(raw, Mapping):
        if problems is not None:
            problems.append(f"node {pos}: not a dict")
        return None
    bad = []
    nid = raw.get("id")
    if not isinstance(nid, int) or isinstance(nid, bool):
        bad.append(f"id must be an int, got {nid!r}")
    name = raw.get("class_name")
    if not isinstance(name, str) or not name:
        bad.append(f"class_name must be a non-empty string, got {name!r}")
    if not isinstance(raw.get("category", ""), str):
        bad.append(f"category must be a string, got {raw.get('category')!r}")
    lists = {}
    for key, known in (("properties", PROPERTIES), ("states", STATES)):
        value = raw.get(key, [])
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            bad.append(f"{key} must be a list of strings, got {value!r}")
            continue
        upper = [v.upper() for v in value]
        unknown = [v for v in upper if v not in known]
        if unknown:
            bad.append(f"unknown {key[:-1] if key == 'states' else 'property'} {', '.join(unknown)}"
                       f" (known: {', '.join(sorted(known))})")
        lists[key] = list(dict.fromkeys(upper))
    if bad:
        if problems is not None:
            problems.extend(f"node {nid if isinstance(nid, int) else pos} ({name}): {b}" for b in bad)
            return None
        if "id" not in raw or "class_name" not in raw:
            return None
    node = {k: (copy.deepcopy(v) if isinstance(v, (dict, list)) else v) for k, v in raw.items()
            if k not in lists}
    node.update(lists)
    node.setdefault("properties", [])
    node.setdefault("states", [])
    node.setdefault("category", "")
    return node


_RELATION_SET = frozenset(RELATIONS)


def _normalize_edge(raw, pos: int, index: dict, problems: list | None) -> tuple | None:
    if type(raw) is not dict and not isinstance(raw, Mapping):
        if problems is not None:
            problems.append(f"edge {pos}: not a dict")
        return None
    src, rel, dst = raw.get("from_id"), raw.get("relation_type"), raw.get("to_id")
    if rel in _RELATION_SET and src in index and dst in index:      # the common case, fast
        return (src, rel, dst)
    rel_up = rel.upper() if isinstance(rel, str) else rel
    bad = []
    if rel_up not in RELATIONS:
        bad.append(f"unknown relation {rel!r} (known: {', '.join(RELATIONS)})")
    for what, nid in (("from_id", src), ("to_id", dst)):
        if nid not in index:
            bad.append(f"{what} {nid!r} is not a node id")
    if bad:
        if problems is not None:
            problems.extend(f"edge {pos} ({src} {rel} {dst}): {b}" for b in bad)
        return None
    return (src, rel_up, dst)


# ---- script lines -------------------------------------------------------------------------------------

class Step(NamedTuple):
    """One parsed script line: lower-case action and (name, id) arguments."""
    action: str
    args: tuple[tuple[str, int], ...]


@dataclass(frozen=True)
class ScriptError:
    """A line that does not parse: `error_type` is `parse` or `unknown_action`."""
    error_type: str
    message: str
    line: str


_ACTION_RE = re.compile(r"^\[(\w+)\]")
_NAME_END_RE = re.compile(r">\s*\(")    # where VirtualHome's `<(.+?)>\s*\((.+?)\)` ends a name
_ID_RE = re.compile(r"(?:\d+\.)?(\d+)")
_AGENT_RE = re.compile(r"^<char\d*>\s*", re.IGNORECASE)
_PARSE_CACHE: dict[str, Union[Step, ScriptError]] = {}


MAX_LINE_CHARS = 500        # a script line longer than this is a parse error (= submission.Limits.step_chars)


def parse_line(line: str) -> Union[Step, ScriptError]:
    """Parse one script line (VirtualHome's grammar, ref 3.1). Never raises, and takes time linear in
    the line's length. Ids are read with `\\d` as VirtualHome's regex does, so Arabic-Indic and
    fullwidth digits count as digits (`(٥٠)` is id 50). A line of more than MAX_LINE_CHARS characters
    (stripped) or with a line break inside is a parse error."""
    if not isinstance(line, str):
        return ScriptError("parse", "Cannot parse action", repr(line))
    cached = _PARSE_CACHE.get(line)
    if cached is not None:
        return cached
    result = _parse(line)
    if len(_PARSE_CACHE) < 100_000 and len(line) <= MAX_LINE_CHARS:
        _PARSE_CACHE[line] = result
    return result


def _params(text: str, pos: int) -> Iterator[tuple[str, str]]:
    r"""(name, id) texts as `re.finditer(r"<(.+?)>\s*\((.+?)\)", text, pos)` gives them, in linear time
    (that pattern alone is cubic). In a text without a line break, once no `>\s*(` or no `)` follows,
    no later `<` can start a match either, so the scan stops there."""
    while (start := text.find("<", pos)) >= 0:
        name_end = _NAME_END_RE.search(text, start + 2)
        if name_end is None:
            return
        close = text.find(")", name_end.end() + 1)
        if close < 0:
            return
        yield text[start + 1:name_end.start()], text[name_end.end():close]
        pos = close + 1


def _parse(line: str) -> Union[Step, ScriptError]:
    text = line.strip()
    if len(text) > MAX_LINE_CHARS or "\n" in text:
        return ScriptError("parse", f"Cannot parse action (a script line is one line of at most "
                                    f"{MAX_LINE_CHARS} characters)", line)
    text = _AGENT_RE.sub("", text)
    match = _ACTION_RE.match(text)
    if not match:
        return ScriptError("parse", "Cannot parse action", line)
    action = match.group(1).lower()
    if action not in ARITY:
        return ScriptError("unknown_action", f'Unknown action "{action.upper()}"', line)
    args = []
    for name, ident in _params(text, match.end()):
        id_match = _ID_RE.fullmatch(ident.strip())
        if not id_match:
            return ScriptError("parse", f'Cannot parse instance id "{ident}"', line)
        args.append((name.strip().lower().replace(" ", "_"), int(id_match.group(1))))
    if len(args) != ARITY[action]:
        return ScriptError("parse", f'Wrong number of parameters for "{action.upper()}". '
                                    f"Got {len(args)}, expected {ARITY[action]}", line)
    return Step(action, tuple(args))


def script_lines(text: str) -> list[str]:
    """The script lines of a multi-line VirtualHome program: VirtualHome skips every line without `[`
    and every line starting with `#` (a program file's title and description lines)."""
    return [line.strip() for line in text.splitlines() if "[" in line and not line.strip().startswith("#")]


def format_step(step: Step) -> str:
    """`[walk] <kitchen> (50)`; `[putin] <plate> (333) <dishwasher> (152)`; `[standup]`."""
    return " ".join([f"[{step.action}]"] + [f"<{name}> ({nid})" for name, nid in step.args])


def _render(step: Step, k: int) -> str:
    return " ".join([f"[{step.action.upper()}]"] + [f"<{n}> ({i})" for n, i in step.args] + [f"[{k}]"])


def step_line(action: str, scene: Scene, *ids: int) -> str:
    """The script line of `action` on these ids, each named by its class: `[walk] <kitchen> (50)`."""
    return format_step(Step(action, tuple((scene.class_of(i), i) for i in ids)))


# ---- goals ----------------------------------------------------------------------------------------------

class GoalKey(NamedTuple):
    key: str
    kind: str               # on inside offon offinside holds close sit turnon turnoff open closed
    cls: str | None         # object class (on/inside/offon/offinside/holds/close)
    src: int | None         # the character (holds/close/sit)
    target: int             # target / state node / sit target


EDGE_KINDS = {"on": "ON", "inside": "INSIDE", "offon": "ON", "offinside": "INSIDE"}   # goal kind -> relation
_STATE_KINDS = {"turnon": "ON", "turnoff": "OFF", "open": "OPEN", "closed": "CLOSED"}


def parse_goal_key(key: str) -> GoalKey:
    parts = key.split("_") if isinstance(key, str) else []
    kind = parts[0].lower() if parts else ""
    try:
        if kind in _STATE_KINDS and len(parts) == 2:
            return GoalKey(key, kind, None, None, int(parts[1]))
        if kind == "sit" and len(parts) == 3:
            return GoalKey(key, kind, None, int(parts[1]), int(parts[2]))
        if kind in EDGE_KINDS and len(parts) >= 3:
            return GoalKey(key, kind, "_".join(parts[1:-1]), None, int(parts[-1]))
        if kind in ("holds", "close") and len(parts) >= 3:
            return GoalKey(key, kind, "_".join(parts[1:-1]), int(parts[-1]), int(parts[-1]))
    except ValueError:
        pass
    raise GoalError(f"goal key {key!r} is not one of on_<class>_<id>, inside_<class>_<id>, closed_<id>, "
                    f"turnon_<id>, turnoff_<id>, open_<id>, offon_/offinside_<class>_<id>, "
                    f"holds_/close_<class>_<char id>, sit_<char id>_<id>")


def parse_goal(goal: Mapping[str, int]) -> tuple[tuple[GoalKey, int], ...]:
    """(parsed key, required count) for every key of a goal dict, in its order (GoalError on a bad key)."""
    return tuple((parse_goal_key(k), int(v)) for k, v in goal.items())


def goal_count(st: State, gk: GoalKey, required: int) -> tuple[int, int]:
    """(met, required) of one goal key in a state, as `check_goal` counts it (the oracle plans with it)."""
    kind = gk.kind
    if kind in _STATE_KINDS:
        states = st.states(gk.target) if gk.target in st.scene.node_states else frozenset()
        return (1 if _STATE_KINDS[kind] in states else 0), required
    if kind in EDGE_KINDS:
        classes = st.scene.node_class
        n = sum(1 for s in st.sources(gk.target, EDGE_KINDS[kind])
                if classes.get(s) == gk.cls or str(s) == gk.cls)
        if kind.startswith("off"):
            return (1 if n == 0 else 0), 1
        return n, required
    if kind == "sit":
        return (1 if st.has_edge(gk.src, "SITTING", gk.target) else 0), required
    rels = ("HOLDS_RH", "HOLDS_LH") if kind == "holds" else ("CLOSE",)
    classes = st.scene.node_class
    return sum(1 for rel in rels for t in st.targets(gk.src, rel) if classes.get(t) == gk.cls), required


def _status(st: State, keys) -> dict[str, tuple[int, int]]:
    return {gk.key: goal_count(st, gk, req) for gk, req in keys}


def _met(st: State, keys) -> bool:
    for gk, req in keys:
        met, need = goal_count(st, gk, req)
        if met < need:
            return False
    return True


def check_goal(graph_or_scene, goal: Mapping[str, int]) -> dict[str, tuple[int, int]]:
    """key -> (met count, required count) on a Scene, a graph dict or an Execution's final state."""
    if isinstance(graph_or_scene, Execution):
        st = graph_or_scene._state
    elif isinstance(graph_or_scene, State):
        st = graph_or_scene
    else:
        scene = graph_or_scene if isinstance(graph_or_scene, Scene) else \
            Scene.from_graph(graph_or_scene, validate=False)
        st = State(scene)
    return _status(st, parse_goal(goal))


def goal_met(status: Mapping[str, tuple[int, int]]) -> bool:
    return all(met >= need for met, need in status.values())


def goal_recall(status: Mapping[str, tuple[int, int]]) -> float:
    """Goal-condition recall: the fraction of required goal counts met."""
    need = sum(n for _, n in status.values())
    return sum(min(m, n) for m, n in status.values()) / need if need else 1.0


# ---- execution --------------------------------------------------------------------------------------

@dataclass
class Execution:
    """The outcome of `execute`. `skipped` lists (plan index, error type, message) of the non-fatal
    `additional_step` failures that `vh` rules skip; `name_mismatches` (plan index, name, id, the id's
    class) the lines run by id alone although their name is not the id's class (UNITY)."""
    executable: bool
    success: bool
    steps_run: int
    failed_step: int | None
    error_type: str | None
    message: str | None
    goal_status: dict[str, tuple[int, int]]
    gcr: float
    unmet: list[str]
    rules: str = "mldt"
    skipped: list[tuple[int, str, str]] = field(default_factory=list)
    name_mismatches: list[tuple[int, str, int, str]] = field(default_factory=list)
    _state: State | None = field(default=None, repr=False, compare=False)
    _why: tuple | None = field(default=None, repr=False, compare=False)    # (Step | None, Fail | None)

    @property
    def detail(self) -> str | None:
        """Context for the failing step that VirtualHome's message lacks (`plate(80) is inside
        cabinet(51), which is CLOSED: ...`), read in the state where it failed; None when nothing
        failed or there is nothing to add. Worded on demand, so that executing costs nothing more."""
        if self.failed_step is None or self._why is None:
            return None
        return _detail(self._state, self.rules, *self._why)

    def final_graph(self) -> dict:
        """The VirtualHome JSON of the state where execution stopped."""
        return _state_graph(self._state)

    def final_scene(self) -> Scene:
        return Scene.from_graph(self.final_graph(), validate=False)


def _state_graph(st: State) -> dict:
    scene, nodes = st.scene, []
    for n in scene._nodes:
        node = _copy_node(n)
        now = st.states(n["id"])
        if now is not scene.node_states[n["id"]] and now != scene.node_states[n["id"]]:
            node["states"] = [s for s in n["states"] if s in now] + sorted(now - set(n["states"]))
        nodes.append(node)
    return {"nodes": nodes, "edges": [{"from_id": s, "relation_type": r, "to_id": t} for s, r, t in st.edges()]}


def execute(scene: Scene, plan: list, goal: Mapping[str, int] | None = None, rules: str = "mldt",
            stop_at_goal: bool = True, max_steps: int | None = MAX_EPISODE_LENGTH,
            options: Iterable[str] | None = None, observer=None) -> Execution:
    """Run `plan` (script lines or Steps) on `scene` under `rules`; never mutates `scene`.

    `options` (names in rules.OPTIONS) replaces the rule set's DEFAULT_OPTIONS: `vh` with VH_FIXES has
    the three graph-changing bug fixes, `mldt` without UNITY is the kit's rules before the Unity
    relaxations (docs/protocol-fidelity.md).

    `steps_run` counts the plan lines run (a skipped `additional_step` line counts; a fatal line does
    not). Without `stop_at_goal`, success means the goal holds in the final state (EAI's scoring);
    with it, the goal holding after any step (or before the first). Lines past `max_steps` never run.

    `observer` (tracing.py's) is told `start(state)` before the first line and `step(index, line,
    step, failure, state)` after each line run: `step` the parsed Step (or a ScriptError), `failure`
    None or (error type, message), `state` the rules.State after the line (a failed line leaves it
    unchanged). It must only read the state.
    """
    if rules not in RULE_SETS:
        raise ValueError(f"unknown rule set {rules!r}; choose one of {', '.join(RULE_SETS)}")
    mldt = rules == "mldt"
    options = DEFAULT_OPTIONS[rules] if options is None else frozenset(options)
    if options - set(OPTIONS):
        raise ValueError(f"unknown option(s) {', '.join(sorted(options - set(OPTIONS)))}; "
                         f"choose from {', '.join(OPTIONS)}")
    keys = parse_goal(goal) if goal is not None else None
    st = State(scene, options)
    done: list[tuple] = []          # successful (function, ids), for the wrong-order replay
    skipped: list = []
    mismatches: list = []
    reached = keys is not None and stop_at_goal and _met(st, keys)
    failed = error_type = message = why = None
    steps_run = 0
    if observer is not None:
        observer.start(st)
    if not reached:
        limit = len(plan) if max_steps is None else min(len(plan), max_steps)
        for i in range(limit):
            fail = run_line(st, plan[i], i, mldt, done, mismatches)
            if observer is not None:
                _observe(observer, i, plan[i], fail, st)
            if fail is not None:
                etype, text, *why = fail
                if etype == "additional_step" and not mldt:
                    skipped.append((i, etype, text))
                    steps_run = i + 1
                    continue
                failed, error_type, message = i, etype, text
                break
            steps_run = i + 1
            if keys is not None and stop_at_goal and _met(st, keys):
                reached = True
                break
    status = _status(st, keys) if keys is not None else {}
    if keys is not None and not stop_at_goal:
        reached = goal_met(status)
    return Execution(executable=failed is None, success=bool(reached), steps_run=steps_run,
                     failed_step=failed, error_type=error_type, message=message, goal_status=status,
                     gcr=goal_recall(status), unmet=[k for k, (m, n) in status.items() if m < n],
                     rules=rules, skipped=skipped, name_mismatches=mismatches, _state=st,
                     _why=tuple(why) if why else None)


def _observe(observer, i: int, line, fail: tuple | None, st: State) -> None:
    step = line if isinstance(line, Step) else parse_line(line)
    observer.step(i, line, step, None if fail is None else fail[:2], st)


def run_line(st: State, line, i: int, mldt: bool, done: list, mismatches: list | None = None
             ) -> tuple[str, str, Step | None, rules.Fail | None] | None:
    """Run plan line `i` (a script line or a Step) on `st`, as `execute` does; None on success, else
    (error type, message, the parsed Step or None, the failed check's rules.Fail or None), the last
    two for `Execution.detail`. `mldt` picks the rule set; `done` collects the successful steps (the
    wrong-order check replays them). Under UNITY a name that is not the id's class is looked up by id
    alone (as the paper's code and Unity do) and noted in `mismatches`. The oracle plans with it."""
    step = line if isinstance(line, Step) else parse_line(line)
    if isinstance(step, ScriptError):
        return step.error_type, f'{step.message} when executing "{str(line).strip()}"', None, None
    action = step.action
    if (mldt and action not in MLDT_ACTIONS) or action in UNSUPPORTED:
        why = f'Unknown action "{action.upper()}"' if mldt else f"Execution of {action.upper()} is not supported"
        return "unknown_action", f'{why} when executing "{_render(step, i + 1)}"', step, None
    scene = st.scene
    ids = []
    for name, nid in step.args:
        cls = scene.node_class.get(nid)
        if cls is None:
            return ("unknown_object", f'<{name}> ({nid}) cannot be found when executing "{_render(step, i + 1)}"',
                    step, None)
        if cls != name and cls.lower().replace("_", "") != name.replace("_", ""):    # _same_name, inline
            if UNITY not in st.options:
                return "unknown_object", (f"<{name}> ({nid}) cannot be found: node {nid} is <{cls}> "
                                          f'when executing "{_render(step, i + 1)}"'), step, None
            if mismatches is not None:
                mismatches.append((i, name, nid, cls))
        ids.append(nid)
    fn = actions.ACTIONS[action]
    fail = fn(st, ids, mldt)
    if fail is None:
        done.append((fn, ids))
        return None
    etype = _EAI_TYPE[fail.kind]
    if fail.kind == "M" and fail.pre and _held_before(st, done, fail.pre, mldt):
        etype = "wrong_order"
    return etype, f'{fail.text} when executing "{_render(step, i + 1)}"', step, fail


def _detail(st: State, rules_name: str, step: Step | None, fail: rules.Fail | None) -> str | None:
    """Execution.detail: the failed check's context (rules.failure_detail), or for a step that never
    reached a check, the ids its object's name has in the scene, or the actions the rules know."""
    if step is None:
        return None
    if fail is not None:
        return rules.failure_detail(st, fail, [nid for _, nid in step.args])
    scene = st.scene
    for name, nid in step.args:
        cls = scene.node_class.get(nid)
        if cls is None or (not _same_name(cls, name) and UNITY not in st.options):
            same = [n for n in scene.node_ids() if _same_name(scene.node_class[n], name)]
            there = f"node {nid} is {rules.short_name(st, nid)}" if cls else f"no node has id {nid}"
            shown = ", ".join(map(str, same[:8])) + (", ..." if len(same) > 8 else "")
            return f"{there}; " + (f"the scene's {name} ids: {shown}" if same else f"the scene has no {name}")
    if rules_name == "mldt" and step.action not in MLDT_ACTIONS:
        return f"the mldt rules run only {', '.join(sorted(MLDT_ACTIONS))}"
    return None


def _same_name(cls: str, name: str) -> bool:
    """run_line's test of a step's object name against the id's class (written inline there: it runs
    for every argument of every step)."""
    return cls == name or cls.lower().replace("_", "") == name.replace("_", "")


def _held_before(now: State, done: list, pre: tuple, mldt: bool) -> bool:
    """Whether the precondition held in the initial state or after some successful step (replayed)."""
    st = State(now.scene, now.options)
    if all(rules.atom_holds(st, a) for a in pre):
        return True
    for fn, ids in done:
        fn(st, ids, mldt)
        if all(rules.atom_holds(st, a) for a in pre):
            return True
    return False


@dataclass(frozen=True)
class Task:
    """The unit every module passes around: a scene, its LID goal, and its min-steps."""
    task_id: str
    dataset: str
    scene: Scene
    goal: dict[str, int]
    min_steps: int
    meta: dict = field(default_factory=dict)
