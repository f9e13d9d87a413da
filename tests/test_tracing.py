"""`mldt trace` (tracing.py) and what it reads from the executor: the observer of `sim.execute`, the
`detail` beside VirtualHome's message, the three inputs, the page in a real browser."""
from __future__ import annotations

import html
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

import cli
import datagen
import evaluate
import grade
import oracle
import reproduce
import sim
import tracing
from conftest import chromium, png_pixels, write_lines

ROOT = Path(__file__).resolve().parent.parent
WORLD = json.loads((ROOT / "tests" / "fixtures" / "grade" / "world.json").read_text(encoding="utf-8"))
TUNED_MLDT = "mldt-smollm2-135m-smollm2-135m-mldt-n0"      # SmolLM2's fine-tuned MLDT row


def world_task(goal=None) -> sim.Task:
    """The grade fixtures' world: plates 20 (in closed kitchencabinet 11) and 21 (on coffeetable 13),
    cupcakes 22 (on the coffeetable) and 23 (in the cabinet), microwave 12 closed and off."""
    return sim.Task("kitchen-1", "indistribution", sim.Scene.from_graph(WORLD["scene"]),
                    goal or {"on_plate_10": 1}, 4)


# ----------------------------------------------------------------------------- the executor, observed

@pytest.fixture(scope="module")
def tuned_plans() -> list[tuple[sim.Task, list[str]]]:
    """The 400 plans of SmolLM2's fine-tuned MLDT row: its shipped transcripts replayed through the
    planner, as `make reproduce` does (no model)."""
    return reproduce.shipped_plans(TUNED_MLDT)


@pytest.fixture(scope="module")
def first_tuned_plans() -> list[tuple[sim.Task, list[str]]]:
    """The same row's plans of the first 15 tasks of each set, replayed the same way."""
    plans = []
    for shipped in reproduce.shipped_runs():
        if shipped.name == TUNED_MLDT:
            planner, backend = reproduce.manifest_planner(shipped.manifest), reproduce.shipped_backend(shipped)
            plans += [(task, planner.plan(task, backend).plan) for task in datagen.load_tasks(shipped.dataset)[:15]]
    return plans


def outcome(execution: sim.Execution) -> tuple:
    return (execution.executable, execution.success, execution.steps_run, execution.failed_step,
            execution.error_type, execution.message, execution.detail, execution.goal_status,
            execution.skipped, execution.name_mismatches, execution.final_graph())


@pytest.mark.parametrize("rule_set", sim.RULE_SETS)
def test_observing_the_executor_changes_nothing_on_the_first_plans_of_a_shipped_row(first_tuned_plans, rule_set):
    assert len(first_tuned_plans) == 4 * 15
    failed, succeeded = observed_alike(first_tuned_plans, rule_set)
    assert failed > 15 and succeeded > 3            # both outcomes are compared, several times


@pytest.mark.e2e
@pytest.mark.parametrize("rule_set", sim.RULE_SETS)
def test_observing_the_executor_changes_nothing_on_the_400_plans_of_a_shipped_row(tuned_plans, rule_set):
    assert len(tuned_plans) == 400
    failed, succeeded = observed_alike(tuned_plans, rule_set)
    assert failed > 100 and succeeded > 20          # both outcomes are compared, many times


def observed_alike(plans, rule_set) -> tuple[int, int]:
    """Trace each plan and assert it runs as the plain executor runs it; (failed, succeeded) plans."""
    failed = succeeded = 0
    for task, plan in plans:
        plain = sim.execute(task.scene, plan, task.goal, rules=rule_set)
        execution, recorder = tracing.trace_plan(task, plan, rule_set)
        assert outcome(execution) == outcome(plain), task.task_id
        # the observer saw every line run, the failing one last
        assert len(recorder.steps) == plain.steps_run + (plain.failed_step is not None), task.task_id
        if plain.failed_step is not None:
            assert recorder.steps[-1].error == (plain.error_type, plain.message)
        failed += plain.failed_step is not None
        succeeded += plain.success
    return failed, succeeded


