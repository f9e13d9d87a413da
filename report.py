"""The report: the metrics of task records, gathered runs, and the tables (Markdown + CSV) built from them.

Everything is computed from run directories (evaluate.py records) and, for Table 1, from the tasks
themselves; the paper's numbers come from data/paper.json and are always labelled as the paper's.
Where the paper gives a result only as a figure (per-set SR, SR by steps, the ablations), the report
shows ours alone and says so. Same runs in, same bytes out (timings aside, which are measurements).
The figures and report.html are drawn by pages.py from what `figure_rows` gives it.

Metrics follow the paper's `interactive_evaluation.py`: SR = successes / tasks, Exe = executable /
tasks, where an empty plan is executable (and unsuccessful) and a plan that reaches the goal early
stops there. Pooled numbers are over all records given (all four sets: 400 tasks, multiples of 0.25).
Beyond the paper: goal-condition recall (micro-averaged, as the Embodied Agent Interface does), the
error breakdown, SR by min-step bins, and mean LLM calls, tokens and seconds per task. Runs (`mldt
eval`) and grading use these same metrics.

`build_report(run_dirs, out_dir, tasks_by_dataset=None) -> Path` writes everything into `out_dir`
(default results/report/) and returns the path of report.html.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
import sys
from pathlib import Path
from typing import Callable, Sequence

import datagen
import evaluate
import fetch
import pages
import sim
from evaluate import DATASETS
from kit import DATA_DIR, DATASET_NAMES, LLM_METHODS, RESULTS_DIR, ROOT
from pages import visible

REPORT_DIR = RESULTS_DIR / "report"
PAPER_FILE = DATA_DIR / "paper.json"
METHOD_ORDER = ("oracle",) + LLM_METHODS       # rows: the upper bound first, then the paper's methods
NO_MODEL = "no model"
HEAD = ["method", "model", "configuration"]
ONLY_A_FIGURE = ("The paper gives these results only as a figure, without numbers; "
                 "only the kit's values are shown.")


def load_paper(path: str | os.PathLike = PAPER_FILE) -> dict:
    return json.loads(Path(path).read_text(encoding="utf-8"))


# ----------------------------------------------------------------------------- the metrics of records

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


def bin_labels(edges: Sequence[int] = MIN_STEP_BINS) -> list[str]:
    """Every min-step bin's label, in order."""
    return [bin_label(low, edges[i + 1] if i + 1 < len(edges) else None) for i, low in enumerate(edges)]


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


# ----------------------------------------------------------------------------- gathering runs

def config_label(manifest: dict) -> str:
    """What a run's numbers belong to apart from method and dataset: model, adapter, demos, grammar."""
    backend, settings = manifest["backend"], manifest["settings"]
    if backend.get("kind") in (None, "none"):
        return NO_MODEL
    model = Path(str(backend.get("model") or settings.get("model") or backend.get("kind"))).name
    model = model[:-5] if model.endswith(".gguf") else model
    parts = [model]
    if backend.get("adapter") or settings.get("adapter"):
        parts.append("+" + Path(str(backend.get("adapter") or settings.get("adapter"))).stem)
    parts.append(f"N={settings.get('demos', 0)}")
    if settings.get("grammar"):
        parts.append("grammar")
    rules, options = evaluate.run_rules(settings)
    if rules != "mldt":
        parts.append(f"rules={rules}")
    defaults = sim.DEFAULT_OPTIONS[rules]          # a row scored under older rules says so (docs/protocol-fidelity.md)
    parts += [f"without {name}" for name in sorted(defaults - set(options))]
    parts += [f"with {name}" for name in sorted(set(options) - defaults)]
    return ", ".join(parts)


# A run's settings that say which part of a row it is, not what the row is (row_identity).
PART_OF_A_ROW = ("dataset", "split", "tasks", "limit", "dataset_sha256", "shard", "model", "adapter")


def row_identity(manifest: dict) -> dict:
    """Everything of a run that can change its answers or outcomes: the backend's identity (kind, model
    and adapter sha256s, every setting, the runaway stop), the planner's settings (a plugin's name and
    source sha256 among them) and the rule options. Two runs are one row only where these agree."""
    rules, options = evaluate.run_rules(manifest["settings"])
    settings = {k: v for k, v in manifest["settings"].items() if k not in PART_OF_A_ROW}
    return {"backend": manifest["backend"], "planner": manifest["planner"],
            "settings": {**settings, "rules": rules, "rule_options": options}}


