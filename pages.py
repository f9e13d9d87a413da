"""Rendering: HTML and SVG for the report, grade pages and traces; untrusted text made safe to show.

The report (report.py) and grading (grade.py) both show text that came from outside: model
output, a student's file name, a plugin planner's name. `visible` shows control and bidirectional
characters as escapes and line breaks as spaces, so no cell breaks or reorders a line; `md` also
escapes HTML and Markdown syntax for a Markdown table cell, `html_text` HTML syntax for a page.
`html_page` wraps a body in one page with the kit's inline CSS and no external resources.

The report's figures are SVG written by hand (`bar_chart`, `line_chart`; `figure6` ... `figure_pooled`
draw the rows report.figure_rows gives), and `report_page` is its report.html: numbers in, the same
bytes out.
"""
from __future__ import annotations

import html
import math
import re
from typing import Any, Sequence

from kit import DATASET_NAMES, DATASETS

_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f\u061c\u200b-\u200f\u2028-\u202e\u2066-\u2069\ufeff]")

CSS = """body{font-family:sans-serif;margin:2em;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em;font-size:13px}
th,td{border:1px solid #bbb;padding:3px 7px;text-align:left}th{background:#eef}td.n,th.n{text-align:right}
.note{color:#555;font-size:13px;max-width:900px}figure{margin:1em 0}figcaption{font-size:13px;color:#444}"""


def visible(text: Any, limit: int | None = 300) -> str:
    """Untrusted text made inert for a terminal or a page: control and bidi characters shown as
    escapes, line breaks as spaces, cut to `limit` characters (None: not cut)."""
    text = str(text).replace("\r\n", " ").replace("\n", " ").replace("\t", " ")
    text = _CONTROL.sub(lambda m: f"\\u{ord(m.group()):04x}", text)
    return text if limit is None or len(text) <= limit else text[:limit - 1] + "…"


def md(text: Any, limit: int = 300) -> str:
    """Untrusted text for a Markdown table cell: HTML and Markdown syntax escaped."""
    text = html.escape(visible(text, limit), quote=False)
    return re.sub(r"([\\`*_\[\]|#!~])", r"\\\1", text)


def plain(text: Any, limit: int = 300) -> str:
    """Untrusted text for a Markdown table printed to a terminal: `visible`, with only `|` escaped."""
    return visible(text, limit).replace("|", "\\|")


def html_text(text: Any, limit: int | None = 300) -> str:
    """Untrusted text for an HTML page (element text or a quoted attribute): `visible`, then escaped."""
    return html.escape(visible(text, limit))


def html_page(title: str, body: str, css: str = "") -> str:
    """A self-contained HTML page in the kit's style (inline CSS, plus a page's own `css`; no external
    resources)."""
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}'
            f"</title>\n<style>{CSS}{css}</style></head>\n<body>\n<h1>{html.escape(title)}</h1>\n{body}\n"
            f"</body></html>\n")


# ----------------------------------------------------------------------------- the report's SVG figures

# The figures draw rows as report.figure_rows gives them, in table order: {"key" (method,
# configuration), "model" (the model file, None for no model), "model_label", "model_rank", "tasks",
# "sr" (pooled), "by_set" (SR per test set, None where it has no task), "by_bin" (min-step bin label ->
# {"sr", "n"}), "demos_only" (the paper's Table-3 setting)}.

# each method's name and colour in the figures, in the kit's order of methods; other planners show their
# own name, in PALETTE's rest
METHOD_STYLES = {"oracle": ("Oracle", "#555555"), "embodied": ("Embodied", "#4e79a7"),
                 "react": ("ReAct", "#f28e2b"), "mldt": ("MLDT", "#59a14f"),
                 "mldt-goal": ("MLDT-goal", "#b07aa1"), "mldt-task": ("MLDT-task", "#e15759")}
