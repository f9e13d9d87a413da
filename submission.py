"""Reading a submission file: untrusted data, streamed under documented limits.

A submission is JSONL, one object per line: `{"task_id": ..., "plan": [script lines]}` or
`{"task_id": ..., "output": "model text" | ["one answer per call", ...]}`. `read_submission(path)`
streams it (never more than `Limits.file_bytes` read, never more than `Limits.line_bytes` held for a
line), decodes UTF-8 (a BOM is skipped; UTF-16 with a BOM is decoded, with a note), parses each line
as JSON and checks it against that schema and the limits. Nothing in the file is executed or
imported. Every line that cannot be used becomes a `Problem` naming its line number (and its task,
where the line's start shows it); the other lines are kept as `Entry`s, in file order. Matching the
entries to a dataset's tasks (unknown or duplicate ids) is grade.py's part.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import re
import stat
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence


class SubmissionError(Exception):
    """The file cannot be read at all (missing, not a regular file); the message says which."""


@dataclass(frozen=True)
class Limits:
    """What one submission may hold. Generous for honest work (400 tasks of 100-step plans, or
    ReAct outputs with comments, fit several times over) and small enough to grade in seconds."""
    file_bytes: int = 16 * 1024 * 1024   # bytes read from one file; the rest is not read
    lines: int = 10_000                  # lines read from one file (blank lines count)
    line_bytes: int = 256 * 1024         # bytes in one line, line ending excluded
    plan_steps: int = 1_000              # steps in one plan (the paper's max_episode_length)
    step_chars: int = 500                # characters in one script line of a `plan`
    output_chars: int = 64 * 1024        # characters in one `output` (all its parts together)
    output_parts: int = 256              # strings in one `output` list (one per model call)
    task_id_chars: int = 200             # characters in a task id


LIMITS = Limits()


@dataclass(frozen=True)
class Problem:
    """Something wrong in a submission file. `line` is 1-based (None: the file as a whole); `task_id`
    is the task the line belongs to, where it could be told."""
    line: int | None
    code: str
    message: str
    task_id: str | None = None

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Entry:
    """One valid submission line: a plan (script lines) or an output (one string per model call)."""
    line: int
    task_id: str
    plan: tuple[str, ...] | None
    output: tuple[str, ...] | None
    output_is_list: bool = False


@dataclass(frozen=True)
class Submission:
    name: str                 # the file name only: reports never carry a machine path
    sha256: str               # of the bytes read
    bytes_read: int
    entries: tuple[Entry, ...]
    problems: tuple[Problem, ...]


# ----------------------------------------------------------------------------- reading, streamed

class _CappedReader(io.RawIOBase):
    """Hands out at most `cap` bytes of `raw`, hashing them; `.cut` says whether more were there."""

    def __init__(self, raw, cap: int):
        self.raw, self.left, self.cut, self.total = raw, cap, False, 0
        self.digest = hashlib.sha256()

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        if self.left <= 0:
            self.cut = self.cut or bool(self.raw.read(1))
            return 0
        data = self.raw.read(min(len(buffer), self.left))
        buffer[:len(data)] = data
        self.left -= len(data)
        self.total += len(data)
        self.digest.update(data)
        return len(data)


def _guess_task_id(text: str | bytes) -> str | None:
    """The task id a rejected line (at most a line's byte limit) seems to be about, so that its
    task is reported `invalid` rather than `missing` (for feedback only)."""
    if isinstance(text, bytes):
        text = text.decode("utf-8", "replace")
    match = re.search(r'"task_id"\s*:\s*"([^"\\]{1,200})"', text)
    return match.group(1) if match else None


def _decode_utf8(content: bytes) -> tuple[str | None, str | None]:
    try:
        return content.decode("utf-8"), None
    except UnicodeDecodeError as err:
        return None, (f"not valid UTF-8 (byte 0x{content[err.start]:02x} at byte {err.start + 1} of the "
                      f"line); save the file as UTF-8")


def _decode_utf16(content: str) -> tuple[str | None, str | None]:
    if "\ufffd" in content:
        return None, "not valid UTF-16; save the file as UTF-8"
    return content, None


def _utf16_codec(head: bytes) -> tuple[str, str] | None:
    """(codec, how it was told) when the file's first bytes show UTF-16: a byte-order mark, or the
    NUL pattern of ASCII text such as `{"` (Windows PowerShell redirection writes UTF-16)."""
    if head.startswith((b"\xff\xfe", b"\xfe\xff")):
        return "utf-16", "it starts with a UTF-16 byte-order mark"
    if len(head) == 4 and head[0] and not head[1] and head[2] and not head[3]:
        return "utf-16-le", "little-endian without byte-order mark, told by its NUL bytes"
    if len(head) == 4 and not head[0] and head[1] and not head[2] and head[3]:
        return "utf-16-be", "big-endian without byte-order mark, told by its NUL bytes"
    return None


def _lines(capped: _CappedReader, limits: Limits, problems: list[Problem]) -> Iterator[tuple[int, str]]:
    """The file's lines as (1-based number, text), bounded by `limits`; problems go to `problems`."""
    buffered = io.BufferedReader(capped, 1 << 16)
    head = buffered.peek(4)[:4]
    utf16 = _utf16_codec(head)
    if utf16:
        problems.append(Problem(1, "encoding", f"the file is UTF-16 ({utf16[1]}); it was decoded and "
                                f"graded, but please submit UTF-8"))
        stream: Any = io.TextIOWrapper(buffered, encoding=utf16[0], errors="replace", newline="\n")
        newline, cr, nul, decode, cap = "\n", "\r", "\0", _decode_utf16, limits.line_bytes // 2
    else:
        if head.startswith(b"\xef\xbb\xbf"):
            buffered.read(3)
            problems.append(Problem(1, "encoding", "the file starts with a UTF-8 byte-order mark; it "
                                    "was ignored"))
        stream, newline, cr, nul, decode, cap = buffered, b"\n", b"\r", b"\0", _decode_utf8, limits.line_bytes
    number = 0
    while True:
        chunk = stream.readline(cap + 2)
        if not chunk:
            break
        number += 1
        if number > limits.lines:
            problems.append(Problem(number, "too_many_lines", f"the file has more than {limits.lines} "
                                    f"lines; this line and the rest were not read"))
            return
        complete = chunk.endswith(newline)
        content = chunk[:-1] if complete else chunk
        content = content[:-1] if content.endswith(cr) else content
        if len(content) > cap:
            while chunk and not chunk.endswith(newline):     # skip the rest without keeping it
                chunk = stream.readline(1 << 16)
            problems.append(Problem(number, "line_too_long", f"the line is longer than {limits.line_bytes}"
                                    f" bytes (the limit per line); skipped", _guess_task_id(content[:2048])))
            continue
        if not complete and capped.cut:
            number -= 1                  # cut short by the file limit: reported below, not graded
            break
        if nul in content:
            problems.append(Problem(number, "encoding", "the line contains NUL bytes (is the file UTF-16 "
                                    "without a byte-order mark?); save the file as UTF-8; skipped",
                                    _guess_task_id(content.replace(nul, content[:0]))))
            continue
        text, error = decode(content)
        if error:
            problems.append(Problem(number, "encoding", error + "; skipped", _guess_task_id(content)))
            continue
        yield number, text
    if capped.cut:
        problems.append(Problem(number + 1, "file_too_big", f"the file is larger than {limits.file_bytes} "
                                f"bytes (the limit per file); this line and the rest were not read"))


def _json_type(value: Any) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "true/false", int: "a number",
            float: "a number", type(None): "null"}.get(type(value), type(value).__name__)