def _shown_value(value) -> str:
    text = "none" if value in (None, "") else value if isinstance(value, str) else json.dumps(value)
    return text[:8] if len(text) == 64 and text.isalnum() else text[:24]    # a sha256: its first 8 digits


def _flat(value, prefix: str = "") -> dict:
    if not isinstance(value, dict) or not value:
        return {prefix[:-1]: value}
    return {k: v for key in value for k, v in _flat(value[key], f"{prefix}{key}.").items()}


def differing_labels(identities: Sequence[dict]) -> list[str]:
    """For runs that share a label but are not one row, what tells each apart: as few of the fields
    whose values differ among them as make every label distinct, as `name value` (each time the field
    that splits the most, the backend's kind first among equals)."""
    flat = [_flat(identity) for identity in identities]
    value = lambda f, k: _shown_value(f.get(k))                                # noqa: E731
    fields = sorted({k for f in flat for k in f if len({value(g, k) for g in flat}) > 1},
                    key=lambda k: (k != "backend.kind", k))
    chosen: list[str] = []
    while fields and len({tuple(value(f, k) for k in chosen) for f in flat}) < len(flat):
        best = max(fields, key=lambda k: len({tuple(value(f, c) for c in chosen + [k]) for f in flat}))
        chosen.append(best)
        fields.remove(best)
    return [", ".join(f"{k.rsplit('.', 1)[-1]} {value(f, k)}" for k in chosen) for f in flat]


def run_tasks(dataset: str) -> list:
    """The tasks a run's records are checked against (gather's default): the kit's test set."""
    return datagen.load_tasks(dataset)


def gather(run_dirs: Sequence[str | os.PathLike], load: Callable[[str], Sequence] | None = None) -> dict:
    """{(method, config): {dataset: {"records", "manifest", "dir"}}}; where two run directories hold
    the same cell of one row (row_identity), the one with more records wins (a note says so). Two adapters
    of one file name (a retrained one kept elsewhere) are told apart by their sha256's first 8 digits
    in the label, and runs that share a label but not a row by what differs (differing_labels); so a
    row's label depends on which other runs are gathered with it, and no run is ever dropped for another.
    Every record is checked against its set as `load` gives it, and its outcome executed again from its
    plan (evaluate.load_run): a record's own success, Exe or GCR never counts."""
    runs, adapters = [], {}
    for run_dir in run_dirs:
        manifest, records = evaluate.load_run(run_dir, load or run_tasks)
        key = (manifest["planner"]["name"], config_label(manifest))
        sha = manifest["backend"].get("adapter_sha256")
        runs.append([run_dir, manifest, records, key, sha])
        if sha:
            adapters.setdefault(key, set()).add(sha)
    rows: dict = {}
    for run in runs:
        if run[4] and len(adapters[run[3]]) > 1:
            run[3] = (run[3][0], f"{run[3][1]}, adapter {run[4][:8]}")
        rows.setdefault(run[3], {}).setdefault(evaluate.canonical_json(row_identity(run[1])), row_identity(run[1]))
    for key, identities in rows.items():
        if len(identities) > 1:
            rows[key] = dict(zip(identities, differing_labels(list(identities.values()))))
    cells: dict = {}
    for run_dir, manifest, records, key, sha in runs:
        dataset = manifest["settings"].get("dataset") or (records[0]["dataset"] if records else "?")
        if len(rows[key]) > 1:
            key = (key[0], f"{key[1]}, {rows[key][evaluate.canonical_json(row_identity(manifest))]}")
        old = cells.setdefault(key, {}).get(dataset)
        if old is not None:
            keep = old if len(old["records"]) >= len(records) else None
            print(f"note: {key[0]} / {key[1]} / {dataset} is in both {old['dir']} and {run_dir}; "
                  f"using {(old['dir'] if keep else run_dir)}", file=sys.stderr)
            if keep:
                continue
        cells[key][dataset] = {"records": records, "manifest": manifest, "dir": Path(run_dir)}
    return cells


