"""The goal-sensitive instruction corpus (`mldt corpus`): standard library only.

Each training task is planned by a teacher, the kit's perfect reference answers (`oracle`) or any
model the backends serve, with N demos. The plan is executed and only tasks that succeed are kept,
with up to `--max-retry` attempts each (the paper's goal-sensitive generation). Every prompt/answer
pair of a kept task is recorded without its demos: the answers are replayed through the same
planner with no demos, so the recorded instruction is exactly the prompt the tuned model will see.
Files, per method, in `data/corpus/<method>/`: `train.json` and `dev.json` (the paper's schema: a
JSON list of `{"instruction", "input": "", "output"}`; dev is a seeded 10 % of the kept *tasks*, so
no task has pairs on both sides) and `manifest.json` (teacher, counts, checksums; the same inputs
give the same bytes). `tune.py` trains on these files.
"""
from __future__ import annotations

import json
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import datagen
import backends
from backends import llm
import mldt
import sim
from kit import DATA_DIR, LLM_METHODS, sha256_file, write_atomic

CORPUS_DIR = DATA_DIR / "corpus"
CORPUS_METHODS = LLM_METHODS
CORPUS_SCHEMA = 1


class TuneError(Exception):
    """A corpus, training run or adapter that cannot be made as asked; the message says what to do."""


# ----------------------------------------------------------------------------- files



def dump_json(obj: Any) -> str:
    return json.dumps(obj, indent=1, sort_keys=True, ensure_ascii=False) + "\n"


