"""The transcript store and the backends that record into it and replay from it.

A completion's key (llm.transcript_key) names the backend identity, the prompt and every request
parameter. `TranscriptStore` is an append-only, kill-safe file of completions under their keys;
`RecordingBackend` records every completion of a backend into one, and `ReplayBackend` answers from
one (a missing call is an error unless a live fallback answers and records it). This is how `make
reproduce` rebuilds every table without running a model.
"""
from __future__ import annotations

import functools
import json
import os
import struct
import threading
import warnings
import zlib
from dataclasses import replace
from pathlib import Path
from typing import Mapping, Sequence

import fetch
from backends import runaway
from backends.llm import (Backend, Completion, LlamaBackend, PromptTooLong, TranscriptError, TranscriptMissing, Until, ask,
                          cut_when_decided, transcript_key)
from kit import canonical_json, sha256_json

# Each record is its own gzip member, so `zcat FILE` prints JSON lines. The member's FEXTRA field
# (subfield "MT", as BGZF does with "BC") carries the member's size, a record type byte and the
# 32-byte key: opening a store reads only headers, and a kill mid-write leaves a short last member
# that the reader detects, reports and skips (the next write cuts it off first).
_HEAD = struct.Struct("<4s4sBBH2sHIc32s")        # magic+flags, mtime, xfl, os, xlen, MT, sublen, size, type, key
_SUBLEN = 4 + 1 + 32
_FIXED = b"\x1f\x8b\x08\x04" + struct.pack("<H2sH", 4 + _SUBLEN, b"MT", _SUBLEN)


def _member(kind: bytes, key: bytes, payload: bytes) -> bytes:
    packer = zlib.compressobj(6, zlib.DEFLATED, -15)
    body = packer.compress(payload) + packer.flush()
    size = _HEAD.size + len(body) + 8
    head = _HEAD.pack(b"\x1f\x8b\x08\x04", b"\0\0\0\0", 0, 255, 4 + _SUBLEN, b"MT", _SUBLEN, size, kind, key)
    return head + body + struct.pack("<II", zlib.crc32(payload), len(payload) & 0xFFFFFFFF)


_KINDS = {b"c": "completion", b"i": "identity"}
_COMPLETION_FIELDS = {"text": str, "tokens_in": int, "tokens_out": int, "seconds": (int, float),
                      "finish_reason": str}


def _member_end(data: bytes) -> int | None:
    """The length of the record (gzip member) that `data` starts with, found by inflating what
    follows its fixed-size header; None where that deflate stream does not end inside `data`,
    zlib.error where it is not deflate data."""
    inflater = zlib.decompressobj(-15)
    inflater.decompress(data[_HEAD.size:])
    return len(data) - len(inflater.unused_data) + 8 if inflater.eof else None


def _record_problem(record, kind: bytes, key: bytes) -> str | None:
    """What is wrong with a decoded record given its header's type and key, or None."""
    if not isinstance(record, dict) or record.get("type") != _KINDS[kind]:
        return f"is not a {_KINDS[kind]} record, as its header says"
    if kind == b"i":
        identity = record.get("identity")
        if not isinstance(identity, dict) or bytes.fromhex(sha256_json(identity)) != key:
            return "holds an identity that does not match its header's key"
        return None
    if record.get("key") != key.hex():
        return "has another key than its header"
    error = record.get("error")
    if error is not None:
        fine = isinstance(error, dict) and isinstance(error.get("message"), str) and \
            all(isinstance(error.get(k), int) for k in ("tokens", "n_ctx"))
        return None if fine else "holds a malformed error"
    wrong = [name for name, kind_ in _COMPLETION_FIELDS.items()
             if not isinstance(record.get(name), kind_) or isinstance(record.get(name), bool)]
    return f"has a missing or malformed {', '.join(wrong)}" if wrong else None


