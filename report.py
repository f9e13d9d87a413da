"""The report: tables (Markdown + CSV), SVG figures written by hand, and one self-contained report.html.

Everything is computed from run directories (evaluate.py records) and, for Table 1, from the tasks
themselves; the paper's numbers come from data/paper.json and are always labelled as the paper's.
Where the paper gives a result only as a figure (per-set SR, SR by steps, the ablations), the report
shows ours alone and says so. Same runs in, same bytes out (timings aside, which are measurements).

`build_report(run_dirs, out_dir, tasks_by_dataset=None) -> Path` writes everything into `out_dir`
(default results/report/) and returns the path of report.html.
"""
from __future__ import annotations

import csv
import html
import io
import json
import math
import os
import sys
from pathlib import Path
from typing import Sequence

import evaluate
import pages
from evaluate import DATASETS, fmt, metrics, sr_by_min_steps
from kit import DATA_DIR, RESULTS_DIR, ROOT
from pages import visible

REPORT_DIR = RESULTS_DIR / "report"
PAPER_FILE = DATA_DIR / "paper.json"
DATASET_NAMES = {"indistribution": "In-Distribution", "novelscenes": "NovelScenes",
                 "noveltasks": "NovelTasks", "longtasks": "LongTasks"}
METHOD_ORDER = ("oracle", "embodied", "react", "mldt", "mldt-goal", "mldt-task")
ABLATIONS = ("mldt", "mldt-goal", "mldt-task")
PALETTE = ("#4e79a7", "#f28e2b", "#59a14f", "#e15759", "#76b7b2", "#edc948", "#b07aa1",
           "#ff9da7", "#9c755f", "#bab0ac")
ONLY_A_FIGURE = ("The paper gives these results only as a figure, without numbers; "
                 "only the kit's values are shown.")


def load_paper(path: str | os.PathLike = PAPER_FILE) -> dict:
    return json.loads(Path(path).read_text(encoding="utf-8"))


# ----------------------------------------------------------------------------- gathering runs

def config_label(manifest: dict) -> str:
    """What a run's numbers belong to apart from method and dataset: model, adapter, demos, grammar."""
    backend, settings = manifest["backend"], manifest["settings"]
    if backend.get("kind") in (None, "none"):
        return "no model"
    model = Path(str(backend.get("model") or settings.get("model") or backend.get("kind"))).name
    model = model[:-5] if model.endswith(".gguf") else model
    parts = [model]
    if backend.get("adapter") or settings.get("adapter"):
        parts.append("+" + Path(str(backend.get("adapter") or settings.get("adapter"))).stem)
    parts.append(f"N={settings.get('demos', 0)}")
    if settings.get("grammar"):
        parts.append("grammar")
    if settings.get("rules", "mldt") != "mldt":
        parts.append(f"rules={settings['rules']}")
    return ", ".join(parts)


def gather(run_dirs: Sequence[str | os.PathLike]) -> dict:
    """{(method, config): {dataset: {"records", "manifest", "dir"}}}; where two run directories hold
    the same cell, the one with more records wins (a note says so). Two adapters of one file name
    (a retrained one kept elsewhere) are told apart by their sha256's first 8 digits in the label;
    so a row's label depends on which other runs are gathered with it."""
    runs, adapters = [], {}
    for run_dir in run_dirs:
        manifest, records = evaluate.load_run(run_dir)
        key = (manifest["planner"]["name"], config_label(manifest))
        sha = manifest["backend"].get("adapter_sha256")
        runs.append((run_dir, manifest, records, key, sha))
        if sha:
            adapters.setdefault(key, set()).add(sha)
    cells: dict = {}
    for run_dir, manifest, records, key, sha in runs:
        dataset = manifest["settings"].get("dataset") or (records[0]["dataset"] if records else "?")
        if sha and len(adapters[key]) > 1:
            key = (key[0], f"{key[1]}, adapter {sha[:8]}")
        old = cells.setdefault(key, {}).get(dataset)
        if old is not None:
            keep = old if len(old["records"]) >= len(records) else None
            print(f"note: {key[0]} / {key[1]} / {dataset} is in both {old['dir']} and {run_dir}; "
                  f"using {(old['dir'] if keep else run_dir)}", file=sys.stderr)
            if keep:
                continue
        cells[key][dataset] = {"records": records, "manifest": manifest, "dir": Path(run_dir)}
    return cells


