"""docs/students.md keeps its word: the rule-based example scores what the page says, with no model."""
from __future__ import annotations

import re
from pathlib import Path

import cli
import runs

ROOT = Path(__file__).resolve().parent.parent


def test_the_rule_based_example_scores_what_the_students_page_says_without_a_model(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(runs, "open_model", None)          # calling it would fail: no model is opened
    assert cli.main(["eval", "--dataset", "all", "--planner", f"{ROOT / 'examples' / 'rule_planner.py'}:RulePlanner",
                     "--run", str(tmp_path / "run")]) == 0
    out = capsys.readouterr().out
    pooled = re.search(r"pooled/plugin-rules: SR ([\d.]+) %, Exe ([\d.]+) %, GCR ([\d.]+) %", out).groups()
    page = (ROOT / "docs" / "students.md").read_text(encoding="utf-8")
    assert f"**{pooled[0]} % SR, {pooled[1]} % Exe, {pooled[2]} % GCR**" in page
    per_set = dict(re.findall(r"^(\w+)/plugin-rules: SR ([\d.]+) %", out, flags=re.M))
    names = {"indistribution": "In-Distribution", "novelscenes": "NovelScenes", "noveltasks": "NovelTasks",
             "longtasks": "LongTasks"}
    for dataset, sr in per_set.items():
        if dataset in names:
            assert f"{names[dataset]} {float(sr):.0f} %" in page
    assert float(pooled[0]) > 10