def model_of(key) -> str:
    """The model file (without .gguf) a row ran, the first part of its configuration."""
    return key[1].split(", ")[0]


def model_label(model: str) -> str:
    """A model file as rows name it: the registry's family and size ("Gemma 3 270M"), else the file."""
    known = fetch.registered(model)
    return known.label if known else ("-" if model == NO_MODEL else model)


def ordered_keys(cells: dict) -> list[tuple[str, str]]:
    """Rows by method, then by model size (the smaller model first), then configuration; so each
    method's rows of the two models stand side by side."""
    rank = {m: i for i, m in enumerate(METHOD_ORDER)}
    return sorted(cells, key=lambda k: (rank.get(k[0], len(rank)), k[0], ordered_model(model_of(k)), k[1]))


def ordered_model(model: str) -> tuple:
    """Known models by size, then other files by name."""
    known = fetch.registered(model)
    return (known.params_m, "") if known else (math.inf, model)


def row_head(key) -> list[str]:
    """The first cells of a row of every table: method, model (family and size), configuration."""
    return [key[0], model_label(model_of(key)), key[1]]


def pooled(cells: dict, key, datasets: Sequence[str] = DATASETS) -> list[dict]:
    return [r for d in datasets if d in cells[key] for r in cells[key][d]["records"]]


def row_names(key) -> dict:
    """A row's key and how its model is named and ranked (pages.py's figure rows start with these)."""
    model = model_of(key)
    return {"key": key, "model": None if model == NO_MODEL else model, "model_label": model_label(model),
            "model_rank": ordered_model(model)}


def dataset_sr(cells: dict, key) -> list:
    return [metrics(cells[key][d]["records"])["sr"] if d in cells[key] and cells[key][d]["records"] else None
            for d in DATASETS]


def figure_rows(cells: dict) -> list[dict]:
    """Every row as the figures draw it (pages.py), in table order: its names (row_names), tasks, pooled
    SR, SR per test set and per min-step bin, and whether it is of the paper's Table-3 setting."""
    table3 = set(table3_keys(cells))
    rows = []
    for key in ordered_keys(cells):
        records = pooled(cells, key)
        rows.append(row_names(key) | {"tasks": len(records), "sr": metrics(records)["sr"],
                                      "by_set": dataset_sr(cells, key), "demos_only": key in table3,
                                      "by_bin": {b["bin"]: b for b in sr_by_min_steps(records)}})
    return rows


# ----------------------------------------------------------------------------- Table 1 (datasets)

def dataset_stats(tasks: Sequence) -> dict:
    """The paper's Table-1 columns (datagen.table1_row: its complexity_calculation definitions),
    averaged over tasks, with the task count and the min-steps range."""
    goals, steps, objects, variety = datagen.table1_row(tasks) if tasks else [float("nan")] * 4
    return {"tasks": len(tasks), "goals number": goals, "action step": steps,
            "objects number": objects, "objects variety": variety,
            "min steps range": (f"{min(t.min_steps for t in tasks)}-{max(t.min_steps for t in tasks)}"
                                if tasks else "-")}


def table1(tasks_by_dataset: dict, paper: dict) -> tuple[list[str], list[list[str]]]:
    columns = paper["table1"]["columns"]
    header = ["dataset", "tasks", "min-steps range"] + [f"{c} (ours)" for c in columns] \
        + [f"{c} (paper)" for c in columns]
    rows = []
    for dataset in DATASETS:
        paper_row = paper["table1"]["rows"].get(dataset, [None] * len(columns))
        tasks = tasks_by_dataset.get(dataset)
        stats = dataset_stats(tasks) if tasks else None
        rows.append([DATASET_NAMES[dataset], str(stats["tasks"]) if stats else "-",
                     stats["min steps range"] if stats else "-"]
                    + [fmt(stats[c]) if stats else "-" for c in columns] + [fmt(v) for v in paper_row])
    return header, rows


# ----------------------------------------------------------------------------- result tables

def sr_exe(records: Sequence[dict]) -> str:
    if not records:
        return "-"
    m = metrics(records)
    return f"{fmt(m['sr'])} / {fmt(m['exe'])}"


