"""Opening a model backend by name, with its settings checked, and the `mldt complete` and
`mldt transcripts` commands.

`open_backend(spec, **settings)`:

    smollm2-135m | path/to/model.gguf     llama.cpp through llama-cpp-python (llm.LlamaBackend)
    http://host:port[/v1]                 an OpenAI-compatible server (remote.HTTPBackend)
    replay:path/to/file.jsonl.gz          recorded completions (live=SPEC computes and records misses)

and `record=FILE` wraps any of them in a recorder. Every setting is checked against `llm.SETTINGS`
(by the backend's constructor, or here where none takes it), so a bad `--set` value is a message
naming the setting and its range.
"""
from __future__ import annotations

import inspect
import json
import sys
from pathlib import Path
from typing import Sequence

import fetch
from backends.grammar import GrammarError
from backends.llm import Backend, LlamaBackend, LLMError, check_setting
from backends.transcripts import RecordingBackend, ReplayBackend, TranscriptStore, merge_stores
from backends.batched import BatchedLlamaBackend
from backends.remote import HTTPBackend


def _check_names(cls, settings: dict, positional: int = 1) -> None:
    """An LLMError unless `cls` takes every one of `settings` (their values it checks itself)."""
    accepted = list(inspect.signature(cls).parameters)[positional:]
    unknown = sorted(set(settings) - set(accepted))
    if unknown:
        raise LLMError(f"{cls.__name__} does not take {', '.join(unknown)}; it takes {', '.join(accepted)}")


def _construct(cls, *args, **settings):
    _check_names(cls, settings, len(args))
    return cls(*args, **settings)


def open_backend(spec: str, **settings) -> Backend:
    """A backend from a spec: a model alias or .gguf path, an http(s) URL, or `replay:FILE`.

    `record=FILE` records every completion; with `replay:FILE`, `live=SPEC` answers and records the
    calls the file lacks (other settings then go to that live backend), and without `live` the
    settings pick one of the recorded backends (e.g. `repeat_penalty=1.1`). `parallel=K` (K > 1)
    opens a llama.cpp model as batched.BatchedLlamaBackend, which decodes K concurrent calls together.
    """
    for name in ("record", "live"):
        check_setting(name, settings.get(name), null_ok=True)
    record = settings.pop("record", None)
    parallel = settings.pop("parallel", 1)             # concurrent calls; only llama.cpp needs to know
    check_setting("parallel", parallel)
    if spec.startswith("replay:"):
        store = TranscriptStore(spec[len("replay:"):])
        live = settings.pop("live", None)
        if live:
            live_backend = open_backend(live, parallel=parallel, **settings)
            backend = ReplayBackend(store, fallback=RecordingBackend(live_backend, store))
        else:
            for name, value in settings.items():
                check_setting(name, value, null_ok=True)
            backend = ReplayBackend(store, match=settings)
    elif spec.startswith(("http://", "https://")):
        backend = _construct(HTTPBackend, spec, **settings)
    elif spec in fetch.MODELS or spec.endswith(".gguf") or Path(spec).is_file():
        if parallel > 1:                               # several calls at once, one batch (batched.py)
            _check_names(LlamaBackend, settings)
            backend = BatchedLlamaBackend(spec, slots=parallel, **settings)
        else:
            backend = _construct(LlamaBackend, spec, **settings)
    else:
        raise LLMError(f"unknown backend {spec!r}: use a model alias ({', '.join(sorted(fetch.MODELS))}), "
                       "a .gguf path, an http(s):// URL or replay:FILE")
    if record:
        backend = RecordingBackend(backend, TranscriptStore(record))
    return backend


# ----------------------------------------------------------------------------------------------------
# command line

def _parse_value(text: str):
    try:
        return json.loads(text)
    except ValueError:
        return text


