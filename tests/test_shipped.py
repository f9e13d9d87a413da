"""The shipped artefacts agree with each other, so that `make reproduce` works on a fresh clone:
every shipped run replays from its transcript with no completion missing, and the adapter manifests
and fine-tuned runs name the adapter files that are in `adapters/`."""
from __future__ import annotations

import functools
import gzip
import json

import pytest

import datagen
import evaluate
import fetch
import mldt
import prompts
from backends import llm
from tuning import lora_gguf
import live
import reproduce

FIRST = 3          # tasks replayed per shipped run: every run ships at least its first 25


@functools.lru_cache(maxsize=None)          # once per set, not once per shipped run (a tenth of a second each)
def first_tasks(dataset: str) -> tuple:
    return tuple(datagen.load_tasks(dataset)[:FIRST])


@pytest.fixture(scope="module")
def replayed(tmp_path_factory) -> dict:
    """The first tasks of every shipped run, replayed as `make reproduce` does (no model)."""
    out = tmp_path_factory.mktemp("reproduce")
    dirs = reproduce.replay_shipped(out, progress=False, load=first_tasks)
    return {(d.parent.name, d.name): evaluate.load_run(d) for d in dirs}


@pytest.mark.e2e
def test_every_shipped_run_replays_from_its_transcript(replayed):
    shipped = {(name, dataset) for name, dataset, _, _ in reproduce.shipped_runs()}
    assert set(replayed) == shipped and len(shipped) >= 4 * 9       # nine model rows of four sets at least
    for (name, dataset), (manifest, records) in sorted(replayed.items()):
        assert [r["task_id"] for r in records] == [t.task_id for t in first_tasks(dataset)], name
        assert all(r["calls"] >= 1 and r["outputs"] for r in records), name   # answered, not skipped
        settings = manifest["settings"]
        assert name.split("-" + settings["model"])[0] == settings["method"], name


def test_the_shipped_pools_hold_every_demo_a_sample_of_the_training_split_renders(train_tasks):
    """A rendering change that leaves data/demos/ stale, caught on every 40th training task (the
    whole split, byte for byte: tests/test_mldt.py, e2e)."""
    built = mldt.build_demo_pools(train_tasks[::40])
    for name in prompts.POOLS:
        lines = gzip.decompress(prompts.pool_path(name).read_bytes()).decode("utf-8").splitlines()
        shipped = {(e["match"], e["content"]) for e in map(json.loads, lines)}
        missing = [e["match"] for e in built[name] if (e["match"], e["content"]) not in shipped]
        assert built[name] and missing == [], f"stale demo pool {name} ({missing[:3]}): rebuild it with `mldt demos`"


def test_adapter_manifests_and_fine_tuned_runs_name_the_shipped_adapter_files():
    manifests = sorted(reproduce.ADAPTERS_DIR.glob("*.json"))
    assert {json.loads(p.read_text(encoding="utf-8"))["method"] for p in manifests} == {
        "embodied", "react", "mldt", "mldt-goal", "mldt-task"}
    for path in manifests:
        manifest = json.loads(path.read_text(encoding="utf-8"))
        assert llm.file_sha256(reproduce.ADAPTERS_DIR / manifest["adapter"]) == manifest["adapter_sha256"], path
    tuned = [(name, m["backend"]) for name, _, m, _ in reproduce.shipped_runs() if m["backend"].get("adapter")]
    # every fine-tuned run names a shipped adapter, and every shipped adapter has runs
    assert {backend["adapter"] for _, backend in tuned} == \
        {json.loads(p.read_text(encoding="utf-8"))["adapter"] for p in manifests}
    for name, backend in tuned:
        assert llm.file_sha256(reproduce.ADAPTERS_DIR / backend["adapter"]) == backend["adapter_sha256"], name


def test_a_shipped_adapter_of_a_model_under_its_own_terms_carries_their_notice_and_text():
    """Gemma's Terms (section 3.1) ask that a distributed derivative carry their notice and a copy of
    them: the manifest and the GGUF name licence and notice, and adapters/ holds the Terms' text."""
    for path in sorted(reproduce.ADAPTERS_DIR.glob("*.json")):
        manifest = json.loads(path.read_text(encoding="utf-8"))
        entry = fetch.registered(manifest["base_model"])
        if entry is None or not entry.notice:
            assert "notice" not in manifest, path
            continue
        assert (manifest["licence"], manifest["notice"]) == (entry.licence, entry.notice), path
        metadata = lora_gguf.read_scalars(reproduce.ADAPTERS_DIR / manifest["adapter"])
        assert metadata["mldt.notice"] == entry.notice, path
        terms = reproduce.ADAPTERS_DIR / entry.terms.filename
        assert llm.file_sha256(terms) == entry.terms.sha256, path
        assert (reproduce.ADAPTERS_DIR / "NOTICE").read_text(encoding="utf-8").count(entry.notice) == 1


def test_a_live_run_keeps_the_runaway_rule_of_the_rows_it_grows():
    """The N=3 rows of the default model were run under loop-v1: growing them keeps it, so that a
    row never mixes two rules; a store no shipped row names gets its model's rule."""
    assert live.store_loop_rule(reproduce.TRANSCRIPTS_DIR, "smollm2-135m.jsonl.gz") == "loop-v1"
    assert live.store_loop_rule(reproduce.TRANSCRIPTS_DIR, "no-such-model.jsonl.gz") is True
