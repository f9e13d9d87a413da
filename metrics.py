"""The metrics of task records (evaluate.py's): the one place that runs, grading and the report share.

Metrics follow the paper's `interactive_evaluation.py`: SR = successes / tasks, Exe = executable /
tasks, where an empty plan is executable (and unsuccessful) and a plan that reaches the goal early
stops there. Pooled numbers are over all records given (all four sets: 400 tasks, multiples of 0.25).
Beyond the paper: goal-condition recall (micro-averaged, as the Embodied Agent Interface does), the
error breakdown, SR by min-step bins, and mean LLM calls, tokens and seconds per task.
"""
from __future__ import annotations

import math
from typing import Sequence

# Figure 7 bins over min-steps (lower bound inclusive). The paper bins action steps too; these edges
# cover our four sets: the three LID-like sets mostly below 40, LongTasks above 60 by construction.
MIN_STEP_BINS = (0, 10, 20, 30, 40, 60, 80, 100)


def percent(part: int, whole: int) -> float:
    return 100.0 * part / whole if whole else float("nan")


def metrics(records: Sequence[dict]) -> dict:
    """SR and Exe (percent, the paper's definitions), goal-condition recall (micro and per-task mean),
    the error breakdown (tasks per error type), runaway tasks (a completion that ran to its token cap,
    finish_reason "length"), loop-stopped tasks (a completion the runaway stop ended, "loop"), executable tasks whose plan is empty, and means of calls, tokens and
    seconds per task."""
    n = len(records)
    met = sum(min(m, r) for rec in records for m, r in rec["goal_status"].values())
    required = sum(r for rec in records for _, r in rec["goal_status"].values())
    errors: dict[str, int] = {}
    for rec in records:
        if not rec["executable"]:
            errors[rec["error_type"] or "unknown"] = errors.get(rec["error_type"] or "unknown", 0) + 1
    mean = (lambda key: sum(float(rec.get(key) or 0) for rec in records) / n) if n else (lambda key: float("nan"))
    return {"n": n, "success": sum(bool(r["success"]) for r in records),
            "executable": sum(bool(r["executable"]) for r in records),
            "sr": percent(sum(bool(r["success"]) for r in records), n),
            "exe": percent(sum(bool(r["executable"]) for r in records), n),
            "gcr": percent(met, required) if required else float("nan"),
            "gcr_mean": 100.0 * mean("gcr") if n else float("nan"),
            "errors": dict(sorted(errors.items())),
            "runaway": sum(any(o.get("finish_reason") == "length" for o in r.get("outputs", [])) for r in records),
            "loops": sum(any(o.get("finish_reason") == "loop" for o in r.get("outputs", [])) for r in records),
            "name_mismatches": sum(bool(r.get("name_mismatches")) for r in records),
            "empty_plans": sum(bool(r["executable"]) and r.get("plan") == [] for r in records),
            "calls": mean("calls"), "tokens_in": mean("tokens_in"), "tokens_out": mean("tokens_out"),
            "seconds": mean("seconds"), "llm_seconds": mean("llm_seconds"),
            "kit_seconds": mean("kit_seconds")}


def bin_label(low: int, high: int | None) -> str:
    return f"{low}+" if high is None else f"{low}-{high - 1}"


def min_step_bins(records: Sequence[dict], edges: Sequence[int] = MIN_STEP_BINS) -> list[tuple[str, int, list[dict]]]:
    """(label, lower bound, records) per min-step bin (`edges` are inclusive lower bounds), empty
    bins left out: the one binning of evaluation (Figure 7) and grading."""
    bins = []
    for i, low in enumerate(edges):
        high = edges[i + 1] if i + 1 < len(edges) else None
        inside = [r for r in records if r["min_steps"] >= low and (high is None or r["min_steps"] < high)]
        if inside:
            bins.append((bin_label(low, high), low, inside))
    return bins


def sr_by_min_steps(records: Sequence[dict], edges: Sequence[int] = MIN_STEP_BINS) -> list[dict]:
    """SR per min-step bin; empty bins are left out."""
    return [{"bin": label, "low": low, "n": len(inside),
             "sr": percent(sum(bool(r["success"]) for r in inside), len(inside))}
            for label, low, inside in min_step_bins(records, edges)]


def fmt(value: float, digits: int = 2) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


# Error types that are not the plan's but the planner's (plugins.py): the summary names them.
PLANNER_FAULTS = {"planner_error": "planner error", "timeout": "timeout"}


def summary_line(label: str, records: Sequence[dict]) -> str:
    m = metrics(records)
    faults = [f"{m['errors'][t]} {name}{'s' if m['errors'][t] > 1 else ''}"
              for t, name in PLANNER_FAULTS.items() if m["errors"].get(t)]
    return (f"{label}: SR {fmt(m['sr'])} %, Exe {fmt(m['exe'])} %, GCR {fmt(m['gcr'])} % "
            f"over {m['n']} tasks; {fmt(m['calls'])} calls, {fmt(m['seconds'], 2)} s per task"
            + (f"; {', '.join(faults)} (see each record's message)" if faults else ""))
