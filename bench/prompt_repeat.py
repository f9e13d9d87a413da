"""Does a shipped completion ever repeat its prompt, where the paper's prompt split and the kit's parse differ?

    .venv/bin/python bench/prompt_repeat.py [--live N]

The paper's code decodes prompt + answer and keeps `output.split(prompt)[-1]`, then cuts at the first
marker; the kit's backends return only the continuation, generated with that marker as a stop
sequence. Every completion of every shipped store (data/transcripts/*.jsonl.gz) is checked for what a
repeat of its own prompt would leave in it: the whole prompt, the prompt's header line (a whole copy
starts with it), its goal or task line, its last line (`def task():`), its body (from its last marker
on) and the stop marker itself. Each completion is then parsed three ways: as the kit parsed it before
the prompt split (strip, cut at the marker, parse), by the paper's rule taken literally on prompt +
completion, and by the kit's parse path now (`prompts.read_answer`). Writes
results/bench/prompt_repeat.json and prints "N of N completions agree" per store; exits 1 if any differ.

A stored completion ends at the first marker, so it cannot show what a model writes after it. `--live N`
generates N action-level completions of the base model's store (evenly spaced; short prompts, so a
whole copy fits) again with the base model and no stop sequence, up to the prompt's length plus the
action cap, and counts those that run past the marker and those that repeat their prompt
(a few minutes on one core for N=12; greedy, so the same N gives the same counts).
"""
from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import evaluate  # noqa: E402
from backends import llm  # noqa: E402
import mldt  # noqa: E402
import prompts as P  # noqa: E402
from backends.transcripts import TranscriptStore  # noqa: E402

STORES = evaluate.ROOT / "data" / "transcripts"
OUT = evaluate.ROOT / "results" / "bench" / "prompt_repeat.json"
LIVE_STORE = "smollm2-135m.jsonl.gz"         # the base model with 3 demos: the one whose answers run on


def level_of(prompt: str):
    """(marker, parser) of the level that sent `prompt`: the task header, or an action body."""
    if prompt.startswith(P.task_header()):
        return P.GOAL_MARKER, P.parse_subtasks
    goal_line = prompt.split("\n")[-3]            # the prompt ends `<goal or task line>\ndef task():\n`
    return (P.ACTION_MARKER if goal_line.startswith(P.ACTION_MARKER) else P.GOAL_MARKER), P.parse_actions


def parsed(text: str, marker: str, parse) -> list[str]:
    return parse(P.truncate(text.strip(), marker)[0])[0]


def check(record: dict, counts: Counter) -> None:
    prompt, text = record["prompt"], record["text"]
    marker, parse = level_of(prompt)
    lines = prompt.split("\n")
    counts["completions"] += 1
    counts[f"finish_{record['finish_reason']}"] += 1
    counts["stop_is_marker"] += record["stop"] == [marker]
    counts["whole_prompt"] += prompt in text
    counts["header_line"] += lines[0] in text
    counts["goal_line"] += lines[-3] in text
    counts["last_line"] += lines[-2] in text
    counts["body"] += prompt[prompt.rfind(marker):] in text
    counts["marker"] += marker in text
    counts["marker_twice"] += text.count(marker) >= 2
    kit_before = parsed(text, marker, parse)
    paper = parsed((prompt + text).split(prompt)[-1], marker, parse)
    kit_now = P.read_answer(text, marker, parse, prompt).parsed
    counts["agree"] += kit_before == paper == kit_now


def live(n: int) -> dict:
    """Counts over `n` action-level prompts of LIVE_STORE generated again without stop sequences."""
    store = TranscriptStore(STORES / LIVE_STORE)
    records = [r for r in map(store.get, store.keys()) if "text" in r and level_of(r["prompt"])[0] == P.ACTION_MARKER]
    sample = records[:: max(1, len(records) // n)][:n]
    backend, counts = llm.LlamaBackend(loop_stop=False), Counter()
    for record in sample:
        prompt = record["prompt"]
        cap = len(backend.tokenize(prompt)) + mldt.MAX_TOKENS["action"]
        text = backend.complete(prompt, max_tokens=cap, stop=()).text
        counts["completions"] += 1
        counts["stored_is_prefix"] += text.startswith(record["text"])
        counts["past_marker"] += P.ACTION_MARKER in text
        counts["header_line"] += prompt.split("\n")[0] in text
        counts["whole_prompt"] += prompt in text
        counts["agree"] += parsed(text, P.ACTION_MARKER, P.parse_actions) == \
            parsed((prompt + text).split(prompt)[-1], P.ACTION_MARKER, P.parse_actions)
    return {"store": LIVE_STORE, **dict(sorted(counts.items()))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--live", type=int, default=0, metavar="N",
                        help="also generate N action-level completions again without stop sequences")
    args = parser.parse_args(argv)
    stores, total = {}, Counter()
    for path in sorted(STORES.glob("*.jsonl.gz")):
        store, counts = TranscriptStore(path), Counter()
        for key in store.keys():
            record = store.get(key)
            if "text" in record:                  # not a recorded PromptTooLong
                check(record, counts)
        stores[path.name] = dict(sorted(counts.items()))
        total.update(counts)
        print(f"{path.name}: {counts['agree']} of {counts['completions']} completions agree; "
              f"{counts['whole_prompt']} hold their prompt, {counts['header_line']} its header line",
              file=sys.stderr)
    print(f"{total['agree']} of {total['completions']} shipped completions parse the same under the paper's "
          f"prompt split and the kit's parse; {total['whole_prompt']} hold their whole prompt, "
          f"{total['header_line']} its header line, {total['marker']} the stop marker")
    out = {"total": dict(sorted(total.items())), "stores": stores, "command": "python bench/prompt_repeat.py"}
    if args.live > 0:
        out["live"] = live(args.live)
        out["command"] += f" --live {args.live}"
        print(f"live, no stop sequence: {out['live']['past_marker']} of {out['live']['completions']} run past "
              f"the marker, {out['live']['whole_prompt']} repeat their prompt, {out['live']['header_line']} its "
              f"header line")
    evaluate.write_json_atomic(OUT, out)
    return 0 if total["agree"] == total["completions"] else 1


if __name__ == "__main__":
    sys.exit(main())
