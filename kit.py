"""The kit's shared facts, each in one place: where things are, the test sets (and the paper's names
for them) and the methods, and the helpers every module uses (canonical JSON, checksums, atomic
writes, staged folders).

Every other module imports these from here; this module imports nothing of the kit.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent
DATA_DIR = ROOT / "data"
RESULTS_DIR = ROOT / "results"
DATASETS = ("indistribution", "novelscenes", "noveltasks", "longtasks")
DATASET_NAMES = {"indistribution": "In-Distribution", "novelscenes": "NovelScenes",   # the paper's names
                 "noveltasks": "NovelTasks", "longtasks": "LongTasks"}
LLM_METHODS = ("embodied", "react", "mldt", "mldt-goal", "mldt-task")   # the paper's modes (mldt.py)
METHODS = LLM_METHODS + ("oracle",)                                      # and the upper bound, no model


def warn(message) -> None:
    """The one way the kit warns a person: `warning: ...` on stderr, as errors print `error: ...`
    (the command line routes Python's own warnings here too, cli.py)."""
    print(f"warning: {message}", file=sys.stderr)


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def canonical_json(value) -> str:
    """The one JSON form the kit hashes and writes records in: sorted keys, no spaces, UTF-8 as is."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def sha256_json(value) -> str:
    return sha256_text(canonical_json(value))


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def write_atomic(path: str | os.PathLike, data: bytes | str) -> None:
    """Write `data` (str as UTF-8) through a fsynced temporary file in the same folder and
    `os.replace`, so a reader sees the old file or the new one, never a partial one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as err:              # name the file being written, not the temporary one
        raise OSError(err.errno, err.strerror, str(path)) from None
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data.encode("utf-8") if isinstance(data, str) else data)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o644)            # mkstemp makes the file private; the kit's files are shared data
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextlib.contextmanager
def staged_dir(final: Path, prefix: str):
    """A temporary folder beside `final`, moved into its place (replacing it) when the block ends
    without an error, and removed otherwise: a half-written folder never takes a good one's place."""
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=final.parent))
    try:
        yield tmp
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
