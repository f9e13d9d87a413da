"""bench/bench_eval.py --from-runs: per-task figures and the hours still to run, from run records."""
from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest

import datagen
import evaluate
import runs

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def bench_eval():
    spec = importlib.util.spec_from_file_location("bench_eval", ROOT / "bench" / "bench_eval.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_from_runs_estimates_the_tasks_left_from_each_sets_mean(tmp_path, bench_eval):
    for dataset, limit, seconds in (("indistribution", 2, 10.0), ("longtasks", 3, 20.0)):
        run_dir = tmp_path / "oracle-run" / dataset
        runs.evaluate_dataset(dataset, "oracle", None, run_dir, limit=limit, progress=False)
        records = [json.loads(line) for line in (run_dir / "records.jsonl").read_text().splitlines()]
        (run_dir / "records.jsonl").write_text("".join(       # fixed times: 10 s and 20 s per task
            json.dumps({**r, "llm_seconds": seconds - 1.0, "kit_seconds": 1.0}) + "\n" for r in records))
    entry = bench_eval.from_runs(tmp_path)["methods"]["oracle-run"]
    rows = entry["datasets"]
    assert [rows[d]["tasks"] for d in ("indistribution", "longtasks")] == [2, 3]
    # the estimate counts each set as datagen.TEST_SIZE tasks: every shipped test set has that many
    assert all(len(datagen.load_tasks(d)) == datagen.TEST_SIZE == 100 for d in datagen.DATASETS)
    assert rows["indistribution"]["seconds_left"] == pytest.approx(98 * 10.0)
    assert rows["longtasks"]["seconds_left"] == pytest.approx(97 * 20.0)
    assert rows["longtasks"]["model_share"] == pytest.approx(19 / 20)
    # the two sets with no records count at the run's mean over its five tasks, (2*10 + 3*20) / 5 = 16 s
    assert entry["unstarted_sets"] == ["novelscenes", "noveltasks"]
    assert entry["seconds_per_task"] == pytest.approx(16.0)
    assert entry["hours_left"] == pytest.approx((980 + 1940 + 2 * 100 * 16) / 3600)


def test_an_unstarted_set_counts_as_slower_as_it_runs_in_other_runs(tmp_path, bench_eval):
    # run "a" has both sets (longtasks twice as slow as indistribution), run "b" only indistribution
    for name, dataset, seconds in (("a", "indistribution", 10.0), ("a", "longtasks", 20.0),
                                   ("b", "indistribution", 30.0)):
        run_dir = tmp_path / name / dataset
        runs.evaluate_dataset(dataset, "oracle", None, run_dir, limit=2, progress=False)
        records = [json.loads(line) for line in (run_dir / "records.jsonl").read_text().splitlines()]
        (run_dir / "records.jsonl").write_text("".join(
            json.dumps({**r, "llm_seconds": seconds, "kit_seconds": 0.0}) + "\n" for r in records))
    methods = bench_eval.from_runs(tmp_path)["methods"]
    b = methods["b"]
    assert b["unstarted_scale"] == {"novelscenes": 1.0, "noveltasks": 1.0, "longtasks": pytest.approx(2.0)}
    assert b["hours_left"] == pytest.approx((98 * 30 + 2 * 100 * 30 + 100 * 30 * 2.0) / 3600)
    assert methods["a"]["unstarted_scale"] == {"novelscenes": 1.0, "noveltasks": 1.0}


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A folder holding an oracle run of every whole test set, oracle-run/<set>."""
    root = tmp_path_factory.mktemp("finished")
    for dataset in evaluate.DATASETS:
        runs.evaluate_dataset(dataset, "oracle", None, root / "oracle-run" / dataset, progress=False)
    return root


def test_a_finished_set_has_nothing_left(tmp_path, bench_eval, finished):
    shutil.copytree(finished / "oracle-run" / "indistribution", tmp_path / "oracle-run" / "indistribution")
    entry = bench_eval.from_runs(tmp_path)["methods"]["oracle-run"]
    assert entry["datasets"]["indistribution"]["tasks"] == 100
    assert entry["datasets"]["indistribution"]["seconds_left"] == 0
    assert entry["unstarted_sets"] == ["novelscenes", "noveltasks", "longtasks"]


def test_a_run_with_every_set_finished_has_nothing_left(bench_eval, finished):
    entry = bench_eval.from_runs(finished)["methods"]["oracle-run"]
    assert entry["unstarted_sets"] == []
    assert entry["hours_left"] == 0