def _locked(method):
    """Run a TranscriptStore method under the store's lock (threads share one index and end offset)."""
    @functools.wraps(method)
    def run(self, *args):
        with self._lock:
            return method(self, *args)
    return run


class TranscriptStore:
    """An append-only, kill-safe, compressed JSONL file of completions, indexed by key; safe to share
    between threads (evaluate.run with parallel > 1) and processes (a file lock).

    Only a last record cut short (a prefix of a whole record, as a killed write leaves it) is taken
    for an interrupted write; anything else that does not read as records (a header, size, type,
    checksum or key that is wrong) is corruption: a TranscriptError names the first bad byte, and
    the store refuses to write, so the file is never shortened.
    """

    def __init__(self, path: str | os.PathLike, fsync: bool = False):
        self.path, self.fsync = Path(path), fsync
        self._lock = threading.RLock()
        self._index: dict[bytes, tuple[int, int]] = {}
        self._identity_at: dict[bytes, tuple[int, int]] = {}
        self._identities: dict[str, dict] = {}
        self._end = 0                                  # end of the last whole member
        self._checked = 0                              # end of the members verify() has decoded
        self.torn_bytes = 0                            # size of a cut-off last record, if any
        self._warned = False
        self._scan()

    def _corrupt(self, byte: int, what: str) -> TranscriptError:
        return TranscriptError(f"{self.path}: byte {byte} is corrupt ({what}); nothing was changed: "
                               "restore the file (a shipped store: `git checkout -- FILE`) or move it away")

    @_locked
    def _scan(self) -> None:
        if not self.path.exists():
            return
        with open(self.path, "rb") as handle:
            size = os.fstat(handle.fileno()).st_size
            offset, previous = self._end, None
            while offset < size:
                handle.seek(offset)
                raw = handle.read(_HEAD.size)
                bad = next((i for i, (a, b) in enumerate(zip(raw[:4] + raw[10:16], _FIXED)) if a != b), None)
                if bad is not None:
                    byte = offset + (bad if bad < 4 else bad + 6)
                    raise self._misplaced(handle, previous, offset) or TranscriptError(
                        f"{self.path}: byte {byte} does not start a transcript record (not a kit "
                        "transcript file, or corrupted); nothing was changed")
                if len(raw) < _HEAD.size:              # a header cut short
                    break
                length, kind, key = _HEAD.unpack(raw)[7:]
                if length < _HEAD.size + 8:
                    raise self._corrupt(offset + 16, f"the record at byte {offset} gives its size as {length}")
                if kind not in _KINDS:
                    raise self._corrupt(offset + 20, f"the record at byte {offset} has type {kind!r}, "
                                                     "neither b'c' nor b'i'")
                if offset + length > size:             # cut short, unless its size field is wrong
                    handle.seek(offset)
                    self._check_cut(handle.read(), offset, length)
                    break
                table = self._index if kind == b"c" else self._identity_at
                table.setdefault(key, (offset, length))
                offset, previous = offset + length, offset
            self._end = offset
            self.torn_bytes = size - offset
        if self.torn_bytes and not self._warned:
            self._warned = True
            warnings.warn(f"{self.path}: ignoring a cut-off last record ({self.torn_bytes} bytes at byte "
                          f"{self._end}), left by an interrupted run; the next write removes it", stacklevel=3)

    def _check_cut(self, tail: bytes, offset: int, length: int) -> None:
        """Raise unless `tail`, the file from `offset` on, is the start of a record `length` bytes long."""
        try:
            end = _member_end(tail)
        except zlib.error as err:
            raise self._corrupt(offset + _HEAD.size, f"the record at byte {offset} runs past the end of the "
                                                     f"file but does not decompress: {err}") from None
        if end is not None and end != length:
            byte = offset + 16 + next(i for i in range(4) if (end ^ length) >> (8 * i) & 0xFF)
            raise self._corrupt(byte, f"the record at byte {offset} gives its size as {length} bytes, "
                                      f"which runs past the end of the file, but it is {end} bytes long")

    def _misplaced(self, handle, previous: int | None, offset: int) -> TranscriptError | None:
        """The error to give where no record starts at `offset` because the size field of the record
        at `previous` is wrong, else None."""
        if previous is None:
            return None
        handle.seek(previous)
        data = handle.read(offset - previous + (1 << 20))
        try:
            end = _member_end(data)
        except zlib.error:
            end = None
        if end is None or previous + end == offset:
            return None
        byte = previous + 16 + next(i for i in range(4) if (end ^ (offset - previous)) >> (8 * i) & 0xFF)
        return self._corrupt(byte, f"the record at byte {previous} gives its size as {offset - previous} "
                                   f"bytes but it is {end} bytes long")

    def verify(self) -> None:
        """Decode every record not checked yet (checksum, type, key, fields); a TranscriptError names
        the first bad one. Writes call it first, so that nothing is added to a corrupt file."""
        if self._checked >= self._end:
            return
        with open(self.path, "rb") as handle:
            handle.seek(self._checked)
            data = handle.read(self._end - self._checked)
        at = 0
        while at < len(data):
            length = _HEAD.unpack_from(data, at)[7]
            self._decode(data[at:at + length], self._checked + at)
            at += length
        self._checked = self._end

    def _decode(self, raw: bytes, offset: int) -> dict:
        """The record in member `raw` (at byte `offset`), checked against its header."""
        kind, key = raw[20:21], raw[21:_HEAD.size]
        try:
            record = json.loads(zlib.decompress(raw, 31).decode("utf-8"))
        except (zlib.error, ValueError) as err:
            raise self._corrupt(offset, f"the record there does not decompress: {err}") from None
        problem = _record_problem(record, kind, key)
        if problem:
            raise self._corrupt(offset, f"the record there {problem}")
        return record

    def _read(self, where: tuple[int, int]) -> dict:
        offset, length = where
        with open(self.path, "rb") as handle:
            handle.seek(offset)
            raw = handle.read(length)
        return self._decode(raw, offset)

    def __len__(self) -> int:
        return len(self._index)

    def __contains__(self, key: str) -> bool:
        return bytes.fromhex(key) in self._index

    def keys(self) -> list[str]:
        return [key.hex() for key in self._index]

    def get(self, key: str) -> dict | None:
        """The record for `key`, or None (after looking for records other processes appended)."""
        raw = bytes.fromhex(key)
        if raw not in self._index:
            self._scan()
        return self._read(self._index[raw]) if raw in self._index else None

    def identities(self) -> dict[str, dict]:
        """identity id -> identity, for every backend that recorded into this file."""
        for raw, where in self._identity_at.items():
            if raw.hex() not in self._identities:
                self._identities[raw.hex()] = self._read(where)["identity"]
        return dict(self._identities)

    @_locked
    def _append(self, kind: bytes, key: bytes, record: dict) -> None:
        payload = (canonical_json(record) + "\n").encode("utf-8")
        member = _member(kind, key, payload)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            _lock(fd)
            self._scan()                               # records other processes added meanwhile
            table = self._index if kind == b"c" else self._identity_at
            if key in table:
                return
            self.verify()                              # never add to (or cut) a corrupt file
            if self.torn_bytes:
                os.ftruncate(fd, self._end)
                self.torn_bytes = 0
            view = memoryview(member)
            while view:
                view = view[os.write(fd, view):]
            if self.fsync:
                os.fsync(fd)
            table[key] = (self._end, len(member))
            self._end += len(member)
            self._checked = self._end
        finally:
            os.close(fd)                               # closing releases the lock

    def add_identity(self, identity: Mapping) -> str:
        raw = bytes.fromhex(sha256_json(dict(identity)))
        if raw not in self._identity_at:
            self._append(b"i", raw, {"type": "identity", "identity": dict(identity)})
        return raw.hex()

    def add(self, key: str, identity_id: str, prompt: str, max_tokens: int, stop: Sequence[str],
            grammar: str | None, completion: Completion | None = None,
            error: PromptTooLong | None = None) -> None:
        """Record one completion, or the prompt-too-long error a call raised (a replay raises it
        again); nothing happens when the key is already there."""
        if key in self:
            return
        record = {"type": "completion", "key": key, "identity": identity_id, "prompt": prompt,
                  "max_tokens": int(max_tokens), "stop": list(stop), "grammar": grammar}
        if error is not None:
            record["error"] = {"kind": "PromptTooLong", "tokens": error.tokens, "n_ctx": error.n_ctx,
                               "message": str(error)}
        else:
            record.update(text=completion.text, tokens_in=completion.tokens_in, tokens_out=completion.tokens_out,
                          seconds=completion.seconds, finish_reason=completion.finish_reason)
        self._append(b"c", bytes.fromhex(key), record)