def coverage_note(cells: dict, key) -> str:
    have = [d for d in DATASETS if d in cells[key]]
    n = sum(len(cells[key][d]["records"]) for d in have)
    return "" if len(have) == 4 and n == 400 else f" ({n} task{'' if n == 1 else 's'}, {len(have)}/4 sets)"


def table2(cells: dict, paper: dict) -> tuple[list[str], list[list[str]]]:
    """SR / Exe pooled over the four sets per method and configuration, the paper's Table 2 beside."""
    header = HEAD + ["SR / Exe (ours, pooled)"] \
        + [f"{m} (paper, fine-tuned)" for m in paper["table2"]["models"]]
    rows = []
    for key in ordered_keys(cells):
        paper_row = paper["table2"]["rows"].get(key[0])
        rows.append(row_head(key) + [sr_exe(pooled(cells, key)) + coverage_note(cells, key)]
                    + ([f"{fmt(s)} / {fmt(e)}" for s, e in paper_row] if paper_row
                       else ["-"] * len(paper["table2"]["models"])))
    return header, rows


def table3_keys(cells: dict) -> list:
    """The rows of the paper's Table-3 setting: retrieved demos, no adapter."""
    def setting(key):
        return next(iter(cells[key].values()))["manifest"]["settings"]
    return [k for k in ordered_keys(cells)
            if setting(k).get("demos") and not setting(k).get("adapter") and k[0] != "oracle"]


def table3(cells: dict, paper: dict) -> tuple[list[str], list[list[str]]]:
    """Runs with retrieved demos and no adapter (the paper's Table-3 setting) beside GPT-3.5/GPT-4."""
    header = HEAD + ["SR / Exe all sets (ours)", "SR / Exe LongTasks (ours)"] \
        + [f"{c} (paper)" for c in paper["table3"]["columns"]]
    rows = []
    for key in table3_keys(cells):
        paper_row = paper["table3"]["rows"].get(key[0])
        rows.append(row_head(key) + [sr_exe(pooled(cells, key)) + coverage_note(cells, key),
                     sr_exe(cells[key].get("longtasks", {}).get("records", []))]
                    + ([f"{fmt(s)} / {fmt(e)}" for s, e in paper_row] if paper_row
                       else ["-"] * len(paper["table3"]["columns"])))
    return header, rows


def per_dataset_table(cells: dict) -> tuple[list[str], list[list[str]]]:
    header = HEAD + [f"{DATASET_NAMES[d]} SR / Exe" for d in DATASETS]
    rows = [row_head(k) + [sr_exe(cells[k].get(d, {}).get("records", [])) for d in DATASETS]
            for k in ordered_keys(cells)]
    return header, rows


def error_types(cells: dict) -> list[str]:
    return sorted({e for k in cells for e in metrics(pooled(cells, k))["errors"]})


def error_table(cells: dict) -> tuple[list[str], list[list[str]]]:
    """Share of tasks (percent, pooled) that ended on each error type; executable = no error."""
    types = error_types(cells)
    header = (HEAD + ["tasks", "executable %", "empty plan %", "runaway %", "loop-stopped %",
               "name mismatch (tasks)"] + [f"{t} %" for t in types])
    rows = []
    for key in ordered_keys(cells):
        m = metrics(pooled(cells, key))
        rows.append(row_head(key) + [str(m["n"]), fmt(m["exe"]),
                     fmt(percent(m["empty_plans"], m["n"])), fmt(percent(m["runaway"], m["n"])),
                     fmt(percent(m["loops"], m["n"])), str(m["name_mismatches"])]
                    + [fmt(percent(m["errors"].get(t, 0), m["n"])) for t in types])
    return header, rows


def cost_table(cells: dict) -> tuple[list[str], list[list[str]]]:
    header = HEAD + ["tasks", "SR %", "GCR % (micro)", "GCR % (task mean)",
              "LLM calls", "tokens in", "tokens out", "seconds", "model seconds", "kit seconds"]
    rows = []
    for key in ordered_keys(cells):
        m = metrics(pooled(cells, key))
        rows.append(row_head(key) + [str(m["n"]), fmt(m["sr"]), fmt(m["gcr"]), fmt(m["gcr_mean"]),
                     fmt(m["calls"]), fmt(m["tokens_in"], 0), fmt(m["tokens_out"], 0),
                     fmt(m["seconds"], 3), fmt(m["llm_seconds"], 3), fmt(m["kit_seconds"], 3)])
    return header, rows


