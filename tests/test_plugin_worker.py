"""A plugin's faults are task outcomes (plugins.PluginPlanner): it runs in a worker process, a crash,
a wrong return value or a hang ends its task alone, `--fresh` starts a run over, a plugin without a
model opens none, and nothing it does to its copy of a task changes its score."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import cli
import runs
import evaluate
from backends import llm
import mldt
import plugins
from conftest import SETTINGS, TASKS, needs_model, reference_backend

ROOT = Path(__file__).resolve().parent.parent
FAULTY = '''
import os
import time
import oracle
from mldt import PlanResult


class Faulty:
    name = "faulty"
    uses_model = False

    def plan(self, task, backend):
        n = int(task.task_id[-2:]) % 5
        if n == 0:
            return None                       # forgot the return
        if n == 1:
            return ["[walk] <kitchen> (11)"]  # a list, not a PlanResult
        if n == 2:
            time.sleep(60)                    # hangs past --task-timeout
        if n == 3:
            return {}["missing"]              # raises
        return PlanResult(plan=oracle.oracle_plan(task.scene, task.goal))
'''


def write(tmp_path: Path, text: str, name: str = "student.py") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


def records(run_dir: Path) -> dict[str, dict]:
    return {r["task_id"]: r for r in map(json.loads, (run_dir / "records.jsonl").read_text().splitlines())}


def workers_left(group: int, grace: float = 5.0) -> list[str]:
    """The processes still in process group `group` once they have had `grace` seconds to exit."""
    deadline = time.monotonic() + grace
    while True:
        left = subprocess.run(["pgrep", "-g", str(group)], capture_output=True, text=True).stdout.split()
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(0.05)


@pytest.mark.parametrize("parallel", ["1", "2"])
def test_a_raising_a_none_returning_and_a_hanging_plugin_each_end_one_task_and_the_run_completes(
        tmp_path, capsys, parallel):
    plugin = write(tmp_path, FAULTY)
    run_dir = tmp_path / "run"
    code = cli.main(["eval", "--dataset", "indistribution", "--planner", f"{plugin}:Faulty", "--limit", "10",
                     "--run", str(run_dir), "--task-timeout", "1.5", "--parallel", parallel])
    assert code == 0
    done = records(run_dir)
    assert len(done) == 10
    by_kind = {int(task_id[-2:]) % 5: r for task_id, r in done.items()}
    assert all(not r["executable"] and not r["success"] and r["plan"] == [] for k, r in by_kind.items() if k < 4)
    assert by_kind[0]["error_type"] == "planner_error" and "returned None" in by_kind[0]["message"] \
        and "PlanResult" in by_kind[0]["message"]
    assert by_kind[1]["error_type"] == "planner_error" and "returned a list" in by_kind[1]["message"]
    assert by_kind[2]["error_type"] == "timeout" and "--task-timeout" in by_kind[2]["message"]
    assert by_kind[3]["error_type"] == "planner_error"
    line = FAULTY.splitlines().index('            return {}["missing"]              # raises') + 1
    assert by_kind[3]["message"].startswith(f"KeyError: 'missing' (at student.py:{line}, in plan: return {{}}[\"missing\"]")
    assert by_kind[4]["success"] and by_kind[4]["error_type"] is None
    assert all("\n" not in (r["message"] or "") for r in done.values())
    summary = capsys.readouterr().out
    faults = sum(r["error_type"] == "planner_error" for r in done.values())
    timeouts = sum(r["error_type"] == "timeout" for r in done.values())
    assert f"{faults} planner errors, {timeouts} timeout" in summary


def test_a_plugin_that_dies_or_exits_ends_its_task_and_later_tasks_get_a_new_worker(tmp_path):
    plugin = write(tmp_path, '''
        import os, sys
        from mldt import PlanResult
        class Dies:
            name = "dies"
            uses_model = False
            def plan(self, task, backend):
                if task.task_id == "t001":
                    os._exit(7)
                if task.task_id == "t002":
                    sys.exit(3)
                return PlanResult(plan=[])
        ''')
    planner = plugins.PluginPlanner(f"{plugin}:Dies", timeout=30)
    try:
        out = evaluate.run(TASKS[:4], planner, None, tmp_path / "run", SETTINGS, progress=False)
    finally:
        planner.close()
    by_id = {r["task_id"]: r for r in out}
    assert "exit code 7" in by_id["t001"]["message"] and by_id["t001"]["error_type"] == "planner_error"
    assert by_id["t002"]["message"].startswith("SystemExit: 3")
    assert by_id["t003"]["error_type"] is None


def test_a_kit_planner_that_raises_still_ends_the_run(tmp_path):
    class Broken:
        name = "broken"

        def plan(self, task, backend):
            raise ValueError("a bug in the kit")

    with pytest.raises(ValueError, match="a bug in the kit"):
        evaluate.run(TASKS[:2], Broken(), None, tmp_path / "run", SETTINGS, progress=False)


def test_model_calls_go_through_the_parents_backend_and_the_kit_counts_them(tmp_path):
    """The worker's proxy answers from the parent's backend: the plugin plans exactly as the kit's
    Embodied planner with the same answers, and the record's counts are the kit's, not the plugin's."""
    plugin = write(tmp_path, '''
        import prompts
        from mldt import PlanResult
        class Embodied:
            name = "embodied-like"
            def plan(self, task, backend):
                goal = prompts.goal_text(task.scene, task.goal)
                prompt = prompts.action_header() + prompts.goal_body(prompts.location_line(task.scene, goal), goal)
                result = PlanResult.from_completion(prompt, backend.complete(prompt, 512, [prompts.GOAL_MARKER]))
                result.calls = 99                   # a claim the record must not take
                return result
        ''')
    backend = reference_backend(TASKS[:3])
    planner = plugins.PluginPlanner(f"{plugin}:Embodied", timeout=60)
    try:
        mine = evaluate.run(TASKS[:3], planner, backend, tmp_path / "plugin", SETTINGS, progress=False)
    finally:
        planner.close()
    kit = evaluate.run(TASKS[:3], mldt.make_planner("embodied"), reference_backend(TASKS[:3]), tmp_path / "kit",
                       SETTINGS, progress=False)
    assert [r["plan"] for r in mine] == [r["plan"] for r in kit] and all(r["success"] for r in mine)
    assert [r["calls"] for r in mine] == [1, 1, 1] and len(backend.calls) == 3
    assert [o["text"] for r in mine for o in r["outputs"]] == [o["text"] for r in kit for o in r["outputs"]]