def test_each_step_shows_room_hands_surroundings_goals_and_changes():
    plan = ["[walk] <kitchencabinet> (11)", "[open] <kitchencabinet> (11)", "[grab] <plate> (20)",
            "[walk] <kitchentable> (10)", "[putback] <plate> (20) <kitchentable> (10)", "[walk] <livingroom> (2)"]
    trace = tracing.build(world_task(), {"plan": plan}, "mldt", None, "test")
    walk, opened, grabbed, _, put = trace.steps
    assert (walk.room, walk.close[0], walk.hands, walk.met) == ("kitchen(1)", "kitchencabinet(11)",
                                                                {"right": "-", "left": "-"}, 0)
    assert opened.states == ["kitchencabinet(11) CLOSED -> OPEN"] and not opened.added
    assert grabbed.hands["right"] == "plate(20)"
    assert "+ character(3) HOLDS_RH plate(20)" in tracing.change_text(grabbed)
    assert "- plate(20) INSIDE kitchencabinet(11)" in tracing.change_text(grabbed)
    assert (put.met, put.total, put.added) == (1, 1, ["plate(20) ON kitchentable(10)"])
    assert trace.result == "success" and trace.not_run == "the goal held after step 5: the line after it was not run"


# ----------------------------------------------------------------------------- detail beside message

@pytest.mark.parametrize("plan, message, detail", [
    (["[walk] <kitchencabinet> (11)", "[grab] <plate> (20)"],
     '<plate> (20) is inside other closed thing when executing "[GRAB] <plate> (20) [2]"',
     "plate(20) is inside kitchencabinet(11), which is CLOSED: open kitchencabinet(11) first"),
    (["[walk] <coffeetable> (13)", "[grab] <plate> (21)", "[grab] <cupcake> (22)", "[grab] <plate> (21)"],
     '<plate> (21) already grabbed when executing "[GRAB] <plate> (21) [4]"',
     "both hands hold: plate(21), cupcake(22)"),
    (["[walk] <kitchencabinet> (11)", "[grab] <cupcake> (23)"],
     '<cupcake> (23) is inside other closed thing when executing "[GRAB] <cupcake> (23) [2]"',
     "cupcake(23) is inside kitchencabinet(11), which is CLOSED: open kitchencabinet(11) first"),
    (["[walk] <coffeetable> (13)", "[grab] <plate> (21)", "[grab] <cupcake> (22)", "[walk] <kitchencabinet> (11)",
      "[open] <kitchencabinet> (11)"],
     '<character> (3) does not have a free hand when executing "[OPEN] <kitchencabinet> (11) [5]"',
     "both hands hold: plate(21), cupcake(22)"),
    (["[walk] <microwave> (12)", "[putin] <plate> (21) <microwave> (12)"],
     '<character> (3) is not holding <plate> (21) when executing "[PUTIN] <plate> (21) <microwave> (12) [2]"',
     "both hands are empty; plate(21) is on coffeetable(13)"),
    (["[walk] <coffeetable> (13)", "[grab] <plate> (21)", "[walk] <microwave> (12)",
      "[putin] <plate> (21) <microwave> (12)"],
     '<microwave> (12) is not open or is not openable when executing "[PUTIN] <plate> (21) <microwave> (12) [4]"',
     "microwave(12) is CLOSED: open microwave(12) first"),
    (["[walk] <coffeetable> (13)", "[grab] <plate> (21)", "[walk] <sink> (14)", "[putin] <plate> (21) <sink> (14)"],
     '<sink> (14) is not open or is not openable when executing "[PUTIN] <plate> (21) <sink> (14) [4]"',
     "sink(14) has properties CONTAINERS, RECIPIENT"),                  # no CAN_OPEN: a putback target
    (["[walk] <kitchen> (1)", "[open] <kitchen> (1)"],
     '<kitchen> (1) can not be opened when executing "[OPEN] <kitchen> (1) [2]"', "kitchen(1) is a room"),
    (["[grab] <plate> (99)"], '<plate> (99) cannot be found when executing "[GRAB] <plate> (99) [1]"',
     "no node has id 99; the scene's plate ids: 20, 21"),
])
def test_a_failure_has_its_context_in_detail_and_virtualhomes_message_unchanged(plan, message, detail):
    execution = sim.execute(world_task().scene, plan, {"on_plate_10": 1}, rules="mldt")
    assert (execution.message, execution.detail) == (message, detail)


