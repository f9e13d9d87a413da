"""reproduce.py and the commands: a recorded run ships, replays to the same records, spot-checks,
and `mldt eval` / `mldt report` work end to end."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

import cli
import evaluate
import kit
import live
import report
import reproduce
from backends import transcripts
from conftest import TASKS, reference_backend
from reproduce import Row, Spot
from conftest import needs_model

LOAD = {"indistribution": TASKS, "longtasks": TASKS[:3]}
load = lambda dataset: [t.__class__(t.task_id, dataset, t.scene, t.goal, t.min_steps, t.meta)
                        for t in LOAD.get(dataset, [])]


@pytest.fixture()
def shipped(tmp_path):
    """A 'live' run (a scripted backend that fails t001 and t002) recorded, finished and shipped."""
    scripted = reference_backend(load("indistribution") + load("longtasks"), broken={"t001", "t002"})
    dirs = live.live_run(plan=(Row("oracle"), Row("embodied")), out_root=tmp_path / "live",
                         backend=scripted, load=load, progress=False, transcripts=tmp_path / "transcripts")
    files = live.ship(tmp_path / "live", tmp_path / "transcripts")
    return tmp_path, dirs, files, scripted


def test_identical_requests_are_computed_once_across_sets(shipped):
    *_, scripted = shipped
    # longtasks holds the same three scenes and goals as t000-t002: their prompts were all answered
    # from the shared transcript, so the backend saw each distinct prompt once.
    assert len(scripted.calls) == len(set(scripted.calls)) == len(TASKS)


def test_finished_runs_ship_with_their_manifests(shipped):
    root, dirs, files, _ = shipped
    names = sorted(str(f.relative_to(root / "transcripts")) for f in files)
    # The oracle makes no calls and needs no transcript; empty sets ship nothing.
    assert names == ["embodied-smollm2-135m-n0/indistribution.manifest.json",
                     "embodied-smollm2-135m-n0/longtasks.manifest.json"]
    manifest = json.loads((root / "transcripts" / names[0]).read_text())
    assert manifest["settings"]["method"] == "embodied" and manifest["backend"]["kind"] == "scripted"
    assert manifest["transcript"] == "smollm2-135m.jsonl.gz"
    assert (root / "transcripts" / "smollm2-135m.jsonl.gz").is_file()


def test_replaying_shipped_transcripts_gives_the_same_records(shipped):
    root, dirs, *_ = shipped
    replayed = reproduce.replay_shipped(root / "reproduce", root / "transcripts", progress=False, load=load)
    assert len(replayed) == 2
    for run_dir in replayed:
        original = root / "live" / run_dir.parent.name / run_dir.name
        _, want = evaluate.load_run(original)
        manifest, got = evaluate.load_run(run_dir)
        by_id = {r["task_id"]: evaluate.comparable(r) for r in want}
        assert [evaluate.comparable(r) for r in got] == [by_id[r["task_id"]] for r in got]
        assert manifest["backend"] == evaluate.load_run(original)[0]["backend"]


def test_spot_check_counts_byte_identical_completions(shipped):
    root, *_ = shipped
    same = reference_backend(load("indistribution") + load("longtasks"), broken={"t001", "t002"})
    check = reproduce.spot_check(2, backend=same, transcripts=root / "transcripts",
                                 plan=(Spot(Row("embodied")),), progress=False, load=load)
    assert (check["compared"], check["matched"], check["tasks"]) == (4, 4, 4)
    better = reference_backend(load("indistribution") + load("longtasks"))   # answers t001 too
    check = reproduce.spot_check(2, backend=better, transcripts=root / "transcripts",
                                 plan=(Spot(Row("embodied")),), progress=False, load=load)
    assert (check["compared"], check["matched"]) == (4, 2)
    assert check["mismatches"][0]["shipped"] == "" and check["mismatches"][0]["live"]


def test_a_resumed_live_run_is_not_recomputed(shipped):
    root, *_ = shipped
    silent = reference_backend([], broken=())             # would answer "" to everything
    live.live_run(plan=(Row("embodied"),), out_root=root / "live", backend=silent, load=load,
                  progress=False, transcripts=root / "transcripts")
    assert silent.calls == []


def parser():
    return cli.build_parser()


def test_eval_command_runs_resumes_and_refuses_other_settings(tmp_path, capsys):
    run = tmp_path / "run"
    argv = ["eval", "--dataset", "indistribution", "--method", "oracle", "--run", str(run), "--limit", "2"]
    args = parser().parse_args(argv)
    assert args.run(args) == 0
    out = capsys.readouterr().out
    assert "indistribution/oracle: SR 100.00 %, Exe 100.00 %" in out and "over 2 tasks" in out
    args = parser().parse_args(argv[:-1] + ["3"])           # a larger --limit continues the run
    assert args.run(args) == 0
    assert len((run / "records.jsonl").read_text().splitlines()) == 3
    args = parser().parse_args(argv + ["--rules", "vh"])
    assert args.run(args) == 2
    err = capsys.readouterr().err
    assert "different settings" in err and "settings.rules: 'mldt' (in the run) -> 'vh' (now)" in err


@pytest.mark.parametrize("extra, fragment", [
    (["--model", "missing-model.gguf"], "missing-model.gguf"),
    (["--model", "nosuch"], "unknown backend 'nosuch'"),
    (["--replay", "damaged.jsonl.gz"], "does not start a transcript record"),
    (["--set", "threads"], "write NAME=VALUE"),
    (["--set", "nosuch=1"], "LlamaBackend does not take nosuch"),
    (["--set", "model=x"], "give the model with --model"),
    (["--replay", "."], "Is a directory"),
])
def test_eval_command_reports_backend_errors_without_a_traceback(tmp_path, monkeypatch, capsys, extra, fragment):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "damaged.jsonl.gz").write_bytes(b"not a transcript")
    argv = ["eval", "--dataset", "indistribution", "--method", "embodied", "--run", str(tmp_path / "run")]
    args = parser().parse_args(argv + extra)
    assert args.run(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and fragment in err and "Traceback" not in err


@needs_model
def test_eval_command_passes_backend_settings_and_records_them(tmp_path, capsys):
    run = tmp_path / "run"
    argv = ["eval", "--dataset", "indistribution", "--method", "mldt-task", "--limit", "1", "--stop-when-decided",
            "--run", str(run), "--set", "repeat_penalty=1.1"]        # the real default model, the paper's penalty
    args = parser().parse_args(argv)
    assert args.run(args) == 0
    assert json.loads((run / "manifest.json").read_text())["backend"]["repeat_penalty"] == 1.1
    args = parser().parse_args(argv[:-2])                               # the same run without it is refused
    assert args.run(args) == 2
    assert "backend.repeat_penalty: 1.1 (in the run) -> 1.0 (now)" in capsys.readouterr().err


@pytest.mark.parametrize("text, message", [
    ("{not json", "manifest.json is not valid JSON"),
    ('{"settings": {}, "backend": {}}', "is not a run manifest (missing or malformed: planner)"),
    ('{"settings": {}, "backend": {}, "planner": {}}', "is not a run manifest (missing or malformed: planner.name)"),
    ("[1, 2]", "is not a run manifest (missing or malformed: settings, planner, backend)"),
])
def test_report_command_refuses_a_damaged_run_with_a_message(shipped, tmp_path, capsys, text, message):
    damaged = tmp_path / "runs" / "broken"
    damaged.mkdir(parents=True)
    (damaged / "manifest.json").write_text(text)
    args = parser().parse_args(["report", "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "rep")])
    assert args.run(args) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "rep").exists()


def test_report_command_builds_the_page_from_run_dirs(shipped, tmp_path, capsys, monkeypatch):
    root, dirs, *_ = shipped
    monkeypatch.setattr(report, "run_tasks", load)       # the runs' records are of the tiny tasks
    args = parser().parse_args(["report", "--runs", str(root / "live"), "--out", str(tmp_path / "rep")])
    assert args.run(args) == 0
    assert "report:" in capsys.readouterr().out
    table2 = (tmp_path / "rep" / "table2.md").read_text()
    assert "embodied" in table2 and "oracle" in table2
    table1 = (tmp_path / "rep" / "table1.md").read_text()
    assert "| In-Distribution | 100 |" in table1          # Table 1 describes the kit's shipped test sets


def test_spot_check_compares_at_most_its_budget_per_task():
    from backends import llm
    shipped, scripted = llm.ScriptedBackend({"a": "x", "b": "y"}), llm.ScriptedBackend({"a": "x", "b": "z"})
    check = reproduce.SpotCheck(scripted, shipped, budget=1)
    for prompts in (["a", "b"], ["b", "a"]):
        check.next_task()
        assert [check.complete(p, 8).text for p in prompts] == [{"a": "x", "b": "y"}[p] for p in prompts]
    assert (check.compared, check.matched) == (2, 1) and scripted.calls == ["a", "b"]


def test_tuned_plan_lists_the_shipped_adapters_in_method_order(tmp_path):
    for name in ("smollm2-135m-react.gguf", "smollm2-135m-mldt-goal.gguf", "other-model-mldt.gguf",
                 "smollm2-135m-mldt.json"):
        (tmp_path / name).write_bytes(b"GGUF")
    plan = reproduce.tuned_plan("smollm2-135m", tmp_path)
    assert [(row.method, row.demos, Path(row.adapter).name, row.model) for row in plan] == [
        ("react", 0, "smollm2-135m-react.gguf", "smollm2-135m"),
        ("mldt-goal", 0, "smollm2-135m-mldt-goal.gguf", "smollm2-135m")]
    assert reproduce.tuned_plan("smollm2-135m", tmp_path / "missing") == ()
    assert sorted(reproduce.TUNED_METHODS) == sorted(kit.LLM_METHODS)     # every method may be tuned


def test_a_fine_tuned_row_ships_in_its_own_transcript_and_replays(tmp_path):
    scripted = reference_backend(load("indistribution"), broken={"t001"})
    adapter = str(tmp_path / "smollm2-135m-embodied.gguf")
    dirs = live.live_run(plan=(Row("embodied", 0, adapter),), out_root=tmp_path / "live", backend=scripted,
                         load=load, progress=False, transcripts=tmp_path / "transcripts")
    assert dirs[0].parent.name == "embodied-smollm2-135m-smollm2-135m-embodied-n0"
    files = live.ship(tmp_path / "live", tmp_path / "transcripts")
    manifest = json.loads(files[0].read_text())
    assert manifest["transcript"] == "smollm2-135m+smollm2-135m-embodied.jsonl.gz"
    assert manifest["settings"]["adapter"] == "smollm2-135m-embodied.gguf"
    assert not (tmp_path / "transcripts" / "smollm2-135m.jsonl.gz").exists()
    replayed = reproduce.replay_shipped(tmp_path / "reproduce", tmp_path / "transcripts", progress=False, load=load)
    _, want = evaluate.load_run(dirs[0])
    _, got = evaluate.load_run(replayed[0])
    assert sorted(map(evaluate.comparable, got), key=str) == sorted(map(evaluate.comparable, want), key=str)
    assert sum(r["success"] for r in got) == len(TASKS) - 1


def test_a_live_run_grown_step_by_step_ships_and_replays_all_it_has(tmp_path):
    scripted = reference_backend(load("indistribution"), broken={"t001"})
    run = lambda limit: live.live_run(plan=(Row("embodied"),), out_root=tmp_path / "live", backend=scripted,
                                      limit=limit, load=load, progress=False,
                                      transcripts=tmp_path / "transcripts")
    for limit in (2, 4, 1):            # a smaller limit later keeps what the run has
        run(limit)
        live.ship(tmp_path / "live", tmp_path / "transcripts")
    shipped = (tmp_path / "transcripts" / "embodied-smollm2-135m-n0" / "indistribution.manifest.json").read_bytes()
    run(4)                             # the same run again ships nothing new: no churn in its manifest
    assert live.ship(tmp_path / "live", tmp_path / "transcripts") == []
    assert (tmp_path / "transcripts" / "embodied-smollm2-135m-n0" / "indistribution.manifest.json").read_bytes() == shipped
    # as on a fresh clone: a new live folder, run to a smaller limit from the shipped transcript
    live.live_run(plan=(Row("embodied"),), out_root=tmp_path / "fresh", backend=scripted, limit=1, load=load,
                  progress=False, transcripts=tmp_path / "transcripts")
    assert live.ship(tmp_path / "fresh", tmp_path / "transcripts") == []
    replayed = reproduce.replay_shipped(tmp_path / "reproduce", tmp_path / "transcripts", progress=False, load=load)
    _, got = evaluate.load_run(replayed[0])
    assert sorted(r["task_id"] for r in got) == [t.task_id for t in TASKS[:4]]


def test_a_damaged_shipped_manifest_is_refused_with_the_remedy(shipped):
    root, dirs, files, _ = shipped
    files[0].write_text('{"transcript": "smollm2-135m.jsonl.gz"}')
    with pytest.raises(evaluate.RunError, match="is not a run manifest .*`git checkout -- data/transcripts`"):
        reproduce.replay_shipped(root / "reproduce", root / "transcripts", progress=False, load=load)
    with pytest.raises(evaluate.RunError, match="is not a run manifest"):     # nor shipped over
        live.ship(root / "live", root / "transcripts")


def test_the_live_plan_picks_rows_and_methods(tmp_path):
    (tmp_path / "smollm2-135m-react.gguf").write_bytes(b"GGUF")
    tuned = Row("react", 0, str(tmp_path / "smollm2-135m-react.gguf"))
    assert reproduce.live_plan("all", adapters=tmp_path) == reproduce.LIVE_PLAN + (tuned,)
    assert reproduce.live_plan("demos", ["react", "oracle"], adapters=tmp_path) == (Row("oracle"), Row("react", 3))
    # another model's rows name it, so that they run on it and get its run names
    rows = reproduce.live_plan("demos", ["react"], adapters=tmp_path, model="gemma3-270m")
    assert rows == (Row("react", 3, None, "gemma3-270m"),) and rows[0].name == "react-gemma3-270m-n3"
    with pytest.raises(reproduce.RunError, match="no adapters"):       # none trained for another model yet
        reproduce.live_plan("tuned", adapters=tmp_path, model="gemma3-270m")
    assert reproduce.live_plan("tuned", ["react"], adapters=tmp_path) == (tuned,)
    with pytest.raises(evaluate.RunError, match="no tuned rows for --methods mldt"):
        reproduce.live_plan("tuned", ["mldt"], adapters=tmp_path)
    with pytest.raises(evaluate.RunError, match="no adapters in"):
        reproduce.live_plan("tuned", adapters=tmp_path / "none")


def test_retraining_an_adapter_retires_the_runs_and_transcript_it_made(tmp_path):
    adapters = tmp_path / "adapters"
    adapters.mkdir()
    adapter = adapters / "smollm2-135m-embodied.gguf"
    adapter.write_bytes(b"GGUF first training")
    scripted = reference_backend(load("indistribution"))
    scripted._identity = {"kind": "scripted", "adapter": adapter.name, "adapter_sha256": kit.sha256_file(adapter)}
    for row, backend in ((Row("embodied", 0, str(adapter)), scripted), (Row("embodied"), reference_backend(TASKS))):
        live.live_run(plan=(row,), out_root=tmp_path / "live", backend=backend, load=load, progress=False,
                      transcripts=tmp_path / "transcripts")
    live.ship(tmp_path / "live", tmp_path / "transcripts")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    assert live.retire_stale(tmp_path / "live", tmp_path / "transcripts", adapters) == []
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file()) == before

    adapter.write_bytes(b"GGUF second training")
    # another adapter's rows are not this run's business; a run another process evaluates is left alone
    assert live.retire_stale(tmp_path / "live", tmp_path / "transcripts", adapters,
                             only=["smollm2-135m-react.gguf"]) == []
    tuned = "embodied-smollm2-135m-smollm2-135m-embodied-n0"
    with evaluate.exclusive(tmp_path / "live" / tuned / "longtasks"):
        assert live.retire_stale(tmp_path / "live", tmp_path / "transcripts", adapters) == []
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file() and p.name != ".lock") \
        == sorted(p for p in before if p.name != ".lock")
    retired = live.retire_stale(tmp_path / "live", tmp_path / "transcripts", adapters,
                                only=[adapter.name])
    assert [p.relative_to(tmp_path).as_posix() for p in retired] == [
        *(f"live/{tuned}/{dataset}" for dataset in sorted(evaluate.DATASETS)),
        f"transcripts/{tuned}/indistribution.manifest.json", f"transcripts/{tuned}/longtasks.manifest.json",
        "transcripts/smollm2-135m+smollm2-135m-embodied.jsonl.gz"]
    assert not (tmp_path / "transcripts" / tuned).exists()
    # the row without the adapter is untouched and still replays
    assert (tmp_path / "transcripts" / "smollm2-135m.jsonl.gz").is_file()
    replayed = reproduce.replay_shipped(tmp_path / "reproduce", tmp_path / "transcripts", progress=False, load=load)
    assert [d.parent.name for d in replayed] == ["embodied-smollm2-135m-n0"] * 2
    # the retrained adapter's run starts afresh where the old one was
    scripted._identity = {"kind": "scripted", "adapter": adapter.name, "adapter_sha256": kit.sha256_file(adapter)}
    live.live_run(plan=(Row("embodied", 0, str(adapter)),), out_root=tmp_path / "live", backend=scripted,
                  load=load, progress=False, transcripts=tmp_path / "transcripts")
    assert len(live.ship(tmp_path / "live", tmp_path / "transcripts")) == 2
    assert live.retire_stale(tmp_path / "live", tmp_path / "transcripts", adapters) == []


def test_a_store_with_a_current_adapter_in_it_stays_and_a_corrupt_one_is_left_for_the_user(tmp_path, capsys):
    adapters, out = tmp_path / "adapters", tmp_path / "transcripts"
    adapters.mkdir()
    out.mkdir()
    (adapters / "smollm2-135m-react.gguf").write_bytes(b"GGUF now")
    store = transcripts.TranscriptStore(out / "smollm2-135m+smollm2-135m-react.jsonl.gz")
    for content in (b"GGUF before", b"GGUF now"):
        store.add_identity({"kind": "llama.cpp", "adapter": "smollm2-135m-react.gguf",
                            "adapter_sha256": evaluate.sha256_text(content.decode())})
    (out / "smollm2-135m+smollm2-135m-mldt.jsonl.gz").write_bytes(b"not a transcript")
    (out / "broken-run").mkdir()
    (out / "broken-run" / "indistribution.manifest.json").write_text("{")
    assert live.retire_stale(tmp_path / "live", out, adapters) == []
    assert sorted(p.name for p in out.rglob("*") if p.is_file()) == [
        "indistribution.manifest.json", "smollm2-135m+smollm2-135m-mldt.jsonl.gz",
        "smollm2-135m+smollm2-135m-react.jsonl.gz"]
    err = capsys.readouterr().err
    assert "broken-run/indistribution.manifest.json left alone" in err and "mldt.jsonl.gz left alone" in err


def test_a_chained_live_run_can_skip_the_report(monkeypatch, capsys):
    calls, plan = [], (Row("react", 3), Row("react", 0, "adapters/smollm2-135m-react.gguf"))
    monkeypatch.setattr(live, "retire_stale", lambda live_root, out_root, adapters, only: calls.append(
        ("retire", live_root, out_root, adapters, only)) or [])
    monkeypatch.setattr(live, "live_run", lambda plan, transcripts, limit, parallel, datasets, shard: calls.append(
        ("live", plan, transcripts, limit, parallel, datasets, shard)) or [])
    monkeypatch.setattr(live, "ship", lambda live_root, out_root: calls.append(("ship", live_root, out_root)) or [])
    monkeypatch.setattr(reproduce, "live_plan", lambda rows, methods, model: plan)
    import report
    monkeypatch.setattr(report, "build_report", lambda *a, **k: pytest.fail("the report was rebuilt"))
    assert reproduce.main(["--live", "--ship", "--no-report", "--methods", "react", "--limit", "2",
                           "--parallel", "3"]) == 0
    # only the adapters of the rows it runs are checked for a retraining
    shipped = reproduce.TRANSCRIPTS_DIR
    assert calls == [("retire", live.LIVE_DIR, shipped, reproduce.ADAPTERS_DIR, ["adapters/smollm2-135m-react.gguf"]),
                     ("live", plan, shipped, 2, 3, list(reproduce.DATASETS), None), ("ship", live.LIVE_DIR, shipped)]
    assert "report not rebuilt" in capsys.readouterr().out
    assert reproduce.main(["--no-report"]) == 2
    assert "--no-report goes with --live" in capsys.readouterr().err
    # --datasets picks sets, in the plan's order whatever the order given
    assert reproduce.main(["--live", "--no-report", "--datasets", "longtasks", "novelscenes"]) == 0
    assert calls[-1][-2] == ["novelscenes", "longtasks"]
    assert reproduce.main(["--datasets", "longtasks"]) == 2
    assert "--datasets goes with --live" in capsys.readouterr().err


def test_two_live_runs_of_one_row_on_other_sets_share_its_store_and_ship_as_one(tmp_path):
    scripted = reference_backend(load("indistribution") + load("longtasks"), broken={"t001"})
    run = lambda datasets: live.live_run(plan=(Row("embodied"),), out_root=tmp_path / "live", backend=scripted,
                                         load=load, progress=False, transcripts=tmp_path / "transcripts",
                                         datasets=datasets)
    assert [d.name for d in run(["longtasks"])] == ["longtasks"]
    assert not (tmp_path / "live" / "embodied-smollm2-135m-n0" / "indistribution").exists()
    run(["indistribution"])
    made = len(scripted.calls)
    run(reproduce.DATASETS)            # the whole row afterwards: every call is answered from the store
    assert len(scripted.calls) == made == len(set(scripted.calls))
    shipped = sorted(p.name for p in live.ship(tmp_path / "live", tmp_path / "transcripts"))
    assert shipped == ["indistribution.manifest.json", "longtasks.manifest.json"]


def test_a_live_rerun_runs_one_shard_of_each_row_into_its_own_directory(tmp_path):
    """`make reproduce LIVE=1 SHARD=I/N`: shard 2 of 2 of each row, in `<run>-shard2of2/`, never shipped
    as a finished row."""
    scripted = reference_backend(load("indistribution"))
    dirs = live.live_run(plan=(Row("embodied"),), out_root=tmp_path / "live", backend=scripted, load=load,
                         progress=False, transcripts=tmp_path / "transcripts", datasets=("indistribution",),
                         shard=(2, 2))
    assert [d.parent.name for d in dirs] == ["embodied-smollm2-135m-n0-shard2of2"]
    manifest, records = evaluate.load_run(dirs[0])
    assert manifest["settings"]["shard"] == "2/2"
    assert [r["task_id"] for r in records] == [t.task_id for t in load("indistribution")][1::2]
    assert live.ship(tmp_path / "live", tmp_path / "transcripts") == []
