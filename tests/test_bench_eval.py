"""bench/bench_eval.py --from-runs: per-task figures and the hours still to run, from run records."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

import datagen
import evaluate

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def bench_eval():
    spec = importlib.util.spec_from_file_location("bench_eval", ROOT / "bench" / "bench_eval.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_from_runs_estimates_the_tasks_left_from_each_sets_mean(tmp_path, bench_eval):
    for dataset, limit in (("indistribution", 2), ("longtasks", 3)):
        evaluate.evaluate_dataset(dataset, "oracle", None, tmp_path / "oracle-run" / dataset,
                                  limit=limit, progress=False)
    entry = bench_eval.from_runs(tmp_path)["methods"]["oracle-run"]
    rows = entry["datasets"]
    assert [rows[d]["tasks"] for d in ("indistribution", "longtasks")] == [2, 3]
    # the estimate counts each set as datagen.TEST_SIZE tasks: every shipped test set has that many
    assert all(len(datagen.load_tasks(d)) == datagen.TEST_SIZE == 100 for d in datagen.DATASETS)
    for dataset, left in (("indistribution", 98), ("longtasks", 97)):
        assert rows[dataset]["seconds_left"] == pytest.approx(left * rows[dataset]["seconds_per_task"])
    # the two sets with no records count at the run's mean over the five tasks it has
    assert entry["unstarted_sets"] == ["novelscenes", "noveltasks"]
    unstarted = 2 * datagen.TEST_SIZE * entry["seconds_per_task"]
    assert entry["hours_left"] == pytest.approx(
        (sum(r["seconds_left"] for r in rows.values()) + unstarted) / 3600)
    assert entry["hours_left"] > 0


def test_a_finished_set_has_nothing_left(tmp_path, bench_eval):
    evaluate.evaluate_dataset("indistribution", "oracle", None, tmp_path / "oracle-run" / "indistribution",
                              progress=False)
    entry = bench_eval.from_runs(tmp_path)["methods"]["oracle-run"]
    assert entry["datasets"]["indistribution"]["tasks"] == 100
    assert entry["datasets"]["indistribution"]["seconds_left"] == 0
    assert entry["unstarted_sets"] == ["novelscenes", "noveltasks", "longtasks"]


def test_a_run_with_every_set_finished_has_nothing_left(tmp_path, bench_eval):
    for dataset in evaluate.DATASETS:
        evaluate.evaluate_dataset(dataset, "oracle", None, tmp_path / "oracle-run" / dataset, progress=False)
    entry = bench_eval.from_runs(tmp_path)["methods"]["oracle-run"]
    assert entry["unstarted_sets"] == []
    assert entry["hours_left"] == 0
