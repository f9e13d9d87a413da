"""LID-like scenes and goals for the sim tests and bench/bench_sim.py (seeded, no files).

The layout follows what datagen builds (docs/interfaces.md, sim.py's docstring): four rooms, one
character INSIDE a room, furniture INSIDE rooms, task objects INSIDE a room + ON a surface (in that
edge order) or INSIDE a room + INSIDE a container, CLOSE both ways between an object and its
surface/container, and some CLOSE edges between furniture of one room.
"""
from __future__ import annotations

import random

ROOMS = ("kitchen", "livingroom", "bedroom", "bathroom")
FURNITURE = {   # class: (room, properties, states)
    "kitchentable": ("kitchen", ["SURFACES", "MOVABLE"], []),
    "kitchencounter": ("kitchen", ["SURFACES"], ["CLEAN"]),
    "sink": ("kitchen", ["RECIPIENT", "CONTAINERS"], ["CLEAN"]),
    "fridge": ("kitchen", ["CAN_OPEN", "HAS_SWITCH", "CONTAINERS", "HAS_PLUG"], ["CLOSED", "OFF", "PLUGGED_IN"]),
    "dishwasher": ("kitchen", ["CAN_OPEN", "HAS_SWITCH", "CONTAINERS"], ["CLOSED", "OFF"]),
    "stove": ("kitchen", ["SURFACES", "CAN_OPEN", "HAS_SWITCH", "CONTAINERS"], ["CLOSED", "OFF"]),
    "microwave": ("kitchen", ["CAN_OPEN", "HAS_SWITCH", "CONTAINERS", "HAS_PLUG"], ["CLOSED", "OFF", "PLUGGED_IN"]),
    "kitchencabinet": ("kitchen", ["SURFACES", "CAN_OPEN", "CONTAINERS"], ["CLOSED"]),
    "coffeetable": ("livingroom", ["SURFACES", "MOVABLE"], ["CLEAN"]),
    "sofa": ("livingroom", ["SURFACES", "SITTABLE", "LIEABLE", "MOVABLE"], ["CLEAN"]),
    "cabinet": ("livingroom", ["SURFACES", "CAN_OPEN", "CONTAINERS"], ["CLOSED"]),
    "bed": ("bedroom", ["SURFACES", "SITTABLE", "LIEABLE"], []),
    "nightstand": ("bedroom", ["SURFACES", "CAN_OPEN", "CONTAINERS"], ["CLOSED"]),
    "bathroomcabinet": ("bathroom", ["SURFACES", "CAN_OPEN", "CONTAINERS"], ["CLOSED"]),
}
OBJECTS = {
    "plate": ["SURFACES", "GRABBABLE", "RECIPIENT", "MOVABLE"],
    "cutleryfork": ["GRABBABLE", "MOVABLE"],
    "wineglass": ["GRABBABLE", "RECIPIENT", "POURABLE", "MOVABLE"],
    "waterglass": ["GRABBABLE", "RECIPIENT", "POURABLE", "MOVABLE"],
    "pancake": ["GRABBABLE", "EATABLE", "CUTTABLE", "MOVABLE"],
    "poundcake": ["GRABBABLE", "EATABLE", "MOVABLE"],
    "cupcake": ["GRABBABLE", "EATABLE", "MOVABLE"],
    "chicken": ["GRABBABLE", "MOVABLE"],
    "milk": ["GRABBABLE", "DRINKABLE", "POURABLE", "CAN_OPEN", "MOVABLE"],
}
SURFACES = ("kitchentable", "kitchencounter", "coffeetable", "sofa", "bed")
CONTAINERS = ("fridge", "dishwasher", "stove", "microwave", "kitchencabinet", "cabinet", "nightstand")
TARGETS = {"kitchentable": "on", "sink": "on", "fridge": "in", "dishwasher": "in", "stove": "in",
           "microwave": "in"}


