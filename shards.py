"""Sharding one row over several machines: `mldt eval --shard I/N` and `mldt merge`.

Shard I of N takes every N-th task of the set in task-id order, starting with the I-th (after
`--limit`; evaluate.shard_tasks), so the shards are disjoint, cover the set, and mix easy and hard tasks alike. Each shard
is an ordinary resumable run whose manifest says `"shard": "I/N"`. `mldt merge OUT SHARD_DIR...`
checks that the shards are the N parts of one run (same settings, model, planner; each part once;
every task once) and writes OUT: the manifest without the shard, and every record, in task-id order.
A record depends only on its task (decoding is greedy, each call is seeded), so OUT holds the same
records as one unsharded run (`evaluate.comparable`), and `mldt eval` with the same settings resumes it
with nothing left to do.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Sequence

import evaluate
from evaluate import MANIFEST, RECORDS, RunError
import metrics


def merge(out_dir: Path, shard_dirs: Sequence[Path]) -> list[dict]:
    """Merge the run directories of the N shards of one run into `out_dir`; its records."""
    if (out_dir / MANIFEST).exists() or (out_dir / RECORDS).exists():
        raise RunError(f"{out_dir} holds a run already; merge into a new directory")
    loaded = [(Path(d), *evaluate.load_run(d)) for d in shard_dirs]
    parts, first = {}, None
    for run_dir, manifest, records in loaded:
        shard = manifest["settings"].get("shard")
        if shard is None:
            raise RunError(f"{run_dir} is not a shard (its manifest has no settings.shard)")
        part, count = evaluate.parse_shard(shard)
        whole = {**manifest, "settings": {k: v for k, v in manifest["settings"].items() if k != "shard"}}
        if first is None:
            first = whole
        elif differences := evaluate.manifest_differences(first, whole):
            raise RunError(f"{run_dir} is a shard of another run than {loaded[0][0]}:\n  " + "\n  ".join(differences))
        if parts and count != next(iter(parts.values()))[1]:
            raise RunError(f"{run_dir} is shard {shard}, of another split than {loaded[0][0]} "
                           f"({loaded[0][1]['settings']['shard']}): give each of the N shards of the run once")
        if part in parts:
            raise RunError(f"{run_dir} and {parts[part][0]} are both shard {shard}")
        parts[part] = (run_dir, count, records)
    if set(parts) != set(range(1, count + 1)):
        found = ", ".join(f"{p}/{count}" for p in sorted(parts))
        raise RunError(f"the shards given are {found}: give each of the N shards of the run once")
    records, seen = [], {}
    for run_dir, _, shard_records in parts.values():
        for record in shard_records:
            if record["task_id"] in seen:
                raise RunError(f"task {record['task_id']} is in both {seen[record['task_id']]} and {run_dir}")
            seen[record["task_id"]] = run_dir
            records.append(record)
    records.sort(key=lambda record: record["task_id"])
    out_dir.mkdir(parents=True, exist_ok=True)
    evaluate.write_atomic(out_dir / RECORDS, "".join(evaluate.canonical_json(r) + "\n" for r in records).encode())
    evaluate.write_json_atomic(out_dir / MANIFEST, first)     # last: a merge cut short leaves no run
    return records


def register(subparsers) -> None:
    p = subparsers.add_parser("merge", help="merge the run directories of the shards of one run (eval --shard)",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path, help="the new run directory")
    p.add_argument("shards", type=Path, nargs="+", help="the shards' run directories (eval --shard I/N --run DIR)")
    p.set_defaults(run=cmd_merge)


def cmd_merge(args) -> int:
    try:
        records = merge(args.out, args.shards)
    except (RunError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(metrics.summary_line(f"merged {len(args.shards)} shards", records) + f"\n  records: {args.out / RECORDS}")
    return 0
