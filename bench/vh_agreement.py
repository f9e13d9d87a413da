"""How often the kit's `vh` rules (and, with --peers, VirtualHome's and EAI's own executors) turn the
initial graph of each of EAI's 518 VirtualHome programs into its recorded final graph.

    python bench/vh_agreement.py [--peers] [--limit N] [--show K]

Prints, per executor: executable (every line runs), states (every node's states match), graph without
CLOSE/FACING (the ON/INSIDE/HOLDS/SITTING/BETWEEN edges match), strict (every edge matches). Needs the
wheels of `make peers`. --show K lists the first K programs whose graph without CLOSE/FACING differs.
"""
from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import sim  # noqa: E402

_spec = importlib.util.spec_from_file_location("vh_peers", ROOT / "bench" / "vh_peers.py")
vh_peers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(vh_peers)

LOOSE = ("CLOSE", "FACING")
FIGURES = ("executable", "states", "graph without CLOSE/FACING", "strict")


def edges(graph: dict, drop=()) -> set:
    return {(e["from_id"], e["relation_type"], e["to_id"]) for e in graph["edges"]
            if e["relation_type"] not in drop}


def states(graph: dict) -> dict:
    return {n["id"]: frozenset(n["states"]) for n in graph["nodes"]}


def compare(executable: bool, final: dict, expected: dict) -> tuple[bool, bool, bool, bool]:
    return (executable, states(final) == states(expected),
            edges(final, LOOSE) == edges(expected, LOOSE), edges(final) == edges(expected))


def kit_run(lines, init, options=None) -> tuple[bool, dict]:
    result = sim.execute(sim.Scene.from_graph(init, validate=False), lines, rules="vh", stop_at_goal=False,
                         options=options)
    return result.executable, result.final_graph()


def agreement(progs, executor: str, options=None) -> tuple[list[int], list[str]]:
    """Counts per figure and the names whose graph without CLOSE/FACING differs."""
    counts, differ = [0] * len(FIGURES), []
    for name, lines, init, final in progs:
        if executor == "kit":
            ok, got = kit_run(lines, init, options)
        else:
            ok, _, got, _ = vh_peers.run_peer(executor, init, lines)
        row = compare(ok, got, final)
        counts = [c + int(r) for c, r in zip(counts, row)]
        if not row[2]:
            differ.append(name)
    return counts, differ


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--peers", action="store_true", help="also run VirtualHome's and EAI's executors")
    parser.add_argument("--limit", type=int, help="only the first N programs (by name)")
    parser.add_argument("--show", type=int, default=0, help="list the first K differing programs")
    args = parser.parse_args(argv)
    try:
        progs = vh_peers.programs()[:args.limit]
    except vh_peers.PeerError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    runs = [("kit vh", "kit", None), ("kit vh, all fixes", "kit", sim.VH_FIXES)]
    if args.peers:
        runs += [("VirtualHome 2.3.0", "vh", None), ("EAI fork 1.0.5", "eai", None)]
    print(f"{len(progs)} programs: " + " | ".join(FIGURES))
    for label, executor, options in runs:
        counts, differ = agreement(progs, executor, options)
        cells = " | ".join(f"{c} ({100 * c / len(progs):.1f} %)" for c in counts)
        print(f"{label}: {cells}")
        if args.show and differ:
            print("  differs without CLOSE/FACING: " + ", ".join(differ[:args.show]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