_SURROGATE = re.compile("[\ud800-\udfff]")


def _check_strings(values: Sequence[Any], what: str, max_chars: int | None,
                   single_line: bool) -> str | None:
    for index, value in enumerate(values):
        if not isinstance(value, str):
            return f"{what} {index + 1} is {_json_type(value)}; expected a string"
        if max_chars is not None and len(value) > max_chars:
            return f"{what} {index + 1} has {len(value)} characters (the limit is {max_chars})"
        if single_line and ("\n" in value or "\r" in value):
            return f"{what} {index + 1} contains a line break; give one script line per list item"
        if _SURROGATE.search(value):
            return f"{what} {index + 1} contains an unpaired surrogate escape (\\ud800-\\udfff)"
    return None


def _entry(number: int, obj: Any, limits: Limits) -> Entry | Problem:
    """Validate one parsed line against the submission schema."""
    shape = 'one JSON object per line, {"task_id": "...", "plan": [...]} or {"task_id": "...", "output": "..."}'
    if not isinstance(obj, dict):
        return Problem(number, "schema", f"the line is {_json_type(obj)}; expected {shape}")
    task_id = obj.get("task_id")
    if not isinstance(task_id, str) or not task_id.strip():
        found = "missing" if "task_id" not in obj else _json_type(task_id)
        return Problem(number, "schema", f'"task_id" is {found}; expected a non-empty string')
    if len(task_id) > limits.task_id_chars or _SURROGATE.search(task_id):
        return Problem(number, "schema", f'"task_id" is not a task id (over {limits.task_id_chars} '
                       f'characters or an unpaired surrogate)')

    def bad(message: str) -> Problem:
        return Problem(number, "schema", message, task_id)

    if ("plan" in obj) == ("output" in obj):
        keys = ", ".join(json.dumps(k)[:40] for k in sorted(obj)[:10])
        return bad(f'the line needs exactly one of "plan" or "output" (it has: {keys})')
    if "plan" in obj:
        plan = obj["plan"]
        if not isinstance(plan, list):
            return bad(f'"plan" is {_json_type(plan)}; expected a list of script lines (strings)')
        if len(plan) > limits.plan_steps:
            return Problem(number, "limit", f'"plan" has {len(plan)} steps (the limit is '
                           f'{limits.plan_steps})', task_id)
        error = _check_strings(plan, "plan step", limits.step_chars, single_line=True)
        return bad(error) if error else Entry(number, task_id, tuple(plan), None)
    output = obj["output"]
    parts = output if isinstance(output, list) else [output]
    if not isinstance(output, (str, list)):
        return bad(f'"output" is {_json_type(output)}; expected a string (or a list of strings, one per call)')
    if len(parts) > limits.output_parts:
        return Problem(number, "limit", f'"output" has {len(parts)} parts (the limit is '
                       f'{limits.output_parts})', task_id)
    error = _check_strings(parts, "output part", None, single_line=False)
    if error:
        return bad(error)
    chars = sum(len(p) for p in parts)
    if chars > limits.output_chars:
        return Problem(number, "limit", f'"output" has {chars} characters (the limit is '
                       f'{limits.output_chars})', task_id)
    return Entry(number, task_id, None, tuple(parts), isinstance(output, list))