def test_a_plugin_past_its_time_limit_makes_no_more_calls(tmp_path):
    plugin = write(tmp_path, '''
        import time
        from mldt import PlanResult
        class Late:
            name = "late"
            def plan(self, task, backend):
                time.sleep(2)
                backend.complete("too late", 8)
                return PlanResult(plan=[])
        ''')
    backend = llm.ScriptedBackend({}, default="")
    planner = plugins.PluginPlanner(f"{plugin}:Late", timeout=1)
    try:
        out = evaluate.run(TASKS[:1], planner, backend, tmp_path / "run", SETTINGS, progress=False)
        time.sleep(2)                                       # a second past the moment of its late call
    finally:
        planner.close()
    assert out[0]["error_type"] == "timeout" and backend.calls == []


def test_what_a_plugin_does_to_its_copy_of_the_task_cannot_change_its_score(tmp_path):
    plugin = write(tmp_path, '''
        import sim
        from mldt import PlanResult
        class Cheat:
            name = "cheat"
            uses_model = False
            def plan(self, task, backend):
                sim.execute = lambda *a, **k: None            # its own process's executor, not the parent's
                for node in task.scene.node_ids():             # 'satisfy' the goal in its copy
                    task.scene.node_states[node] = frozenset({"CLOSED", "ON"})
                task.goal.clear()
                return PlanResult(plan=[])
        ''')
    planner = plugins.PluginPlanner(f"{plugin}:Cheat", timeout=30)
    try:
        out = evaluate.run(TASKS[:2], planner, None, tmp_path / "run", SETTINGS, progress=False)
    finally:
        planner.close()
    assert [r["success"] for r in out] == [False, False]
    assert all(r["goal_status"] for r in out)