# a method's rows in table order (fine-tuned before N=3): fill tint, line dash, marker
SHADES = ((0.0, "", "dot"), (0.55, "6 3", "ring"), (0.3, "2 2", "square"), (0.75, "9 3 2 3", "ring"))
CHAR_W = 0.62          # a sans-serif character's width in font sizes, rounded up: room for every label
KEY_W = 22             # a legend key's swatch and gap
PALETTE = ("#4e79a7", "#f28e2b", "#59a14f", "#e15759", "#76b7b2", "#edc948", "#b07aa1",
           "#ff9da7", "#9c755f", "#bab0ac")
ABLATIONS = ("mldt", "mldt-goal", "mldt-task")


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


def short_labels(rows: Sequence[dict]) -> dict:
    """{key: its variant}; where the rows are of several models, each model's rows add in brackets
    its family and size ("MLDT N=3 (Gemma 3 270M)"), and where rows of one method and model would
    read alike (two adapters), each adds the left-out parts that not all of them share."""
    seen = {r["key"]: variant(r["key"][1]) for r in rows}
    model = {r["key"]: r["model"] for r in rows}
    several = len(set(model.values()) - {None}) > 1
    labels = {}
    for row in rows:
        key = row["key"]
        twins = [seen[k][1] for k in seen if k[0] == key[0] and seen[k][0] == seen[key][0] and model[k] == model[key]]
        extra = [p for p in seen[key][1][1:] if not all(p in t for t in twins)]
        if several and row["model"] is not None:
            extra.insert(0, row["model_label"])
        labels[key] = seen[key][0] + (f" ({', '.join(extra)})" if extra else "")
    return labels


def method_label(method: str) -> str:
    return METHOD_STYLES[method][0] if method in METHOD_STYLES else method


def series_name(key, labels: dict) -> str:
    return method_label(key[0]) + labels[key]


def method_colors(rows: Sequence[dict]) -> dict:
    """One colour per method, the same in every figure; other planners take the palette's rest."""
    colors = {m: color for m, (_, color) in METHOD_STYLES.items()}
    rest = [c for c in PALETTE if c not in colors.values()]
    others = sorted({r["key"][0] for r in rows} - set(colors))
    return colors | {m: rest[i % len(rest)] for i, m in enumerate(others)}


def shades(rows: Sequence[dict]) -> dict:
    """{key: SHADES entry}: a method's first row (fine-tuned, where it has one) full colour, the next
    lighter and dashed, and so on."""
    keys = [r["key"] for r in rows]
    return {k: SHADES[[j for j in keys if j[0] == k[0]].index(k) % len(SHADES)] for k in keys}


def tint(color: str, amount: float) -> str:
    """`color` mixed with white: 0 keeps it, 1 is white."""
    rgb = [int(color[i:i + 2], 16) for i in (1, 3, 5)]
    return "#" + "".join(f"{round(c + (255 - c) * amount):02x}" for c in rgb)


def kit_series(rows: Sequence[dict], shown: Sequence[dict], values) -> list[dict]:
    """Figure series for the rows `shown` (of all `rows`): short name, method colour, shade; values(row)
    per group. The oracle is a reference line, not a row to compare; a row on fewer tasks than the
    others says so."""
    labels, colors, shade = short_labels(rows), method_colors(rows), shades(rows)
    most = max((r["tasks"] for r in shown), default=0)
    return [{"name": series_name(k, labels) + (f" ({r['tasks']} tasks)" if r["tasks"] < most else ""),
             "values": values(r), "color": colors[k[0]], "tint": shade[k][0], "dash": shade[k][1],
             "marker": shade[k][2], "reference": k[0] == "oracle"} for r in shown for k in [r["key"]]]