def make_graph(rng: random.Random, n_objects: int = 12, cabinets: int = 3, contained: float = 0.6) -> dict:
    """A LID-like scene graph: returns the raw VirtualHome dict."""
    nodes, edges = [], []

    def node(cls, category, props=(), states=()):
        nid = len(nodes) + 1
        nodes.append({"id": nid, "class_name": cls, "category": category, "properties": list(props),
                      "states": list(states), "prefab_name": None, "bounding_box": None})
        return nid

    def edge(a, rel, b):
        edges.append({"from_id": a, "relation_type": rel, "to_id": b})

    room = {name: node(name, "Rooms") for name in ROOMS}
    char = node("character", "Characters")
    edge(char, "INSIDE", room[rng.choice(ROOMS)])
    furniture: dict[str, list[int]] = {}
    for cls, (where, props, states) in FURNITURE.items():
        for _ in range(cabinets if cls == "kitchencabinet" else 1):
            fid = node(cls, "Furniture" if "SWITCH" not in "".join(props) else "Appliances", props, states)
            edge(fid, "INSIDE", room[where])
            furniture.setdefault(cls, []).append(fid)
    by_room: dict[str, list[int]] = {}
    for cls, ids in furniture.items():
        by_room.setdefault(FURNITURE[cls][0], []).extend(ids)
    for ids in by_room.values():            # some furniture-furniture proximity
        for a, b in zip(ids, ids[1:]):
            if rng.random() < 0.5:
                edge(a, "CLOSE", b)
                edge(b, "CLOSE", a)
    classes = list(OBJECTS)
    for k in range(n_objects):
        cls = classes[k % len(classes)] if k < len(classes) else rng.choice(classes)
        oid = node(cls, "placable_objects", OBJECTS[cls], ["CLOSED"] if cls == "milk" else [])
        if rng.random() < contained:
            holder = rng.choice(furniture[rng.choice(CONTAINERS)])
            edge(oid, "INSIDE", room[_room_of_furniture(holder, furniture)])
            edge(oid, "INSIDE", holder)
        else:
            holder = rng.choice(furniture[rng.choice(SURFACES)])
            edge(oid, "INSIDE", room[_room_of_furniture(holder, furniture)])
            edge(oid, "ON", holder)
        edge(oid, "CLOSE", holder)
        edge(holder, "CLOSE", oid)
    return {"nodes": nodes, "edges": edges}


def _room_of_furniture(fid: int, furniture: dict) -> str:
    return next(FURNITURE[cls][0] for cls, ids in furniture.items() if fid in ids)


def make_goal(rng: random.Random, graph: dict, max_targets: int = 3, max_count: int = 3) -> dict:
    """A LID-style goal: 1..max_targets targets, each with one or two object classes, distinct classes."""
    by_class: dict[str, list[int]] = {}
    for n in graph["nodes"]:
        by_class.setdefault(n["class_name"], []).append(n["id"])
    at = {(e["from_id"], e["to_id"]) for e in graph["edges"] if e["relation_type"] in ("ON", "INSIDE")}
    free_classes = [c for c in OBJECTS if c in by_class]
    rng.shuffle(free_classes)
    goal: dict[str, int] = {}
    targets = rng.sample(sorted(TARGETS), rng.randint(1, max_targets))
    for tcls in targets:
        tid = by_class[tcls][0]
        rel = TARGETS[tcls]
        if tcls in ("fridge", "dishwasher", "stove", "microwave"):
            goal[f"closed_{tid}"] = 1
            if tcls != "fridge":
                goal[f"turnon_{tid}"] = 1
        for _ in range(rng.randint(1, 2)):
            if not free_classes:
                break
            ocls = free_classes.pop()
            avail = [o for o in by_class[ocls] if (o, tid) not in at]
            if not avail:
                continue
            key = f"{'inside' if rel == 'in' else 'on'}_{ocls}_{tid}"
            goal[key] = rng.randint(1, min(max_count, len(avail)))
    if not any(k.startswith(("on_", "inside_")) for k in goal):
        return make_goal(rng, graph, max_targets, max_count)
    return goal