def parse_settings(items: Sequence[str]) -> dict:
    """`--set NAME=VALUE` options as backend settings (VALUE read as JSON where it is JSON)."""
    malformed = [item for item in items if "=" not in item]
    if malformed:
        raise LLMError(f"--set {malformed[0]!r}: write NAME=VALUE, e.g. --set repeat_penalty=1.1")
    return {name: _parse_value(value) for name, value in (item.split("=", 1) for item in items)}


def _cmd_complete(args) -> int:
    try:
        settings = parse_settings(args.set)
    except LLMError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    prompt = sys.stdin.read() if args.prompt == "-" else args.prompt
    try:
        grammar_text = Path(args.grammar).read_text(encoding="utf-8") if args.grammar else None
    except (OSError, UnicodeDecodeError) as err:
        print(f"error: cannot read the grammar file {args.grammar}: {getattr(err, 'strerror', None) or err}",
              file=sys.stderr)
        return 2
    try:
        backend = open_backend(args.backend, **settings)
        result = backend.complete(prompt, args.max_tokens, args.stop, grammar_text)
    except (LLMError, GrammarError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(result.text)
    print(f"[{result.tokens_in} tokens in, {result.tokens_out} out, {result.seconds:.2f} s, "
          f"{result.finish_reason}, key {result.key[:12] if result.key else None}]", file=sys.stderr)
    return 0


def _cmd_transcripts(args) -> int:
    if args.file == "merge":
        return _cmd_merge(args.more)
    if args.more:
        print("error: give one transcript file, or `mldt transcripts merge OUT IN...`", file=sys.stderr)
        return 2
    if not Path(args.file).is_file():   # TranscriptStore would read a missing file as an empty store
        print(f"error: {args.file}: no such transcript file; the shipped stores are "
              f"data/transcripts/*.jsonl.gz", file=sys.stderr)
        return 1
    try:
        store = TranscriptStore(args.file)
        store.verify()                  # every record, so that a corrupt byte anywhere is named
        identities = store.identities()
    except (LLMError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(f"{args.file}: {len(store)} completions, {len(identities)} backend(s)"
          + (f", {store.torn_bytes} bytes of a cut-off last record" if store.torn_bytes else ""))
    for ident_id, ident in sorted(identities.items()):
        print(f"  {ident_id[:12]} {json.dumps(ident, sort_keys=True)}")
    return 0


def _cmd_merge(paths: Sequence[str]) -> int:
    """`mldt transcripts merge OUT IN...`: the stores of many machines joined into one."""
    if len(paths) < 2:
        print("error: give the new store and the stores to join: mldt transcripts merge OUT IN...", file=sys.stderr)
        return 2
    try:
        merged = merge_stores(paths[0], paths[1:])
    except (LLMError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"{paths[0]}: {len(merged)} completions, {len(merged.identities())} backend(s), from {len(paths) - 1} stores")
    return 0


def register(subparsers) -> None:
    complete = subparsers.add_parser("complete", help="one completion from a backend (model, URL or replay)")
    complete.add_argument("prompt", help="the prompt text, or - to read it from stdin")
    complete.add_argument("--backend", default=fetch.DEFAULT_MODEL, help="alias, .gguf path, URL or replay:FILE")
    complete.add_argument("--max-tokens", type=int, default=128)
    complete.add_argument("--stop", action="append", default=[], help="a stop sequence (repeatable)")
    complete.add_argument("--grammar", help="a GBNF file constraining the output")
    complete.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                          help="a backend setting, e.g. repeat_penalty=1.1, record=t.jsonl.gz, live=smollm2-135m")
    complete.set_defaults(run=_cmd_complete)
    transcripts = subparsers.add_parser("transcripts", help="summarise a transcript file, or join several "
                                        "(`mldt transcripts merge OUT IN...`)")
    transcripts.add_argument("file", help="a transcript file, or `merge`")
    transcripts.add_argument("more", nargs="*", help="with merge: OUT, then the stores to join")
    transcripts.set_defaults(run=_cmd_transcripts)