def ordered_keys(cells: dict) -> list[tuple[str, str]]:
    rank = {m: i for i, m in enumerate(METHOD_ORDER)}
    return sorted(cells, key=lambda k: (rank.get(k[0], len(rank)), k[0], k[1]))


def pooled(cells: dict, key, datasets: Sequence[str] = DATASETS) -> list[dict]:
    return [r for d in datasets if d in cells[key] for r in cells[key][d]["records"]]


# ----------------------------------------------------------------------------- Table 1 (datasets)

def dataset_stats(tasks: Sequence) -> dict:
    """The paper's Table-1 columns (datagen.table1_row: its complexity_calculation definitions),
    averaged over tasks, with the task count and the min-steps range."""
    import datagen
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
    header = ["method", "configuration", "SR / Exe (ours, pooled)"] \
        + [f"{m} (paper, fine-tuned)" for m in paper["table2"]["models"]]
    rows = []
    for key in ordered_keys(cells):
        paper_row = paper["table2"]["rows"].get(key[0])
        rows.append([key[0], key[1], sr_exe(pooled(cells, key)) + coverage_note(cells, key)]
                    + ([f"{fmt(s)} / {fmt(e)}" for s, e in paper_row] if paper_row
                       else ["-"] * len(paper["table2"]["models"])))
    return header, rows


def table3(cells: dict, paper: dict) -> tuple[list[str], list[list[str]]]:
    """Runs with retrieved demos and no adapter (the paper's Table-3 setting) beside GPT-3.5/GPT-4."""
    header = ["method", "configuration", "SR / Exe all sets (ours)", "SR / Exe LongTasks (ours)"] \
        + [f"{c} (paper)" for c in paper["table3"]["columns"]]
    rows = []
    for key in ordered_keys(cells):
        settings = next(iter(cells[key].values()))["manifest"]["settings"]
        if not settings.get("demos") or settings.get("adapter") or key[0] == "oracle":
            continue
        paper_row = paper["table3"]["rows"].get(key[0])
        rows.append([key[0], key[1], sr_exe(pooled(cells, key)) + coverage_note(cells, key),
                     sr_exe(cells[key].get("longtasks", {}).get("records", []))]
                    + ([f"{fmt(s)} / {fmt(e)}" for s, e in paper_row] if paper_row
                       else ["-"] * len(paper["table3"]["columns"])))
    return header, rows


def per_dataset_table(cells: dict) -> tuple[list[str], list[list[str]]]:
    header = ["method", "configuration"] + [f"{DATASET_NAMES[d]} SR / Exe" for d in DATASETS]
    rows = [[k[0], k[1]] + [sr_exe(cells[k].get(d, {}).get("records", [])) for d in DATASETS]
            for k in ordered_keys(cells)]
    return header, rows


def error_types(cells: dict) -> list[str]:
    return sorted({e for k in cells for e in metrics(pooled(cells, k))["errors"]})


def error_table(cells: dict) -> tuple[list[str], list[list[str]]]:
    """Share of tasks (percent, pooled) that ended on each error type; executable = no error."""
    types = error_types(cells)
    header = (["method", "configuration", "tasks", "executable %", "empty plan %", "runaway %", "loop-stopped %",
               "name mismatch (tasks)"] + [f"{t} %" for t in types])
    rows = []
    for key in ordered_keys(cells):
        m = metrics(pooled(cells, key))
        rows.append([key[0], key[1], str(m["n"]), fmt(m["exe"]),
                     fmt(evaluate.percent(m["empty_plans"], m["n"])), fmt(evaluate.percent(m["runaway"], m["n"])),
                     fmt(evaluate.percent(m["loops"], m["n"])), str(m["name_mismatches"])]
                    + [fmt(evaluate.percent(m["errors"].get(t, 0), m["n"])) for t in types])
    return header, rows


def cost_table(cells: dict) -> tuple[list[str], list[list[str]]]:
    header = ["method", "configuration", "tasks", "SR %", "GCR % (micro)", "GCR % (task mean)",
              "LLM calls", "tokens in", "tokens out", "seconds", "model seconds", "kit seconds"]
    rows = []
    for key in ordered_keys(cells):
        m = metrics(pooled(cells, key))
        rows.append([key[0], key[1], str(m["n"]), fmt(m["sr"]), fmt(m["gcr"]), fmt(m["gcr_mean"]),
                     fmt(m["calls"]), fmt(m["tokens_in"], 0), fmt(m["tokens_out"], 0),
                     fmt(m["seconds"], 3), fmt(m["llm_seconds"], 3), fmt(m["kit_seconds"], 3)])
    return header, rows