def steps_table(cells: dict) -> tuple[list[str], list[list[str]]]:
    bins = bin_labels()
    header = HEAD + [f"SR % steps {b}" for b in bins]
    rows = []
    for key in ordered_keys(cells):
        found = {b["bin"]: b for b in sr_by_min_steps(pooled(cells, key))}
        rows.append(row_head(key) + [f"{fmt(found[b]['sr'])} (n={found[b]['n']})" if b in found else "-"
                                        for b in bins])
    return header, rows


# ----------------------------------------------------------------------------- the README's table

README_TABLE = "readme_table.md"
README_HEAD = ["model", "method", "configuration", "tasks", "SR %", "Exe %"]


def is_tuned(config: str) -> bool:
    """Whether a configuration (config_label) runs a LoRA adapter: it names one with +."""
    return any(p.startswith("+") for p in config.split(", ")[1:])


def readme_config(config: str) -> str:
    """A configuration (config_label) in words: tuning and demos first, then anything else it names."""
    parts = config.split(", ")
    if parts[0] == NO_MODEL:
        return "no model (the upper bound)"
    tuned = is_tuned(config)
    demos = next((p[2:] for p in parts[1:] if p.startswith("N=")), "0")
    said = "no demos" if demos == "0" else f"N={demos} demos"
    rest = [p for p in parts[1:] if not p.startswith(("+", "N="))]
    return ", ".join((["its LoRA adapter", said] if tuned else [said, "no tuning"]) + rest)


def readme_table(cells: dict) -> tuple[list[str], list[list[str]]]:
    """SR and Exe pooled, one row per row of the report: by model (the smaller first), the rows with demos
    before the fine-tuned ones, then by method; the README's results table."""
    rank = {m: i for i, m in enumerate(METHOD_ORDER)}
    keys = sorted(cells, key=lambda k: (model_of(k) != NO_MODEL, ordered_model(model_of(k)), is_tuned(k[1]),
                                        rank.get(k[0], len(rank)), k[0], k[1]))
    rows = []
    for key in keys:
        m = metrics(pooled(cells, key))
        rows.append([model_label(model_of(key)), pages.method_label(key[0]), readme_config(key[1]), str(m["n"]),
                     fmt(m["sr"]), fmt(m["exe"])])
    return README_HEAD, rows


# ----------------------------------------------------------------------------- the paper's claims

BASELINES = ("embodied", "react")
LOW_SR = 5.0        # claim 3: a baseline "almost fails" on LongTasks below this SR (%)
KEEPS = 0.5         # claim 3: MLDT "holds" there if it keeps at least this share of its pooled SR
CLAIMS_NOTE = (f"Every number is SR (%) of a fine-tuned row (its model's own adapter, no demos) on all 400 "
               f"tasks. Claim 1's large margin is the paper's smallest lead over the better baseline (its "
               f"Table 2); claim 3: a baseline below {LOW_SR:g} % SR on LongTasks almost fails, and MLDT holds "
               f"if it keeps at least {KEEPS:.0%} of its pooled SR there; claim 5: the weaker model is the one "
               f"whose better baseline scores lower.")


def tuned_scores(cells: dict) -> dict[str, dict[str, tuple[float, float]]]:
    """{model: {method: (pooled SR, LongTasks SR)}} of each model's fine-tuned rows without demos that
    cover all 400 tasks. A method with two such rows on one model (two adapters) has neither, as a
    claim needs one row each."""
    found: dict[str, dict[str, list]] = {}
    for key in ordered_keys(cells):
        if is_tuned(key[1]) and "N=0" in key[1].split(", ") and not coverage_note(cells, key):
            found.setdefault(model_of(key), {}).setdefault(key[0], []).append(key)

    def scores(key) -> tuple[float, float]:
        return metrics(pooled(cells, key))["sr"], metrics(cells[key]["longtasks"]["records"])["sr"]
    return {model: {m: scores(keys[0]) for m, keys in rows.items() if len(keys) == 1}
            for model, rows in found.items()}


