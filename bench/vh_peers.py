"""Peer executors and a peer data set for the `vh` rules: VirtualHome's own evolving graph and the
Embodied Agent Interface's fork of it, from two MIT-licensed wheels on the package index.

* `python bench/vh_peers.py fetch` (`make peers`): `pip download --no-deps` both wheels into
  `.peers/` (gitignored), verify their sha256, keep them there. Fetching again does nothing.
* `load(which)`: VirtualHome's `evolving_graph` package (`"vh"`, from virtualhome 2.3.0) or EAI's
  (`"eai"`, from eai-eval 1.0.5), imported straight from the wheel (a zip) without its package
  `__init__` (VirtualHome's imports the Unity client) and without the wheel's pinned dependencies.
* `run_peer(which, graph, lines)`: run script lines with the peer's `ScriptExecutor` (objects looked up
  by id, as `execute` does) and return (executable, index of the failing line or None, final graph).
* `programs()`: EAI's 518 VirtualHome programs on TrimmedTestScene1 with their recorded graphs.

Nothing here is copied from the peers: they are loaded from the verified wheels at run time.
"""
from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import types
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CACHE = Path(os.environ.get("MLDT_PEERS", ROOT / ".peers"))
WHEELS = {
    "vh": ("virtualhome==2.3.0", "virtualhome-2.3.0-py3-none-any.whl",
           "68d299d649aaaf0229a3f25a633c4b44dffbad2cc68e963d2ba265106460f858"),
    "eai": ("eai-eval==1.0.5", "eai_eval-1.0.5-py3-none-any.whl",
            "fe09f2a84cfb2451e111d02a2fa57e18797e747b73de23cb036d0d4e6502099f"),
}
_PACKAGE = {"vh": "virtualhome.simulation.evolving_graph", "eai": "virtualhome_eval.simulation.evolving_graph"}
_DATA = "virtualhome_eval/dataset/programs_processed_precond_nograb_morepreconds/"
_EQUIVALENCE = "virtualhome_eval/resources/class_name_equivalence.json"


class PeerError(RuntimeError):
    """A wheel that cannot be fetched (`.unreachable`: the registry could not be reached) or is wrong."""

    def __init__(self, message: str, unreachable: bool = False):
        super().__init__(message)
        self.unreachable = unreachable


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def wheel(which: str) -> Path:
    """The verified cached wheel; PeerError if it is missing or its checksum is wrong."""
    spec, name, sha = WHEELS[which]
    path = CACHE / name
    if not path.is_file():
        raise PeerError(f"{name} is not in {CACHE}: run `make peers`")
    if _sha256(path) != sha:
        raise PeerError(f"{path} has the wrong sha256 (expected {sha}): delete it and run `make peers`")
    return path


def fetch() -> list[Path]:
    """Download the missing wheels without dependencies and verify them (atomic: a bad download is
    never left in the cache)."""
    CACHE.mkdir(parents=True, exist_ok=True)
    paths = []
    for which, (spec, name, sha) in WHEELS.items():
        target = CACHE / name
        if not target.is_file():
            with tempfile.TemporaryDirectory(dir=CACHE) as tmp:
                done = subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "--quiet",
                                       "--disable-pip-version-check", spec, "-d", tmp],
                                      capture_output=True, text=True)
                got = Path(tmp) / name
                if done.returncode != 0 or not got.is_file():
                    tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
                    raise PeerError(f"pip download {spec} failed: {tail[0]}", unreachable=True)
                if _sha256(got) != sha:
                    raise PeerError(f"downloaded {name} has sha256 {_sha256(got)}, expected {sha}")
                os.replace(got, target)
        paths.append(wheel(which))
    return paths


def ensure() -> None:
    """Fetch what is missing; PeerError(unreachable=True) only when pip cannot reach the registry."""
    try:
        for which in WHEELS:
            wheel(which)
    except PeerError:
        fetch()


_LOADED: dict[str, types.ModuleType] = {}


