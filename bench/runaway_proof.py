"""Does the runaway stop (backends/runaway.py) ever change a task's outcome? Checked on every shipped run.

    .venv/bin/python bench/runaway_proof.py [--rule loop-v2] [--runs NAME ...] [--rules-now]

Every shipped run (data/transcripts/<run>/<set>.manifest.json) is replayed task by task twice through
the same planner and executor: once as shipped, once with every completion cut where the rule first
sees a loop under `--rule` (default runaway.RULE; what a live run with the rule on would have
received, since decoding is greedy). A run made with the stop on already holds its own rule's cuts, so
for it the check compares `--rule` with the run's rule. A task
none of whose completions the rule cuts is the same by construction; every other one is compared on
success, executability, the failing step, its error type, goal-condition recall and the unmet goal
conditions. A cut that makes the planner ask for a completion the transcript lacks is counted apart
(`missing`): its outcome cannot be checked without the model. Writes results/bench/runaway-RULE.json and
prints "N of N identical" over the tasks the rule touches, and over the completions that ran to their
token cap. Each run is scored (and its decided check made) under the rule options its manifest
records (evaluate.run_rules); `--rules-now` uses today's defaults instead (runaway-RULE-now.json).
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import datagen  # noqa: E402
import evaluate  # noqa: E402
from backends import llm  # noqa: E402
import reproduce  # noqa: E402
from backends import runaway  # noqa: E402
import sim  # noqa: E402

OUT = evaluate.ROOT / "results" / "bench"
OUTCOME = ("success", "executable", "failed_step", "error_type", "gcr", "unmet")


class LoopCut:
    """Answers as `inner` does, with each text cut where the runaway rule first fires."""

    def __init__(self, inner, rule: str):
        self.inner, self.rule = inner, rule

    def complete(self, prompt, max_tokens, stop=(), grammar=None, until=None):
        done = self.inner.complete(prompt, max_tokens, stop=stop, grammar=grammar, until=until)
        text, was_cut = runaway.cut(done.text, self.rule)
        return replace(done, text=text, finish_reason="loop") if was_cut else done

    def __getattr__(self, name):
        return getattr(self.inner, name)


def check_run(manifest: dict, transcript: Path, dataset: str, rule: str, rules_now: bool = False) -> dict:
    settings = manifest["settings"]
    rules, options = evaluate.run_rules(settings)
    if rules_now:
        options = sorted(sim.DEFAULT_OPTIONS[rules])
        settings = {**settings, "rule_options": options}
    planner = reproduce.manifest_planner({**manifest, "settings": settings})
    shipped = reproduce.replay_backend(transcript, manifest["backend"])
    counts = {"tasks": 0, "touched": 0, "identical": 0, "differ": [], "missing": [], "not_replayed": [],
              "capped": set(), "capped_cut": set(), "cut": {}, "chars": 0, "chars_saved": 0}
    for task in datagen.load_tasks(dataset)[: settings.get("limit")]:
        counts["tasks"] += 1
        try:
            full = evaluate.run_task(task, planner, shipped, rules, options)
        except llm.TranscriptMissing:         # under other rules than the row's: a cut that now goes on
            counts["not_replayed"].append(task.task_id)
            continue
        # a cut that removes nothing changes nothing (a row run with the stop on holds its rule's cuts)
        ends = [end if (end := runaway.loop_end(o["text"] or "", rule)) != len(o["text"] or "") else None
                for o in full["outputs"]]
        for output, end in zip(full["outputs"], ends):
            text = output["text"] or ""
            counts["chars"] += len(text)
            counts["chars_saved"] += len(text) - end if end is not None else 0
            if end is not None:
                stored = shipped.store.get(output["key"]) or {}      # None: a re-cut under --rules-now
                counts["cut"][output["key"]] = (stored.get("seconds", 0.0), 1 - end / len(text))
            if output["finish_reason"] == "length":
                counts["capped"].add(output["key"])
                if end is not None:
                    counts["capped_cut"].add(output["key"])
        if all(end is None for end in ends):
            continue
        counts["touched"] += 1
        try:
            short = evaluate.run_task(task, planner, LoopCut(shipped, rule), rules, options)
        except llm.TranscriptMissing:
            counts["missing"].append(task.task_id)
            continue
        same = all(full[field] == short[field] for field in OUTCOME)
        counts["identical"] += same
        if not same:
            counts["differ"].append({"task": task.task_id, **{f: [full[f], short[f]] for f in OUTCOME
                                                              if full[f] != short[f]}})
    return counts


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rule", default=runaway.RULE, choices=sorted(runaway.RULES),
                        help=f"the runaway rule to check (default {runaway.RULE})")
    parser.add_argument("--runs", nargs="*", help="shipped run names (default: all)")
    parser.add_argument("--rules-now", action="store_true", help="score under today's rule defaults")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    rows, total = {}, {"touched": 0, "identical": 0, "missing": 0, "differ": 0, "not_replayed": 0}
    capped, capped_cut, cut = set(), set(), {}
    for name, dataset, manifest, transcript in reproduce.shipped_runs():
        if args.runs and name not in args.runs:
            continue
        counts = check_run(manifest, transcript, dataset, args.rule, args.rules_now)
        capped |= counts["capped"]
        capped_cut |= counts["capped_cut"]
        cut.update(counts.pop("cut"))
        counts["capped"], counts["capped_cut"] = len(counts["capped"]), len(counts["capped_cut"])
        rows[f"{name}/{dataset}"] = counts
        for field in total:
            value = counts[field]
            total[field] += len(value) if isinstance(value, list) else value
        print(f"{name}/{dataset}: {counts['identical']} of {counts['touched']} touched tasks identical, "
              f"{len(counts['missing'])} need a new call; {counts['capped_cut']} of {counts['capped']} capped "
              f"completions cut", file=sys.stderr)
    checked = total["touched"] - total["missing"]
    # which outcome fields the differing tasks differ in (success, executable, ..., gcr, unmet)
    total["differ_by_field"] = {field: sum(field in d for counts in rows.values() for d in counts["differ"])
                                for field in OUTCOME}
    # model time of the completions the rule cuts, and the share of it after the cut (by characters:
    # a lower bound, since the text after the cut sits at the longest, slowest contexts)
    total.update(capped=len(capped), capped_cut=len(capped_cut), completions_cut=len(cut),
                 model_hours_cut=round(sum(s for s, _ in cut.values()) / 3600, 2),
                 model_hours_after_cut=round(sum(s * share for s, share in cut.values()) / 3600, 2))
    print(f"runaway rule {args.rule}: {total['identical']} of {checked} tasks identical in outcome "
          f"({total['touched']} tasks touched, {total['missing']} need completions the transcripts lack; "
          f"{total['not_replayed']} tasks not replayed in full under these rules); "
          f"the rule cuts {total['capped_cut']} of {total['capped']} completions that ran to their cap" +
          ("" if args.rules_now else    # re-cut completions have no stored time of their own
           f"; the {total['completions_cut']} completions it cuts took {total['model_hours_cut']} model-hours, "
           f"at least {total['model_hours_after_cut']} of them after the cut"))
    out = OUT / (f"runaway-{args.rule}" + ("-now" if args.rules_now else "") + ".json")
    evaluate.write_json_atomic(out, {"rule": args.rule, **runaway.constants(args.rule)._asdict(),
                                     "total": total, "runs": rows,
                                     "command": f"python bench/runaway_proof.py --rule {args.rule}" +
                                                (" --rules-now" if args.rules_now else ""),
                                     "seconds": round(time.perf_counter() - started, 1)})
    return 0 if total["differ"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