def paper_smallest_lead(paper: dict) -> float:
    table = paper["table2"]["rows"]
    return min(m[0] - max(e[0], r[0]) for m, e, r in zip(table["mldt"], table["embodied"], table["react"]))


def claim_cells(scores: dict, methods: Sequence[str], judge: Callable) -> tuple[str, str]:
    """A claim's numbers and verdict for one model (`scores`: its tuned_scores), or why it is not
    measured."""
    missing = [pages.method_label(m) for m in methods if m not in scores]
    if missing:
        return "-", f"not measured: no fine-tuned {', '.join(missing)} row on all 400 tasks"
    return judge({m: scores[m][0] for m in methods}, {m: scores[m][1] for m in methods})


def judge_margin(smallest: float) -> Callable:
    def judge(sr: dict, _long: dict) -> tuple[str, str]:
        lead = sr["mldt"] - max(sr["embodied"], sr["react"])
        numbers = f"MLDT {fmt(sr['mldt'])}, Embodied {fmt(sr['embodied'])}, ReAct {fmt(sr['react'])}"
        if lead <= 0:
            return numbers, "does not hold"
        return numbers, ("holds" if lead >= smallest else f"the order holds; the lead, {fmt(lead)} points, "
                                                          f"is below the paper's smallest, {fmt(smallest)}")
    return judge


def judge_embodied(sr: dict, _long: dict) -> tuple[str, str]:
    return (f"Embodied {fmt(sr['embodied'])}, ReAct {fmt(sr['react'])}",
            "holds" if sr["embodied"] > sr["react"] else "does not hold")


def judge_long(sr: dict, long: dict) -> tuple[str, str]:
    numbers = (f"LongTasks: MLDT {fmt(long['mldt'])} (pooled {fmt(sr['mldt'])}), Embodied "
               f"{fmt(long['embodied'])}, ReAct {fmt(long['react'])}")
    fail = all(long[m] < LOW_SR for m in BASELINES)
    holds = long["mldt"] > 0 and long["mldt"] >= KEEPS * sr["mldt"]
    return numbers, ("holds" if fail and holds else "the baselines fail, but MLDT does not hold" if fail
                     else "does not hold: a baseline does not fail")


def judge_ablations(sr: dict, _long: dict) -> tuple[str, str]:
    numbers = f"MLDT {fmt(sr['mldt'])}, MLDT-goal {fmt(sr['mldt-goal'])}, MLDT-task {fmt(sr['mldt-task'])}"
    above = sr["mldt"] > max(sr["mldt-goal"], sr["mldt-task"])
    goal_more = sr["mldt-goal"] < sr["mldt-task"]
    return numbers, ("holds" if above and goal_more else
                     "MLDT is above both, but removing the goal level costs no more than removing the task level"
                     if above else "does not hold: an ablation reaches MLDT")


def claim_gain_by_strength(by_model: dict) -> list[str]:
    """Claim 5 across the models (tuned_scores) that have all three rows: MLDT's lead over its better
    baseline, the models from the weakest (the lower better baseline) up; it holds if the lead shrinks
    at each step."""
    gains = []
    for model, scores in by_model.items():
        if all(m in scores for m in ("mldt",) + BASELINES):
            best = max(scores[m][0] for m in BASELINES)
            gains.append((best, scores["mldt"][0] - best, model_label(model)))
    gains.sort()
    numbers = "; ".join(f"{label}: MLDT +{fmt(gain)} over the better baseline's {fmt(best)}"
                        for best, gain, label in gains) or "-"
    if len(gains) < 2:
        return ["all models", numbers, "not measured: needs two models with fine-tuned MLDT, Embodied and ReAct rows"]
    shrinks = all(a[1] > b[1] for a, b in zip(gains, gains[1:]))
    return ["all models", numbers, "holds" if shrinks else "does not hold"]


