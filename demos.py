"""Demo pools and retrieval: the kit's rapidfuzz stand-in for MLDT's sentence-embedding `get_demo`.

A pool is a list of `{"match": str, "content": str}` entries: `content` is a demo as the paper stores
it (prompt body plus answer, stripped) and `match` its masked key (`prompts.match_goal` /
`prompts.match_task`). Pools live in `data/demos/<pool>.jsonl.gz` (one sorted, deduplicated JSON
object per line, gzip with a zero timestamp, so the same pool gives the same bytes) and are loaded
lazily, only when a planner with demos asks for one (the paper's constructor loaded all six pools and
crashed on the two it did not ship). `mldt.build_demo_pools` makes them from the training split.

Retrieval (`DemoPool.top`): the query is scored against every distinct match string with
`rapidfuzz.fuzz.ratio` (normalized InDel similarity, 0-100, no preprocessing: the masked strings are
compared as written); the entries are ranked by descending (score, match, content), the paper's own
sort order (`scores.sort(reverse=True)` over [score, match, content]), and the first k (3 in the
paper) are returned, most similar first.
"""
from __future__ import annotations

import functools
import gzip
import hashlib
import io
import json
import os
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from rapidfuzz import fuzz, process

from kit import DATA_DIR, write_atomic

DEMO_DIR = DATA_DIR / "demos"
POOLS = ("embodied", "react", "task", "task-action", "goal-action", "action")
TOP_K = 3
SCORER = "rapidfuzz.fuzz.ratio"
TIE_BREAK = "descending (score, match, content), as the paper's sort"


class DemoPoolError(RuntimeError):
    """A pool file is missing or unreadable."""


class DemoPool:
    """One pool, indexed for fast retrieval: distinct match strings, each with its contents."""

    def __init__(self, name: str, entries: Iterable[dict], sha256: str | None = None):
        grouped: dict[str, set[str]] = {}
        for entry in entries:
            grouped.setdefault(entry["match"], set()).add(entry["content"])
        self.name, self.sha256 = name, sha256
        self.matches = sorted(grouped)
        self.contents = [sorted(grouped[m], reverse=True) for m in self.matches]
        self.size = sum(len(c) for c in self.contents)

    def top(self, query: str, k: int = TOP_K) -> list[str]:
        """The k contents most similar to `query`, most similar first (ties as in TIE_BREAK)."""
        if k <= 0 or not self.matches:
            return []
        scores = process.cdist([query], self.matches, scorer=fuzz.ratio, workers=1)[0]
        # Only matches scoring at least the k-th best can contribute (each has >= 1 content).
        floor = np.partition(scores, -min(k, len(scores)))[-min(k, len(scores))]
        candidates = sorted((float(scores[i]), self.matches[i], i)
                            for i in np.flatnonzero(scores >= floor))
        found: list[str] = []
        for _, _, index in reversed(candidates):
            for content in self.contents[index]:
                found.append(content)
                if len(found) == k:
                    return found
        return found


def pool_path(name: str, directory: str | os.PathLike | None = None) -> Path:
    if name not in POOLS:
        raise ValueError(f"unknown demo pool {name!r}; pools are {', '.join(POOLS)}")
    return Path(directory or DEMO_DIR) / f"{name}.jsonl.gz"


@functools.lru_cache(maxsize=None)
def _load(path: str) -> DemoPool:
    file = Path(path)
    try:
        data = file.read_bytes()
    except FileNotFoundError:
        raise DemoPoolError(f"demo pool {file} is missing; build the pools with `mldt demos` "
                            f"(or plan with demos=0)") from None
    try:
        lines = gzip.decompress(data).decode("utf-8").splitlines()
        entries = [json.loads(line) for line in lines if line]
        for entry in entries:
            if not isinstance(entry.get("match"), str) or not isinstance(entry.get("content"), str):
                raise ValueError("an entry lacks a string 'match' or 'content'")
    except (OSError, EOFError, UnicodeDecodeError, ValueError) as err:
        raise DemoPoolError(f"demo pool {file} is unreadable ({err}); rebuild it with `mldt demos`") from None
    return DemoPool(file.name.split(".")[0], entries, hashlib.sha256(data).hexdigest())


def load_pool(name: str, directory: str | os.PathLike | None = None) -> DemoPool:
    """The named pool, read once per process and cached."""
    return _load(str(pool_path(name, directory).resolve()))


def encode_pool(entries: Iterable[dict]) -> bytes:
    """The file bytes of a pool: entries deduplicated and sorted, one JSON object a line, gzipped
    without timestamp or file name, so equal pools give equal bytes."""
    unique = sorted({(e["match"], e["content"]) for e in entries})
    text = "".join(json.dumps({"match": m, "content": c}, ensure_ascii=False, sort_keys=True) + "\n"
                   for m, c in unique)
    buffer = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=buffer, mtime=0, compresslevel=9) as handle:
        handle.write(text.encode("utf-8"))
    return buffer.getvalue()


def write_pool(path: str | os.PathLike, entries: Sequence[dict]) -> Path:
    """Write a pool atomically (temp file in the same folder, then os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, encode_pool(entries))
    _load.cache_clear()
    return path
