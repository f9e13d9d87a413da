"""LID-like scenes and goals for the sim tests and bench/bench_sim.py (seeded, no files).

The layout follows what datagen builds (docs/interfaces.md, sim.py's docstring): four rooms, one
character INSIDE a room, furniture INSIDE rooms, task objects INSIDE a room + ON a surface (in that
edge order) or INSIDE a room + INSIDE a container, CLOSE both ways between an object and its
surface/container, and some CLOSE edges between furniture of one room.
"""
from __future__ import annotations

import random
from conftest import make_goal, make_graph, small_graph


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