def load_examples(path: Path) -> list[dict]:
    """A corpus file: a JSON list of {"instruction", "input", "output"} with string values."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise TuneError(f"{path} does not exist; build it with `mldt corpus --method ...`") from None
    except json.JSONDecodeError as err:
        raise TuneError(f"{path} is not valid JSON ({err}); rebuild it with `mldt corpus`") from None
    if not isinstance(data, list):
        raise TuneError(f"{path} must hold a JSON list of examples, found {type(data).__name__}")
    for i, item in enumerate(data):
        if not isinstance(item, dict) or not all(
                isinstance(item.get(key), str) for key in ("instruction", "input", "output")):
            raise TuneError(f"{path}: example {i} lacks a string 'instruction', 'input' or 'output'")
    return data


def example_text(example: dict) -> tuple[str, str]:
    """(source, target) as the paper formats them: the bare instruction (plus the input after a
    newline when there is one; the corpus never has one) and the answer."""
    source = example["instruction"]
    if example["input"]:
        source = f"{source}\n{example['input']}"
    return source, example["output"]


# ----------------------------------------------------------------------------- corpus

@dataclass(frozen=True)
class TaskPairs:
    """What the teacher produced for one task: its demo-free pairs, and whether the plan succeeded."""
    task_id: str
    success: bool
    attempts: int
    pairs: tuple[tuple[str, str, str], ...]      # (level, instruction, output)
    note: str = ""


def _replay_without_demos(task, method: str, answers: Sequence[str]):
    """Plan `task` with `method` and no demos, answering each call with the next teacher answer.

    Returns the PlanResult: its outputs carry the demo-free prompts, its plan what the answers mean."""

    queue = list(answers)

    def answer(prompt: str) -> str:
        return queue.pop(0) if queue else ""

    result = mldt.make_planner(method, demos=0).plan(task, llm.ScriptedBackend(answer))
    return result, len(queue)


def teacher_pairs(task, method: str, teacher: str, backend=None, demos: int = 3,
                  max_retry: int = 1) -> TaskPairs:
    """Plan one task with the teacher, execute it, and return its demo-free pairs.

    `teacher` is `oracle` (mldt.reference_outputs, no model) or a backend spec; `backend` is that
    backend, opened once by the caller. Up to `max_retry` planning-and-execution attempts (only a
    sampling teacher can differ between them); the last attempt counts."""

    if max_retry < 1:
        raise TuneError(f"--max-retry must be at least 1, got {max_retry}")
    note = ""
    for attempt in range(1, max_retry + 1):
        if teacher == "oracle":
            answers = [text for _level, _prompt, text in mldt.reference_outputs(task, method)]
            teacher_plan = None
        else:
            result = mldt.make_planner(method, demos=demos).plan(task, backend)
            answers = [out["text"] for out in result.outputs]
            teacher_plan = result.plan
        replay, unused = _replay_without_demos(task, method, answers)
        if unused or (teacher_plan is not None and replay.plan != teacher_plan):
            # The demo-free planner asked differently than the teacher was asked: the pairs would
            # not be what the tuned model sees. Count the task as failed rather than keep them.
            note = "replay without demos did not reproduce the teacher's calls"
            success = False
        else:
            execution = sim.execute(task.scene, replay.plan, task.goal)
            success = execution.success
            note = "" if success else f"plan failed: {execution.error_type or 'goal not reached'}"
        if success:
            pairs = tuple((out["level"], out["prompt"], out["text"].strip()) for out in replay.outputs)
            return TaskPairs(task.task_id, True, attempt, pairs)
    return TaskPairs(task.task_id, False, max_retry, (), note)


def split_tasks(task_ids: Sequence[str], dev_fraction: float, seed: int) -> tuple[set[str], set[str]]:
    """Seeded split of task ids into (train, dev); dev gets round(fraction * n) tasks, at least one
    when there are two or more tasks and the fraction is positive."""
    if not 0 <= dev_fraction < 1:
        raise TuneError(f"--dev-fraction must be in [0, 1), got {dev_fraction}")
    ids = sorted(task_ids)
    random.Random(f"mldt-corpus-split:{seed}").shuffle(ids)
    n_dev = round(dev_fraction * len(ids))
    if dev_fraction > 0 and n_dev == 0 and len(ids) >= 2:
        n_dev = 1
    return set(ids[n_dev:]), set(ids[:n_dev])


def build_corpus(method: str, teacher: str = "oracle", tasks: Sequence | None = None,
                 demos: int = 3, max_retry: int = 1, dev_fraction: float = 0.1, seed: int = 0,
                 out_dir: Path | None = None, log: Callable[[str], None] = print) -> dict:
    """Build `out_dir/{train,dev,manifest}.json` for one method; returns the manifest.

    `tasks` defaults to the training split (`datagen.load_tasks("train", "train")`)."""
    if method not in CORPUS_METHODS:
        raise TuneError(f"unknown corpus method {method!r}; choose one of {', '.join(CORPUS_METHODS)}")
    if tasks is None:
        tasks = datagen.load_tasks("train", "train")
    if not tasks:
        raise TuneError("no training tasks; generate them first (`mldt data`)")
    backend, identity = None, {"kind": "oracle", "source": "mldt.reference_outputs"}
    if teacher != "oracle":
        backend = backends.open_backend(teacher)
        identity = backend.identity()
    out_dir = Path(out_dir or CORPUS_DIR / method)

    results = []
    started = time.monotonic()
    for i, task in enumerate(sorted(tasks, key=lambda t: t.task_id)):
        results.append(teacher_pairs(task, method, teacher, backend, demos, max_retry))
        if (i + 1) % 500 == 0 or i + 1 == len(tasks):
            kept = sum(r.success for r in results)
            log(f"corpus {method}: {i + 1}/{len(tasks)} tasks, {kept} kept "
                f"({time.monotonic() - started:.0f} s)")
    kept = [r for r in results if r.success]
    train_ids, dev_ids = split_tasks([r.task_id for r in kept], dev_fraction, seed)
    splits: dict[str, list[dict]] = {"train": [], "dev": []}
    levels: dict[str, dict[str, int]] = {"train": {}, "dev": {}}
    groups: dict[str, list[list]] = {"train": [], "dev": []}
    for result in kept:
        split = "dev" if result.task_id in dev_ids else "train"
        groups[split].append([result.task_id, len(result.pairs)])
        for level, instruction, output in result.pairs:
            splits[split].append({"instruction": instruction, "input": "", "output": output})
            levels[split][level] = levels[split].get(level, 0) + 1
    if not splits["train"]:
        raise TuneError(f"the teacher {teacher!r} solved none of the {len(tasks)} tasks for {method}; "
                        "nothing to train on (try the oracle teacher or more demos)")

    files = {}
    for split, examples in splits.items():
        path = out_dir / f"{split}.json"
        write_atomic(path, json.dumps(examples, indent=1, ensure_ascii=False) + "\n")
        files[f"{split}.json"] = sha256_file(path)
    failures = [{"task_id": r.task_id, "note": r.note} for r in results if not r.success]
    manifest = {
        "schema": CORPUS_SCHEMA,
        "method": method,
        "teacher": teacher,
        "teacher_identity": identity,
        "demos": demos if teacher != "oracle" else 0,
        "max_retry": max_retry,
        "source": "datagen.load_tasks('train', 'train')",
        "dev_fraction": dev_fraction,
        "seed": seed,
        "tasks": len(results),
        "tasks_kept": len(kept),
        "tasks_dev": len(dev_ids),
        "retried_successes": sum(r.attempts > 1 for r in kept),
        "failed": failures,
        "examples": {split: len(examples) for split, examples in splits.items()},
        "levels": levels,
        # (task id, number of consecutive examples) in file order: lets training take whole tasks
        "task_examples": groups,
        "sha256": files,
    }
    write_atomic(out_dir / "manifest.json", dump_json(manifest))
    return manifest


def select_tasks(examples: list[dict], groups: list[list], max_tasks: int | None,
                 seed: int) -> list[dict]:
    """The examples of a seeded sample of `max_tasks` whole tasks (all when None), in file order.

    `groups` is the manifest's `task_examples` for the file: (task id, example count) in order.
    Sampling tasks, not examples, keeps every method on the same number of tasks (the paper's
    "similar number of training samples"), although MLDT has about ten examples per task."""
    if sum(count for _, count in groups) != len(examples):
        raise TuneError("the corpus manifest's task_examples do not add up to the examples in the "
                        "file; rebuild the corpus with `mldt corpus`")
    if max_tasks is None or max_tasks >= len(groups):
        return list(examples)
    chosen = set(random.Random(f"mldt-tasks:{seed}").sample(range(len(groups)), max_tasks))
    selected, start = [], 0
    for index, (_, count) in enumerate(groups):
        if index in chosen:
            selected += examples[start:start + count]
        start += count
    return selected


def corpus_checksum(corpus_dir: Path) -> str:
    """sha256 of the corpus manifest, which holds the checksums of train.json and dev.json; checks
    those first so a hand-edited corpus is caught before training on it."""
    manifest_path = Path(corpus_dir) / "manifest.json"
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise TuneError(f"{manifest_path} does not exist; build the corpus with `mldt corpus`") from None
    for name, expected in sorted(manifest.get("sha256", {}).items()):
        if sha256_file(Path(corpus_dir) / name) != expected:
            raise TuneError(f"{Path(corpus_dir) / name} does not match its manifest checksum; "
                            "rebuild the corpus with `mldt corpus`")
    return sha256_file(manifest_path)



def _methods(value: str) -> list[str]:
    return list(CORPUS_METHODS) if value == "all" else [value]


def cmd_corpus(args) -> int:
    try:
        for method in _methods(args.method):
            manifest = build_corpus(method, teacher=args.teacher, demos=args.demos,
                                    max_retry=args.max_retry, dev_fraction=args.dev_fraction,
                                    seed=args.seed, out_dir=Path(args.out) / method if args.out else None,
                                    tasks=_limited_tasks(args.limit))
            print(f"corpus {method}: {manifest['tasks_kept']}/{manifest['tasks']} tasks kept, "
                  f"{manifest['examples']['train']} train and {manifest['examples']['dev']} dev examples")
    except (TuneError, datagen.DataError, OSError) as err:   # OSError: a file that cannot be read or written
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


def _limited_tasks(limit: int | None):
    if limit is None:
        return None
    return datagen.load_tasks("train", "train")[:limit]


def register(subparsers) -> None:
    corpus = subparsers.add_parser(
        "corpus", help="build the goal-sensitive instruction-tuning corpus of a method",
        description="Plan every training task with a teacher, keep the tasks that succeed and write "
                    "their demo-free prompt/answer pairs to data/corpus/<method>/.")
    corpus.add_argument("--method", required=True, choices=list(CORPUS_METHODS) + ["all"])
    corpus.add_argument("--teacher", default="oracle",
                        help="oracle (the kit's reference answers) or a backend spec "
                             "(smollm2-135m, a .gguf path, http://...)")
    corpus.add_argument("--demos", type=int, default=3, help="demos per prompt for a model teacher")
    corpus.add_argument("--max-retry", type=int, default=1, help="attempts per task (the paper: 1)")
    corpus.add_argument("--dev-fraction", type=float, default=0.1)
    corpus.add_argument("--seed", type=int, default=0)
    corpus.add_argument("--limit", type=int, default=None, help="only the first N training tasks")
    corpus.add_argument("--out", default=None, help="corpus root (default data/corpus)")
    corpus.set_defaults(run=cmd_corpus)
