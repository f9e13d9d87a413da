"""`mldt eval --planner FILE.py:Class`: a student's planner runs through the same run machinery as
the built-in methods, and a changed plugin file makes resuming refuse."""
from __future__ import annotations

import json

import cli

PLUGIN = '''
import oracle
from mldt import PlanResult


class OraclePlugin:
    name = "{name}"
    uses_model = False

    def plan(self, task, backend):
        return PlanResult(plan=oracle.oracle_plan(task.scene, task.goal))
'''


def eval_plugin(path, run_dir) -> int:
    return cli.main(["eval", "--dataset", "indistribution", "--planner", f"{path}:OraclePlugin",
                     "--limit", "2", "--run", str(run_dir)])


def test_plugin_planner_is_evaluated_and_recorded(tmp_path, capsys):
    plugin = tmp_path / "student.py"
    plugin.write_text(PLUGIN.format(name="student-oracle"))
    run_dir = tmp_path / "run"
    assert eval_plugin(plugin, run_dir) == 0
    records = [json.loads(line) for line in (run_dir / "records.jsonl").read_text().splitlines()]
    assert len(records) == 2 and all(r["success"] and r["executable"] for r in records)
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["settings"]["method"] == "plugin-student-oracle"
    assert manifest["settings"]["plugin"]["source"] == "student.py"
    assert "SR 100" in capsys.readouterr().out

    plugin.write_text(PLUGIN.format(name="student-oracle") + "\n# edited\n")
    assert eval_plugin(plugin, run_dir) == 2           # the code changed: resuming is refused
    assert "plugin" in capsys.readouterr().err


def test_plugin_that_cannot_load_is_a_clear_error(tmp_path, capsys):
    missing = tmp_path / "nope.py"
    assert eval_plugin(missing, tmp_path / "run") == 2
    assert "nope.py" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