def test_under_vh_rules_the_detail_says_where_the_agent_is():
    execution = sim.execute(world_task().scene, ["[walk] <microwave> (12)", "[grab] <plate> (21)"], None, rules="vh")
    assert execution.message == '<character> (3) is not close to <plate> (21) when executing "[GRAB] <plate> (21) [2]"'
    assert execution.detail == ("the agent is at microwave(12) in kitchen(1), not close to plate(21), "
                                "which is in livingroom(2)")
    assert sim.execute(world_task().scene, ["[walk] <kitchen> (1)"], None).detail is None     # nothing failed


def test_a_record_carries_detail_and_the_schema_that_added_it():
    class Fixed:
        name = "fixed"

        def plan(self, task, backend):
            from mldt import PlanResult
            return PlanResult(plan=["[walk] <kitchencabinet> (11)", "[grab] <plate> (20)"])
    record = evaluate.run_task(world_task(), Fixed(), None)
    assert record["detail"].startswith("plate(20) is inside kitchencabinet(11), which is CLOSED")
    assert evaluate.RECORD_SCHEMA == 2 and evaluate.record_problem(record) is None


# ----------------------------------------------------------------------------- the three inputs

@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict:
    """The same plans as a submission, as an eval run's records.jsonl (the mldt rules without unity) and
    as a grade JSON, on
    novelscenes tasks: the first with its cabinet left closed, the second empty, the third perfect."""
    out = tmp_path_factory.mktemp("trace")
    tasks = datagen.load_tasks("novelscenes")[:3]
    first = oracle.oracle_plan(tasks[0].scene, tasks[0].goal)
    at = next(i for i, line in enumerate(first) if line.startswith("[open]") and first[i + 1].startswith("[grab]"))
    plans = {tasks[0].task_id: first[:at] + first[at + 1:], tasks[1].task_id: [],
             tasks[2].task_id: oracle.oracle_plan(tasks[2].scene, tasks[2].goal)}
    submission = write_lines(out / "alice.jsonl", [{"task_id": k, "plan": v} for k, v in plans.items()])
    report = grade.grade_file(submission, tasks, dataset="novelscenes")
    (out / "alice.grade.json").write_text(grade.render_json(report), encoding="utf-8")

    class Submitted:
        name = "submitted"

        def plan(self, task, backend):
            from mldt import PlanResult
            return PlanResult(plan=plans[task.task_id])
    settings = {"dataset": "novelscenes", "method": "submitted", "rules": "mldt",
                "rule_options": sorted(sim.LEGACY_OPTIONS["mldt"]), "limit": None}
    evaluate.run(tasks, Submitted(), None, out / "run", settings, progress=False)
    return {"tasks": tasks, "failing": tasks[0], "at": at, "plan": plans[tasks[0].task_id],
            "submission": submission, "grade": out / "alice.grade.json", "records": out / "run" / "records.jsonl",
            "out": out}


