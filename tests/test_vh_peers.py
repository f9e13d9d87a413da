"""The `vh` rules against VirtualHome's own executor and the Embodied Agent Interface's fork of it
(bench/vh_peers.py: both MIT wheels, fetched by `make peers`, checksums verified): a sample of EAI's
518 VirtualHome programs against their recorded final graphs (`python bench/vh_agreement.py --peers`
runs all of them), and a differential test on the kit's own scenes. Skipped only where the package
index cannot be reached."""
from __future__ import annotations

import importlib.util
import random
from pathlib import Path

import pytest

import datagen
import oracle
import sim

ROOT = Path(__file__).resolve().parent.parent


def _module(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


vh_peers = _module("vh_peers")
agreement = _module("vh_agreement")
# The programs whose ON/INSIDE/HOLDS graph differs, all from the kit's deliberate fix "already grabbed
# also tests the hands": VirtualHome grabs an object that is already in one hand with the other.
TWO_HANDS = {"file624_1", "file688_1"}
# Programs whose strict match needs grab to remember the support VirtualHome's set order picks (a
# door jamb, not the character, among 25 CLOSE targets).
SET_ORDER = {"file180_1", "file211_1", "file241_1", "file287_2"}


@pytest.fixture(scope="module")
def peers():
    try:
        vh_peers.ensure()
    except vh_peers.PeerError as err:
        if err.unreachable:
            pytest.skip(f"the peer wheels are not cached and cannot be fetched: {err}")
        raise


@pytest.fixture(scope="module")
def programs(peers):
    return vh_peers.programs()


def test_all_518_programs_are_there(programs):
    assert len(programs) == 518 and {name for name, *_ in programs} >= TWO_HANDS


def test_a_sample_of_the_programs_under_vh_matches_the_recorded_graphs(programs):
    sample = programs[::12] + [p for p in programs if p[0] in TWO_HANDS | SET_ORDER]
    for name, lines, init, final in sample:
        ok, got = agreement.kit_run(lines, init)
        executable, states, loose, strict = agreement.compare(ok, got, final)
        assert executable and states, name
        assert loose == (name not in TWO_HANDS), name
        assert strict or name not in SET_ORDER, name
        if name in TWO_HANDS:      # the recorded graph has the object in both hands
            assert {e[1] for e in agreement.edges(final, agreement.LOOSE) - agreement.edges(got)} == {"HOLDS_LH"}
    counts, _ = agreement.agreement(sample, "kit")
    eai, _ = agreement.agreement(sample, "eai")
    assert counts[2] >= eai[2]                  # graph without CLOSE/FACING: at least as often as EAI


def _random_plan(rng, scene, length=10):
    ids = [i for i in scene.node_ids() if not scene.is_room(i)]
    plan = []
    for _ in range(length):
        action = rng.choice(["walk", "grab", "open", "close", "putin", "putback", "switchon", "switchoff"])
        args = [rng.choice(ids) for _ in range(2 if action in ("putin", "putback") else 1)]
        if action != "walk":
            plan.append(sim.format_step(sim.Step("walk", ((scene.class_of(args[-1]), args[-1]),))))
        plan.append(sim.format_step(sim.Step(action, tuple((scene.class_of(i), i) for i in args))))
    return plan


def _differences(scene, plan, peer):
    """Where the kit's vh rules and the peer disagree on `plan`: the first failing line, or the final
    graph (strict) up to it. The peer stops at any failure; the kit skips additional steps (EAI's
    scoring), so the graphs are compared on the lines before the first failure of either."""
    ok, failed, graph, message = vh_peers.run_peer(peer, scene.to_graph(), plan)
    result = sim.execute(scene, plan, rules="vh", stop_at_goal=False)
    first = result.skipped[0][0] if result.skipped else result.failed_step
    if first != failed:
        return f"first failure: kit {first} ({result.message or result.skipped}), {peer} {failed} ({message})"
    kit = sim.execute(scene, plan[:failed], rules="vh", stop_at_goal=False) if failed is not None else result
    if agreement.edges(kit.final_graph()) != agreement.edges(graph) or \
            agreement.states(kit.final_graph()) != agreement.states(graph):
        return "final graph: " + str(sorted(agreement.edges(kit.final_graph()) ^ agreement.edges(graph))[:6])
    return None


@pytest.mark.parametrize("peer", ["vh", "eai"])
def test_differential_oracle_and_random_plans_on_the_kits_scenes(peers, peer):
    rng = random.Random(35)
    tasks = datagen.load_tasks("indistribution")[:8] + datagen.load_tasks("longtasks")[:2]
    for task in tasks:
        for plan in (oracle.oracle_plan(task.scene, task.goal), _random_plan(rng, task.scene)):
            assert _differences(task.scene, plan, peer) is None, (task.task_id, plan)


def test_differential_defect_11_vh_matches_virtualhome(peers):
    from conftest import DEFECT_11
    task = next(t for t in datagen.load_tasks("indistribution") if t.task_id == "indistribution-0005")
    for peer in ("vh", "eai"):
        assert _differences(task.scene, DEFECT_11, peer) is None
        for put in ("[putback] <plate> (80) <plate> (80)", "[putin] <plate> (80) <plate> (80)"):
            assert _differences(task.scene, DEFECT_11[:4] + [put], peer) is None


def test_a_wheel_with_the_wrong_checksum_is_refused_and_not_an_offline_skip(tmp_path, monkeypatch):
    monkeypatch.setattr(vh_peers, "CACHE", tmp_path)
    with pytest.raises(vh_peers.PeerError, match="make peers") as missing:
        vh_peers.wheel("vh")
    (tmp_path / vh_peers.WHEELS["vh"][1]).write_bytes(b"not the wheel")
    with pytest.raises(vh_peers.PeerError, match="wrong sha256") as wrong:
        vh_peers.wheel("vh")
    assert not missing.value.unreachable and not wrong.value.unreachable
