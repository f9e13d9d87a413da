"""The differential test at scale: the plans of the shipped records (every shipped run replayed from its
transcript), each run by the kit's `vh` rules and by VirtualHome's own executor (EAI's fork, or
VirtualHome 2.3.0 with --peer vh). Counts the plans whose first failing line or graph before it (strict)
differs, and why.

    python bench/vh_differential.py [--peer eai|vh] [--limit N] [--show K]

Needs the wheels of `make peers`. A plan is compared once per task however many rows share it.
"""
from __future__ import annotations

import argparse
import collections
import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import datagen  # noqa: E402
import evaluate  # noqa: E402
import reproduce  # noqa: E402
import sim  # noqa: E402


def _module(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


vh_peers, agreement = _module("vh_peers"), _module("vh_agreement")


def shipped_plans(limit: int | None = None) -> dict:
    """(task id, plan) -> task, over every shipped run's replayed records."""
    plans = {}
    for name, dataset, manifest, transcript in reproduce.shipped_runs():
        settings = manifest["settings"]
        planner = reproduce.manifest_planner(manifest)
        backend = reproduce.replay_backend(transcript, manifest["backend"])
        for task in datagen.load_tasks(dataset)[:settings.get("limit")][:limit]:
            record = evaluate.run_task(task, planner, backend)
            plans.setdefault((task.task_id, tuple(record["plan"])), task)
    return plans


def difference(scene, plan: list[str], peer: str) -> str | None:
    """None when the kit's vh rules and the peer agree on the first failing line and on the graph
    (strict) before it; else a short reason. The kit skips additional steps (EAI's scoring), the peer
    stops at any failure, so the graphs are compared up to the first failure of either."""
    ok, failed, graph, message = vh_peers.run_peer(peer, scene.to_graph(), plan)
    result = sim.execute(scene, plan, rules="vh", stop_at_goal=False)
    first = result.skipped[0][0] if result.skipped else result.failed_step
    if first != failed:
        text = result.message or (result.skipped and result.skipped[0][2]) or ""
        if failed is None or (first is not None and first < failed):
            return "kit fails first: " + ("name check" if "cannot be found: node" in text else text.split(" when ")[0])
        return f"{peer} fails first: {message.split(' when ')[0]}"
    kit = sim.execute(scene, plan[:failed], rules="vh", stop_at_goal=False) if failed is not None else result
    if agreement.edges(kit.final_graph()) != agreement.edges(graph) or \
            agreement.states(kit.final_graph()) != agreement.states(graph):
        return "graph differs"
    return None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--peer", choices=("eai", "vh"), default="eai")
    parser.add_argument("--limit", type=int, help="first N tasks of each shipped row")
    parser.add_argument("--show", type=int, default=0, help="print K examples per reason")
    args = parser.parse_args(argv)
    try:
        vh_peers.ensure()
    except vh_peers.PeerError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    plans = shipped_plans(args.limit)
    reasons, examples = collections.Counter(), collections.defaultdict(list)
    for (task_id, plan), task in sorted(plans.items(), key=lambda kv: kv[0]):
        why = difference(task.scene, list(plan), args.peer)
        reasons[why or "agree"] += 1
        if why and len(examples[why]) < args.show:
            examples[why].append(task_id)
    print(f"{len(plans)} distinct shipped plans, kit vh vs {args.peer}:")
    for why, count in reasons.most_common():
        print(f"  {count:5d}  {why}" + (f"  e.g. {', '.join(examples[why])}" if examples[why] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
