"""The apartments: VirtualHome classes (category, properties, default states) and the 16
procedural layouts the kit's tasks are placed in (data/scenes/<layout>.json).

Each layout has a kitchen, living room, bedroom and bathroom (category "Rooms"), one character
INSIDE a room, and furniture INSIDE its room with VirtualHome's class names and default states
(virtualhome-semantics.md section 5). Layouts differ in which furniture they have, how many
pieces, and their ids; datagen.py places each task's objects in them.
"""
from __future__ import annotations

import random
from functools import lru_cache

LAYOUT_SEED = 7

# ---------------------------------------------------------------------------------------------
# VirtualHome classes: category, properties, default states (virtualhome-semantics.md section 5)

_PROPS = {
    "SGRM": ["SURFACES", "GRABBABLE", "RECIPIENT", "MOVABLE"],
    "GM": ["GRABBABLE", "MOVABLE"],
    "GRPM": ["GRABBABLE", "RECIPIENT", "POURABLE", "MOVABLE"],
    "GEM": ["GRABBABLE", "EATABLE", "MOVABLE"],
    "SOC": ["SURFACES", "CAN_OPEN", "CONTAINERS"],
}
CLASS_INFO: dict[str, tuple[str, list[str], list[str]]] = {
    # task objects
    "plate": ("Props", _PROPS["SGRM"], ["CLEAN"]),
    "cutleryfork": ("Props", _PROPS["GM"], ["CLEAN"]),
    "wineglass": ("Props", _PROPS["GRPM"], ["CLEAN"]),
    "waterglass": ("Props", _PROPS["GRPM"], ["CLEAN"]),
    "pancake": ("Food", ["GRABBABLE", "EATABLE", "CUTTABLE", "MOVABLE"], []),
    "poundcake": ("Food", _PROPS["GEM"], []),
    "cupcake": ("Food", _PROPS["GEM"], []),
    "chicken": ("Food", _PROPS["GM"], []),
    "milk": ("Food", ["GRABBABLE", "DRINKABLE", "POURABLE", "CAN_OPEN", "MOVABLE"], ["CLOSED"]),
    # distractors
    "book": ("Props", ["GRABBABLE", "READABLE", "HAS_PAPER", "MOVABLE"], []),
    "remotecontrol": ("Electronics", ["GRABBABLE", "HAS_SWITCH", "MOVABLE"], ["OFF"]),
    "mug": ("Props", _PROPS["GRPM"], ["CLEAN"]),
    "juice": ("Food", ["GRABBABLE", "DRINKABLE", "POURABLE", "MOVABLE"], []),
    "cereal": ("Food", _PROPS["GM"], []),
    "bananas": ("Food", _PROPS["GEM"], []),
    "candle": ("Decor", _PROPS["GM"], []),
    "towel": ("Props", ["GRABBABLE", "COVER_OBJECT", "MOVABLE"], ["CLEAN"]),
    # furniture and appliances
    "kitchentable": ("Furniture", ["SURFACES", "MOVABLE"], []),
    "kitchencabinet": ("Furniture", _PROPS["SOC"], ["CLOSED"]),
    "kitchencounter": ("Furniture", ["SURFACES"], ["CLEAN"]),
    "sink": ("Furniture", ["RECIPIENT", "CONTAINERS"], ["CLEAN"]),
    "fridge": ("Appliances", ["CAN_OPEN", "HAS_SWITCH", "CONTAINERS", "HAS_PLUG"],
               ["CLOSED", "OFF", "PLUGGED_IN"]),
    "stove": ("Appliances", ["SURFACES", "CAN_OPEN", "HAS_SWITCH", "CONTAINERS"],
              ["CLOSED", "OFF"]),
    "dishwasher": ("Appliances", ["CAN_OPEN", "HAS_SWITCH", "CONTAINERS"], ["CLOSED", "OFF"]),
    "microwave": ("Appliances", ["CAN_OPEN", "HAS_SWITCH", "CONTAINERS", "HAS_PLUG"],
                  ["CLOSED", "OFF", "PLUGGED_IN"]),
    "chair": ("Furniture", ["SITTABLE", "MOVABLE"], ["CLEAN"]),
    "sofa": ("Furniture", ["SURFACES", "SITTABLE", "LIEABLE", "MOVABLE"], ["CLEAN"]),
    "coffeetable": ("Furniture", ["SURFACES", "MOVABLE"], ["CLEAN"]),
    "cabinet": ("Furniture", _PROPS["SOC"], ["CLOSED"]),
    "bookshelf": ("Furniture", ["SURFACES", "CONTAINERS"], ["CLEAN"]),
    "tvstand": ("Furniture", ["SURFACES"], ["CLEAN"]),
    "tv": ("Electronics", ["HAS_SWITCH", "LOOKABLE", "HAS_PLUG"], ["OFF", "PLUGGED_IN"]),
    "bed": ("Furniture", ["SURFACES", "SITTABLE", "LIEABLE"], []),
    "nightstand": ("Furniture", _PROPS["SOC"], ["CLOSED"]),
    "desk": ("Furniture", ["SURFACES", "CAN_OPEN", "MOVABLE"], ["CLOSED"]),
    "toilet": ("Furniture", ["SITTABLE", "CONTAINERS"], ["CLEAN"]),
    "bathroomcounter": ("Furniture", ["SURFACES"], ["CLEAN"]),
    "bathroomcabinet": ("Furniture", _PROPS["SOC"], ["CLOSED"]),
}
ROOMS = ("kitchen", "livingroom", "bedroom", "bathroom")