def _parse(number: int, text: str, limits: Limits) -> Entry | Problem | None:
    if text.startswith("\ufeff"):
        text = text[1:]
    if not text.strip():
        return None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as err:
        hint = ("; the line holds carriage returns: save the file with \\n (or \\r\\n) line ends"
                if "\r" in text.rstrip("\r") else "")
        return Problem(number, "json", f"not valid JSON: {err.msg} at column {err.colno}{hint}",
                       _guess_task_id(text))
    except RecursionError:
        return Problem(number, "json", "JSON nested too deeply", _guess_task_id(text))
    except ValueError as err:          # e.g. an integer with thousands of digits
        return Problem(number, "json", f"JSON not usable: {err}", _guess_task_id(text))
    return _entry(number, obj, limits)


def read_submission(path: str | os.PathLike, limits: Limits = LIMITS) -> Submission:
    """Read and validate a submission file, streaming it under `limits`. Raises SubmissionError only
    when the file cannot be read (missing, not a regular file, a read error); everything wrong inside
    it becomes a Problem."""
    path = Path(path)
    try:
        info = path.stat()
    except OSError as err:
        raise SubmissionError(f"cannot read submission {path.name!r}: {err.strerror}") from None
    if not stat.S_ISREG(info.st_mode):
        raise SubmissionError(f"submission {path.name!r} is not a regular file")
    problems: list[Problem] = []
    entries: list[Entry] = []
    try:
        raw = open(path, "rb", buffering=0)
    except OSError as err:
        raise SubmissionError(f"cannot read submission {path.name!r}: {err.strerror}") from None
    with raw:
        if not stat.S_ISREG(os.fstat(raw.fileno()).st_mode):
            raise SubmissionError(f"submission {path.name!r} is not a regular file")
        capped = _CappedReader(raw, limits.file_bytes)
        try:
            for number, text in _lines(capped, limits, problems):
                item = _parse(number, text, limits)
                if isinstance(item, Entry):
                    entries.append(item)
                elif item is not None:
                    problems.append(item)
        except OSError as err:                     # a disk or network-share error part-way through
            raise SubmissionError(f"cannot read submission {path.name!r} after {capped.total} bytes: "
                                  f"{err.strerror or err}") from None
    return Submission(path.name, capped.digest.hexdigest(), capped.total, tuple(entries), tuple(problems))