def claims_table(cells: dict, paper: dict) -> tuple[list[str], list[list[str]]]:
    """The paper's five claims on each model's fine-tuned rows: numbers and verdict per model (claim 5
    across them); the criteria are CLAIMS_NOTE's."""
    by_model = tuned_scores(cells)
    per_model = [
        ("1. MLDT beats Embodied and ReAct by a large margin (Table 2)", ("mldt",) + BASELINES,
         judge_margin(paper_smallest_lead(paper))),
        ("2. Embodied beats ReAct (finding 2)", BASELINES, judge_embodied),
        ("3. On LongTasks the baselines almost fail while MLDT holds (Fig. 6)", ("mldt",) + BASELINES, judge_long),
        ("4. MLDT beats both ablations, and the goal level matters more: MLDT-goal below MLDT-task (Fig. 8)",
         ("mldt", "mldt-goal", "mldt-task"), judge_ablations),
    ]
    models = sorted(by_model, key=ordered_model)
    rows = [[claim, model_label(model), *claim_cells(by_model[model], methods, judge)]
            for claim, methods, judge in per_model for model in models]
    rows.append(["5. MLDT gains more over the baselines on the weaker model (finding 4)",
                 *claim_gain_by_strength({m: by_model[m] for m in models})])
    return ["claim", "model", "SR % (fine-tuned, all 400 tasks)", "verdict"], rows


# ----------------------------------------------------------------------------- table output