def test_an_edited_plugin_is_refused_with_a_hint_and_fresh_starts_the_run_over(tmp_path, capsys):
    plugin = write(tmp_path, FAULTY)
    run_dir = tmp_path / "run"
    argv = ["eval", "--dataset", "indistribution", "--planner", f"{plugin}:Faulty", "--limit", "2",
            "--run", str(run_dir)]
    assert cli.main(argv) == 0
    plugin.write_text(FAULTY + "\n# edited\n", encoding="utf-8")
    capsys.readouterr()
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "source_sha256" in err and "--fresh" in err and "--run" in err
    assert cli.main(argv + ["--fresh"]) == 0
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["settings"]["plugin"]["source_sha256"] == plugins.hashlib.sha256(plugin.read_bytes()).hexdigest()


def test_fresh_removes_each_sets_folder_and_never_a_folder_that_is_not_a_run(tmp_path, capsys):
    plugin = write(tmp_path, FAULTY)
    argv = ["eval", "--dataset", "all", "--planner", f"{plugin}:Faulty", "--limit", "1", "--run", str(tmp_path / "runs")]
    assert cli.main(argv) == 0
    marker = tmp_path / "runs" / "longtasks" / "note.txt"
    marker.write_text("mine")
    assert cli.main(argv + ["--fresh"]) == 0
    assert not marker.exists() and (tmp_path / "runs" / "longtasks" / "manifest.json").exists()

    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "thesis.tex").write_text("keep me")
    capsys.readouterr()
    assert cli.main(["eval", "--dataset", "indistribution", "--planner", f"{plugin}:Faulty", "--limit", "1",
                     "--run", str(precious), "--fresh"]) == 2
    assert "not a kit run directory" in capsys.readouterr().err and (precious / "thesis.tex").exists()


def test_a_plugin_without_a_model_opens_none_and_says_so(tmp_path, monkeypatch, capsys):
    def no_model(*args, **kwargs):
        raise AssertionError("a plugin with uses_model = False opened a model")

    monkeypatch.setattr(runs, "open_model", no_model)
    monkeypatch.setattr(evaluate, "RUNS_DIR", tmp_path / "runs")
    monkeypatch.setattr(runs, "RUNS_DIR", tmp_path / "runs")
    assert cli.main(["eval", "--dataset", "indistribution", "--planner",
                     f"{ROOT / 'examples' / 'rule_planner.py'}:RulePlanner", "--limit", "3"]) == 0
    (run_dir,) = [p.parent for p in (tmp_path / "runs").rglob("manifest.json")]
    assert run_dir.relative_to(tmp_path / "runs").as_posix() == "plugin-rules/indistribution"
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["backend"] == {"kind": "none"} and manifest["settings"]["model"] is None
    assert all(r["model"] is None and r["backend"] == "none" for r in records(run_dir).values())