def steps_table(cells: dict) -> tuple[list[str], list[list[str]]]:
    bins = [b["bin"] for b in sr_by_min_steps([{"min_steps": lo, "success": False}
                                              for lo in evaluate.MIN_STEP_BINS])]
    header = ["method", "configuration"] + [f"SR % steps {b}" for b in bins]
    rows = []
    for key in ordered_keys(cells):
        found = {b["bin"]: b for b in sr_by_min_steps(pooled(cells, key))}
        rows.append([key[0], key[1]] + [f"{fmt(found[b]['sr'])} (n={found[b]['n']})" if b in found else "-"
                                        for b in bins])
    return header, rows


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


def html_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


# ----------------------------------------------------------------------------- SVG bar charts

def bar_chart(fig_id: str, title: str, groups: Sequence[str], series: Sequence[dict],
              y_label: str = "SR (%)", x_label: str = "", y_max: float = 100.0) -> str:
    """A grouped bar chart as standalone SVG. Each series: {"name", "values" (None = no bar),
    "paper": bool}; the paper's series are hatched and named as the paper's in the legend."""
    esc = html.escape
    n_series = max(len(series), 1)
    bar_w = max(4.0, min(22.0, 360.0 / max(len(groups) * n_series, 1)))
    group_w = max(bar_w * n_series + 18, 7.0 * max((len(g) for g in groups), default=0) + 12)
    left, top, plot_h = 62, 40, 260
    plot_w = max(group_w * len(groups), 300)
    legend_w = 250
    width = int(left + plot_w + 20 + legend_w)
    legend_h = 18 * len(series) + 10
    height = int(top + max(plot_h, legend_h) + 70)
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
           f'viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="11" role="img" '
           f'aria-label="{esc(title)}">', "<defs>"]
    for i, s in enumerate(series):
        if s.get("paper"):
            color = PALETTE[i % len(PALETTE)]
            out.append(f'<pattern id="{fig_id}-h{i}" patternUnits="userSpaceOnUse" width="6" height="6" '
                       f'patternTransform="rotate(45)"><rect width="6" height="6" fill="#ffffff"/>'
                       f'<rect width="3" height="6" fill="{color}"/></pattern>')
    out.append("</defs>")
    out.append(f'<rect width="{width}" height="{height}" fill="#ffffff"/>')
    out.append(f'<text x="{width / 2:.0f}" y="20" text-anchor="middle" font-size="14" '
               f'font-weight="bold">{esc(title)}</text>')
    y = lambda v: top + plot_h - plot_h * min(v, y_max) / y_max
    for tick in range(0, int(y_max) + 1, 20):
        out.append(f'<line x1="{left}" y1="{y(tick):.1f}" x2="{left + plot_w:.1f}" y2="{y(tick):.1f}" '
                   f'stroke="#dddddd"/>')
        out.append(f'<text x="{left - 6}" y="{y(tick) + 4:.1f}" text-anchor="end">{tick}</text>')
    out.append(f'<line x1="{left}" y1="{top}" x2="{left}" y2="{top + plot_h}" stroke="#000000"/>')
    out.append(f'<line x1="{left}" y1="{top + plot_h}" x2="{left + plot_w:.1f}" y2="{top + plot_h}" '
               f'stroke="#000000"/>')
    out.append(f'<text x="16" y="{top + plot_h / 2:.0f}" text-anchor="middle" '
               f'transform="rotate(-90 16 {top + plot_h / 2:.0f})">{esc(y_label)}</text>')
    for g, group in enumerate(groups):
        x0 = left + g * group_w + 9
        for i, s in enumerate(series):
            value = s["values"][g]
            if value is None or (isinstance(value, float) and math.isnan(value)):
                continue
            fill = f"url(#{fig_id}-h{i})" if s.get("paper") else PALETTE[i % len(PALETTE)]
            x = x0 + i * bar_w
            out.append(f'<rect x="{x:.1f}" y="{y(value):.1f}" width="{bar_w - 1:.1f}" '
                       f'height="{top + plot_h - y(value):.1f}" fill="{fill}" '
                       f'stroke="{PALETTE[i % len(PALETTE)]}"><title>{esc(s["name"])}, {esc(group)}: '
                       f'{value:.2f}</title></rect>')
            if bar_w >= 14:
                out.append(f'<text x="{x + bar_w / 2:.1f}" y="{y(value) - 3:.1f}" text-anchor="middle" '
                           f'font-size="8">{value:.0f}</text>')
        out.append(f'<text x="{x0 + bar_w * n_series / 2:.1f}" y="{top + plot_h + 16}" '
                   f'text-anchor="middle">{esc(group)}</text>')
    if x_label:
        out.append(f'<text x="{left + plot_w / 2:.0f}" y="{top + plot_h + 40}" '
                   f'text-anchor="middle">{esc(x_label)}</text>')
    lx = left + plot_w + 20
    for i, s in enumerate(series):
        ly = top + 18 * i
        fill = f"url(#{fig_id}-h{i})" if s.get("paper") else PALETTE[i % len(PALETTE)]
        out.append(f'<rect x="{lx}" y="{ly}" width="12" height="12" fill="{fill}" '
                   f'stroke="{PALETTE[i % len(PALETTE)]}"/>')
        out.append(f'<text x="{lx + 17}" y="{ly + 10}">{esc(s["name"])}</text>')
    if not series:
        out.append(f'<text x="{left + plot_w / 2:.0f}" y="{top + plot_h / 2:.0f}" text-anchor="middle">'
                   f'no runs yet</text>')
    out.append("</svg>")
    return "\n".join(out) + "\n"


