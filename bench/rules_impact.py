"""What a change of the `mldt` rules does to the shipped rows: every shipped run is replayed from its
transcript (as `make reproduce` does) under the rules before UNITY (rules.LEGACY_OPTIONS, what every
row was first scored with) and under new ones (default: today's defaults, with UNITY), and per row the
script counts the tasks whose outcome (success, executable, error type) changes and the tasks that
would need model completions that the transcript store does not hold. The new rules are replayed as
a rerun of the row would make its calls: with the runaway stop (backends/runaway.py, shown not to change an
outcome by bench/runaway_proof.py), so that the completions a rescore computed are found.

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
from backends import llm  # noqa: E402
import mldt  # noqa: E402
import reproduce  # noqa: E402
import rules  # noqa: E402
from backends import runaway  # noqa: E402

NEW = sorted(rules.DEFAULT_OPTIONS["mldt"])


def outcome(task, planner, backend, options):
    """(success, executable, error type, name mismatches) of one task, or "missing" when the planner
    asks for a completion the store lacks."""
    try:
        record = evaluate.run_task(task, planner, backend, rules="mldt", options=options)
    except llm.TranscriptMissing:
        return "missing"
    return record["success"], record["executable"], record["error_type"], len(record.get("name_mismatches", []))


def row_impact(manifest: dict, transcript: Path, dataset: str, limit: int | None, options=NEW) -> dict:
    settings = manifest["settings"]
    old_options = sorted(rules.LEGACY_OPTIONS["mldt"])
    cut = manifest["planner"].get("stop_when_decided")

    def planner(decide_with):
        return mldt.make_planner(settings["method"], demos=settings.get("demos", 0),
                                 grammar=settings.get("grammar", False),
                                 **({"stop_when_decided": cut, "decided_options": decide_with} if cut else {}))
    old_planner, new_planner = planner(old_options), planner(list(options))
    old_backend = reproduce.replay_backend(transcript, manifest["backend"])
    new_backend = reproduce.replay_backend(transcript, {**manifest["backend"],
                                                              "loop_stop": manifest["backend"].get("loop_stop") or runaway.RULE})
    tasks = datagen.load_tasks(dataset)[:settings.get("limit")][:limit]
    changed, missing, old_sr, new_sr, old_exe, new_exe, mismatched = [], [], 0, 0, 0, 0, 0
    for task in tasks:
        old = outcome(task, old_planner, old_backend, old_options)
        new = outcome(task, new_planner, new_backend, options)
        if "missing" in (old, new):
            missing.append(task.task_id)
            continue
        old_sr, new_sr, mismatched = old_sr + old[0], new_sr + new[0], mismatched + bool(new[3])
        old_exe, new_exe = old_exe + old[1], new_exe + new[1]
        if old[:3] != new[:3]:
            changed.append(task.task_id)
    return {"tasks": len(tasks), "old_options": old_options, "new_options": list(options), "changed": changed,
            "missing": missing, "success_old": old_sr, "success_new": new_sr, "executable_old": old_exe,
            "executable_new": new_exe, "with_name_mismatch": mismatched}


def pooled_table(out: dict) -> str:
    """Per row, over its sets: tasks, outcome changed, needing completions, SR % and Exe % old -> new
    (over the tasks that replay), as a Markdown table."""
    rows: dict = {}
    for key, row in out.items():
        pooled = rows.setdefault(key.split("/")[0], dict.fromkeys(
            ("tasks", "changed", "missing", "success_old", "success_new", "executable_old", "executable_new"), 0))
        for field in pooled:
            pooled[field] += len(row[field]) if isinstance(row[field], list) else row[field]
    lines = ["| row | tasks | outcome changed | need completions | SR % old -> new | Exe % old -> new |",
             "|---|---|---|---|---|---|"]
    for name, p in sorted(rows.items()):
        done = p["tasks"] - p["missing"] or 1
        lines.append(f"| {name} | {p['tasks']} | {p['changed']} | {p['missing']} | "
                     f"{100 * p['success_old'] / done:.2f} -> {100 * p['success_new'] / done:.2f} | "
                     f"{100 * p['executable_old'] / done:.2f} -> {100 * p['executable_new'] / done:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--limit", type=int, help="first N tasks of each row")
    parser.add_argument("--runs", help="comma-separated run names (default: every shipped run)")
    parser.add_argument("--list", action="store_true", help="print the task ids")
    parser.add_argument("--new", help=f"comma-separated options of the new rules (default: {','.join(NEW)})")
    args = parser.parse_args(argv)
    new = sorted(set(args.new.split(","))) if args.new else NEW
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
    print(pooled_table(out))
    path = ROOT / "results" / "bench" / f"rules_impact{'-' + args.new.replace(',', '+') if args.new else ''}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    evaluate.write_json_atomic(path, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