def small_graph() -> dict:
    """A hand-made two-room scene with one node for every kind of rule the tests exercise."""
    spec = [  # id, class, category, properties, states, room, (relation, holder) or None
        (1, "kitchen", "Rooms", [], [], None, None),
        (2, "livingroom", "Rooms", [], [], None, None),
        (3, "character", "Characters", [], [], 2, None),
        (10, "kitchentable", "Furniture", ["SURFACES"], [], 1, None),
        (11, "fridge", "Appliances", ["CAN_OPEN", "HAS_SWITCH", "CONTAINERS"], ["CLOSED", "OFF"], 1, None),
        (12, "microwave", "Appliances", ["CAN_OPEN", "HAS_SWITCH", "CONTAINERS", "HAS_PLUG"],
         ["CLOSED", "OFF", "PLUGGED_IN"], 1, None),
        (13, "sink", "Furniture", ["RECIPIENT", "CONTAINERS"], [], 1, None),
        (14, "coffeetable", "Furniture", ["SURFACES"], [], 2, None),
        (15, "cabinet", "Furniture", ["SURFACES", "CAN_OPEN", "CONTAINERS"], ["CLOSED"], 2, None),
        (16, "bookshelf", "Furniture", ["SURFACES", "CAN_OPEN", "CONTAINERS"], ["OPEN"], 2, None),
        (20, "plate", "placable_objects", ["SURFACES", "GRABBABLE", "RECIPIENT"], [], 2, ("ON", 14)),
        (21, "chicken", "placable_objects", ["GRABBABLE"], [], 1, ("INSIDE", 11)),
        (22, "cupcake", "placable_objects", ["GRABBABLE", "EATABLE"], [], 2, ("INSIDE", 15)),
        (23, "wineglass", "placable_objects", ["GRABBABLE", "RECIPIENT", "POURABLE"], [], 2, ("ON", 14)),
        (24, "poundcake", "placable_objects", ["GRABBABLE", "EATABLE"], [], 1, ("ON", 10)),
        (25, "pancake", "placable_objects", ["GRABBABLE", "EATABLE", "CUTTABLE"], [], 1, ("ON", 10)),
        (26, "cutleryknife", "placable_objects", ["GRABBABLE"], [], 1, ("ON", 10)),
        (27, "juice", "placable_objects", ["GRABBABLE", "DRINKABLE", "POURABLE"], [], 1, ("ON", 10)),
        (28, "book", "placable_objects", ["GRABBABLE", "READABLE"], [], 2, ("ON", 14)),
        (29, "milk", "placable_objects", ["GRABBABLE", "DRINKABLE"], [], 2, ("INSIDE", 16)),
        (30, "sofa", "Furniture", ["SITTABLE", "LIEABLE", "SURFACES"], [], 2, None),
        (31, "tv", "Electronics", ["LOOKABLE", "HAS_SWITCH", "HAS_PLUG"], ["OFF", "PLUGGED_IN"], 2, None),
        (32, "shirt", "Clothes", ["CLOTHES", "GRABBABLE"], [], 2, ("ON", 30)),
        (33, "lamp", "Lamps", ["HAS_SWITCH", "HAS_PLUG"], ["ON", "PLUGGED_OUT"], 2, None),
        (34, "woman", "Characters", ["PERSON"], [], 2, None),
        (35, "box", "Props", ["MOVABLE"], [], 2, None),
        (36, "towel", "placable_objects", ["GRABBABLE"], ["DIRTY"], 2, ("ON", 30)),
        (37, "chair", "Furniture", ["SITTABLE"], [], 2, None),
        (38, "keyboard", "Electronics", ["GRABBABLE"], [], 2, ("ON", 14)),
        (39, "hand", "Body", ["BODY_PART"], [], 2, None),
    ]
    nodes, edges = [], []
    for nid, cls, cat, props, states, room, holder in spec:
        nodes.append({"id": nid, "class_name": cls, "category": cat, "properties": props, "states": states})
        if room is not None:
            edges.append({"from_id": nid, "relation_type": "INSIDE", "to_id": room})
        if holder is not None:
            edges.append({"from_id": nid, "relation_type": holder[0], "to_id": holder[1]})
            edges.append({"from_id": nid, "relation_type": "CLOSE", "to_id": holder[1]})
            edges.append({"from_id": holder[1], "relation_type": "CLOSE", "to_id": nid})
    edges.append({"from_id": 30, "relation_type": "FACING", "to_id": 31})
    edges.append({"from_id": 14, "relation_type": "CLOSE", "to_id": 30})
    edges.append({"from_id": 30, "relation_type": "CLOSE", "to_id": 14})
    return {"nodes": nodes, "edges": edges}


def test_generated_scenes_load_and_goals_are_lid_style():
    import sim
    rng = random.Random(3)
    for _ in range(20):
        graph = make_graph(rng)
        scene = sim.Scene.from_graph(graph)
        goal = make_goal(rng, graph)
        assert all(sim.parse_goal_key(k).kind in ("on", "inside", "closed", "turnon") for k in goal)
        assert scene.character_id is not None
    sim.Scene.from_graph(small_graph())