def series_name(key) -> str:
    return f"{key[0]} ({key[1]})"


def figure6(cells: dict) -> str:
    series = [{"name": series_name(k), "values": [metrics(cells[k][d]["records"])["sr"] if d in cells[k]
                                                  and cells[k][d]["records"] else None for d in DATASETS]}
              for k in ordered_keys(cells)]
    return bar_chart("fig6", "Figure 6: SR per dataset and method (kit)", [DATASET_NAMES[d] for d in DATASETS],
                     series, x_label="test set")


def figure7(cells: dict) -> str:
    edges = evaluate.MIN_STEP_BINS
    labels = [evaluate.bin_label(lo, edges[i + 1] if i + 1 < len(edges) else None) for i, lo in enumerate(edges)]
    used = sorted({b["bin"] for k in cells for b in sr_by_min_steps(pooled(cells, k))}, key=labels.index)
    series = []
    for key in ordered_keys(cells):
        found = {b["bin"]: b["sr"] for b in sr_by_min_steps(pooled(cells, key))}
        series.append({"name": series_name(key), "values": [found.get(b) for b in used]})
    return bar_chart("fig7", "Figure 7: SR against min-steps (all four sets, kit)", used, series,
                     x_label="min-steps of the task (bins)")


def figure8(cells: dict) -> str:
    keys = [k for k in ordered_keys(cells) if k[0] in ABLATIONS]
    series = [{"name": series_name(k), "values": [metrics(cells[k][d]["records"])["sr"] if d in cells[k]
                                                  and cells[k][d]["records"] else None
                                                  for d in DATASETS]} for k in keys]
    return bar_chart("fig8", "Figure 8: MLDT against its ablations (kit)",
                     [DATASET_NAMES[d] for d in DATASETS], series, x_label="test set")


def figure_pooled(cells: dict, paper: dict, table: str) -> str:
    """Pooled SR per method: the kit's configurations beside the paper's Table 2 or Table 3 columns."""
    methods = ("embodied", "react", "mldt")
    keys = [k for k in ordered_keys(cells) if k[0] in methods]
    configs = sorted({k[1] for k in keys})
    series = [{"name": f"kit: {c}", "values": [metrics(pooled(cells, (m, c)))["sr"] if (m, c) in cells
                                               else None for m in methods]} for c in configs]
    columns = paper[table]["models" if table == "table2" else "columns"]
    for j, column in enumerate(columns):
        if "LongTasks" in column:
            continue
        series.append({"name": f"paper: {column}" + (" (fine-tuned)" if table == "table2" else " (N=3)"),
                       "paper": True, "values": [paper[table]["rows"][m][j][0] for m in methods]})
    title = ("SR pooled over the four sets: kit beside the paper's Table 2" if table == "table2"
             else "SR pooled over the four sets: kit beside the paper's Table 3 (N=3 demos)")
    return bar_chart(f"fig-{table}", title, list(methods), series, x_label="method")


# ----------------------------------------------------------------------------- the whole report

