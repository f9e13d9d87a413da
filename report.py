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
from typing import Callable, Sequence

import datagen
import evaluate
import fetch
import pages
import sim
from evaluate import DATASETS
from kit import DATA_DIR, DATASET_NAMES, LLM_METHODS, RESULTS_DIR, ROOT
from metrics import MIN_STEP_BINS, bin_label, fmt, metrics, percent, sr_by_min_steps
from pages import visible

REPORT_DIR = RESULTS_DIR / "report"
PAPER_FILE = DATA_DIR / "paper.json"
METHOD_ORDER = ("oracle",) + LLM_METHODS       # rows: the upper bound first, then the paper's methods
ABLATIONS = ("mldt", "mldt-goal", "mldt-task")
PALETTE = ("#4e79a7", "#f28e2b", "#59a14f", "#e15759", "#76b7b2", "#edc948", "#b07aa1",
           "#ff9da7", "#9c755f", "#bab0ac")
NO_MODEL = "no model"
HEAD = ["method", "model", "configuration"]
ONLY_A_FIGURE = ("The paper gives these results only as a figure, without numbers; "
                 "only the kit's values are shown.")


def load_paper(path: str | os.PathLike = PAPER_FILE) -> dict:
    return json.loads(Path(path).read_text(encoding="utf-8"))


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
    bins = [b["bin"] for b in sr_by_min_steps([{"min_steps": lo, "success": False}
                                              for lo in MIN_STEP_BINS])]
    header = HEAD + [f"SR % steps {b}" for b in bins]
    rows = []
    for key in ordered_keys(cells):
        found = {b["bin"]: b for b in sr_by_min_steps(pooled(cells, key))}
        rows.append(row_head(key) + [f"{fmt(found[b]['sr'])} (n={found[b]['n']})" if b in found else "-"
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


# ----------------------------------------------------------------------------- SVG figures

# each method's name and colour in the figures; other planners show their own name, in PALETTE's rest
METHOD_STYLES = {"oracle": ("Oracle", "#555555"), "embodied": ("Embodied", "#4e79a7"),
                 "react": ("ReAct", "#f28e2b"), "mldt": ("MLDT", "#59a14f"),
                 "mldt-goal": ("MLDT-goal", "#b07aa1"), "mldt-task": ("MLDT-task", "#e15759")}
# a method's rows in the order of ordered_keys (fine-tuned before N=3): fill tint, line dash, marker
SHADES = ((0.0, "", "dot"), (0.55, "6 3", "ring"), (0.3, "2 2", "square"), (0.75, "9 3 2 3", "ring"))
CHAR_W = 0.62          # a sans-serif character's width in font sizes, rounded up: room for every label
KEY_W = 22             # a legend key's swatch and gap


def text_width(text: str, size: float = 11) -> float:
    return len(text) * size * CHAR_W


def variant(config: str) -> tuple[str, list[str]]:
    """A configuration (config_label) as a figure shows it, '-ft' for a fine-tuned adapter and ' N=3'
    for retrieved demos (N=0 with an adapter goes without saying), then grammar and rules; and the
    parts it leaves out (model, adapter, checksum), which the tables show."""
    parts = config.split(", ")
    shown, hidden, tuned = [], [parts[0]], False
    for part in parts[1:]:
        if part.startswith("+") or part.startswith("adapter "):
            hidden.append(part)
            tuned = tuned or part.startswith("+")
        elif not (tuned and part == "N=0"):
            shown.append(part)
    return ("-ft" if tuned else "") + "".join(" " + p for p in shown), hidden


def short_labels(keys) -> dict:
    """{key: its variant}; where the rows are of several models, each model's rows add in brackets
    its family and size ("MLDT N=3 (Gemma 3 270M)"), and where rows of one method and model would
    read alike (two adapters), each adds the left-out parts that not all of them share."""
    seen = {k: variant(k[1]) for k in keys}
    several = len({model_of(k) for k in keys} - {NO_MODEL}) > 1
    labels = {}
    for key in keys:
        twins = [seen[k][1] for k in keys
                 if k[0] == key[0] and seen[k][0] == seen[key][0] and model_of(k) == model_of(key)]
        extra = [p for p in seen[key][1][1:] if not all(p in t for t in twins)]
        if several and model_of(key) != NO_MODEL:
            extra.insert(0, model_label(model_of(key)))
        labels[key] = seen[key][0] + (f" ({', '.join(extra)})" if extra else "")
    return labels


def method_label(method: str) -> str:
    return METHOD_STYLES[method][0] if method in METHOD_STYLES else method


def series_name(key, labels: dict) -> str:
    return method_label(key[0]) + labels[key]


def method_colors(cells: dict) -> dict:
    """One colour per method, the same in every figure; other planners take the palette's rest."""
    colors = {m: color for m, (_, color) in METHOD_STYLES.items()}
    rest = [c for c in PALETTE if c not in colors.values()]
    others = sorted({k[0] for k in cells} - set(colors))
    return colors | {m: rest[i % len(rest)] for i, m in enumerate(others)}


def shades(cells: dict) -> dict:
    """{key: SHADES entry}: a method's first row (fine-tuned, where it has one) full colour, the next
    lighter and dashed, and so on."""
    keys = ordered_keys(cells)
    return {k: SHADES[[j for j in keys if j[0] == k[0]].index(k) % len(SHADES)] for k in keys}


def tint(color: str, amount: float) -> str:
    """`color` mixed with white: 0 keeps it, 1 is white."""
    rgb = [int(color[i:i + 2], 16) for i in (1, 3, 5)]
    return "#" + "".join(f"{round(c + (255 - c) * amount):02x}" for c in rgb)


def kit_series(cells: dict, keys, values) -> list[dict]:
    """Figure series for rows `keys`: short name, method colour, shade; values(key) per group. The
    oracle is a reference line, not a row to compare; a row on fewer tasks than the others says so."""
    labels, colors, shade = short_labels(ordered_keys(cells)), method_colors(cells), shades(cells)
    tasks = {k: len(pooled(cells, k)) for k in keys}
    most = max(tasks.values(), default=0)
    return [{"name": series_name(k, labels) + (f" ({tasks[k]} tasks)" if tasks[k] < most else ""),
             "values": values(k), "color": colors[k[0]], "tint": shade[k][0], "dash": shade[k][1],
             "marker": shade[k][2], "reference": k[0] == "oracle"} for k in keys]


def kit_note(cells: dict) -> str:
    models = sorted({model_of(k) for k in cells} - {NO_MODEL}, key=ordered_model)
    named = [f"{model_label(m)} ({m})" if model_label(m) != m else m for m in models]
    return (f"kit rows: {', '.join(named) or NO_MODEL}; -ft: with the method's fine-tuned adapter; "
            "N=k: with k retrieved demos. Full configurations in the tables.")


def fig_width(inner: float, title: str, note: str) -> int:
    """Room for the plot and legend, the title and the note: no label is cut off."""
    return int(max(inner, text_width(title, 14) + 20, text_width(note, 10) + 30))


def svg_open(title: str, width: int, height: int) -> list[str]:
    esc = html.escape
    return [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
            f'viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="11" role="img" '
            f'aria-label="{esc(title)}">', f'<rect width="{width}" height="{height}" fill="#ffffff"/>',
            f'<text x="{width / 2:.0f}" y="20" text-anchor="middle" font-size="14" '
            f'font-weight="bold">{esc(title)}</text>']


def y_axis(left: float, top: float, plot_w: float, plot_h: float, y_label: str, y_max: float) -> list[str]:
    y = lambda v: top + plot_h - plot_h * v / y_max
    out = []
    for tick in range(0, int(y_max) + 1, 20):
        out.append(f'<line x1="{left}" y1="{y(tick):.1f}" x2="{left + plot_w:.1f}" y2="{y(tick):.1f}" '
                   f'stroke="#dddddd"/>')
        out.append(f'<text x="{left - 6}" y="{y(tick) + 4:.1f}" text-anchor="end">{tick}</text>')
    out.append(f'<line x1="{left}" y1="{top}" x2="{left}" y2="{top + plot_h}" stroke="#000000"/>')
    out.append(f'<line x1="{left}" y1="{top + plot_h}" x2="{left + plot_w:.1f}" y2="{top + plot_h}" '
               f'stroke="#000000"/>')
    out.append(f'<text x="16" y="{top + plot_h / 2:.0f}" text-anchor="middle" '
               f'transform="rotate(-90 16 {top + plot_h / 2:.0f})">{html.escape(y_label)}</text>')
    return out


def swatch(s: dict, x: float, y: float, fig_id: str, line: bool) -> str:
    """A legend key: a line (with its marker) for line charts and reference lines, else a box."""
    color = s["color"]
    if line or s.get("reference"):
        dash = "4 3" if s.get("reference") else s["dash"]
        mark = "" if s.get("reference") else marker(s, x + 8, y + 6)
        return (f'<line x1="{x}" y1="{y + 6}" x2="{x + 16}" y2="{y + 6}" stroke="{color}" stroke-width="2"'
                + (f' stroke-dasharray="{dash}"' if dash else "") + f'/>{mark}')
    return f'<rect x="{x}" y="{y}" width="14" height="12" fill="{fill(s, fig_id)}" stroke="{color}"/>'


def fill(s: dict, fig_id: str, color: str | None = None) -> str:
    """A bar's fill: the paper's hatched, the kit's in its row's shade."""
    color = color or s["color"]
    return f"url(#{fig_id}-h{color[1:]})" if s.get("hatch") else tint(color, s.get("tint", 0.0))


def marker(s: dict, x: float, y: float) -> str:
    color, kind = s["color"], s.get("marker", "dot")
    if kind == "square":
        return f'<rect x="{x - 3:.1f}" y="{y - 3:.1f}" width="6" height="6" fill="{color}"/>'
    inside = color if kind == "dot" else "#ffffff"
    return f'<circle cx="{x:.1f}" cy="{y:.1f}" r="3.2" fill="{inside}" stroke="{color}" stroke-width="1.5"/>'


def legend(series: Sequence[dict], x: float, top: float, fig_id: str, line: bool = False) -> list[str]:
    esc = html.escape
    return [f'<g class="key"><title>{esc(s["name"])}</title>{swatch(s, x, top + 18 * i, fig_id, line)}'
            f'<text class="legend" x="{x + KEY_W}" y="{top + 18 * i + 10}">{esc(s["name"])}</text></g>'
            for i, s in enumerate(series)]


def legend_width(series: Sequence[dict]) -> float:
    return KEY_W + max((text_width(s["name"]) for s in series), default=0) + 10


def hatches(fig_id: str, series: Sequence[dict], n_groups: int) -> list[str]:
    colors = sorted({c for s in series if s.get("hatch") for c in group_colors(s, n_groups)})
    return ["<defs>"] + [f'<pattern id="{fig_id}-h{c[1:]}" patternUnits="userSpaceOnUse" width="6" '
                         f'height="6" patternTransform="rotate(45)"><rect width="6" height="6" '
                         f'fill="#ffffff"/><rect width="3" height="6" fill="{c}"/></pattern>'
                         for c in colors] + ["</defs>"]


def note_lines(note: str, x: float, y: float) -> list[str]:
    return [f'<text class="note" x="{x}" y="{y}" font-size="10" fill="#444444">{html.escape(note)}</text>'] \
        if note else []


def group_colors(s: dict, n_groups: int) -> list[str]:
    return s.get("colors") or [s["color"]] * n_groups


def finite(value) -> bool:
    return value is not None and not (isinstance(value, float) and math.isnan(value))


def bar_chart(fig_id: str, title: str, groups: Sequence[str], series: Sequence[dict],
              y_label: str = "SR (%)", x_label: str = "", y_max: float = 100.0, note: str = "",
              bar_labels: bool = False) -> str:
    """A grouped bar chart as standalone SVG. Each series: {"name", "values" (None = no bar), "color",
    and optionally "tint", "hatch" (the paper's numbers), "colors" (one per group, instead of color),
    "reference" (a dashed line across each group instead of a bar)}. With bar_labels each bar is
    named under the axis and there is no legend."""
    esc = html.escape
    bars = [s for s in series if not s.get("reference")]
    n_bars = max(len(bars), 1)
    bar_w = max(6.0, min(22.0, 440.0 / max(len(groups) * n_bars, 1)))
    group_w = max(bar_w * n_bars + 18, 7.0 * max((len(g) for g in groups), default=0) + 12)
    label_h = max((text_width(s["name"], 10) for s in bars), default=0) * 0.72 + 8 if bar_labels else 0
    left, top, plot_h = 62, 40, 260
    plot_w = max(group_w * len(groups), 300)
    legend_w = 0 if bar_labels else legend_width(series)
    width = fig_width(left + plot_w + 20 + legend_w, title, note)
    base = top + plot_h + label_h
    height = int(top + max(plot_h + label_h, 18 * len(series) + 10) + (74 if note else 60))
    out = svg_open(title, width, height) + hatches(fig_id, series, len(groups))
    out += y_axis(left, top, plot_w, plot_h, y_label, y_max)
    y = lambda v: top + plot_h - max(plot_h * min(v, y_max) / y_max, 1.5)    # a 0 shows as a sliver
    for g, group in enumerate(groups):
        x0 = left + g * group_w + 9
        for i, s in enumerate(bars):
            value, x, color = s["values"][g], x0 + i * bar_w, group_colors(s, len(groups))[g]
            if bar_labels:
                cx, cy = x + bar_w / 2 + 3, top + plot_h + 8
                out.append(f'<text class="bar-label" x="{cx:.1f}" y="{cy}" font-size="10" text-anchor="end" '
                           f'transform="rotate(-45 {cx:.1f} {cy})">{esc(s["name"])}</text>')
            if not finite(value):
                continue
            out.append(f'<rect x="{x:.1f}" y="{y(value):.1f}" width="{bar_w - 1:.1f}" '
                       f'height="{top + plot_h - y(value):.1f}" fill="{fill(s, fig_id, color)}" '
                       f'stroke="{color}"><title>{esc(s["name"])}, {esc(group)}: {value:.2f}</title></rect>')
            if bar_w >= 14:
                out.append(f'<text x="{x + bar_w / 2:.1f}" y="{y(value) - 3:.1f}" text-anchor="middle" '
                           f'font-size="8">{value:.0f}</text>')
        for s in series:
            if s.get("reference") and finite(s["values"][g]):
                v = y(s["values"][g])
                out.append(f'<line class="reference" x1="{x0 - 4:.1f}" y1="{v:.1f}" '
                           f'x2="{x0 + bar_w * n_bars + 3:.1f}" y2="{v:.1f}" stroke="{s["color"]}" '
                           f'stroke-width="2" stroke-dasharray="4 3"><title>{esc(s["name"])}, {esc(group)}: '
                           f'{s["values"][g]:.2f}</title></line>')
        out.append(f'<text x="{x0 + bar_w * n_bars / 2:.1f}" y="{base + 16:.0f}" '
                   f'text-anchor="middle">{esc(group)}</text>')
    if x_label:
        out.append(f'<text x="{left + plot_w / 2:.0f}" y="{base + 36:.0f}" text-anchor="middle">'
                   f'{esc(x_label)}</text>')
    out += note_lines(note, 16, height - 12)
    if not bar_labels:
        out += legend(series, left + plot_w + 20, top, fig_id)
    if not series:
        out.append(f'<text x="{left + plot_w / 2:.0f}" y="{top + plot_h / 2:.0f}" text-anchor="middle">'
                   f'no runs yet</text>')
    out.append("</svg>")
    return "\n".join(out) + "\n"


def line_chart(fig_id: str, title: str, groups: Sequence[str], counts: Sequence[str], series: Sequence[dict],
               y_label: str = "SR (%)", x_label: str = "", y_max: float = 100.0, note: str = "") -> str:
    """SR lines over ordered groups (min-step bins) as standalone SVG, each group's task count under its
    name. Series as for bar_chart, plus "dash" and "marker"; a reference series is a dashed line alone."""
    esc = html.escape
    left, top, plot_h = 62, 40, 260
    step = max(64.0, 7.0 * max((len(g) for g in groups), default=0) + 12)
    plot_w = max(step * len(groups), 300)
    step = plot_w / max(len(groups), 1)
    width = fig_width(left + plot_w + 20 + legend_width(series), title, note)
    height = int(top + max(plot_h, 18 * len(series) + 10) + (88 if note else 74))
    out = svg_open(title, width, height) + y_axis(left, top, plot_w, plot_h, y_label, y_max)
    x = lambda g: left + step * (g + 0.5)
    y = lambda v: top + plot_h - plot_h * min(v, y_max) / y_max
    for g, (group, count) in enumerate(zip(groups, counts)):
        out.append(f'<line x1="{x(g):.1f}" y1="{top + plot_h}" x2="{x(g):.1f}" y2="{top + plot_h + 4}" '
                   f'stroke="#000000"/>')
        out.append(f'<text x="{x(g):.1f}" y="{top + plot_h + 16}" text-anchor="middle">{esc(group)}</text>')
        out.append(f'<text class="count" x="{x(g):.1f}" y="{top + plot_h + 30}" text-anchor="middle" '
                   f'font-size="10" fill="#444444">{esc(count)}</text>')
    for s in sorted(series, key=lambda s: not s.get("reference")):
        points = [(g, v) for g, v in enumerate(s["values"]) if finite(v)]
        dash = "4 3" if s.get("reference") else s["dash"]
        runs, run = [], []
        for g, v in points:             # a bin the row has no task in breaks its line
            if run and g != run[-1][0] + 1:
                runs.append(run)
                run = []
            run.append((g, v))
        runs += [run] if run else []
        for run in runs:
            out.append(f'<polyline class="{"reference" if s.get("reference") else "series"}" fill="none" '
                       f'stroke="{s["color"]}" stroke-width="{1.5 if s.get("reference") else 2}"'
                       + (f' stroke-dasharray="{dash}"' if dash else "")
                       + f' points="{" ".join(f"{x(g):.1f},{y(v):.1f}" for g, v in run)}"/>')
        if not s.get("reference"):
            for g, v in points:
                out.append(f'<g>{marker(s, x(g), y(v))}<title>{esc(s["name"])}, {esc(groups[g])}: '
                           f'{v:.2f}</title></g>')
    if x_label:
        out.append(f'<text x="{left + plot_w / 2:.0f}" y="{top + plot_h + 52}" text-anchor="middle">'
                   f'{esc(x_label)}</text>')
    out += note_lines(note, 16, height - 12)
    out += legend(series, left + plot_w + 20, top, fig_id, line=True)
    if not series:
        out.append(f'<text x="{left + plot_w / 2:.0f}" y="{top + plot_h / 2:.0f}" text-anchor="middle">'
                   f'no runs yet</text>')
    out.append("</svg>")
    return "\n".join(out) + "\n"


def dataset_sr(cells: dict, key) -> list:
    return [metrics(cells[key][d]["records"])["sr"] if d in cells[key] and cells[key][d]["records"] else None
            for d in DATASETS]


def figure6(cells: dict) -> str:
    series = kit_series(cells, ordered_keys(cells), lambda k: dataset_sr(cells, k))
    return bar_chart("fig6", "Figure 6: SR per dataset and method (kit)", [DATASET_NAMES[d] for d in DATASETS],
                     series, x_label="test set", note=kit_note(cells))


def figure7(cells: dict) -> str:
    """SR lines over the min-step bins, the oracle as a reference line; under each bin the tasks in it
    (the most any row has there: a row that covers fewer tasks says so in the legend)."""
    edges = MIN_STEP_BINS
    labels = [bin_label(lo, edges[i + 1] if i + 1 < len(edges) else None) for i, lo in enumerate(edges)]
    found = {k: {b["bin"]: b for b in sr_by_min_steps(pooled(cells, k))} for k in cells}
    used = sorted({b for k in cells for b in found[k]}, key=labels.index)
    counts = [f"n={max(found[k][b]['n'] for k in cells if b in found[k])}" for b in used]
    series = kit_series(cells, ordered_keys(cells), lambda k: [found[k][b]["sr"] if b in found[k] else None
                                                               for b in used])
    return line_chart("fig7", "Figure 7: SR against min-steps (all four sets, kit)", used, counts, series,
                      x_label="min-steps of the task (bins; n = tasks in the bin)", note=kit_note(cells))


def figure8(cells: dict) -> str:
    keys = [k for k in ordered_keys(cells) if k[0] in ABLATIONS]
    series = kit_series(cells, keys, lambda k: dataset_sr(cells, k))
    return bar_chart("fig8", "Figure 8: MLDT against its ablations (kit)",
                     [DATASET_NAMES[d] for d in DATASETS], series, x_label="test set", note=kit_note(cells))


def figure_pooled(cells: dict, paper: dict, table: str) -> str:
    """Pooled SR per method, coloured by method: the kit's rows of that table (kit-ft full, kit N=3
    lighter) beside the paper's Table 2 or Table 3 columns (hatched), each bar named under the axis."""
    methods = [m for m in METHOD_ORDER if m in paper[table]["rows"]]      # the methods the paper's table has
    keys = [k for k in (ordered_keys(cells) if table == "table2" else table3_keys(cells)) if k[0] in methods]
    labels, colors, shade = short_labels(ordered_keys(cells)), method_colors(cells), shades(cells)
    names = list(dict.fromkeys(labels[k] for k in keys))
    series = []
    for name in names:
        row = {m: next((k for k in keys if k[0] == m and labels[k] == name), None) for m in methods}
        series.append({"name": "kit" + name, "colors": [colors[m] for m in methods],
                       "values": [metrics(pooled(cells, row[m]))["sr"] if row[m] else None for m in methods],
                       "tint": max((shade[k][0] for k in row.values() if k), default=0.0)})
    columns = paper[table]["models" if table == "table2" else "columns"]
    for j, column in enumerate(columns):
        if "LongTasks" in column:
            continue
        series.append({"name": f"paper: {column.replace(', all sets', '')}", "hatch": True,
                       "colors": [colors[m] for m in methods],
                       "values": [paper[table]["rows"][m][j][0] for m in methods]})
    title = ("SR pooled over the four sets: kit beside the paper's Table 2 (fine-tuned models)"
             if table == "table2" else "SR pooled over the four sets: kit beside the paper's Table 3 (N=3 demos)")
    return bar_chart(f"fig-{table}", title, [method_label(m) for m in methods], series, x_label="method",
                     note=kit_note(cells), bar_labels=True)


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
    """Write every table (md + csv), figure (svg) and report.html into `out_dir` (`load`: see gather)."""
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
    ]
    figures = [
        ("fig_table2", figure_pooled(cells, paper, "table2"),
         "Hatched bars are the paper's numbers (Table 2, fine-tuned models); solid bars are the kit's runs."),
        ("fig_table3", figure_pooled(cells, paper, "table3"),
         "Hatched bars are the paper's numbers (Table 3, GPT-3.5 and GPT-4 with N=3 demos)."),
        ("fig6", figure6(cells), ONLY_A_FIGURE + " (The paper's Fig. 6.)"),
        ("fig7", figure7(cells), ONLY_A_FIGURE + " (The paper's Fig. 7 bins action steps; our bins are "
         f"min-steps with lower bounds {', '.join(map(str, MIN_STEP_BINS))}; empty bins are left out.)"),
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
            f"byte for byte ({fmt(percent(check['matched'], check['compared']), 1)} %)")