ANSWER_FIELDS = ("text", "finish_reason", "error")     # what two machines must agree on (not the seconds)


def merge_stores(out: str | os.PathLike, inputs: Sequence[str | os.PathLike]) -> TranscriptStore:
    """Join transcript stores (one per machine of a sharded run, say) into a new store at `out`: every
    identity and completion, each once, in the order of `inputs` and of their records. A key two stores
    answer differently (text, finish reason or error) is a TranscriptError naming it: those machines
    computed otherwise (another llama.cpp build, CPU or model file). Written beside `out` and renamed
    into place, so a merge cut short leaves no store."""
    out = Path(out)
    if out.exists():
        raise TranscriptError(f"{out} exists; merge into a new file")
    stores = [TranscriptStore(path) for path in inputs]
    for store in stores:
        if not store.path.is_file():
            raise TranscriptError(f"{store.path}: no such transcript file")
        store.verify()
    tmp = out.with_name(f".{out.name}.merging")
    tmp.unlink(missing_ok=True)
    merged, first = TranscriptStore(tmp), {}
    try:
        for store in stores:
            for identity in store.identities().values():
                merged.add_identity(identity)
            for key in store.keys():
                record = store.get(key)
                if key in first:
                    theirs = merged.get(key)
                    if any(theirs.get(f) != record.get(f) for f in ANSWER_FIELDS):
                        raise TranscriptError(f"{store.path} and {first[key]} answer key {key} differently: the "
                                              "machines computed otherwise (docs/protocol.md); nothing was written")
                    continue
                first[key] = store.path
                merged._append(b"c", bytes.fromhex(key), record)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return TranscriptStore(out)