def run_summaries(cells: dict) -> tuple[list[str], list[list[str]]]:
    header = ["method", "configuration", "dataset", "tasks", "run directory", "model sha256",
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
            rows.append([key[0], key[1], dataset, str(len(cell["records"])), where,
                         str(backend.get("model_sha256") or "-")[:12],
                         str(backend.get("adapter_sha256") or "-")[:12],
                         man["settings"].get("rules", "mldt"),
                         "yes" if man.get("planner", {}).get("stop_when_decided") else "no",
                         man.get("kit_version", "-"),
                         str(man.get("git_commit") or "-")[:10], man.get("created", "-")])
    return header, rows


def build_report(run_dirs: Sequence[str | os.PathLike], out_dir: str | os.PathLike = REPORT_DIR,
                 tasks_by_dataset: dict | None = None, paper: dict | None = None,
                 spot_check: dict | None = None) -> Path:
    """Write every table (md + csv), figure (svg) and report.html into `out_dir`."""
    out_dir = Path(out_dir)
    paper = paper or load_paper()
    cells = gather(run_dirs)                 # first, so that a damaged run leaves no half-written report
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
         "prompt_too_long: the prompt did not fit the model's context (no plan). empty plan: executable "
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
    ]
    figures = [
        ("fig_table2", figure_pooled(cells, paper, "table2"),
         "Hatched bars are the paper's numbers (Table 2, fine-tuned models); solid bars are the kit's runs."),
        ("fig_table3", figure_pooled(cells, paper, "table3"),
         "Hatched bars are the paper's numbers (Table 3, GPT-3.5 and GPT-4 with N=3 demos)."),
        ("fig6", figure6(cells), ONLY_A_FIGURE + " (The paper's Fig. 6.)"),
        ("fig7", figure7(cells), ONLY_A_FIGURE + " (The paper's Fig. 7 bins action steps; our bins are "
         f"min-steps with lower bounds {', '.join(map(str, evaluate.MIN_STEP_BINS))}; empty bins are left out.)"),
        ("fig8", figure8(cells), ONLY_A_FIGURE + " (The paper's Fig. 8.)"),
    ]
    for name, _, (header, rows), _ in tables:
        evaluate.write_atomic(out_dir / f"{name}.md", markdown_table(header, rows))
        evaluate.write_atomic(out_dir / f"{name}.csv", csv_table(header, rows))
    for name, svg, _ in figures:
        evaluate.write_atomic(out_dir / f"{name}.svg", svg)
    runs_header, runs_rows = run_summaries(cells)
    evaluate.write_atomic(out_dir / "runs.md", markdown_table(runs_header, runs_rows))
    evaluate.write_atomic(out_dir / "runs.csv", csv_table(runs_header, runs_rows))
    summary = {f"{k[0]} | {k[1]}": {"pooled": metrics(pooled(cells, k)),
                                    **{d: metrics(cells[k][d]["records"]) for d in DATASETS if d in cells[k]}}
               for k in ordered_keys(cells)}
    evaluate.write_json_atomic(out_dir / "metrics.json", _finite(summary))
    page = render_html(tables, figures, (runs_header, runs_rows), paper, spot_check)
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


def render_html(tables, figures, runs, paper: dict, spot_check: dict | None) -> str:
    esc = html.escape
    parts = ['<p class="note">Every number of the kit is computed from the run records listed at the end. '
             f"The paper's numbers are labelled as the paper's; source: {esc(paper['source'])}</p>"]
    if spot_check:
        parts.append(f"<h2>Live spot check</h2><p>{esc(spot_check_line(spot_check))}</p>")
    figure_by_name = {name: (svg, caption) for name, svg, caption in figures}
    placement = {"table2": ["fig_table2"], "table3": ["fig_table3"], "per_dataset": ["fig6", "fig8"],
                 "steps": ["fig7"]}
    for name, title, (header, rows), note in tables:
        parts += [f'<h2 id="{name}">{esc(title)}</h2>', html_table(header, rows), f'<p class="note">{esc(note)}</p>']
        for fig in placement.get(name, []):
            svg, caption = figure_by_name[fig]
            parts.append(f'<figure id="{fig}">{svg}<figcaption>{esc(caption)}</figcaption></figure>')
    parts += ['<h2 id="runs">Runs (manifest summaries)</h2>', html_table(*runs)]
    return pages.html_page("MLDT kit report", "\n".join(parts))


def spot_check_line(check: dict) -> str:
    return (f"{check['matched']}/{check['compared']} live completions match the shipped transcripts "
            f"byte for byte ({fmt(evaluate.percent(check['matched'], check['compared']), 1)} %)")
