"""A rule-based planner plugin: no model, only the Task and Scene API (docs/students.md).

    mldt eval --planner examples/rule_planner.py:RulePlanner --dataset all

It moves objects (`inside_*` and `on_*` goals); `closed_*` and `turnon_*` goals are left to you.
"""
from mldt import PlanResult


def line(action, scene, *ids):
    """A script line such as `[putin] <plate> (80) <dishwasher> (35)`."""
    return f"[{action}] " + " ".join(f"<{scene.class_of(i)}> ({i})" for i in ids)


class RulePlanner:
    name = "rules"
    uses_model = False                      # no model is opened: 400 tasks take seconds

    def plan(self, task, backend):
        scene, plan, opened = task.scene, [], set()

        def open_if_closed(node):
            if "CLOSED" in scene.states_of(node) and node not in opened:
                plan.append(line("open", scene, node))
                opened.add(node)

        for key, count in task.goal.items():        # e.g. inside_plate_35: 3
            kind, *name, target = key.split("_")
            if kind not in ("inside", "on"):
                continue
            cls, target = "_".join(name), int(target)
            have = [i for i in scene.sources(target, kind.upper()) if scene.class_of(i) == cls]
            for obj in [i for i in scene.ids_of_class(cls) if i not in have][:count - len(have)]:
                for box in scene.inside_parents(obj):        # a closed cabinet holding it
                    if not scene.is_room(box):
                        plan.append(line("walk", scene, box))
                        open_if_closed(box)
                plan.append(line("grab", scene, obj))
                plan.append(line("walk", scene, target))
                open_if_closed(target)
                plan.append(line("putin" if kind == "inside" else "putback", scene, obj, target))
        return PlanResult(plan=plan)