def _lock(fd: int) -> None:
    try:
        import fcntl
    except ImportError:                                # Windows: a single writer is assumed
        return
    fcntl.flock(fd, fcntl.LOCK_EX)



def derive(record: Mapping, recut: Until | None, loop: str | None) -> dict | None:
    """A recorded completion as a live call with `recut` as its `until` (None: the recorded one)
    and with the runaway rule `loop` (a name of runaway.RULES) or without it (None) would have ended
    it, or None where that call would have gone on past the recorded text. The call ends at the first
    of: the first newline where `recut` holds (or, without `recut`, the recorded "decided" end), the
    rule's loop end (a decided end wins a tie, as in a live stream), else where the record ended if it
    was the whole completion."""
    text, reason = record["text"], record["finish_reason"]
    if recut is not None:
        cut = cut_when_decided(text, recut)
        decided = len(cut) if cut is not None else None
    else:
        decided = len(text) if reason == "decided" else None
    end = runaway.loop_end(text, loop) if loop else None
    if decided is not None and (end is None or decided <= end):
        return {**record, "text": text[:decided], "finish_reason": "decided"}
    if end is not None:
        return {**record, "text": text[:end], "finish_reason": "loop"}
    return None if reason in ("decided", "loop") else dict(record)


class RecordingBackend(Backend):
    """Passes every call to `inner` and records the completion (or its PromptTooLong) in `store`."""

    def __init__(self, inner: Backend, store: TranscriptStore):
        self.inner, self.store = inner, store
        self._identity = inner.identity()
        self._identity_id = store.add_identity(self._identity)

    def complete(self, prompt, max_tokens, stop=(), grammar=None, until=None):
        try:
            completion = ask(self.inner, prompt, max_tokens, stop, grammar, until)
        except PromptTooLong as err:
            self.store.add(self.key(prompt, max_tokens, stop, grammar, until), self._identity_id, prompt,
                           max_tokens, stop, grammar, error=err)
            raise
        key = completion.key or self.key(prompt, max_tokens, stop, grammar, until)
        self.store.add(key, self._identity_id, prompt, max_tokens, stop, grammar, completion)
        return replace(completion, key=key)

    def close(self):
        self.inner.close()


