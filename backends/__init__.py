"""The model backends: one interface (`Backend.complete`) over llama.cpp, an OpenAI-compatible HTTP
server and recorded transcripts, opened by name with `open_backend(spec, **settings)`.

The package's files share private names; everything else uses what this file exports:

    opening.py      open_backend, `mldt complete` and `mldt transcripts`
    llm.py          Backend, Completion, the errors, the settings table, llama.cpp (LlamaBackend), ScriptedBackend
    batched.py      K concurrent calls decoded together (BatchedLlamaBackend, `parallel=K`)
    prefixes.py     saved KV states restored by prompt prefix (`prefix_cache=MB`)
    remote.py       an OpenAI-compatible server (HTTPBackend)
    transcripts.py  the transcript store, recording and replay
    compat.py       the older transcript-key names a replay still finds (DecidedKeys)
    runaway.py      the stop for a completion that repeats itself
    grammar.py      GBNF grammars for constrained decoding
"""
from __future__ import annotations

from backends.grammar import GrammarError
from backends.llm import (SETTINGS, Backend, Completion, LlamaBackend, LLMError, ModelError, PromptTooLong,
                          ScriptedBackend, TranscriptError, TranscriptMissing, check_setting)
from backends.opening import open_backend, parse_settings, register
from backends.remote import HTTPBackend
from backends.transcripts import RecordingBackend, ReplayBackend, TranscriptStore

__all__ = ["Backend", "Completion", "GrammarError", "HTTPBackend", "LLMError", "LlamaBackend", "ModelError",
           "PromptTooLong", "RecordingBackend", "ReplayBackend", "SETTINGS", "ScriptedBackend", "TranscriptError",
           "TranscriptMissing", "TranscriptStore", "check_setting", "open_backend", "parse_settings", "register"]