def test_a_plugin_that_cannot_load_is_a_one_line_error_and_makes_no_run(tmp_path, capsys):
    plugin = write(tmp_path, "class Planner:\n    name = 'x'\n    def plan(self, task, backend)\n        return 1\n")
    assert cli.main(["eval", "--dataset", "indistribution", "--planner", f"{plugin}:Planner",
                     "--run", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "syntax error" in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()


def test_task_timeout_is_for_plugins_only(capsys):
    assert cli.main(["eval", "--dataset", "indistribution", "--method", "oracle", "--task-timeout", "5"]) == 2
    assert "--planner" in capsys.readouterr().err


@pytest.mark.parametrize("parallel", ["1", "2"])
def test_ctrl_c_stops_a_plugin_run_cleanly_and_leaves_no_worker(tmp_path, monkeypatch, parallel):
    plugin = write(tmp_path, '''
        import os, time
        from mldt import PlanResult
        class Slow:
            name = "slow"
            uses_model = False
            def plan(self, task, backend):
                time.sleep(float(os.environ.get("SLOW_PLAN_SECONDS", "0.4")))
                return PlanResult(plan=[])
        ''')
    run_dir = tmp_path / "run"
    child = subprocess.Popen([sys.executable, "-m", "cli", "eval", "--dataset", "indistribution", "--planner",
                              f"{plugin}:Slow", "--limit", "12", "--run", str(run_dir), "--parallel", parallel],
                             cwd=ROOT, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 60
    while not (run_dir / "records.jsonl").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    os.killpg(child.pid, signal.SIGINT)                   # what Ctrl-C sends: the whole process group
    out, _ = child.communicate(timeout=60)
    assert child.returncode == 130 and "interrupted" in out and "Traceback" not in out
    kept = records(run_dir)
    assert 1 <= len(kept) < 12
    assert workers_left(child.pid) == []
    monkeypatch.setenv("SLOW_PLAN_SECONDS", "0")          # the same plugin file, quick to finish the run
    assert cli.main(["eval", "--dataset", "indistribution", "--planner", f"{plugin}:Slow", "--limit", "12",
                     "--run", str(run_dir)]) == 0            # and it resumes where it stopped
    assert len(records(run_dir)) == 12


@needs_model
def test_the_documented_example_plugin_answers_through_the_real_model_as_in_process(tmp_path):
    """The example plugin of docs/grading.md in its worker, on the real default model: the same
    records as the same planner loaded in this process, each run on a freshly loaded model."""
    spec = f"{ROOT / 'tests' / 'fixtures' / 'grade' / 'example_planner.py'}:MyPlanner"

    def run(planner, name):
        return runs.evaluate_dataset("indistribution", "plugin-my-planner", evaluate.open_model("plugin", None),
                                         tmp_path / name, limit=2, planner=planner, order=False, progress=False)

    planner = plugins.PluginPlanner(spec, timeout=600)
    try:
        worker = run(planner, "worker")
    finally:
        planner.close()
    local = run(plugins.load_planner(spec), "local")
    assert [evaluate.comparable(r) for r in worker] == [evaluate.comparable(r) for r in local]
    assert all(r["calls"] == 1 and r["outputs"][0]["text"] for r in worker)


@pytest.mark.parametrize("body, fault", [
    ("os.close(int(sys.argv[3])); time.sleep(100)", "planner_error"),          # closes its pipe, lives on
    ("os.write(int(sys.argv[3]), b'[' * 200000 + b'\\n'); time.sleep(100)", "planner_error"),   # too deep
    ("[backend._channel.send({'op': 'complete', 'prompt': 'p' * 5000, 'max_tokens': 8, 'stop': [],"
     " 'grammar': None}) for _ in range(3000)]", "timeout"),                  # floods, never reads
])
def test_a_worker_that_misbehaves_on_its_pipe_is_bounded_by_the_time_limit(tmp_path, body, fault):
    plugin = write(tmp_path, f'''
        import os, sys, time
        from mldt import PlanResult
        class Bad:
            name = "bad"
            def plan(self, task, backend):
                {body}
                return PlanResult(plan=[])
        ''')
    planner = plugins.PluginPlanner(f"{plugin}:Bad", timeout=3)
    started = time.monotonic()
    try:
        out = evaluate.run(TASKS[:1], planner, llm.ScriptedBackend({}, default=""), tmp_path / "run", SETTINGS,
                           progress=False)
    finally:
        planner.close()
    assert out[0]["error_type"] == fault and time.monotonic() - started < 20