def make_node(node_id: int, class_name: str) -> dict:
    """A VirtualHome node with the class's category, properties and default states."""
    if class_name in ROOMS:
        return {"id": node_id, "class_name": class_name, "category": "Rooms", "properties": [],
                "states": []}
    if class_name == "character":
        return {"id": node_id, "class_name": "character", "category": "Characters",
                "properties": [], "states": []}
    category, properties, states = CLASS_INFO[class_name]
    return {"id": node_id, "class_name": class_name, "category": category,
            "properties": list(properties), "states": list(states)}


# ---------------------------------------------------------------------------------------------
# Apartments

LAYOUT_NAMES = tuple(f"layout{i:02d}" for i in range(16))
TRAINING_LAYOUTS = LAYOUT_NAMES[:10]
HELDOUT_LAYOUTS = LAYOUT_NAMES[10:]          # NovelScenes only
# room -> (class, fewest, most) pieces of furniture
ROOM_FURNITURE = {
    "kitchen": (("kitchentable", 1, 1), ("kitchencabinet", 3, 8), ("kitchencounter", 1, 3),
                ("sink", 1, 1), ("fridge", 1, 1), ("stove", 1, 1), ("dishwasher", 1, 1),
                ("microwave", 1, 1), ("chair", 2, 4)),
    "livingroom": (("sofa", 1, 1), ("coffeetable", 1, 1), ("tvstand", 1, 1), ("tv", 1, 1),
                   ("cabinet", 0, 2), ("bookshelf", 0, 1), ("chair", 0, 2), ("desk", 0, 1)),
    "bedroom": (("bed", 1, 1), ("nightstand", 1, 2), ("cabinet", 0, 1), ("desk", 0, 1),
                ("bookshelf", 0, 1), ("chair", 0, 1)),
    "bathroom": (("toilet", 1, 1), ("bathroomcounter", 1, 1), ("bathroomcabinet", 0, 1)),
}
CONTAINER_LOCATIONS = ("kitchencabinet", "cabinet", "fridge", "stove", "microwave", "dishwasher")
SURFACE_CLASSES = {"kitchen": ("kitchencounter",),
                   "livingroom": ("sofa", "coffeetable", "tvstand", "desk", "bookshelf"),
                   "bedroom": ("bed", "nightstand", "desk", "bookshelf")}


def build_layout(name: str) -> dict:
    """One apartment: rooms, furniture INSIDE its room, the character INSIDE a room."""
    rng = random.Random(f"{LAYOUT_SEED}:{name}")
    while True:
        pieces = {room: [cls for cls, low, high in ROOM_FURNITURE[room]
                         for _ in range(rng.randint(low, high))] for room in ROOMS}
        if "cabinet" in pieces["livingroom"] + pieces["bedroom"]:
            break
    nodes, edges = [make_node(1, "character")], []
    next_id = 2 + rng.randrange(8)
    for room in rng.sample(ROOMS, len(ROOMS)):
        room_id = next_id
        nodes.append(make_node(room_id, room))
        next_id += 1 + rng.randrange(4)
        for cls in rng.sample(pieces[room], len(pieces[room])):
            nodes.append(make_node(next_id, cls))
            edges.append({"from_id": next_id, "relation_type": "INSIDE", "to_id": room_id})
            next_id += 1 + rng.randrange(3)   # the gaps stand for decor VirtualHome has and we omit
    start = rng.choice([n["id"] for n in nodes if n["class_name"] in ROOMS[:3]])
    edges.insert(0, {"from_id": 1, "relation_type": "INSIDE", "to_id": start})
    return {"layout": name, "held_out": name in HELDOUT_LAYOUTS,
            "nodes": nodes, "edges": edges}


@lru_cache(maxsize=None)
def cached_layout(name: str) -> dict:
    """`build_layout(name)`, built once: shared, so callers must not change it."""
    return build_layout(name)


@lru_cache(maxsize=None)
def layout_index(name: str) -> dict:
    """Ids by class, the room of each piece of furniture, and the largest id of a layout (shared, as
    `cached_layout`)."""
    layout = cached_layout(name)
    by_class: dict[str, list[int]] = {}
    for node in layout["nodes"]:
        by_class.setdefault(node["class_name"], []).append(node["id"])
    room_of = {e["from_id"]: e["to_id"] for e in layout["edges"]}
    return {"by_class": by_class, "room_of": room_of,
            "max_id": max(n["id"] for n in layout["nodes"])}
