"""report.py and its rendering (pages.py): tables (Markdown + CSV), hand-written SVG figures, a
self-contained report.html that a real headless Chromium renders (not blank), the README's table."""
from __future__ import annotations

import csv
import html
import io
import json
import re
import subprocess
import xml.etree.ElementTree as ET

import pytest

import evaluate
import mldt
import pages
import report
import sim
from conftest import SETTINGS, chromium, png_pixels, reference_backend, tiny_task

FIGURES = ("fig_table2", "fig_table3", "fig6", "fig7", "fig8")
SVG = "{http://www.w3.org/2000/svg}"
TABLES = ("table1", "table2", "table3", "per_dataset", "errors", "costs", "steps", "claims", "runs")


def tiny_set(dataset):
    """The tiny tasks these tests' runs are made of, as the report loads a run's set."""
    return [tiny_task(i, dataset) for i in range(8)]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Real runs (oracle; Embodied with N=3 and a scripted backend that fails some tasks) on tiny
    tasks in two datasets, and the report built from them."""
    root = tmp_path_factory.mktemp("runs")
    tasks = {d: [tiny_task(i, d) for i in range(4)] for d in ("indistribution", "longtasks")}
    dirs = []
    for dataset, ts in tasks.items():
        settings = SETTINGS | {"dataset": dataset}
        dirs.append(root / "oracle" / dataset)
        evaluate.run(ts, mldt.make_planner("oracle"), None, dirs[-1], settings | {"method": "oracle"},
                     progress=False)
        dirs.append(root / "embodied" / dataset)
        evaluate.run(ts, mldt.make_planner("embodied"), reference_backend(ts, broken={"t001", "t002"}),
                     dirs[-1], settings | {"demos": 3}, progress=False)
    out = root / "report"
    path = report.build_report(dirs, out, tasks_by_dataset=tasks, load=tiny_set)
    return out, path, dirs


def test_every_table_is_written_as_markdown_and_csv(built):
    out, _, _ = built
    for name in TABLES:
        md = (out / f"{name}.md").read_text()
        rows = list(csv.reader(io.StringIO((out / f"{name}.csv").read_text())))
        assert md.count("\n") == len(rows) + 1, name        # header, rule, one line per row
        assert all(len(r) == len(rows[0]) for r in rows), name


def test_the_readme_table_is_written_beside_the_tables(built):
    out, _, _ = built
    assert (out / "readme_table.md").read_text().splitlines()[2:] == [
        "| - | Oracle | no model (the upper bound) | 8 | 100.00 | 100.00 |",
        "| scripted | Embodied | N=3 demos, no tuning | 8 | 50.00 | 100.00 |"]


def test_table2_pools_our_runs_and_quotes_the_papers(built):
    out, _, dirs = built
    rows = list(csv.DictReader(io.StringIO((out / "table2.csv").read_text())))
    ours = {r["method"]: r for r in rows}
    # 2 of the 4 tasks per set answered with nothing: an empty plan, executable and unsuccessful
    assert ours["embodied"]["SR / Exe (ours, pooled)"].startswith("50.00 / 100.00")
    assert "(8 tasks, 2/4 sets)" in ours["embodied"]["SR / Exe (ours, pooled)"]
    assert ours["embodied"]["Llama-13B (paper, fine-tuned)"] == "78.25 / 90.00"      # the paper's Table 2
    assert ours["oracle"]["SR / Exe (ours, pooled)"].startswith("100.00 / 100.00")


def test_table3_holds_demo_runs_with_longtasks_and_the_papers_gpt_numbers(built):
    out, _, _ = built
    rows = list(csv.DictReader(io.StringIO((out / "table3.csv").read_text())))
    assert [r["method"] for r in rows] == ["embodied"]
    assert rows[0]["GPT-4, LongTasks (paper)"] == "74.00 / 80.00"
    assert rows[0]["SR / Exe LongTasks (ours)"].startswith("50.00 / 100.00")


def test_table1_computes_the_papers_columns(built):
    out, _, _ = built
    rows = {r["dataset"]: r for r in csv.DictReader(io.StringIO((out / "table1.csv").read_text()))}
    tasks = [tiny_task(i) for i in range(4)]
    goals = sum(len(t.goal) for t in tasks) / 4
    assert rows["In-Distribution"]["goals number (ours)"] == f"{goals:.2f}"
    assert rows["In-Distribution"]["goals number (paper)"] == "3.40"
    assert rows["NovelScenes"]["tasks"] == "-"


def test_stats_follow_complexity_calculation():
    task = tiny_task(3)            # inside_milk_149: 4, closed_149: 1
    stats = report.dataset_stats([task])
    assert stats["goals number"] == 2
    assert stats["objects number"] == 4 + 1           # milks to move + one target id
    assert stats["objects variety"] == 2              # {milk} and {149}


def test_figures_are_valid_svg_with_axes_legends_and_the_papers_bars(built):
    out, _, _ = built
    for name in FIGURES:
        root = ET.fromstring((out / f"{name}.svg").read_text())
        assert root.tag == "{http://www.w3.org/2000/svg}svg", name
        texts = [t.text for t in root.iter(SVG + "text")]
        assert "SR (%)" in texts, name
    pooled = (out / "fig_table2.svg").read_text()
    assert "paper: Llama-13B" in pooled and "kit N=3" in pooled and "url(#fig-table2-h" in pooled
    fig6 = ET.fromstring((out / "fig6.svg").read_text())
    bars = [r for r in fig6.iter(SVG + "rect") if r.find(SVG + "title") is not None]
    assert len(bars) == 2                            # Embodied on the 2 datasets with runs
    assert len([x for x in fig6.iter(SVG + "line") if x.get("class") == "reference"]) == 2     # the oracle


def test_the_page_is_self_contained_and_labels_the_papers_numbers(built):
    _, path, _ = built
    page = path.read_text()
    assert page.count("<svg") == len(FIGURES)
    for external in ("http://", "https://", "src=", "<link", "@import"):
        assert external not in page.replace('xmlns="http://www.w3.org/2000/svg"', ""), external
    assert "only as a figure" in page and "(paper" in page
    assert page.count("<table>") == len(TABLES)


def test_same_runs_give_the_same_tables(built, tmp_path):
    out, _, dirs = built
    again = report.build_report(dirs, tmp_path, tasks_by_dataset={}, load=tiny_set)
    for name in ("table2", "table3", "per_dataset", "errors", "steps"):
        assert (tmp_path / f"{name}.csv").read_bytes() == (out / f"{name}.csv").read_bytes()
    assert (tmp_path / "fig6.svg").read_bytes() == (out / "fig6.svg").read_bytes()
    assert again.name == "report.html"


# ----------------------------------------------------------------------------- figures at a glance

MODEL = "SmolLM2-135M-Instruct.Q4_1.gguf"
ROWS = (("oracle", None, 0), ("embodied", "smollm2-135m-embodied.gguf", 0), ("embodied", None, 3),
        ("mldt", "smollm2-135m-mldt.gguf", 0), ("mldt", None, 3), ("mldt-task", None, 3))
PAPER_TABLE2 = ["paper: Bloom-3B", "paper: Bloom-7B", "paper: ChatGLM-6B", "paper: Llama-7B", "paper: Llama-13B"]


@pytest.fixture(scope="module")
def shipped_like(tmp_path_factory):
    """Rows laid out as the shipped ones: per method a fine-tuned row (adapter, N=0) and an N=3 row of
    one model with a long file name, whose full labels differ only after 40 characters; MLDT-task N=3
    on one set only. The report built from them."""
    root = tmp_path_factory.mktemp("shipped_like")
    tasks = {d: [tiny_task(i, d) for i in range(4)] for d in ("indistribution", "longtasks")}
    dirs = []
    for method, adapter, demos in ROWS:
        for dataset, ts in tasks.items():
            if method == "mldt-task" and dataset == "longtasks":
                continue
            backend = None
            if method != "oracle":
                backend = reference_backend(ts, method, broken={"t001"} if demos else {"t002", "t003"})
                backend._identity = {"kind": "scripted", "model": f"models/{MODEL}"} | (
                    {"adapter": f"adapters/{adapter}", "adapter_sha256": "a" * 64} if adapter else {})
            dirs.append(root / f"{method}-{adapter or demos}" / dataset)
            evaluate.run(ts, mldt.make_planner(method), backend, dirs[-1],
                         SETTINGS | {"dataset": dataset, "method": method, "demos": demos}, progress=False)
    out = root / "report"
    return out, report.build_report(dirs, out, tasks_by_dataset=tasks, load=tiny_set)


def svg_of(out, name):
    return ET.fromstring((out / f"{name}.svg").read_text())


def texts_of(root, kind: str) -> list[str]:
    return [t.text for t in root.iter(SVG + "text") if t.get("class") == kind]


def swatches(root) -> dict:
    """{legend text: its swatch's (colour, fill or dash)}."""
    found = {}
    for key in (g for g in root.iter(SVG + "g") if g.get("class") == "key"):
        mark = next(e for e in key if e.tag in (SVG + "rect", SVG + "line"))
        found[key.find(SVG + "text").text] = (mark.get("stroke"), mark.get("fill") or mark.get("stroke-dasharray"))
    return found


def test_a_row_scored_under_older_rule_options_says_so_in_its_label():
    manifest = {"backend": {"kind": "scripted", "model": "m.gguf"}, "settings": {"demos": 3, "rules": "mldt"}}
    assert report.config_label(manifest) == "m, N=3, without unity"            # no rule_options: legacy
    manifest["settings"]["rule_options"] = sorted(sim.DEFAULT_OPTIONS["mldt"])
    assert report.config_label(manifest) == "m, N=3"
    assert pages.variant("m, +a, N=0, without unity") == ("-ft without unity", ["m", "+a"])


def test_legends_name_each_row_shortly_and_distinctly(shipped_like):
    out, _ = shipped_like
    rows = ["Oracle", "Embodied-ft", "Embodied N=3", "MLDT-ft", "MLDT N=3", "MLDT-task N=3 (4 tasks)"]
    assert texts_of(svg_of(out, "fig6"), "legend") == rows
    assert texts_of(svg_of(out, "fig7"), "legend") == rows
    assert texts_of(svg_of(out, "fig8"), "legend") == ["MLDT-ft", "MLDT N=3", "MLDT-task N=3 (4 tasks)"]
    pooled = svg_of(out, "fig_table2")
    assert texts_of(pooled, "legend") == []             # each bar is named under the axis instead
    assert texts_of(pooled, "bar-label") == (["kit-ft", "kit N=3"] + PAPER_TABLE2) * 3
    # Table 3's setting: demos, no adapter
    assert texts_of(svg_of(out, "fig_table3"), "bar-label") == ["kit N=3", "paper: GPT-3.5", "paper: GPT-4"] * 3
    for name in FIGURES:                                # the model the short labels leave out
        assert MODEL[:-5] in texts_of(svg_of(out, name), "note")[0], name
    table2 = (out / "table2.md").read_text()            # the tables keep the full configuration
    assert f"| mldt | SmolLM2 135M | {MODEL[:-5]}, +smollm2-135m-mldt, N=0 |" in table2


def test_one_colour_per_method_and_a_shade_per_row(shipped_like):
    out, _ = shipped_like
    for name in ("fig6", "fig7"):
        keys = swatches(svg_of(out, name))
        colour = {label: stroke for label, (stroke, _) in keys.items()}
        assert colour["Embodied-ft"] == colour["Embodied N=3"] and colour["MLDT-ft"] == colour["MLDT N=3"]
        assert keys["Embodied-ft"] != keys["Embodied N=3"] and keys["MLDT-ft"] != keys["MLDT N=3"], name
        methods = [colour[m] for m in ("Oracle", "Embodied-ft", "MLDT-ft", "MLDT-task N=3 (4 tasks)")]
        assert len(set(methods)) == 4, name
    mldt_colour = swatches(svg_of(out, "fig6"))["MLDT-ft"][0]
    assert swatches(svg_of(out, "fig8"))["MLDT-ft"][0] == mldt_colour
    bars = [r for r in svg_of(out, "fig_table2").iter(SVG + "rect") if r.find(SVG + "title") is not None]
    assert {b.get("stroke") for b in bars if b.find(SVG + "title").text.startswith("kit-ft, MLDT")} \
        == {mldt_colour}


def test_each_method_of_the_kit_has_a_row_place_a_name_and_a_colour_of_its_own():
    import kit
    assert report.METHOD_ORDER[0] == "oracle" and set(report.METHOD_ORDER) == set(kit.METHODS)
    assert list(pages.METHOD_STYLES) == list(report.METHOD_ORDER)
    colours = [colour for _, colour in pages.METHOD_STYLES.values()]
    assert len(set(colours)) == len(colours)
    assert set(kit.DATASET_NAMES) == set(kit.DATASETS)
    assert pages.method_label("my-plugin") == "my-plugin" and pages.method_label("react") == "ReAct"


def test_figure7_is_lines_over_the_bins_with_each_bins_task_count(shipped_like):
    out, _ = shipped_like
    fig7 = svg_of(out, "fig7")
    assert not [r for r in fig7.iter(SVG + "rect") if r.find(SVG + "title") is not None]      # no bars
    lines = [p for p in fig7.iter(SVG + "polyline")]
    assert len([p for p in lines if p.get("class") == "series"]) == 5          # one per row but the oracle
    oracle = [p.get("points").split() for p in lines if p.get("class") == "reference"]
    assert len(oracle) == 1 and len({xy.split(",")[1] for xy in oracle[0]}) == 1     # flat: 100 % everywhere
    texts = [t.text for t in fig7.iter(SVG + "text")]
    assert texts.index("0-9") < texts.index("10-19") < texts.index("20-29")
    # min-steps 6, 12, 18, 24 per set (tiny_task 0-3), two sets
    assert texts_of(fig7, "count") == ["n=2", "n=4", "n=2"]


def test_rows_that_would_read_alike_add_what_tells_them_apart():
    m, q = "SmolLM2-135M-Instruct.Q4_1", "Qwen2.5-0.5B-Instruct-Q4_K_M"
    keys = [("mldt", f"{m}, N=3"), ("mldt", f"{q}, N=3"), ("react", f"{m}, N=3"),
            ("mldt", f"{m}, +smollm2-135m-mldt, N=0, adapter aaaaaaaa"),
            ("mldt", f"{m}, +smollm2-135m-mldt, N=0, adapter bbbbbbbb"),
            ("embodied", f"{m}, +smollm2-135m-embodied, N=3, grammar"), ("oracle", "no model")]
    names = [pages.series_name(k, pages.short_labels([report.row_names(k) for k in keys])) for k in keys]
    s = "SmolLM2 135M"                  # the registry's name of m; q is a file the registry does not know
    assert names == [f"MLDT N=3 ({s})", f"MLDT N=3 ({q})", f"ReAct N=3 ({s})", f"MLDT-ft ({s}, adapter aaaaaaaa)",
                     f"MLDT-ft ({s}, adapter bbbbbbbb)", f"Embodied-ft N=3 grammar ({s})", "Oracle"]
    alone = [k for k in keys if q not in k[1]]                  # one model: its name goes without saying
    names = [pages.series_name(k, pages.short_labels([report.row_names(k) for k in alone])) for k in alone]
    assert names == ["MLDT N=3", "ReAct N=3", "MLDT-ft (adapter aaaaaaaa)", "MLDT-ft (adapter bbbbbbbb)",
                     "Embodied-ft N=3 grammar", "Oracle"]


def test_two_models_stand_side_by_side_named_by_family_and_size(tmp_path):
    """Rows of the default model and of Gemma 3 270M (issue 33): every table has a model column, each
    method's rows of the two models are adjacent (the smaller model first, whatever the run order),
    and every figure's legend names each row's model."""
    tasks = [tiny_task(i, "indistribution") for i in range(3)]
    dirs = []
    for model, method, demos in (("gemma-3-270m-q4_k_m", "mldt", 3), ("gemma-3-270m-q4_k_m", "embodied", 3),
                                 (MODEL[:-5], "mldt", 3), (MODEL[:-5], "embodied", 3), (None, "oracle", 0)):
        backend = None
        if model:
            backend = reference_backend(tasks, method, broken={"t001"} if model == MODEL[:-5] else set())
            backend._identity = {"kind": "scripted", "model": f"models/{model}.gguf"}
        dirs.append(tmp_path / f"{method}-{model}")
        evaluate.run(tasks, mldt.make_planner(method), backend, dirs[-1],
                     SETTINGS | {"method": method, "demos": demos}, progress=False)
    out = tmp_path / "report"
    report.build_report(dirs, out, tasks_by_dataset={"indistribution": tasks}, load=tiny_set)
    for name in ("table2", "table3", "per_dataset", "errors", "costs", "steps"):
        rows = list(csv.DictReader(io.StringIO((out / f"{name}.csv").read_text())))
        assert [(r["method"], r["model"]) for r in rows if r["method"] != "oracle"] == [
            ("embodied", "SmolLM2 135M"), ("embodied", "Gemma 3 270M"),
            ("mldt", "SmolLM2 135M"), ("mldt", "Gemma 3 270M")], name
    table3 = {(r["method"], r["model"]): r for r in csv.DictReader(io.StringIO((out / "table3.csv").read_text()))}
    assert table3[("mldt", "Gemma 3 270M")]["SR / Exe all sets (ours)"].startswith("100.00")
    assert table3[("mldt", "SmolLM2 135M")]["SR / Exe all sets (ours)"].startswith("66.67")
    legends = ["Oracle", "Embodied N=3 (SmolLM2 135M)", "Embodied N=3 (Gemma 3 270M)",
               "MLDT N=3 (SmolLM2 135M)", "MLDT N=3 (Gemma 3 270M)"]
    assert texts_of(svg_of(out, "fig6"), "legend") == legends
    assert texts_of(svg_of(out, "fig7"), "legend") == legends
    assert texts_of(svg_of(out, "fig8"), "legend") == legends[3:]
    assert texts_of(svg_of(out, "fig_table3"), "bar-label")[:2] == ["kit N=3 (SmolLM2 135M)", "kit N=3 (Gemma 3 270M)"]
    note = texts_of(svg_of(out, "fig6"), "note")[0]
    assert "SmolLM2 135M (SmolLM2-135M-Instruct.Q4_1), Gemma 3 270M (gemma-3-270m-q4_k_m)" in note


# ----------------------------------------------------------------------------- headless browser

@pytest.mark.skipif(chromium() is None, reason="no Chromium here (apt-get install chromium)")
def test_report_renders_in_headless_chromium(built, tmp_path):
    _, path, _ = built
    shot = tmp_path / "shot.png"
    subprocess.run([chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                    "--disable-background-networking", "--disable-component-update", "--disable-sync",
                    f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1200,1600",
                    f"--screenshot={shot}", path.resolve().as_uri()],
                   check=True, capture_output=True, timeout=120)
    width, height, channels, rows = png_pixels(shot.read_bytes())
    assert (width, height) == (1200, 1600)
    coloured = dark = 0
    for row in rows[::4]:
        for x in range(0, width * channels, channels * 4):
            r, g, b = row[x], row[x + 1], row[x + 2]
            dark += r + g + b < 200                     # text and axes
            coloured += max(r, g, b) - min(r, g, b) > 60  # the bars of the figures
    assert dark > 500, "the page rendered without text"
    assert coloured > 200, "the page rendered without coloured bars"


FITS = """<script>
const cut = [];
let seen = 0;
for (const figure of document.querySelectorAll("figure")) {
  const box = figure.querySelector("svg").getBoundingClientRect();
  for (const text of figure.querySelectorAll("svg text")) {
    seen += 1;
    const r = text.getBoundingClientRect();
    if (r.width === 0 || r.left < box.left || r.right > box.right || r.top < box.top || r.bottom > box.bottom)
      cut.push(figure.id + ": " + text.textContent);
  }
}
const pre = document.createElement("pre");
pre.id = "cut";
pre.textContent = JSON.stringify({seen, cut});
document.body.append(pre);
</script>"""


@pytest.mark.skipif(chromium() is None, reason="no Chromium here (apt-get install chromium)")
def test_no_label_of_a_figure_is_cut_off_in_headless_chromium(shipped_like, tmp_path):
    """Chromium lays the page out; every text of every figure (legends, bar names, notes) lies
    inside its figure."""
    _, path = shipped_like
    page = tmp_path / "report.html"
    page.write_text(path.read_text().replace("</body>", FITS + "</body>"))
    dom = subprocess.run([chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                          "--disable-background-networking", "--disable-component-update", "--disable-sync",
                          f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1300,1600",
                          "--dump-dom", page.resolve().as_uri()],
                         check=True, capture_output=True, text=True, timeout=120).stdout
    found = re.search(r'<pre id="cut">(.*?)</pre>', dom, re.S)
    assert found, "the check did not run"
    fits = json.loads(html.unescape(found.group(1)))
    assert fits["seen"] > 100 and fits["cut"] == []


def test_two_adapters_of_one_file_name_get_rows_of_their_own(tmp_path):
    """A retrained adapter kept beside the old one under the same file name: each keeps its own row,
    labelled by its checksum, instead of one run hiding the other."""
    tasks = [tiny_task(i, "indistribution") for i in range(3)]
    dirs = []
    for sha, broken in (("a" * 64, {"t001"}), ("b" * 64, set())):
        backend = reference_backend(tasks, broken=broken)
        backend._identity = {"kind": "scripted", "adapter": "smollm2-135m-embodied.gguf", "adapter_sha256": sha}
        dirs.append(tmp_path / sha[0])
        evaluate.run(tasks, mldt.make_planner("embodied"), backend, dirs[-1], SETTINGS, progress=False)
    cells = report.gather(dirs, tiny_set)
    labels = sorted(label for _, label in cells)
    assert labels == ["scripted, +smollm2-135m-embodied, N=0, adapter aaaaaaaa",
                      "scripted, +smollm2-135m-embodied, N=0, adapter bbbbbbbb"]
    rows = [cells[("embodied", label)]["indistribution"]["records"] for label in labels]
    assert [len(r) for r in rows] == [3, 3]
    assert [report.metrics(r)["success"] for r in rows] == [2, 3]      # each row holds its own run
    alone = report.gather(dirs[:1], tiny_set)
    assert list(alone) == [("embodied", "scripted, +smollm2-135m-embodied, N=0")]
    (dirs[1] / "manifest.json").write_text((dirs[1] / "manifest.json").read_text().replace("b" * 64, ""))
    assert sorted(label for _, label in report.gather(dirs, tiny_set)) == [   # not a second adapter, but not the same row
        "scripted, +smollm2-135m-embodied, N=0, adapter_sha256 aaaaaaaa",
        "scripted, +smollm2-135m-embodied, N=0, adapter_sha256 none"]


def _run_as(tmp_path, name, identity, tasks, broken=(), planner=None):
    backend = reference_backend(tasks, broken=broken)
    backend._identity = identity
    evaluate.run(tasks, planner or mldt.make_planner("embodied"), backend, tmp_path / name, SETTINGS, progress=False)
    return tmp_path / name


def test_a_users_run_gets_its_own_labelled_row_beside_the_shipped_one(tmp_path):
    """A run over HTTP, or with another setting, of a row's model is a row of its own, labelled by what
    differs; a run that truly is the same row still merges with it (the one with more records kept)."""
    tasks = [tiny_task(i, "indistribution") for i in range(3)]
    local = {"kind": "llama.cpp", "model": "m.gguf", "model_sha256": "c" * 64, "repeat_penalty": 1.0,
             "loop_stop": "loop-v1"}
    served = {"kind": "openai-http", "api": "completions", "model": "m.gguf", "model_sha256": None,
              "repeat_penalty": 1.0, "top_k": 40, "loop_stop": "loop-v1"}
    dirs = [_run_as(tmp_path, "shipped", local, tasks), _run_as(tmp_path, "http", served, tasks, broken={"t001"}),
            _run_as(tmp_path, "penalty", {**local, "repeat_penalty": 1.1}, tasks),
            _run_as(tmp_path, "again", local, tasks[:2])]
    cells = report.gather(dirs, tiny_set)
    assert sorted(label for _, label in cells) == [
        "m, N=0, kind llama.cpp, repeat_penalty 1.0", "m, N=0, kind llama.cpp, repeat_penalty 1.1",
        "m, N=0, kind openai-http, repeat_penalty 1.0"]
    rows = {label: cell["indistribution"] for (_, label), cell in cells.items()}
    assert [len(c["records"]) for c in rows.values()] == [3, 3, 3]
    assert rows["m, N=0, kind llama.cpp, repeat_penalty 1.0"]["dir"] == dirs[0]
    assert report.metrics(rows["m, N=0, kind openai-http, repeat_penalty 1.0"]["records"])["success"] == 2
    assert list(report.gather(dirs[:1], tiny_set)) == [("embodied", "m, N=0")]      # alone, a row keeps its plain label


class _MismatchPlanner:
    """A planner plugin whose plan names milk 301 a cup (a model's slip that the real models make)."""
    name = "mismatch"

    def plan(self, task, backend):
        return mldt.PlanResult(plan=["[walk] <kitchentable> (123)", "[grab] <cup> (301)"])


def test_a_name_mismatch_is_a_record_diagnostic_and_counted_in_the_error_breakdown():
    task = tiny_task(1)
    record = evaluate.run_task(task, _MismatchPlanner(), None, options=sim.LEGACY_OPTIONS["mldt"])   # a name check
    assert (record["executable"], record["error_type"], record["name_mismatches"]) == (False, "unknown_object", [])
    unity = evaluate.run_task(task, _MismatchPlanner(), None)        # mldt's default, with UNITY: by id
    assert unity["executable"] and unity["name_mismatches"] == [[1, "cup", 301, "milk"]]
    cells = {("mismatch", "n0"): {"indistribution": {"records": [record, unity, unity]}}}
    header, rows = report.error_table(cells)
    assert rows[0][header.index("name mismatch (tasks)")] == "2"


def test_report_leaves_out_an_assignments_run_across_sets_and_builds_the_rest(tmp_path, capsys):
    """`mldt grade --planners` writes runs of an assignment, with no single set: a folder holding one
    must not stop `mldt report` over its parent."""
    import cli
    import runs
    runs.evaluate_dataset("indistribution", "oracle", None, tmp_path / "runs" / "oracle" / "indistribution",
                          limit=2, progress=False)
    across = tmp_path / "runs" / "grades" / "runs" / "rule_planner"
    across.mkdir(parents=True)
    manifest = json.loads((tmp_path / "runs" / "oracle" / "indistribution" / "manifest.json").read_text())
    manifest["settings"] = {k: v for k, v in manifest["settings"].items() if k != "dataset"} | {"assignment": "hw"}
    (across / "manifest.json").write_text(json.dumps(manifest))
    (across / "records.jsonl").write_text("")
    assert cli.main(["report", "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "report")]) == 0
    err = capsys.readouterr().err
    assert "left out 1 run(s) of an assignment across sets" in err and "rule_planner" in err
    assert (tmp_path / "report" / "report.html").exists()