def load(which: str) -> types.SimpleNamespace:
    """The peer's execution, environment, scripts modules (and `equivalence`, EAI's name table)."""
    if which not in _LOADED:
        path = wheel(which)
        package = _PACKAGE[which]
        parts = package.split(".")
        for i in range(1, len(parts)):      # empty parent packages: skip the wheels' __init__ files
            name = ".".join(parts[:i])
            if name not in sys.modules:
                stub = types.ModuleType(name)
                stub.__path__ = [str(path / "/".join(parts[:i]))]
                sys.modules[name] = stub
        spec = importlib.util.spec_from_file_location(
            package, str(path / "/".join(parts) / "__init__.py"),
            submodule_search_locations=[str(path / "/".join(parts))])
        module = importlib.util.module_from_spec(spec)
        sys.modules[package] = module     # its __init__ is empty in both wheels
        _LOADED[which] = module
    base = _PACKAGE[which]
    execution = importlib.import_module(base + ".execution")
    environment = importlib.import_module(base + ".environment")
    scripts = importlib.import_module(base + ".scripts")
    return types.SimpleNamespace(execution=execution, environment=environment, scripts=scripts,
                                 equivalence=_equivalence())


def _equivalence() -> dict:
    with zipfile.ZipFile(wheel("eai")) as z:
        return json.loads(z.read(_EQUIVALENCE))


def peer_graph(graph: dict) -> dict:
    """A kit graph in the shape the peers read (they index Property/State enums by name)."""
    return {"nodes": [{k: n[k] for k in ("id", "class_name", "category", "properties", "states")}
                      for n in graph["nodes"]], "edges": graph["edges"]}


def run_peer(which: str, graph: dict, lines: list[str]):
    """(executable, failing line index or None, final graph, message) of `lines` under the peer."""
    import sim
    peer = load(which)
    script_lines = []
    for i, line in enumerate(lines):
        step = sim.parse_line(line)         # ids in the dataset form (1.319) as plain ids for the peer
        try:
            text = sim.format_step(step) if isinstance(step, sim.Step) else line
            script_lines.append(peer.scripts.parse_script_line(text, i + 1))
        except Exception as err:            # the peer's parser raises on a bad line
            return False, i, peer_graph(graph), f"parse: {err}"
    env_graph = peer.environment.EnvironmentGraph(peer_graph(graph))
    executor = peer.execution.ScriptExecutor(env_graph, peer.equivalence)
    state = peer.environment.EnvironmentState(env_graph, peer.equivalence, instance_selection=True)
    script = peer.scripts.Script(script_lines)
    for i in range(len(script_lines)):      # ScriptExecutor.execute(w_graph_list=False), step by step
        try:
            new = next(executor.call_action_method(script.from_index(i), state, executor.info, 0), None)
        except Exception as err:            # e.g. virtualhome 2.3.0's FIND of a far object (TypeError)
            return False, i, state.to_dict(), f"crash: {type(err).__name__}: {err}"
        if new is None:
            return False, i, state.to_dict(), executor.info.get_error_string()
        state = new
    return True, None, state.to_dict(), executor.info.get_error_string()


def programs() -> list[tuple[str, list[str], dict, dict]]:
    """(name, script lines, init graph, final graph) of EAI's 518 programs, sorted by name."""
    import sim
    out = []
    with zipfile.ZipFile(wheel("eai")) as z:
        names = sorted(n for n in z.namelist() if n.startswith(_DATA + "executable_programs/")
                       and n.endswith(".txt"))
        for name in names:
            graphs = name.replace("executable_programs", "init_and_final_graphs")[:-4] + ".json"
            if graphs not in z.namelist():
                continue
            g = json.loads(z.read(graphs))
            lines = sim.script_lines(z.read(name).decode("utf-8", "replace"))
            out.append((name.split("/")[-1][:-4], lines, g["init_graph"], g["final_graph"]))
    return out


if __name__ == "__main__":
    if sys.argv[1:] != ["fetch"]:
        sys.exit("usage: python bench/vh_peers.py fetch")
    try:
        for p in fetch():
            print(f"{p.name}: sha256 verified")
    except PeerError as err:
        if err.unreachable:         # offline: `make test` goes on, and the peer tests skip saying why
            print(f"warning: {err}; the peer tests will skip", file=sys.stderr)
            sys.exit(0)
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