def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A Markdown table; line breaks, control and bidirectional characters in a cell (a plugin
    planner's name, say) shown as pages.visible shows them, so that no cell breaks or reorders a row."""
    cell = lambda s: visible(s, None).replace("|", "\\|")
    lines = ["| " + " | ".join(map(cell, header)) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(map(cell, row)) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def csv_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return buffer.getvalue()


# ----------------------------------------------------------------------------- the whole report

def run_summaries(cells: dict) -> tuple[list[str], list[list[str]]]:
    header = HEAD + ["dataset", "tasks", "run directory", "model sha256",
              "adapter sha256", "rules", "stops when decided", "kit", "commit", "created"]
    rows = []
    for key in ordered_keys(cells):
        for dataset in DATASETS:
            if dataset not in cells[key]:
                continue
            cell = cells[key][dataset]
            man, backend = cell["manifest"], cell["manifest"]["backend"]
            try:
                where = str(cell["dir"].resolve().relative_to(ROOT))
            except ValueError:                      # outside the kit: no machine paths in the report
                where = f"{cell['dir'].parent.name}/{cell['dir'].name}"
            rows.append(row_head(key) + [dataset, str(len(cell["records"])), where,
                         str(backend.get("model_sha256") or "-")[:12],
                         str(backend.get("adapter_sha256") or "-")[:12],
                         man["settings"].get("rules", "mldt"),
                         "yes" if man.get("planner", {}).get("stop_when_decided") else "no",
                         man.get("kit_version", "-"),
                         str(man.get("git_commit") or "-")[:10], man.get("created", "-")])
    return header, rows


def build_report(run_dirs: Sequence[str | os.PathLike], out_dir: str | os.PathLike = REPORT_DIR,
                 tasks_by_dataset: dict | None = None, paper: dict | None = None,
                 spot_check: dict | None = None, load: Callable[[str], Sequence] | None = None) -> Path:
    """Write every table (md + csv), figure (svg), the README's table (readme_table.md) and report.html
    into `out_dir` (`load`: see gather)."""
    out_dir = Path(out_dir)
    paper = paper or load_paper()
    cells = gather(run_dirs, load)                 # first, so that a damaged run leaves no half-written report
    out_dir.mkdir(parents=True, exist_ok=True)
    tables = [
        ("table1", "Table 1: the test sets, ours beside the paper's", table1(tasks_by_dataset or {}, paper),
         "Goals number: goal predicates per task; action step: mean min-steps (the paper's complexity "
         "formula); objects number: objects to move plus distinct target ids; objects variety: distinct "
         "object classes plus target ids."),
        ("table2", "Table 2: SR / Exe (%) pooled over the four sets", table2(cells, paper),
         "The paper's columns are its fine-tuned models (no demos); ours are labelled by model, adapter and "
         "number of retrieved demos N."),
        ("table3", "Table 3: runs with N retrieved demos and no fine-tuning", table3(cells, paper),
         "The paper's Table 3 uses API models (GPT-3.5, GPT-4) with N=3 demos; ours use the configuration "
         "named in the row."),
        ("per_dataset", "SR / Exe (%) per test set (the numbers of Figure 6)", per_dataset_table(cells),
         ONLY_A_FIGURE),
        ("errors", "Error breakdown: share of tasks (%) ending on each error type, pooled",
         error_table(cells), "A task has at most one error: execution stops at the first failing step. "
         "prompt_too_long: the prompt did not fit the model's context (no plan). planner_error, timeout: "
         "a plugin raised, returned no PlanResult or died, or ran past --task-timeout (no plan). empty plan: executable "
         "tasks whose plan has no step (counted executable, as in the paper). runaway: tasks with a "
         "completion that ran to its token cap (finish_reason length), whatever the task's outcome. "
         "loop-stopped: tasks with a completion the runaway stop ended once it repeated itself (finish_reason "
         "loop, runaway.py), which never changes an outcome on the shipped runs (bench/runaway_proof.py). name "
         "mismatch: tasks with a plan line whose object name is not its id's class, which the mldt rules' unity "
         "option runs by id alone (as the paper's code and Unity do) and the default rules refuse."),
        ("costs", "Goal-condition recall and cost per task, pooled", cost_table(cells),
         "GCR (micro): met goal conditions / all goal conditions over all tasks; task mean: the mean of "
         "per-task recall. Calls, tokens and seconds are means per task: seconds is the wall time of "
         "the run that wrote the records, model seconds the time the backend reports (for a replay, "
         "the recorded live time), kit seconds the rest (prompts, retrieval, parsing, execution)."),
        ("steps", "SR (%) by min-steps bin, pooled (the numbers of Figure 7)", steps_table(cells),
         ONLY_A_FIGURE),
        ("claims", "The paper's claims on the kit's fine-tuned rows", claims_table(cells, paper), CLAIMS_NOTE),
    ]
    drawn = figure_rows(cells)
    figures = [
        ("fig_table2", pages.figure_pooled(drawn, paper, "table2"),
         "Hatched bars are the paper's numbers (Table 2, fine-tuned models); solid bars are the kit's runs."),
        ("fig_table3", pages.figure_pooled(drawn, paper, "table3"),
         "Hatched bars are the paper's numbers (Table 3, GPT-3.5 and GPT-4 with N=3 demos)."),
        ("fig6", pages.figure6(drawn), ONLY_A_FIGURE + " (The paper's Fig. 6.)"),
        ("fig7", pages.figure7(drawn, bin_labels()), ONLY_A_FIGURE + " (The paper's Fig. 7 bins action steps; "
         f"our bins are min-steps with lower bounds {', '.join(map(str, MIN_STEP_BINS))}; empty bins are left out.)"),
        ("fig8", pages.figure8(drawn), ONLY_A_FIGURE + " (The paper's Fig. 8.)"),
    ]
    for name, _, (header, rows), _ in tables:
        evaluate.write_atomic(out_dir / f"{name}.md", markdown_table(header, rows))
        evaluate.write_atomic(out_dir / f"{name}.csv", csv_table(header, rows))
    for name, svg, _ in figures:
        evaluate.write_atomic(out_dir / f"{name}.svg", svg)
    runs_header, runs_rows = run_summaries(cells)
    evaluate.write_atomic(out_dir / "runs.md", markdown_table(runs_header, runs_rows))
    evaluate.write_atomic(out_dir / "runs.csv", csv_table(runs_header, runs_rows))
    evaluate.write_atomic(out_dir / README_TABLE, markdown_table(*readme_table(cells)))
    summary = {f"{k[0]} | {k[1]}": {"pooled": metrics(pooled(cells, k)),
                                    **{d: metrics(cells[k][d]["records"]) for d in DATASETS if d in cells[k]}}
               for k in ordered_keys(cells)}
    evaluate.write_json_atomic(out_dir / "metrics.json", _finite(summary))
    page = pages.report_page(tables, figures, (runs_header, runs_rows), paper,
                             spot_check_line(spot_check) if spot_check else None)
    path = out_dir / "report.html"
    evaluate.write_atomic(path, page)
    return path


def _finite(value):
    """JSON has no NaN: undefined rates (no tasks) become null."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def spot_check_line(check: dict) -> str:
    return (f"{check['matched']}/{check['compared']} live completions match the shipped transcripts "
            f"byte for byte ({fmt(percent(check['matched'], check['compared']), 1)} %)")