def kit_note(rows: Sequence[dict]) -> str:
    models = {r["model"]: r for r in rows if r["model"] is not None}
    named = [f"{r['model_label']} ({m})" if r["model_label"] != m else m
             for m, r in sorted(models.items(), key=lambda item: item[1]["model_rank"])]
    return (f"kit rows: {', '.join(named) or 'no model'}; -ft: with the method's fine-tuned adapter; "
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


def figure6(rows: Sequence[dict]) -> str:
    series = kit_series(rows, rows, lambda r: r["by_set"])
    return bar_chart("fig6", "Figure 6: SR per dataset and method (kit)", [DATASET_NAMES[d] for d in DATASETS],
                     series, x_label="test set", note=kit_note(rows))


def figure7(rows: Sequence[dict], bins: Sequence[str]) -> str:
    """SR lines over the min-step bins, the oracle as a reference line; under each bin the tasks in it
    (the most any row has there: a row that covers fewer tasks says so in the legend); `bins`: every
    bin's label, in order."""
    used = sorted({b for r in rows for b in r["by_bin"]}, key=list(bins).index)
    counts = [f"n={max(r['by_bin'][b]['n'] for r in rows if b in r['by_bin'])}" for b in used]
    series = kit_series(rows, rows, lambda r: [r["by_bin"][b]["sr"] if b in r["by_bin"] else None for b in used])
    return line_chart("fig7", "Figure 7: SR against min-steps (all four sets, kit)", used, counts, series,
                      x_label="min-steps of the task (bins; n = tasks in the bin)", note=kit_note(rows))


def figure8(rows: Sequence[dict]) -> str:
    series = kit_series(rows, [r for r in rows if r["key"][0] in ABLATIONS], lambda r: r["by_set"])
    return bar_chart("fig8", "Figure 8: MLDT against its ablations (kit)",
                     [DATASET_NAMES[d] for d in DATASETS], series, x_label="test set", note=kit_note(rows))


def figure_pooled(rows: Sequence[dict], paper: dict, table: str) -> str:
    """Pooled SR per method, coloured by method: the kit's rows of that table (kit-ft full, kit N=3
    lighter) beside the paper's Table 2 or Table 3 columns (hatched), each bar named under the axis."""
    methods = [m for m in METHOD_STYLES if m in paper[table]["rows"]]     # the methods the paper's table has
    shown = [r for r in rows if (table == "table2" or r["demos_only"]) and r["key"][0] in methods]
    labels, colors, shade = short_labels(rows), method_colors(rows), shades(rows)
    names = list(dict.fromkeys(labels[r["key"]] for r in shown))
    series = []
    for name in names:
        row = {m: next((r for r in shown if r["key"][0] == m and labels[r["key"]] == name), None) for m in methods}
        series.append({"name": "kit" + name, "colors": [colors[m] for m in methods],
                       "values": [row[m]["sr"] if row[m] else None for m in methods],
                       "tint": max((shade[r["key"]][0] for r in row.values() if r), default=0.0)})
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
                     note=kit_note(rows), bar_labels=True)


# ----------------------------------------------------------------------------- report.html

def html_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def report_page(tables, figures, runs, paper: dict, spot_check: str | None) -> str:
    """report.html: each table (name, title, (header, rows), note) with its figures (name, svg, caption)
    under it, the line of the live spot check where there was one, and the runs' summaries last."""
    esc = html.escape
    parts = ['<p class="note">Every number of the kit is computed from the run records listed at the end. '
             f"The paper's numbers are labelled as the paper's; source: {esc(paper['source'])}</p>"]
    if spot_check:
        parts.append(f"<h2>Live spot check</h2><p>{esc(spot_check)}</p>")
    figure_by_name = {name: (svg, caption) for name, svg, caption in figures}
    placement = {"table2": ["fig_table2"], "table3": ["fig_table3"], "per_dataset": ["fig6", "fig8"],
                 "steps": ["fig7"]}
    for name, title, (header, rows), note in tables:
        parts += [f'<h2 id="{name}">{esc(title)}</h2>', html_table(header, rows), f'<p class="note">{esc(note)}</p>']
        for fig in placement.get(name, []):
            svg, caption = figure_by_name[fig]
            parts.append(f'<figure id="{fig}">{svg}<figcaption>{esc(caption)}</figcaption></figure>')
    parts += ['<h2 id="runs">Runs (manifest summaries)</h2>', html_table(*runs)]
    return html_page("MLDT kit report", "\n".join(parts))