STOPPING_KINDS = ("llama.cpp", "openai-http")      # the backends with the runaway stop, on by default


def _live_defaults() -> dict:
    """The identity fields llm.LlamaBackend takes by default (a live run's, where a flag gives none)."""
    import inspect
    parameters = inspect.signature(LlamaBackend).parameters
    return {name: parameters[name].default for name in
            ("n_ctx", "temperature", "top_k", "top_p", "min_p", "repeat_penalty", "penalty_last_n", "seed")}


def as_live(identities: Sequence[Mapping], match: Mapping, loop: bool | str) -> list[dict]:
    """Of recorded identities, those a live run given the settings `match` and `loop_stop=loop` would
    have (each other setting at llm.LlamaBackend's default, where any is), with the runaway stop it would
    run (True: the model's rule, fetch.ModelFile.loop_stop), which a replay derives from full completions
    (ReplayBackend._derived); one each. Where none is at the defaults, all of them, so a store recorded
    with other settings still replays."""
    defaults = {k: v for k, v in _live_defaults().items() if k not in match}
    at_defaults = [i for i in identities if i.get("kind") != "llama.cpp" or
                   all(i.get(k, v) == v for k, v in defaults.items())]
    live = {}
    for ident in at_defaults or identities:
        registered = next((m for m in fetch.MODELS.values() if m.sha256 == ident.get("model_sha256")), None)
        rule = (registered.loop_stop if registered else runaway.RULE) if loop is True else loop or None
        if ident.get("kind") not in STOPPING_KINDS:
            rule = ident.get("loop_stop")
        wanted = {k: v for k, v in ident.items() if k != "loop_stop"} | ({"loop_stop": rule} if rule else {})
        live.setdefault(canonical_json(wanted), wanted)
    return list(live.values())


