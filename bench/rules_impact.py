"""What a change of the `mldt` rules does to the shipped rows: every shipped run is replayed from its
transcript (as `make reproduce` does) under the rules before the Unity relaxations and under today's,
and per row the script counts the tasks whose outcome (success, executable, error type) changes and
the tasks that would need model completions that the transcript store does not hold.

    python bench/rules_impact.py [--limit N] [--runs NAME,...] [--list] [--new OPTION,...]

--list prints every task that changes or needs completions. Writes results/bench/rules_impact.json.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import datagen  # noqa: E402
import evaluate  # noqa: E402
import llm  # noqa: E402
import reproduce  # noqa: E402
import rules  # noqa: E402

OLD = frozenset((rules.CARRY_TO_NEW_ROOM, rules.STANDUP_LEAVES_SEAT))   # mldt before issue 35 / defect 11
NEW = frozenset(rules.OPTIONS)                                           # with the checks and UNITY
DEFAULT = rules.DEFAULT_OPTIONS["mldt"]


def outcome(task, planner, backend, options: frozenset):
    """(success, executable, error type, name mismatches) of one task, or "missing" when the planner
    asks for a completion the store lacks."""
    rules.DEFAULT_OPTIONS["mldt"] = options
    try:
        record = evaluate.run_task(task, planner, backend, rules="mldt")
    except llm.TranscriptMissing:
        return "missing"
    finally:
        rules.DEFAULT_OPTIONS["mldt"] = DEFAULT
    return record["success"], record["executable"], record["error_type"], len(record.get("name_mismatches", []))


def row_impact(manifest: dict, transcript: Path, dataset: str, limit: int | None,
               options: frozenset = NEW) -> dict:
    settings = manifest["settings"]
    planner = reproduce.manifest_planner(manifest)
    backend = reproduce.replay_backend(transcript, manifest["backend"])
    tasks = datagen.load_tasks(dataset)[:settings.get("limit")][:limit]
    changed, missing, old_sr, new_sr, old_exe, new_exe, mismatched = [], [], 0, 0, 0, 0, 0
    for task in tasks:
        old = outcome(task, planner, backend, OLD)
        new = outcome(task, planner, backend, options)
        if "missing" in (old, new):
            missing.append(task.task_id)
            continue
        old_sr, new_sr, mismatched = old_sr + old[0], new_sr + new[0], mismatched + bool(new[3])
        old_exe, new_exe = old_exe + old[1], new_exe + new[1]
        if old[:3] != new[:3]:
            changed.append(task.task_id)
    return {"tasks": len(tasks), "changed": changed, "missing": missing, "success_old": old_sr,
            "success_new": new_sr, "executable_old": old_exe, "executable_new": new_exe,
            "with_name_mismatch": mismatched}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--limit", type=int, help="first N tasks of each row")
    parser.add_argument("--runs", help="comma-separated run names (default: every shipped run)")
    parser.add_argument("--list", action="store_true", help="print the task ids")
    parser.add_argument("--new", help=f"comma-separated options of the new rules (default: {','.join(NEW)})")
    args = parser.parse_args(argv)
    new = frozenset(args.new.split(",")) if args.new else NEW
    wanted = set(args.runs.split(",")) if args.runs else None
    out = {}
    print("run/dataset: tasks, outcome changed, need missing completions, successes old -> new, "
          "executable old -> new, with a name mismatch (new); old and new counted on the tasks that replay")
    for name, dataset, manifest, transcript in reproduce.shipped_runs():
        if wanted and name not in wanted:
            continue
        if manifest["settings"].get("rules", "mldt") != "mldt":
            continue
        row = row_impact(manifest, transcript, dataset, args.limit, new)
        out[f"{name}/{dataset}"] = row
        print(f"{name}/{dataset}: {row['tasks']}, {len(row['changed'])}, {len(row['missing'])}, "
              f"{row['success_old']} -> {row['success_new']}, {row['executable_old']} -> {row['executable_new']}, "
              f"{row['with_name_mismatch']}", flush=True)
        if args.list and (row["changed"] or row["missing"]):
            print(f"  changed: {' '.join(row['changed'])}\n  missing: {' '.join(row['missing'])}")
    path = ROOT / "results" / "bench" / f"rules_impact{'-' + args.new.replace(',', '+') if args.new else ''}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    evaluate.write_json_atomic(path, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