def trace_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    code = cli.main(["trace", *map(str, argv)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize("kind", ["submission", "records", "grade"])
def test_trace_reads_each_input_and_explains_the_failing_step(files, kind, capsys):
    task, at = files["failing"], files["at"]
    code, out, _ = trace_cli([files[kind], "--task", task.task_id], capsys)
    assert code == 0
    grab = files["plan"][at]                       # the grab from the cabinet left closed
    cabinet = re.search(r"\((\d+)\)", files["plan"][at - 1]).group(1)
    name = task.scene.class_of(int(cabinet))
    assert f"result: failed at step {at + 1} of {len(files['plan'])}: missing_step" in out
    assert f"{at + 1:>3} FAIL    {grab}" in out
    assert f"hint: " in out and f"which is CLOSED: open {name}({cabinet}) first" in out
    assert re.search(rf"object: \w+\(\d+\)( \[[A-Z, ]+\])? inside {name}\({cabinet}\) \[CLOSED\] "
                     rf"inside \w+\(\d+\)", out)
    options = sim.LEGACY_OPTIONS["mldt"] if kind == "records" else None     # a run's records carry their own
    assert (f"rules mldt [{', '.join(sorted(sim.LEGACY_OPTIONS['mldt']))}]" in out) == (kind == "records")
    execution = sim.execute(task.scene, files["plan"], task.goal, options=options)
    assert f"unmet goals: {grade.unmet_text(execution.goal_status, grade.goal_labels(task))}\n" in out
    assert "(id:" in out.split("unmet goals: ")[1]


def test_every_task_of_a_file_gets_a_line_and_empty_plans_are_flagged(files, capsys):
    code, out, err = trace_cli([files["submission"]], capsys)
    lines = out.splitlines()
    assert code == 0 and len(lines) == 3 and "--task ID" in err
    assert lines[1] == f"{files['tasks'][1].task_id}: empty plan, goal not reached"
    assert lines[2] == f"{files['tasks'][2].task_id}: success"
    code, out, _ = trace_cli([files["submission"], "--task", files["tasks"][1].task_id], capsys)
    assert "flag: empty plan: the plan has no lines for this task" in out


def test_the_oracles_plan_stands_beside_the_students(files, capsys):
    task = files["failing"]
    code, out, _ = trace_cli([files["grade"], "--task", task.task_id, "--oracle"], capsys)
    plan = oracle.oracle_plan(task.scene, task.goal)
    assert code == 0 and f"the oracle's plan ({len(plan)} steps):" in out
    assert f"{files['at'] + 1:>3} {plan[files['at']]}   <- the plan differs from here" in out


def test_name_id_mismatches_and_records_of_schema_1_are_read(files, tmp_path, capsys):
    task = files["tasks"][2]
    plan = [line.replace("<", "<x", 1) if i == 1 else line
            for i, line in enumerate(oracle.oracle_plan(task.scene, task.goal))]
    old = [{**{k: v for k, v in json.loads(line).items() if k != "detail"}, "schema": 1, "plan": plan,
            "rule_options": sorted(sim.DEFAULT_OPTIONS["mldt"])}
           for line in files["records"].read_text().splitlines()[2:]]
    path = write_lines(tmp_path / "records.jsonl", old)
    code, out, _ = trace_cli([path, "--task", task.task_id], capsys)
    assert code == 0 and "flag: step 2 names <x" in out and "the mldt rules ran it by id" in out
    # a record older than rule_options, with no manifest beside it: the rules before unity
    write_lines(path, [{k: v for k, v in old[0].items() if k != "rule_options"}])
    code, out, _ = trace_cli([path, "--task", task.task_id], capsys)
    assert f"rules mldt [{', '.join(sorted(sim.LEGACY_OPTIONS['mldt']))}]" in out
    assert "failed at step 2" in out and "unknown_object" in out


@pytest.mark.parametrize("argv, fragment", [
    (["{missing}", "--task", "novelscenes-0001"], "no such file: 'nothing.jsonl'"),
    (["{submission}", "--task", "{absent}"], "is not in 'alice.jsonl' (3 tasks there"),
    (["{submission}", "--task", "novelscenes-9999"],
     "unknown task id 'novelscenes-9999': not a test task of novelscenes"),
    (["{submission}", "--task", "kitchen-1"], "does not start with a dataset name"),
    (["{outputs}"], 'holds "output": give --method FORMAT'),
    (["{garbage}"], "holds no test task of the kit's sets"),
])
def test_errors_are_one_line_and_exit_2(files, tmp_path, capsys, argv, fragment):
    paths = {"missing": tmp_path / "nothing.jsonl", "submission": files["submission"],
             "outputs": write_lines(tmp_path / "out.jsonl", [{"task_id": "novelscenes-0001", "output": "x"}]),
             "garbage": tmp_path / "garbage.jsonl", "absent": datagen.load_tasks("novelscenes")[3].task_id}
    paths["garbage"].write_bytes(b"\xff\xfe\x00garbage\n{\n")
    code, out, err = trace_cli([a.format(**paths) for a in argv], capsys)
    assert code == 2 and out == "" and err.startswith("error: ") and fragment in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_importing_tracing_loads_no_model_library():
    code = "import sys, tracing; print('llama_cpp' in sys.modules or 'torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False"


# ----------------------------------------------------------------------------- the page

def test_the_page_escapes_what_the_file_holds(files, tmp_path):
    task = files["tasks"][0]
    hostile = write_lines(tmp_path / "h.jsonl", [{"task_id": task.task_id, "plan": ["<script>alert(1)</script>"]}])
    page = tracing.render_html(tracing.traces(hostile, None), "Trace: h.jsonl")
    assert "<script>" not in page and "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "http://" not in page and "https://" not in page and "<link" not in page


OPEN_ALL = """<script>
const rows = [...document.querySelectorAll("details")];
const tall = () => rows.map(d => Math.round(d.getBoundingClientRect().height));
const seen = {closed: tall(), shown: [...document.querySelectorAll("table.steps")].map(t => t.checkVisibility())};
for (const d of rows) d.open = true;
seen.opened = tall();
seen.shownOpen = [...document.querySelectorAll("table.steps")].map(t => t.checkVisibility());
const pre = document.createElement("pre");
pre.id = "seen";
pre.textContent = JSON.stringify(seen);
document.body.append(pre);
</script>"""


def _browser(tmp_path, *flags) -> list[str]:
    return [chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            f"--user-data-dir={tmp_path / 'profile'}", *flags]


@pytest.mark.skipif(chromium() is None, reason="no Chromium here (apt-get install chromium)")
def test_the_page_renders_its_failing_step_red_in_headless_chromium(files, tmp_path, capsys):
    page = tmp_path / "one.html"
    assert trace_cli([files["submission"], "--task", files["failing"].task_id, "--html", page], capsys)[0] == 0
    shot = tmp_path / "shot.png"
    subprocess.run(_browser(tmp_path, "--window-size=1200,1000", f"--screenshot={shot}", page.resolve().as_uri()),
                   check=True, capture_output=True, timeout=120)
    width, height, channels, rows = png_pixels(shot.read_bytes())
    dark = red = 0
    for row in rows[::2]:
        for x in range(0, width * channels, channels * 2):
            r, g, b = row[x], row[x + 1], row[x + 2]
            dark += r + g + b < 200
            red += (r, g, b) == (0xff, 0xd6, 0xd6)          # tr.fail's shade
    assert dark > 500, "the page rendered without text"
    assert red > 200, "the failing step is not shaded"


@pytest.mark.skipif(chromium() is None, reason="no Chromium here (apt-get install chromium)")
def test_each_task_of_the_page_opens_into_its_step_table(files, tmp_path, capsys):
    page = tmp_path / "all.html"
    assert trace_cli([files["records"], "--html", page], capsys)[0] == 0
    probe = tmp_path / "probe.html"
    probe.write_text(page.read_text(encoding="utf-8").replace("</body>", OPEN_ALL + "</body>"), encoding="utf-8")
    dom = subprocess.run(_browser(tmp_path, "--window-size=1200,1000", "--dump-dom", probe.resolve().as_uri()),
                         check=True, capture_output=True, text=True, timeout=120).stdout
    seen = json.loads(html.unescape(re.search(r'<pre id="seen">(.*?)</pre>', dom, re.S).group(1)))
    assert len(seen["closed"]) == 3 and seen["shown"] == [False, False] and seen["shownOpen"] == [True, True], seen
    closed, opened = seen["closed"], seen["opened"]          # rows 0 and 2 hold a step table, row 1 an empty plan
    assert opened[0] > closed[0] + 100 and opened[2] > closed[2] + 100 and opened[1] > closed[1], seen