class ReplayBackend(Backend):
    """Answers from recorded completions; a missing one is an error unless `fallback` answers it.

    The identity (and so every key) is the fallback's when one is given, else `identity`, else the one
    identity in the store that matches every field of `match` (all of them when `match` is empty).
    """

    def __init__(self, store: TranscriptStore, fallback: Backend | None = None, identity: Mapping | None = None,
                 match: Mapping | None = None):
        self.store, self.fallback = store, fallback
        if fallback is not None:
            identity = fallback.identity()
        if identity is None:
            identity = self._pick_identity(dict(match or {}))
        self._identity = dict(identity)

    def _pick_identity(self, match: dict) -> dict:
        known = self.store.identities()
        if not known:
            raise TranscriptError(f"{self.store.path} holds no recorded completions (missing or empty file); "
                                  "record some first (record=FILE) or pass live=SPEC to compute them")
        for field in ("model", "adapter"):            # a path or an alias names the file it resolves to
            if isinstance(match.get(field), (str, os.PathLike)):
                value = str(match[field])
                match[field] = fetch.MODELS[value].filename if value in fetch.MODELS else Path(value).name
        loop = match.pop("loop_stop", True)
        fits = [ident for ident in known.values() if all(ident.get(k) == v for k, v in match.items())
                and (loop is not False or "loop_stop" not in ident)]
        fits = as_live(fits, match, loop)      # the one a live run with these settings would have
        if len(fits) == 1:
            return fits[0]
        listing = "\n".join("  " + json.dumps(ident, sort_keys=True) for ident in known.values())
        fields = sorted({k for ident in fits for k in ident if len({json.dumps(i.get(k)) for i in fits}) > 1})
        differ = "; ".join(f"{k}: " + ", ".join(sorted({json.dumps(i.get(k)) for i in fits})) for k in fields)
        raise TranscriptError(f"{self.store.path}: {len(fits)} recorded backends match {match or 'no filter'}"
                              + (f"; they differ in {differ}: pass one of these settings (--set NAME=VALUE)"
                                 if fields else "; pass settings that pick exactly one (e.g. model=..., "
                                 "repeat_penalty=...)") + f". Recorded:\n{listing}")

    def complete(self, prompt, max_tokens, stop=(), grammar=None, until=None):
        key = self.key(prompt, max_tokens, stop, grammar, until)
        record = self.store.get(key) or self._derived(prompt, max_tokens, stop, grammar, until)
        if record is not None and "error" in record:
            error = record["error"]
            raise PromptTooLong(error["tokens"], error["n_ctx"], error["message"])
        if record is not None:
            return Completion(record["text"], record["tokens_in"], record["tokens_out"], record["seconds"],
                              record["finish_reason"], key)
        if self.fallback is not None:
            return replace(ask(self.fallback, prompt, max_tokens, stop, grammar, until), key=key)
        first_line = prompt.strip().splitlines()[0][:80] if prompt.strip() else ""
        raise TranscriptMissing(
            f"{self.store.path} has no completion with key {key} (prompt of {len(prompt)} characters "
            f"starting {first_line!r}, max_tokens={max_tokens}, {len(self.store)} records for "
            f"{len(self.store.identities())} backend(s)): the run's prompts or settings differ from the "
            "recorded ones. Re-record it, or pass live=SPEC (e.g. live=smollm2-135m) to compute and "
            "record what is missing.")

    def _derived(self, prompt, max_tokens, stop, grammar, until) -> dict | None:
        """The completion a live call would give, derived from one the store holds for the same prompt
        and parameters under another stop rule: without the runaway stop (where this backend has it:
        the text is cut where the rule first sees a loop, or under a rule that finds fewer loops,
        runaway.finds_all), or under one of `until.earlier` (re-cut at the first newline where `until`
        holds). Decoding is greedy, so every recorded text is the start of the same full completion;
        one whose continuation the derivation would need is no use. Token counts and seconds stay the
        recorded ones."""
        loop = self._identity.get("loop_stop")
        if loop is not None and loop not in runaway.RULES:
            return None                          # a rule this kit does not know: only exact keys
        full = {k: v for k, v in self._identity.items() if k != "loop_stop"}
        identities = [self._identity] + ([full] + [{**full, "loop_stop": rule} for rule in runaway.finds_all(loop)]
                                         if loop else [])
        # (identity, the check it recorded under, whether to re-cut): the same check without the
        # stop, then every earlier check with and without it (the caller looked up the exact key)
        candidates = [(identity, until, False) for identity in identities[1:]]
        candidates += [(identity, Until(name, until.check), True)
                       for name in (until.earlier if until else ()) for identity in identities]
        for identity, asked, recut in candidates:
            key = transcript_key(identity, prompt, max_tokens, stop, grammar, asked)
            record = self.store.get(key) if key in self.store else None    # no rescan per miss
            if record is not None and "error" in record:
                return record
            if record is not None and (derived := derive(record, until if recut else None, loop)):
                return derived
        return None

    def close(self):
        if self.fallback is not None:
            self.fallback.close()
